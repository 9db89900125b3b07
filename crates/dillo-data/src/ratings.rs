//! Human ratings of descriptions and verdicts (the paper's human validation study), written by
//! `dillo review` as raters give them and read by `dillo eval human`.
//!
//! The log is append-only JSONL (`ratings.jsonl`, one [`Rating`] a line, flushed and synced before
//! the rater's page is told it was saved), so a crash loses at most the line being written. A torn
//! last line is dropped on open with a warning and never mistaken for a rating.
//! [`write_ratings_parquet`] writes the same rows as a Parquet table for pandas:
//!
//! | column | type | nullable |
//! |---|---|---|
//! | `rater` | utf8 | no |
//! | `session` | utf8 | no |
//! | `item_id` | uint32 | no |
//! | `episode_id` | uint64 | no |
//! | `decision_index` | uint32 | no |
//! | `method` | utf8 | no (hidden from the rater while rating) |
//! | `shown_positive` | bool | no (the verdict the rater judged) |
//! | `verdict_agree` | bool | no |
//! | `fact_score_mean` | float64 | yes (the description had no scored fact) |
//! | `facts` | utf8 | no (JSON list of `{slot, label, score}`) |
//! | `given_at_ms` | uint64 | no (Unix time) |
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use serde::{Deserialize, Serialize};

use crate::DataError;

/// The scores a rater may give one atomic fact of a description: wrong, partly right, right.
pub const FACT_SCORES: [f64; 3] = [0.0, 0.5, 1.0];

/// A rater's score of one atomic fact (one slot that the description's parse mentions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactScore {
    /// The slot, e.g. `robot.z`.
    pub slot: String,
    /// What the description says of it, e.g. `up`.
    pub label: String,
    /// One of [`FACT_SCORES`].
    pub score: f64,
}

/// One rating of one study item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rating {
    /// Who rated (any non-empty name without control characters).
    pub rater: String,
    /// The rating session (the study's seed and the rater's first visit), for resuming.
    pub session: String,
    /// The item of the study's sample.
    pub item_id: u32,
    pub episode_id: u64,
    pub decision_index: u32,
    /// The method that wrote the description and verdict (never shown to the rater).
    pub method: String,
    /// The verdict shown (true = positive).
    pub shown_positive: bool,
    /// Whether the rater agreed with the shown verdict.
    pub verdict_agree: bool,
    /// Scores of the description's atomic facts, in the order shown.
    pub facts: Vec<FactScore>,
    /// When the rating was given (Unix milliseconds).
    pub given_at_ms: u64,
}

impl Rating {
    /// The rater's own verdict: the shown one when they agreed, its opposite when not.
    pub fn rater_positive(&self) -> bool {
        self.shown_positive == self.verdict_agree
    }

    /// Mean of the fact scores (None when there are none).
    pub fn fact_score_mean(&self) -> Option<f64> {
        (!self.facts.is_empty())
            .then(|| self.facts.iter().map(|f| f.score).sum::<f64>() / self.facts.len() as f64)
    }

    /// Checks the fields a rater's client sends: a usable rater name and scores from
    /// [`FACT_SCORES`].
    pub fn validate(&self) -> Result<(), String> {
        validate_rater(&self.rater)?;
        for f in &self.facts {
            if !FACT_SCORES.contains(&f.score) {
                return Err(format!(
                    "fact '{}': score {} is not one of 0, 0.5, 1",
                    f.slot, f.score
                ));
            }
        }
        Ok(())
    }
}

/// A rater name: 1 to 64 characters, none of them a control character or `/`.
pub fn validate_rater(rater: &str) -> Result<(), String> {
    if rater.trim().is_empty() || rater.chars().count() > 64 {
        return Err("the rater name must have 1 to 64 characters".into());
    }
    if rater.chars().any(|c| c.is_control() || c == '/') {
        return Err("the rater name holds a control character or '/'".into());
    }
    Ok(())
}

fn log_err(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Shard {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Reads a ratings log. A last line without its newline (a write cut by a crash) is reported
/// through `on_torn` and left out; any other line that does not parse is an error naming it.
pub fn read_ratings_log(
    path: &Path,
    mut on_torn: impl FnMut(&str),
) -> Result<Vec<Rating>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut reader = BufReader::new(file);
    let mut out = Vec::new();
    let mut line = String::new();
    let mut number = 0;
    loop {
        line.clear();
        let n = reader
            .read_line(&mut line)
            .map_err(|e| DataError::io(path, e))?;
        if n == 0 {
            break;
        }
        number += 1;
        if !line.ends_with('\n') {
            on_torn(&line);
            break;
        }
        if line.trim().is_empty() {
            continue;
        }
        let r: Rating = serde_json::from_str(&line)
            .map_err(|e| log_err(path, format!("line {number} is not a rating: {e}")))?;
        out.push(r);
    }
    Ok(out)
}

/// The append-only ratings log of a study.
pub struct RatingLog {
    path: PathBuf,
    file: File,
    ratings: Vec<Rating>,
}

impl RatingLog {
    /// Opens (or creates) the log at `path`. A torn last line is cut off the file (with a warning
    /// on standard error), so that the next rating starts on a line of its own.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
        let mut torn_len = None;
        let ratings = if path.is_file() {
            read_ratings_log(path, |t| torn_len = Some(t.len()))?
        } else {
            Vec::new()
        };
        if let Some(cut) = torn_len {
            let len = std::fs::metadata(path)
                .map_err(|e| DataError::io(path, e))?
                .len();
            eprintln!(
                "warning: {}: dropping a torn last line ({cut} bytes) left by an interrupted write",
                path.display()
            );
            let f = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(|e| DataError::io(path, e))?;
            f.set_len(len - cut as u64)
                .map_err(|e| DataError::io(path, e))?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| DataError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            ratings,
        })
    }

    /// Every rating so far, in the order given.
    pub fn ratings(&self) -> &[Rating] {
        &self.ratings
    }

    /// The log's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one rating and syncs it to disk before returning.
    pub fn append(&mut self, rating: Rating) -> Result<(), DataError> {
        let mut line = serde_json::to_string(&rating).expect("a rating serialises");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.sync_data())
            .map_err(|e| DataError::io(&self.path, e))?;
        self.ratings.push(rating);
        Ok(())
    }
}

