//! `dillo reproduce metaworld`: the MetaWorld protocol for all three tasks with the project's own
//! commands (each a child process a user can rerun), every stage skipped when its output is complete,
//! then `results/metaworld/report.md` in the paper's layout next to the paper's numbers.
//!
//! Per task, under `RUNS/<task>/`:
//! - `policy/`: SAC, checkpoints at 20/50/80 % + final, and `best/` chosen on validation variants;
//! - `data/`: the spectrum x observation noise 0 and 0.05, geometric annotations, split by variant;
//! - `student-main/` (the paper's 3-stage curriculum, token-first verdicts), `student-head/` (the
//!   verdict head trained verdict-only from `student-main/after-stage2`: the "verdict only" ablation
//!   and the fast judge), `student-stage3-only/` (the "stage-3 only" ablation);
//! - `eval/`: the students' and the MLP critic's predictions on the test split (the generating
//!   students describe an evenly spread sample); `baselines/`: ZS / FS / CAP on the same backbone;
//! - `steer/`: paired base vs steered episodes on held-out variants with the multistage student, the
//!   head (also with the max-p rule) and the MLP critic, and the oracle diagnostic;
//! - `cf/`: the counterfactual teacher's candidate groups on the training variants (`cf/train`), the
//!   critic trained on them (`cf/critic`), and `steer/counterfactual-critic.json`: argmax steering
//!   with it beside the deterministic, medoid and random controls on the same episodes;
//! - `report/`: `dillo eval report` over all of it.
//!
//! A stage folder may be a link to an earlier run of the same command; the report names such links.
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use dillo_sim::Task;
use serde_json::Value;

use crate::cmd_demo::{dillo, strings};

#[derive(Args)]
pub struct ReproduceArgs {
    #[command(subcommand)]
    command: ReproduceCommand,
}

#[derive(Subcommand)]
enum ReproduceCommand {
    /// Soccer, Sweep-Into and Drawer-Open end to end, then results/metaworld/report.md.
    Metaworld(MetaworldArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Budget {
    /// Minutes per task: a smoke run of every stage (numbers are not meaningful).
    Small,
    /// The protocol: 200k-250k SAC steps, 150 episodes per checkpoint and noise level, 3 head epochs,
    /// 50 paired episodes (hours on a 2-core CPU).
    Full,
}

#[derive(Args)]
struct MetaworldArgs {
    /// Budget.
    #[arg(long, value_enum, default_value_t = Budget::Full)]
    budget: Budget,
    /// Tasks (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "soccer-v3,sweep-into-v3,drawer-open-v3"
    )]
    tasks: Vec<Task>,
    /// Folder of the runs (one sub-folder per task).
    #[arg(long, default_value = "runs/reproduce")]
    runs: PathBuf,
    /// Folder of the report.
    #[arg(long, default_value = "results/metaworld")]
    out: PathBuf,
    /// Only write the report from the runs that exist (no stage is run).
    #[arg(long)]
    report_only: bool,
}

/// The numbers of one budget.
struct Plan {
    sac_steps: u64,
    /// Episodes per checkpoint and observation-noise level.
    episodes: usize,
    /// The protocol's minimum of decision-step tuples per task (reported; the run warns below it).
    min_tuples: usize,
    /// Epochs of the verdict head (all training tuples: it needs no language-model pass per step).
    head_epochs: f64,
    /// The 3-stage curriculum of the generating students.
    curriculum: Curriculum,
    /// Test steps each generating student describes (evenly spread; T2O / T2T are scored on them).
    describe_limit: usize,
    /// Test steps of each ZS / FS / CAP baseline.
    baseline_limit: usize,
    steer_episodes: usize,
    /// Base-policy episodes the counterfactual teacher labels (training variants, MT1 seed 42).
    cf_episodes: usize,
    /// Paired episodes of the counterfactual critic's steering run and its controls.
    cf_steer_episodes: usize,
}

/// The budget of a generating (description + verdict) student's curriculum on this CPU.
struct Curriculum {
    batch: usize,
    /// Training examples drawn (evenly) from the train split; the epochs count over these.
    max_train: usize,
    max_val: usize,
    checkpoint_every: usize,
    /// Epochs and peak learning rate of stages 1, 2 and 3.
    stages: [(f64, f64); 3],
}

impl Plan {
    fn of(b: Budget) -> Self {
        match b {
            Budget::Small => Plan {
                sac_steps: 20_000,
                episodes: 10,
                min_tuples: 0,
                head_epochs: 1.0,
                curriculum: Curriculum {
                    batch: 4,
                    max_train: 16,
                    max_val: 8,
                    checkpoint_every: 4,
                    stages: [(1.0, 1e-3), (1.0, 2e-4), (1.0, 2e-4)],
                },
                describe_limit: 8,
                baseline_limit: 2,
                steer_episodes: 6,
                cf_episodes: 2,
                cf_steer_episodes: 6,
            },
            // The curriculum is the budget of the drawer-open student (`runs/student-main.toml`):
            // 28 minutes on one core.
            Budget::Full => Plan {
                sac_steps: 250_000,
                episodes: 200,
                min_tuples: 20_000,
                head_epochs: 3.0,
                curriculum: Curriculum {
                    batch: 8,
                    max_train: 960,
                    max_val: 48,
                    checkpoint_every: 20,
                    stages: [(0.34, 1e-3), (0.75, 2e-4), (0.5, 2e-4)],
                },
                describe_limit: 150,
                baseline_limit: 40,
                steer_episodes: 50,
                // the shipped drawer-open critic's labels; 200 pairs resolve a 15-point gain
                cf_episodes: 150,
                cf_steer_episodes: 200,
            },
        }
    }
}

