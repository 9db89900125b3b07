//! An ACT-style imitation policy (state-based, multi-task, no CVAE).
//!
//! The observation is split into tokens ([`ActNet::tokens`]; MetaWorld's 39 values into 5: hand +
//! gripper, object pose, previous hand + gripper, previous object pose, goal), each projected to the
//! embedding width; a task-embedding token is prepended and a learned position embedding added. A pre-LayerNorm transformer encoder turns these
//! 6 tokens into a memory; its mean over tokens is the latent z_t (D_z = `embed`, 64). A decoder of
//! `chunk` (20) learned queries self-attends and cross-attends to the memory; each query's output goes
//! to a Gaussian-mixture head (5 modes, diagonal) over the action values of that step (4 for
//! MetaWorld, 7 for LIBERO). Trained by maximum likelihood on scripted-expert demonstrations
//! (executed with action noise, labelled with the clean expert action, successful episodes only) of
//! all its tasks: the three MetaWorld tasks ([`ActTrainer::train`]), or any environment's
//! demonstrations ([`Demos::add_episode`], [`ActTrainer::train_on`] with that environment's
//! evaluation).
//!
//! `propose` samples, per step, a mode from the mixture weights and a value from its Gaussian
//! (clamped to `[-1, 1]`); `act` takes the mean of the most likely mode at every step.
use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, D};
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::metaworld::{ACTION_DIM, OBS_DIM};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::eval::{self, EvalConfig, PerTaskSuccess};
use crate::nn::{randn, Adam, Dense, ParamSet};
use crate::types::{
    validate_obs, ActionChunk, Algo, ExpertSeeding, Latent, PolicyMeta, SuccessStats,
};
use crate::Policy;

/// MetaWorld's observation slices that become tokens.
const METAWORLD_TOKENS: [(usize, usize); 5] = [(0, 4), (4, 11), (18, 22), (22, 29), (36, 39)];

fn default_obs_dim() -> usize {
    OBS_DIM
}

fn default_action_dim() -> usize {
    ACTION_DIM
}

fn default_tokens() -> Vec<(usize, usize)> {
    METAWORLD_TOKENS.to_vec()
}

/// Network shape of an ACT policy (stored in the checkpoint's `net`). Defaults in brackets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActNet {
    /// Embedding width; D_z [64].
    pub embed: usize,
    /// Attention heads [4].
    pub heads: usize,
    /// Encoder layers [2].
    pub enc_layers: usize,
    /// Decoder layers [2].
    pub dec_layers: usize,
    /// Feed-forward width [256].
    pub ff: usize,
    /// Chunk length k [20].
    pub chunk: usize,
    /// Mixture modes [5].
    pub modes: usize,
    /// Task names, in task-embedding order [soccer-v3, sweep-into-v3, drawer-open-v3].
    pub tasks: Vec<String>,
    /// Observation length [39, MetaWorld's].
    #[serde(default = "default_obs_dim")]
    pub obs_dim: usize,
    /// Values per action [4, MetaWorld's].
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    /// Observation slices `[start, end)` that become one token each [MetaWorld's five].
    #[serde(default = "default_tokens")]
    pub tokens: Vec<(usize, usize)>,
    /// Per-value normalisation `(mean, std)` of the features ([`ActNet::features`]: the
    /// observation, then the relative features), applied before the tokens [none: the MetaWorld
    /// policies read raw observations]. [`Demos::feature_normalization`] computes it from the
    /// demonstrations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_norm: Option<(Vec<f32>, Vec<f32>)>,
    /// Relative features `(a, b, n)`: the `n` values `obs[a..a + n] - obs[b..b + n]` (e.g. the
    /// object's position minus the hand's), appended to the observation before normalisation and
    /// read as one extra token each [none]. A difference of raw positions keeps metric precision
    /// that two separately normalised tokens would have to recover.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rel: Vec<(usize, usize, usize)>,
}

impl ActNet {
    /// Normalise one feature vector in place with [`ActNet::obs_norm`] (a no-op without it).
    pub fn normalize(&self, obs: &mut [f32]) {
        if let Some((mean, std)) = &self.obs_norm {
            for ((x, m), s) in obs.iter_mut().zip(mean).zip(std) {
                *x = (*x - m) / s;
            }
        }
    }

    /// Length of the feature vector: the observation plus every relative feature.
    pub fn feature_dim(&self) -> usize {
        self.obs_dim + self.rel.iter().map(|r| r.2).sum::<usize>()
    }

    /// The raw (unnormalised) features of one observation: the observation, then each relative
    /// feature of [`ActNet::rel`].
    pub fn raw_features(&self, obs: &[f32]) -> Vec<f32> {
        let mut f = Vec::with_capacity(self.feature_dim());
        f.extend_from_slice(obs);
        for &(a, b, n) in &self.rel {
            f.extend((0..n).map(|i| obs[a + i] - obs[b + i]));
        }
        f
    }

    /// The network's input for one observation: [`ActNet::raw_features`], normalised.
    pub fn features(&self, obs: &[f32]) -> Vec<f32> {
        let mut f = self.raw_features(obs);
        self.normalize(&mut f);
        f
    }

    /// Feature slices `[start, end)` that become one token each: [`ActNet::tokens`], then one
    /// per relative feature.
    pub fn token_ranges(&self) -> Vec<(usize, usize)> {
        let mut out = self.tokens.clone();
        let mut at = self.obs_dim;
        for &(_, _, n) in &self.rel {
            out.push((at, at + n));
            at += n;
        }
        out
    }
}

