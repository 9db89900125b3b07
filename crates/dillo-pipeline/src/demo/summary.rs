//! The demo's report as text: the markdown summary `dillo demo` prints and its one-line
//! `DEMO_RESULT` JSON.
use std::fmt::Write as _;

use super::{DemoReport, SteerJudge};

/// `writeln!` into a `String`, which cannot fail.
macro_rules! w {
    ($out:expr, $($arg:tt)*) => {
        writeln!($out, $($arg)*).expect("writing to a String")
    };
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

fn opt_pct(x: Option<f64>) -> String {
    x.map(pct).unwrap_or_else(|| "n/a".into())
}

impl SteerJudge {
    /// The judge's name, as `--steer-judge` takes it.
    pub fn name(self) -> &'static str {
        match self {
            SteerJudge::Critic => "critic",
            SteerJudge::Student => "student",
        }
    }
}

impl DemoReport {
    /// The demo's summary as printed: the markdown table of every arm, control and metric, the
    /// example predictions and the stage times (`wall_s`: the whole run's seconds).
    pub fn to_markdown(&self, wall_s: f64) -> String {
        let r = self;
        let mut out = String::new();
        let s = &r.steering;
        w!(
            out,
            "## dillo demo: {} ({} paired episodes on held-out variants, N={}, R={})",
            r.task,
            s.base.episodes,
            r.steer_config.n,
            r.steer_config.rounds
        );
        out.push('\n');
        w!(out, "| metric | value |");
        w!(out, "|---|---|");
        for (name, arm) in [("base", &s.base), ("steered", &s.steered)] {
            w!(
                out,
                "| {name} success | {} [{}, {}] ({}/{}) |",
                pct(arm.rate),
                pct(arm.wilson_lo),
                pct(arm.wilson_hi),
                arm.successes,
                arm.episodes
            );
        }
        w!(
            out,
            "| gain | {:+.1} pp; steered-only {} / base-only {}, exact McNemar p = {:.2e} |",
            100.0 * (s.steered.rate - s.base.rate),
            s.steered_only,
            s.base_only,
            s.mcnemar_p
        );
        for (name, c) in &s.controls {
            w!(
                out,
            "| control: {name} (same episodes) | {} [{}, {}]; steered beats it {} / {}, p = {:.2e} |",
            pct(c.arm.rate),
            pct(c.arm.wilson_lo),
            pct(c.arm.wilson_hi),
            c.steered_only,
            c.control_only,
            c.steered_vs_p
        );
        }
        if let Some(m) = &r.ranking {
            w!(
                out,
            "| critic ranking (held-out states vs the counterfactual teacher) | within-state AUC {:.3} over {} pairs; regret {:.3} (candidate 1: {:.3}); calibration error {:.3} |",
            m.within_state_auc, m.pairs, m.regret, m.regret_first, m.calibration_error
        );
        }
        if let Some(st) = &r.student {
            w!(
                out,
            "| verdict accuracy (vs teacher) | {} (balanced {}; majority class {}) over {} steps |",
            pct(st.verdict_acc),
            pct(st.verdict_balanced_acc),
            pct(st
                .teacher_positive_share
                .max(1.0 - st.teacher_positive_share)),
            st.eval_steps
        );
            w!(
                out,
                "| T2O (improved / reference parser) | {} / {} over {} descriptions |",
                opt_pct(st.t2o),
                opt_pct(st.t2o_reference),
                st.described_steps
            );
            w!(out, "| T2T (vs teacher text) | {} |", opt_pct(st.t2t));
        } else if r.manifest.student.is_some() {
            w!(
                out,
                "| student | trained on candidate groups only (it judges with `--steer-judge student`; it was not taught to describe): no verdict accuracy, T2O or T2T |"
            );
        } else {
            w!(
                out,
                "| student | none shipped for this task: no verdict accuracy, T2O or T2T |"
            );
        }
        w!(
                out,
        "| latency per decision (p50 / p95) | {:.2} / {:.2} ms (policy {:.2} / {:.2} ms, {} verdicts {:.2} / {:.2} ms) |",
        s.decision_ms.p50, s.decision_ms.p95, s.policy_ms.p50, s.policy_ms.p95,
        r.steer_judge.name(),
        s.judge_ms.p50, s.judge_ms.p95
    );
        if let Some(st) = &r.student {
            w!(
                out,
                "| student, one candidate | verdict {:.1} ms, verdict + description {:.0} ms |",
                st.verdict_ms_mean,
                st.describe_ms_mean
            );
        }
        w!(
                out,
        "| steering | {} decisions, {:.2} refusals/decision, {} fallbacks, {} deadline misses |",
        s.decisions, s.refusals_per_decision, s.fallbacks, s.deadline_misses
    );
        out.push('\n');
        let examples = r
            .student
            .as_ref()
            .map(|st| st.examples.as_slice())
            .unwrap_or(&[]);
        for (i, x) in examples.iter().enumerate() {
            w!(
                out,
            "example {} (episode {}, decision {}):\n  student: [{} p={:.2}] {}\n  teacher: [{}] {}\n  T2O of the student's description vs the simulator: {}",
            i + 1,
            x.episode_id,
            x.decision_index,
            if x.positive { "Positive" } else { "Negative" },
            x.p_positive,
            x.description,
            if x.teacher_positive { "Positive" } else { "Negative" },
            x.teacher_description,
            opt_pct(x.t2o)
        );
        }
        out.push('\n');
        let times: Vec<String> = r
            .stages
            .iter()
            .map(|t| {
                format!(
                    "{} {:.1} s{}",
                    t.stage,
                    t.seconds,
                    if t.cached { " (cached)" } else { "" }
                )
            })
            .collect();
        w!(out, "time: {} ; total {:.1} s", times.join(", "), wall_s);
        out
    }

    /// The one-line machine-readable result (`DEMO_RESULT {json}` in the output).
    pub fn result_line(&self, wall_s: f64) -> serde_json::Value {
        let (r, s) = (self, &self.steering);
        let controls: serde_json::Map<String, serde_json::Value> = s
            .controls
            .iter()
            .map(|(k, c)| (k.clone(), serde_json::json!(c.arm.rate)))
            .collect();
        serde_json::json!({
            "task": r.task, "episodes": s.base.episodes, "base_sr": s.base.rate,
            "steered_sr": s.steered.rate, "p_value": s.mcnemar_p, "steer_episodes": s.base.episodes,
            "controls": controls,
            "within_state_auc": r.ranking.as_ref().map(|m| m.within_state_auc),
            "verdict_acc": r.student.as_ref().map(|st| st.verdict_acc),
            "t2o": r.student.as_ref().and_then(|st| st.t2o),
            "decision_ms_p50": s.decision_ms.p50, "wall_s": wall_s,
        })
    }
}