pub fn run(a: ReproduceArgs) -> Result<()> {
    let ReproduceCommand::Metaworld(a) = a.command;
    if a.tasks.is_empty() {
        bail!("--tasks must name at least one task");
    }
    let plan = Plan::of(a.budget);
    let t0 = Instant::now();
    if !a.report_only {
        for &task in &a.tasks {
            let dir = a.runs.join(task.name());
            let t = Instant::now();
            run_task(task, &dir, &plan).with_context(|| format!("reproducing {}", task.name()))?;
            eprintln!(
                "{}: done in {:.0} s",
                task.name(),
                t.elapsed().as_secs_f64()
            );
        }
    }
    let report = write_report(&a.tasks, &a.runs, &a.out, t0.elapsed().as_secs_f64())?;
    println!("{report}");
    Ok(())
}

fn p(dir: &Path, rel: &str) -> String {
    dir.join(rel).display().to_string()
}

/// `dillo policy train` arguments of the SAC run of `task` into `out` (soccer needs the behaviour-cloning
/// term: pure SAC and plain expert seeding stalled below 25 % here).
pub(crate) fn sac_train_args(task: Task, out: &str, steps: u64) -> Vec<String> {
    let mut v = strings(&[
        "policy",
        "train",
        "--algo",
        "sac",
        "--task",
        task.name(),
        "--out",
        out,
        "--batch",
        "128",
        "--threads",
        "1",
        "--warmup",
        "500",
        "--eval-every",
        "5000",
        "--eval-episodes",
        "20",
        "--resume-every",
        "10000",
    ]);
    match task {
        Task::Soccer => v.extend(strings(&[
            "--steps",
            &steps.min(200_000).to_string(),
            "--expert-seed-episodes",
            "50",
            "--bc-warm-start",
            "5000",
            "--bc-weight",
            "1.0",
            "--seed",
            "2",
        ])),
        _ => v.extend(strings(&[
            "--steps",
            &steps.to_string(),
            "--expert-seed-episodes",
            "25",
        ])),
    }
    v
}

/// The students of one task: the paper's model and its ablations.
#[derive(Clone, Copy, PartialEq, Eq)]
enum StudentKind {
    /// The full 3-stage curriculum, token-first verdicts, description + verdict loss (the paper's DILLO).
    Multistage,
    /// The verdict head trained verdict-only from the multistage student's stage-2 checkpoint: the
    /// paper's "verdict only" ablation, and the fast judge steering deploys.
    VerdictOnlyHead,
    /// Stage 3 alone (description + verdict) from a fresh student: the paper's "stage-3 only" ablation.
    Stage3Only,
}

impl StudentKind {
    const ALL: [StudentKind; 3] = [
        StudentKind::Multistage,
        StudentKind::VerdictOnlyHead,
        StudentKind::Stage3Only,
    ];

    /// Folder under the task's run folder.
    fn dir(self) -> &'static str {
        match self {
            StudentKind::Multistage => "student-main",
            StudentKind::VerdictOnlyHead => "student-head",
            StudentKind::Stage3Only => "student-stage3-only",
        }
    }

    /// Its final checkpoint, written by `dillo train`.
    fn checkpoint(self, dir: &Path) -> String {
        p(dir, &format!("{}/student", self.dir()))
    }

    /// Method name of its predictions (the report's row).
    fn method(self) -> &'static str {
        match self {
            StudentKind::Multistage => "dillo-token-first",
            StudentKind::VerdictOnlyHead => "dillo-head",
            StudentKind::Stage3Only => "dillo-stage3-only",
        }
    }

    /// Whether it generates descriptions (and so is scored for T2O / T2T).
    fn describes(self) -> bool {
        self != StudentKind::VerdictOnlyHead
    }

    /// Its `dillo train` configuration.
    fn config(self, dir: &Path, plan: &Plan) -> String {
        let c = &plan.curriculum;
        // The generating students share the curriculum's budget; they differ in the stages they run.
        let generating = |what: &'static str, epochs: [f64; 3]| TrainSettings {
            what,
            init_from: String::new(),
            batch: c.batch,
            max_train: c.max_train,
            max_val: c.max_val,
            checkpoint_every: c.checkpoint_every,
            desc_weight: 1.0,
            verdict: "token-first",
            epochs,
            lrs: c.stages.map(|(_, lr)| lr),
        };
        let t = match self {
            StudentKind::Multistage => generating(
                "the 3-stage curriculum, token-first verdicts",
                c.stages.map(|(epochs, _)| epochs),
            ),
            StudentKind::Stage3Only => generating(
                "stage 3 alone from a fresh student, token-first verdicts",
                [0.0, 0.0, c.stages[2].0],
            ),
            // Every training tuple, at the fresh linear layer's own learning rate.
            StudentKind::VerdictOnlyHead => TrainSettings {
                what: "the verdict head, verdict-only, from the multistage student's stage-2 checkpoint",
                init_from: p(dir, "student-main/after-stage2"),
                batch: 64,
                max_train: 0,
                max_val: 64,
                checkpoint_every: 200,
                desc_weight: 0.0,
                verdict: "head",
                epochs: [0.0, 0.0, plan.head_epochs],
                lrs: [c.stages[0].1, c.stages[1].1, 1e-3],
            },
        };
        let stages: String = (0..3)
            .map(|i| {
                format!(
                    "[stage{}]\nepochs = {:?}\nlr = {:e}\n",
                    i + 1,
                    t.epochs[i],
                    t.lrs[i]
                )
            })
            .collect();
        format!(
            "# written by `dillo reproduce metaworld`: {}\ndata = \"{}\"\nannotations = \"geometric\"\nout = \"{}\"\ninit_from = \"{}\"\nbatch_size = {}\nmax_train_examples = {}\nmax_val_examples = {}\ncheckpoint_every = {}\nthreads = 1\ndesc_weight = {:.1}\n\n[student]\nplacement = \"prompt-first\"\nverdict = \"{}\"\nmax_description_tokens = 48\n\n{stages}",
            t.what,
            p(dir, "data"),
            p(dir, self.dir()),
            t.init_from,
            t.batch,
            t.max_train,
            t.max_val,
            t.checkpoint_every,
            t.desc_weight,
            t.verdict
        )
    }
}

