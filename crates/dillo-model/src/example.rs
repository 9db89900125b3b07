//! Training examples: a decision step joined with its teacher annotation.
use dillo_data::annotations::load_annotations;
use dillo_data::{AnnotationStatus, Dataset, Split, Splits};
use serde::{Deserialize, Serialize};

use crate::Result;

/// One distillation tuple `(z_t, a_{t:t+k}, d_T, c_T)` and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Example {
    pub task: String,
    pub latent: Vec<f32>,
    pub chunk: Vec<f32>,
    pub description: String,
    /// Teacher verdict: true = Positive.
    pub positive: bool,
    pub episode_id: u64,
    pub decision_index: u32,
}

/// Load the examples of one split: rows with an `ok` annotation of the named set. Uses
/// `meta/splits.json` when present, else every row is train.
pub fn load_examples(dataset: &Dataset, annotations: &str, split: Split) -> Result<Vec<Example>> {
    let rows = dataset.read_all()?;
    let ann = load_annotations(dataset, annotations)?;
    let test = Splits::test_episodes_of(dataset, split)?;
    Ok(rows
        .into_iter()
        .filter(|r| (split == Split::Test) == test.contains(&r.episode_id))
        .filter_map(|r| {
            let a = ann.get(&(r.episode_id, r.decision_index))?;
            (a.status == AnnotationStatus::Ok).then(|| Example {
                task: r.task,
                latent: r.latent,
                chunk: r.chunk,
                description: a.description.clone(),
                positive: a.verdict.is_positive(),
                episode_id: r.episode_id,
                decision_index: r.decision_index,
            })
        })
        .collect())
}
