//! The SAC trainer: replay, updates, periodic evaluation, threshold checkpoints and resume.
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use dillo_nn::{randn, AdamW, OptimizerState, Params};
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::metaworld::{ACTION_DIM, MAX_PATH_LENGTH, OBS_DIM};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::SacConfig;
use super::net::{Critic, SacNet};
use super::policy::SacPolicy;
use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::eval::{self, EvalConfig};
use crate::replay::ReplayBuffer;
use crate::run::{log_line, progress_bar, PolicyTrainConfig};
use crate::types::{ExpertSeeding, SuccessStats};
use crate::Policy;

/// Where the resume state keeps each optimiser's moments.
const OPT_ACTOR: &str = "adam.actor.";
const OPT_CRITIC: &str = "adam.critic.";
const OPT_ALPHA: &str = "adam.alpha.";

/// One periodic evaluation (a line of `evals.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Env steps so far.
    pub env_steps: u64,
    /// Gradient updates so far.
    pub updates: u64,
    /// Training wall time so far, seconds.
    pub wall_s: f64,
    /// The measurement.
    pub success: SuccessStats,
    /// Mean training-episode return over the last interval.
    pub train_return: f64,
    /// Current temperature.
    pub alpha: f64,
    /// Mean critic loss over the last interval.
    pub critic_loss: f64,
    /// Mean milliseconds per gradient update over the last interval.
    pub ms_per_update: f64,
}

/// `meta.json` of a SAC run's `resume/` folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeMeta {
    /// Always [`RESUME_KIND`].
    kind: String,
    task: Task,
    sac: SacConfig,
    progress: Progress,
}

const RESUME_KIND: &str = "dillo-policy/sac-resume";

/// Counters saved with the resume state.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(super) struct Progress {
    pub(super) env_steps: u64,
    pub(super) decisions: u64,
    pub(super) updates: u64,
    pub(super) episodes: u64,
    pub(super) wall_s: f64,
    pub(super) thresholds_hit: Vec<f64>,
    pub(super) next_eval: u64,
    pub(super) next_resume: u64,
}

/// The learner: actor (as a [`SacPolicy`]), critics, targets, temperature, optimisers, buffers.
pub struct SacTrainer {
    pub(super) cfg: SacConfig,
    pub(super) task: Task,
    pub(super) dev: Device,
    pub(super) policy: SacPolicy,
    pub(super) critic_ps: Params,
    pub(super) critic: Critic,
    pub(super) target_ps: Params,
    pub(super) target: Critic,
    pub(super) log_alpha_ps: Params,
    pub(super) log_alpha: Var,
    pub(super) opt_actor: AdamW,
    pub(super) opt_critic: AdamW,
    pub(super) opt_alpha: AdamW,
    pub(super) buffer: ReplayBuffer,
    pub(super) expert: ReplayBuffer,
    pub(super) rng: ChaCha8Rng,
    pub(super) target_entropy: f64,
    pub(super) progress: Progress,
}

/// Statistics of one gradient update.
#[derive(Debug, Clone, Copy)]
pub struct UpdateStats {
    /// Twin-critic MSE.
    pub critic_loss: f32,
    /// Actor loss.
    pub actor_loss: f32,
    /// Temperature after the update.
    pub alpha: f32,
}

