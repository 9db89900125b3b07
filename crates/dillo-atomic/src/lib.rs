//! # dillo-atomic
//!
//! Writing files and folders so that a crash leaves the old version or the new one, never a mixture.
//!
//! Every crate that writes results (checkpoints, datasets, frames, demonstrations, reports) goes
//! through these two functions (`dillo_sim::atomic` re-exports them): a file is written to a temporary sibling and renamed into place; a folder is filled
//! as a temporary sibling, the old folder (if any) renamed aside, the new one renamed into place,
//! and the old one removed.
use std::path::{Path, PathBuf};

/// An I/O error with the path it happened on.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct AtomicError {
    /// The file or folder.
    pub path: PathBuf,
    /// What went wrong.
    pub source: std::io::Error,
}

fn err(path: &Path) -> impl FnOnce(std::io::Error) -> AtomicError + '_ {
    move |source| AtomicError {
        path: path.to_path_buf(),
        source,
    }
}

/// Write `bytes` to `path` (creating its folder) through a temporary sibling and a rename.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), AtomicError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(err(dir))?;
    }
    let tmp = temporary_sibling(path);
    std::fs::write(&tmp, bytes).map_err(err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(err(path))
}

/// `NAME.tmp.PID` beside `path`: the whole name is kept, so `a.json` and `a.txt` written at once
/// do not share a temporary file, and a folder's leftovers are found by their `.tmp.` part.
pub fn temporary_sibling(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".tmp.{}", std::process::id()));
    path.with_file_name(name)
}

fn sibling(dir: &Path, tag: &str) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    dir.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Fill a fresh temporary sibling of `dir` with `fill`, then put it in place of `dir`.
pub fn replace_dir<E: From<AtomicError>>(
    dir: &Path,
    fill: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(err(parent))?;
    }
    let tmp = sibling(dir, "tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(err(&tmp))?;
    fill(&tmp)?;
    let old = sibling(dir, "old");
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(err(&old))?;
        }
        std::fs::rename(dir, &old).map_err(err(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(err(dir))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(err(&old))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replaced_folder_holds_only_the_new_files_and_a_failed_fill_keeps_the_old() {
        let root = std::env::temp_dir().join(format!("dillo-atomic-{}", std::process::id()));
        let dir = root.join("d");
        replace_dir::<AtomicError>(&dir, |t| write_file(&t.join("a"), b"1")).unwrap();
        replace_dir::<AtomicError>(&dir, |t| write_file(&t.join("b"), b"2")).unwrap();
        assert!(!dir.join("a").exists());
        assert_eq!(std::fs::read(dir.join("b")).unwrap(), b"2");
        let failed = replace_dir::<AtomicError>(&dir, |t| {
            Err(AtomicError {
                path: t.to_path_buf(),
                source: std::io::Error::other("no"),
            })
        });
        assert!(failed.is_err());
        assert_eq!(
            std::fs::read(dir.join("b")).unwrap(),
            b"2",
            "the old folder stays"
        );
        let names: Vec<_> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(
            names.len(),
            2,
            "d and the abandoned temporary folder: {names:?}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
