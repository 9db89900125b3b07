//! `dillo demo --from-scratch`: every input of the demo (policy, data, student, the shipped
//! folder) made from nothing with the project's own commands, each a `dillo` child process that a
//! user can rerun, under the resume rule of [`DilloCommand::run_stage`] (collection and annotation
//! resume inside their commands), so a killed run continues.
use std::path::Path;
use std::time::Instant;

use dillo_model::config::{Placement, StageConfig, StudentConfig, VerdictMode};
use dillo_model::TrainConfig;
use dillo_sim::Task;

use crate::commands::{strings, DilloCommand};
use crate::{PipelineError, Result};

/// How much the from-scratch stages train.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScratchBudget {
    /// Environment steps of the SAC run.
    pub policy_steps: u64,
    /// Training examples of the student (each stage sees them about once).
    pub student_examples: usize,
}

/// The from-scratch student's `dillo train` configuration: the 3-stage curriculum, token-first
/// verdicts, on a CPU budget of `examples` training examples.
pub fn student_config(data: &Path, out: &Path, examples: usize) -> TrainConfig {
    let stage = |epochs: f64, lr: f64| StageConfig { epochs, lr };
    TrainConfig {
        student: StudentConfig {
            placement: Placement::PromptFirst,
            verdict: VerdictMode::TokenFirst,
            max_description_tokens: 48,
            ..StudentConfig::default()
        },
        data: data.display().to_string(),
        out: out.display().to_string(),
        batch_size: 8,
        max_train_examples: examples,
        max_val_examples: 32,
        checkpoint_every: 10,
        threads: 0,
        stage1: stage(0.34, 1e-3),
        stage2: stage(1.0, 2e-4),
        stage3: stage(1.0, 2e-4),
        ..TrainConfig::default()
    }
}

/// Make the demo's inputs for `task` under `run` and ship them to `shipped`: SAC with its
/// competency spectrum, a collection over the spectrum at two noise levels annotated by the
/// geometric teacher and split by variant, the student, and the spectrum's middle checkpoint
/// shipped with it (room for steering to help).
pub fn from_scratch(
    cmd: &DilloCommand,
    task: Task,
    run: &Path,
    shipped: &Path,
    budget: ScratchBudget,
) -> Result<()> {
    std::fs::create_dir_all(run).map_err(|e| PipelineError::io(run, e))?;
    let r = |p: &str| run.join(p).display().to_string();
    let t0 = Instant::now();
    // 1. policy: SAC over action chunks, checkpoints when success first crosses 0.2 / 0.5 / 0.8
    cmd.run_stage(
        &run.join("policy/final")
            .join(dillo_policy::checkpoint::META),
        &crate::reproduce::sac_train_args(task, &r("policy"), budget.policy_steps),
    )?;
    let spectrum = dillo_policy::checkpoint::spectrum(&run.join("policy"))
        .map_err(|e| PipelineError::artifact(&run.join("policy"), e))?;
    let list = spectrum
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(",");
    // 2. data: the spectrum x two noise levels (collect resumes: finished shards are skipped)
    cmd.run(&strings(&[
        "collect",
        "--policy",
        &list,
        "--task",
        task.name(),
        "--episodes",
        "20",
        "--obs-noise",
        "0,0.05",
        "--out",
        &r("data"),
    ]))?;
    cmd.run(&strings(&["annotate", "--data", &r("data")]))?;
    cmd.run_stage(
        &run.join("data").join(dillo_data::dataset::SPLITS_FILE),
        &strings(&["data", "split", &r("data")]),
    )?;
    // 3. student: the 3-stage curriculum on a CPU budget
    let cfg = student_config(
        &run.join("data"),
        &run.join("student"),
        budget.student_examples,
    );
    let toml = cfg
        .to_toml()
        .map_err(|e| PipelineError::Config(e.to_string()))?;
    let cfg_path = run.join("student.toml");
    dillo_data::dataset::write_atomic(
        &cfg_path,
        format!("# written by `dillo demo --from-scratch`\n{toml}").as_bytes(),
    )
    .map_err(|e| PipelineError::artifact(&cfg_path, e))?;
    cmd.run_stage(
        &run.join("student/student/config.json"),
        &strings(&["train", "--config", &cfg_path.display().to_string()]),
    )?;
    // 4. ship the spectrum's middle checkpoint with the student
    let policy = spectrum
        .iter()
        .find(|p| p.ends_with("threshold-0.50"))
        .or_else(|| spectrum.iter().find(|p| p.ends_with("final")))
        .ok_or_else(|| {
            PipelineError::artifact(&run.join("policy"), "the SAC run wrote no checkpoint")
        })?;
    cmd.run(&strings(&[
        "ship",
        "--task",
        task.name(),
        "--policy",
        &policy.display().to_string(),
        "--student",
        &r("student/student"),
        "--student-command",
        &format!("dillo train --config {}", cfg_path.display()),
        "--out",
        &shipped.display().to_string(),
    ]))?;
    eprintln!(
        "from scratch: policy, data and student ready in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scratch_student_config_reads_back_and_validates() {
        let cfg = student_config(Path::new("runs/x/data"), Path::new("runs/x/student"), 240);
        let back = TrainConfig::from_toml(&cfg.to_toml().unwrap()).unwrap();
        assert_eq!(back, cfg);
        assert_eq!(back.max_train_examples, 240);
        assert_eq!(back.student.verdict, VerdictMode::TokenFirst);
        assert_eq!(back.stage1.epochs, 0.34);
    }
}
