//! Candidate groups: every labelled decision step with all N candidate chunks and the
//! counterfactual teacher's numbers for each, one row per candidate.
//!
//! A groups folder holds `meta/info.json` ([`GroupsInfo`]: format, dimensions, the labelling
//! configuration, this table's columns) and `groups/unit-NNNNN.parquet`, one file per unit of
//! episodes, written atomically. Columns (none nullable except `mean_steps_to_success`):
//!
//! | column | type | meaning |
//! |---|---|---|
//! | `group_id` | uint64 | `episode_id << 16 \| decision_index`: one id per state |
//! | `episode_id` | uint64 | episode index of the labelling run |
//! | `decision_index` | uint32 | decision within the episode |
//! | `env_step` | uint32 | environment step at the decision |
//! | `task` | utf8 | task name |
//! | `variant_index` | uint32 | the task variant |
//! | `candidate` | uint32 | 0..N; 0 is the chunk the base policy executed |
//! | `latent` | fixed_size_list<float32> | z_t (the same for every candidate of a group) |
//! | `chunk` | fixed_size_list<float32> | the candidate, `k x action_dim` flattened |
//! | `successes` | uint32 | finishes that succeeded |
//! | `finishes` | uint32 | finishes run (M) |
//! | `q` | float64 | successes / finishes |
//! | `mean_steps_to_success` | float64, nullable | over the successful finishes |
//! | `positive` | bool | the verdict rule's label in the group |
//!
//! `pd.read_parquet("DIR/groups")` reads the whole table. Each unit's SHA-256 is kept in
//! `meta/checksums/unit-NNNNN.sha256` (written before the unit itself, so a unit is never present
//! without it) and checked on every read: a changed byte names the unit and both checksums.
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, UInt32Type, UInt64Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch,
    StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use serde::{Deserialize, Serialize};

use crate::dataset::write_atomic;
use crate::DataError;

/// Format tag of a groups folder.
pub const GROUPS_FORMAT: &str = "dillo-groups/1";

/// One candidate of one labelled state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateRow {
    pub episode_id: u64,
    pub decision_index: u32,
    pub env_step: u32,
    pub task: String,
    pub variant_index: u32,
    pub candidate: u32,
    pub latent: Vec<f32>,
    pub chunk: Vec<f32>,
    pub successes: u32,
    pub finishes: u32,
    pub q: f64,
    pub mean_steps_to_success: Option<f64>,
    pub positive: bool,
}

impl CandidateRow {
    /// The id of this row's state: `episode_id << 16 | decision_index`.
    pub fn group_id(&self) -> u64 {
        (self.episode_id << 16) | self.decision_index as u64
    }
}

/// `meta/info.json` of a groups folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupsInfo {
    /// [`GROUPS_FORMAT`].
    pub format: String,
    /// Task name.
    pub task: String,
    /// D_z.
    pub latent_dim: usize,
    /// `k x action_dim`.
    pub chunk_dim: usize,
    /// Units of the run (episodes are split into units of `episodes_per_unit`).
    pub units: usize,
    /// Episodes per unit.
    pub episodes_per_unit: usize,
    /// How the labels were made (the teacher's configuration, the policy, the variants); a run
    /// resumed or sharded into this folder must carry the same value.
    pub config: serde_json::Value,
    /// The table's columns and what each means.
    pub columns: Vec<(String, String)>,
}

/// The documented columns (name, meaning), as `meta/info.json` lists them.
pub fn documented_columns() -> Vec<(String, String)> {
    [
        (
            "group_id",
            "uint64: episode_id << 16 | decision_index (one id per state)",
        ),
        ("episode_id", "uint64: episode index of the labelling run"),
        ("decision_index", "uint32: decision within the episode"),
        ("env_step", "uint32: environment step at the decision"),
        ("task", "utf8: task name"),
        ("variant_index", "uint32: task variant"),
        (
            "candidate",
            "uint32: 0..N; 0 is the chunk the base policy executed",
        ),
        ("latent", "fixed_size_list<float32>: z_t"),
        (
            "chunk",
            "fixed_size_list<float32>: the candidate chunk, k x action_dim flattened",
        ),
        (
            "successes",
            "uint32: base-policy finishes that reached success",
        ),
        ("finishes", "uint32: finishes run (M)"),
        (
            "q",
            "float64: successes / finishes, the Monte-Carlo Q(s, a) under the base policy",
        ),
        (
            "mean_steps_to_success",
            "float64 or null: steps from the decision to success",
        ),
        (
            "positive",
            "bool: the verdict rule's label within the group",
        ),
    ]
    .into_iter()
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .collect()
}

