//! Teacher annotations: a description and a verdict per decision step, stored beside the data as
//! `annotations/<teacher>/shard-NNNNN.parquet` (one per data shard, so annotation resumes by shard).
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{UInt32Type, UInt64Type};
use arrow_array::{ArrayRef, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, ShardInfo};
use crate::DataError;

/// The teacher's judgement of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The chunk advances the task.
    Positive,
    /// Stagnation, erratic motion or progress toward failure.
    Negative,
}

impl Verdict {
    /// `"positive"` or `"negative"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Positive => "positive",
            Verdict::Negative => "negative",
        }
    }
    /// Parse `"positive"`/`"negative"` (case-insensitive).
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "positive" => Some(Verdict::Positive),
            "negative" => Some(Verdict::Negative),
            _ => None,
        }
    }
    /// True for [`Verdict::Positive`].
    pub fn is_positive(self) -> bool {
        self == Verdict::Positive
    }
}

/// Whether the teacher produced a usable answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AnnotationStatus {
    Ok,
    /// Retries exhausted; `error` says why. Failures are recorded, never dropped.
    Failed,
}

/// One annotated decision step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Annotation {
    pub episode_id: u64,
    pub decision_index: u32,
    /// 1-3 sentences: the arm first, then the object.
    pub description: String,
    pub verdict: Verdict,
    /// Teacher identity (e.g. `geometric/progress/seed42` or `openai/<model>`).
    pub teacher: String,
    pub status: AnnotationStatus,
    /// Requests made (1 for the geometric teacher).
    pub attempts: u32,
    /// Empty unless `status` is failed.
    pub error: String,
}

fn schema() -> Arc<Schema> {
    let f = |n: &str, t: DataType| Field::new(n, t, false);
    Arc::new(Schema::new(vec![
        f("episode_id", DataType::UInt64),
        f("decision_index", DataType::UInt32),
        f("description", DataType::Utf8),
        f("verdict", DataType::Utf8),
        f("teacher", DataType::Utf8),
        f("status", DataType::Utf8),
        f("attempts", DataType::UInt32),
        f("error", DataType::Utf8),
    ]))
}

/// The annotation folder of a teacher name.
pub fn annotation_dir(dataset: &Dataset, name: &str) -> PathBuf {
    dataset.root().join("annotations").join(name)
}

/// Path of the annotation shard that pairs with a data shard.
pub fn annotation_shard_path(dataset: &Dataset, name: &str, shard: &ShardInfo) -> PathBuf {
    annotation_dir(dataset, name).join(&shard.file)
}

/// Where the SHA-256 of the annotation shard at `path` is kept: `_checksums/<file>.sha256` beside
/// it (pyarrow and pandas skip folders whose names start with `_`).
pub fn annotation_checksum_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".sha256");
    path.with_file_name("_checksums").join(name)
}

/// Write one annotation shard atomically, its checksum first.
pub fn write_annotations(path: &Path, rows: &[Annotation]) -> Result<(), DataError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let strings = |f: fn(&Annotation) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|a| a.episode_id),
        )),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|a| a.decision_index),
        )),
        strings(|a| &a.description),
        strings(|a| a.verdict.as_str()),
        strings(|a| &a.teacher),
        strings(|a| match a.status {
            AnnotationStatus::Ok => "ok",
            AnnotationStatus::Failed => "failed",
        }),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|a| a.attempts),
        )),
        strings(|a| &a.error),
    ];
    let err = |message: String| DataError::Shard {
        path: path.to_path_buf(),
        message,
    };
    let batch = RecordBatch::try_new(schema(), columns).map_err(|e| err(e.to_string()))?;
    let tmp = dillo_atomic::temporary_sibling(path);
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), None).map_err(|e| err(e.to_string()))?;
    w.write(&batch).map_err(|e| err(e.to_string()))?;
    w.close().map_err(|e| err(e.to_string()))?;
    crate::checksum::record(
        &annotation_checksum_path(path),
        &crate::dataset::file_sha256(&tmp)?,
    )?;
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Read one annotation shard, checking its columns and values.
pub fn read_annotations(path: &Path) -> Result<Vec<Annotation>, DataError> {
    let err = |message: String| DataError::Shard {
        path: path.to_path_buf(),
        message,
    };
    crate::checksum::verify(path, &annotation_checksum_path(path))?;
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| err(format!("not a readable Parquet file: {e}")))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| err(e.to_string()))?;
        let col = |n: &str| {
            batch
                .column_by_name(n)
                .ok_or_else(|| err(format!("missing column '{n}'")))
        };
        let ep = col("episode_id")?
            .as_primitive_opt::<UInt64Type>()
            .ok_or_else(|| err("episode_id is not uint64".into()))?;
        let dec = col("decision_index")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| err("decision_index is not uint32".into()))?;
        let att = col("attempts")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| err("attempts is not uint32".into()))?;
        let s = |n: &str| -> Result<StringArray, DataError> {
            col(n)?
                .as_string_opt::<i32>()
                .cloned()
                .ok_or_else(|| err(format!("{n} is not a string column")))
        };
        let (desc, verdict, teacher, status, error) = (
            s("description")?,
            s("verdict")?,
            s("teacher")?,
            s("status")?,
            s("error")?,
        );
        for i in 0..batch.num_rows() {
            let v = Verdict::parse(verdict.value(i))
                .ok_or_else(|| err(format!("row {i}: verdict '{}'", verdict.value(i))))?;
            let st = match status.value(i) {
                "ok" => AnnotationStatus::Ok,
                "failed" => AnnotationStatus::Failed,
                other => return Err(err(format!("row {i}: status '{other}'"))),
            };
            out.push(Annotation {
                episode_id: ep.value(i),
                decision_index: dec.value(i),
                description: desc.value(i).to_string(),
                verdict: v,
                teacher: teacher.value(i).to_string(),
                status: st,
                attempts: att.value(i),
                error: error.value(i).to_string(),
            });
        }
    }
    Ok(out)
}

/// All annotations of a teacher, keyed by `(episode_id, decision_index)`. Errors if a data shard has no
/// annotation shard (run `dillo annotate` to finish).
pub fn load_annotations(
    dataset: &Dataset,
    name: &str,
) -> Result<HashMap<(u64, u32), Annotation>, DataError> {
    let mut map = HashMap::new();
    for shard in &dataset.info().shards {
        let path = annotation_shard_path(dataset, name, shard);
        if !path.is_file() {
            return Err(DataError::Meta {
                path,
                message: format!(
                    "annotations '{name}' are incomplete: run `dillo annotate` on {}",
                    dataset.root().display()
                ),
            });
        }
        for a in read_annotations(&path)? {
            map.insert((a.episode_id, a.decision_index), a);
        }
    }
    Ok(map)
}
