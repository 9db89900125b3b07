//! Task variants: the random vector a MetaWorld task is reset with (object and goal placement).
//!
//! [`TaskVariant::mt1`] reproduces MetaWorld's MT1 benchmark exactly: `MT1(task, seed)` seeds NumPy's
//! legacy generator, then resets a throw-away environment 50 times; every reset runs the task's
//! `reset_model` twice, and each run draws a vector (redrawing while the object starts within 0.15 m of
//! the goal for soccer and sweep-into). The 50 last-drawn vectors are the task variants.
use serde::{Deserialize, Serialize};

use crate::mt19937::Mt19937;
use crate::{SimError, Task};

/// Number of variants in an MT1 benchmark.
pub const MT1_VARIANTS: usize = 50;

/// One placement of a task's object and goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskVariant {
    /// Index within its benchmark list (e.g. 0..50 for MT1).
    pub index: usize,
    /// The seed the list was drawn with, if it came from a seeded sampler.
    pub seed: Option<u64>,
    /// The reset vector: object xyz (drawer: the drawer's body position), then goal xyz for soccer
    /// and sweep-into (sweep-into ignores its goal part: the hole is fixed).
    pub params: Vec<f64>,
}

impl TaskVariant {
    /// A variant from an explicit reset vector (as in the parity fixture's `EP` lines).
    pub fn from_params(index: usize, params: Vec<f64>) -> Self {
        Self {
            index,
            seed: None,
            params,
        }
    }

    /// Variant `index` of `MT1(task, seed)`, exactly as Python MetaWorld 3.1.1 draws it.
    pub fn mt1(task: Task, seed: u32, index: usize) -> Result<Self, SimError> {
        if index >= MT1_VARIANTS {
            return Err(SimError::InvalidVariant(format!(
                "MT1 has {MT1_VARIANTS} variants, index {index} is out of range"
            )));
        }
        Ok(Self::mt1_all(task, seed).swap_remove(index))
    }

    /// All 50 variants of `MT1(task, seed)`.
    pub fn mt1_all(task: Task, seed: u32) -> Vec<Self> {
        let mut rng = Mt19937::new(seed);
        let (low, high) = task.reset_space();
        let draw_once = |rng: &mut Mt19937| loop {
            let v = rng.uniform(&low, &high);
            if task.accepts_reset_vector(&v) {
                break v;
            }
        };
        (0..MT1_VARIANTS)
            .map(|index| {
                let _first_reset_model = draw_once(&mut rng);
                let params = draw_once(&mut rng);
                Self {
                    index,
                    seed: Some(seed as u64),
                    params,
                }
            })
            .collect()
    }

    /// Check the vector's length and values for `task`.
    pub fn validate(&self, task: Task) -> Result<(), SimError> {
        let want = task.reset_space().0.len();
        if self.params.len() != want {
            return Err(SimError::InvalidVariant(format!(
                "{} needs a reset vector of {want} values, got {}",
                task.name(),
                self.params.len()
            )));
        }
        if self.params.iter().any(|v| !v.is_finite()) {
            return Err(SimError::InvalidVariant(format!(
                "reset vector has non-finite values: {:?}",
                self.params
            )));
        }
        if !task.accepts_reset_vector(&self.params) {
            return Err(SimError::InvalidVariant(format!(
                "{}: the object starts within 0.15 m of the goal ({:?}); MetaWorld would redraw it",
                task.name(),
                self.params
            )));
        }
        Ok(())
    }
}
