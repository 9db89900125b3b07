//! Dataset folders: writing shards atomically, the metadata, and reading back with validation.
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use crate::record::DecisionStep;
use crate::stats::Stats;
use crate::{table, DataError};

/// Version tag of the on-disk layout.
pub const FORMAT_VERSION: &str = "dillo-data/1";

/// Dimensions shared by every row of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Latent size D_z.
    pub latent: usize,
    /// Chunk length k (environment steps per decision).
    pub chunk_len: usize,
    /// Action size per step.
    pub action_dim: usize,
    /// Observation size.
    pub obs: usize,
}

/// One Parquet shard as the metadata records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// Position in the collection plan (shards are written in any order and resumed by this).
    pub unit: usize,
    /// File name under `data/`.
    pub file: String,
    /// Episodes whose rows are in the shard.
    pub episodes: usize,
    /// Rows (decision steps).
    pub tuples: usize,
    /// Rows from successful episodes.
    pub success_tuples: usize,
    /// SHA-256 of the file as written, checked on every read (absent in shards written before it
    /// was recorded: those are read unchecked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

/// What [`Dataset::verify`] checked.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct VerifyReport {
    pub shards: usize,
    pub rows: usize,
    /// Shards with a recorded checksum (the others were written before checksums were kept).
    pub checksummed: usize,
    /// Whether a split exists (and matches the data).
    pub split: bool,
}

/// SHA-256 of a file, hex.
pub fn file_sha256(path: &Path) -> Result<String, DataError> {
    use sha2::Digest;
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    Ok(format!("{:x}", sha2::Sha256::digest(&bytes)))
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    /// Layout version, [`FORMAT_VERSION`].
    pub format: String,
    /// Dimensions of every row.
    pub dims: Dims,
    /// Column name -> `{dtype, shape}` (LeRobot's `features`).
    pub features: BTreeMap<String, serde_json::Value>,
    /// Complete shards, by unit.
    pub shards: Vec<ShardInfo>,
    /// Total episodes over the shards.
    pub total_episodes: usize,
    /// Total rows over the shards.
    pub total_tuples: usize,
    /// The configuration that produced the data (free-form, written by the collector).
    pub config: serde_json::Value,
    /// Versions of the software and assets involved.
    pub versions: BTreeMap<String, String>,
}

impl DatasetInfo {
    fn new(dims: Dims, config: serde_json::Value) -> Self {
        let n = dims.chunk_len + 1;
        let feature =
            |dtype: &str, shape: &[usize]| serde_json::json!({"dtype": dtype, "shape": shape});
        let mut features = BTreeMap::new();
        for (name, dtype, shape) in [
            ("episode_id", "uint64", vec![1]),
            ("decision_index", "uint32", vec![1]),
            ("env_step", "uint32", vec![1]),
            ("task", "string", vec![1]),
            ("variant_index", "uint32", vec![1]),
            ("variant_seed", "uint32", vec![1]),
            ("policy_id", "string", vec![1]),
            ("obs_noise", "float32", vec![1]),
            ("latent", "float32", vec![dims.latent]),
            ("chunk", "float32", vec![dims.chunk_len, dims.action_dim]),
            ("obs_t", "float64", vec![dims.obs]),
            ("obs_tk", "float64", vec![dims.obs]),
            ("goal", "float64", vec![3]),
            ("state_hand", "float64", vec![n, 3]),
            ("state_tcp", "float64", vec![n, 3]),
            ("state_gripper", "float64", vec![n]),
            ("state_object_pos", "float64", vec![n, 3]),
            ("state_object_quat", "float64", vec![n, 4]),
            ("state_touching", "bool", vec![n]),
            ("state_obj_to_target", "float64", vec![n]),
            ("steps_executed", "uint32", vec![1]),
            ("chunk_reward", "float32", vec![1]),
            ("chunk_success", "bool", vec![1]),
            ("episode_success", "bool", vec![1]),
            ("episode_success_step", "int32", vec![1]),
            ("episode_length", "uint32", vec![1]),
        ] {
            features.insert(name.to_string(), feature(dtype, &shape));
        }
        let mut versions = BTreeMap::new();
        versions.insert("dillo".into(), env!("CARGO_PKG_VERSION").into());
        versions.insert("format".into(), FORMAT_VERSION.into());
        Self {
            format: FORMAT_VERSION.into(),
            dims,
            features,
            shards: Vec::new(),
            total_episodes: 0,
            total_tuples: 0,
            config,
            versions,
        }
    }
}