fn schema(latent: usize, chunk: usize) -> SchemaRef {
    let f = |name: &str, dt: DataType| Field::new(name, dt, false);
    let fsl = |n: usize| {
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, false)),
            n as i32,
        )
    };
    Arc::new(Schema::new(vec![
        f("group_id", DataType::UInt64),
        f("episode_id", DataType::UInt64),
        f("decision_index", DataType::UInt32),
        f("env_step", DataType::UInt32),
        f("task", DataType::Utf8),
        f("variant_index", DataType::UInt32),
        f("candidate", DataType::UInt32),
        f("latent", fsl(latent)),
        f("chunk", fsl(chunk)),
        f("successes", DataType::UInt32),
        f("finishes", DataType::UInt32),
        f("q", DataType::Float64),
        Field::new("mean_steps_to_success", DataType::Float64, true),
        f("positive", DataType::Boolean),
    ]))
}

fn err(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Shard {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// A groups folder being written or read.
#[derive(Debug, Clone)]
pub struct GroupsDir {
    root: PathBuf,
    info: GroupsInfo,
}

impl GroupsDir {
    /// Create the folder, or reopen it when its `meta/info.json` matches `info` exactly (a resumed
    /// or sharded run); a different configuration is refused, naming the folder.
    pub fn create_or_resume(root: &Path, info: GroupsInfo) -> Result<Self, DataError> {
        let meta = root.join(crate::dataset::INFO_FILE);
        if meta.is_file() {
            let old = Self::open(root)?;
            if old.info != info {
                return Err(err(
                    &meta,
                    "this folder holds groups labelled with another configuration; \
                     use a new --out or the same settings",
                ));
            }
            return Ok(old);
        }
        std::fs::create_dir_all(root.join("groups")).map_err(|e| DataError::io(root, e))?;
        let json = serde_json::to_vec_pretty(&info).expect("info serialises");
        std::fs::create_dir_all(root.join("meta")).map_err(|e| DataError::io(root, e))?;
        write_atomic(&meta, &json)?;
        Ok(Self {
            root: root.to_path_buf(),
            info,
        })
    }

    /// Open an existing groups folder (its `meta/info.json` checked).
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let meta = root.join(crate::dataset::INFO_FILE);
        let bytes = std::fs::read(&meta).map_err(|e| DataError::io(&meta, e))?;
        let info: GroupsInfo = serde_json::from_slice(&bytes)
            .map_err(|e| err(&meta, format!("not a groups info file: {e}")))?;
        if info.format != GROUPS_FORMAT {
            return Err(err(
                &meta,
                format!("format '{}', expected '{GROUPS_FORMAT}'", info.format),
            ));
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

    /// Its `meta/info.json`.
    pub fn info(&self) -> &GroupsInfo {
        &self.info
    }

    /// Where unit `unit` is stored.
    pub fn unit_path(&self, unit: usize) -> PathBuf {
        self.root.join(format!("groups/unit-{unit:05}.parquet"))
    }

    /// Where unit `unit`'s SHA-256 is kept.
    pub fn checksum_path(&self, unit: usize) -> PathBuf {
        self.root
            .join(format!("meta/checksums/unit-{unit:05}.sha256"))
    }

    /// Units already written.
    pub fn done_units(&self) -> Vec<usize> {
        (0..self.info.units)
            .filter(|&u| self.unit_path(u).is_file())
            .collect()
    }

    /// Write one unit's rows atomically (every row's sizes and q checked first).
    pub fn write_unit(&self, unit: usize, rows: &[CandidateRow]) -> Result<(), DataError> {
        let path = self.unit_path(unit);
        if unit >= self.info.units {
            return Err(err(&path, format!("unit {unit} of {}", self.info.units)));
        }
        let (dz, da) = (self.info.latent_dim, self.info.chunk_dim);
        for r in rows {
            if r.latent.len() != dz || r.chunk.len() != da {
                return Err(err(
                    &path,
                    format!(
                        "episode {} decision {}: latent {} / chunk {} values, expected {dz} / {da}",
                        r.episode_id,
                        r.decision_index,
                        r.latent.len(),
                        r.chunk.len()
                    ),
                ));
            }
            if !(r.q.is_finite() && (0.0..=1.0).contains(&r.q)) || r.successes > r.finishes {
                return Err(err(
                    &path,
                    format!("episode {}: q = {} out of range", r.episode_id, r.q),
                ));
            }
        }
        let fsl = |values: Vec<f32>, n: usize| -> ArrayRef {
            let field = Arc::new(Field::new("item", DataType::Float32, false));
            Arc::new(FixedSizeListArray::new(
                field,
                n as i32,
                Arc::new(Float32Array::from(values)),
                None,
            ))
        };
        let columns: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from_iter_values(
                rows.iter().map(|r| r.group_id()),
            )),
            Arc::new(UInt64Array::from_iter_values(
                rows.iter().map(|r| r.episode_id),
            )),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.decision_index),
            )),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.env_step),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.task.as_str()),
            )),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.variant_index),
            )),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.candidate),
            )),
            fsl(
                rows.iter().flat_map(|r| r.latent.iter().copied()).collect(),
                dz,
            ),
            fsl(
                rows.iter().flat_map(|r| r.chunk.iter().copied()).collect(),
                da,
            ),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.successes),
            )),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.finishes),
            )),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.q))),
            Arc::new(Float64Array::from(
                rows.iter()
                    .map(|r| r.mean_steps_to_success)
                    .collect::<Vec<_>>(),
            )),
            Arc::new(BooleanArray::from(
                rows.iter().map(|r| r.positive).collect::<Vec<_>>(),
            )),
        ];
        let batch =
            RecordBatch::try_new(schema(dz, da), columns).map_err(|e| err(&path, e.to_string()))?;
        let mut bytes = Vec::new();
        {
            let mut w = ArrowWriter::try_new(&mut bytes, batch.schema(), None)
                .map_err(|e| err(&path, e.to_string()))?;
            w.write(&batch).map_err(|e| err(&path, e.to_string()))?;
            w.close().map_err(|e| err(&path, e.to_string()))?;
        }
        crate::checksum::record(
            &self.checksum_path(unit),
            &crate::checksum::sha256_hex(&bytes),
        )?;
        write_atomic(&path, &bytes)
    }

    /// Read one unit, checking every column's presence and type and the rows' sizes.
    pub fn read_unit(&self, unit: usize) -> Result<Vec<CandidateRow>, DataError> {
        crate::checksum::verify(&self.unit_path(unit), &self.checksum_path(unit))?;
        read_unit_file(
            &self.unit_path(unit),
            self.info.latent_dim,
            self.info.chunk_dim,
        )
    }

    /// Every row of every unit, in unit order; an unfinished run is refused (naming a missing unit).
    pub fn read_all(&self) -> Result<Vec<CandidateRow>, DataError> {
        let mut out = Vec::new();
        for u in 0..self.info.units {
            let p = self.unit_path(u);
            if !p.is_file() {
                return Err(err(
                    &p,
                    format!(
                        "unit {u} of {} is missing: the labelling run has not finished \
                         (run it again, or run the missing shard)",
                        self.info.units
                    ),
                ));
            }
            out.extend(self.read_unit(u)?);
        }
        Ok(out)
    }
}

