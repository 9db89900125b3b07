//! Training an ACT policy: batches of demonstrations, AdamW with warm-up, cosine decay and
//! clipping, periodic closed-loop evaluation, threshold checkpoints and resume.
use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use dillo_nn::{AdamW, OptimizerState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::{lr_schedule, ActConfig};
use super::demos::{collect_demos, Demos};
use super::policy::ActPolicy;
use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::eval::{self, EvalConfig, PerTaskSuccess};
use crate::types::{ExpertSeeding, SuccessStats};
use crate::Policy;

/// Where the resume state keeps the optimiser's moments.
const OPT: &str = "adam.";

/// Trains an [`ActPolicy`] on demonstrations.
pub struct ActTrainer {
    cfg: ActConfig,
    policy: ActPolicy,
    opt: AdamW,
    rng: ChaCha8Rng,
    updates: u64,
    progress: ActProgress,
}

impl ActTrainer {
    /// A fresh trainer.
    pub fn new(cfg: ActConfig, dev: &Device) -> Result<Self> {
        let policy = ActPolicy::new(cfg.net.clone(), cfg.seed, dev)?;
        let opt = AdamW::adam(policy.ps.vars(), cfg.lr)?;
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
        self.opt
            .set_learning_rate(self.lr_at(self.updates as usize));
        self.opt.backward_step_clipped(&loss, self.cfg.grad_clip)?;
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
        t.extend(self.opt.state().to_tensors(OPT)?);
        let meta = ResumeMeta {
            kind: RESUME_KIND.into(),
            act: self.cfg.clone(),
            updates: self.updates,
            progress: self.progress.clone(),
        };
        checkpoint::save_folder(&tc.resume_dir(), &t, &serde_json::to_value(&meta)?)
    }

    /// Continue from a `resume/` folder written by a run with the same network and demonstrations.
    fn load_resume(&mut self, dir: &Path) -> Result<()> {
        let (t, meta) = checkpoint::load_folder(dir, &self.policy.dev)?;
        let meta: ResumeMeta = serde_json::from_value(meta).map_err(|e| {
            PolicyError::ckpt(dir, format!("meta.json is not an ACT resume state: {e}"))
        })?;
        let cfg = &meta.act;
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
        checkpoint::refuse_legacy_optimizer(&t, &w)?;
        checkpoint::load_params(&self.policy.ps, &t, "", &w)?;
        OptimizerState::from_tensors(&t, OPT)
            .and_then(|s| self.opt.restore(s))
            .map_err(|e| PolicyError::ckpt(&w, e.to_string()))?;
        self.updates = meta.updates;
        self.progress = meta.progress;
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

/// `meta.json` of an ACT run's `resume/` folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeMeta {
    /// Always [`RESUME_KIND`].
    kind: String,
    act: ActConfig,
    updates: u64,
    progress: ActProgress,
}

const RESUME_KIND: &str = "dillo-policy/act-resume";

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
