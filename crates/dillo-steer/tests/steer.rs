//! The selection, resampling, fallback and deadline rules with a scripted judge.
use std::cell::Cell;
use std::time::Duration;

use dillo_model::Prediction;
use dillo_policy::sac::{SacNet, SacPolicy};
use dillo_policy::Device;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use dillo_steer::{Fallback, Judge, Selection, SteerConfig, SteerError, Steerer};
use rand::SeedableRng;

/// Accepts a candidate when its first action value is above `cut`; counts calls; optionally sleeps.
struct Scripted {
    cut: f32,
    calls: Cell<usize>,
    sleep: Duration,
}

impl Judge for Scripted {
    fn judge(
        &self,
        _: &str,
        _: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        self.calls.set(self.calls.get() + 1);
        std::thread::sleep(self.sleep);
        Ok(chunks
            .iter()
            .map(|c| {
                let p = if c[0] > self.cut {
                    0.5 + (c[0] as f64 - self.cut as f64).min(0.5)
                } else {
                    0.1
                };
                Prediction {
                    positive: p >= 0.5,
                    p_positive: p,
                    description: None,
                }
            })
            .collect())
    }
}

fn setup() -> (SacPolicy, Vec<f64>) {
    let net = SacNet {
        obs_dim: 39,
        action_dim: 4,
        k: 5,
        hidden: 16,
    };
    let policy = SacPolicy::new(Task::DrawerOpen.name(), net, 3, &Device::Cpu).unwrap();
    let mut env = MetaWorldEnv::new(Task::DrawerOpen).unwrap();
    let obs = env
        .reset(&Reset::variant(
            &TaskVariant::mt1(Task::DrawerOpen, 42, 0).unwrap(),
        ))
        .unwrap();
    (policy, obs)
}

fn judge(cut: f32) -> Scripted {
    Scripted {
        cut,
        calls: Cell::new(0),
        sleep: Duration::ZERO,
    }
}

#[test]
fn first_positive_is_executed_and_refusals_counted() {
    let (policy, obs) = setup();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let s = Steerer::new(SteerConfig::default()).unwrap();
    let j = judge(0.0);
    let d = s
        .decide(&policy, &j, Task::DrawerOpen.name(), &obs, &mut rng)
        .unwrap();
    assert_eq!(d.candidates.len(), 5);
    assert_eq!(j.calls.get(), 1, "all N candidates are judged in one call");
    if d.fallback {
        assert!(d.candidates.iter().all(|c| !c.positive));
    } else {
        let first = d.candidates.iter().position(|c| c.positive).unwrap();
        assert_eq!(d.chosen, first);
        assert_eq!(d.refused, first);
        assert!(d.chunk()[0] > 0.0);
    }
}

#[test]
fn max_p_selection_takes_the_most_confident_positive() {
    let (policy, obs) = setup();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let s = Steerer::new(SteerConfig {
        n: 16,
        selection: Selection::MaxPPositive,
        ..SteerConfig::default()
    })
    .unwrap();
    let d = s
        .decide(
            &policy,
            &judge(-1.0),
            Task::DrawerOpen.name(),
            &obs,
            &mut rng,
        )
        .unwrap();
    let best = d
        .candidates
        .iter()
        .map(|c| c.p_positive)
        .fold(f64::MIN, f64::max);
    assert_eq!(d.candidates[d.chosen].p_positive, best);
}

#[test]
fn nothing_accepted_falls_back_after_all_rounds() {
    let (policy, obs) = setup();
    for (fallback, expect) in [
        (Fallback::FirstCandidate, 0usize),
        (Fallback::LastRefused, 14),
    ] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let s = Steerer::new(SteerConfig {
            rounds: 3,
            fallback,
            ..SteerConfig::default()
        })
        .unwrap();
        let j = judge(2.0); // actions are in [-1, 1]: nothing passes
        let d = s
            .decide(&policy, &j, Task::DrawerOpen.name(), &obs, &mut rng)
            .unwrap();
        assert!(d.fallback && !d.deadline_missed);
        assert_eq!(
            (d.rounds, j.calls.get(), d.candidates.len(), d.refused),
            (3, 3, 15, 15)
        );
        assert_eq!(d.chosen, expect);
    }
}

#[test]
fn a_deadline_stops_resampling_and_falls_back_at_once() {
    let (policy, obs) = setup();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let cfg = SteerConfig {
        rounds: 10,
        deadline: Some(Duration::from_millis(30)),
        ..SteerConfig::default()
    };
    let s = Steerer::new(cfg).unwrap();
    let j = Scripted {
        cut: 2.0,
        calls: Cell::new(0),
        sleep: Duration::from_millis(20),
    };
    let d = s
        .decide(&policy, &j, Task::DrawerOpen.name(), &obs, &mut rng)
        .unwrap();
    assert!(d.fallback && d.deadline_missed, "{d:?}");
    assert!(d.rounds < 10 && j.calls.get() == d.rounds);
}

#[test]
fn bad_settings_are_refused() {
    assert!(Steerer::new(SteerConfig {
        n: 0,
        ..SteerConfig::default()
    })
    .is_err());
    assert!(Steerer::new(SteerConfig {
        threshold: 1.5,
        ..SteerConfig::default()
    })
    .is_err());
}
