//! `dillo reproduce metaworld`: the MetaWorld protocol for all three tasks with the project's own
//! commands (each a child process a user can rerun), every stage skipped when its output is complete,
//! then `results/metaworld/report.md` in the paper's layout next to the paper's numbers.
//!
//! Per task, under `RUNS/<task>/`: `policy/` (SAC, checkpoints at 20/50/80 % + final), `data/` (the
//! spectrum x observation noise 0 and 0.05, geometric annotations, split by variant),
//! `student-head/` (the verdict head, trained verdict-only), `eval/` (head and MLP-critic predictions
//! on the test split), `steer/` (paired base vs steered episodes on held-out variants: the head with the
//! paper's rule and with max-p, and the oracle diagnostic), `report/` (`dillo eval report`).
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
    episodes: usize,
    head_epochs: f64,
    steer_episodes: usize,
}

impl Plan {
    fn of(b: Budget) -> Self {
        match b {
            Budget::Small => Plan {
                sac_steps: 20_000,
                episodes: 10,
                head_epochs: 1.0,
                steer_episodes: 6,
            },
            Budget::Full => Plan {
                sac_steps: 250_000,
                episodes: 150,
                head_epochs: 3.0,
                steer_episodes: 50,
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
    let cfg = dir.join("student-head.toml");
    let toml = format!(
        "# written by `dillo reproduce metaworld`: the verdict head, verdict-only, from a fresh student\ndata = \"{}\"\nannotations = \"geometric\"\nout = \"{}\"\nbatch_size = 64\nmax_train_examples = 0\nmax_val_examples = 64\ncheckpoint_every = 200\nthreads = 1\ndesc_weight = 0.0\n\n[student]\nplacement = \"prompt-first\"\nverdict = \"head\"\nmax_description_tokens = 48\n\n[stage1]\nepochs = 0.0\n[stage2]\nepochs = 0.0\n[stage3]\nepochs = {:.1}\nlr = 1e-3\n",
        p(dir, "data"),
        p(dir, "student-head"),
        plan.head_epochs
    );
    if !dir.join("student-head/student/config.json").is_file() {
        dillo_data::dataset::write_atomic(&cfg, toml.as_bytes())?;
        dillo(&strings(&["train", "--config", &cfg.display().to_string()]))?;
    }
    let student = p(dir, "student-head/student");
    if !dir.join("eval/dillo-head.parquet").is_file() {
        dillo(&strings(&[
            "predict",
            "--student",
            &student,
            "--data",
            &p(dir, "data"),
            "--split",
            "test",
            "--method",
            "dillo-head",
            "--out",
            &p(dir, "eval/dillo-head.parquet"),
        ]))?;
    }
    if !dir.join("eval/mlp-critic.parquet").is_file() {
        dillo(&strings(&[
            "critic",
            "--data",
            &p(dir, "data"),
            "--out",
            &p(dir, "eval/mlp-critic.parquet"),
        ]))?;
    }
    // Steering with the spectrum's middle checkpoint (room to help), on held-out variants.
    let policy = spec
        .iter()
        .find(|p| p.ends_with("threshold-0.50"))
        .or_else(|| spec.last())
        .context("the SAC run saved no checkpoint")?
        .display()
        .to_string();
    let episodes = plan.steer_episodes.to_string();
    for (tag, judge, selection, fallback) in [
        (
            "head-paper",
            Some(&student),
            "first-positive",
            "first-candidate",
        ),
        ("head-maxp", Some(&student), "max-p-positive", "highest-p"),
        ("oracle", None, "first-positive", "first-candidate"),
    ] {
        let out = dir.join(format!("steer/{tag}.json"));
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
            selection,
            "--fallback",
            fallback,
            "--out",
            &out.display().to_string(),
        ]);
        match judge {
            Some(s) => args.extend(strings(&["--student", s])),
            None => args.push("--oracle".into()),
        }
        dillo(&args)?;
    }
    dillo(&strings(&[
        "eval",
        "report",
        "--data",
        &p(dir, "data"),
        "--split",
        "test",
        "--predictions",
        &p(dir, "eval/dillo-head.parquet"),
        "--predictions",
        &p(dir, "eval/mlp-critic.parquet"),
        "--steer",
        &p(dir, "steer/head-paper.json"),
        "--steer",
        &p(dir, "steer/head-maxp.json"),
        "--steer",
        &p(dir, "steer/oracle.json"),
        "--out",
        &p(dir, "report"),
    ]))?;
    Ok(())
}

fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn pct(v: &Value) -> String {
    v.as_f64()
        .map_or("–".into(), |x| format!("{:.1} %", 100.0 * x))
}

/// The paper's MetaWorld numbers (DILLO-1B / 4B): verdict accuracy, base -> steered success (20 episodes).
fn paper(task: Task) -> (&'static str, &'static str) {
    match task {
        Task::Soccer => ("82.7 / 87.4 %", "65 -> 75 / 80 %"),
        Task::SweepInto => ("97.7 / 92.1 %", "80 -> 90 / 85 %"),
        Task::DrawerOpen => ("80.6 / 94.7 %", "75 -> 70 / 90 %"),
    }
}

fn write_report(tasks: &[Task], runs: &Path, out: &Path, wall_s: f64) -> Result<String> {
    let mut s = String::from("# MetaWorld: DILLO reproduced on a CPU budget\n\n");
    s.push_str(&format!(
        "Written by `dillo reproduce metaworld` on {} from the runs under `{}` (commit {}; this invocation {:.0} s). Geometric teacher (progress rule), Gemma-3 270M student with the verdict head trained verdict-only, SAC policies over action chunks (k = 5). Steering: N = 5, one round, paired base vs steered episodes on held-out variants (MT1 seed 1042) with the spectrum's 50 % checkpoint. The paper's numbers (DILLO-1B / 4B on a GPU, 20 episodes) are given for reference, not as like-for-like.\n\n",
        chrono_date(),
        runs.display(),
        crate::cmd_demo::git_commit(),
        wall_s
    ));
    s.push_str("## Policies (success on held-out variants as measured when each checkpoint was saved)\n\n| task | checkpoints (success) | training wall time |\n|---|---|---|\n");
    for &t in tasks {
        let dir = runs.join(t.name()).join("policy");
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
            t.name(),
            cells.join(", "),
            wall
        ));
    }
    s.push_str("\n## Verdicts (test split, held-out variants, against the geometric teacher)\n\n| task | steps scored | head trained from | DILLO head accuracy | balanced | ROC-AUC | MLP critic accuracy | paper (1B / 4B) |\n|---|---|---|---|---|---|---|---|\n");
    for &t in tasks {
        let m = read_json(&runs.join(t.name()).join("report/metrics.json")).unwrap_or(Value::Null);
        let method = |name: &str| {
            m["methods"]
                .as_array()
                .and_then(|a| a.iter().find(|x| x["method"] == name).cloned())
                .unwrap_or(Value::Null)
        };
        let (h, c) = (method("dillo-head"), method("mlp-critic"));
        let student = read_json(&runs.join(t.name()).join("student-head/student/config.json"))
            .unwrap_or(Value::Null);
        // `dillo train` nests its own record under provenance.provenance.
        let prov = &student["provenance"];
        let init = if prov["provenance"].is_object() {
            &prov["provenance"]["config"]["init_from"]
        } else {
            &prov["config"]["init_from"]
        };
        let from = match init.as_str() {
            Some("") | None => "a fresh student (no stage 1-2)".to_string(),
            Some(dir) => format!("the stage-2 checkpoint `{dir}`"),
        };
        s.push_str(&format!(
            "| {} | {} | {from} | {} | {} | {} | {} | {} |\n",
            t.name(),
            h["rows"],
            pct(&h["verdict"]["accuracy"]),
            pct(&h["verdict"]["balanced_accuracy"]),
            h["verdict"]["roc_auc"]
                .as_f64()
                .map_or("–".into(), |x| format!("{x:.3}")),
            pct(&c["verdict"]["accuracy"]),
            paper(t).0
        ));
    }
    s.push_str("\n## Steering (paired episodes, 95 % Wilson intervals, exact McNemar test)\n\n| task | judge and rule | episodes | base | steered | steered-only / base-only | McNemar p | fallbacks per decision | verdicts p50 | paper (1B / 4B) |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for &t in tasks {
        for (tag, what) in [
            (
                "head-paper",
                "head, first positive else first candidate (the paper's rule)",
            ),
            ("head-maxp", "head, highest-p positive else highest p"),
            (
                "oracle",
                "oracle diagnostic: simulated outcome + teacher rule",
            ),
        ] {
            let Some(v) = read_json(&runs.join(t.name()).join(format!("steer/{tag}.json"))) else {
                continue;
            };
            let r = &v["report"];
            let arm = |a: &Value| {
                format!(
                    "{} [{:.1}, {:.1}]",
                    pct(&a["rate"]),
                    100.0 * a["wilson_lo"].as_f64().unwrap_or(f64::NAN),
                    100.0 * a["wilson_hi"].as_f64().unwrap_or(f64::NAN)
                )
            };
            let decisions = r["decisions"].as_f64().unwrap_or(0.0).max(1.0);
            s.push_str(&format!(
                "| {} | {what} | {} | {} | {} | {} / {} | {:.3} | {:.2} | {:.2} ms | {} |\n",
                t.name(),
                r["base"]["episodes"],
                arm(&r["base"]),
                arm(&r["steered"]),
                r["steered_only"],
                r["base_only"],
                r["mcnemar_p"].as_f64().unwrap_or(f64::NAN),
                r["fallbacks"].as_f64().unwrap_or(0.0) / decisions,
                r["judge_ms"]["p50"].as_f64().unwrap_or(f64::NAN),
                paper(t).1
            ));
        }
    }
    // The per-task reports (T2O, calibration, ROC, plots) go next to this one.
    let mut links = Vec::new();
    for &t in tasks {
        let src = runs.join(t.name()).join("report");
        if !src.join("report.md").is_file() {
            continue;
        }
        let dst = out.join(t.name());
        std::fs::create_dir_all(&dst)?;
        for e in std::fs::read_dir(&src)? {
            let e = e?;
            if e.file_type()?.is_file() {
                std::fs::copy(e.path(), dst.join(e.file_name()))
                    .with_context(|| format!("copying {}", e.path().display()))?;
            }
        }
        links.push(format!("[{0}]({0}/report.md)", t.name()));
    }
    if !links.is_empty() {
        s.push_str(&format!(
            "\nPer-task reports (T2O, calibration, ROC, plots): {}.\n",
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
    #[test]
    fn the_date_is_a_civil_date() {
        let d = super::chrono_date();
        assert_eq!(d.len(), 10);
        assert!(d.starts_with("20"), "{d}");
    }
}
