//! Behaviour of the policies: sampling, encoding, checkpoints, SAC end to end.
use std::path::Path;

use dillo_policy::sac::{PolicyTrainConfig, SacConfig, SacNet, SacPolicy, SacTrainer};
use dillo_policy::{checkpoint, ActionChunk, Device, Latent, Policy, PolicyError};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tiny_net(k: usize) -> SacNet {
    SacNet {
        obs_dim: 39,
        action_dim: 4,
        k,
        hidden: 16,
    }
}

fn first_obs(task: Task) -> Vec<f64> {
    dillo_policy::set_threads(Some(1));
    let mut env = MetaWorldEnv::new(task).expect("scene loads (run scripts/setup.sh first)");
    env.reset(&Reset::variant(&TaskVariant::mt1(task, 1042, 0).unwrap()))
        .unwrap()
}

#[test]
fn propose_returns_n_distinct_chunks_and_encode_is_deterministic() {
    let obs = first_obs(Task::DrawerOpen);
    let p = SacPolicy::new(Task::DrawerOpen.name(), tiny_net(5), 3, &Device::Cpu).unwrap();
    let z1 = p.encode(Task::DrawerOpen.name(), &obs).unwrap();
    let z2 = p.encode(Task::DrawerOpen.name(), &obs).unwrap();
    assert_eq!(z1, z2);
    assert_eq!(z1.dim(), p.latent_dim());
    assert_eq!(p.latent_dim(), 16);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let chunks = p
        .propose(&z1, Task::DrawerOpen.name(), &obs, 6, &mut rng)
        .unwrap();
    assert_eq!(chunks.len(), 6);
    for c in &chunks {
        assert_eq!(c.shape(), [5, 4]);
        assert_eq!(c.as_slice().len(), 20);
        assert!(c.as_slice().iter().all(|a| a.is_finite() && a.abs() <= 1.0));
    }
    for i in 0..chunks.len() {
        for j in i + 1..chunks.len() {
            assert_ne!(chunks[i], chunks[j], "chunks {i} and {j} are equal");
        }
    }
    // The deterministic chunk does not depend on any generator.
    assert_eq!(
        p.act(&z1, Task::DrawerOpen.name(), &obs).unwrap(),
        p.act(&z2, Task::DrawerOpen.name(), &obs).unwrap()
    );
    // Wrong inputs are refused with clear errors.
    let e = p.encode(Task::Soccer.name(), &obs).unwrap_err().to_string();
    assert!(e.contains("trained on") && e.contains("soccer-v3"), "{e}");
    let e = p
        .encode(Task::DrawerOpen.name(), &obs[..38])
        .unwrap_err()
        .to_string();
    assert!(e.contains("38 values, expected 39"), "{e}");
    let short = Latent::new(vec![0.0; 8]).unwrap();
    let e = p
        .act(&short, Task::DrawerOpen.name(), &obs)
        .unwrap_err()
        .to_string();
    assert!(e.contains("D_z is 16"), "{e}");
}

#[test]
fn latent_and_chunk_types_validate_their_contents() {
    assert!(Latent::new(vec![]).is_err());
    assert!(Latent::new(vec![0.0, f32::NAN])
        .unwrap_err()
        .to_string()
        .contains("NaN"));
    let c = ActionChunk::new(2, 4, (0..8).map(|i| i as f32 / 10.0).collect()).unwrap();
    assert_eq!(c.action(1), &[0.4, 0.5, 0.6, 0.7]);
    assert_eq!(c.actions().count(), 2);
    let e = ActionChunk::new(2, 4, vec![0.0; 7])
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs 8 values, got 7"), "{e}");
    assert!(ActionChunk::new(1, 4, vec![0.0, 1.5, 0.0, 0.0]).is_err());
    assert!(ActionChunk::new(1, 4, vec![0.0, f32::INFINITY, 0.0, 0.0]).is_err());
    assert!(ActionChunk::new(0, 4, vec![]).is_err());
}

