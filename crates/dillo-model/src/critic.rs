//! The MLP critic ablation: latent + chunk -> verdict, no language (256 hidden, 2 layers, LayerNorm +
//! GELU, positive-weighted BCE; the authors: lr 1e-3, 20 epochs).
use candle_core::{Device, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::example::Example;
use crate::normalize::Normalizer;
use crate::projector::layer_norm;
use crate::{ModelError, Result};

/// Critic settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticConfig {
    /// Hidden width. Default 256.
    pub hidden: usize,
    /// Epochs. Default 20.
    pub epochs: usize,
    /// Learning rate. Default 1e-3.
    pub lr: f64,
    /// Batch size. Default 64.
    pub batch_size: usize,
    /// Seed. Default 42.
    pub seed: u64,
}

impl Default for CriticConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            epochs: 20,
            lr: 1e-3,
            batch_size: 64,
            seed: 42,
        }
    }
}

/// A trained critic.
pub struct MlpCritic {
    norm: Normalizer,
    params: Vec<Var>,
    device: Device,
}

fn init(rows: usize, cols: usize, rng: &mut ChaCha8Rng, dev: &Device) -> Result<Var> {
    let b = 1.0 / (cols as f64).sqrt();
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| rng.gen_range(-b..b) as f32)
        .collect();
    Ok(Var::from_tensor(&Tensor::from_vec(v, (rows, cols), dev)?)?)
}

impl MlpCritic {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p = &self.params;
        let lin = |x: &Tensor, w: &Var, b: &Var| -> Result<Tensor> {
            Ok(x.matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?)
        };
        let h = layer_norm(&lin(x, &p[0], &p[1])?, &p[2], &p[3])?.gelu()?;
        let h = layer_norm(&lin(&h, &p[4], &p[5])?, &p[6], &p[7])?.gelu()?;
        Ok(lin(&h, &p[8], &p[9])?.squeeze(D::Minus1)?)
    }

    fn inputs(&self, examples: &[&Example]) -> Result<Tensor> {
        let mut rows = Vec::new();
        for e in examples {
            rows.extend(self.norm.latent(&e.latent)?);
            rows.extend(self.norm.chunk(&e.chunk)?);
        }
        let d = self.norm.latent_dim() + self.norm.chunk_dim();
        Ok(Tensor::from_vec(rows, (examples.len(), d), &self.device)?)
    }

    /// Train on examples (normalised with statistics fitted on them). Returns the critic and the loss
    /// of the last epoch.
    pub fn train(examples: &[Example], cfg: &CriticConfig) -> Result<(Self, f64)> {
        if examples.is_empty() {
            return Err(ModelError::Invalid("no training examples".into()));
        }
        let dev = Device::Cpu;
        let norm = Normalizer::fit(examples)?;
        let d = norm.latent_dim() + norm.chunk_dim();
        let h = cfg.hidden;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let ones = |n| Var::from_tensor(&Tensor::ones(n, candle_core::DType::F32, &dev)?);
        let zeros = |n| Var::from_tensor(&Tensor::zeros(n, candle_core::DType::F32, &dev)?);
        let params = vec![
            init(h, d, &mut rng, &dev)?,
            zeros(h)?,
            ones(h)?,
            zeros(h)?,
            init(h, h, &mut rng, &dev)?,
            zeros(h)?,
            ones(h)?,
            zeros(h)?,
            init(1, h, &mut rng, &dev)?,
            zeros(1)?,
        ];
        let critic = Self {
            norm,
            params,
            device: dev.clone(),
        };
        let pos = examples.iter().filter(|e| e.positive).count().max(1) as f64;
        let neg = (examples.len() as f64 - pos).max(1.0);
        let pos_weight = neg / pos;
        let mut opt = AdamW::new(
            critic.params.clone(),
            ParamsAdamW {
                lr: cfg.lr,
                ..ParamsAdamW::default()
            },
        )?;
        let mut order: Vec<&Example> = examples.iter().collect();
        let mut last = f64::NAN;
        for _ in 0..cfg.epochs {
            order.shuffle(&mut rng);
            let (mut sum, mut n) = (0.0, 0);
            for batch in order.chunks(cfg.batch_size) {
                let x = critic.inputs(batch)?;
                let y: Vec<f32> = batch.iter().map(|e| e.positive as u8 as f32).collect();
                let y = Tensor::from_vec(y, batch.len(), &dev)?;
                let logit = critic.forward(&x)?;
                // pos-weighted BCE with logits: w*y*softplus(-x) + (1-y)*softplus(x)
                let softplus = |t: &Tensor| -> Result<Tensor> {
                    Ok((t.relu()? + t.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
                };
                let lp = (softplus(&logit.neg()?)? * &y)?.affine(pos_weight, 0.0)?;
                let ln = (softplus(&logit)? * y.affine(-1.0, 1.0)?)?;
                let loss = (lp + ln)?.mean_all()?;
                opt.backward_step(&loss)?;
                sum += loss.to_scalar::<f32>()? as f64;
                n += 1;
            }
            last = sum / n.max(1) as f64;
        }
        Ok((critic, last))
    }

    /// p(Positive) of N chunks for one latent (the steering call).
    pub fn p_positive(&self, latent: &[f32], chunks: &[Vec<f32>]) -> Result<Vec<f64>> {
        let z = self.norm.latent(latent)?;
        let mut rows = Vec::with_capacity(chunks.len() * (z.len() + self.norm.chunk_dim()));
        for c in chunks {
            rows.extend_from_slice(&z);
            rows.extend(self.norm.chunk(c)?);
        }
        let d = self.norm.latent_dim() + self.norm.chunk_dim();
        let x = Tensor::from_vec(rows, (chunks.len(), d), &self.device)?;
        self.probabilities(&x)
    }

    fn probabilities(&self, x: &Tensor) -> Result<Vec<f64>> {
        Ok(candle_nn::ops::sigmoid(&self.forward(x)?)?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// p(Positive) of each (latent, chunk) pair.
    pub fn predict(&self, examples: &[Example]) -> Result<Vec<f64>> {
        let refs: Vec<&Example> = examples.iter().collect();
        let x = self.inputs(&refs)?;
        self.probabilities(&x)
    }
}