/// The ratings table's schema (see the module documentation).
pub fn ratings_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("rater", DataType::Utf8, false),
        Field::new("session", DataType::Utf8, false),
        Field::new("item_id", DataType::UInt32, false),
        Field::new("episode_id", DataType::UInt64, false),
        Field::new("decision_index", DataType::UInt32, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("shown_positive", DataType::Boolean, false),
        Field::new("verdict_agree", DataType::Boolean, false),
        Field::new("fact_score_mean", DataType::Float64, true),
        Field::new("facts", DataType::Utf8, false),
        Field::new("given_at_ms", DataType::UInt64, false),
    ]))
}

/// Writes the ratings as a Parquet table, atomically.
pub fn write_ratings_parquet(path: &Path, rows: &[Rating]) -> Result<(), DataError> {
    let strings = |f: &dyn Fn(&Rating) -> String| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let columns: Vec<ArrayRef> = vec![
        strings(&|r| r.rater.clone()),
        strings(&|r| r.session.clone()),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.item_id),
        )),
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|r| r.episode_id),
        )),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.decision_index),
        )),
        strings(&|r| r.method.clone()),
        Arc::new(BooleanArray::from(
            rows.iter().map(|r| r.shown_positive).collect::<Vec<_>>(),
        )),
        Arc::new(BooleanArray::from(
            rows.iter().map(|r| r.verdict_agree).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            rows.iter().map(Rating::fact_score_mean).collect::<Vec<_>>(),
        )),
        strings(&|r| serde_json::to_string(&r.facts).expect("facts serialise")),
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|r| r.given_at_ms),
        )),
    ];
    let batch = RecordBatch::try_new(ratings_schema(), columns)
        .map_err(|e| log_err(path, e.to_string()))?;
    let mut bytes = Vec::new();
    let mut w = ArrowWriter::try_new(&mut bytes, batch.schema(), None)
        .map_err(|e| log_err(path, e.to_string()))?;
    w.write(&batch).map_err(|e| log_err(path, e.to_string()))?;
    w.close().map_err(|e| log_err(path, e.to_string()))?;
    crate::dataset::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rating(rater: &str, item: u32, agree: bool) -> Rating {
        Rating {
            rater: rater.into(),
            session: "s".into(),
            item_id: item,
            episode_id: 3,
            decision_index: item,
            method: "dillo".into(),
            shown_positive: true,
            verdict_agree: agree,
            facts: vec![FactScore {
                slot: "robot.z".into(),
                label: "up".into(),
                score: 0.5,
            }],
            given_at_ms: 1,
        }
    }

    #[test]
    fn the_log_keeps_every_rating_across_reopen_and_drops_a_torn_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("study/ratings.jsonl");
        let mut log = RatingLog::open(&path).unwrap();
        log.append(rating("ann", 0, true)).unwrap();
        log.append(rating("ann", 1, false)).unwrap();
        drop(log);
        // A crash in the middle of the third line.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"rater":"ann","sess"#).unwrap();
        drop(f);
        let mut log = RatingLog::open(&path).unwrap();
        assert_eq!(log.ratings().len(), 2);
        log.append(rating("bob", 0, true)).unwrap();
        drop(log);
        let back = read_ratings_log(&path, |_| panic!("no torn line now")).unwrap();
        assert_eq!(
            back,
            vec![
                rating("ann", 0, true),
                rating("ann", 1, false),
                rating("bob", 0, true)
            ]
        );
    }

    #[test]
    fn a_corrupt_line_in_the_middle_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ratings.jsonl");
        let good = serde_json::to_string(&rating("ann", 0, true)).unwrap();
        std::fs::write(&path, format!("{good}\nnot json\n{good}\n")).unwrap();
        let e = read_ratings_log(&path, |_| {}).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut r = rating("ann", 0, true);
        assert!(r.validate().is_ok());
        r.facts[0].score = 0.7;
        assert!(r.validate().unwrap_err().contains("robot.z"));
        r.facts[0].score = 1.0;
        r.rater = "a/b".into();
        assert!(r.validate().is_err());
        r.rater = " ".into();
        assert!(r.validate().is_err());
    }

    #[test]
    fn the_rater_verdict_follows_agreement() {
        let mut r = rating("ann", 0, true);
        assert!(r.rater_positive());
        r.verdict_agree = false;
        assert!(!r.rater_positive());
        r.shown_positive = false;
        assert!(r.rater_positive());
    }

    #[test]
    fn the_parquet_table_has_one_row_per_rating() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ratings.parquet");
        write_ratings_parquet(&path, &[rating("ann", 0, true), rating("bob", 0, false)]).unwrap();
        let file = File::open(&path).unwrap();
        let reader =
            parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
        assert_eq!(reader.schema().fields().len(), 11);
        let rows: usize = reader.build().unwrap().map(|b| b.unwrap().num_rows()).sum();
        assert_eq!(rows, 2);
    }
}
