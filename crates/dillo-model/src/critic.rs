//! The MLP critic ablation: latent + chunk -> verdict, no language (256 hidden, 2 layers, LayerNorm +
//! GELU, positive-weighted BCE; the authors: lr 1e-3, 20 epochs).
use candle_core::{Device, Tensor, D};
use candle_nn::{Linear, Module, ParamsAdamW};
use dillo_nn::{layer_norm, AdamW, LayerNorm, Params};
use rand::seq::SliceRandom;

use crate::example::Example;
pub use crate::groups::QGroup;
use crate::groups::{check_groups, discount_in_range, softplus, GroupLoss};
use crate::normalize::Normalizer;
use crate::projector::zero_bias_linear;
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

/// What a critic's probability means, saved with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticTarget {
    /// p(Positive) of a teacher's binary verdict (the paper's ablation).
    Verdict,
    /// The predicted q(s, a): success of this chunk, then the base policy (counterfactual labels).
    Q,
}

/// Settings of training on candidate groups.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupTrainConfig {
    /// The network and optimiser settings (epochs, lr, width, seed).
    pub critic: CriticConfig,
    /// The loss: soft-target BCE on q, the within-state ranking term, the target's discount.
    pub loss: GroupLoss,
    /// States per batch (each with all its candidates). Default 16.
    pub groups_per_batch: usize,
    /// Networks trained from seeds `seed, seed + 1, ...` (initialisation and batch order); the
    /// critic's logit is their mean, which steadies an argmax over candidates that differ little.
    /// Default 1.
    pub members: usize,
}

impl Default for GroupTrainConfig {
    fn default() -> Self {
        Self {
            critic: CriticConfig::default(),
            loss: GroupLoss::default(),
            groups_per_batch: 16,
            members: 1,
        }
    }
}

/// A trained critic: one network, or the mean logit of an ensemble of them.
pub struct MlpCritic {
    target: CriticTarget,
    discount: f64,
    /// The N this critic was chosen to steer with, when one was ([`MlpCritic::steer_candidates`]).
    steer_candidates: Option<usize>,
    norm: Normalizer,
    /// The member networks (their mean logit is the critic's).
    members: Vec<CriticNet>,
    device: Device,
}

/// One member network: (Linear, LayerNorm, GELU) twice, then a linear output. Saved as
/// `l1`, `ln1`, `l2`, `ln2`, `out` (each `.weight`, `.bias`); member `m > 0` under `member{m}.`,
/// so that a one-network critic reads as before ensembles existed.
struct CriticNet {
    l1: Linear,
    ln1: LayerNorm,
    l2: Linear,
    ln2: LayerNorm,
    out: Linear,
    params: Params,
}

impl CriticNet {
    /// Member `member` over `d` inputs with `h` hidden units, drawn from `seed`.
    fn new(d: usize, h: usize, member: usize, seed: u64, dev: &Device) -> Result<Self> {
        let params = Params::new(seed, dev);
        let root = params.builder();
        let vb = if member == 0 {
            root
        } else {
            root.pp(format!("member{member}"))
        };
        Ok(Self {
            l1: zero_bias_linear(d, h, vb.pp("l1"))?,
            ln1: layer_norm(h, vb.pp("ln1"))?,
            l2: zero_bias_linear(h, h, vb.pp("l2"))?,
            ln2: layer_norm(h, vb.pp("ln2"))?,
            out: zero_bias_linear(h, 1, vb.pp("out"))?,
            params,
        })
    }

    /// The logit of each input row.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.ln1.forward(&self.l1.forward(x)?)?.gelu()?;
        let h = self.ln2.forward(&self.l2.forward(&h)?)?.gelu()?;
        Ok(self.out.forward(&h)?.squeeze(D::Minus1)?)
    }

    fn optimizer(&self, lr: f64) -> Result<AdamW> {
        Ok(AdamW::new(
            self.params.vars(),
            ParamsAdamW {
                lr,
                ..ParamsAdamW::default()
            },
        )?)
    }
}

