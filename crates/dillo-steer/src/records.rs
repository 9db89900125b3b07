//! Decision records: one JSON line per steering decision, written to a temporary file and renamed into
//! place when complete, so a reader never sees a half-written file.
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use dillo_sim::{step_chunk, Env, Reset, TaskVariant};
use serde::{Deserialize, Serialize};

use crate::{Decision, SteerError};

/// One decision of one episode, with where it happened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// Episode index (0-based; both arms of a pair share it).
    pub episode: usize,
    /// The arm that made the decision (`steered`; the base arm executes its first proposal and makes no
    /// judged decisions).
    pub arm: String,
    /// Environment step at which the decision was made.
    pub step: usize,
    /// The observation the decision was made from, so that a replay can check it is in the same
    /// state (empty in records written before it was kept).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obs: Vec<f64>,
    /// The decision: candidates (round, chunk, p_positive, positive, description), chosen index,
    /// fallback, deadline, latencies.
    #[serde(flatten)]
    pub decision: Decision,
}

/// Writes [`DecisionRecord`]s as JSONL to `<path>.tmp.<pid>`; [`RecordWriter::finish`] renames it to
/// `path`. Dropped without `finish`, the temporary file is removed and `path` is left untouched.
pub struct RecordWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    written: usize,
}

impl RecordWriter {
    /// Opens the temporary file next to `path` (parent folders are created).
    pub fn create(path: &Path) -> Result<Self, SteerError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| SteerError::io(dir, e))?;
        }
        if path.file_name().is_none() {
            return Err(SteerError::Config(format!(
                "{} is not a file path",
                path.display()
            )));
        }
        let tmp = dillo_sim::atomic::temporary_sibling(path);
        let f = File::create(&tmp).map_err(|e| SteerError::io(&tmp, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            out: Some(BufWriter::new(f)),
            written: 0,
        })
    }

    /// Appends one record.
    pub fn write(&mut self, r: &DecisionRecord) -> Result<(), SteerError> {
        let out = self.out.as_mut().expect("open until finish");
        serde_json::to_writer(&mut *out, r).map_err(|e| SteerError::io(&self.tmp, e.into()))?;
        out.write_all(b"\n")
            .map_err(|e| SteerError::io(&self.tmp, e))?;
        self.written += 1;
        Ok(())
    }

    /// Records written so far.
    pub fn written(&self) -> usize {
        self.written
    }

    /// Flushes, syncs and renames the file into place; returns the number of records.
    pub fn finish(mut self) -> Result<usize, SteerError> {
        let out = self.out.take().expect("open until finish");
        let f = out
            .into_inner()
            .map_err(|e| SteerError::io(&self.tmp, e.into_error()))?;
        f.sync_all().map_err(|e| SteerError::io(&self.tmp, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| SteerError::io(&self.path, e))?;
        Ok(self.written)
    }
}

impl Drop for RecordWriter {
    fn drop(&mut self) {
        if self.out.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Reads a JSONL file written by [`RecordWriter`]; a malformed line is an error naming it.
pub fn read_records(path: &Path) -> Result<Vec<DecisionRecord>, SteerError> {
    let f = File::open(path).map_err(|e| SteerError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| SteerError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).map_err(|e| SteerError::Record {
            path: path.to_path_buf(),
            line: i + 1,
            message: e.to_string(),
        })?);
    }
    Ok(out)
}

/// Replay one steered episode from its records (in decision order) on `env`, reset to `variant`:
/// before each decision, check that the simulator is where the record says (its step, and its
/// observation when the record keeps one; a wrong variant list can meet every step and still be
/// elsewhere), call `at_decision(i, record, env)`, then execute the chosen chunk as the
/// evaluation did ([`step_chunk`], the episode over at success or at its end). Returns whether the
/// task succeeded.
pub fn replay_steered<E, X>(
    env: &mut E,
    variant: &TaskVariant,
    records: &[DecisionRecord],
    mut at_decision: impl FnMut(usize, &DecisionRecord, &mut E) -> Result<(), X>,
) -> Result<bool, X>
where
    E: Env,
    X: From<SteerError>,
{
    let sim = |e: dillo_sim::SimError| SteerError::Config(e.to_string());
    let mut obs = env.reset(&Reset::variant(variant)).map_err(sim)?;
    let action_dim = env.spec().action_dim;
    for (i, rec) in records.iter().enumerate() {
        let now = env.privileged_state().map_err(sim)?.step;
        if now != rec.step || (!rec.obs.is_empty() && rec.obs != obs) {
            return Err(SteerError::Config(format!(
                "the steered episode does not replay: the decision at step {} was made from another state than the simulator's at step {now} (wrong task, variant seed or episode?)",
                rec.step
            ))
            .into());
        }
        at_decision(i, rec, env)?;
        let end = step_chunk(env, rec.decision.chunk(), action_dim, usize::MAX).map_err(sim)?;
        if end.success || end.ended {
            // The evaluation stops an episode here; a record after it cannot come from this run.
            if i + 1 < records.len() {
                return Err(SteerError::Config(format!(
                    "the steered episode does not replay: it ends at step {} and records {} more decisions",
                    now + end.steps,
                    records.len() - i - 1
                ))
                .into());
            }
            return Ok(end.success);
        }
        obs = end.obs;
    }
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CandidateRecord;

    fn record(episode: usize, description: Option<&str>) -> DecisionRecord {
        DecisionRecord {
            episode,
            arm: "steered".into(),
            step: 5 * episode,
            obs: vec![0.5, -0.25],
            decision: Decision {
                chosen: 1,
                fallback: false,
                deadline_missed: false,
                refused: 1,
                rounds: 1,
                candidates: vec![
                    CandidateRecord {
                        round: 0,
                        chunk: vec![0.25, -1.0],
                        p_positive: 0.125,
                        positive: false,
                        description: None,
                    },
                    CandidateRecord {
                        round: 0,
                        chunk: vec![0.5, 1.0],
                        p_positive: 0.75,
                        positive: true,
                        description: description.map(String::from),
                    },
                ],
                policy_ms: 0.5,
                judge_ms: 1.5,
                describe_ms: description.map(|_| 2.0),
            },
        }
    }

    #[test]
    fn records_round_trip_and_appear_only_when_finished() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/records.jsonl");
        let mut w = RecordWriter::create(&path).unwrap();
        let recs = vec![record(0, None), record(1, Some("the arm moves left"))];
        for r in &recs {
            w.write(r).unwrap();
        }
        assert!(!path.exists(), "the file appears only when finished");
        assert_eq!(w.finish().unwrap(), 2);
        assert_eq!(read_records(&path).unwrap(), recs);
        // no temporary file is left behind
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        // the flattened layout: decision fields at the top level
        let first = std::fs::read_to_string(&path).unwrap();
        let v: serde_json::Value = serde_json::from_str(first.lines().next().unwrap()).unwrap();
        for k in ["episode", "arm", "step", "candidates", "chosen", "fallback"] {
            assert!(v.get(k).is_some(), "{k} missing");
        }
        assert!(v["candidates"][1].get("description").is_none());
    }

    #[test]
    fn an_unfinished_writer_leaves_nothing_and_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.jsonl");
        {
            let mut w = RecordWriter::create(&path).unwrap();
            w.write(&record(0, None)).unwrap();
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        std::fs::write(&path, "{\"episode\": 0}\n").unwrap();
        let e = read_records(&path).unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
    }
}
