//! Evaluation: f_extract, g_parse, fidelity, verdict metrics (see the evaluation issue).
//!
//! - [`slots`]: the canonical slot space ([`Slots`]) and its JSON form.
//! - [`parse`]: [`g_parse`], the description parser, in [`ParseMode::Reference`] (the paper's,
//!   traps included) and [`ParseMode::Improved`] (fixed).
//! - [`extract`]: [`f_extract`], the same slots from privileged states.
//! - [`fidelity`]: T2O / T2T accumulators, per slot and overall.
//! - [`judge`]: the LLM judge score (atomic facts of the reference, 1 / 0.5 / 0 support, mean fact
//!   recall) through any OpenAI-compatible server; [`preference`]: the AI preference study.
//! - [`human`]: the human validation study's agreement tables (`dillo eval human`).
//! - [`verdict`]: verdict metrics (accuracy, balanced accuracy, Negative-class precision / recall /
//!   F1, rank ROC-AUC, calibration curve, ECE).
//! - [`report`]: a dataset split's truth joined with any methods' predictions
//!   ([`dillo_data::PredictionRow`]) and steering results ([`steering`]); [`report::write_report`]
//!   writes `report.md` ([`markdown`]), `metrics.json` and SVG plots ([`plots`], [`report_plots`]).
pub mod extract;
pub mod fidelity;
pub mod human;
pub mod judge;
pub mod markdown;
pub mod parse;
pub mod plots;
pub mod preference;
pub mod ranking;
pub mod report;
pub mod report_plots;
pub mod slots;
pub mod steering;
pub mod verdict;
pub mod viz;

pub use extract::{f_extract, f_extract_with, ExtractConfig, ExtractInput, TaskKind};
pub use fidelity::{FidelityAccumulator, FidelityKind, FidelityReport, SlotCounts};
pub use parse::{g_parse, ParseMode};
pub use report::{write_report, ReportError, ReportMetrics, Truth};
pub use slots::{
    ApproachLabel, GripperLabel, ObjectSlots, RobotSlots, SlotName, Slots, TargetLabel, XLabel,
    YLabel, ZLabel,
};
pub use steering::SteerSummary;
pub use verdict::{VerdictMetrics, VerdictSample};