#[test]
fn checkpoint_round_trip_gives_identical_actions() {
    let obs = first_obs(Task::Soccer);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt");
    let mut p = SacPolicy::new(Task::Soccer.name(), tiny_net(4), 11, &Device::Cpu).unwrap();
    p.meta_mut().label = "test".into();
    p.save(&path).unwrap();
    // Saving again over an existing checkpoint replaces it atomically and leaves no temp folders.
    p.save(&path).unwrap();
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    let q = checkpoint::load_any(&path, &Device::Cpu).unwrap();
    assert_eq!(q.meta(), p.meta());
    let (zp, zq) = (
        p.encode(Task::Soccer.name(), &obs).unwrap(),
        q.encode(Task::Soccer.name(), &obs).unwrap(),
    );
    assert_eq!(zp, zq);
    assert_eq!(
        p.act(&zp, Task::Soccer.name(), &obs).unwrap(),
        q.act(&zq, Task::Soccer.name(), &obs).unwrap()
    );
    let mut r1 = ChaCha8Rng::seed_from_u64(5);
    let mut r2 = ChaCha8Rng::seed_from_u64(5);
    assert_eq!(
        p.propose(&zp, Task::Soccer.name(), &obs, 3, &mut r1)
            .unwrap(),
        q.propose(&zq, Task::Soccer.name(), &obs, 3, &mut r2)
            .unwrap()
    );
}

fn load_err(path: &Path) -> String {
    match checkpoint::load_any(path, &Device::Cpu) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => {
            assert!(matches!(e, PolicyError::Checkpoint { .. }), "{e:?}");
            e.to_string()
        }
    }
}

