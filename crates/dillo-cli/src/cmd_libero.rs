//! `dillo libero`: the DILLO pipeline on LIBERO through the environment bridge — ACT from the
//! scripted demonstrations, success per checkpoint and suite, decision-step collection and paired
//! steering. Annotation, student training and evaluation are the usual `dillo annotate`,
//! `dillo train` and `dillo eval` on the collected dataset.
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_bridge::{libero, BridgeCommand, BridgePool};
use dillo_libero::suites::{self, plan};
use dillo_libero::{act, collect, rollout, steer};
use dillo_policy::act::ActConfig;
use dillo_policy::sac::PolicyTrainConfig;
use dillo_policy::{checkpoint, Device, Policy};
use dillo_steer::{Describe, Judge};

#[derive(Args)]
pub struct LiberoArgs {
    #[command(subcommand)]
    command: LiberoCommand,
}

/// The LIBERO processes to start.
#[derive(Args, Clone)]
struct Workers {
    /// Worker processes (each a LIBERO environment, ~2.5 GB of memory).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Seconds to wait for a process's first answer (imports, scene loading).
    #[arg(long, default_value_t = 300.0)]
    startup_timeout: f64,
    /// Seconds to wait for any other answer (a new task's scene loads on first use).
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
}

impl Workers {
    /// A pool serving the suites of `tasks` only (fewer scenes to load).
    fn spawn(&self, tasks: &[String]) -> Result<BridgePool> {
        if self.workers == 0 {
            bail!("--workers must be at least 1");
        }
        let mut suites: Vec<&str> = tasks.iter().map(|t| suites::suite_of(t)).collect();
        suites.sort_unstable();
        suites.dedup();
        let mut cmd: BridgeCommand = libero::libero_command(Some(&suites.join(",")))?;
        crate::cmd_bridge::set_timeouts(&mut cmd, self.startup_timeout, self.timeout)?;
        let mut pool =
            BridgePool::spawn(&cmd, self.workers, None).with_context(|| cmd.display())?;
        // every worker runs the same command: the first one's HELLO speaks for all
        let known = &pool.envs_mut()[0].hello().tasks;
        if let Some(t) = tasks.iter().find(|t| !known.contains(t)) {
            bail!("LIBERO has no task '{t}' (see `dillo bridge info --libero`)");
        }
        Ok(pool)
    }
}

