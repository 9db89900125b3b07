//! `dillo bridge`: environments in another process (LIBERO in Python) — inspect and time them.
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_bridge::{demos, libero, BridgeCommand, BridgeEnv, BridgePool};

#[derive(Args)]
pub struct BridgeArgs {
    #[command(subcommand)]
    command: BridgeCommandArg,
}

/// Which environment process to start.
#[derive(Args, Clone)]
struct Target {
    /// Serve LIBERO from the set-up's venv (`scripts/setup.sh libero`).
    #[arg(long, conflicts_with = "cmd")]
    libero: bool,
    /// Restrict LIBERO to these suites (comma-separated, e.g. libero_object).
    #[arg(long, requires = "libero")]
    suites: Option<String>,
    /// Any other environment process: program and arguments, e.g. "python3 bridges/toy_env.py".
    #[arg(long)]
    cmd: Option<String>,
    /// Seconds to wait for the process's first answer (imports, scene loading).
    #[arg(long, default_value_t = 180.0)]
    startup_timeout: f64,
    /// Seconds to wait for any other answer.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
}

impl Target {
    fn command(&self) -> Result<BridgeCommand> {
        let mut cmd = if self.libero {
            libero::libero_command(self.suites.as_deref())?
        } else if let Some(c) = &self.cmd {
            let parts: Vec<&str> = c.split_whitespace().collect();
            let Some((program, args)) = parts.split_first() else {
                bail!("--cmd is empty");
            };
            BridgeCommand::new(*program, args)
        } else {
            bail!("say which environment: --libero or --cmd \"PROGRAM ARGS...\"");
        };
        set_timeouts(&mut cmd, self.startup_timeout, self.timeout)?;
        Ok(cmd)
    }
}

/// Set a command's deadlines from `--startup-timeout` and `--timeout` (seconds, checked).
pub(crate) fn set_timeouts(cmd: &mut BridgeCommand, startup: f64, timeout: f64) -> Result<()> {
    for (name, v) in [("--startup-timeout", startup), ("--timeout", timeout)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{name} must be a positive number of seconds, got {v}");
        }
    }
    cmd.startup_timeout = std::time::Duration::from_secs_f64(startup);
    cmd.timeout = std::time::Duration::from_secs_f64(timeout);
    Ok(())
}

