//! The stages of one task, each a `dillo` command run as a child process (so a user can rerun any
//! of them by hand) under the one resume rule of [`DilloCommand::run_stage`]: skipped when its
//! output is there, an error when it exits without it. Collection, annotation and labelling
//! resume inside their own commands and always run.
use std::path::Path;

use dillo_sim::Task;
use dillo_steer::{Fallback, Selection};

use super::plan::{p, sac_train_args, ArmJudge, Plan, StudentKind, STEER_RUNS};
use super::report::read_typed;
use dillo_data::dataset::{SPLITS_FILE, STATS_FILE};
use dillo_policy::checkpoint::META;

use crate::commands::{strings, DilloCommand};
use crate::PipelineError;

type Result<T> = std::result::Result<T, PipelineError>;

/// Every stage of `task` under `dir`, then its `dillo eval report`.
pub(crate) fn run_task(task: Task, dir: &Path, plan: &Plan, cmd: &DilloCommand) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
    let name = task.name();
    let mut args = sac_train_args(task, &p(dir, "policy"), plan.sac_steps);
    args.push("--no-progress".into());
    cmd.run_stage(&dir.join("policy/final").join(META), &args)?;
    // The run's best checkpoint, chosen on validation variants (reported, not used for data).
    cmd.run_stage(
        &dir.join("policy/best").join(META),
        &strings(&[
            "policy",
            "select",
            "--run",
            &p(dir, "policy"),
            "--threads",
            "1",
        ]),
    )?;
    let spec = dillo_policy::checkpoint::spectrum(&dir.join("policy"))
        .map_err(|e| PipelineError::stage("reproduce", e))?;
    let list: Vec<String> = spec.iter().map(|p| p.display().to_string()).collect();
    // A finished collection (meta/stats.json) is kept as it is; an unfinished one resumes.
    cmd.run_stage(
        &dir.join("data").join(STATS_FILE),
        &strings(&[
            "collect",
            "--policy",
            &list.join(","),
            "--task",
            name,
            "--episodes",
            &plan.episodes.to_string(),
            "--obs-noise",
            "0,0.05",
            "--out",
            &p(dir, "data"),
            "--workers",
            "1",
        ]),
    )?;
    let tuples = read_typed::<dillo_data::stats::Stats>(&dir.join("data").join(STATS_FILE))
        .map_or(0, |s| s.tuples);
    if tuples < plan.min_tuples {
        eprintln!(
            "warning: {name} has {tuples} tuples, fewer than the protocol's {}",
            plan.min_tuples
        );
    }
    cmd.run(&strings(&["annotate", "--data", &p(dir, "data")]))?;
    cmd.run_stage(
        &dir.join("data").join(SPLITS_FILE),
        &strings(&["data", "split", &p(dir, "data"), "--by", "variant"]),
    )?;
    // Students: the multistage one first (the head starts from its stage-2 checkpoint).
    for kind in StudentKind::ALL {
        let done = dir.join(kind.dir()).join("student/config.json");
        if done.is_file() {
            continue;
        }
        let cfg = dir.join(format!("{}.toml", kind.dir()));
        dillo_sim::atomic::write_file(&cfg, kind.config_toml(dir, plan).as_bytes())
            .map_err(|e| PipelineError::artifact(&cfg, e))?;
        cmd.run_stage(
            &done,
            &strings(&["train", "--config", &cfg.display().to_string()]),
        )?;
    }
    // Predictions on the test split: the generating students on an evenly spread sample with
    // descriptions, the head and the critic on every step.
    let mut predictions = Vec::new();
    for kind in StudentKind::ALL {
        let out = dir.join(format!("eval/{}.parquet", kind.method()));
        predictions.push(out.display().to_string());
        let mut args = strings(&[
            "predict",
            "--student",
            &kind.checkpoint(dir),
            "--data",
            &p(dir, "data"),
            "--split",
            "test",
            "--method",
            kind.method(),
            "--out",
            &out.display().to_string(),
        ]);
        if kind.describes() {
            args.extend(strings(&[
                "--describe",
                "--limit",
                &plan.describe_limit.to_string(),
            ]));
        }
        cmd.run_stage(&out, &args)?;
    }
    let critic = dir.join("eval/mlp-critic.parquet");
    cmd.run_stage(
        &critic,
        &strings(&[
            "critic",
            "--data",
            &p(dir, "data"),
            "--out",
            &critic.display().to_string(),
        ]),
    )?;
    predictions.push(critic.display().to_string());
    // The ZS / FS / CAP baselines on the same backbone (resumable per example).
    let methods = ["zs", "fs", "cap"];
    if !methods
        .iter()
        .all(|m| dir.join(format!("baselines/{m}.parquet")).is_file())
    {
        cmd.run(&strings(&[
            "eval",
            "baselines",
            "--data",
            &p(dir, "data"),
            "--limit",
            &plan.baseline_limit.to_string(),
            "--threads",
            "1",
            "--out",
            &p(dir, "baselines"),
        ]))?;
    }
    predictions.extend(
        methods
            .iter()
            .map(|m| p(dir, &format!("baselines/{m}.parquet"))),
    );
    // Steering with the spectrum's middle checkpoint (room to help), on held-out variants.
    let policy = spec
        .iter()
        .find(|p| p.ends_with("threshold-0.50"))
        .or_else(|| spec.last())
        .ok_or_else(|| PipelineError::stage("reproduce", "the SAC run saved no checkpoint"))?
        .display()
        .to_string();
    let episodes = plan.steer_episodes.to_string();
    let mut steers = Vec::new();
    for run in &STEER_RUNS {
        let out = dir.join(format!("steer/{}.json", run.tag));
        steers.push(out.display().to_string());
        let mut args = steer_eval_args(name, &policy, &episodes, run.selection, run.fallback, &out);
        match run.judge {
            ArmJudge::Student(kind) => args.extend(strings(&["--student", &kind.checkpoint(dir)])),
            ArmJudge::Critic => args.extend(strings(&["--critic-data", &p(dir, "data")])),
            ArmJudge::Oracle => args.push("--oracle".into()),
        }
        cmd.run_stage(&out, &args)?;
    }
    counterfactual_stages(task, dir, plan, &policy, cmd)?;
    let mut args = strings(&[
        "eval",
        "report",
        "--data",
        &p(dir, "data"),
        "--split",
        "test",
    ]);
    for f in &predictions {
        args.extend(strings(&["--predictions", f]));
    }
    for f in &steers {
        args.extend(strings(&["--steer", f]));
    }
    args.extend(strings(&["--out", &p(dir, "report")]));
    cmd.run(&args)?;
    Ok(())
}

