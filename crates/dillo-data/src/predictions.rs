//! Predictions of any method (the student, zero-/few-shot baselines, a captioner) as one standard
//! Parquet table, keyed like the dataset by `(episode_id, decision_index)`:
//!
//! | column | type | nullable |
//! |---|---|---|
//! | `episode_id` | uint64 | no |
//! | `decision_index` | uint32 | no |
//! | `method` | utf8 | no |
//! | `positive` | bool | yes (no verdict) |
//! | `p_positive` | float64 | yes (no probability) |
//! | `description` | utf8 | yes (no description) |
//!
//! Read it with pyarrow/pandas too: `pd.read_parquet("preds.parquet")`.
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, UInt32Type, UInt64Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use serde::{Deserialize, Serialize};

use crate::DataError;

/// One method's prediction for one decision step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionRow {
    /// Episode id of the decision step (as in [`crate::DecisionStep::episode_id`]).
    pub episode_id: u64,
    /// Decision index within the episode (as in [`crate::DecisionStep::decision_index`]).
    pub decision_index: u32,
    /// Which method predicted, e.g. `dillo`, `zs`, `fs`, `cap`.
    pub method: String,
    /// The predicted verdict (true = positive), if the method gives one.
    pub positive: Option<bool>,
    /// The predicted probability of a positive verdict, if the method gives one.
    pub p_positive: Option<f64>,
    /// The predicted description of the chunk, if the method gives one.
    pub description: Option<String>,
}

/// The predictions table's schema.
pub fn predictions_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_id", DataType::UInt64, false),
        Field::new("decision_index", DataType::UInt32, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("positive", DataType::Boolean, true),
        Field::new("p_positive", DataType::Float64, true),
        Field::new("description", DataType::Utf8, true),
    ]))
}