impl SacTrainer {
    /// A fresh learner for `task`.
    pub fn new(task: Task, cfg: SacConfig, dev: &Device) -> Result<Self> {
        if cfg.batch_size == 0 || cfg.k == 0 || cfg.hidden == 0 || !(0.0..1.0).contains(&cfg.gamma)
        {
            return Err(PolicyError::InvalidConfig(format!(
                "batch_size, k and hidden must be positive and gamma in [0, 1): {cfg:?}"
            )));
        }
        if !(cfg.lr.is_finite() && cfg.lr > 0.0) {
            return Err(PolicyError::InvalidConfig(format!(
                "lr must be a finite number > 0, not {}",
                cfg.lr
            )));
        }
        if cfg.bc_weight < 0.0 || !cfg.bc_weight.is_finite() {
            return Err(PolicyError::InvalidConfig(format!(
                "bc_weight must be a finite number >= 0, not {}",
                cfg.bc_weight
            )));
        }
        if !(0.0..=1.0).contains(&cfg.expert_fraction) || cfg.init_alpha <= 0.0 {
            return Err(PolicyError::InvalidConfig(
                "expert_fraction must lie in [0, 1] and init_alpha be > 0".into(),
            ));
        }
        let net = SacNet {
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
            k: cfg.k,
            hidden: cfg.hidden,
        };
        let policy = SacPolicy::new(task.name(), net.clone(), cfg.seed, dev)?;
        let critic_ps = Params::new(cfg.seed ^ 0x5eed_c417, dev);
        let critic = Critic::new(&net, critic_ps.builder())?;
        // The target starts as a copy of the critic.
        let target_ps = Params::new(0, dev);
        let target = Critic::new(&net, target_ps.builder())?;
        target_ps.soft_update_from(&critic_ps, 1.0)?;
        let log_alpha_ps = Params::new(0, dev);
        log_alpha_ps.builder().get_with_hints(
            1,
            "log_alpha",
            candle_nn::Init::Const(cfg.init_alpha.ln()),
        )?;
        let log_alpha = log_alpha_ps.var("log_alpha").expect("just created");
        let opt_actor = AdamW::adam(policy.ps.vars(), cfg.lr)?;
        let opt_critic = AdamW::adam(critic_ps.vars(), cfg.lr)?;
        let opt_alpha = AdamW::adam(log_alpha_ps.vars(), cfg.lr)?;
        let chunk_dim = net.chunk_dim();
        Ok(Self {
            target_entropy: cfg.target_entropy.unwrap_or(-(chunk_dim as f64)),
            buffer: ReplayBuffer::new(OBS_DIM, chunk_dim, cfg.buffer_capacity),
            expert: ReplayBuffer::new(
                OBS_DIM,
                chunk_dim,
                cfg.expert_episodes.max(1) * MAX_PATH_LENGTH,
            ),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(1)),
            cfg,
            task,
            dev: dev.clone(),
            policy,
            critic_ps,
            critic,
            target_ps,
            target,
            log_alpha_ps,
            log_alpha,
            opt_actor,
            opt_critic,
            opt_alpha,
            progress: Progress::default(),
        })
    }

    /// The current actor.
    pub fn policy(&self) -> &SacPolicy {
        &self.policy
    }

    /// The current temperature.
    pub fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// Transitions in the replay buffer (agent, expert).
    pub fn buffer_lens(&self) -> (usize, usize) {
        (self.buffer.len(), self.expert.len())
    }

    pub(super) fn expert_seeding(&self) -> Option<ExpertSeeding> {
        (self.cfg.expert_episodes > 0).then_some(ExpertSeeding {
            episodes: self.cfg.expert_episodes,
            action_noise: self.cfg.expert_action_noise,
            batch_fraction: self.cfg.expert_fraction,
            bc_warm_start: self.cfg.bc_warm_start_updates > 0,
            bc_weight: self.cfg.bc_weight,
        })
    }

    /// Fill the expert buffer with `cfg.expert_episodes` noisy scripted-expert episodes on training
    /// variants; returns how many succeeded.
    pub fn seed_with_expert(
        &mut self,
        env: &mut MetaWorldEnv,
        variants: &[TaskVariant],
    ) -> Result<usize> {
        let expert = ScriptedExpert::new(self.task);
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0x00e4_be27);
        let (k, gamma) = (self.cfg.k, self.cfg.gamma);
        let noise = self.cfg.expert_action_noise as f32;
        let mut ok = 0;
        for e in 0..self.cfg.expert_episodes {
            let mut obs = env.reset(&Reset::variant(&variants[e % variants.len()]))?;
            let mut clock = EpisodeClock::default();
            loop {
                let start = obs.clone();
                let mut chunk = Vec::with_capacity(k * ACTION_DIM);
                let ran = execute_chunk(env, &mut obs, &mut clock, &self.cfg, |obs, _| {
                    let a: Vec<f32> = expert
                        .act(obs)
                        .iter()
                        .map(|&x| (x + noise * randn(&mut rng)).clamp(-1.0, 1.0))
                        .collect();
                    chunk.extend_from_slice(&a);
                    a
                })?;
                // Pad a chunk cut short with zeros (never executed; the discount covers its length).
                chunk.resize(k * ACTION_DIM, 0.0);
                let discount = gamma.powi(ran.len as i32) as f32;
                self.expert
                    .push(&start, &chunk, ran.scaled_reward as f32, &obs, discount);
                if ran.ended {
                    break;
                }
            }
            ok += clock.success_at.is_some() as usize;
        }
        Ok(ok)
    }

    /// Behaviour-clone the actor's mean onto the expert buffer for `updates` steps; returns the last loss.
    pub fn bc_warm_start(&mut self, updates: usize) -> Result<f32> {
        let mut last = f32::NAN;
        for _ in 0..updates {
            let b = self
                .expert
                .sample(self.cfg.batch_size, &mut self.rng, &self.dev)?;
            let (mu, _) = self.policy.actor.heads(&self.policy.actor.trunk(&b.obs)?)?;
            let loss = (mu.tanh()? - &b.act)?.sqr()?.mean_all()?;
            last = loss.to_scalar::<f32>()?;
            self.opt_actor.backward_step(&loss)?;
        }
        Ok(last)
    }

    /// One SAC gradient update (critics, actor, temperature, targets).
    pub fn update(&mut self) -> Result<UpdateStats> {
        let frac = if self.expert.is_empty() {
            0.0
        } else {
            self.cfg.expert_fraction
        };
        let b = self.buffer.sample_mixed(
            Some(&self.expert),
            frac,
            self.cfg.batch_size,
            &mut self.rng,
            &self.dev,
        )?;
        let alpha = self.log_alpha.as_tensor().exp()?.detach();
        // Critic target.
        let (next_a, next_logp) = self.policy.actor.sample(&b.next_obs, &mut self.rng)?;
        let (t1, t2) = self.target.forward(&b.next_obs, &next_a.detach(), true)?;
        let soft = (t1.minimum(&t2)? - next_logp.broadcast_mul(&alpha)?)?;
        let y = (&b.rew + (&b.discount * soft)?)?.detach();
        let (q1, q2) = self.critic.forward(&b.obs, &b.act, false)?;
        let critic_loss = ((q1 - &y)?.sqr()?.mean_all()? + (q2 - &y)?.sqr()?.mean_all()?)?;
        self.opt_critic.backward_step(&critic_loss)?;
        // Actor: the critic's weights enter as constants (their gradients would be discarded).
        let (a, logp) = self.policy.actor.sample(&b.obs, &mut self.rng)?;
        let (p1, p2) = self.critic.forward(&b.obs, &a, true)?;
        let q = p1.minimum(&p2)?;
        let mut actor_loss = (logp.broadcast_mul(&alpha)? - &q)?.mean_all()?;
        if self.cfg.bc_weight > 0.0 && !self.expert.is_empty() {
            let scale = q.abs()?.mean_all()?.to_scalar::<f32>()?.max(1e-3) as f64;
            let e = self
                .expert
                .sample(self.cfg.batch_size / 2, &mut self.rng, &self.dev)?;
            let (mu, _) = self.policy.actor.heads(&self.policy.actor.trunk(&e.obs)?)?;
            let bc = (mu.tanh()? - &e.act)?.sqr()?.mean_all()?;
            actor_loss = ((actor_loss / scale)? + (bc * self.cfg.bc_weight)?)?;
        }
        self.opt_actor.backward_step(&actor_loss)?;
        // Temperature.
        let gap = (logp.detach() + self.target_entropy)?;
        let alpha_loss = (gap.broadcast_mul(self.log_alpha.as_tensor())?.mean_all()? * -1.0)?;
        self.opt_alpha.backward_step(&alpha_loss)?;
        self.target_ps
            .soft_update_from(&self.critic_ps, self.cfg.tau)?;
        self.progress.updates += 1;
        Ok(UpdateStats {
            critic_loss: critic_loss.to_scalar::<f32>()?,
            actor_loss: actor_loss.to_scalar::<f32>()?,
            alpha: self.alpha()? as f32,
        })
    }

    pub(super) fn snapshot_policy(
        &self,
        label: &str,
        tc: &PolicyTrainConfig,
        success: Option<SuccessStats>,
    ) -> Result<SacPolicy> {
        let mut p = SacPolicy::new(self.task.name(), self.policy.net.clone(), 0, &self.dev)?;
        p.ps.soft_update_from(&self.policy.ps, 1.0)?;
        p.meta.train_env_steps = self.progress.env_steps;
        p.meta.train_updates = self.progress.updates;
        p.meta.train_wall_s = self.progress.wall_s;
        p.meta.measured_success = success;
        p.meta.expert_seeding = self.expert_seeding();
        p.meta.command = tc.command.clone();
        p.meta.label = label.to_string();
        Ok(p)
    }

    /// Write everything needed to continue: networks, targets, temperature, optimiser moments,
    /// replay buffer, counters.
    pub(super) fn save_resume(&self, tc: &PolicyTrainConfig) -> Result<()> {
        let mut t: HashMap<String, Tensor> = self.policy.ps.tensors("");
        t.extend(self.critic_ps.tensors(""));
        t.extend(self.target_ps.tensors("target."));
        t.extend(self.log_alpha_ps.tensors(""));
        t.extend(self.opt_actor.state().to_tensors(OPT_ACTOR)?);
        t.extend(self.opt_critic.state().to_tensors(OPT_CRITIC)?);
        t.extend(self.opt_alpha.state().to_tensors(OPT_ALPHA)?);
        t.extend(self.buffer.tensors("replay.")?);
        let meta = ResumeMeta {
            kind: RESUME_KIND.into(),
            task: self.task,
            sac: self.cfg.clone(),
            progress: self.progress.clone(),
        };
        checkpoint::save_folder(&tc.resume_dir(), &t, &serde_json::to_value(&meta)?)
    }

    /// Continue from `dir` (a `resume/` folder); the configuration must match.
    pub(super) fn load_resume(&mut self, dir: &Path) -> Result<()> {
        let (t, meta) = checkpoint::load_folder(dir, &self.dev)?;
        let meta: ResumeMeta = serde_json::from_value(meta).map_err(|e| {
            PolicyError::ckpt(dir, format!("meta.json is not a SAC resume state: {e}"))
        })?;
        let (task, cfg) = (meta.task, &meta.sac);
        if task != self.task || cfg.k != self.cfg.k || cfg.hidden != self.cfg.hidden {
            return Err(PolicyError::ckpt(
                dir,
                format!(
                    "resume state is for {task} with k={} hidden={}, this run is {} with k={} hidden={}",
                    cfg.k, cfg.hidden, self.task, self.cfg.k, self.cfg.hidden
                ),
            ));
        }
        let w = dir.join(checkpoint::WEIGHTS);
        checkpoint::refuse_legacy_optimizer(&t, &w)?;
        checkpoint::load_params(&self.policy.ps, &t, "", &w)?;
        checkpoint::load_params(&self.critic_ps, &t, "", &w)?;
        checkpoint::load_params(&self.target_ps, &t, "target.", &w)?;
        checkpoint::load_params(&self.log_alpha_ps, &t, "", &w)?;
        for (opt, prefix) in [
            (&mut self.opt_actor, OPT_ACTOR),
            (&mut self.opt_critic, OPT_CRITIC),
            (&mut self.opt_alpha, OPT_ALPHA),
        ] {
            OptimizerState::from_tensors(&t, prefix)
                .and_then(|s| opt.restore(s))
                .map_err(|e| PolicyError::ckpt(&w, e.to_string()))?;
        }
        self.buffer.load_from(&t, "replay.", &w)?;
        self.progress = meta.progress;
        self.rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(self.progress.env_steps));
        Ok(())
    }

    /// Train: resumes from `tc.out/resume` when present, evaluates every `eval_every` env steps,
    /// saves `threshold-X.XX` checkpoints when evaluated success first reaches each threshold and
    /// `final` at the end. Returns the final evaluation.
    pub fn train(&mut self, tc: &PolicyTrainConfig) -> Result<SuccessStats> {
        let t0 = Instant::now();
        std::fs::create_dir_all(&tc.out).map_err(|e| PolicyError::io(&tc.out, e))?;
        let mut env = MetaWorldEnv::new(self.task)?;
        let variants = TaskVariant::mt1_all(self.task, tc.train_variant_seed);
        let pb = progress_bar(tc.total_env_steps, "env steps", tc.progress);
        if self.cfg.expert_episodes > 0 {
            let ok = self.seed_with_expert(&mut env, &variants)?;
            log_line(
                &pb,
                format!(
                    "expert buffer: {} episodes ({ok} successful), {} chunk transitions",
                    self.cfg.expert_episodes,
                    self.expert.len()
                ),
            );
        }
        let resume = tc.resume_dir();
        let resumed = resume.join(checkpoint::META).is_file();
        if resumed {
            self.load_resume(&resume)?;
            log_line(
                &pb,
                format!(
                    "resumed from {} at {} env steps ({} updates, {} transitions)",
                    resume.display(),
                    self.progress.env_steps,
                    self.progress.updates,
                    self.buffer.len()
                ),
            );
        } else if self.cfg.bc_warm_start_updates > 0 && !self.expert.is_empty() {
            let l = self.bc_warm_start(self.cfg.bc_warm_start_updates)?;
            log_line(
                &pb,
                format!(
                    "BC warm start: {} updates, final MSE {l:.4}",
                    self.cfg.bc_warm_start_updates
                ),
            );
        }
        if self.progress.next_eval == 0 {
            self.progress.next_eval = tc.eval_every;
            self.progress.next_resume = tc.resume_every;
        }
        let wall_base = self.progress.wall_s;
        pb.set_position(self.progress.env_steps);
        let (k, gamma) = (self.cfg.k, self.cfg.gamma);
        let eval_cfg = |episodes: usize| EvalConfig {
            episodes,
            variant_seed: tc.eval_variant_seed,
            seed: 7,
            ..EvalConfig::default()
        };
        let mut eval_env = MetaWorldEnv::new(self.task)?;
        let (mut ret_sum, mut ret_n, mut closs_sum, mut n_upd, mut upd_time) =
            (0.0, 0usize, 0.0, 0usize, 0.0);
        let mut evals = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(tc.out.join("evals.jsonl"))
            .map_err(|e| PolicyError::io(tc.out.join("evals.jsonl"), e))?;
        while self.progress.env_steps < tc.total_env_steps {
            // One episode.
            let variant = &variants[self.rng.gen_range(0..variants.len())];
            let mut obs = env.reset(&Reset::variant(variant))?;
            let (mut clock, mut ep_ret) = (EpisodeClock::default(), 0.0);
            loop {
                let chunk: Vec<f32> =
                    if (self.progress.decisions as usize) < self.cfg.warmup_decisions {
                        (0..k * ACTION_DIM)
                            .map(|_| self.rng.gen_range(-1.0f32..=1.0))
                            .collect()
                    } else {
                        self.policy.sample_for_obs(&obs, &mut self.rng)?
                    };
                let start = obs.clone();
                let ran = execute_chunk(&mut env, &mut obs, &mut clock, &self.cfg, |_, i| {
                    chunk[i * ACTION_DIM..(i + 1) * ACTION_DIM].to_vec()
                })?;
                let (len, end) = (ran.len, ran.ended);
                ep_ret += ran.reward;
                let discount = gamma.powi(len as i32) as f32;
                self.buffer
                    .push(&start, &chunk, ran.scaled_reward as f32, &obs, discount);
                self.progress.decisions += 1;
                self.progress.env_steps += len as u64;
                pb.inc(len as u64);
                if self.progress.decisions as usize >= self.cfg.warmup_decisions
                    && self.buffer.len() + self.expert.len() >= self.cfg.batch_size
                {
                    let tu = Instant::now();
                    for _ in 0..self.cfg.updates_per_decision {
                        let s = self.update()?;
                        closs_sum += s.critic_loss as f64;
                        n_upd += 1;
                    }
                    upd_time += tu.elapsed().as_secs_f64();
                }
                if end || self.progress.env_steps >= tc.total_env_steps {
                    break;
                }
            }
            self.progress.episodes += 1;
            ret_sum += ep_ret;
            ret_n += 1;
            self.progress.wall_s = wall_base + t0.elapsed().as_secs_f64();
            // Periodic evaluation and threshold checkpoints.
            if self.progress.env_steps >= self.progress.next_eval {
                self.progress.next_eval += tc.eval_every;
                let st = eval::evaluate(&self.policy, &mut eval_env, &eval_cfg(tc.eval_episodes))?;
                let rec = EvalRecord {
                    env_steps: self.progress.env_steps,
                    updates: self.progress.updates,
                    wall_s: self.progress.wall_s,
                    success: st,
                    train_return: ret_sum / ret_n.max(1) as f64,
                    alpha: self.alpha()?,
                    critic_loss: closs_sum / n_upd.max(1) as f64,
                    ms_per_update: 1000.0 * upd_time / n_upd.max(1) as f64,
                };
                use std::io::Write;
                writeln!(evals, "{}", serde_json::to_string(&rec)?)
                    .map_err(|e| PolicyError::io(tc.out.join("evals.jsonl"), e))?;
                log_line(&pb, format!(
                    "[{:>7} steps, {:>6.0} s] eval success {st}; train return {:.0}, alpha {:.4}, critic loss {:.3}, {:.2} ms/update",
                    rec.env_steps, rec.wall_s, rec.train_return, rec.alpha, rec.critic_loss, rec.ms_per_update
                ));
                pb.set_message(format!("success {:.0} %", 100.0 * st.rate));
                (ret_sum, ret_n, closs_sum, n_upd, upd_time) = (0.0, 0, 0.0, 0, 0.0);
                if tc.keep_eval_checkpoints {
                    let dir = tc
                        .out
                        .join("evals")
                        .join(format!("step-{:09}", self.progress.env_steps));
                    self.snapshot_policy("periodic-eval", tc, Some(st))?
                        .save(&dir)?;
                }
                for &th in &tc.thresholds {
                    if st.rate >= th && !self.progress.thresholds_hit.contains(&th) {
                        self.progress.thresholds_hit.push(th);
                        let label = format!("threshold-{th:.2}");
                        self.snapshot_policy(&label, tc, Some(st))?
                            .save(&tc.out.join(&label))?;
                        log_line(&pb, format!("saved {label} ({st})"));
                    }
                }
            }
            if self.progress.env_steps >= self.progress.next_resume {
                self.progress.next_resume += tc.resume_every;
                self.save_resume(tc)?;
            }
        }
        pb.finish_and_clear();
        self.progress.wall_s = wall_base + t0.elapsed().as_secs_f64();
        let st = eval::evaluate(
            &self.policy,
            &mut eval_env,
            &eval_cfg(tc.final_eval_episodes),
        )?;
        self.snapshot_policy("final", tc, Some(st))?
            .save(&tc.out.join("final"))?;
        self.save_resume(tc)?;
        log_line(
            &pb,
            format!(
                "final: {st} after {} env steps, {} updates, {:.0} s",
                self.progress.env_steps, self.progress.updates, self.progress.wall_s
            ),
        );
        Ok(st)
    }
}

