//! SHA-256 side files: a file written by this crate may have its checksum kept beside it (in a
//! folder that pyarrow and pandas skip), written before the file itself and checked on every read.
use std::path::Path;

use crate::dataset::{file_sha256, write_atomic};
use crate::DataError;

/// The lowercase hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    format!("{:x}", sha2::Sha256::digest(bytes))
}

/// Keep `sum` (a hex SHA-256) at `sum_path`, atomically.
pub(crate) fn record(sum_path: &Path, sum: &str) -> Result<(), DataError> {
    if let Some(dir) = sum_path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    write_atomic(sum_path, sum.as_bytes())
}

/// Check `file` against the checksum kept at `sum_path`; a file without one (written before
/// checksums were kept) passes unchecked.
pub(crate) fn verify(file: &Path, sum_path: &Path) -> Result<(), DataError> {
    if !sum_path.is_file() {
        return Ok(());
    }
    let want = std::fs::read_to_string(sum_path).map_err(|e| DataError::io(sum_path, e))?;
    let got = file_sha256(file)?;
    if want.trim() == got {
        return Ok(());
    }
    Err(DataError::Shard {
        path: file.to_path_buf(),
        message: format!(
            "checksum mismatch: the file's SHA-256 is {got}, {} records {}: it changed after it \
             was written (write it again)",
            sum_path.display(),
            want.trim()
        ),
    })
}