fn shard_err(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Shard {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Write a predictions table atomically (temporary file in the same folder, then a rename). Creates
/// the parent folder. Rejects a `p_positive` that is not a finite value in `[0, 1]`.
pub fn write_predictions(path: &Path, rows: &[PredictionRow]) -> Result<(), DataError> {
    if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| {
        r.p_positive
            .is_some_and(|p| !p.is_finite() || !(0.0..=1.0).contains(&p))
    }) {
        return Err(DataError::Record {
            episode: r.episode_id,
            decision: r.decision_index,
            message: format!(
                "prediction row {i}: p_positive = {} is not in [0, 1]",
                r.p_positive.unwrap_or_default()
            ),
        });
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|r| r.episode_id),
        )),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.decision_index),
        )),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.method.as_str()),
        )),
        Arc::new(BooleanArray::from(
            rows.iter().map(|r| r.positive).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            rows.iter().map(|r| r.p_positive).collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from(
            rows.iter()
                .map(|r| r.description.as_deref())
                .collect::<Vec<_>>(),
        )),
    ];
    let batch = RecordBatch::try_new(predictions_schema(), columns)
        .map_err(|e| shard_err(path, e.to_string()))?;
    let tmp = dillo_atomic::temporary_sibling(path);
    let write = || -> Result<(), DataError> {
        let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        let mut w = ArrowWriter::try_new(file, batch.schema(), None)
            .map_err(|e| shard_err(path, e.to_string()))?;
        w.write(&batch)
            .map_err(|e| shard_err(path, e.to_string()))?;
        w.close().map_err(|e| shard_err(path, e.to_string()))?;
        Ok(())
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Read a predictions table, checking that every column exists with the right type, that the key
/// columns and `method` have no nulls and that `p_positive` lies in `[0, 1]`. Extra columns are
/// ignored.
pub fn read_predictions(path: &Path) -> Result<Vec<PredictionRow>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| shard_err(path, format!("not a readable Parquet file: {e}")))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| shard_err(path, e.to_string()))?;
        let col = |n: &str| {
            batch.column_by_name(n).ok_or_else(|| {
                shard_err(
                    path,
                    format!(
                        "missing column '{n}' (a predictions table has episode_id, \
                         decision_index, method, positive, p_positive, description)"
                    ),
                )
            })
        };
        let mistyped = |n: &str, c: &ArrayRef, want: &str| {
            shard_err(
                path,
                format!("column '{n}' has type {}, expected {want}", c.data_type()),
            )
        };
        let non_null = |n: &str, c: &ArrayRef| {
            if c.null_count() > 0 {
                Err(shard_err(path, format!("column '{n}' has nulls")))
            } else {
                Ok(())
            }
        };
        let c = col("episode_id")?;
        non_null("episode_id", c)?;
        let ep = c
            .as_primitive_opt::<UInt64Type>()
            .ok_or_else(|| mistyped("episode_id", c, "uint64"))?;
        let c = col("decision_index")?;
        non_null("decision_index", c)?;
        let dec = c
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| mistyped("decision_index", c, "uint32"))?;
        let c = col("method")?;
        non_null("method", c)?;
        let method = c
            .as_string_opt::<i32>()
            .ok_or_else(|| mistyped("method", c, "utf8"))?;
        let c = col("positive")?;
        let positive = c
            .as_boolean_opt()
            .ok_or_else(|| mistyped("positive", c, "bool"))?;
        let c = col("p_positive")?;
        let p = c
            .as_primitive_opt::<Float64Type>()
            .ok_or_else(|| mistyped("p_positive", c, "float64"))?;
        let c = col("description")?;
        let desc = c
            .as_string_opt::<i32>()
            .ok_or_else(|| mistyped("description", c, "utf8"))?;
        for i in 0..batch.num_rows() {
            let p_positive = p.is_valid(i).then(|| p.value(i));
            if let Some(v) = p_positive.filter(|v| !v.is_finite() || !(0.0..=1.0).contains(v)) {
                return Err(shard_err(
                    path,
                    format!(
                        "row {}: p_positive = {v} is not in [0, 1] (episode {}, decision {})",
                        out.len(),
                        ep.value(i),
                        dec.value(i)
                    ),
                ));
            }
            out.push(PredictionRow {
                episode_id: ep.value(i),
                decision_index: dec.value(i),
                method: method.value(i).to_string(),
                positive: positive.is_valid(i).then(|| positive.value(i)),
                p_positive,
                description: desc.is_valid(i).then(|| desc.value(i).to_string()),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Vec<PredictionRow> {
        vec![
            PredictionRow {
                episode_id: 3,
                decision_index: 0,
                method: "dillo".into(),
                positive: Some(true),
                p_positive: Some(0.75),
                description: Some("The arm moves left.".into()),
            },
            PredictionRow {
                episode_id: 3,
                decision_index: 1,
                method: "cap".into(),
                positive: None,
                p_positive: None,
                description: Some("The arm stops.".into()),
            },
            PredictionRow {
                episode_id: u64::MAX,
                decision_index: 7,
                method: "zs".into(),
                positive: Some(false),
                p_positive: None,
                description: None,
            },
        ]
    }

    #[test]
    fn round_trip_keeps_nulls() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/preds.parquet");
        write_predictions(&path, &rows()).unwrap();
        assert_eq!(read_predictions(&path).unwrap(), rows());
        // No temporary file left behind.
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1);
    }

    #[test]
    fn empty_table_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("empty.parquet");
        write_predictions(&path, &[]).unwrap();
        assert!(read_predictions(&path).unwrap().is_empty());
    }

    #[test]
    fn rejects_probability_outside_unit_interval() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = rows();
        r[0].p_positive = Some(1.5);
        let e = write_predictions(&dir.path().join("p.parquet"), &r).unwrap_err();
        assert!(e.to_string().contains("p_positive = 1.5"), "{e}");
    }

    fn write_batch(path: &Path, schema: SchemaRef, columns: Vec<ArrayRef>) {
        let batch = RecordBatch::try_new(schema.clone(), columns).unwrap();
        let mut w = ArrowWriter::try_new(File::create(path).unwrap(), schema, None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
    }

    #[test]
    fn missing_column_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.parquet");
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode_id", DataType::UInt64, false),
            Field::new("decision_index", DataType::UInt32, false),
        ]));
        write_batch(
            &path,
            schema,
            vec![
                Arc::new(UInt64Array::from(vec![1u64])),
                Arc::new(UInt32Array::from(vec![0u32])),
            ],
        );
        let e = read_predictions(&path).unwrap_err().to_string();
        assert!(e.contains("missing column 'method'"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.parquet");
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode_id", DataType::UInt64, false),
            Field::new("decision_index", DataType::UInt64, false),
        ]));
        write_batch(
            &path,
            schema,
            vec![
                Arc::new(UInt64Array::from(vec![1u64])),
                Arc::new(UInt64Array::from(vec![0u64])),
            ],
        );
        let e = read_predictions(&path).unwrap_err().to_string();
        assert!(
            e.contains("column 'decision_index' has type UInt64, expected uint32"),
            "{e}"
        );
    }

    #[test]
    fn not_parquet_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.parquet");
        std::fs::write(&path, b"{\"episode_id\": 1}\n").unwrap();
        let e = read_predictions(&path).unwrap_err().to_string();
        assert!(e.contains("not a readable Parquet file"), "{e}");
    }
}