#[test]
fn corrupt_or_mismatched_checkpoints_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    SacPolicy::new(Task::DrawerOpen.name(), tiny_net(5), 1, &Device::Cpu)
        .unwrap()
        .save(&good)
        .unwrap();

    let e = load_err(&dir.path().join("absent"));
    assert!(e.contains("not a checkpoint folder"), "{e}");

    // Truncated weights.
    let corrupt = dir.path().join("corrupt");
    std::fs::create_dir(&corrupt).unwrap();
    std::fs::copy(good.join("meta.json"), corrupt.join("meta.json")).unwrap();
    let bytes = std::fs::read(good.join("weights.safetensors")).unwrap();
    std::fs::write(
        corrupt.join("weights.safetensors"),
        &bytes[..bytes.len() / 2],
    )
    .unwrap();
    let e = load_err(&corrupt);
    assert!(e.contains("corrupt or unreadable safetensors"), "{e}");

    // Metadata claiming a wider network than the weights hold.
    let wide = dir.path().join("wide");
    std::fs::create_dir(&wide).unwrap();
    std::fs::copy(
        good.join("weights.safetensors"),
        wide.join("weights.safetensors"),
    )
    .unwrap();
    let meta = std::fs::read_to_string(good.join("meta.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&meta).unwrap();
    v["net"]["hidden"] = 32.into();
    v["latent_dim"] = 32.into();
    std::fs::write(wide.join("meta.json"), v.to_string()).unwrap();
    let e = load_err(&wide);
    assert!(
        e.contains("actor.l1.weight") && e.contains("[16, 39]") && e.contains("[32, 39]"),
        "{e}"
    );

    // Metadata that is not policy metadata.
    std::fs::write(wide.join("meta.json"), "{\"hello\": 1}").unwrap();
    let e = load_err(&wide);
    assert!(e.contains("not policy metadata"), "{e}");
    std::fs::write(wide.join("meta.json"), "{not json").unwrap();
    let e = load_err(&wide);
    assert!(e.contains("invalid JSON"), "{e}");
}

/// Rewrite a checkpoint's weights with the names and shapes used before the nn toolkit: a dense
/// layer's `X.w` `[in, out]` and `X.b` `[1, out]`, a LayerNorm's `X.g`, `X.b` `[1, 1, d]`.
fn write_legacy_copy(good: &Path, old: &Path) {
    let t = candle_core::safetensors::load(good.join(checkpoint::WEIGHTS), &Device::Cpu).unwrap();
    let norms: Vec<String> = t
        .iter()
        .filter(|(k, v)| k.ends_with(".weight") && v.rank() == 1)
        .map(|(k, _)| k.trim_end_matches(".weight").to_string())
        .collect();
    let legacy: std::collections::HashMap<String, candle_core::Tensor> = t
        .into_iter()
        .map(|(k, v)| {
            if let Some(stem) = k.strip_suffix(".weight") {
                if norms.iter().any(|n| n == stem) {
                    let d = v.dims1().unwrap();
                    (format!("{stem}.g"), v.reshape((1, 1, d)).unwrap())
                } else {
                    (format!("{stem}.w"), v.t().unwrap().contiguous().unwrap())
                }
            } else if let Some(stem) = k.strip_suffix(".bias") {
                let d = v.dims1().unwrap();
                let shape: Vec<usize> = if norms.iter().any(|n| n == stem) {
                    vec![1, 1, d]
                } else {
                    vec![1, d]
                };
                (format!("{stem}.b"), v.reshape(shape).unwrap())
            } else {
                (k, v)
            }
        })
        .collect();
    assert!(legacy.keys().any(|k| k.ends_with(".w")));
    std::fs::create_dir_all(old).unwrap();
    candle_core::safetensors::save(&legacy, old.join(checkpoint::WEIGHTS)).unwrap();
    std::fs::copy(good.join(checkpoint::META), old.join(checkpoint::META)).unwrap();
}

#[test]
fn checkpoints_written_with_the_old_parameter_names_load_to_the_same_policy() {
    let dir = tempfile::tempdir().unwrap();
    let obs = first_obs(Task::DrawerOpen);
    let task = Task::DrawerOpen.name();
    let sac = SacPolicy::new(task, tiny_net(5), 4, &Device::Cpu).unwrap();
    let act_net = dillo_policy::act::ActNet {
        embed: 8,
        heads: 2,
        ff: 16,
        chunk: 3,
        modes: 2,
        ..Default::default()
    };
    let act = dillo_policy::act::ActPolicy::new(act_net, 4, &Device::Cpu).unwrap();
    for (name, policy) in [("sac", &sac as &dyn Policy), ("act", &act as &dyn Policy)] {
        let (good, old) = (
            dir.path().join(name),
            dir.path().join(format!("{name}-old")),
        );
        policy.save(&good).unwrap();
        write_legacy_copy(&good, &old);
        let (a, b) = (
            checkpoint::load_any(&good, &Device::Cpu).unwrap(),
            checkpoint::load_any(&old, &Device::Cpu).unwrap(),
        );
        let (za, zb) = (a.encode(task, &obs).unwrap(), b.encode(task, &obs).unwrap());
        assert_eq!(za, zb, "{name}");
        assert_eq!(
            a.act(&za, task, &obs).unwrap().as_slice(),
            b.act(&zb, task, &obs).unwrap().as_slice(),
            "{name}"
        );
    }
}

fn tiny_sac(expert_episodes: usize) -> SacConfig {
    SacConfig {
        k: 5,
        hidden: 16,
        batch_size: 16,
        warmup_decisions: 20,
        buffer_capacity: 1000,
        expert_episodes,
        post_success_steps: 10,
        seed: 9,
        ..SacConfig::default()
    }
}

#[test]
fn sac_trains_end_to_end_saves_thresholds_and_resumes() {
    dillo_policy::set_threads(Some(1));
    let dir = tempfile::tempdir().unwrap();
    let tc = PolicyTrainConfig {
        out: dir.path().to_path_buf(),
        total_env_steps: 600,
        eval_every: 300,
        eval_episodes: 1,
        final_eval_episodes: 2,
        thresholds: vec![0.0, 1.01],
        resume_every: 300,
        keep_eval_checkpoints: true,
        command: "test".into(),
        progress: false,
        ..PolicyTrainConfig::default()
    };
    let mut t = SacTrainer::new(Task::DrawerOpen, tiny_sac(1), &Device::Cpu).unwrap();
    let before = t
        .policy()
        .encode(Task::DrawerOpen.name(), &first_obs(Task::DrawerOpen))
        .unwrap();
    let st = t.train(&tc).unwrap();
    assert_eq!(st.episodes, 2);
    let after = t
        .policy()
        .encode(Task::DrawerOpen.name(), &first_obs(Task::DrawerOpen))
        .unwrap();
    assert_ne!(before, after, "training changed nothing");
    assert!(
        t.buffer_lens().0 >= 120 && t.buffer_lens().1 > 0,
        "{:?}",
        t.buffer_lens()
    );

    let fin = checkpoint::read_meta(&dir.path().join("final")).unwrap();
    assert_eq!(fin.label, "final");
    assert!(
        fin.train_env_steps >= 600 && fin.train_updates > 0,
        "{fin:?}"
    );
    assert_eq!(fin.expert_seeding.as_ref().unwrap().episodes, 1);
    assert_eq!(fin.command, "test");
    // Threshold 0.0 is reached at the first evaluation, 1.01 never.
    let th = checkpoint::read_meta(&dir.path().join("threshold-0.00")).unwrap();
    assert_eq!(th.train_env_steps, 300.max(th.train_env_steps));
    assert!(th.train_env_steps < 600);
    assert!(!dir.path().join("threshold-1.01").exists());
    let evals = std::fs::read_to_string(dir.path().join("evals.jsonl")).unwrap();
    assert_eq!(evals.lines().count(), 2);
    assert_eq!(
        std::fs::read_dir(dir.path().join("evals")).unwrap().count(),
        2
    );

    // Resume: a new trainer continues from resume/ instead of starting over.
    let tc2 = PolicyTrainConfig {
        total_env_steps: 900,
        ..tc
    };
    let mut t2 = SacTrainer::new(Task::DrawerOpen, tiny_sac(1), &Device::Cpu).unwrap();
    t2.train(&tc2).unwrap();
    let fin2 = checkpoint::read_meta(&dir.path().join("final")).unwrap();
    assert!(
        fin2.train_env_steps >= 900 && fin2.train_env_steps < 1400,
        "{fin2:?}"
    );
    assert!(fin2.train_updates > fin.train_updates);
    assert_eq!(
        std::fs::read_to_string(dir.path().join("evals.jsonl"))
            .unwrap()
            .lines()
            .count(),
        3
    );

    // A resume state for another configuration is refused.
    let mut other = SacTrainer::new(
        Task::DrawerOpen,
        SacConfig {
            k: 4,
            ..tiny_sac(0)
        },
        &Device::Cpu,
    )
    .unwrap();
    let e = other
        .train(&PolicyTrainConfig {
            total_env_steps: 1000,
            ..tc2
        })
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("resume state is for drawer-open-v3 with k=5"),
        "{e}"
    );
}