#[derive(Subcommand)]
enum LiberoCommand {
    /// Record scripted-expert demonstrations (as `dillo bridge demos --libero`) from sampled
    /// initial states (50 and above: fresh placements from LIBERO's own sampler), so that no
    /// demonstration starts where an evaluation, the collection or steering does.
    Demos {
        /// Tasks (comma-separated; default: every task of `--suites`).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Suites whose tasks to record when `--tasks` is not given (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "libero_object")]
        suites: Vec<String>,
        /// Episodes (initial states) per task.
        #[arg(long, default_value_t = 40)]
        episodes_per_task: usize,
        /// First initial state (below 50: LIBERO's fixed states, which later stages use).
        #[arg(long, default_value_t = suites::SAMPLED_FIRST_INIT)]
        first_init: usize,
        /// Std of the Gaussian noise on executed actions.
        #[arg(long, default_value_t = dillo_bridge::demos::DemoConfig::default().action_noise)]
        action_noise: f64,
        /// Seed of the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder (replaced atomically).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        workers: Workers,
    },
    /// Train the ACT policy on all tasks of a demonstration folder (`dillo bridge demos --libero`),
    /// evaluating through the bridge on initial states no demonstration used; checkpoints at the
    /// success thresholds, every periodic evaluation's weights under OUT/evals, and OUT/final.
    TrainAct {
        /// Demonstration folder.
        #[arg(long)]
        demos: PathBuf,
        /// Output folder (resumes from OUT/resume).
        #[arg(long)]
        out: PathBuf,
        /// Gradient updates.
        #[arg(long, default_value_t = 3000)]
        updates: usize,
        /// Batch size.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Evaluate every this many updates (0 = only at the end).
        #[arg(long, default_value_t = 500)]
        eval_every: u64,
        /// Episodes per task at each periodic evaluation.
        #[arg(long, default_value_t = 1)]
        eval_episodes: usize,
        /// Episodes per task at the final evaluation.
        #[arg(long, default_value_t = 2)]
        final_eval_episodes: usize,
        /// Pooled success levels at which a `threshold-X.XX` checkpoint is kept.
        #[arg(long, value_delimiter = ',', default_value = "0.2,0.5,0.8")]
        thresholds: Vec<f64>,
        /// Write the resume state every this many updates.
        #[arg(long, default_value_t = 500)]
        resume_every: u64,
        /// Seed of the initialisation and batches.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// CPU threads for the network.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Feed the raw observations (default: normalised by the demonstrations' mean and std,
        /// saved with the network).
        #[arg(long)]
        raw_obs: bool,
        /// Leave out the relative-position tokens (object - hand, target - object).
        #[arg(long)]
        no_rel: bool,
        /// Chunk length k (steps predicted and executed per decision).
        #[arg(long, default_value_t = 20)]
        chunk: usize,
        /// Embedding width.
        #[arg(long, default_value_t = 64)]
        embed: usize,
        /// Encoder and decoder layers (each).
        #[arg(long, default_value_t = 2)]
        layers: usize,
        /// Feed-forward width.
        #[arg(long, default_value_t = 256)]
        ff: usize,
        /// Mixture modes of the action head.
        #[arg(long, default_value_t = 5)]
        modes: usize,
        /// Evaluate with sampled chunks (as collection does) instead of the most likely mode's
        /// mean.
        #[arg(long)]
        stochastic_eval: bool,
        /// No progress bar.
        #[arg(long)]
        no_progress: bool,
        #[command(flatten)]
        workers: Workers,
    },
    /// Success of checkpoints per task and per suite, on held-out initial states.
    Eval {
        /// Policy checkpoints (comma-separated).
        #[arg(long, value_delimiter = ',', required = true)]
        policy: Vec<PathBuf>,
        /// Tasks (comma-separated; default: every task of the first policy).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Episodes per task.
        #[arg(long, default_value_t = 5)]
        episodes_per_task: usize,
        /// First initial state (the demonstrations used 0-9).
        #[arg(long, default_value_t = suites::EVAL_FIRST_INIT)]
        first_init: usize,
        /// Std of the Gaussian observation noise the policy sees.
        #[arg(long, default_value_t = 0.0)]
        obs_noise: f64,
        /// Seed of the policy's sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Execute the most likely mode's mean chunk instead of a sampled one.
        #[arg(long)]
        deterministic: bool,
        /// JSON report.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        workers: Workers,
    },
    /// Roll out checkpoints x observation-noise levels on every task and write the decision steps
    /// as a dataset (one shard per checkpoint, noise level and task; a killed run resumes).
    Collect {
        /// Policy checkpoints (comma-separated), the competency spectrum.
        #[arg(long, value_delimiter = ',', required = true)]
        policy: Vec<PathBuf>,
        /// Tasks (comma-separated; default: every task of the first policy).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Episodes per task, checkpoint and noise level.
        #[arg(long, default_value_t = 10)]
        episodes_per_task: usize,
        /// First initial state.
        #[arg(long, default_value_t = suites::COLLECT_FIRST_INIT)]
        first_init: usize,
        /// Observation-noise levels (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "0")]
        obs_noise: Vec<f64>,
        /// Seed of the episodes' randomness.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Dataset folder.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        workers: Workers,
    },
    /// Paired base vs steered episodes with a student (or the MLP critic) as the judge; one
    /// table per suite and one over all.
    Steer {
        /// Policy checkpoint.
        #[arg(long)]
        policy: PathBuf,
        /// Student checkpoint.
        #[arg(long, conflicts_with = "critic_data")]
        student: Option<PathBuf>,
        /// Instead of a student: the MLP critic trained on this dataset's train split.
        #[arg(long)]
        critic_data: Option<PathBuf>,
        /// Tasks (comma-separated; default: every task of the policy).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Paired episodes per task.
        #[arg(long, default_value_t = 5)]
        episodes_per_task: usize,
        /// First initial state.
        #[arg(long, default_value_t = suites::STEER_FIRST_INIT)]
        first_init: usize,
        /// Seed of the policy's sampling (episode i uses seed + i in both arms).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        rule: crate::cmd_steer::RuleArgs,
        /// JSON report (a markdown table goes next to it, same path with .md).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        workers: Workers,
    },
    /// The per-suite report (markdown and JSON) from what the other commands wrote.
    Report {
        /// Demonstration folder (`dillo bridge demos`).
        #[arg(long)]
        demos: Option<PathBuf>,
        /// ACT training folder (its periodic evaluations, `OUT/evals.jsonl`).
        #[arg(long)]
        act_run: Option<PathBuf>,
        /// `dillo libero eval` output over the ACT checkpoints.
        #[arg(long)]
        act_eval: Option<PathBuf>,
        /// The collected, annotated dataset.
        #[arg(long)]
        data: Option<PathBuf>,
        /// Annotation set verdicts are scored against.
        #[arg(long, default_value = "geometric")]
        annotations: String,
        /// Predictions tables on the dataset's test split (comma-separated).
        #[arg(long, value_delimiter = ',')]
        predictions: Vec<PathBuf>,
        /// `dillo libero steer` outputs (comma-separated).
        #[arg(long, value_delimiter = ',')]
        steer: Vec<PathBuf>,
        /// `dillo bridge bench --libero --json` output.
        #[arg(long)]
        bench: Option<PathBuf>,
        /// Output folder: report.md and report.json.
        #[arg(long)]
        out: PathBuf,
    },
}