/// The settings of one student's `dillo train` TOML.
struct TrainSettings {
    what: &'static str,
    init_from: String,
    batch: usize,
    max_train: usize,
    max_val: usize,
    checkpoint_every: usize,
    desc_weight: f64,
    verdict: &'static str,
    epochs: [f64; 3],
    lrs: [f64; 3],
}

/// Who judges the candidates of a steering run.
enum ArmJudge {
    Student(StudentKind),
    Critic,
    Oracle,
}

/// One steering run of a task: `steer/<tag>.json`.
struct SteerRun {
    tag: &'static str,
    judge: ArmJudge,
    selection: &'static str,
    fallback: &'static str,
    /// What it is, in the report.
    label: &'static str,
}

/// The steering runs of one task. The stage-3-only student is scored on verdicts and descriptions
/// only: a token-first judge costs 45-150 ms per decision on this CPU, and one such steering run
/// (the multistage student's) fits the budget.
const STEER_RUNS: [SteerRun; 5] = [
    SteerRun {
        tag: "head-paper",
        judge: ArmJudge::Student(StudentKind::VerdictOnlyHead),
        selection: "first-positive",
        fallback: "first-candidate",
        label: "verdict head, first positive else first candidate (the paper's rule)",
    },
    SteerRun {
        tag: "head-maxp",
        judge: ArmJudge::Student(StudentKind::VerdictOnlyHead),
        selection: "max-p-positive",
        fallback: "highest-p",
        label: "verdict head, highest-p positive else highest p",
    },
    SteerRun {
        tag: "multistage-paper",
        judge: ArmJudge::Student(StudentKind::Multistage),
        selection: "first-positive",
        fallback: "first-candidate",
        label: "multistage student (token-first), the paper's rule",
    },
    SteerRun {
        tag: "critic-paper",
        judge: ArmJudge::Critic,
        selection: "first-positive",
        fallback: "first-candidate",
        label: "MLP critic, the paper's rule",
    },
    SteerRun {
        tag: "oracle",
        judge: ArmJudge::Oracle,
        selection: "first-positive",
        fallback: "first-candidate",
        label: "oracle diagnostic: simulated outcome + teacher rule",
    },
];