#[test]
fn pure_sac_uses_no_expert_data() {
    dillo_policy::set_threads(Some(1));
    let mut t = SacTrainer::new(Task::Soccer, tiny_sac(0), &Device::Cpu).unwrap();
    let mut env = MetaWorldEnv::new(Task::Soccer).unwrap();
    assert_eq!(
        t.seed_with_expert(&mut env, &TaskVariant::mt1_all(Task::Soccer, 42))
            .unwrap(),
        0
    );
    assert_eq!(t.buffer_lens(), (0, 0));
    let dir = tempfile::tempdir().unwrap();
    let tc = PolicyTrainConfig {
        out: dir.path().to_path_buf(),
        total_env_steps: 300,
        eval_every: 1000,
        final_eval_episodes: 1,
        progress: false,
        ..PolicyTrainConfig::default()
    };
    t.train(&tc).unwrap();
    let fin = checkpoint::read_meta(&dir.path().join("final")).unwrap();
    assert!(fin.expert_seeding.is_none());
    assert_eq!(fin.tasks, vec![Task::Soccer.name()]);
}

#[test]
fn expert_seeding_fills_the_expert_buffer_with_successful_episodes() {
    dillo_policy::set_threads(Some(1));
    let mut t = SacTrainer::new(
        Task::DrawerOpen,
        SacConfig {
            expert_action_noise: 0.05,
            ..tiny_sac(2)
        },
        &Device::Cpu,
    )
    .unwrap();
    let mut env = MetaWorldEnv::new(Task::DrawerOpen).unwrap();
    let ok = t
        .seed_with_expert(&mut env, &TaskVariant::mt1_all(Task::DrawerOpen, 42))
        .unwrap();
    assert_eq!(
        ok, 2,
        "the scripted drawer expert succeeds under small noise"
    );
    let (agent, expert) = t.buffer_lens();
    assert_eq!(agent, 0);
    assert!(expert > 2 && expert < 200, "{expert}");
    // A BC warm start on that buffer reduces the imitation error.
    let first = t.bc_warm_start(1).unwrap();
    let last = t.bc_warm_start(200).unwrap();
    assert!(last < first, "{first} -> {last}");
}