fn read_unit_file(path: &Path, dz: usize, da: usize) -> Result<Vec<CandidateRow>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| err(path, format!("not a readable Parquet file: {e}")))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| err(path, e.to_string()))?;
        if batch.schema().fields() != schema(dz, da).fields() {
            return Err(err(
                path,
                "columns or types differ from the groups table's schema",
            ));
        }
        let c = |i: usize| batch.column(i);
        let u64c = |i| c(i).as_primitive::<UInt64Type>().clone();
        let u32c = |i| c(i).as_primitive::<UInt32Type>().clone();
        let (ep, dec, step, var, cand) = (u64c(1), u32c(2), u32c(3), u32c(5), u32c(6));
        let task = c(4).as_string::<i32>().clone();
        let flat = |i: usize| -> Vec<f32> {
            c(i).as_fixed_size_list()
                .values()
                .as_primitive::<Float32Type>()
                .values()
                .to_vec()
        };
        let (lat, chk) = (flat(7), flat(8));
        let (succ, fin) = (u32c(9), u32c(10));
        let q = c(11).as_primitive::<Float64Type>().clone();
        let steps = c(12).as_primitive::<Float64Type>().clone();
        let pos = c(13).as_boolean().clone();
        for i in 0..batch.num_rows() {
            let row = CandidateRow {
                episode_id: ep.value(i),
                decision_index: dec.value(i),
                env_step: step.value(i),
                task: task.value(i).to_string(),
                variant_index: var.value(i),
                candidate: cand.value(i),
                latent: lat[i * dz..(i + 1) * dz].to_vec(),
                chunk: chk[i * da..(i + 1) * da].to_vec(),
                successes: succ.value(i),
                finishes: fin.value(i),
                q: q.value(i),
                mean_steps_to_success: steps.is_valid(i).then(|| steps.value(i)),
                positive: pos.value(i),
            };
            if !(row.q.is_finite() && (0.0..=1.0).contains(&row.q))
                || row.successes > row.finishes
                || row.latent.iter().chain(&row.chunk).any(|v| !v.is_finite())
            {
                return Err(err(
                    path,
                    format!("row {i}: q, counts or values out of range (corrupt file?)"),
                ));
            }
            out.push(row);
        }
    }
    Ok(out)
}