impl Default for ActNet {
    fn default() -> Self {
        Self {
            embed: 64,
            heads: 4,
            enc_layers: 2,
            dec_layers: 2,
            ff: 256,
            chunk: 20,
            modes: 5,
            tasks: Task::ALL.iter().map(|t| t.name().to_string()).collect(),
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
            tokens: default_tokens(),
            obs_norm: None,
            rel: Vec::new(),
        }
    }
}

struct LayerNorm {
    g: candle_core::Var,
    b: candle_core::Var,
}

impl LayerNorm {
    fn new(ps: &mut ParamSet, name: &str, d: usize, dev: &Device) -> Result<Self> {
        Ok(Self {
            g: ps.add(
                &format!("{name}.g"),
                Tensor::ones((1, 1, d), DType::F32, dev)?,
            )?,
            b: ps.add(
                &format!("{name}.b"),
                Tensor::zeros((1, 1, d), DType::F32, dev)?,
            )?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mu = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mu)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        Ok(xn
            .broadcast_mul(self.g.as_tensor())?
            .broadcast_add(self.b.as_tensor())?)
    }
}

struct Attention {
    q: Dense,
    k: Dense,
    v: Dense,
    o: Dense,
    heads: usize,
}

impl Attention {
    fn new(
        ps: &mut ParamSet,
        name: &str,
        d: usize,
        heads: usize,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Self> {
        Ok(Self {
            q: Dense::new(ps, &format!("{name}.q"), d, d, 1.0, rng, dev)?,
            k: Dense::new(ps, &format!("{name}.k"), d, d, 1.0, rng, dev)?,
            v: Dense::new(ps, &format!("{name}.v"), d, d, 1.0, rng, dev)?,
            o: Dense::new(ps, &format!("{name}.o"), d, d, 1.0, rng, dev)?,
            heads,
        })
    }
    /// `x: [B, Tq, d]` attends to `m: [B, Tk, d]`.
    fn forward(&self, x: &Tensor, m: &Tensor) -> Result<Tensor> {
        let (b, tq, d) = x.dims3()?;
        let tk = m.dims3()?.1;
        let dh = d / self.heads;
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            Ok(t.reshape((b, n, self.heads, dh))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split(self.q.forward3(x)?, tq)?;
        let k = split(self.k.forward3(m)?, tk)?;
        let v = split(self.v.forward3(m)?, tk)?;
        let att = (q.matmul(&k.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let y = att
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, tq, d))?;
        self.o.forward3(&y)
    }
}

struct Block {
    ln1: LayerNorm,
    self_att: Attention,
    cross: Option<(LayerNorm, Attention)>,
    ln2: LayerNorm,
    ff1: Dense,
    ff2: Dense,
}

impl Block {
    fn new(
        ps: &mut ParamSet,
        name: &str,
        net: &ActNet,
        cross: bool,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Self> {
        let d = net.embed;
        Ok(Self {
            ln1: LayerNorm::new(ps, &format!("{name}.ln1"), d, dev)?,
            self_att: Attention::new(ps, &format!("{name}.self"), d, net.heads, rng, dev)?,
            cross: if cross {
                Some((
                    LayerNorm::new(ps, &format!("{name}.lnc"), d, dev)?,
                    Attention::new(ps, &format!("{name}.cross"), d, net.heads, rng, dev)?,
                ))
            } else {
                None
            },
            ln2: LayerNorm::new(ps, &format!("{name}.ln2"), d, dev)?,
            ff1: Dense::new(ps, &format!("{name}.ff1"), d, net.ff, 1.0, rng, dev)?,
            ff2: Dense::new(ps, &format!("{name}.ff2"), net.ff, d, 1.0, rng, dev)?,
        })
    }
    fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let h = self.ln1.forward(x)?;
        let mut x = (x + self.self_att.forward(&h, &h)?)?;
        if let (Some((ln, att)), Some(m)) = (&self.cross, memory) {
            x = (&x + att.forward(&ln.forward(&x)?, m)?)?;
        }
        let h = self.ff1.forward3(&self.ln2.forward(&x)?)?.gelu()?;
        Ok((&x + self.ff2.forward3(&h)?)?)
    }
}

/// Mixture parameters for a batch: logits `[B, T, M]`, means and log-stds `[B, T, M, A]`.
struct Mixture {
    logits: Tensor,
    mean: Tensor,
    log_std: Tensor,
}

struct ActModel {
    tok: Vec<Dense>,
    task_emb: candle_core::Var,
    pos: candle_core::Var,
    enc: Vec<Block>,
    enc_ln: LayerNorm,
    queries: candle_core::Var,
    dec: Vec<Block>,
    dec_ln: LayerNorm,
    head: Dense,
}

impl ActModel {
    fn new(ps: &mut ParamSet, net: &ActNet, rng: &mut dyn RngCore, dev: &Device) -> Result<Self> {
        let d = net.embed;
        let small = |n: usize, rng: &mut dyn RngCore| -> Vec<f32> {
            (0..n).map(|_| 0.02 * randn(rng)).collect()
        };
        let tok = net
            .token_ranges()
            .iter()
            .enumerate()
            .map(|(i, (a, b))| Dense::new(ps, &format!("tok{i}"), b - a, d, 1.0, rng, dev))
            .collect::<Result<Vec<_>>>()?;
        let task_emb = ps.add(
            "task_emb",
            Tensor::from_vec(small(net.tasks.len() * d, rng), (net.tasks.len(), d), dev)?,
        )?;
        let n_tok = net.token_ranges().len() + 1;
        let pos = ps.add(
            "pos",
            Tensor::from_vec(small(n_tok * d, rng), (1, n_tok, d), dev)?,
        )?;
        let enc = (0..net.enc_layers)
            .map(|i| Block::new(ps, &format!("enc{i}"), net, false, rng, dev))
            .collect::<Result<Vec<_>>>()?;
        let enc_ln = LayerNorm::new(ps, "enc_ln", d, dev)?;
        let queries = ps.add(
            "queries",
            Tensor::from_vec(small(net.chunk * d, rng), (1, net.chunk, d), dev)?,
        )?;
        let dec = (0..net.dec_layers)
            .map(|i| Block::new(ps, &format!("dec{i}"), net, true, rng, dev))
            .collect::<Result<Vec<_>>>()?;
        let dec_ln = LayerNorm::new(ps, "dec_ln", d, dev)?;
        let head = Dense::new(
            ps,
            "head",
            d,
            net.modes * (1 + 2 * net.action_dim),
            0.5,
            rng,
            dev,
        )?;
        Ok(Self {
            tok,
            task_emb,
            pos,
            enc,
            enc_ln,
            queries,
            dec,
            dec_ln,
            head,
        })
    }

    /// Encoder memory `[B, tokens + 1, d]` for features `[B, feature_dim]` and task indices `[B]`
    /// (u32).
    fn encode(&self, obs: &Tensor, task_idx: &Tensor, net: &ActNet) -> Result<Tensor> {
        let mut toks = vec![self
            .task_emb
            .as_tensor()
            .index_select(task_idx, 0)?
            .unsqueeze(1)?];
        for (i, (a, b)) in net.token_ranges().iter().enumerate() {
            toks.push(
                self.tok[i]
                    .forward(&obs.narrow(1, *a, b - a)?)?
                    .unsqueeze(1)?,
            );
        }
        let mut x = Tensor::cat(&toks, 1)?.broadcast_add(self.pos.as_tensor())?;
        for blk in &self.enc {
            x = blk.forward(&x, None)?;
        }
        self.enc_ln.forward(&x)
    }

    fn decode(&self, memory: &Tensor, net: &ActNet) -> Result<Mixture> {
        let b = memory.dims3()?.0;
        let mut x = self
            .queries
            .as_tensor()
            .broadcast_as((b, net.chunk, net.embed))?
            .contiguous()?;
        for blk in &self.dec {
            x = blk.forward(&x, Some(memory))?;
        }
        let h = self.head.forward3(&self.dec_ln.forward(&x)?)?; // [B, T, M*(1+2A)]
        let (m, a) = (net.modes, net.action_dim);
        let logits = h.narrow(2, 0, m)?;
        let mean = h.narrow(2, m, m * a)?.reshape((b, net.chunk, m, a))?;
        let log_std = h
            .narrow(2, m + m * a, m * a)?
            .reshape((b, net.chunk, m, a))?
            .clamp(-7.0f32, 2.0f32)?;
        Ok(Mixture {
            logits,
            mean,
            log_std,
        })
    }
}

/// A trained ACT policy.
pub struct ActPolicy {
    net: ActNet,
    ps: ParamSet,
    model: ActModel,
    meta: PolicyMeta,
    dev: Device,
}

impl ActPolicy {
    /// A freshly initialised policy.
    pub fn new(net: ActNet, seed: u64, dev: &Device) -> Result<Self> {
        if net.embed == 0
            || net.heads == 0
            || net.embed % net.heads != 0
            || net.chunk == 0
            || net.modes == 0
            || net.tasks.is_empty()
            || net.obs_dim == 0
            || net.action_dim == 0
            || net.tokens.is_empty()
            || net.tokens.iter().any(|&(a, b)| a >= b || b > net.obs_dim)
            || net
                .rel
                .iter()
                .any(|&(a, b, n)| n == 0 || a + n > net.obs_dim || b + n > net.obs_dim)
            || net.obs_norm.as_ref().is_some_and(|(m, s)| {
                m.len() != net.feature_dim()
                    || s.len() != net.feature_dim()
                    || m.iter().chain(s).any(|v| !v.is_finite())
                    || s.iter().any(|&v| v <= 0.0)
            })
        {
            return Err(PolicyError::InvalidConfig(format!(
                "invalid ACT network: {net:?}"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut ps = ParamSet::default();
        let model = ActModel::new(&mut ps, &net, &mut rng, dev)?;
        let meta = PolicyMeta::untrained(
            Algo::Act,
            net.tasks.clone(),
            (net.obs_dim, net.action_dim, net.chunk, net.embed),
            serde_json::to_value(&net)?,
        );
        Ok(Self {
            net,
            ps,
            model,
            meta,
            dev: dev.clone(),
        })
    }

    /// Load a checkpoint folder, validating every tensor's shape.
    pub fn load(dir: &Path, dev: &Device) -> Result<Box<dyn Policy>> {
        Ok(Box::new(Self::load_act(dir, dev)?))
    }

    /// [`ActPolicy::load`] with the concrete type.
    pub fn load_act(dir: &Path, dev: &Device) -> Result<Self> {
        let (tensors, meta_json) = checkpoint::load_folder(dir, dev)?;
        let meta = checkpoint::parse_meta(dir, &meta_json)?;
        if meta.algo != Algo::Act {
            return Err(PolicyError::ckpt(
                dir,
                format!("holds a {} policy, not act", meta.algo),
            ));
        }
        let net: ActNet = serde_json::from_value(meta.net.clone()).map_err(|e| {
            PolicyError::ckpt(dir, format!("meta.json 'net' is not an ACT network: {e}"))
        })?;
        let mut p = Self::new(net, 0, dev)?;
        p.ps.load_from(&tensors, "", &dir.join(checkpoint::WEIGHTS))?;
        p.meta = meta;
        Ok(p)
    }

    /// The network shape.
    pub fn net(&self) -> &ActNet {
        &self.net
    }

    fn task_index(&self, task: &str) -> Result<u32> {
        self.net
            .tasks
            .iter()
            .position(|t| t == task)
            .map(|i| i as u32)
            .ok_or_else(|| {
                PolicyError::InvalidInput(format!("this ACT policy was not trained on {task}"))
            })
    }

    fn memory(&self, task: &str, obs: &[f64]) -> Result<Tensor> {
        validate_obs(obs, self.net.obs_dim)?;
        let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let o = self.net.features(&o);
        let o = Tensor::from_vec(o, (1, self.net.feature_dim()), &self.dev)?;
        let ti = Tensor::new(&[self.task_index(task)?], &self.dev)?;
        self.model.encode(&o, &ti, &self.net)
    }

    /// Mixture parameters for one observation: (weights [T][M], means [T][M][A], stds [T][M][A]).
    #[allow(clippy::type_complexity)]
    fn mixture(
        &self,
        task: &str,
        obs: &[f64],
    ) -> Result<(Vec<Vec<f32>>, Vec<Vec<Vec<f32>>>, Vec<Vec<Vec<f32>>>)> {
        let mix = self.model.decode(&self.memory(task, obs)?, &self.net)?;
        let w = candle_nn::ops::softmax(&mix.logits, D::Minus1)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let mean = mix.mean.squeeze(0)?.to_vec3::<f32>()?;
        let sd = mix.log_std.exp()?.squeeze(0)?.to_vec3::<f32>()?;
        Ok((w, mean, sd))
    }

    /// Negative log-likelihood of target chunks `[B, T, A]` under the mixture, masked by `[B, T]`.
    fn nll(
        &self,
        obs: &Tensor,
        task_idx: &Tensor,
        target: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor> {
        let mix = self
            .model
            .decode(&self.model.encode(obs, task_idx, &self.net)?, &self.net)?;
        let x = target.unsqueeze(2)?; // [B, T, 1, A]
        let z = x
            .broadcast_sub(&mix.mean)?
            .broadcast_div(&mix.log_std.exp()?)?;
        let comp = ((z.sqr()? * -0.5)? - &mix.log_std)?.sum(D::Minus1)?; // [B, T, M] (constant dropped)
        let logw = candle_nn::ops::log_softmax(&mix.logits, D::Minus1)?;
        let s = (comp + logw)?;
        let mx = s.max_keepdim(D::Minus1)?.detach();
        let lse = (s.broadcast_sub(&mx)?.exp()?.sum_keepdim(D::Minus1)?.log()? + &mx)?
            .squeeze(D::Minus1)?;
        let ll = (lse * mask)?.sum_all()?;
        Ok((ll.neg()? / mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)?)
    }
}

impl Policy for ActPolicy {
    fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    fn meta_mut(&mut self) -> &mut PolicyMeta {
        &mut self.meta
    }

    fn encode(&self, task: &str, obs: &[f64]) -> Result<Latent> {
        let z = self.memory(task, obs)?.mean(1)?;
        Latent::new(z.flatten_all()?.to_vec1::<f32>()?)
    }

    fn propose_tempered(
        &self,
        latent: &Latent,
        task: &str,
        obs: &[f64],
        n: usize,
        temperature: f64,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<ActionChunk>> {
        latent.expect_dim(self.net.embed)?;
        crate::check_temperature(temperature)?;
        let temp = temperature as f32;
        let (w, mean, sd) = self.mixture(task, obs)?;
        let action_dim = self.net.action_dim;
        (0..n)
            .map(|_| {
                let mut v = Vec::with_capacity(self.net.chunk * action_dim);
                for t in 0..self.net.chunk {
                    let u: f32 = rng.gen();
                    let mut acc = 0.0;
                    let mut m = w[t].len() - 1;
                    for (i, wi) in w[t].iter().enumerate() {
                        acc += wi;
                        if u < acc {
                            m = i;
                            break;
                        }
                    }
                    for a in 0..action_dim {
                        v.push((mean[t][m][a] + temp * sd[t][m][a] * randn(rng)).clamp(-1.0, 1.0));
                    }
                }
                ActionChunk::new(self.net.chunk, action_dim, v)
            })
            .collect()
    }

    fn act(&self, latent: &Latent, task: &str, obs: &[f64]) -> Result<ActionChunk> {
        latent.expect_dim(self.net.embed)?;
        let (w, mean, _) = self.mixture(task, obs)?;
        let mut v = Vec::with_capacity(self.net.chunk * self.net.action_dim);
        for t in 0..self.net.chunk {
            let m = (0..w[t].len()).fold(0, |b, i| if w[t][i] > w[t][b] { i } else { b });
            v.extend(mean[t][m].iter().map(|x| x.clamp(-1.0, 1.0)));
        }
        ActionChunk::new(self.net.chunk, self.net.action_dim, v)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        checkpoint::save_folder(
            dir,
            &self.ps.tensors(""),
            &serde_json::to_value(&self.meta)?,
        )
    }
}

/// Demonstrations: per sample an observation, a task index, a target chunk and its mask.
#[derive(Debug, Clone, Default)]
pub struct Demos {
    obs_dim: usize,
    action_dim: usize,
    chunk: usize,
    obs: Vec<f32>,
    task: Vec<u32>,
    target: Vec<f32>,
    mask: Vec<f32>,
    /// Episodes kept (successful ones).
    pub episodes: usize,
    /// Episodes run.
    pub attempted: usize,
}

impl Demos {
    /// An empty set for observations of `obs_dim`, actions of `action_dim` and target chunks of
    /// `chunk` steps.
    pub fn new(obs_dim: usize, action_dim: usize, chunk: usize) -> Self {
        Self {
            obs_dim,
            action_dim,
            chunk,
            ..Self::default()
        }
    }

    /// An empty set shaped for `net`.
    pub fn for_net(net: &ActNet) -> Self {
        Self::new(net.obs_dim, net.action_dim, net.chunk)
    }

    /// Add one successful episode of task `task_index` (its place in [`ActNet::tasks`]): the
    /// observation before every step and the (clean) action label of that step. Every step becomes
    /// a sample whose target is the next `chunk` labels, masked past the episode's end.
    pub fn add_episode(
        &mut self,
        task_index: u32,
        obs: &[Vec<f64>],
        labels: &[Vec<f32>],
    ) -> Result<()> {
        if obs.len() != labels.len() {
            return Err(PolicyError::InvalidInput(format!(
                "an episode of {} observations has {} action labels",
                obs.len(),
                labels.len()
            )));
        }
        for (t, (o, a)) in obs.iter().zip(labels).enumerate() {
            validate_obs(o, self.obs_dim)?;
            if a.len() != self.action_dim || a.iter().any(|v| !v.is_finite()) {
                return Err(PolicyError::InvalidInput(format!(
                    "action label {t} has {} values (expected {} finite ones)",
                    a.len(),
                    self.action_dim
                )));
            }
        }
        self.episodes += 1;
        for (t, o) in obs.iter().enumerate() {
            self.obs.extend(o.iter().map(|&x| x as f32));
            self.task.push(task_index);
            for j in 0..self.chunk {
                match labels.get(t + j) {
                    Some(a) => {
                        self.target.extend(a.iter().map(|v| v.clamp(-1.0, 1.0)));
                        self.mask.push(1.0);
                    }
                    None => {
                        self.target
                            .extend(std::iter::repeat_n(0.0, self.action_dim));
                        self.mask.push(0.0);
                    }
                }
            }
        }
        Ok(())
    }

    /// Per-value mean and standard deviation of the observations (a floor of 1e-3 on the std,
    /// so constant values such as an unused articulation stay finite), for [`ActNet::obs_norm`].
    pub fn normalization(&self) -> Option<(Vec<f32>, Vec<f32>)> {
        self.normalization_of(self.obs_dim, |row| row.to_vec())
    }

    /// [`Demos::normalization`] of the features of `net` ([`ActNet::raw_features`]: the
    /// observation and its relative features), for [`ActNet::obs_norm`].
    pub fn feature_normalization(&self, net: &ActNet) -> Option<(Vec<f32>, Vec<f32>)> {
        if net.obs_dim != self.obs_dim {
            return None;
        }
        self.normalization_of(net.feature_dim(), |row| net.raw_features(row))
    }

    fn normalization_of(
        &self,
        dim: usize,
        features: impl Fn(&[f32]) -> Vec<f32>,
    ) -> Option<(Vec<f32>, Vec<f32>)> {
        let n = self.len();
        if n == 0 || self.obs_dim == 0 || dim == 0 {
            return None;
        }
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for raw in self.obs.chunks_exact(self.obs_dim) {
            let row = features(raw);
            for (j, &x) in row.iter().enumerate() {
                mean[j] += x as f64;
                sq[j] += (x as f64).powi(2);
            }
        }
        let mean: Vec<f64> = mean.iter().map(|m| m / n as f64).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| ((s / n as f64 - m * m).max(0.0).sqrt().max(1e-3)) as f32)
            .collect();
        Some((mean.into_iter().map(|m| m as f32).collect(), std))
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.task.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.task.is_empty()
    }
}

/// The learning rate at update `u`: a linear warm-up over `warmup_updates`, then a cosine from `lr`
/// down to `lr / 10` at `updates`.
pub fn lr_schedule(cfg: &ActConfig, u: usize) -> f64 {
    let (lr, w, n) = (cfg.lr, cfg.warmup_updates, cfg.updates.max(1));
    if u < w {
        return lr * (u + 1) as f64 / w as f64;
    }
    let progress = ((u - w) as f64 / (n.saturating_sub(w)).max(1) as f64).min(1.0);
    lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

fn default_warmup() -> usize {
    200
}

fn default_clip() -> f64 {
    1.0
}

/// ACT training settings (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActConfig {
    /// Network [`ActNet::default`].
    pub net: ActNet,
    /// Demonstration episodes attempted per task [30].
    pub demos_per_task: usize,
    /// Std of the Gaussian noise on the executed expert actions [0.1].
    pub action_noise: f64,
    /// Gradient updates [3000].
    pub updates: usize,
    /// Batch size [64].
    pub batch_size: usize,
    /// Adam learning rate [1e-3], reached after a linear warm-up and decayed by a cosine to 10 %.
    pub lr: f64,
    /// Linear learning-rate warm-up, updates [200].
    #[serde(default = "default_warmup")]
    pub warmup_updates: usize,
    /// Global gradient-norm clip [1.0] (the transformer's loss spiked without it).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    /// Seed [0].
    pub seed: u64,
}

impl Default for ActConfig {
    fn default() -> Self {
        Self {
            net: ActNet::default(),
            demos_per_task: 30,
            action_noise: 0.1,
            updates: 3000,
            batch_size: 64,
            lr: 1e-3,
            warmup_updates: default_warmup(),
            grad_clip: default_clip(),
            seed: 0,
        }
    }
}

/// Roll out the scripted experts with noisy execution on training variants (MT1 seed
/// `variant_seed`) and keep the successful episodes, labelled with the clean expert actions.
pub fn collect_demos(cfg: &ActConfig, variant_seed: u32) -> Result<Demos> {
    let mut d = Demos::for_net(&cfg.net);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xde30);
    let k = cfg.net.chunk;
    for (ti, name) in cfg.net.tasks.iter().enumerate() {
        let task: Task = name.parse()?;
        let mut env = MetaWorldEnv::new(task)?;
        let variants = TaskVariant::mt1_all(task, variant_seed);
        let expert = ScriptedExpert::new(task);
        for e in 0..cfg.demos_per_task {
            d.attempted += 1;
            let mut obs = env.reset(&Reset::variant(&variants[e % variants.len()]))?;
            let (mut seen, mut labels) = (Vec::new(), Vec::new());
            let mut success_at = None;
            for step in 0..dillo_sim::metaworld::MAX_PATH_LENGTH {
                let clean: Vec<f32> = expert
                    .act(&obs)
                    .iter()
                    .map(|a| a.clamp(-1.0, 1.0))
                    .collect();
                let noisy: Vec<f32> = clean
                    .iter()
                    .map(|a| (a + cfg.action_noise as f32 * randn(&mut rng)).clamp(-1.0, 1.0))
                    .collect();
                seen.push(obs.clone());
                labels.push(clean);
                let s = env.step(&noisy)?;
                obs = s.obs;
                if s.success && success_at.is_none() {
                    success_at = Some(step);
                }
                if success_at.is_some_and(|t| step >= t + k) || s.truncated {
                    break;
                }
            }
            if success_at.is_some() {
                d.add_episode(ti as u32, &seen, &labels)?;
            }
        }
    }
    Ok(d)
}

/// Trains an [`ActPolicy`] on demonstrations.
pub struct ActTrainer {
    cfg: ActConfig,
    policy: ActPolicy,
    opt: Adam,
    rng: ChaCha8Rng,
    updates: u64,
    progress: ActProgress,
}

impl ActTrainer {
    /// A fresh trainer.
    pub fn new(cfg: ActConfig, dev: &Device) -> Result<Self> {
        let policy = ActPolicy::new(cfg.net.clone(), cfg.seed, dev)?;
        let opt = Adam::new(&policy.ps, cfg.lr)?;
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(1)),
            cfg,
            policy,
            opt,
            updates: 0,
            progress: ActProgress::default(),
        })
    }

    /// The current policy.
    pub fn policy(&self) -> &ActPolicy {
        &self.policy
    }

    /// The learning rate at update `u` (see [`lr_schedule`]).
    pub fn lr_at(&self, u: usize) -> f64 {
        lr_schedule(&self.cfg, u)
    }

    /// One gradient step on a random batch; returns the loss (mean NLL per masked step).
    pub fn step(&mut self, demos: &Demos) -> Result<f32> {
        if demos.is_empty() {
            return Err(PolicyError::InvalidInput(
                "no demonstrations to train on".into(),
            ));
        }
        let net = &self.cfg.net;
        if (demos.obs_dim, demos.action_dim, demos.chunk)
            != (net.obs_dim, net.action_dim, net.chunk)
        {
            return Err(PolicyError::InvalidInput(format!(
                "demonstrations of {}-value observations, {}-value actions and {}-step chunks \
                 do not fit a network of {}, {} and {}",
                demos.obs_dim,
                demos.action_dim,
                demos.chunk,
                net.obs_dim,
                net.action_dim,
                net.chunk
            )));
        }
        let (b, k, od, ad) = (
            self.cfg.batch_size.min(demos.len()).max(1),
            net.chunk,
            net.obs_dim,
            net.action_dim,
        );
        let fd = net.feature_dim();
        let (mut o, mut ti, mut tg, mut mk) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..b {
            let i = self.rng.gen_range(0..demos.len());
            o.extend(net.features(&demos.obs[i * od..(i + 1) * od]));
            ti.push(demos.task[i]);
            tg.extend_from_slice(&demos.target[i * k * ad..(i + 1) * k * ad]);
            mk.extend_from_slice(&demos.mask[i * k..(i + 1) * k]);
        }
        let dev = self.policy.dev.clone();
        let loss = self.policy.nll(
            &Tensor::from_vec(o, (b, fd), &dev)?,
            &Tensor::from_vec(ti, b, &dev)?,
            &Tensor::from_vec(tg, (b, k, ad), &dev)?,
            &Tensor::from_vec(mk, (b, k), &dev)?,
        )?;
        let l = loss.to_scalar::<f32>()?;
        self.opt.set_lr(self.lr_at(self.updates as usize));
        self.opt
            .backward_step_clipped(&self.policy.ps, &loss, self.cfg.grad_clip)?;
        self.updates += 1;
        Ok(l)
    }

    /// Save the current policy as a checkpoint labelled `label`, with its measured success.
    fn save_snapshot(
        &mut self,
        dir: &Path,
        label: &str,
        tc: &crate::sac::PolicyTrainConfig,
        demos: &Demos,
        success: Option<SuccessStats>,
    ) -> Result<()> {
        let seeding = ExpertSeeding {
            episodes: demos.episodes,
            action_noise: self.cfg.action_noise,
            batch_fraction: 1.0,
            bc_warm_start: false,
            bc_weight: 0.0,
        };
        let m = &mut self.policy.meta;
        m.train_updates = self.updates;
        m.train_wall_s = self.progress.wall_s;
        m.train_env_steps = demos.len() as u64;
        m.expert_seeding = Some(seeding);
        m.command = tc.command.clone();
        m.label = label.to_string();
        m.measured_success = success;
        self.policy.save(dir)
    }

    /// Write the weights, the optimiser moments and the counters to `tc.out/resume`.
    fn save_resume(&self, tc: &crate::sac::PolicyTrainConfig) -> Result<()> {
        let mut t = self.policy.ps.tensors("");
        t.extend(self.opt.tensors(&self.policy.ps, "adam.")?);
        let meta = serde_json::json!({
            "kind": "dillo-policy/act-resume",
            "act": self.cfg,
            "updates": self.updates,
            "progress": self.progress,
        });
        checkpoint::save_folder(&tc.resume_dir(), &t, &meta)
    }

    /// Continue from a `resume/` folder written by a run with the same network and demonstrations.
    fn load_resume(&mut self, dir: &Path) -> Result<()> {
        let (t, meta) = checkpoint::load_folder(dir, &self.policy.dev)?;
        let cfg: ActConfig = serde_json::from_value(meta["act"].clone())
            .map_err(|e| PolicyError::ckpt(dir, format!("resume meta has no ACT config: {e}")))?;
        if cfg.net != self.cfg.net
            || cfg.demos_per_task != self.cfg.demos_per_task
            || cfg.action_noise != self.cfg.action_noise
            || cfg.seed != self.cfg.seed
        {
            return Err(PolicyError::ckpt(
                dir,
                "resume state was written with another ACT network, demonstration set or seed; \
                 use a new --out folder or the original settings",
            ));
        }
        let w = dir.join(checkpoint::WEIGHTS);
        self.policy.ps.load_from(&t, "", &w)?;
        self.opt.load_from(&self.policy.ps, &t, "adam.", &w)?;
        self.updates = serde_json::from_value(meta["updates"].clone())
            .map_err(|e| PolicyError::ckpt(dir, format!("resume meta has no update count: {e}")))?;
        self.progress = serde_json::from_value(meta["progress"].clone())
            .map_err(|e| PolicyError::ckpt(dir, format!("resume meta has no progress: {e}")))?;
        self.rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(1 + self.updates));
        Ok(())
    }

    /// Full MetaWorld run: collect the scripted experts' demonstrations on the training variants,
    /// then [`ActTrainer::train_on`] them, evaluating on MetaWorld's held-out variants
    /// (`tc.eval_variant_seed`). Returns the final per-task success.
    pub fn train(&mut self, tc: &crate::sac::PolicyTrainConfig) -> Result<PerTaskSuccess> {
        std::fs::create_dir_all(&tc.out).map_err(|e| PolicyError::io(&tc.out, e))?;
        let demos = collect_demos(&self.cfg, tc.train_variant_seed)?;
        eprintln!(
            "ACT demos: {}/{} successful episodes, {} samples",
            demos.episodes,
            demos.attempted,
            demos.len()
        );
        let variant_seed = tc.eval_variant_seed;
        self.train_on(tc, &demos, &mut |policy: &ActPolicy, episodes: usize| {
            eval::evaluate_all_tasks(
                policy,
                &EvalConfig {
                    episodes,
                    variant_seed,
                    seed: 7,
                    ..EvalConfig::default()
                },
            )
        })
    }

    /// Train on `demos` with a progress bar; every `tc.eval_every` updates `evaluate` every task
    /// with `tc.eval_episodes` episodes each (a line of `evals.jsonl`, the weights under `evals/`),
    /// saving `threshold-X.XX` when the pooled success first reaches each of `tc.thresholds`;
    /// write `resume/` every `tc.resume_every` updates (a killed run continues from there); finally
    /// evaluate with `tc.final_eval_episodes` per task and save `final`. `evaluate` is how the
    /// environment measures the policy (MetaWorld in-process, LIBERO through the bridge). Returns
    /// the final per-task success.
    pub fn train_on(
        &mut self,
        tc: &crate::sac::PolicyTrainConfig,
        demos: &Demos,
        evaluate: &mut ActEvaluator<'_>,
    ) -> Result<PerTaskSuccess> {
        let t0 = Instant::now();
        std::fs::create_dir_all(&tc.out).map_err(|e| PolicyError::io(&tc.out, e))?;
        let resume = tc.resume_dir();
        if resume.join(checkpoint::META).is_file() {
            self.load_resume(&resume)?;
            eprintln!(
                "resumed from {} at update {}",
                resume.display(),
                self.updates
            );
        }
        let wall_base = self.progress.wall_s;
        let pb = crate::sac::progress_bar(self.cfg.updates as u64, "updates", tc.progress);
        pb.set_position(self.updates);
        let log = |msg: String| crate::sac::log_line(&pb, msg);
        let evals_path = tc.out.join("evals.jsonl");
        let mut evals = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&evals_path)
            .map_err(|e| PolicyError::io(&evals_path, e))?;
        // Exponential moving average of the loss, started at the first update of this run.
        let mut ema: Option<f32> = None;
        while (self.updates as usize) < self.cfg.updates {
            let l = self.step(demos)?;
            let recent = *ema.insert(ema.map_or(l, |r| 0.98 * r + 0.02 * l));
            pb.inc(1);
            if self.updates % 50 == 0 {
                pb.set_message(format!("nll {recent:.3}"));
            }
            self.progress.wall_s = wall_base + t0.elapsed().as_secs_f64();
            if tc.eval_every > 0 && self.updates % tc.eval_every == 0 {
                let (per_task, pooled) = evaluate(&self.policy, tc.eval_episodes)?;
                let rec = ActEvalRecord {
                    updates: self.updates,
                    wall_s: self.progress.wall_s,
                    nll: recent as f64,
                    lr: self.lr_at(self.updates as usize),
                    success: pooled,
                    per_task: per_task.clone(),
                };
                use std::io::Write;
                writeln!(evals, "{}", serde_json::to_string(&rec)?)
                    .map_err(|e| PolicyError::io(&evals_path, e))?;
                let detail: Vec<String> = per_task
                    .iter()
                    .map(|(t, s)| format!("{t} {:.0} %", 100.0 * s.rate))
                    .collect();
                log(format!(
                    "[update {:>6}, {:>5.0} s] nll {recent:.3}; success {:.0} % ({})",
                    self.updates,
                    self.progress.wall_s,
                    100.0 * pooled.rate,
                    detail.join(", ")
                ));
                if tc.keep_eval_checkpoints {
                    let dir = tc
                        .out
                        .join("evals")
                        .join(format!("step-{:09}", self.updates));
                    self.save_snapshot(&dir, "periodic-eval", tc, demos, Some(pooled))?;
                }
                for &th in &tc.thresholds {
                    if pooled.rate >= th && !self.progress.thresholds_hit.contains(&th) {
                        self.progress.thresholds_hit.push(th);
                        let label = format!("threshold-{th:.2}");
                        self.save_snapshot(&tc.out.join(&label), &label, tc, demos, Some(pooled))?;
                        log(format!("saved {label} ({pooled})"));
                    }
                }
            }
            if tc.resume_every > 0 && self.updates % tc.resume_every == 0 {
                self.save_resume(tc)?;
            }
        }
        pb.finish_and_clear();
        self.progress.wall_s = wall_base + t0.elapsed().as_secs_f64();
        let (out, pooled) = evaluate(&self.policy, tc.final_eval_episodes)?;
        for (task, st) in &out {
            eprintln!("ACT {task}: {st}");
        }
        self.save_snapshot(&tc.out.join("final"), "final", tc, demos, Some(pooled))?;
        self.save_resume(tc)?;
        crate::checkpoint::write_json_atomically(
            &tc.out.join("per_task_success.json"),
            &serde_json::to_value(&out)?,
        )?;
        Ok(out)
    }
}

/// Counters saved with the ACT resume state.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct ActProgress {
    wall_s: f64,
    thresholds_hit: Vec<f64>,
}

/// One periodic evaluation of an ACT run (a line of `evals.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActEvalRecord {
    /// Gradient updates so far.
    pub updates: u64,
    /// Training wall time so far, seconds.
    pub wall_s: f64,
    /// Smoothed training loss (mean NLL per step).
    pub nll: f64,
    /// Learning rate at this update.
    pub lr: f64,
    /// Success pooled over all tasks.
    pub success: SuccessStats,
    /// Success per task.
    pub per_task: PerTaskSuccess,
}