pub use dillo_atomic::temporary_sibling;

/// The dataset's description (features, counts, config, shards), relative to its folder.
pub const INFO_FILE: &str = "meta/info.json";
/// Per-feature statistics, written when a collection finishes, relative to the folder.
pub const STATS_FILE: &str = "meta/stats.json";
/// The train/test split (`dillo data split`), relative to the folder.
pub const SPLITS_FILE: &str = "meta/splits.json";

/// Write `bytes` to `path` through a temporary file in the same folder and a rename
/// ([`dillo_atomic::write_file`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    dillo_atomic::write_file(path, bytes).map_err(|e| DataError::io(&e.path, e.source))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::Meta {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), DataError> {
    let text = serde_json::to_string_pretty(value).expect("serialisable metadata");
    write_atomic(path, text.as_bytes())
}

/// Writes a dataset shard by shard; resumes a folder that a killed run left.
pub struct DatasetWriter {
    root: PathBuf,
    info: DatasetInfo,
    /// `meta/.writer.lock`, held (an advisory lock) while this writer lives: a second writer of
    /// the same folder fails (after [`LOCK_WAIT`]) instead of interleaving shards and metadata
    /// with this one.
    _lock: std::fs::File,
}

/// How long a writer waits for a folder's lock before saying another run holds it. Not zero: a
/// child process that this program (or a test beside it) is starting shares every open
/// descriptor between its fork and its exec, so a lock just released can look held for a moment.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// An output folder's advisory writer lock, held while this value lives: a second writer of the
/// same folder fails (after [`LOCK_WAIT`]) naming it.
#[derive(Debug)]
pub struct FolderLock {
    _file: std::fs::File,
}

impl FolderLock {
    /// Take the lock kept at `lock_file` for the folder `root` (created as needed).
    pub fn acquire(root: &Path, lock_file: &Path) -> Result<Self, DataError> {
        if let Some(dir) = lock_file.parent() {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
        lock_at(root, lock_file).map(|file| FolderLock { _file: file })
    }
}

/// Take the folder's writer lock, or say who holds it.
fn lock_for_writing(root: &Path) -> Result<std::fs::File, DataError> {
    lock_at(root, &root.join("meta/.writer.lock"))
}

fn lock_at(root: &Path, lock_file: &Path) -> Result<std::fs::File, DataError> {
    let path = lock_file.to_path_buf();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| DataError::io(&path, e))?;
    let deadline = std::time::Instant::now() + LOCK_WAIT;
    let locked = loop {
        match try_lock(&file) {
            Err(e)
                if e.kind() == std::io::ErrorKind::WouldBlock
                    && std::time::Instant::now() < deadline =>
            {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            other => break other,
        }
    };
    locked.map_err(|e| match e.kind() {
        std::io::ErrorKind::WouldBlock => DataError::Invalid(format!(
            "{} is being written by another run (it holds {}): wait for it to finish, or \
             write to another folder",
            root.display(),
            path.display()
        )),
        _ => DataError::io(&path, e),
    })?;
    Ok(file)
}

/// An exclusive advisory lock on `file`, without waiting (released when the file is closed).
#[cfg(unix)]
fn try_lock(file: &std::fs::File) -> std::io::Result<()> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a descriptor this function borrows and does not close.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Elsewhere no lock is taken.
#[cfg(not(unix))]
fn try_lock(_file: &std::fs::File) -> std::io::Result<()> {
    Ok(())
}

impl DatasetWriter {
    /// Create `root` (or reopen it to resume). Reopening checks that the dimensions match; temporary
    /// files of a killed run are removed.
    pub fn create_or_resume(
        root: &Path,
        dims: Dims,
        config: serde_json::Value,
    ) -> Result<Self, DataError> {
        for sub in ["meta", "data"] {
            std::fs::create_dir_all(root.join(sub))
                .map_err(|e| DataError::io(root.join(sub), e))?;
        }
        // Before anything is read or cleaned: a live writer's temporary files are its own.
        let lock = lock_for_writing(root)?;
        let info_path = root.join(INFO_FILE);
        let info = if info_path.exists() {
            let info: DatasetInfo = read_json(&info_path)?;
            if info.dims != dims {
                return Err(DataError::Meta {
                    path: info_path,
                    message: format!(
                        "existing dataset has dimensions {:?}, this collection has {dims:?}: use another --out",
                        info.dims
                    ),
                });
            }
            info
        } else {
            let info = DatasetInfo::new(dims, config);
            write_json(&info_path, &info)?;
            info
        };
        let data_dir = root.join("data");
        for entry in std::fs::read_dir(&data_dir).map_err(|e| DataError::io(&data_dir, e))? {
            let path = entry.map_err(|e| DataError::io(&data_dir, e))?.path();
            if path.to_string_lossy().contains(".tmp.") {
                let _ = std::fs::remove_file(&path);
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
            _lock: lock,
        })
    }

