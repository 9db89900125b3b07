//! Annotating a dataset shard by shard (resumable: finished shards are skipped, but only when the
//! same teacher wrote them).
use dillo_data::annotations::{annotation_shard_path, read_annotations, write_annotations};
use dillo_data::{Annotation, AnnotationStatus, Dataset, Verdict};
use serde::Serialize;

use crate::{Teacher, TeacherError};

/// What an annotation run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AnnotateReport {
    /// Shards annotated in this run.
    pub shards_done: usize,
    /// Shards that already had annotations.
    pub shards_skipped: usize,
    /// Decision steps annotated successfully in this run.
    pub ok: usize,
    /// Decision steps whose teacher failed (recorded with status `failed`).
    pub failed: usize,
    /// Positive verdicts among the successful ones.
    pub positive: usize,
}

/// Annotate every shard of `dataset` that has no `annotations/<name>/` shard yet. `on_shard` is called
/// after each shard with (done, total) for progress reporting. A finished shard counts as done only
/// when this teacher (its [`Teacher::id`]: kind, rule, seed or model) wrote it; one written by
/// another teacher is an error naming both, so that a set never mixes labels of two teachers and
/// a run with a new teacher never reports old labels as its own.
pub fn annotate_dataset(
    dataset: &Dataset,
    teacher: &dyn Teacher,
    name: &str,
    mut on_shard: impl FnMut(usize, usize),
) -> Result<AnnotateReport, TeacherError> {
    let mut report = AnnotateReport::default();
    let shards = &dataset.info().shards;
    // One annotating run per set at a time.
    let set = dillo_data::annotations::annotation_dir(dataset, name);
    let _lock =
        dillo_data::dataset::FolderLock::acquire(&set, &set.join("_checksums/.writer.lock"))?;
    let teacher_id = teacher.id();
    for (i, shard) in shards.iter().enumerate() {
        let path = annotation_shard_path(dataset, name, shard);
        if path.is_file() {
            let written = read_annotations(&path)?;
            if let Some(other) = written.iter().find(|a| a.teacher != teacher_id) {
                return Err(TeacherError::Config(format!(
                    "{} was annotated by teacher '{}', and this run's teacher is '{teacher_id}': \
                     annotate into another set (--name), or remove annotations/{name}/ to redo it",
                    path.display(),
                    other.teacher
                )));
            }
            report.shards_skipped += 1;
            on_shard(i + 1, shards.len());
            continue;
        }
        let rows = dataset.read_shard(shard)?;
        let outputs = teacher.annotate_many(&rows);
        let annotations: Vec<Annotation> = rows
            .iter()
            .zip(outputs)
            .map(|(row, out)| match out {
                Ok(o) => {
                    report.ok += 1;
                    report.positive += o.verdict.is_positive() as usize;
                    Annotation {
                        episode_id: row.episode_id,
                        decision_index: row.decision_index,
                        description: o.description,
                        verdict: o.verdict,
                        teacher: teacher_id.clone(),
                        status: AnnotationStatus::Ok,
                        attempts: o.attempts,
                        error: String::new(),
                    }
                }
                Err(e) => {
                    report.failed += 1;
                    Annotation {
                        episode_id: row.episode_id,
                        decision_index: row.decision_index,
                        description: String::new(),
                        verdict: Verdict::Negative,
                        teacher: teacher_id.clone(),
                        status: AnnotationStatus::Failed,
                        attempts: match &e {
                            TeacherError::BadAnswer { attempts, .. } => *attempts,
                            _ => 1,
                        },
                        error: e.to_string(),
                    }
                }
            })
            .collect();
        write_annotations(&path, &annotations)?;
        report.shards_done += 1;
        on_shard(i + 1, shards.len());
    }
    Ok(report)
}
