//! `report.md`: the report's tables in the paper's layout (methods as columns: DILLO, FS, ZS, CAP),
//! every number taken from a [`ReportMetrics`].
use std::fmt::Write;

use crate::fidelity::FidelityReport;
use crate::parse::ParseMode;
use crate::report::{FidelityByMode, ReportMetrics};
use crate::slots::SlotName;

const NONE: &str = "–";

/// A value to 3 decimals, `–` when undefined.
pub fn num(v: Option<f64>) -> String {
    v.map_or(NONE.to_string(), |v| format!("{v:.3}"))
}

/// A fraction as a percentage to 1 decimal.
pub fn pct(v: f64) -> String {
    format!("{:.1} %", 100.0 * v)
}

fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

fn header(cells: &[String]) -> String {
    let rule: Vec<String> = cells.iter().map(|_| "---".to_string()).collect();
    row(cells) + &row(&rule)
}

fn modes() -> [(ParseMode, &'static str); 2] {
    [
        (ParseMode::Reference, "ref."),
        (ParseMode::Improved, "impr."),
    ]
}

/// The columns of the fidelity tables: methods with descriptions, then the teacher (T2O only).
fn fidelity_columns(m: &ReportMetrics, with_teacher: bool) -> Vec<(String, &FidelityByMode)> {
    let mut cols: Vec<(String, &FidelityByMode)> = m
        .methods
        .iter()
        .filter_map(|r| Some((r.method.clone(), r.fidelity.as_ref()?)))
        .collect();
    if with_teacher {
        if let Some(t) = &m.teacher_fidelity {
            cols.push(("teacher".into(), t));
        }
    }
    cols
}

fn slot_cell(r: &FidelityReport, slot: SlotName) -> String {
    r.per_slot
        .iter()
        .find(|s| s.slot == slot)
        .filter(|s| s.counts.scored > 0)
        .map_or(NONE.to_string(), |s| {
            format!("{} ({})", num(s.accuracy), s.counts.scored)
        })
}

fn per_slot_table(out: &mut String, cols: &[(String, Option<&FidelityReport>, &str)]) {
    let mut head = vec!["Slot".to_string()];
    head.extend(cols.iter().map(|(name, _, mode)| format!("{name} {mode}")));
    out.push_str(&header(&head));
    for slot in SlotName::ALL {
        let mut cells = vec![format!("`{slot}`")];
        cells.extend(
            cols.iter()
                .map(|(_, r, _)| r.map_or(NONE.to_string(), |r| slot_cell(r, slot))),
        );
        out.push_str(&row(&cells));
    }
    type Summary = fn(&FidelityReport) -> Option<f64>;
    let summaries: [(&str, Summary); 3] = [
        ("**overall** (micro)", |r| r.overall),
        ("macro over slots", |r| r.macro_slot),
        ("mean per example", |r| r.mean_example),
    ];
    for (label, f) in summaries {
        let mut cells = vec![label.to_string()];
        cells.extend(cols.iter().map(|(_, r, _)| num(r.and_then(f))));
        out.push_str(&row(&cells));
    }
    let mut cells = vec!["examples scored / added".to_string()];
    cells.extend(cols.iter().map(|(_, r, _)| {
        r.map_or(NONE.to_string(), |r| {
            format!("{} / {}", r.examples_scored, r.examples)
        })
    }));
    out.push_str(&row(&cells));
}

fn fidelity_section(out: &mut String, m: &ReportMetrics) {
    let cols = fidelity_columns(m, true);
    out.push_str("## Fidelity\n\n");
    if cols.is_empty() {
        out.push_str("No method gave descriptions and there are no teacher labels.\n\n");
        return;
    }
    out.push_str(
        "T2O scores each description, parsed by `g_parse`, against `f_extract` of the true \
         transition (only the slots it mentions; a claim with no true label counts as wrong). T2T \
         scores it against the parsed teacher description (slots both mention). Cells of the first \
         table are the mean per-example accuracy, the paper's measure. `ref.` is the paper's parser \
         (its traps included), `impr.` the fixed one. The `teacher` column is the teacher's own \
         descriptions against `f_extract`.\n\n",
    );
    let mut head = vec![
        "Task".to_string(),
        "Fidelity".to_string(),
        "g_parse".to_string(),
    ];
    head.extend(cols.iter().map(|(n, _)| n.clone()));
    out.push_str(&header(&head));
    for kind in ["T2O", "T2T"] {
        for (mode, label) in [
            (ParseMode::Reference, "reference"),
            (ParseMode::Improved, "improved"),
        ] {
            let mut cells = vec![m.title(), kind.to_string(), label.to_string()];
            cells.extend(cols.iter().map(|(_, f)| {
                let pair = f.mode(mode);
                let r = if kind == "T2O" {
                    Some(&pair.t2o)
                } else {
                    pair.t2t.as_ref()
                };
                num(r.and_then(|r| r.mean_example))
            }));
            out.push_str(&row(&cells));
        }
    }
    out.push_str(
        "\n### T2O per slot\n\nAccuracy (scored claims) per slot; `–`: no claim scored.\n\n",
    );
    let t2o: Vec<(String, Option<&FidelityReport>, &str)> = cols
        .iter()
        .flat_map(|(n, f)| modes().map(|(mode, label)| (n.clone(), Some(&f.mode(mode).t2o), label)))
        .collect();
    per_slot_table(out, &t2o);
    let t2t_cols = fidelity_columns(m, false);
    if t2t_cols
        .iter()
        .any(|(_, f)| f.reference.t2t.is_some() || f.improved.t2t.is_some())
    {
        out.push_str(
            "\n### T2T per slot\n\nAccuracy (scored claims) per slot; `–`: no claim scored.\n\n",
        );
        let t2t: Vec<(String, Option<&FidelityReport>, &str)> = t2t_cols
            .iter()
            .flat_map(|(n, f)| {
                modes().map(|(mode, label)| (n.clone(), f.mode(mode).t2t.as_ref(), label))
            })
            .collect();
        per_slot_table(out, &t2t);
    }
    out.push('\n');
}

fn verdict_section(out: &mut String, m: &ReportMetrics) {
    let with: Vec<_> = m
        .methods
        .iter()
        .filter_map(|r| Some((r.method.as_str(), r.verdict.as_ref()?)))
        .collect();
    out.push_str("## Verdicts\n\n");
    if with.is_empty() {
        out.push_str("No method gave verdicts that can be compared with a teacher verdict.\n\n");
        return;
    }
    out.push_str(
        "Against the teacher verdict. Negative (a chunk to reject) is the class of interest for \
         precision, recall and F1; ROC-AUC and ECE use the predicted p(positive), the curve in 10 \
         equal-width bins.\n\n",
    );
    let head: Vec<String> = [
        "Method",
        "n",
        "Accuracy",
        "Balanced acc.",
        "Neg. precision",
        "Neg. recall",
        "Neg. F1",
        "ROC-AUC",
        "ECE",
        "TP / TN / FP / FN",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    out.push_str(&header(&head));
    for (name, v) in &with {
        let c = v.confusion;
        out.push_str(&row(&[
            name.to_string(),
            v.n.to_string(),
            num(v.accuracy),
            num(v.balanced_accuracy),
            num(v.negative.precision),
            num(v.negative.recall),
            num(v.negative.f1),
            num(v.roc_auc),
            num(v.ece),
            format!("{} / {} / {} / {}", c.tp, c.tn, c.fp, c.fn_),
        ]));
    }
    for (name, v) in &with {
        if v.n_with_probability == 0 {
            continue;
        }
        let _ = write!(
            out,
            "\n### Calibration: {name}\n\n{} predictions with a probability.\n\n",
            v.n_with_probability
        );
        out.push_str(&header(&[
            "p(positive) bin".into(),
            "count".into(),
            "mean p".into(),
            "teacher positive rate".into(),
        ]));
        for b in &v.calibration {
            out.push_str(&row(&[
                format!(
                    "[{:.1}, {:.1}{}",
                    b.lo,
                    b.hi,
                    if b.hi >= 1.0 { "]" } else { ")" }
                ),
                b.count.to_string(),
                num(b.mean_p),
                num(b.positive_rate),
            ]));
        }
    }
    out.push('\n');
}

fn steering_section(out: &mut String, m: &ReportMetrics) {
    if m.steering.is_empty() {
        return;
    }
    out.push_str(
        "## Steering\n\nEpisode success of the base and the steered policy on the same variants \
         and seeds, with 95 % Wilson intervals; McNemar's exact test on the discordant episodes.\n\n",
    );
    out.push_str(&header(
        &[
            "Task",
            "Judge",
            "Episodes",
            "Base SR [95 % CI]",
            "Steered SR [95 % CI]",
            "Δ (pp)",
            "Steered only / base only",
            "McNemar p",
            "Source",
        ]
        .map(String::from),
    ));
    for s in &m.steering {
        let arm = |a: &crate::steering::SteerArm| {
            format!(
                "{} [{:.1}, {:.1}] ({}/{})",
                pct(a.rate),
                100.0 * a.wilson_lo,
                100.0 * a.wilson_hi,
                a.successes,
                a.episodes
            )
        };
        out.push_str(&row(&[
            s.task.clone(),
            s.judge.clone().unwrap_or_else(|| NONE.into()),
            s.base.episodes.to_string(),
            arm(&s.base),
            arm(&s.steered),
            format!("{:+.1}", 100.0 * s.delta()),
            format!("{} / {}", s.steered_only, s.base_only),
            format!("{:.3}", s.mcnemar_p),
            format!("`{}`", s.source),
        ]));
    }
    out.push('\n');
}

/// The whole `report.md`.
pub fn render(m: &ReportMetrics) -> String {
    let mut out = format!("# dillo evaluation: {}\n\n", m.title());
    let _ = writeln!(
        out,
        "- Dataset `{}`, split `{}`: {} decision steps in {} episodes.",
        m.dataset, m.split, m.decision_steps, m.episodes
    );
    match &m.annotations {
        Some(a) => {
            let share = if m.teacher_labelled > 0 {
                format!(
                    ", {} positive",
                    pct(m.teacher_positive as f64 / m.teacher_labelled as f64)
                )
            } else {
                String::new()
            };
            let _ = writeln!(
                out,
                "- Teacher: annotation set `{a}`, {} decision steps labelled{share}.",
                m.teacher_labelled
            );
        }
        None => out.push_str("- Teacher: no annotation set (no T2T, no verdict metrics).\n"),
    }
    for r in &m.methods {
        let _ = writeln!(
            out,
            "- Method `{}`: {} predictions, {} with a description, {} verdicts scored.",
            r.method, r.rows, r.descriptions, r.verdicts
        );
    }
    out.push('\n');
    fidelity_section(&mut out, m);
    verdict_section(&mut out, m);
    steering_section(&mut out, m);
    if let Some(h) = &m.human {
        out.push_str(
            &h.to_markdown()
                .replacen("### Human validation", "## Human validation", 1),
        );
        out.push('\n');
    }
    if !m.plots.is_empty() {
        out.push_str("## Plots\n\n");
        for p in &m.plots {
            let _ = writeln!(out, "![{}]({p})\n", p.trim_end_matches(".svg"));
        }
    }
    out
}