    /// Units of the collection plan already written (skip them when resuming).
    pub fn done_units(&self) -> Vec<usize> {
        self.info.shards.iter().map(|s| s.unit).collect()
    }

    /// The metadata so far.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// Validate and write the rows of plan unit `unit` as one shard, then update `meta/info.json`.
    pub fn write_shard(&mut self, unit: usize, rows: &[DecisionStep]) -> Result<(), DataError> {
        if self.info.shards.iter().any(|s| s.unit == unit) {
            return Err(DataError::Invalid(format!(
                "unit {unit} was already written"
            )));
        }
        for r in rows {
            r.validate(&self.info.dims)?;
        }
        let file = format!("shard-{unit:05}.parquet");
        let path = self.root.join("data").join(&file);
        write_parquet(&path, rows, &self.info.dims)?;
        let sha256 = Some(file_sha256(&path)?);
        let mut episodes: Vec<u64> = rows.iter().map(|r| r.episode_id).collect();
        episodes.sort_unstable();
        episodes.dedup();
        self.info.shards.push(ShardInfo {
            unit,
            file,
            episodes: episodes.len(),
            tuples: rows.len(),
            success_tuples: rows.iter().filter(|r| r.episode_success).count(),
            sha256,
        });
        self.info.shards.sort_by_key(|s| s.unit);
        self.info.total_episodes = self.info.shards.iter().map(|s| s.episodes).sum();
        self.info.total_tuples = self.info.shards.iter().map(|s| s.tuples).sum();
        write_json(&self.root.join(INFO_FILE), &self.info)
    }

