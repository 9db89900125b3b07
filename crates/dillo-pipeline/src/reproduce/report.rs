//! `results/metaworld/report.md`: read only from what the stages wrote, in the paper's layout,
//! next to the paper's numbers.
use std::path::{Path, PathBuf};

use dillo_sim::Task;
use serde_json::Value;

use super::plan::{Plan, StudentKind, STEER_RUNS};
use super::stages::COUNTERFACTUAL_STEER;
use crate::PipelineError;

type Result<T> = std::result::Result<T, PipelineError>;

/// A JSON file, or None when it is missing or does not parse.
pub(crate) fn read_json(path: &Path) -> Option<Value> {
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

/// Writes `out/report.md` (and copies each task's own report beside it) from the runs under
/// `runs`; returns the markdown.
pub(crate) fn write_report(
    tasks: &[Task],
    runs: &Path,
    out: &Path,
    plan: &Plan,
    wall_s: f64,
) -> Result<String> {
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
        "Written by `dillo reproduce metaworld` on {} from the runs under `{}` (commit {}; this invocation {:.0} s). Geometric teacher (progress rule); Gemma-3 270M students (Q4_K_M GGUF backbone, LoRA r = 16); SAC policies over action chunks (k = 5). Test split: MT1 variants held out of training. Steering: N = 5, one round, {} paired base vs steered episodes on held-out variants (MT1 seed 1042) with the spectrum's 50 % checkpoint. The paper's numbers (DILLO-1B / 4B on a GPU, 20 steering episodes) are given for reference, not as like-for-like.\n\n",
        chrono_date(),
        runs.display(),
        crate::commands::git_commit(),
        wall_s,
        plan.steer_episodes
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
                .then(|| crate::counterfactual::read_steering("MT1 1042", &path))
        })
        .collect::<std::result::Result<_, _>>()?;
    if !cf_runs.is_empty() {
        s.push_str("\n## Steering with the counterfactual critic (every judge and control on the same episodes)\n\nThe critic is trained on the counterfactual teacher's candidate groups (`cf/train`: q of each of N = 5 candidates from 2 base-policy finishes, training variants MT1 seed 42) and steers by the argmax of its predicted q; the controls choose among the same candidates without a judge (`docs/counterfactual.md`).\n\n");
        s.push_str(&crate::counterfactual::steering_table(&cf_runs));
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
        std::fs::create_dir_all(&dst).map_err(|e| PipelineError::io(&dst, e))?;
        for e in std::fs::read_dir(&src).map_err(|e| PipelineError::io(&src, e))? {
            let e = e.map_err(|e| PipelineError::io(&src, e))?;
            let is_file = e
                .file_type()
                .map_err(|err| PipelineError::io(&e.path(), err))?
                .is_file();
            if is_file {
                std::fs::copy(e.path(), dst.join(e.file_name()))
                    .map_err(|err| PipelineError::io(&e.path(), err))?;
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
    let md = out.join("report.md");
    dillo_sim::atomic::write_file(&md, s.as_bytes())
        .map_err(|e| PipelineError::artifact(&md, e))?;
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
    use serde_json::json;

    #[test]
    fn the_date_is_a_civil_date() {
        let d = chrono_date();
        assert_eq!(d.len(), 10);
        assert!(d.starts_with("20"), "{d}");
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
        let md = write_report(
            &[Task::Soccer],
            &runs,
            &out,
            &Plan::of(super::super::Budget::Full),
            1.0,
        )
        .unwrap();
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
