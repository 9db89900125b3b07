//! Input normalisation of latents and chunks, computed from the training split and stored with the
//! student.
use serde::{Deserialize, Serialize};

use crate::example::Example;
use crate::{ModelError, Result};

/// Per-dimension mean and standard deviation of z and of the flattened chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub latent_mean: Vec<f32>,
    pub latent_std: Vec<f32>,
    pub chunk_mean: Vec<f32>,
    pub chunk_std: Vec<f32>,
}

fn mean_std(rows: &[&[f32]], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0f64; dim];
    for r in rows {
        for (m, v) in mean.iter_mut().zip(r.iter()) {
            *m += *v as f64 / n;
        }
    }
    let mut var = vec![0f64; dim];
    for r in rows {
        for i in 0..dim {
            var[i] += (r[i] as f64 - mean[i]).powi(2) / n;
        }
    }
    // A floor keeps constant dimensions finite after normalisation.
    let std = var.iter().map(|v| (v.sqrt() as f32).max(1e-3)).collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

impl Normalizer {
    /// Statistics of the training examples.
    pub fn fit(examples: &[Example]) -> Result<Self> {
        let z: Vec<&[f32]> = examples.iter().map(|e| e.latent.as_slice()).collect();
        let a: Vec<&[f32]> = examples.iter().map(|e| e.chunk.as_slice()).collect();
        Self::fit_rows(&z, &a)
    }

    /// Statistics of latent rows and chunk rows (one latent may stand for several chunks).
    pub fn fit_rows(latents: &[&[f32]], chunks: &[&[f32]]) -> Result<Self> {
        let (Some(z0), Some(a0)) = (latents.first(), chunks.first()) else {
            return Err(ModelError::Invalid(
                "no training examples to fit the normaliser on".into(),
            ));
        };
        let (latent_mean, latent_std) = mean_std(latents, z0.len());
        let (chunk_mean, chunk_std) = mean_std(chunks, a0.len());
        Ok(Self {
            latent_mean,
            latent_std,
            chunk_mean,
            chunk_std,
        })
    }

    /// The identity transform for dimensions `dz`, `da`.
    pub fn identity(dz: usize, da: usize) -> Self {
        Self {
            latent_mean: vec![0.0; dz],
            latent_std: vec![1.0; dz],
            chunk_mean: vec![0.0; da],
            chunk_std: vec![1.0; da],
        }
    }

    /// D_z.
    pub fn latent_dim(&self) -> usize {
        self.latent_mean.len()
    }

    /// k x action_dim.
    pub fn chunk_dim(&self) -> usize {
        self.chunk_mean.len()
    }

    fn apply(x: &[f32], mean: &[f32], std: &[f32], what: &str) -> Result<Vec<f32>> {
        if x.len() != mean.len() {
            return Err(ModelError::Invalid(format!(
                "{what} has {} values, the student was trained on {}",
                x.len(),
                mean.len()
            )));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Invalid(format!("{what}[{i}] is {}", x[i])));
        }
        Ok(x.iter()
            .zip(mean)
            .zip(std)
            .map(|((v, m), s)| (v - m) / s)
            .collect())
    }

    /// Normalised latent; checks the length and finiteness.
    pub fn latent(&self, z: &[f32]) -> Result<Vec<f32>> {
        Self::apply(z, &self.latent_mean, &self.latent_std, "latent")
    }

    /// Normalised chunk; checks the length and finiteness.
    pub fn chunk(&self, a: &[f32]) -> Result<Vec<f32>> {
        Self::apply(a, &self.chunk_mean, &self.chunk_std, "action chunk")
    }
}