    /// Compute `meta/stats.json` over all shards and return the opened dataset.
    pub fn finish(self) -> Result<Dataset, DataError> {
        let ds = Dataset::open(&self.root)?;
        let rows = ds.read_all()?;
        let stats = Stats::compute(&rows);
        write_json(&self.root.join(STATS_FILE), &stats)?;
        Ok(ds)
    }
}

fn write_parquet(path: &Path, rows: &[DecisionStep], dims: &Dims) -> Result<(), DataError> {
    let batch = table::to_batch(rows, dims).map_err(|message| DataError::Shard {
        path: path.to_path_buf(),
        message,
    })?;
    // Streamed to its temporary sibling, then renamed (the helper's naming, so leftovers are found).
    let tmp = dillo_atomic::temporary_sibling(path);
    let shard_err = |e: parquet::errors::ParquetError| DataError::Shard {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(shard_err)?;
    writer.write(&batch).map_err(shard_err)?;
    writer.close().map_err(shard_err)?;
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// A dataset opened for reading.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    info: DatasetInfo,
}

impl Dataset {
    /// Open and check the metadata: format, every listed shard present, counts consistent.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let info_path = root.join(INFO_FILE);
        if !info_path.is_file() {
            return Err(DataError::NotADataset(root.to_path_buf()));
        }
        let info: DatasetInfo = read_json(&info_path)?;
        let meta_err = |message: String| DataError::Meta {
            path: info_path.clone(),
            message,
        };
        if info.format != FORMAT_VERSION {
            return Err(meta_err(format!(
                "format '{}' is not '{FORMAT_VERSION}'",
                info.format
            )));
        }
        let tuples: usize = info.shards.iter().map(|s| s.tuples).sum();
        if tuples != info.total_tuples {
            return Err(meta_err(format!(
                "total_tuples = {} but the shards hold {tuples}",
                info.total_tuples
            )));
        }
        for s in &info.shards {
            let p = root.join("data").join(&s.file);
            if !p.is_file() {
                return Err(meta_err(format!(
                    "shard {} is listed but missing",
                    p.display()
                )));
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
        })
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// Rows of one shard, validated (schema, list sizes, row count, dimensions, finiteness).
    /// Read every shard (checksums, schema, row counts, values) and the split if there is one:
    /// `Ok` with the shards whose checksum was checked, or the first problem found.
    pub fn verify(&self) -> Result<VerifyReport, DataError> {
        let mut report = VerifyReport::default();
        for shard in &self.info.shards {
            let rows = self.read_shard(shard)?;
            report.shards += 1;
            report.rows += rows.len();
            report.checksummed += shard.sha256.is_some() as usize;
        }
        report.split = crate::split::Splits::read(self)?.is_some();
        Ok(report)
    }

    /// Read one shard; its checksum, row count and values are checked.
    pub fn read_shard(&self, shard: &ShardInfo) -> Result<Vec<DecisionStep>, DataError> {
        let path = self.root.join("data").join(&shard.file);
        let err = |message: String| DataError::Shard {
            path: path.clone(),
            message,
        };
        if let Some(want) = &shard.sha256 {
            let got = file_sha256(&path)?;
            if &got != want {
                return Err(err(format!(
                    "checksum mismatch (SHA-256 {got}, meta/info.json recorded {want}): the file \
                     changed after it was written"
                )));
            }
        }
        let file = File::open(&path).map_err(|e| DataError::io(&path, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .map_err(|e| err(format!("not a readable Parquet file: {e}")))?;
        let mut rows = Vec::with_capacity(shard.tuples);
        for batch in reader {
            let batch = batch.map_err(|e| err(e.to_string()))?;
            rows.extend(table::from_batch(&batch, &self.info.dims).map_err(&err)?);
        }
        if rows.len() != shard.tuples {
            return Err(err(format!(
                "holds {} rows, meta/info.json says {}",
                rows.len(),
                shard.tuples
            )));
        }
        for r in &rows {
            r.validate(&self.info.dims)?;
        }
        Ok(rows)
    }

    /// All rows, shard by shard in unit order.
    pub fn read_all(&self) -> Result<Vec<DecisionStep>, DataError> {
        let mut rows = Vec::with_capacity(self.info.total_tuples);
        for s in &self.info.shards {
            rows.extend(self.read_shard(s)?);
        }
        Ok(rows)
    }

    /// `meta/stats.json`, if the collection finished.
    pub fn stats(&self) -> Result<Option<Stats>, DataError> {
        let p = self.root.join(STATS_FILE);
        if p.is_file() {
            read_json(&p).map(Some)
        } else {
            Ok(None)
        }
    }
}