/// Rows grouped by state, in order of first appearance (each group's candidates in order).
pub fn by_group(rows: &[CandidateRow]) -> Vec<Vec<&CandidateRow>> {
    let mut index = std::collections::HashMap::new();
    let mut out: Vec<Vec<&CandidateRow>> = Vec::new();
    for r in rows {
        let g = *index.entry(r.group_id()).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[g].push(r);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(units: usize) -> GroupsInfo {
        GroupsInfo {
            format: GROUPS_FORMAT.into(),
            task: "t".into(),
            latent_dim: 2,
            chunk_dim: 3,
            units,
            episodes_per_unit: 1,
            config: serde_json::json!({"n": 2}),
            columns: documented_columns(),
        }
    }

    fn row(ep: u64, cand: u32, q: f64) -> CandidateRow {
        CandidateRow {
            episode_id: ep,
            decision_index: 4,
            env_step: 20,
            task: "t".into(),
            variant_index: 1,
            candidate: cand,
            latent: vec![0.5, -1.0],
            chunk: vec![0.1, 0.2, 0.3],
            successes: (q * 2.0) as u32,
            finishes: 2,
            q,
            mean_steps_to_success: (q > 0.0).then_some(33.0),
            positive: q > 0.5,
        }
    }

    #[test]
    fn units_round_trip_and_an_unfinished_run_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let g = GroupsDir::create_or_resume(dir.path(), info(2)).unwrap();
        let rows = vec![row(0, 0, 0.0), row(0, 1, 1.0)];
        g.write_unit(0, &rows).unwrap();
        assert_eq!(g.read_unit(0).unwrap(), rows);
        assert_eq!(g.done_units(), vec![0]);
        assert!(g
            .read_all()
            .unwrap_err()
            .to_string()
            .contains("unit 1 of 2 is missing"));
        g.write_unit(1, &[row(1, 0, 0.5)]).unwrap();
        assert_eq!(g.read_all().unwrap().len(), 3);
        assert_eq!(by_group(&g.read_all().unwrap()).len(), 2);
        // another configuration in the same folder is refused
        let mut other = info(2);
        other.config = serde_json::json!({"n": 3});
        assert!(GroupsDir::create_or_resume(dir.path(), other).is_err());
        assert!(GroupsDir::create_or_resume(dir.path(), info(2)).is_ok());
    }

    #[test]
    fn a_changed_byte_in_a_unit_is_caught_by_its_checksum() {
        let dir = tempfile::tempdir().unwrap();
        let g = GroupsDir::create_or_resume(dir.path(), info(1)).unwrap();
        g.write_unit(0, &[row(0, 0, 0.0), row(0, 1, 1.0)]).unwrap();
        assert_eq!(
            std::fs::read_to_string(g.checksum_path(0)).unwrap().len(),
            64
        );
        let path = g.unit_path(0);
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x01;
        std::fs::write(&path, bytes).unwrap();
        let e = g.read_unit(0).unwrap_err().to_string();
        assert!(
            e.contains("checksum mismatch") && e.contains("unit-00000"),
            "{e}"
        );
        // A folder from before checksums (none kept) still reads.
        std::fs::remove_file(g.checksum_path(0)).unwrap();
        g.write_unit(0, &[row(0, 0, 0.0)]).unwrap();
        std::fs::remove_file(g.checksum_path(0)).unwrap();
        assert_eq!(g.read_unit(0).unwrap().len(), 1);
    }

    #[test]
    fn bad_rows_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let g = GroupsDir::create_or_resume(dir.path(), info(1)).unwrap();
        let mut r = row(0, 0, 0.0);
        r.q = f64::NAN;
        assert!(g.write_unit(0, &[r]).is_err());
        let mut r = row(0, 0, 0.0);
        r.chunk.push(1.0);
        assert!(g.write_unit(0, &[r]).is_err());
        std::fs::write(g.unit_path(0), b"not parquet").unwrap();
        assert!(g.read_unit(0).is_err());
    }
}