#[derive(Subcommand)]
enum BridgeCommandArg {
    /// Start the environment and print what it says about itself (HELLO).
    Info {
        #[command(flatten)]
        target: Target,
    },
    /// Time stepping through the bridge against stepping inside the environment's own process,
    /// and the throughput of N worker processes.
    Bench {
        #[command(flatten)]
        target: Target,
        /// Task (default: the environment's first).
        #[arg(long)]
        task: Option<String>,
        /// Steps timed each way.
        #[arg(long, default_value_t = 500)]
        steps: usize,
        /// Worker processes for the throughput part (0 = skip it).
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Record scripted-expert demonstrations (success-filtered, state-based) into a folder:
    /// obs.f64, actions.f64 and demos.json (per-task success, settings, command).
    Demos {
        #[command(flatten)]
        target: Target,
        /// Tasks (comma-separated; default: every task the environment lists).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Initial states per task.
        #[arg(long, default_value_t = dillo_bridge::demos::DemoConfig::default().episodes_per_task)]
        episodes_per_task: usize,
        /// Std of the Gaussian noise on executed actions.
        #[arg(long, default_value_t = dillo_bridge::demos::DemoConfig::default().action_noise)]
        action_noise: f64,
        /// Seed of the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Worker processes.
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Output folder (replaced atomically).
        #[arg(long)]
        out: std::path::PathBuf,
    },
}

/// Run `dillo bridge ...`.
pub fn run(args: BridgeArgs) -> Result<()> {
    match args.command {
        BridgeCommandArg::Demos {
            target,
            tasks,
            episodes_per_task,
            action_noise,
            seed,
            workers,
            out,
        } => {
            let cmd = target.command()?;
            let mut pool = BridgePool::spawn(&cmd, workers, None).with_context(|| cmd.display())?;
            let hello = pool.envs_mut()[0].hello().clone();
            if !hello.has_expert {
                bail!(
                    "environment `{}` has no scripted expert (has_expert is false)",
                    hello.name
                );
            }
            let tasks = if tasks.is_empty() {
                hello.tasks.clone()
            } else {
                for t in &tasks {
                    if !hello.tasks.contains(t) {
                        bail!(
                            "environment `{}` has no task '{t}' (see `dillo bridge info`)",
                            hello.name
                        );
                    }
                }
                tasks
            };
            let cfg = demos::DemoConfig {
                tasks,
                episodes_per_task,
                action_noise,
                seed,
                ..demos::DemoConfig::default()
            };
            let total = (cfg.tasks.len() * episodes_per_task) as u64;
            let pb = indicatif::ProgressBar::new(total);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] {pos}/{len} episodes (eta {eta}) {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let t0 = Instant::now();
            let (episodes, ok) = record_demos(&mut pool, &cfg, 0, &pb)?;
            let command = std::env::args().collect::<Vec<_>>().join(" ");
            let index = demos::save(&out, &hello, &cfg, &episodes, &command)?;
            let steps: usize = episodes.iter().map(|e| e.steps).sum();
            println!(
                "{} of {} episodes successful, {steps} steps in {:.0} s ({:.1} ms/step with {} workers) -> {}",
                ok,
                episodes.len(),
                t0.elapsed().as_secs_f64(),
                1e3 * t0.elapsed().as_secs_f64() / steps.max(1) as f64,
                pool.len(),
                out.display()
            );
            for (t, kept, n) in &index.per_task {
                println!("  {t}: {kept}/{n}");
            }
            Ok(())
        }
        BridgeCommandArg::Info { target } => {
            let cmd = target.command()?;
            let t0 = Instant::now();
            let env = BridgeEnv::spawn(&cmd, None).with_context(|| cmd.display())?;
            let h = env.hello();
            println!(
                "{} (protocol {}), started in {:.1} s",
                h.name,
                h.protocol,
                t0.elapsed().as_secs_f64()
            );
            println!(
                "obs_dim {}, action_dim {}, max_steps {}, snapshot {}, render {}, expert {}",
                h.obs_dim, h.action_dim, h.max_steps, h.can_snapshot, h.can_render, h.has_expert
            );
            println!("cameras: {}", h.cameras.join(", "));
            println!("{} tasks:", h.tasks.len());
            for t in &h.tasks {
                println!("  {t}");
            }
            env.close();
            Ok(())
        }
        BridgeCommandArg::Bench {
            target,
            task,
            steps,
            workers,
            json,
        } => {
            if steps == 0 {
                bail!("--steps must be at least 1");
            }
            let cmd = target.command()?;
            let report = dillo_bridge::bench::run_bench(&cmd, task.as_deref(), steps, workers)
                .with_context(|| cmd.display())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
            }
            Ok(())
        }
    }
}

/// Record `cfg`'s demonstrations from initial state `first_init` on, moving `pb` per episode
/// and counting the successful ones in its message; returns the episodes and that count.
pub(crate) fn record_demos(
    pool: &mut dillo_bridge::BridgePool,
    cfg: &demos::DemoConfig,
    first_init: usize,
    pb: &indicatif::ProgressBar,
) -> Result<(Vec<demos::DemoEpisode>, usize)> {
    let ok = std::sync::atomic::AtomicUsize::new(0);
    let episodes = demos::record_from(pool, cfg, first_init, |e| {
        if e.success {
            ok.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        pb.inc(1);
        pb.set_message(format!(
            "{} successful",
            ok.load(std::sync::atomic::Ordering::Relaxed)
        ));
    })?;
    pb.finish_and_clear();
    Ok((episodes, ok.into_inner()))
}