/// `config.json` of a saved critic.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct SavedConfig {
    format: String,
    target: CriticTarget,
    hidden: usize,
    latent_dim: usize,
    chunk_dim: usize,
    /// The target's discount per step ([`GroupLoss::discount`]); 1 in critics saved before it.
    #[serde(default = "no_discount")]
    discount: f64,
    /// Member networks ([`GroupTrainConfig::members`]); 1 in critics saved before it.
    #[serde(default = "one_member")]
    members: usize,
    /// Candidates per decision chosen for steering with this critic on validation variants
    /// (`dillo counterfactual ship --candidates`); absent: the steerer's default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    steer_candidates: Option<usize>,
}

fn no_discount() -> f64 {
    1.0
}

fn one_member() -> usize {
    1
}

const CRITIC_FORMAT: &str = "dillo-critic/1";

impl MlpCritic {
    /// What p means for this critic.
    pub fn target(&self) -> CriticTarget {
        self.target
    }

    /// The discount of the targets it was trained on (1: p estimates q itself).
    pub fn discount(&self) -> f64 {
        self.discount
    }

    /// Candidates per decision chosen for steering with this critic (on validation variants), if
    /// any; saved with it.
    pub fn steer_candidates(&self) -> Option<usize> {
        self.steer_candidates
    }

    /// Record the N chosen for steering with this critic (at least 1), or forget it.
    pub fn set_steer_candidates(&mut self, n: Option<usize>) -> Result<()> {
        if n == Some(0) {
            return Err(ModelError::Invalid(
                "a critic steers with at least one candidate".into(),
            ));
        }
        self.steer_candidates = n;
        Ok(())
    }

    /// The training statistics of its inputs (what it normalises with).
    pub fn normalizer(&self) -> &Normalizer {
        &self.norm
    }

    /// (D_z, chunk dimension) of the inputs.
    pub fn dims(&self) -> (usize, usize) {
        (self.norm.latent_dim(), self.norm.chunk_dim())
    }

    /// Train on candidate groups: soft-target BCE on q (calibrated p ~ q) plus, with
    /// `rank_weight > 0`, a pairwise logistic loss over the pairs of one state with different q
    /// (what an argmax steerer needs). Returns the critic and the last epoch's mean loss.
    pub fn train_on_groups(groups: &[QGroup], cfg: &GroupTrainConfig) -> Result<(Self, f64)> {
        let n = check_groups(groups)?;
        cfg.loss.validate()?;
        if cfg.critic.epochs == 0
            || cfg.members == 0
            || cfg.groups_per_batch == 0
            || !(cfg.critic.lr.is_finite()
                && cfg.critic.lr.is_sign_positive()
                && cfg.critic.lr != 0.0)
        {
            return Err(ModelError::Invalid(
                "epochs, members, groups per batch and the learning rate must be > 0".into(),
            ));
        }
        let examples: Vec<Example> = groups
            .iter()
            .flat_map(|g| {
                g.chunks.iter().map(|c| Example {
                    task: String::new(),
                    latent: g.latent.clone(),
                    chunk: c.clone(),
                    description: String::new(),
                    positive: false,
                    episode_id: 0,
                    decision_index: 0,
                })
            })
            .collect();
        let dev = Device::Cpu;
        let norm = Normalizer::fit(&examples)?;
        let d = norm.latent_dim() + norm.chunk_dim();
        let mut critic = Self {
            target: CriticTarget::Q,
            discount: cfg.loss.discount,
            steer_candidates: None,
            members: Vec::with_capacity(cfg.members),
            norm,
            device: dev.clone(),
        };
        let targets: Vec<Vec<f64>> = groups
            .iter()
            .map(|g| g.targets(cfg.loss.discount))
            .collect();
        let mut last = f64::NAN;
        for member in 0..cfg.members {
            let seed = cfg.critic.seed.wrapping_add(member as u64);
            let net = CriticNet::new(d, cfg.critic.hidden, member, seed, &dev)?;
            // The shuffles go on from where the initial weights left the generator.
            let mut rng = net.params.generator();
            let mut opt = net.optimizer(cfg.critic.lr)?;
            critic.members.push(net);
            let mut order: Vec<usize> = (0..groups.len()).collect();
            for _ in 0..cfg.critic.epochs {
                order.shuffle(&mut rng);
                let (mut sum, mut batches) = (0.0, 0);
                for batch in order.chunks(cfg.groups_per_batch) {
                    let b = batch.len();
                    let rows: Vec<&Example> = batch
                        .iter()
                        .flat_map(|&g| examples[g * n..(g + 1) * n].iter())
                        .collect();
                    let x = critic.inputs(&rows)?;
                    let q: Vec<f32> = batch
                        .iter()
                        .flat_map(|&g| targets[g].iter().map(|&v| v as f32))
                        .collect();
                    let logit = critic.members[member].forward(&x)?;
                    let loss = cfg.loss.loss(&logit, &q, b, n, &dev)?;
                    opt.backward_step(&loss)?;
                    sum += loss.to_scalar::<f32>()? as f64;
                    batches += 1;
                }
                last = sum / batches.max(1) as f64;
            }
        }
        if !last.is_finite() {
            return Err(ModelError::Invalid(format!(
                "training diverged (final loss {last}); lower the learning rate"
            )));
        }
        Ok((critic, last))
    }

