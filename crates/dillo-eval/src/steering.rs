//! The part of a `dillo steer eval` result a report shows: base vs steered success with their 95 %
//! Wilson intervals and the exact McNemar p-value. Read from the JSON that command writes
//! (`{"judge": NAME, "report": PairedReport}`, or a bare `PairedReport`); fields this crate does
//! not use are ignored, so the file may grow.
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::report::ReportError;

/// One arm (base or steered) of a paired steering evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerArm {
    /// Successful episodes.
    pub successes: u64,
    /// Episodes run.
    pub episodes: u64,
    /// successes / episodes.
    pub rate: f64,
    /// Lower end of the 95 % Wilson interval of `rate`.
    pub wilson_lo: f64,
    /// Upper end of the 95 % Wilson interval of `rate`.
    pub wilson_hi: f64,
}

/// A paired steering result, as a report shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerSummary {
    /// File it was read from.
    #[serde(default)]
    pub source: String,
    /// Judge name (student, critic, ...), when the file gives one.
    #[serde(default)]
    pub judge: Option<String>,
    /// Task evaluated.
    pub task: String,
    /// The unsteered policy.
    pub base: SteerArm,
    /// The steered policy.
    pub steered: SteerArm,
    /// Episodes only the steered arm solved.
    pub steered_only: u64,
    /// Episodes only the base arm solved.
    pub base_only: u64,
    /// Exact two-sided McNemar p-value on the discordant pairs.
    pub mcnemar_p: f64,
}

#[derive(Deserialize)]
struct Wrapped {
    judge: Option<String>,
    report: SteerSummary,
}

fn check_arm(name: &str, a: &SteerArm) -> Result<(), String> {
    if a.episodes == 0 {
        return Err(format!("{name}: no episodes"));
    }
    if a.successes > a.episodes {
        return Err(format!(
            "{name}: {} successes of {} episodes",
            a.successes, a.episodes
        ));
    }
    let unit = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
    if !(unit(a.rate) && unit(a.wilson_lo) && unit(a.wilson_hi))
        || a.wilson_lo > a.rate + 1e-9
        || a.rate > a.wilson_hi + 1e-9
    {
        return Err(format!(
            "{name}: rate {} and interval [{}, {}] are not nested in [0, 1]",
            a.rate, a.wilson_lo, a.wilson_hi
        ));
    }
    Ok(())
}

impl SteerSummary {
    /// Parse the JSON text of `dillo steer eval` (`source` names it in errors and in the report).
    pub fn parse(text: &str, source: &str) -> Result<Self, ReportError> {
        let err = |message: String| ReportError::Steering {
            path: source.into(),
            message,
        };
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| err(format!("not JSON: {e}")))?;
        let mut s = if value.get("report").is_some() {
            let w: Wrapped = serde_json::from_value(value)
                .map_err(|e| err(format!("not a `dillo steer eval` result: {e}")))?;
            SteerSummary {
                judge: w.judge,
                ..w.report
            }
        } else {
            serde_json::from_value(value)
                .map_err(|e| err(format!("not a `dillo steer eval` result: {e}")))?
        };
        s.source = source.to_string();
        check_arm("base", &s.base).map_err(err)?;
        check_arm("steered", &s.steered).map_err(err)?;
        if s.base.episodes != s.steered.episodes {
            return Err(err(format!(
                "the arms are not paired: {} base vs {} steered episodes",
                s.base.episodes, s.steered.episodes
            )));
        }
        if !(s.mcnemar_p.is_finite() && (0.0..=1.0).contains(&s.mcnemar_p)) {
            return Err(err(format!("mcnemar_p = {} is not in [0, 1]", s.mcnemar_p)));
        }
        Ok(s)
    }

    /// Read and check a steering result file.
    pub fn read(path: &Path) -> Result<Self, ReportError> {
        let text = std::fs::read_to_string(path).map_err(|e| ReportError::Steering {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Steered minus base success rate.
    pub fn delta(&self) -> f64 {
        self.steered.rate - self.base.rate
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REPORT: &str = r#"{"task":"soccer-v3",
        "base":{"successes":13,"episodes":20,"rate":0.65,"wilson_lo":0.433,"wilson_hi":0.819,"mean_steps":300.0},
        "steered":{"successes":16,"episodes":20,"rate":0.8,"wilson_lo":0.584,"wilson_hi":0.919,"mean_steps":250.0},
        "steered_only":4,"base_only":1,"mcnemar_p":0.375,"decisions":900}"#;

    #[test]
    fn reads_wrapped_and_bare_reports() {
        let wrapped = format!(r#"{{"judge":"student","report":{REPORT}}}"#);
        let s = SteerSummary::parse(&wrapped, "a.json").unwrap();
        assert_eq!(s.judge.as_deref(), Some("student"));
        assert_eq!(s.source, "a.json");
        assert_eq!((s.base.successes, s.steered.successes), (13, 16));
        assert!((s.delta() - 0.15).abs() < 1e-12);
        let bare = SteerSummary::parse(REPORT, "b.json").unwrap();
        assert_eq!(bare.judge, None);
        assert_eq!(bare.mcnemar_p, 0.375);
    }

    #[test]
    fn rejects_inconsistent_reports() {
        let bad = REPORT.replace(r#""successes":16"#, r#""successes":26"#);
        let e = SteerSummary::parse(&bad, "c.json").unwrap_err().to_string();
        assert!(
            e.contains("c.json") && e.contains("26 successes of 20"),
            "{e}"
        );
        let e = SteerSummary::parse("{\"task\": 1}", "d.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a `dillo steer eval` result"), "{e}");
        let unpaired = REPORT.replace(
            r#""successes":16,"episodes":20"#,
            r#""successes":16,"episodes":21"#,
        );
        assert!(SteerSummary::parse(&unpaired, "e.json")
            .unwrap_err()
            .to_string()
            .contains("not paired"));
    }
}