/// How [`ActTrainer::train_on`] measures a policy: `(policy, episodes per task)` -> per-task and
/// pooled success.
pub type ActEvaluator<'a> =
    dyn FnMut(&ActPolicy, usize) -> Result<(PerTaskSuccess, SuccessStats)> + 'a;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_relative_features_the_input_is_the_normalised_observation() {
        let mut net = ActNet {
            obs_dim: 3,
            tokens: vec![(0, 3)],
            ..ActNet::default()
        };
        assert_eq!(net.feature_dim(), 3);
        assert_eq!(net.features(&[1.0, 2.0, 3.0]), vec![1.0, 2.0, 3.0]);
        assert_eq!(net.token_ranges(), vec![(0, 3)]);
        net.obs_norm = Some((vec![1.0, 0.0, 1.0], vec![2.0, 1.0, 0.5]));
        assert_eq!(net.features(&[1.0, 2.0, 3.0]), vec![0.0, 2.0, 4.0]);
        // the default network serialises exactly as before the option existed
        let json = serde_json::to_value(ActNet::default()).unwrap();
        assert!(json.get("rel").is_none());
    }

    #[test]
    fn relative_features_become_tokens_and_are_normalised() {
        let net = ActNet {
            obs_dim: 4,
            tokens: vec![(0, 2), (2, 4)],
            rel: vec![(2, 0, 2)],
            modes: 2,
            chunk: 3,
            action_dim: 2,
            ..ActNet::default()
        };
        assert_eq!(net.feature_dim(), 6);
        assert_eq!(
            net.raw_features(&[1.0, 2.0, 4.0, 7.0]),
            vec![1.0, 2.0, 4.0, 7.0, 3.0, 5.0]
        );
        assert_eq!(net.token_ranges(), vec![(0, 2), (2, 4), (4, 6)]);
        let mut d = Demos::for_net(&net);
        let obs = vec![vec![0.0, 0.0, 1.0, 1.0], vec![0.0, 0.0, 3.0, 3.0]];
        let labels = vec![vec![0.1, 0.2], vec![0.3, 0.4]];
        d.add_episode(0, &obs, &labels).unwrap();
        let (mean, std) = d.feature_normalization(&net).unwrap();
        assert_eq!(mean, vec![0.0, 0.0, 2.0, 2.0, 2.0, 2.0]);
        assert_eq!(&std[2..], &[1.0, 1.0, 1.0, 1.0]);
        let normed = ActNet {
            obs_norm: Some((mean, std)),
            ..net.clone()
        };
        let p = ActPolicy::new(normed, 0, &Device::Cpu).unwrap();
        let z = p.encode("soccer-v3", &[0.0, 0.0, 1.0, 1.0]).unwrap();
        let c = p.act(&z, "soccer-v3", &[0.0, 0.0, 1.0, 1.0]).unwrap();
        assert_eq!(c.into_vec().len(), 6);
        // a normalisation of the observation alone no longer fits the network's input
        let short = ActNet {
            obs_norm: d.normalization(),
            ..net.clone()
        };
        assert!(ActPolicy::new(short, 0, &Device::Cpu).is_err());
        // a relative feature must lie inside the observation
        let bad = ActNet {
            rel: vec![(3, 0, 2)],
            ..net
        };
        assert!(ActPolicy::new(bad, 0, &Device::Cpu).is_err());
    }
}
