//! `dillo bridge bench`: what the bridge costs a step. The same zero-action steps are timed
//! through the protocol and inside the environment's own process, so their difference is the
//! bridge's overhead; optionally a pool of processes is timed for its throughput.
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::{BridgeCommand, BridgeEnv, BridgeError, BridgePool, Result};

/// What [`run_bench`] measured (`dillo bridge bench --json`, read back by the LIBERO report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// The environment's name (its HELLO).
    pub env: String,
    /// The task stepped.
    pub task: String,
    /// Zero-action steps timed each way.
    pub steps: usize,
    /// Seconds from spawning the process to its HELLO.
    pub startup_s: f64,
    /// Milliseconds a step through the bridge.
    pub bridged_ms_per_step: f64,
    /// Milliseconds a step inside the environment's process (timed there).
    pub in_process_ms_per_step: f64,
    /// The difference: the bridge's cost a step.
    pub overhead_ms_per_step: f64,
    /// Worker processes of the throughput measurement (0: none).
    pub workers: usize,
    /// Steps a second over all workers, when measured.
    pub pool_steps_per_s: Option<f64>,
    /// CPU cores of this machine.
    pub cores: usize,
}

/// Time `steps` zero-action steps of `task` (or the environment's first) through the bridge and
/// in-process, resetting before an episode would end, then, with `workers > 0`, one episode's
/// worth of steps on each of that many processes at once.
pub fn run_bench(
    cmd: &BridgeCommand,
    task: Option<&str>,
    steps: usize,
    workers: usize,
) -> Result<BenchReport> {
    if steps == 0 {
        return Err(BridgeError::InvalidInput(
            "a benchmark needs at least one step".into(),
        ));
    }
    let t0 = Instant::now();
    let mut env = BridgeEnv::spawn(cmd, task)?;
    let startup_s = t0.elapsed().as_secs_f64();
    let task = env.task().to_string();
    let hello = env.hello().clone();
    // Episodes end at max_steps; stay below it and reset between rounds.
    let per_episode = hello.max_steps.saturating_sub(1).clamp(1, steps);
    let zero = vec![0.0; hello.action_dim];
    let (mut bridged_s, mut in_process_s, mut done) = (0.0, 0.0, 0);
    while done < steps {
        let n = per_episode.min(steps - done);
        env.reset_task(&task, 0)?;
        let t = Instant::now();
        for _ in 0..n {
            env.step_raw(&zero)?;
        }
        bridged_s += t.elapsed().as_secs_f64();
        env.reset_task(&task, 0)?;
        in_process_s += env.bench_in_process(n)? * n as f64;
        done += n;
    }
    env.close();
    let (bridged, in_process) = (bridged_s / steps as f64, in_process_s / steps as f64);
    let pool_steps_per_s = if workers > 0 {
        let mut pool = BridgePool::spawn(cmd, workers, Some(&task))?;
        let t = Instant::now();
        pool.map((0..workers).collect(), |env, i| -> Result<()> {
            env.reset_task(&task, i)?;
            for _ in 0..per_episode {
                env.step_raw(&zero)?;
            }
            Ok(())
        })?;
        Some((workers * per_episode) as f64 / t.elapsed().as_secs_f64())
    } else {
        None
    };
    Ok(BenchReport {
        env: hello.name,
        task,
        steps,
        startup_s,
        bridged_ms_per_step: 1e3 * bridged,
        in_process_ms_per_step: 1e3 * in_process,
        overhead_ms_per_step: 1e3 * (bridged - in_process),
        workers,
        pool_steps_per_s,
        cores: std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
    })
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} / {}: {} zero-action steps each way (start-up {:.1} s)",
            self.env, self.task, self.steps, self.startup_s
        )?;
        writeln!(
            f,
            "  through the bridge   {:>8.3} ms/step",
            self.bridged_ms_per_step
        )?;
        writeln!(
            f,
            "  in-process (Python)  {:>8.3} ms/step (timed by the environment itself)",
            self.in_process_ms_per_step
        )?;
        write!(
            f,
            "  bridge overhead      {:>8.3} ms/step",
            self.overhead_ms_per_step
        )?;
        if let Some(tp) = self.pool_steps_per_s {
            write!(
                f,
                "\n  {} worker processes: {tp:.0} steps/s in all ({} cores here)",
                self.workers, self.cores
            )?;
        }
        Ok(())
    }
}