fn progress(total: usize, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(total as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} (eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb
}

/// `tasks`, or every task of the policy at `path` when empty.
fn tasks_or_policy(tasks: Vec<String>, path: &Path) -> Result<Vec<String>> {
    if !tasks.is_empty() {
        return Ok(tasks);
    }
    Ok(checkpoint::read_meta(path)
        .with_context(|| format!("reading {}", path.display()))?
        .tasks)
}

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

/// Run `dillo libero ...`.
pub fn run(args: LiberoArgs) -> Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    match args.command {
        LiberoCommand::Demos {
            tasks,
            suites: suite_names,
            episodes_per_task,
            first_init,
            action_noise,
            seed,
            out,
            workers,
        } => {
            if workers.workers == 0 {
                bail!("--workers must be at least 1");
            }
            let mut cmd: BridgeCommand = libero::libero_command(Some(&suite_names.join(",")))?;
            crate::cmd_bridge::set_timeouts(&mut cmd, workers.startup_timeout, workers.timeout)?;
            let mut pool =
                BridgePool::spawn(&cmd, workers.workers, None).with_context(|| cmd.display())?;
            let hello = pool.envs_mut()[0].hello().clone();
            let tasks = if tasks.is_empty() {
                hello.tasks.clone()
            } else {
                if let Some(t) = tasks.iter().find(|t| !hello.tasks.contains(t)) {
                    bail!("LIBERO (suites {suite_names:?}) has no task '{t}'");
                }
                tasks
            };
            let cfg = dillo_bridge::demos::DemoConfig {
                tasks,
                episodes_per_task,
                action_noise,
                seed,
                ..Default::default()
            };
            let pb = progress(cfg.tasks.len() * episodes_per_task, "episodes");
            let t0 = Instant::now();
            let (episodes, ok) = crate::cmd_bridge::record_demos(&mut pool, &cfg, first_init, &pb)?;
            let index = dillo_bridge::demos::save(&out, &hello, &cfg, &episodes, &command)?;
            let steps: usize = episodes.iter().map(|e| e.steps).sum();
            println!(
                "{} of {} episodes successful (initial states {first_init}..{}), {steps} steps in {:.0} s -> {}",
                ok,
                episodes.len(),
                first_init + episodes_per_task,
                t0.elapsed().as_secs_f64(),
                out.display()
            );
            for (t, kept, n) in &index.per_task {
                println!("  {t}: {kept}/{n}");
            }
            Ok(())
        }
        LiberoCommand::TrainAct {
            demos,
            out,
            updates,
            batch,
            lr,
            eval_every,
            eval_episodes,
            final_eval_episodes,
            thresholds,
            resume_every,
            seed,
            threads,
            raw_obs,
            no_rel,
            chunk,
            embed,
            layers,
            ff,
            modes,
            stochastic_eval,
            no_progress,
            workers,
        } => {
            dillo_policy::set_threads(Some(threads));
            if updates == 0 || batch == 0 || final_eval_episodes == 0 {
                bail!("--updates, --batch and --final-eval-episodes must be at least 1");
            }
            if !(lr.is_finite() && lr > 0.0) {
                bail!("--lr must be a finite value > 0, got {lr}");
            }
            let index_text = std::fs::read_to_string(demos.join("demos.json"))
                .with_context(|| format!("reading {}/demos.json", demos.display()))?;
            let index: dillo_bridge::demos::DemoIndex = serde_json::from_str(&index_text)
                .with_context(|| format!("{}/demos.json", demos.display()))?;
            let tasks = act::demo_tasks(&index);
            let mut net = suites::act_net(tasks.clone());
            net.chunk = chunk;
            net.embed = embed;
            net.enc_layers = layers;
            net.dec_layers = layers;
            net.ff = ff;
            net.modes = modes;
            if no_rel {
                net.rel.clear();
            }
            let mut cfg = ActConfig {
                net,
                demos_per_task: index.config.episodes_per_task,
                action_noise: index.config.action_noise,
                updates,
                batch_size: batch,
                lr,
                seed,
                ..ActConfig::default()
            };
            let (demo_set, _) = act::load_demos(&demos, &cfg)?;
            if !raw_obs {
                cfg.net.obs_norm = demo_set.feature_normalization(&cfg.net);
            }
            eprintln!(
                "ACT on {} LIBERO tasks: {} demonstrations ({} attempted), {} samples; {updates} updates -> {}",
                tasks.len(),
                demo_set.episodes,
                demo_set.attempted,
                demo_set.len(),
                out.display()
            );
            let tc = PolicyTrainConfig {
                out,
                eval_every,
                eval_episodes,
                final_eval_episodes,
                thresholds,
                resume_every,
                command,
                progress: !no_progress,
                ..PolicyTrainConfig::default()
            };
            let mut pool = workers.spawn(&tasks)?;
            let out_dir = tc.out.clone();
            let per_task = act::train(
                &mut pool,
                cfg,
                &tc,
                &demo_set,
                stochastic_eval,
                &Device::Cpu,
            )?;
            for (t, st) in &per_task {
                println!("ACT {t}: {st}");
            }
            if let Some(best) = act::keep_best(&out_dir)? {
                println!(
                    "best periodic evaluation: update {} ({:.1} %) -> {}",
                    best.updates,
                    100.0 * best.success.rate,
                    out_dir.join(act::BEST).display()
                );
            }
            Ok(())
        }
        LiberoCommand::Eval {
            policy,
            tasks,
            episodes_per_task,
            first_init,
            obs_noise,
            seed,
            deterministic,
            out,
            workers,
        } => {
            dillo_policy::set_threads(Some(1));
            if !(obs_noise.is_finite() && obs_noise >= 0.0) {
                bail!("--obs-noise must be a finite value >= 0");
            }
            let tasks = tasks_or_policy(tasks, &policy[0])?;
            let episodes = plan(&tasks, first_init, episodes_per_task)?;
            let mut pool = workers.spawn(&tasks)?;
            let settings = rollout::RolloutSettings {
                obs_noise,
                seed,
                stochastic: !deterministic,
            };
            let mut results = Vec::new();
            for path in &policy {
                let p = checkpoint::load_any(path, &Device::Cpu)
                    .with_context(|| format!("loading {}", path.display()))?;
                let pb = progress(episodes.len(), "episodes");
                let t0 = Instant::now();
                let outcomes =
                    rollout::evaluate(&mut pool, p.as_ref(), &episodes, &settings, |_| pb.inc(1))?;
                pb.finish_and_clear();
                let (per_task, pooled) = rollout::success_by_task(&outcomes, obs_noise);
                let per_suite = rollout::success_by_suite(&outcomes, obs_noise);
                println!("{} ({}): {pooled}", path.display(), p.meta().label);
                for (s, st) in &per_suite {
                    println!("  {s}: {st}");
                }
                results.push(rollout::CheckpointEval {
                    policy: path.clone(),
                    label: p.meta().label.clone(),
                    train_updates: p.meta().train_updates,
                    pooled,
                    per_suite,
                    per_task,
                    episodes: outcomes,
                    wall_s: t0.elapsed().as_secs_f64(),
                });
            }
            ensure_parent(&out)?;
            let file = rollout::EvalFile {
                command,
                first_init,
                episodes_per_task,
                settings,
                results,
            };
            crate::write_json_atomically(&out, &serde_json::to_value(&file)?)?;
            println!("-> {}", out.display());
            Ok(())
        }
        LiberoCommand::Collect {
            policy,
            tasks,
            episodes_per_task,
            first_init,
            obs_noise,
            seed,
            out,
            workers,
        } => {
            dillo_policy::set_threads(Some(1));
            let tasks = tasks_or_policy(tasks, &policy[0])?;
            let cfg = collect::CollectConfig {
                first_init,
                episodes_per_task,
                obs_noise,
                seed,
                ..collect::CollectConfig::new(policy, tasks)
            };
            let units = cfg.policies.len() * cfg.obs_noise.len() * cfg.tasks.len();
            let mut pool = workers.spawn(&cfg.tasks)?;
            let pb = progress(units, "shards");
            let t0 = Instant::now();
            let r = collect::collect(&mut pool, &cfg, &out, |u| {
                pb.set_position(u.done as u64);
                pb.set_message(format!(
                    "last shard {}/{} successful",
                    u.successes, u.episodes
                ));
            })?;
            pb.finish_and_clear();
            println!(
                "{} shards written ({} already there): {} episodes, {} successful, {} decision steps in {:.0} s -> {}",
                r.units_written,
                r.units_skipped,
                r.episodes,
                r.successes,
                r.tuples,
                t0.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        }
        LiberoCommand::Report {
            demos,
            act_run,
            act_eval,
            data,
            annotations,
            predictions,
            steer,
            bench,
            out,
        } => {
            if data.is_none() && !predictions.is_empty() {
                bail!("--predictions are scored against --data's annotations: give --data too");
            }
            let inputs = dillo_libero::report::ReportInputs {
                demos,
                act_run,
                act_eval,
                data,
                annotations,
                predictions,
                steer,
                bench,
            };
            let report = dillo_libero::report::build(&inputs)?;
            let md = dillo_libero::report::to_markdown(&report);
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            crate::write_atomic(&out.join("report.md"), md.as_bytes())?;
            crate::write_json_atomically(
                &out.join("report.json"),
                &serde_json::to_value(&report)?,
            )?;
            println!("{md}");
            println!("-> {}", out.join("report.md").display());
            Ok(())
        }
        LiberoCommand::Steer {
            policy,
            student,
            critic_data,
            tasks,
            episodes_per_task,
            first_init,
            seed,
            rule,
            out,
            workers,
        } => {
            dillo_policy::set_threads(Some(1));
            let steerer =
                rule.steerer(Describe::None, dillo_steer::Selection::FirstPositive, None)?;
            let tasks = tasks_or_policy(tasks, &policy)?;
            let episodes = plan(&tasks, first_init, episodes_per_task)?;
            let p: Box<dyn Policy> = checkpoint::load_any(&policy, &Device::Cpu)
                .with_context(|| format!("loading {}", policy.display()))?;
            let (judge, judge_name): (Box<dyn Judge + Sync>, String) =
                match (&student, &critic_data) {
                    (Some(s), None) => (
                        Box::new(dillo_pipeline::demo::load_student(s, p.as_ref())?),
                        format!("student {}", s.display()),
                    ),
                    (None, Some(d)) => {
                        let ds = dillo_data::Dataset::open(d)?;
                        let ex = dillo_model::example::load_examples(
                            &ds,
                            "geometric",
                            dillo_data::Split::Train,
                        )?;
                        let (critic, _) =
                            dillo_model::critic::MlpCritic::train(&ex, &Default::default())?;
                        (Box::new(critic), format!("mlp critic on {}", d.display()))
                    }
                    _ => bail!("give --student S or --critic-data DIR"),
                };
            let mut pool = workers.spawn(&tasks)?;
            let pb = progress(episodes.len(), "episode pairs");
            let t0 = Instant::now();
            let pairs = steer::paired(
                &mut pool,
                p.as_ref(),
                judge.as_ref(),
                &steerer,
                &episodes,
                seed,
                |_| pb.inc(1),
            )?;
            pb.finish_and_clear();
            let reports = steer::reports_by_suite(&steerer, &pairs);
            let mut md = String::new();
            for r in &reports {
                md.push_str(&format!("## {}\n\n", r.task));
                md.push_str(&r.to_markdown(&judge_name, steerer.config.n, rule.rounds));
                md.push('\n');
            }
            println!("{md}{:.0} s", t0.elapsed().as_secs_f64());
            ensure_parent(&out)?;
            let file = steer::SteerFile {
                command,
                judge: judge_name,
                policy,
                first_init,
                episodes_per_task,
                steer: steerer.config.clone(),
                reports,
                pairs,
            };
            crate::write_json_atomically(&out, &serde_json::to_value(&file)?)?;
            crate::write_atomic(&out.with_extension("md"), md.as_bytes())?;
            Ok(())
        }
    }
}