    /// Save as a folder (`config.json`, `normalizer.json`, `weights.safetensors`), written to a
    /// temporary folder and renamed into place.
    pub fn save(&self, dir: &std::path::Path) -> Result<()> {
        let io = |e: std::io::Error| ModelError::Invalid(format!("{}: {e}", dir.display()));
        let tmp = dir.with_extension(format!("tmp.{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(io)?;
        let cfg = SavedConfig {
            format: CRITIC_FORMAT.into(),
            target: self.target,
            hidden: self.members[0].ln1.weight().dims1()?,
            latent_dim: self.norm.latent_dim(),
            chunk_dim: self.norm.chunk_dim(),
            discount: self.discount,
            members: self.members.len(),
            steer_candidates: self.steer_candidates,
        };
        let cfg_json = serde_json::to_vec_pretty(&cfg).expect("config serialises");
        let norm_json = serde_json::to_vec_pretty(&self.norm).expect("normaliser serialises");
        std::fs::write(tmp.join("config.json"), cfg_json).map_err(io)?;
        std::fs::write(tmp.join("normalizer.json"), norm_json).map_err(io)?;
        let tensors: std::collections::HashMap<String, Tensor> = self
            .members
            .iter()
            .flat_map(|net| net.params.tensors(""))
            .collect();
        candle_core::safetensors::save(&tensors, tmp.join("weights.safetensors"))?;
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(io)?;
        }
        std::fs::rename(&tmp, dir).map_err(io)
    }

    /// Load a folder written by [`MlpCritic::save`], every shape checked.
    pub fn load(dir: &std::path::Path) -> Result<Self> {
        let bad = |m: String| ModelError::Invalid(format!("{}: {m}", dir.display()));
        let read =
            |name: &str| std::fs::read(dir.join(name)).map_err(|e| bad(format!("{name}: {e}")));
        let cfg: SavedConfig = serde_json::from_slice(&read("config.json")?)
            .map_err(|e| bad(format!("config.json: {e}")))?;
        if cfg.format != CRITIC_FORMAT {
            return Err(bad(format!(
                "format '{}', expected '{CRITIC_FORMAT}'",
                cfg.format
            )));
        }
        let norm: Normalizer = serde_json::from_slice(&read("normalizer.json")?)
            .map_err(|e| bad(format!("normalizer.json: {e}")))?;
        if norm.latent_dim() != cfg.latent_dim || norm.chunk_dim() != cfg.chunk_dim {
            return Err(bad(
                "normaliser and config disagree on the input sizes".into()
            ));
        }
        let dev = Device::Cpu;
        let tensors = candle_core::safetensors::load(dir.join("weights.safetensors"), &dev)
            .map_err(|e| bad(format!("weights.safetensors: {e}")))?;
        if cfg.steer_candidates == Some(0) {
            return Err(bad(
                "config.json: steer_candidates must be at least 1".into()
            ));
        }
        if cfg.members == 0 {
            return Err(bad("config.json: members must be at least 1".into()));
        }
        if !discount_in_range(cfg.discount) {
            return Err(bad(format!("discount {} outside (0, 1]", cfg.discount)));
        }
        let d = cfg.latent_dim + cfg.chunk_dim;
        let members = (0..cfg.members)
            .map(|m| {
                let net = CriticNet::new(d, cfg.hidden, m, 0, &dev)?;
                net.params
                    .load(&tensors, "")
                    .map_err(|e| bad(format!("weights.safetensors: {e}")))?;
                Ok(net)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            target: cfg.target,
            discount: cfg.discount,
            steer_candidates: cfg.steer_candidates,
            norm,
            members,
            device: dev,
        })
    }

    /// The mean logit of the member networks.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut sum = self.members[0].forward(x)?;
        for net in &self.members[1..] {
            sum = (sum + net.forward(x)?)?;
        }
        Ok(if self.members.len() > 1 {
            sum.affine(1.0 / self.members.len() as f64, 0.0)?
        } else {
            sum
        })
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
        let net = CriticNet::new(d, cfg.hidden, 0, cfg.seed, &dev)?;
        // The shuffles go on from where the initial weights left the generator.
        let mut rng = net.params.generator();
        let mut opt = net.optimizer(cfg.lr)?;
        let critic = Self {
            target: CriticTarget::Verdict,
            discount: 1.0,
            steer_candidates: None,
            norm,
            members: vec![net],
            device: dev.clone(),
        };
        let pos = examples.iter().filter(|e| e.positive).count().max(1) as f64;
        let neg = (examples.len() as f64 - pos).max(1.0);
        let pos_weight = neg / pos;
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
        self.probabilities(&self.candidate_inputs(latent, chunks)?)
    }

