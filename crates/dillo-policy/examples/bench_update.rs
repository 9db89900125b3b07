//! Measure the cost of one SAC gradient update: `bench_update [hidden] [batch] [threads] [k]`.
use std::time::Instant;

use dillo_policy::sac::{SacConfig, SacTrainer};
use dillo_sim::{MetaWorldEnv, Task, TaskVariant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().unwrap())
        .collect();
    let hidden = a.first().copied().unwrap_or(256);
    let batch = a.get(1).copied().unwrap_or(256);
    let threads = dillo_policy::set_threads(a.get(2).copied());
    let k = a.get(3).copied().unwrap_or(5);
    let cfg = SacConfig {
        hidden,
        batch_size: batch,
        k,
        expert_episodes: 2,
        ..SacConfig::default()
    };
    let mut t = SacTrainer::new(Task::DrawerOpen, cfg, &dillo_policy::Device::Cpu)?;
    let mut env = MetaWorldEnv::new(Task::DrawerOpen)?;
    t.seed_with_expert(&mut env, &TaskVariant::mt1_all(Task::DrawerOpen, 42))?;
    for _ in 0..5 {
        t.update()?;
    }
    let n = 50;
    let t0 = Instant::now();
    for _ in 0..n {
        t.update()?;
    }
    println!(
        "hidden {hidden} batch {batch} threads {threads} k {k}: {:.2} ms/update",
        1000.0 * t0.elapsed().as_secs_f64() / n as f64
    );
    Ok(())
}
