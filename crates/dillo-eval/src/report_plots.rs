//! Which plots a report gets, from its metrics: verdict calibration and ROC (methods with
//! probabilities), T2O per slot (methods with descriptions, improved parser) and base vs steered
//! success (steering results). A plot without data is left out.
use crate::plots::{
    calibration_svg, grouped_bars_svg, interval_bars_svg, roc_svg, IntervalBar, PlotError,
};
use crate::report::ReportMetrics;
use crate::slots::SlotName;

/// `(file name, SVG)` of each plot that has data.
pub fn plots(m: &ReportMetrics) -> Result<Vec<(String, String)>, PlotError> {
    let mut out = Vec::new();
    let with_p: Vec<_> = m
        .methods
        .iter()
        .filter_map(|r| Some((r.method.clone(), r.verdict.as_ref()?)))
        .filter(|(_, v)| v.n_with_probability > 0)
        .collect();
    if !with_p.is_empty() {
        let series: Vec<_> = with_p
            .iter()
            .map(|(name, v)| (name.clone(), v.calibration.clone()))
            .collect();
        out.push(("calibration.svg".to_string(), calibration_svg(&series)?));
    }
    let roc: Vec<_> = with_p
        .iter()
        .filter_map(|(name, v)| Some((name.clone(), v.roc.clone(), v.roc_auc?)))
        .collect();
    if !roc.is_empty() {
        out.push(("roc.svg".to_string(), roc_svg(&roc)?));
    }
    let described: Vec<_> = m
        .methods
        .iter()
        .filter_map(|r| Some((r.method.clone(), r.fidelity.as_ref()?)))
        .collect();
    if !described.is_empty() {
        let labels: Vec<String> = SlotName::ALL.iter().map(|s| s.to_string()).collect();
        let mut series: Vec<(String, Vec<Option<f64>>)> = described
            .iter()
            .map(|(name, f)| {
                let v = f.improved.t2o.per_slot.iter().map(|s| s.accuracy).collect();
                (name.clone(), v)
            })
            .collect();
        if let Some(t) = &m.teacher_fidelity {
            let v = t.improved.t2o.per_slot.iter().map(|s| s.accuracy).collect();
            series.push(("teacher".into(), v));
        }
        out.push((
            "t2o_slots.svg".to_string(),
            grouped_bars_svg(
                "T2O per slot (improved g_parse)",
                "accuracy",
                &labels,
                &series,
            )?,
        ));
    }
    if !m.steering.is_empty() {
        let bars: Vec<IntervalBar> = m
            .steering
            .iter()
            .flat_map(|s| {
                let group = match &s.judge {
                    Some(j) => format!("{} ({j})", s.task),
                    None => s.task.clone(),
                };
                [("base", &s.base), ("steered", &s.steered)].map(|(series, a)| IntervalBar {
                    group: group.clone(),
                    series: series.to_string(),
                    value: a.rate,
                    lo: a.wilson_lo,
                    hi: a.wilson_hi,
                })
            })
            .collect();
        out.push((
            "steering.svg".to_string(),
            interval_bars_svg(
                "Episode success, base vs steered (95 % Wilson)",
                "success rate",
                &bars,
            )?,
        ));
    }
    Ok(out)
}