    /// The normalised input rows of one state's candidates: z_t beside each chunk.
    fn candidate_inputs(&self, latent: &[f32], chunks: &[Vec<f32>]) -> Result<Tensor> {
        let z = self.norm.latent(latent)?;
        let mut rows = Vec::with_capacity(chunks.len() * (z.len() + self.norm.chunk_dim()));
        for c in chunks {
            rows.extend_from_slice(&z);
            rows.extend(self.norm.chunk(c)?);
        }
        let d = self.norm.latent_dim() + self.norm.chunk_dim();
        Ok(Tensor::from_vec(rows, (chunks.len(), d), &self.device)?)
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// States whose best candidate is the one with the largest first chunk value.
    fn groups(count: usize, seed: u64) -> Vec<QGroup> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let latent: Vec<f32> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let chunks: Vec<Vec<f32>> = (0..4)
                    .map(|_| (0..2).map(|_| rng.gen_range(-1.0f32..1.0)).collect())
                    .collect();
                let q = chunks
                    .iter()
                    .map(|c| if c[0] > 0.0 { 0.9 } else { 0.2 })
                    .collect();
                QGroup {
                    latent,
                    chunks,
                    q,
                    steps_to_success: vec![Some(50.0); 4],
                }
            })
            .collect()
    }

    #[test]
    fn discounted_targets_rank_the_faster_of_equal_successes() {
        let g = QGroup {
            latent: vec![0.0],
            chunks: vec![vec![0.0]; 3],
            q: vec![1.0, 1.0, 0.0],
            steps_to_success: vec![Some(10.0), Some(20.0), None],
        };
        assert_eq!(g.targets(1.0), vec![1.0, 1.0, 0.0]);
        let t = g.targets(0.9);
        assert!((t[0] - 0.9f64.powi(10)).abs() < 1e-12 && t[0] > t[1] && t[2] == 0.0);

        // every candidate succeeds; the one with the larger first value does so sooner
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let sooner = |count: usize, rng: &mut ChaCha8Rng| -> Vec<QGroup> {
            (0..count)
                .map(|_| {
                    let chunks: Vec<Vec<f32>> = (0..4)
                        .map(|_| vec![rng.gen_range(-1.0f32..1.0), rng.gen_range(-1.0..1.0)])
                        .collect();
                    let steps = chunks
                        .iter()
                        .map(|c| Some(if c[0] > 0.0 { 40.0 } else { 80.0 }))
                        .collect();
                    QGroup {
                        latent: vec![rng.gen_range(-1.0..1.0)],
                        chunks,
                        q: vec![1.0; 4],
                        steps_to_success: steps,
                    }
                })
                .collect()
        };
        let train = sooner(200, &mut rng);
        let cfg = |discount| GroupTrainConfig {
            critic: CriticConfig {
                hidden: 32,
                epochs: 15,
                ..CriticConfig::default()
            },
            loss: GroupLoss {
                discount,
                ..GroupLoss::default()
            },
            ..GroupTrainConfig::default()
        };
        let (critic, _) = MlpCritic::train_on_groups(&train, &cfg(0.99)).unwrap();
        assert_eq!(critic.discount(), 0.99);
        let (mut right, mut pairs) = (0, 0);
        for g in sooner(50, &mut rng) {
            let p = critic.p_positive(&g.latent, &g.chunks).unwrap();
            for i in 0..4 {
                for j in 0..4 {
                    if g.chunks[i][0] > 0.0 && g.chunks[j][0] <= 0.0 {
                        pairs += 1;
                        right += (p[i] > p[j]) as usize;
                    }
                }
            }
        }
        assert!(
            right as f64 > 0.9 * pairs as f64,
            "{right} of {pairs} pairs ranked right"
        );
        for bad in [0.0, 1.5, f64::NAN] {
            assert!(MlpCritic::train_on_groups(&train, &cfg(bad)).is_err());
        }
    }

    #[test]
    fn group_training_ranks_within_states_and_survives_a_save() {
        let cfg = GroupTrainConfig {
            critic: CriticConfig {
                hidden: 32,
                epochs: 15,
                ..CriticConfig::default()
            },
            ..GroupTrainConfig::default()
        };
        let (critic, loss) = MlpCritic::train_on_groups(&groups(200, 1), &cfg).unwrap();
        assert!(loss.is_finite());
        assert_eq!(critic.target(), CriticTarget::Q);
        let (mut right, mut pairs) = (0, 0);
        for g in groups(50, 2) {
            let p = critic.p_positive(&g.latent, &g.chunks).unwrap();
            for i in 0..4 {
                for j in 0..4 {
                    if g.q[i] > g.q[j] {
                        pairs += 1;
                        right += (p[i] > p[j]) as usize;
                    }
                }
            }
        }
        assert!(
            right as f64 > 0.9 * pairs as f64,
            "{right} of {pairs} pairs ranked right"
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("critic");
        critic.save(&path).unwrap();
        let back = MlpCritic::load(&path).unwrap();
        let g = &groups(1, 3)[0];
        assert_eq!(
            critic.p_positive(&g.latent, &g.chunks).unwrap(),
            back.p_positive(&g.latent, &g.chunks).unwrap()
        );
        // a corrupt weights file is refused with its name
        std::fs::write(path.join("weights.safetensors"), b"junk").unwrap();
        let e = MlpCritic::load(&path).err().unwrap().to_string();
        assert!(e.contains("weights.safetensors"), "{e}");
    }

    #[test]
    fn an_ensemble_averages_its_members_and_survives_a_save() {
        let cfg = |members| GroupTrainConfig {
            critic: CriticConfig {
                hidden: 16,
                epochs: 3,
                ..CriticConfig::default()
            },
            members,
            ..GroupTrainConfig::default()
        };
        let train = groups(60, 1);
        let (one, _) = MlpCritic::train_on_groups(&train, &cfg(1)).unwrap();
        let (three, _) = MlpCritic::train_on_groups(&train, &cfg(3)).unwrap();
        let g = &groups(1, 9)[0];
        // member 0 of the ensemble is the one-network critic of the same seed
        let p1 = one.p_positive(&g.latent, &g.chunks).unwrap();
        let p3 = three.p_positive(&g.latent, &g.chunks).unwrap();
        assert_ne!(p1, p3);
        let x = three.candidate_inputs(&g.latent, &g.chunks).unwrap();
        let member0: Vec<f32> = three.members[0].forward(&x).unwrap().to_vec1().unwrap();
        let solo: Vec<f32> = one.forward(&x).unwrap().to_vec1().unwrap();
        assert_eq!(member0, solo);
        let dir = tempfile::tempdir().unwrap();
        three.save(dir.path().join("c").as_path()).unwrap();
        let back = MlpCritic::load(dir.path().join("c").as_path()).unwrap();
        assert_eq!(back.p_positive(&g.latent, &g.chunks).unwrap(), p3);
        assert!(MlpCritic::train_on_groups(&train, &cfg(0)).is_err());
    }

    #[test]
    fn the_steering_n_chosen_for_a_critic_is_saved_with_it() {
        let cfg = GroupTrainConfig {
            critic: CriticConfig {
                hidden: 8,
                epochs: 1,
                ..CriticConfig::default()
            },
            ..GroupTrainConfig::default()
        };
        let (mut c, _) = MlpCritic::train_on_groups(&groups(20, 1), &cfg).unwrap();
        assert_eq!(c.steer_candidates(), None);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c");
        c.save(&path).unwrap();
        let text = std::fs::read_to_string(path.join("config.json")).unwrap();
        assert!(!text.contains("steer_candidates"), "absent unless chosen");
        assert!(c.set_steer_candidates(Some(0)).is_err());
        c.set_steer_candidates(Some(5)).unwrap();
        c.save(&path).unwrap();
        assert_eq!(MlpCritic::load(&path).unwrap().steer_candidates(), Some(5));
        let zero = text.replace(
            "\"members\": 1",
            "\"members\": 1,\n  \"steer_candidates\": 0",
        );
        std::fs::write(path.join("config.json"), zero).unwrap();
        let e = MlpCritic::load(&path).err().unwrap().to_string();
        assert!(e.contains("steer_candidates"), "{e}");
    }

    #[test]
    fn group_training_refuses_bad_input() {
        let cfg = GroupTrainConfig::default();
        assert!(MlpCritic::train_on_groups(&[], &cfg).is_err());
        let mut g = groups(2, 1);
        g[1].q[0] = f64::NAN;
        assert!(MlpCritic::train_on_groups(&g, &cfg).is_err());
        let mut g = groups(2, 1);
        g[1].chunks.pop();
        assert!(MlpCritic::train_on_groups(&g, &cfg).is_err());
        let mut g = groups(2, 1);
        g[0].steps_to_success[2] = Some(f64::INFINITY);
        assert!(MlpCritic::train_on_groups(&g, &cfg).is_err());
        let bad = GroupTrainConfig {
            loss: GroupLoss {
                rank_weight: f64::INFINITY,
                ..GroupLoss::default()
            },
            ..GroupTrainConfig::default()
        };
        assert!(MlpCritic::train_on_groups(&groups(2, 1), &bad).is_err());
    }
}
