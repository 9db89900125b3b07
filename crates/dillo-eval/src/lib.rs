//! Evaluation: f_extract, g_parse, fidelity, verdict metrics (see the evaluation issue).
//!
//! - [`slots`]: the canonical slot space ([`Slots`]) and its JSON form.
//! - [`parse`]: [`g_parse`], the description parser, in [`ParseMode::Reference`] (the paper's,
//!   traps included) and [`ParseMode::Improved`] (fixed).
//! - [`extract`]: [`f_extract`], the same slots from privileged states.
//! - [`fidelity`]: T2O / T2T accumulators, per slot and overall.
pub mod extract;
pub mod fidelity;
pub mod parse;
pub mod slots;

pub use extract::{f_extract, f_extract_with, ExtractConfig, ExtractInput, TaskKind};
pub use fidelity::{FidelityAccumulator, FidelityKind, FidelityReport, SlotCounts};
pub use parse::{g_parse, ParseMode};
pub use slots::{
    ApproachLabel, GripperLabel, ObjectSlots, RobotSlots, SlotName, Slots, TargetLabel, XLabel,
    YLabel, ZLabel,
};
