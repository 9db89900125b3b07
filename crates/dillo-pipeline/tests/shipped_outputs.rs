//! The shipped policies and critics compute what they computed when they were shipped.
//!
//! `tests/data/shipped-outputs.json` holds each shipped policy's latent, deterministic chunk and
//! sampled candidates, and each shipped critic's p for those candidates, on fixed inputs. It was
//! written by the code that trained and shipped them. A change to the layers, the parameter
//! names or the loaders that alters what a shipped checkpoint computes fails here.
//!
//! `DILLO_WRITE_SHIPPED_OUTPUTS=1` rewrites the file (only after a change that is meant to move
//! these numbers, with the reason in the commit).
use std::path::{Path, PathBuf};

use candle_core::Device;
use dillo_model::critic::MlpCritic;
use dillo_policy::{checkpoint, Policy};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Largest difference allowed between a recorded and a recomputed value.
const TOLERANCE: f64 = 1e-5;

#[derive(Debug, Serialize, Deserialize)]
struct Record {
    /// `shipped/<folder>`.
    folder: String,
    task: String,
    latent: Vec<f32>,
    act: Vec<f32>,
    candidates: Vec<Vec<f32>>,
    /// The folder's critic on (latent, candidates), where it ships one.
    critic_p: Option<Vec<f64>>,
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A MetaWorld observation a few steps into a fixed variant.
fn metaworld_obs(task: Task) -> Vec<f64> {
    let mut env = MetaWorldEnv::new(task).unwrap();
    let mut obs = env
        .reset(&Reset::variant(&TaskVariant::mt1(task, 7, 2).unwrap()))
        .unwrap();
    for i in 0..5 {
        let a = [0.3f32, -0.2 + 0.1 * i as f32, 0.1, 0.5];
        obs = env.step(&a).unwrap().obs;
    }
    obs
}

/// A LIBERO observation: the policy's own feature means (in distribution, and no LIBERO needed).
fn libero_obs(policy: &dyn Policy) -> Vec<f64> {
    let net: dillo_policy::act::ActNet = serde_json::from_value(policy.meta().net.clone()).unwrap();
    let (mean, std) = net.obs_norm.clone().expect("the LIBERO ACT is normalised");
    (0..net.obs_dim)
        .map(|i| (mean[i] + 0.3 * std[i] * ((i as f32) * 0.7).sin()) as f64)
        .collect()
}

fn record(folder: &str) -> Record {
    let dir = repo().join("shipped").join(folder);
    let policy = checkpoint::load_any(&dir.join("policy"), &Device::Cpu).unwrap();
    let task = policy.meta().tasks[0].clone();
    let obs = match task.parse::<Task>() {
        Ok(t) => metaworld_obs(t),
        Err(_) => libero_obs(policy.as_ref()),
    };
    let latent = policy.encode(&task, &obs).unwrap();
    let act = policy.act(&latent, &task, &obs).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let candidates: Vec<Vec<f32>> = policy
        .propose_tempered(&latent, &task, &obs, 5, 1.0, &mut rng)
        .unwrap()
        .iter()
        .map(|c| c.as_slice().to_vec())
        .collect();
    let critic_dir = dir.join("critic");
    let critic_p = critic_dir.exists().then(|| {
        MlpCritic::load(&critic_dir)
            .unwrap()
            .p_positive(latent.as_slice(), &candidates)
            .unwrap()
    });
    Record {
        folder: folder.into(),
        task,
        latent: latent.as_slice().to_vec(),
        act: act.as_slice().to_vec(),
        candidates,
        critic_p,
    }
}

fn max_diff(a: impl Iterator<Item = f64>, b: impl Iterator<Item = f64>) -> f64 {
    a.zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn close(what: &str, recorded: &[f32], now: &[f32]) {
    assert_eq!(recorded.len(), now.len(), "{what}: length");
    let d = max_diff(
        recorded.iter().map(|&x| x as f64),
        now.iter().map(|&x| x as f64),
    );
    assert!(d <= TOLERANCE, "{what}: differs by {d}");
}

#[test]
fn shipped_checkpoints_compute_what_they_did_when_shipped() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/shipped-outputs.json");
    let folders = [
        "drawer-open-v3",
        "soccer-v3",
        "sweep-into-v3",
        "libero-object",
    ];
    let now: Vec<Record> = folders.iter().map(|f| record(f)).collect();
    if std::env::var_os("DILLO_WRITE_SHIPPED_OUTPUTS").is_some() {
        std::fs::write(&fixture, serde_json::to_string_pretty(&now).unwrap()).unwrap();
    }
    let recorded: Vec<Record> =
        serde_json::from_str(&std::fs::read_to_string(&fixture).unwrap()).unwrap();
    assert_eq!(recorded.len(), now.len());
    for (r, n) in recorded.iter().zip(&now) {
        assert_eq!(r.folder, n.folder);
        assert_eq!(r.task, n.task);
        close(&format!("{} latent", r.folder), &r.latent, &n.latent);
        close(&format!("{} act", r.folder), &r.act, &n.act);
        assert_eq!(r.candidates.len(), n.candidates.len());
        for (i, (a, b)) in r.candidates.iter().zip(&n.candidates).enumerate() {
            close(&format!("{} candidate {i}", r.folder), a, b);
        }
        match (&r.critic_p, &n.critic_p) {
            (Some(a), Some(b)) => {
                let d = max_diff(a.iter().copied(), b.iter().copied());
                assert!(d <= TOLERANCE, "{} critic: differs by {d}", r.folder);
            }
            (None, None) => {}
            _ => panic!("{}: critic presence changed", r.folder),
        }
    }
}

#[test]
fn the_shipped_students_provenance_reads_as_the_training_run_that_made_it() {
    for folder in ["drawer-open-v3", "soccer-v3", "sweep-into-v3"] {
        let dir = repo().join("shipped").join(folder);
        let manifest = dillo_pipeline::manifest::verify(&dir).unwrap();
        let Some(shipped) = manifest.student else {
            continue;
        };
        let p = dillo_pipeline::manifest::student_provenance(
            &dir.join("student"),
            shipped.command.clone(),
            shipped.commit.clone(),
            Some(shipped.wall_s),
        )
        .unwrap();
        assert_eq!(p.data, shipped.data, "{folder}");
    }
}