/// Where an episode stands: steps taken and the step of its first success.
#[derive(Debug, Default)]
struct EpisodeClock {
    steps: usize,
    success_at: Option<usize>,
}

/// What executing one chunk did.
struct ChunkRun {
    /// Reward times [`SacConfig::reward_scale`], summed over the steps.
    scaled_reward: f64,
    /// Reward, summed over the steps.
    reward: f64,
    /// Steps executed (fewer than k when the episode ended).
    len: usize,
    /// Whether the episode ended: truncated, or `post_success_steps` after its first success.
    ended: bool,
}

/// Execute up to `cfg.k` actions, `action(obs, i)` giving the `i`-th from the current
/// observation, and stop early when the episode ends. `obs` becomes the last observation.
fn execute_chunk(
    env: &mut MetaWorldEnv,
    obs: &mut Vec<f64>,
    clock: &mut EpisodeClock,
    cfg: &SacConfig,
    mut action: impl FnMut(&[f64], usize) -> Vec<f32>,
) -> Result<ChunkRun> {
    let mut run = ChunkRun {
        scaled_reward: 0.0,
        reward: 0.0,
        len: 0,
        ended: false,
    };
    for i in 0..cfg.k {
        let s = env.step(&action(obs, i))?;
        run.scaled_reward += s.reward * cfg.reward_scale;
        run.reward += s.reward;
        run.len += 1;
        clock.steps += 1;
        *obs = s.obs;
        if s.success && clock.success_at.is_none() {
            clock.success_at = Some(clock.steps);
        }
        if s.truncated
            || clock
                .success_at
                .is_some_and(|t| clock.steps >= t + cfg.post_success_steps)
        {
            run.ended = true;
            break;
        }
    }
    Ok(run)
}