/// The counterfactual arm: label candidate groups with `policy` on the training variants (whole
/// episodes, every third decision: the shipped drawer-open critic's recipe), train the critic
/// (ranking loss), and steer with it (argmax) beside the controls.
fn counterfactual_stages(
    task: Task,
    dir: &Path,
    plan: &Plan,
    policy: &str,
    cmd: &DilloCommand,
) -> Result<()> {
    let groups = p(dir, "cf/train");
    let critic = p(dir, "cf/critic");
    // `label` resumes at the first missing unit and does nothing when the folder is complete.
    cmd.run(&strings(&[
        "counterfactual",
        "label",
        "--task",
        task.name(),
        "--policy",
        policy,
        "--episodes",
        &plan.cf_episodes.to_string(),
        "--finishes",
        "2",
        "--horizon",
        "250",
        "--stride",
        "3",
        "--variant-seed",
        "42",
        "--out",
        &groups,
        "--no-progress",
    ]))?;
    cmd.run_stage(
        &dir.join("cf/critic/config.json"),
        &strings(&[
            "counterfactual",
            "train-critic",
            "--groups",
            &groups,
            "--out",
            &critic,
        ]),
    )?;
    let out = dir.join(format!("steer/{COUNTERFACTUAL_STEER}.json"));
    let mut args = steer_eval_args(
        task.name(),
        policy,
        &plan.cf_steer_episodes.to_string(),
        Selection::ArgMax,
        Fallback::FirstCandidate,
        &out,
    );
    args.extend(strings(&[
        "--critic",
        &critic,
        "--controls",
        "deterministic,medoid,random",
    ]));
    cmd.run_stage(&out, &args)?;
    Ok(())
}

/// The `dillo steer eval` arguments every steering run of the protocol shares; the judge's own
/// flags follow.
fn steer_eval_args(
    task: &str,
    policy: &str,
    episodes: &str,
    selection: Selection,
    fallback: Fallback,
    out: &Path,
) -> Vec<String> {
    strings(&[
        "steer",
        "eval",
        "--task",
        task,
        "--policy",
        policy,
        "--episodes",
        episodes,
        "--selection",
        selection.name(),
        "--fallback",
        fallback.name(),
        "--out",
        &out.display().to_string(),
    ])
}

/// The tag of the counterfactual critic's steering run under `steer/`.
pub(crate) const COUNTERFACTUAL_STEER: &str = "counterfactual-critic";
