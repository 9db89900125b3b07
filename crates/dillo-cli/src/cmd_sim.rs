//! `dillo sim`: parity with Python MetaWorld, scripted rollouts, simulator speed.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::parity;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};

/// Tolerance of `dillo sim parity` on observations and rewards.
const PARITY_TOLERANCE: f64 = 1e-9;

#[derive(Args)]
pub struct SimArgs {
    #[command(subcommand)]
    command: SimCommand,
}

#[derive(Subcommand)]
enum SimCommand {
    /// Replay a fixture recorded with Python MetaWorld and compare every observation, reward and
    /// success flag. Exits non-zero unless they agree to 1e-9.
    Parity {
        /// Fixture file (text, or `.xz`).
        #[arg(long)]
        fixture: PathBuf,
    },
    /// Roll out a policy on MT1 task variants and print the success rate.
    Rollout {
        /// Task: drawer-open-v3, soccer-v3 or sweep-into-v3.
        #[arg(long)]
        task: Task,
        /// Policy to run.
        #[arg(long, value_enum, default_value_t = PolicyKind::Scripted)]
        policy: PolicyKind,
        /// Number of episodes (one per MT1 variant, cycling through the 50).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// MT1 seed the variants are drawn with (42 is MetaWorld's usual one).
        #[arg(long, default_value_t = 42)]
        seed: u32,
    },
    /// Measure environment steps per second (no policy in the timed loop).
    Bench {
        /// Task to step.
        #[arg(long)]
        task: Task,
        /// Number of timed steps.
        #[arg(long, default_value_t = 5000)]
        steps: usize,
    },
    /// Render frames offscreen (EGL, software OpenGL on a CPU) to PNG: the scene after a reset and
    /// `--steps` scripted-expert steps, from each camera; prints the render time per frame.
    Render {
        /// Task to render.
        #[arg(long)]
        task: Task,
        /// Cameras (comma-separated): corner, corner2, corner3, corner4, topview, behindGripper, gripperPOV.
        #[arg(long, value_delimiter = ',', default_value = "corner")]
        camera: Vec<String>,
        /// Frame width.
        #[arg(long, default_value_t = 320)]
        width: u32,
        /// Frame height.
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Scripted-expert steps before the frame.
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// MT1 seed and variant index of the episode.
        #[arg(long, default_value_t = 42)]
        seed: u32,
        #[arg(long, default_value_t = 0)]
        variant: usize,
        /// Timed renders per camera for the time per frame.
        #[arg(long, default_value_t = 20)]
        repeat: usize,
        /// Output folder (`<task>-<camera>.png`).
        #[arg(long, default_value = "runs/frames")]
        out: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum PolicyKind {
    /// MetaWorld's scripted expert for the task.
    Scripted,
}

pub fn run(args: SimArgs) -> Result<()> {
    match args.command {
        SimCommand::Parity { fixture } => run_parity(&fixture),
        SimCommand::Rollout {
            task,
            policy: PolicyKind::Scripted,
            episodes,
            seed,
        } => run_rollout(task, episodes, seed),
        SimCommand::Bench { task, steps } => run_bench(task, steps),
        SimCommand::Render {
            task,
            camera,
            width,
            height,
            steps,
            seed,
            variant,
            repeat,
            out,
        } => run_render(
            task,
            &camera,
            width,
            height,
            steps,
            (seed, variant),
            repeat,
            &out,
        ),
    }
}

#[allow(clippy::too_many_arguments)]
fn run_render(
    task: Task,
    cameras: &[String],
    width: u32,
    height: u32,
    steps: usize,
    (seed, variant): (u32, usize),
    repeat: usize,
    out: &std::path::Path,
) -> Result<()> {
    use dillo_sim::render::{RenderConfig, Renderer};
    let mut env = MetaWorldEnv::new(task)?;
    let mut obs = env.reset(&Reset::variant(&TaskVariant::mt1(task, seed, variant)?))?;
    let expert = ScriptedExpert::new(task);
    for _ in 0..steps {
        obs = env.step(&expert.act(&obs))?.obs;
    }
    let t = Instant::now();
    let mut r = Renderer::new(&mut env, RenderConfig { width, height })?;
    let setup_ms = t.elapsed().as_secs_f64() * 1e3;
    for cam in cameras {
        let frame = r.render(&mut env, cam)?;
        let t = Instant::now();
        for _ in 0..repeat {
            r.render(&mut env, cam)?;
        }
        let per_frame = t.elapsed().as_secs_f64() * 1e3 / repeat.max(1) as f64;
        let path = out.join(format!("{}-{cam}.png", task.name()));
        frame.save_png(&path)?;
        println!(
            "task={} camera={cam} size={width}x{height} steps={steps} render_ms_per_frame={per_frame:.2} (mean of {repeat}, after one untimed; renderer set-up {setup_ms:.0} ms) -> {}",
            task.name(),
            path.display()
        );
    }
    Ok(())
}

fn run_parity(fixture: &std::path::Path) -> Result<()> {
    let episodes = parity::read_fixture(fixture)?;
    let report = parity::replay(&episodes)?;
    println!("{}", report.summary_line());
    if !report.passes(PARITY_TOLERANCE) {
        if let Some((e, s, i)) = report.worst_obs_at {
            eprintln!("largest observation difference: episode {e}, step {s}, index {i}");
        }
        bail!("parity failed (tolerance {PARITY_TOLERANCE:e})");
    }
    Ok(())
}

/// Outcome of one scripted episode.
struct EpisodeOutcome {
    success: bool,
    steps_to_success: Option<usize>,
}

fn scripted_episode(env: &mut MetaWorldEnv, variant: &TaskVariant) -> Result<EpisodeOutcome> {
    let expert = ScriptedExpert::new(env.task());
    let mut obs = env.reset(&Reset::variant(variant))?;
    let mut first_success = None;
    loop {
        let step = env.step(&expert.act(&obs))?;
        obs = step.obs;
        if step.success && first_success.is_none() {
            first_success = Some(env.privileged_state()?.step);
        }
        if step.truncated {
            break;
        }
    }
    Ok(EpisodeOutcome {
        success: first_success.is_some(),
        steps_to_success: first_success,
    })
}

fn run_rollout(task: Task, episodes: usize, seed: u32) -> Result<()> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let variants = TaskVariant::mt1_all(task, seed);
    let mut env = MetaWorldEnv::new(task)?;
    let bar = indicatif::ProgressBar::new(episodes as u64).with_message(task.name());
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} episodes [{elapsed}]")
            .expect("valid template"),
    );
    let start = Instant::now();
    let mut successes = 0usize;
    let mut steps_sum = 0usize;
    for i in 0..episodes {
        let outcome = scripted_episode(&mut env, &variants[i % variants.len()])
            .with_context(|| format!("episode {i}"))?;
        if outcome.success {
            successes += 1;
            steps_sum += outcome.steps_to_success.unwrap_or(0);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let rate = successes as f64 / episodes as f64;
    println!(
        "task={} policy=scripted episodes={episodes} mt1_seed={seed} successes={successes} success_rate={rate:.3} mean_steps_to_success={} wall_s={:.1}",
        task.name(),
        if successes > 0 {
            format!("{:.1}", steps_sum as f64 / successes as f64)
        } else {
            "-".into()
        },
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_bench(task: Task, steps: usize) -> Result<()> {
    if steps == 0 {
        bail!("--steps must be at least 1");
    }
    let variants = TaskVariant::mt1_all(task, 42);
    let mut env = MetaWorldEnv::new(task)?;
    let expert = ScriptedExpert::new(task);
    // Record the scripted actions first, so the timed loop only steps the simulator.
    let mut actions = Vec::with_capacity(steps);
    let mut obs = env.reset(&Reset::variant(&variants[0]))?;
    let mut episode = 0;
    while actions.len() < steps {
        let a = expert.act(&obs);
        let step = env.step(&a)?;
        actions.push((episode, a));
        obs = step.obs;
        if step.truncated {
            episode += 1;
            obs = env.reset(&Reset::variant(&variants[episode % variants.len()]))?;
        }
    }
    let mut current = 0;
    env.reset(&Reset::variant(&variants[0]))?;
    let start = Instant::now();
    for (ep, a) in &actions {
        if *ep != current {
            current = *ep;
            env.reset(&Reset::variant(&variants[current % variants.len()]))?;
        }
        env.step(a)?;
    }
    let secs = start.elapsed().as_secs_f64();
    let resets = actions.last().map_or(0, |(e, _)| *e);
    println!(
        "task={} steps={steps} steps_per_s={:.0} wall_s={secs:.3}",
        task.name(),
        steps as f64 / secs
    );
    println!(
        "measured: {steps} env.step calls (each 5 MuJoCo steps + forward + observation + reward) replaying \
         pre-recorded scripted-expert actions, {resets} resets inside the timed loop, 1 thread, build profile {}",
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    Ok(())
}