#[test]
fn act_overfits_a_few_demos_and_round_trips() {
    use dillo_policy::act::{collect_demos, ActConfig, ActNet, ActPolicy, ActTrainer};
    dillo_policy::set_threads(Some(1));
    let cfg = ActConfig {
        net: ActNet {
            embed: 16,
            heads: 2,
            enc_layers: 1,
            dec_layers: 1,
            ff: 32,
            chunk: 4,
            modes: 2,
            tasks: vec![Task::DrawerOpen.name().into(), Task::Soccer.name().into()],
            ..ActNet::default()
        },
        demos_per_task: 1,
        action_noise: 0.05,
        batch_size: 32,
        lr: 3e-3,
        ..ActConfig::default()
    };
    let demos = collect_demos(&cfg, 42).unwrap();
    assert!(
        demos.episodes >= 1 && !demos.is_empty(),
        "{} episodes",
        demos.episodes
    );
    let mut t = ActTrainer::new(cfg, &Device::Cpu).unwrap();
    let first: f32 = (0..5).map(|_| t.step(&demos).unwrap()).sum::<f32>() / 5.0;
    for _ in 0..150 {
        t.step(&demos).unwrap();
    }
    let last: f32 = (0..5).map(|_| t.step(&demos).unwrap()).sum::<f32>() / 5.0;
    assert!(last < first - 1.0, "NLL did not fall: {first} -> {last}");

    let obs = first_obs(Task::Soccer);
    let p = t.policy();
    let z = p.encode(Task::Soccer.name(), &obs).unwrap();
    assert_eq!(z.dim(), 16);
    assert_eq!(z, p.encode(Task::Soccer.name(), &obs).unwrap());
    assert_ne!(
        z,
        p.encode(Task::DrawerOpen.name(), &obs).unwrap(),
        "the task embedding changes the latent"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let chunks = p
        .propose(&z, Task::Soccer.name(), &obs, 4, &mut rng)
        .unwrap();
    assert!(chunks.iter().all(|c| c.shape() == [4, 4]));
    assert_ne!(chunks[0], chunks[1]);
    assert!(p.encode(Task::SweepInto.name(), &obs).is_err());
    let dir = tempfile::tempdir().unwrap();
    p.save(&dir.path().join("act")).unwrap();
    let q = ActPolicy::load_act(&dir.path().join("act"), &Device::Cpu).unwrap();
    assert_eq!(
        q.act(&z, Task::Soccer.name(), &obs).unwrap(),
        p.act(&z, Task::Soccer.name(), &obs).unwrap()
    );
}

#[test]
fn act_learning_rate_warms_up_then_decays_to_a_tenth() {
    let cfg = dillo_policy::act::ActConfig {
        lr: 1e-3,
        warmup_updates: 100,
        updates: 1100,
        ..Default::default()
    };
    let lr = |u| dillo_policy::act::lr_schedule(&cfg, u);
    assert!((lr(0) - 1e-5).abs() < 1e-12);
    assert!((lr(99) - 1e-3).abs() < 1e-12);
    assert!((lr(100) - 1e-3).abs() < 1e-12);
    assert!((lr(600) - 0.55e-3).abs() < 1e-9);
    assert!((lr(1100) - 1e-4).abs() < 1e-12);
    assert!(lr(5000) >= 1e-4 - 1e-12, "never below a tenth");
}

fn tiny_act() -> dillo_policy::act::ActConfig {
    use dillo_policy::act::{ActConfig, ActNet};
    ActConfig {
        net: ActNet {
            embed: 16,
            heads: 2,
            enc_layers: 1,
            dec_layers: 1,
            ff: 32,
            chunk: 4,
            modes: 2,
            tasks: vec![Task::DrawerOpen.name().into()],
            ..ActNet::default()
        },
        demos_per_task: 1,
        action_noise: 0.05,
        batch_size: 16,
        updates: 20,
        warmup_updates: 2,
        ..ActConfig::default()
    }
}

#[test]
fn act_training_evaluates_periodically_saves_thresholds_and_resumes() {
    use dillo_policy::act::{ActConfig, ActEvalRecord, ActTrainer};
    dillo_policy::set_threads(Some(1));
    let dir = tempfile::tempdir().unwrap();
    let tc = PolicyTrainConfig {
        out: dir.path().to_path_buf(),
        eval_every: 10,
        eval_episodes: 1,
        final_eval_episodes: 1,
        thresholds: vec![0.0, 1.01],
        resume_every: 10,
        keep_eval_checkpoints: true,
        command: "test".into(),
        progress: false,
        ..PolicyTrainConfig::default()
    };
    let mut t = ActTrainer::new(tiny_act(), &Device::Cpu).unwrap();
    let out = t.train(&tc).unwrap();
    assert_eq!(out.len(), 1);
    let evals: Vec<ActEvalRecord> = std::fs::read_to_string(dir.path().join("evals.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        evals.iter().map(|r| r.updates).collect::<Vec<_>>(),
        [10, 20]
    );
    assert_eq!(evals[0].per_task.len(), 1);
    let th = checkpoint::read_meta(&dir.path().join("threshold-0.00")).unwrap();
    assert_eq!(
        (th.label.as_str(), th.train_updates),
        ("threshold-0.00", 10)
    );
    assert!(!dir.path().join("threshold-1.01").exists());
    assert!(dir.path().join("evals/step-000000020/meta.json").is_file());
    let fin = checkpoint::read_meta(&dir.path().join("final")).unwrap();
    assert_eq!((fin.train_updates, fin.command.as_str()), (20, "test"));

    // A longer run in the same folder continues from update 20.
    let mut t2 = ActTrainer::new(
        ActConfig {
            updates: 30,
            ..tiny_act()
        },
        &Device::Cpu,
    )
    .unwrap();
    t2.train(&tc).unwrap();
    let fin2 = checkpoint::read_meta(&dir.path().join("final")).unwrap();
    assert_eq!(fin2.train_updates, 30);
    assert!(fin2.train_wall_s >= fin.train_wall_s);
    let n = std::fs::read_to_string(dir.path().join("evals.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(n, 3, "resumed, not restarted");

    // Another demonstration set cannot resume this state.
    let mut other = ActTrainer::new(
        ActConfig {
            demos_per_task: 2,
            updates: 40,
            ..tiny_act()
        },
        &Device::Cpu,
    )
    .unwrap();
    let e = other.train(&tc).unwrap_err().to_string();
    assert!(
        e.contains("another ACT network, demonstration set or seed"),
        "{e}"
    );
}

#[test]
fn selection_remeasures_candidates_on_validation_variants_and_copies_the_winner() {
    use dillo_policy::act::ActTrainer;
    use dillo_policy::select::{candidates, select_best, SelectConfig};
    dillo_policy::set_threads(Some(1));
    let dir = tempfile::tempdir().unwrap();
    // Nothing to select from yet.
    let e = select_best(dir.path(), &SelectConfig::default(), &Device::Cpu, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("no checkpoints to select from"), "{e}");

    let tc = PolicyTrainConfig {
        out: dir.path().to_path_buf(),
        eval_every: 5,
        eval_episodes: 1,
        final_eval_episodes: 1,
        resume_every: 0,
        progress: false,
        ..PolicyTrainConfig::default()
    };
    ActTrainer::new(tiny_act(), &Device::Cpu)
        .unwrap()
        .train(&tc)
        .unwrap();
    let c = candidates(dir.path(), 2).unwrap();
    assert_eq!(c.len(), 3, "two periodic checkpoints and final: {c:?}");
    assert!(c.last().unwrap().ends_with("final"));

    let same_seed = SelectConfig {
        validation_seed: 1042,
        ..SelectConfig::default()
    };
    assert!(select_best(dir.path(), &same_seed, &Device::Cpu, |_| {}).is_err());

    let cfg = SelectConfig {
        top: 2,
        validation_episodes: 2,
        held_out_episodes: 2,
        ..SelectConfig::default()
    };
    let mut seen = 0;
    let sel = select_best(dir.path(), &cfg, &Device::Cpu, |_| seen += 1).unwrap();
    assert_eq!((seen, sel.candidates.len()), (3, 3));
    let best_rate = sel.candidates[sel.winner].validation.rate;
    assert!(sel
        .candidates
        .iter()
        .all(|c| c.validation.rate <= best_rate));
    assert!(sel
        .candidates
        .iter()
        .all(|c| c.validation.variant_seed == 2042 && c.validation.episodes == 2));
    assert_eq!(sel.held_out.variant_seed, 1042);
    let meta = checkpoint::read_meta(&dir.path().join("best")).unwrap();
    assert_eq!(meta.label, "best");
    assert_eq!(meta.measured_success, Some(sel.held_out));
    assert!(dir.path().join("best/selection.json").is_file());
    // The copy is a loadable policy that acts like the winner.
    let obs = first_obs(Task::DrawerOpen);
    let a = checkpoint::load_any(&dir.path().join("best"), &Device::Cpu).unwrap();
    let b = checkpoint::load_any(&sel.candidates[sel.winner].dir, &Device::Cpu).unwrap();
    let z = a.encode(Task::DrawerOpen.name(), &obs).unwrap();
    assert_eq!(
        a.act(&z, Task::DrawerOpen.name(), &obs).unwrap(),
        b.act(&z, Task::DrawerOpen.name(), &obs).unwrap()
    );
}

#[test]
fn tempered_proposals_spread_with_the_temperature() {
    let obs = first_obs(Task::DrawerOpen);
    let p = SacPolicy::new(Task::DrawerOpen.name(), tiny_net(5), 3, &Device::Cpu).unwrap();
    let z = p.encode(Task::DrawerOpen.name(), &obs).unwrap();
    let mean = p.act(&z, Task::DrawerOpen.name(), &obs).unwrap();
    // Mean absolute distance of 40 samples from the deterministic chunk.
    let spread = |t: f64| {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let c = p
            .propose_tempered(&z, Task::DrawerOpen.name(), &obs, 40, t, &mut rng)
            .unwrap();
        c.iter()
            .flat_map(|c| {
                c.as_slice()
                    .iter()
                    .zip(mean.as_slice())
                    .map(|(a, m)| (a - m).abs())
            })
            .sum::<f32>()
            / (40 * 20) as f32
    };
    let (cold, one, hot) = (spread(0.25), spread(1.0), spread(2.0));
    assert!(cold < one && one < hot, "{cold} {one} {hot}");
    // Temperature 1 is exactly `propose` with the same generator.
    let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
    assert_eq!(
        p.propose(&z, Task::DrawerOpen.name(), &obs, 3, &mut r1)
            .unwrap(),
        p.propose_tempered(&z, Task::DrawerOpen.name(), &obs, 3, 1.0, &mut r2)
            .unwrap()
    );
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = p
            .propose_tempered(&z, Task::DrawerOpen.name(), &obs, 1, bad, &mut r1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("temperature must be a finite value > 0"), "{e}");
    }
}