fn run_task(task: Task, dir: &Path, plan: &Plan) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let name = task.name();
    if !dir.join("policy/final/meta.json").is_file() {
        let mut args = sac_train_args(task, &p(dir, "policy"), plan.sac_steps);
        args.push("--no-progress".into());
        dillo(&args)?;
    }
    // The run's best checkpoint, chosen on validation variants (reported, not used for data).
    if !dir.join("policy/best/meta.json").is_file() {
        dillo(&strings(&[
            "policy",
            "select",
            "--run",
            &p(dir, "policy"),
            "--threads",
            "1",
        ]))?;
    }
    let spec = dillo_policy::checkpoint::spectrum(&dir.join("policy"))?;
    let list: Vec<String> = spec.iter().map(|p| p.display().to_string()).collect();
    // A finished collection (meta/stats.json) is kept as it is; an unfinished one resumes.
    if !dir.join("data/meta/stats.json").is_file() {
        dillo(&strings(&[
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
        ]))?;
    }
    let tuples = read_json(&dir.join("data/meta/stats.json"))
        .and_then(|s| s["tuples"].as_u64())
        .unwrap_or(0) as usize;
    if tuples < plan.min_tuples {
        eprintln!(
            "warning: {name} has {tuples} tuples, fewer than the protocol's {}",
            plan.min_tuples
        );
    }
    dillo(&strings(&["annotate", "--data", &p(dir, "data")]))?;
    if !dir.join("data/meta/splits.json").is_file() {
        dillo(&strings(&[
            "data",
            "split",
            &p(dir, "data"),
            "--by",
            "variant",
        ]))?;
    }
    // Students: the multistage one first (the head starts from its stage-2 checkpoint).
    for kind in StudentKind::ALL {
        let out = dir.join(kind.dir());
        if out.join("student/config.json").is_file() {
            continue;
        }
        let cfg = dir.join(format!("{}.toml", kind.dir()));
        crate::write_atomic(&cfg, kind.config(dir, plan).as_bytes())?;
        dillo(&strings(&["train", "--config", &cfg.display().to_string()]))?;
    }
    // Predictions on the test split: the generating students on an evenly spread sample with
    // descriptions, the head and the critic on every step.
    let mut predictions = Vec::new();
    for kind in StudentKind::ALL {
        let out = dir.join(format!("eval/{}.parquet", kind.method()));
        predictions.push(out.display().to_string());
        if out.is_file() {
            continue;
        }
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
        dillo(&args)?;
    }
    let critic = dir.join("eval/mlp-critic.parquet");
    if !critic.is_file() {
        dillo(&strings(&[
            "critic",
            "--data",
            &p(dir, "data"),
            "--out",
            &critic.display().to_string(),
        ]))?;
    }
    predictions.push(critic.display().to_string());
    // The ZS / FS / CAP baselines on the same backbone (resumable per example).
    let methods = ["zs", "fs", "cap"];
    if !methods
        .iter()
        .all(|m| dir.join(format!("baselines/{m}.parquet")).is_file())
    {
        dillo(&strings(&[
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
        .context("the SAC run saved no checkpoint")?
        .display()
        .to_string();
    let episodes = plan.steer_episodes.to_string();
    let mut steers = Vec::new();
    for run in &STEER_RUNS {
        let out = dir.join(format!("steer/{}.json", run.tag));
        steers.push(out.display().to_string());
        if out.is_file() {
            continue;
        }
        let mut args = strings(&[
            "steer",
            "eval",
            "--task",
            name,
            "--policy",
            &policy,
            "--episodes",
            &episodes,
            "--selection",
            run.selection,
            "--fallback",
            run.fallback,
            "--out",
            &out.display().to_string(),
        ]);
        match run.judge {
            ArmJudge::Student(kind) => args.extend(strings(&["--student", &kind.checkpoint(dir)])),
            ArmJudge::Critic => args.extend(strings(&["--critic-data", &p(dir, "data")])),
            ArmJudge::Oracle => args.push("--oracle".into()),
        }
        dillo(&args)?;
    }
    counterfactual_stages(task, dir, plan, &policy)?;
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
    dillo(&args)?;
    Ok(())
}

/// The counterfactual arm: label candidate groups with `policy` on the training variants (whole
/// episodes, every third decision: the shipped drawer-open critic's recipe), train the critic
/// (ranking loss), and steer with it (argmax) beside the controls.
fn counterfactual_stages(task: Task, dir: &Path, plan: &Plan, policy: &str) -> Result<()> {
    let groups = p(dir, "cf/train");
    let critic = p(dir, "cf/critic");
    // `label` resumes at the first missing unit and does nothing when the folder is complete.
    dillo(&strings(&[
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
    if !dir.join("cf/critic/config.json").is_file() {
        dillo(&strings(&[
            "counterfactual",
            "train-critic",
            "--groups",
            &groups,
            "--out",
            &critic,
        ]))?;
    }
    let out = dir.join(format!("steer/{COUNTERFACTUAL_STEER}.json"));
    if !out.is_file() {
        dillo(&strings(&[
            "steer",
            "eval",
            "--task",
            task.name(),
            "--policy",
            policy,
            "--critic",
            &critic,
            "--selection",
            "argmax",
            "--episodes",
            &plan.cf_steer_episodes.to_string(),
            "--controls",
            "deterministic,medoid,random",
            "--out",
            &out.display().to_string(),
        ]))?;
    }
    Ok(())
}

/// The tag of the counterfactual critic's steering run under `steer/`.
const COUNTERFACTUAL_STEER: &str = "counterfactual-critic";

fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn pct(v: &Value) -> String {
    v.as_f64()
        .map_or("–".into(), |x| format!("{:.1} %", 100.0 * x))
}

/// The paper's MetaWorld numbers, as printed in its tables (DILLO-1B / 4B).
struct PaperNumbers {
    verdict: &'static str,
    steering: &'static str,
    t2o: &'static str,
    cap_t2o: &'static str,
}

fn paper(task: Task) -> PaperNumbers {
    match task {
        Task::Soccer => PaperNumbers {
            verdict: "82.7 / 87.4 %",
            steering: "65 -> 75 / 80 %",
            t2o: "0.518 / 0.586",
            cap_t2o: "0.626",
        },
        Task::SweepInto => PaperNumbers {
            verdict: "97.7 / 92.1 %",
            steering: "80 -> 90 / 85 %",
            t2o: "0.562 / 0.554",
            cap_t2o: "0.725",
        },
        Task::DrawerOpen => PaperNumbers {
            verdict: "80.6 / 94.7 %",
            steering: "75 -> 70 / 90 %",
            t2o: "0.706 / 0.705",
            cap_t2o: "0.609",
        },
    }
}

/// The methods of a task's report, by predictions method name: (method, what it is).
const VERDICT_ROWS: [(&str, &str); 4] = [
    (
        "dillo-token-first",
        "multistage student, token-first verdict",
    ),
    ("dillo-head", "verdict head, verdict-only (from stage 2)"),
    (
        "dillo-stage3-only",
        "stage-3-only student, token-first verdict",
    ),
    ("mlp-critic", "MLP critic (latent + chunk)"),
];

const DESCRIPTION_ROWS: [(&str, &str); 5] = [
    ("dillo-token-first", "DILLO, multistage"),
    ("dillo-stage3-only", "DILLO, stage 3 only"),
    ("zs", "zero-shot (ZS)"),
    ("fs", "few-shot (FS)"),
    ("cap", "few-shot captioning (CAP, sees o_{t+k})"),
];

/// One task's run folder, read for the report.
struct TaskRuns {
    task: Task,
    dir: PathBuf,
    metrics: Value,
}

impl TaskRuns {
    fn method(&self, name: &str) -> Option<&Value> {
        self.metrics["methods"]
            .as_array()?
            .iter()
            .find(|x| x["method"] == name)
    }

    fn steer(&self, tag: &str) -> Option<Value> {
        read_json(&self.dir.join(format!("steer/{tag}.json")))
    }

    /// Where a stage's folder or file really is when it links to an earlier run.
    fn reused(&self, rel: &str) -> Option<String> {
        let path = self.dir.join(rel);
        let link = std::fs::read_link(&path).ok()?;
        // A relative link is relative to the folder that holds it.
        let target = path.parent().unwrap_or(&self.dir).join(&link);
        let shown = std::fs::canonicalize(&target).unwrap_or(target);
        let cwd = std::env::current_dir().unwrap_or_default();
        Some(
            shown
                .strip_prefix(&cwd)
                .unwrap_or(&shown)
                .display()
                .to_string(),
        )
    }
}

/// Training wall time from a `dillo train` log: the sum over its runs (each resumed run restarts
/// the clock) of the last elapsed time logged.
fn train_wall_s(log: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(log).ok()?;
    let (mut total, mut last) = (0.0, 0.0f64);
    for line in text.lines() {
        let Some(t) = serde_json::from_str::<Value>(line)
            .ok()
            .and_then(|v| v["elapsed_s"].as_f64())
        else {
            continue;
        };
        if t < last {
            total += last;
        }
        last = t;
    }
    (last > 0.0 || total > 0.0).then_some(total + last)
}

fn rate_cell(a: &Value) -> String {
    format!(
        "{} [{:.1}, {:.1}]",
        pct(&a["rate"]),
        100.0 * a["wilson_lo"].as_f64().unwrap_or(f64::NAN),
        100.0 * a["wilson_hi"].as_f64().unwrap_or(f64::NAN)
    )
}

fn num3(v: &Value) -> String {
    v.as_f64().map_or("–".into(), |x| format!("{x:.3}"))
}

fn write_report(tasks: &[Task], runs: &Path, out: &Path, wall_s: f64) -> Result<String> {
    let all: Vec<TaskRuns> = tasks
        .iter()
        .map(|&task| {
            let dir = runs.join(task.name());
            let metrics = read_json(&dir.join("report/metrics.json")).unwrap_or(Value::Null);
            TaskRuns { task, dir, metrics }
        })
        .collect();
    let mut s = String::from("# MetaWorld: DILLO reproduced on a CPU budget\n\n");
    s.push_str(&format!(
        "Written by `dillo reproduce metaworld` on {} from the runs under `{}` (commit {}; this invocation {:.0} s). Geometric teacher (progress rule); Gemma-3 270M students (Q4_K_M GGUF backbone, LoRA r = 16); SAC policies over action chunks (k = 5). Test split: MT1 variants held out of training. Steering: N = 5, one round, 50 paired base vs steered episodes on held-out variants (MT1 seed 1042) with the spectrum's 50 % checkpoint. The paper's numbers (DILLO-1B / 4B on a GPU, 20 steering episodes) are given for reference, not as like-for-like.\n\n",
        chrono_date(),
        runs.display(),
        crate::cmd_demo::git_commit(),
        wall_s
    ));
    // Stages taken from earlier runs (linked folders) are named, so nothing is passed off as fresh.
    let mut reused = Vec::new();
    for r in &all {
        let mut rels: Vec<String> = [
            "policy",
            "data",
            "student-main",
            "student-head",
            "student-stage3-only",
            "baselines",
        ]
        .map(String::from)
        .to_vec();
        // Single predictions or steering results may be linked too.
        for sub in ["eval", "steer"] {
            let mut files: Vec<String> = std::fs::read_dir(r.dir.join(sub))
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| format!("{sub}/{}", e.file_name().to_string_lossy()))
                .collect();
            files.sort();
            rels.extend(files);
        }
        for rel in &rels {
            if let Some(src) = r.reused(rel) {
                reused.push(format!("{} `{rel}` = `{src}`", r.task.name()));
            }
        }
    }
    if !reused.is_empty() {
        s.push_str(&format!(
            "Stages reused from earlier runs of the same commands (linked folders): {}.\n\n",
            reused.join("; ")
        ));
    }
    s.push_str("## Policies (success on held-out variants as measured when each checkpoint was saved)\n\n| task | checkpoints (success) | training wall time |\n|---|---|---|\n");
    for r in &all {
        let dir = r.dir.join("policy");
        let mut cells = Vec::new();
        let mut wall = 0.0f64;
        for c in dillo_policy::checkpoint::spectrum(&dir).unwrap_or_default() {
            let m = read_json(&c.join("meta.json")).unwrap_or(Value::Null);
            wall = wall.max(m["train_wall_s"].as_f64().unwrap_or(0.0));
            cells.push(format!(
                "{} {} ({} eps)",
                c.file_name().unwrap_or_default().to_string_lossy(),
                pct(&m["measured_success"]["rate"]),
                m["measured_success"]["episodes"]
            ));
        }
        if let Some(m) = read_json(&dir.join("best/meta.json")) {
            cells.push(format!(
                "**best** {} ({} eps; chosen on validation variants, MT1 seed 2042)",
                pct(&m["measured_success"]["rate"]),
                m["measured_success"]["episodes"]
            ));
        }
        s.push_str(&format!(
            "| {} | {} | {:.0} s |\n",
            r.task.name(),
            cells.join(", "),
            wall
        ));
    }
    s.push_str("\n## Distillation data\n\n| task | tuples (all splits) | test steps | test episodes | teacher positive (test) |\n|---|---|---|---|---|\n");
    for r in &all {
        let stats = read_json(&r.dir.join("data/meta/stats.json")).unwrap_or(Value::Null);
        let m = &r.metrics;
        let positive = m["teacher_positive"].as_f64().unwrap_or(f64::NAN)
            / m["teacher_labelled"].as_f64().unwrap_or(f64::NAN);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} % |\n",
            r.task.name(),
            stats["tuples"],
            m["decision_steps"],
            m["episodes"],
            100.0 * positive
        ));
    }
    s.push_str("\n## Descriptions: T2O and T2T fidelity (reference g_parse; each method on its own test sample)\n\nT2O and T2T score only the slots a description mentions, so a student that claims less can score higher: the claims column is the mean number of scored slots per description.\n\n| task | method | steps | claims per description | T2O | T2T | paper T2O (DILLO-1B / 4B; CAP 4B) |\n|---|---|---|---|---|---|---|\n");
    for r in &all {
        let pn = paper(r.task);
        for (name, label) in DESCRIPTION_ROWS {
            let Some(m) = r.method(name) else { continue };
            let fid = &m["fidelity"]["reference"];
            let paper_cell = match name {
                "dillo-token-first" => pn.t2o,
                "cap" => pn.cap_t2o,
                _ => "",
            };
            let claims = fid["t2o"]["per_slot"].as_array().map(|slots| {
                let scored: f64 = slots.iter().filter_map(|x| x["scored"].as_f64()).sum();
                scored / fid["t2o"]["examples"].as_f64().unwrap_or(f64::NAN)
            });
            s.push_str(&format!(
                "| {} | {label} | {} | {} | {} | {} | {paper_cell} |\n",
                r.task.name(),
                m["descriptions"],
                claims.map_or("–".into(), |c| format!("{c:.1}")),
                num3(&fid["t2o"]["overall"]),
                num3(&fid["t2t"]["overall"]),
            ));
        }
        let t = &r.metrics["teacher_fidelity"]["reference"]["t2o"];
        if !t.is_null() {
            s.push_str(&format!(
                "| {} | the geometric teacher itself | {} | – | {} | – | |\n",
                r.task.name(),
                t["examples"],
                num3(&t["overall"])
            ));
        }
    }
    s.push_str("\nThe LLM-judge score needs an OpenAI-compatible judge server (`dillo eval judge`); none is reachable on this machine, so it is not reported (paper, DILLO-1B: 0.471 / 0.592 / 0.655).\n");
    s.push_str("\n## Verdicts (test split, against the geometric teacher)\n\n| task | judge | steps scored | accuracy | balanced | ROC-AUC | paper (1B / 4B) |\n|---|---|---|---|---|---|---|\n");
    for r in &all {
        for (name, label) in VERDICT_ROWS {
            let Some(m) = r.method(name) else { continue };
            let v = &m["verdict"];
            s.push_str(&format!(
                "| {} | {label} | {} | {} | {} | {} | {} |\n",
                r.task.name(),
                v["n"],
                pct(&v["accuracy"]),
                pct(&v["balanced_accuracy"]),
                num3(&v["roc_auc"]),
                if name == "dillo-token-first" {
                    paper(r.task).verdict
                } else {
                    ""
                }
            ));
        }
    }
    s.push_str("\n## Steering (paired episodes, 95 % Wilson intervals, exact McNemar test)\n\n| task | judge and rule | episodes | base | steered | steered-only / base-only | McNemar p | fallbacks per decision | verdicts p50 | paper (1B / 4B) |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for r in &all {
        for run in &STEER_RUNS {
            let Some(v) = r.steer(run.tag) else { continue };
            let rep = &v["report"];
            let decisions = rep["decisions"].as_f64().unwrap_or(0.0).max(1.0);
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} / {} | {:.3} | {:.2} | {:.2} ms | {} |\n",
                r.task.name(),
                run.label,
                rep["base"]["episodes"],
                rate_cell(&rep["base"]),
                rate_cell(&rep["steered"]),
                rep["steered_only"],
                rep["base_only"],
                rep["mcnemar_p"].as_f64().unwrap_or(f64::NAN),
                rep["fallbacks"].as_f64().unwrap_or(0.0) / decisions,
                rep["judge_ms"]["p50"].as_f64().unwrap_or(f64::NAN),
                paper(r.task).steering
            ));
        }
    }
    let cf_runs: Vec<_> = all
        .iter()
        .filter_map(|r| {
            let path = r.dir.join(format!("steer/{COUNTERFACTUAL_STEER}.json"));
            path.is_file()
                .then(|| dillo_pipeline::counterfactual::read_steering("MT1 1042", &path))
        })
        .collect::<std::result::Result<_, _>>()?;
    if !cf_runs.is_empty() {
        s.push_str("\n## Steering with the counterfactual critic (every judge and control on the same episodes)\n\nThe critic is trained on the counterfactual teacher's candidate groups (`cf/train`: q of each of N = 5 candidates from 2 base-policy finishes, training variants MT1 seed 42) and steers by the argmax of its predicted q; the controls choose among the same candidates without a judge (`docs/counterfactual.md`).\n\n");
        s.push_str(&dillo_pipeline::counterfactual::steering_table(&cf_runs));
    }
    s.push_str("\n## Ablations (the paper's ablation table: steered success with each judge, the paper's rule; verdict accuracy on the test split)\n\n| task | base | multistage | stage-3 only | verdict only (head) | MLP critic |\n|---|---|---|---|---|---|\n");
    for r in &all {
        let base = r
            .steer("head-paper")
            .map_or("–".into(), |v| pct(&v["report"]["base"]["rate"]));
        let cell = |tag: &str, method: &str| {
            let sr = r
                .steer(tag)
                .map_or("–".into(), |v| pct(&v["report"]["steered"]["rate"]));
            let acc = r
                .method(method)
                .map_or("–".into(), |m| pct(&m["verdict"]["accuracy"]));
            format!("{sr} (verdicts {acc})")
        };
        s.push_str(&format!(
            "| {} | {base} | {} | {} | {} | {} |\n",
            r.task.name(),
            cell("multistage-paper", "dillo-token-first"),
            cell("stage3-only-paper", "dillo-stage3-only"),
            cell("head-paper", "dillo-head"),
            cell("critic-paper", "mlp-critic"),
        ));
    }
    s.push_str("\nThe stage-3-only student has no steering run (a token-first judge costs 45-150 ms a decision on this CPU; the budget holds one such run, the multistage student's).\n");
    s.push_str("\nPaper (LIBERO mean success, 1B / 4B): base 74.7, multistage 78.0 / 78.9, stage-3 only 71.6 / 73.5, verdict only 75.1 / 72.2, MLP critic 74.2.\n");
    s.push_str("\n## Compute (wall time; the tasks ran side by side on the 2-core CPU, with other jobs)\n\n| task | SAC training | multistage student | verdict head | stage-3-only student |\n|---|---|---|---|---|\n");
    for r in &all {
        let policy = dillo_policy::checkpoint::spectrum(&r.dir.join("policy"))
            .unwrap_or_default()
            .iter()
            .filter_map(|c| read_json(&c.join("meta.json"))?["train_wall_s"].as_f64())
            .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
        let secs = |v: Option<f64>| v.map_or("–".into(), |x| format!("{x:.0} s"));
        let students: Vec<String> = StudentKind::ALL
            .iter()
            .map(|k| secs(train_wall_s(&r.dir.join(k.dir()).join("train_log.jsonl"))))
            .collect();
        s.push_str(&format!(
            "| {} | {} | {} |\n",
            r.task.name(),
            secs(policy),
            students.join(" | ")
        ));
    }
    // The per-task reports (T2O per slot, calibration, ROC, plots) go next to this one.
    let mut links = Vec::new();
    for r in &all {
        let src = r.dir.join("report");
        if !src.join("report.md").is_file() {
            continue;
        }
        let name = r.task.name();
        let dst = out.join(name);
        std::fs::create_dir_all(&dst)?;
        for e in std::fs::read_dir(&src)? {
            let e = e?;
            if e.file_type()?.is_file() {
                std::fs::copy(e.path(), dst.join(e.file_name()))
                    .with_context(|| format!("copying {}", e.path().display()))?;
            }
        }
        links.push(format!("[{name}]({name}/report.md)"));
    }
    if !links.is_empty() {
        s.push_str(&format!(
            "\nPer-task reports (T2O per slot, calibration, ROC, plots): {}.\n",
            links.join(", ")
        ));
    }
    std::fs::create_dir_all(out)?;
    crate::write_atomic(&out.join("report.md"), s.as_bytes())?;
    Ok(s)
}

