//! `results/metaworld/report.md`: read only from what the stages wrote, in the paper's layout,
//! next to the paper's numbers.
use std::path::{Path, PathBuf};

use dillo_data::stats::Stats;
use dillo_eval::report::MethodReport;
use dillo_eval::ReportMetrics;
use dillo_model::train::LogEntry;
use dillo_policy::checkpoint::read_meta;
use dillo_policy::SuccessStats;
use dillo_sim::Task;
use dillo_steer::eval::{ArmReport, PairedReport, SteerRunFile};
use serde::de::DeserializeOwned;

use super::plan::{Plan, StudentKind, STEER_RUNS};
use super::stages::COUNTERFACTUAL_STEER;
use crate::PipelineError;

type Result<T> = std::result::Result<T, PipelineError>;

/// A JSON file as the type its stage wrote, or None when it is missing or does not read as one.
pub(crate) fn read_typed<T: DeserializeOwned>(path: &Path) -> Option<T> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// A percentage with one decimal, or a dash.
fn pct(v: Option<f64>) -> String {
    v.map_or("–".into(), |x| format!("{:.1} %", 100.0 * x))
}

/// A count, or a dash.
fn count(v: Option<impl std::fmt::Display>) -> String {
    v.map_or("–".into(), |x| x.to_string())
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
    /// `report/metrics.json` (`dillo eval`).
    metrics: Option<ReportMetrics>,
}

impl TaskRuns {
    fn method(&self, name: &str) -> Option<&MethodReport> {
        self.metrics
            .as_ref()?
            .methods
            .iter()
            .find(|m| m.method == name)
    }

    /// `steer/<tag>.json` (`dillo steer eval`).
    fn steer(&self, tag: &str) -> Option<PairedReport> {
        SteerRunFile::read(&self.dir.join(format!("steer/{tag}.json")))
            .ok()
            .map(|f| f.report)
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
        let Ok(entry) = serde_json::from_str::<LogEntry>(line) else {
            continue;
        };
        let t = entry.elapsed_s;
        if t < last {
            total += last;
        }
        last = t;
    }
    (last > 0.0 || total > 0.0).then_some(total + last)
}

fn rate_cell(a: &ArmReport) -> String {
    format!(
        "{} [{:.1}, {:.1}]",
        pct(Some(a.rate)),
        100.0 * a.wilson_lo,
        100.0 * a.wilson_hi
    )
}

fn num3(v: Option<f64>) -> String {
    v.map_or("–".into(), |x| format!("{x:.3}"))
}