/// Today's date (UTC), from the system clock.
fn chrono_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = secs.div_euclid(86_400) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}-{m:02}-{d:02}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use dillo_model::config::VerdictMode;
    use dillo_model::TrainConfig;
    use serde_json::json;

    #[test]
    fn the_date_is_a_civil_date() {
        let d = chrono_date();
        assert_eq!(d.len(), 10);
        assert!(d.starts_with("20"), "{d}");
    }

    #[test]
    fn every_student_configuration_parses_as_the_protocol_says() {
        let dir = Path::new("runs/x/soccer-v3");
        for budget in [Budget::Small, Budget::Full] {
            let plan = Plan::of(budget);
            for kind in StudentKind::ALL {
                let text = kind.config(dir, &plan);
                let cfg = TrainConfig::from_toml(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
                assert_eq!(cfg.data, "runs/x/soccer-v3/data");
                assert_eq!(cfg.out, format!("runs/x/soccer-v3/{}", kind.dir()));
                let epochs = [cfg.stage1.epochs, cfg.stage2.epochs, cfg.stage3.epochs];
                match kind {
                    StudentKind::Multistage => {
                        assert!(epochs.iter().all(|&e| e > 0.0), "{epochs:?}");
                        assert_eq!(cfg.student.verdict, VerdictMode::TokenFirst);
                        assert!(cfg.init_from.is_empty() && cfg.desc_weight > 0.0);
                    }
                    StudentKind::VerdictOnlyHead => {
                        assert_eq!(epochs, [0.0, 0.0, plan.head_epochs]);
                        assert_eq!(cfg.student.verdict, VerdictMode::Head);
                        assert_eq!(cfg.init_from, "runs/x/soccer-v3/student-main/after-stage2");
                        assert_eq!(cfg.desc_weight, 0.0);
                        assert_eq!(cfg.stage3.lr, 1e-3);
                    }
                    StudentKind::Stage3Only => {
                        assert_eq!(epochs, [0.0, 0.0, plan.curriculum.stages[2].0]);
                        assert_eq!(cfg.stage3.lr, plan.curriculum.stages[2].1);
                        assert!(cfg.init_from.is_empty() && cfg.desc_weight > 0.0);
                    }
                }
            }
        }
    }

    fn write(path: &Path, v: &Value) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, serde_json::to_string(v).unwrap()).unwrap();
    }

    fn arm(successes: u32) -> Value {
        let rate = successes as f64 / 50.0;
        json!({"episodes": 50, "successes": successes, "rate": rate,
               "wilson_lo": rate - 0.1, "wilson_hi": rate + 0.1})
    }

    #[test]
    fn the_report_lays_out_every_table_from_the_runs() {
        let root =
            std::env::temp_dir().join(format!("dillo-reproduce-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = root.join("runs");
        let task = runs.join("soccer-v3");
        write(
            &task.join("data/meta/stats.json"),
            &json!({"tuples": 21234}),
        );
        let verdict = |acc: f64| json!({"n": 100, "accuracy": acc, "balanced_accuracy": acc - 0.01, "roc_auc": 0.9});
        let fid = |t2o: f64| {
            json!({"reference": {"t2o": {"overall": t2o, "examples": 4,
            "per_slot": [{"scored": 6}, {"scored": 4}]}, "t2t": {"overall": t2o + 0.1}}})
        };
        write(
            &task.join("report/metrics.json"),
            &json!({
                "decision_steps": 1800, "episodes": 160, "teacher_labelled": 1800, "teacher_positive": 900,
                "teacher_fidelity": {"reference": {"t2o": {"examples": 1800, "overall": 0.97}}},
                "methods": [
                    {"method": "dillo-token-first", "descriptions": 300, "fidelity": fid(0.611), "verdict": verdict(0.712)},
                    {"method": "dillo-head", "descriptions": 0, "fidelity": null, "verdict": verdict(0.803)},
                    {"method": "dillo-stage3-only", "descriptions": 300, "fidelity": fid(0.432), "verdict": verdict(0.654)},
                    {"method": "mlp-critic", "descriptions": 0, "fidelity": null, "verdict": verdict(0.771)},
                    {"method": "cap", "descriptions": 40, "fidelity": fid(0.529), "verdict": null},
                ]
            }),
        );
        for (tag, steered) in [
            ("head-paper", 17),
            ("multistage-paper", 23),
            ("critic-paper", 19),
        ] {
            write(
                &task.join(format!("steer/{tag}.json")),
                &json!({"report": {"base": arm(20), "steered": arm(steered), "steered_only": 3,
                        "base_only": 2, "mcnemar_p": 1.0, "decisions": 100, "fallbacks": 50,
                        "judge_ms": {"p50": 0.5}}}),
            );
        }
        // Two runs of the multistage student (the second resumed): 30 s + 50 s.
        std::fs::create_dir_all(task.join("student-main")).unwrap();
        std::fs::write(
            task.join("student-main/train_log.jsonl"),
            "{\"elapsed_s\": 10}\n{\"elapsed_s\": 30}\n{\"elapsed_s\": 5}\n{\"elapsed_s\": 50}\n",
        )
        .unwrap();
        std::fs::create_dir_all(root.join("earlier-policy")).unwrap();
        std::os::unix::fs::symlink("../../earlier-policy", task.join("policy")).unwrap();
        std::fs::write(root.join("earlier-critic.parquet"), "").unwrap();
        std::fs::create_dir_all(task.join("eval")).unwrap();
        std::os::unix::fs::symlink(
            "../../../earlier-critic.parquet",
            task.join("eval/mlp-critic.parquet"),
        )
        .unwrap();
        let out = root.join("results");
        let md = write_report(&[Task::Soccer], &runs, &out, 1.0).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("report.md")).unwrap(), md);
        // Data, fidelity, verdicts, steering and the ablation table all carry the runs' numbers.
        assert!(
            md.contains("| soccer-v3 | 21234 | 1800 | 160 | 50.0 % |"),
            "{md}"
        );
        assert!(
            md.contains(
                "| soccer-v3 | DILLO, multistage | 300 | 2.5 | 0.611 | 0.711 | 0.518 / 0.586 |"
            ),
            "{md}"
        );
        assert!(md.contains("| soccer-v3 | few-shot captioning (CAP, sees o_{t+k}) | 40 | 2.5 | 0.529 | 0.629 | 0.626 |"), "{md}");
        assert!(
            md.contains("| soccer-v3 | the geometric teacher itself | 1800 | – | 0.970 |"),
            "{md}"
        );
        assert!(md.contains("| soccer-v3 | multistage student, token-first verdict | 100 | 71.2 % | 70.2 % | 0.900 | 82.7 / 87.4 % |"), "{md}");
        assert!(md.contains("| soccer-v3 | multistage student (token-first), the paper's rule | 50 | 40.0 % [30.0, 50.0] | 46.0 % [36.0, 56.0] | 3 / 2 | 1.000 | 0.50 | 0.50 ms |"), "{md}");
        assert!(
            md.contains("| soccer-v3 | 40.0 % | 46.0 % (verdicts 71.2 %) | – (verdicts 65.4 %) | 34.0 % (verdicts 80.3 %) | 38.0 % (verdicts 77.1 %) |"),
            "{md}"
        );
        assert!(md.contains("| soccer-v3 | – | 80 s | – | – |"), "{md}");
        // Missing runs are dashes or absent rows, never numbers; a linked stage is named.
        assert!(!md.contains("oracle diagnostic"), "{md}");
        assert!(
            md.contains("soccer-v3 `eval/mlp-critic.parquet` = `"),
            "{md}"
        );
        assert!(md.contains("soccer-v3 `policy` = `"), "{md}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