/// A checkpoint's measured success, as `rate (episodes eps`.
fn measured(m: Option<SuccessStats>) -> (String, String) {
    (pct(m.map(|m| m.rate)), count(m.map(|m| m.episodes)))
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
            let metrics = read_typed(&dir.join("report/metrics.json"));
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
            let m = read_meta(&c).ok();
            wall = wall.max(m.as_ref().map_or(0.0, |m| m.train_wall_s));
            let (rate, episodes) = measured(m.and_then(|m| m.measured_success));
            cells.push(format!(
                "{} {rate} ({episodes} eps)",
                c.file_name().unwrap_or_default().to_string_lossy(),
            ));
        }
        if let Ok(m) = read_meta(&dir.join("best")) {
            let (rate, episodes) = measured(m.measured_success);
            cells.push(format!(
                "**best** {rate} ({episodes} eps; chosen on validation variants, MT1 seed 2042)"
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
        let stats: Option<Stats> = read_typed(&r.dir.join("data/meta/stats.json"));
        let m = r.metrics.as_ref();
        let positive = m.map_or(f64::NAN, |m| {
            m.teacher_positive as f64 / m.teacher_labelled as f64
        });
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} % |\n",
            r.task.name(),
            count(stats.map(|s| s.tuples)),
            count(m.map(|m| m.decision_steps)),
            count(m.map(|m| m.episodes)),
            100.0 * positive
        ));
    }
    s.push_str("\n## Descriptions: T2O and T2T fidelity (reference g_parse; each method on its own test sample)\n\nT2O and T2T score only the slots a description mentions, so a student that claims less can score higher: the claims column is the mean number of scored slots per description.\n\n| task | method | steps | claims per description | T2O | T2T | paper T2O (DILLO-1B / 4B; CAP 4B) |\n|---|---|---|---|---|---|---|\n");
    for r in &all {
        let pn = paper(r.task);
        for (name, label) in DESCRIPTION_ROWS {
            let Some(m) = r.method(name) else { continue };
            let fid = m.fidelity.as_ref().map(|f| &f.reference);
            let paper_cell = match name {
                "dillo-token-first" => pn.t2o,
                "cap" => pn.cap_t2o,
                _ => "",
            };
            let claims = fid.map(|f| {
                let scored: u64 = f.t2o.per_slot.iter().map(|x| x.counts.scored).sum();
                scored as f64 / f.t2o.examples as f64
            });
            s.push_str(&format!(
                "| {} | {label} | {} | {} | {} | {} | {paper_cell} |\n",
                r.task.name(),
                m.descriptions,
                claims.map_or("–".into(), |c| format!("{c:.1}")),
                num3(fid.and_then(|f| f.t2o.overall)),
                num3(fid.and_then(|f| f.t2t.as_ref()?.overall)),
            ));
        }
        let teacher = r.metrics.as_ref().and_then(|m| m.teacher_fidelity.as_ref());
        if let Some(t) = teacher.map(|f| &f.reference.t2o) {
            s.push_str(&format!(
                "| {} | the geometric teacher itself | {} | – | {} | – | |\n",
                r.task.name(),
                t.examples,
                num3(t.overall)
            ));
        }
    }
    s.push_str("\nThe LLM-judge score needs an OpenAI-compatible judge server (`dillo eval judge`); none is reachable on this machine, so it is not reported (paper, DILLO-1B: 0.471 / 0.592 / 0.655).\n");
    s.push_str("\n## Verdicts (test split, against the geometric teacher)\n\n| task | judge | steps scored | accuracy | balanced | ROC-AUC | paper (1B / 4B) |\n|---|---|---|---|---|---|---|\n");
    for r in &all {
        for (name, label) in VERDICT_ROWS {
            let Some(m) = r.method(name) else { continue };
            let v = m.verdict.as_ref();
            s.push_str(&format!(
                "| {} | {label} | {} | {} | {} | {} | {} |\n",
                r.task.name(),
                count(v.map(|v| v.n)),
                pct(v.and_then(|v| v.accuracy)),
                pct(v.and_then(|v| v.balanced_accuracy)),
                num3(v.and_then(|v| v.roc_auc)),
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
            let Some(rep) = r.steer(run.tag) else {
                continue;
            };
            let decisions = (rep.decisions as f64).max(1.0);
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} / {} | {:.3} | {:.2} | {:.2} ms | {} |\n",
                r.task.name(),
                run.label,
                rep.base.episodes,
                rate_cell(&rep.base),
                rate_cell(&rep.steered),
                rep.steered_only,
                rep.base_only,
                rep.mcnemar_p,
                rep.fallbacks as f64 / decisions,
                rep.judge_ms.p50,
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
        let base = pct(r.steer("head-paper").map(|v| v.base.rate));
        let cell = |tag: &str, method: &str| {
            let sr = pct(r.steer(tag).map(|v| v.steered.rate));
            let acc = pct(r.method(method).and_then(|m| m.verdict.as_ref()?.accuracy));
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
            .filter_map(|c| read_meta(c).ok().map(|m| m.train_wall_s))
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

    #[test]
    fn the_date_is_a_civil_date() {
        let d = chrono_date();
        assert_eq!(d.len(), 10);
        assert!(d.starts_with("20"), "{d}");
    }

    fn write<T: serde::Serialize>(path: &Path, v: &T) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, serde_json::to_string(v).unwrap()).unwrap();
    }

    fn arm(successes: u32) -> ArmReport {
        let rate = successes as f64 / 50.0;
        ArmReport {
            episodes: 50,
            successes: successes as usize,
            rate,
            wilson_lo: rate - 0.1,
            wilson_hi: rate + 0.1,
            ..ArmReport::default()
        }
    }

    fn verdict(acc: f64) -> dillo_eval::verdict::VerdictMetrics {
        dillo_eval::verdict::VerdictMetrics {
            n: 100,
            accuracy: Some(acc),
            balanced_accuracy: Some(acc - 0.01),
            roc_auc: Some(0.9),
            ..Default::default()
        }
    }

    fn fidelity(t2o: f64) -> dillo_eval::report::FidelityByMode {
        use dillo_eval::fidelity::{FidelityReport, SlotReport};
        use dillo_eval::report::FidelityPair;
        let slot = |scored| SlotReport {
            slot: dillo_eval::slots::SlotName::RobotX,
            counts: dillo_eval::SlotCounts {
                scored,
                ..Default::default()
            },
            accuracy: None,
        };
        dillo_eval::report::FidelityByMode {
            reference: FidelityPair {
                t2o: FidelityReport {
                    overall: Some(t2o),
                    examples: 4,
                    per_slot: vec![slot(6), slot(4)],
                    ..Default::default()
                },
                t2t: Some(FidelityReport {
                    overall: Some(t2o + 0.1),
                    ..Default::default()
                }),
            },
            ..Default::default()
        }
    }

    fn method(
        name: &str,
        descriptions: u64,
        fidelity: Option<dillo_eval::report::FidelityByMode>,
        verdict: Option<dillo_eval::verdict::VerdictMetrics>,
    ) -> MethodReport {
        MethodReport {
            method: name.into(),
            descriptions,
            fidelity,
            verdict,
            ..Default::default()
        }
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
            &Stats {
                tuples: 21234,
                ..Stats::compute(&[])
            },
        );
        let mut teacher = fidelity(0.97);
        teacher.reference.t2o.examples = 1800;
        write(
            &task.join("report/metrics.json"),
            &ReportMetrics {
                decision_steps: 1800,
                episodes: 160,
                teacher_labelled: 1800,
                teacher_positive: 900,
                teacher_fidelity: Some(teacher),
                methods: vec![
                    method(
                        "dillo-token-first",
                        300,
                        Some(fidelity(0.611)),
                        Some(verdict(0.712)),
                    ),
                    method("dillo-head", 0, None, Some(verdict(0.803))),
                    method(
                        "dillo-stage3-only",
                        300,
                        Some(fidelity(0.432)),
                        Some(verdict(0.654)),
                    ),
                    method("mlp-critic", 0, None, Some(verdict(0.771))),
                    method("cap", 40, Some(fidelity(0.529)), None),
                ],
                ..Default::default()
            },
        );
        for (tag, steered) in [
            ("head-paper", 17),
            ("multistage-paper", 23),
            ("critic-paper", 19),
        ] {
            let mut report = PairedReport {
                base: arm(20),
                steered: arm(steered),
                steered_only: 3,
                base_only: 2,
                mcnemar_p: 1.0,
                decisions: 100,
                fallbacks: 50,
                ..PairedReport::default()
            };
            report.judge_ms.p50 = 0.5;
            write(
                &task.join(format!("steer/{tag}.json")),
                &SteerRunFile {
                    judge: tag.into(),
                    report,
                },
            );
        }
        // The counterfactual arm: the critic's argmax run, its own section.
        write(
            &task.join(format!("steer/{COUNTERFACTUAL_STEER}.json")),
            &SteerRunFile {
                judge: "critic cf/critic".into(),
                report: PairedReport {
                    task: "soccer-v3".into(),
                    base: arm(20),
                    steered: arm(35),
                    steered_only: 16,
                    base_only: 1,
                    mcnemar_p: 2.6e-4,
                    ..PairedReport::default()
                },
            },
        );
        // Two runs of the multistage student (the second resumed): 30 s + 50 s.
        let log: String = [10.0, 30.0, 5.0, 50.0]
            .iter()
            .map(|&elapsed_s| {
                serde_json::to_string(&LogEntry {
                    elapsed_s,
                    ..LogEntry::default()
                })
                .unwrap()
                    + "\n"
            })
            .collect();
        std::fs::create_dir_all(task.join("student-main")).unwrap();
        std::fs::write(task.join("student-main/train_log.jsonl"), log).unwrap();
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
        // DILLO_DUMP_REPORT=FILE keeps the report, to diff two versions of this code.
        if let Some(dump) = std::env::var_os("DILLO_DUMP_REPORT") {
            std::fs::write(dump, &md).unwrap();
        }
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
        assert!(
            md.contains("## Steering with the counterfactual critic"),
            "{md}"
        );
        assert!(
            md.contains(
                "| soccer-v3 | MT1 1042 | critic cf/critic | 40.0 % [30.0, 50.0] (20/50) | 70.0 %"
            ),
            "{md}"
        );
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
