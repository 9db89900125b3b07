//! Fidelity: T2O (text to observation) and T2T (text to text), per slot and overall.
//!
//! - **T2O**: the candidate is `g_parse(d)`, the reference is `f_extract(o_t, o_{t+k})` of the
//!   true transition. Only the slots the description mentions are scored; a mentioned slot whose
//!   truth is undefined (`object.target` inside the no-progress dead band) counts as wrong
//!   (and is also counted in [`SlotCounts::unsupported`]).
//! - **T2T**: the candidate is `g_parse(d)`, the reference is `g_parse(d_T)` of the teacher's
//!   text. A slot is scored when both texts mention it; a slot only the candidate mentions is
//!   counted in `unsupported`, one only the teacher mentions in `missed` (neither is scored).
//!
//! Scores: `overall` = correct / scored over all slots (micro), `macro_slot` = mean of the per-slot
//! accuracies, `mean_example` = mean over examples (with at least one scored slot) of each
//! example's accuracy (the paper's "accuracy ratio of matching labels for every example").
use crate::slots::{SlotName, Slots};
use serde::{Deserialize, Serialize};

/// Which fidelity an accumulator measures.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FidelityKind {
    /// Parsed description vs the true transition.
    #[default]
    T2O,
    /// Parsed description vs the parsed teacher text.
    T2T,
}

/// Counts of one slot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotCounts {
    /// Scored claims.
    pub scored: u64,
    /// Scored claims that match the reference.
    pub correct: u64,
    /// Candidate claims with no reference label (T2O: also scored as wrong; T2T: not scored).
    pub unsupported: u64,
    /// Reference labels the candidate did not mention (never scored).
    pub missed: u64,
}

impl SlotCounts {
    /// correct / scored, `None` when nothing was scored.
    pub fn accuracy(&self) -> Option<f64> {
        (self.scored > 0).then(|| self.correct as f64 / self.scored as f64)
    }
}

/// One slot of a [`FidelityReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlotReport {
    /// Which slot.
    pub slot: SlotName,
    /// Its counts.
    #[serde(flatten)]
    pub counts: SlotCounts,
    /// correct / scored.
    pub accuracy: Option<f64>,
}

/// The summary of an accumulator (serializable for reports).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FidelityReport {
    /// T2O or T2T.
    pub kind: FidelityKind,
    /// Examples added.
    pub examples: u64,
    /// Examples with at least one scored slot.
    pub examples_scored: u64,
    /// Micro accuracy over all scored slots.
    pub overall: Option<f64>,
    /// Mean of the per-slot accuracies (slots with a scored claim).
    pub macro_slot: Option<f64>,
    /// Mean per-example accuracy.
    pub mean_example: Option<f64>,
    /// Per slot, in [`SlotName::ALL`] order.
    pub per_slot: Vec<SlotReport>,
}

/// Accumulates T2O or T2T over examples.
#[derive(Debug, Clone, PartialEq)]
pub struct FidelityAccumulator {
    kind: FidelityKind,
    per_slot: [SlotCounts; 9],
    examples: u64,
    examples_scored: u64,
    example_accuracy_sum: f64,
}

impl FidelityAccumulator {
    /// An empty accumulator of `kind`.
    pub fn new(kind: FidelityKind) -> Self {
        Self {
            kind,
            per_slot: [SlotCounts::default(); 9],
            examples: 0,
            examples_scored: 0,
            example_accuracy_sum: 0.0,
        }
    }

    /// An empty T2O accumulator.
    pub fn t2o() -> Self {
        Self::new(FidelityKind::T2O)
    }

    /// An empty T2T accumulator.
    pub fn t2t() -> Self {
        Self::new(FidelityKind::T2T)
    }

    /// Which fidelity this is.
    pub fn kind(&self) -> FidelityKind {
        self.kind
    }

    /// Add one example: `candidate` = parsed description, `reference` = `f_extract` (T2O) or
    /// the parsed teacher text (T2T). Returns this example's accuracy (`None`: nothing scored).
    pub fn add(&mut self, candidate: &Slots, reference: &Slots) -> Option<f64> {
        let (mut scored, mut correct) = (0u64, 0u64);
        for slot in SlotName::ALL {
            let c = &mut self.per_slot[slot.index()];
            match (candidate.get(slot), reference.get(slot), self.kind) {
                (Some(p), Some(t), _) => {
                    c.scored += 1;
                    scored += 1;
                    if p == t {
                        c.correct += 1;
                        correct += 1;
                    }
                }
                (Some(_), None, FidelityKind::T2O) => {
                    c.unsupported += 1;
                    c.scored += 1;
                    scored += 1;
                }
                (Some(_), None, FidelityKind::T2T) => c.unsupported += 1,
                (None, Some(_), _) => c.missed += 1,
                (None, None, _) => {}
            }
        }
        self.examples += 1;
        if scored == 0 {
            return None;
        }
        let acc = correct as f64 / scored as f64;
        self.examples_scored += 1;
        self.example_accuracy_sum += acc;
        Some(acc)
    }

    /// Add the counts of another accumulator of the same kind.
    ///
    /// # Panics
    /// When the kinds differ.
    pub fn merge(&mut self, other: &FidelityAccumulator) {
        assert_eq!(self.kind, other.kind, "cannot merge T2O with T2T");
        for (a, b) in self.per_slot.iter_mut().zip(other.per_slot.iter()) {
            a.scored += b.scored;
            a.correct += b.correct;
            a.unsupported += b.unsupported;
            a.missed += b.missed;
        }
        self.examples += other.examples;
        self.examples_scored += other.examples_scored;
        self.example_accuracy_sum += other.example_accuracy_sum;
    }

    /// The counts of one slot.
    pub fn slot(&self, slot: SlotName) -> SlotCounts {
        self.per_slot[slot.index()]
    }

    /// Accuracy of one slot.
    pub fn slot_accuracy(&self, slot: SlotName) -> Option<f64> {
        self.slot(slot).accuracy()
    }

    /// Examples added.
    pub fn examples(&self) -> u64 {
        self.examples
    }

    /// Micro accuracy over all scored slots.
    pub fn overall(&self) -> Option<f64> {
        let scored: u64 = self.per_slot.iter().map(|c| c.scored).sum();
        let correct: u64 = self.per_slot.iter().map(|c| c.correct).sum();
        (scored > 0).then(|| correct as f64 / scored as f64)
    }

    /// Mean of the per-slot accuracies over slots with a scored claim.
    pub fn macro_slot(&self) -> Option<f64> {
        let accs: Vec<f64> = self.per_slot.iter().filter_map(|c| c.accuracy()).collect();
        (!accs.is_empty()).then(|| accs.iter().sum::<f64>() / accs.len() as f64)
    }

    /// Mean per-example accuracy over examples with a scored slot.
    pub fn mean_example(&self) -> Option<f64> {
        (self.examples_scored > 0).then(|| self.example_accuracy_sum / self.examples_scored as f64)
    }

    /// A serializable summary.
    pub fn report(&self) -> FidelityReport {
        FidelityReport {
            kind: self.kind,
            examples: self.examples,
            examples_scored: self.examples_scored,
            overall: self.overall(),
            macro_slot: self.macro_slot(),
            mean_example: self.mean_example(),
            per_slot: SlotName::ALL
                .iter()
                .map(|&slot| SlotReport {
                    slot,
                    counts: self.slot(slot),
                    accuracy: self.slot_accuracy(slot),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::extract::{f_extract, ExtractInput, TaskKind};
    use crate::parse::{g_parse, ParseMode};
    use crate::slots::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    #[test]
    fn t2o_scores_only_mentioned_slots() {
        let mut acc = FidelityAccumulator::t2o();
        let before = ExtractInput {
            hand: [0.0, 0.0, 0.1],
            gripper: 0.8,
            object: [0.0, 0.3, 0.02],
            goal: [0.0, 0.8, 0.02],
            task_kind: TaskKind::ObjectToGoal,
        };
        let after = ExtractInput {
            hand: [-0.02, 0.05, 0.1],
            gripper: 0.6,
            ..before
        };
        let truth = f_extract(&before, &after);
        // left: right; forward: right; up: wrong (z static); closing: right
        let d = g_parse(
            "The gripper moves left, forward and up while closing.",
            ParseMode::Improved,
        );
        assert_eq!(acc.add(&d, &truth), Some(0.75));
        assert_eq!(acc.slot(SlotName::RobotZ).scored, 1);
        assert_eq!(acc.slot(SlotName::RobotZ).correct, 0);
        // not mentioned, but known: missed, not scored
        assert_eq!(acc.slot(SlotName::RobotApproach).scored, 0);
        assert_eq!(acc.slot(SlotName::RobotApproach).missed, 1);
        // target claim with no progress (object did not move): scored wrong, unsupported
        let d2 = g_parse("The ball gets closer to the goal.", ParseMode::Improved);
        assert_eq!(d2.object.target, Some(TargetLabel::Closer));
        assert_eq!(acc.add(&d2, &truth), Some(0.0));
        assert_eq!(acc.slot(SlotName::ObjectTarget).unsupported, 1);
        // a description with no claim adds an example but no score
        assert_eq!(acc.add(&Slots::empty(), &truth), None);
        assert_eq!(acc.examples(), 3);
        assert!(close(acc.overall(), 3.0 / 5.0));
        assert!(close(acc.mean_example(), (0.75 + 0.0) / 2.0));
        let r = acc.report();
        assert_eq!(r.examples_scored, 2);
        assert_eq!(r.per_slot.len(), 9);
        assert!(close(acc.slot_accuracy(SlotName::RobotX), 1.0));
        assert_eq!(acc.slot_accuracy(SlotName::ObjectX), None);
        // macro over slots x, y, z, gripper, target = (1 + 1 + 0 + 1 + 0) / 5
        assert!(close(acc.macro_slot(), 0.6));
    }

    #[test]
    fn t2t_scores_slots_both_mention() {
        let mut acc = FidelityAccumulator::t2t();
        let teacher = g_parse(
            "The gripper moves right and down while closing. The ball remains stationary.",
            ParseMode::Improved,
        );
        let pred = g_parse(
            "The gripper moves right and up, approaching the ball.",
            ParseMode::Improved,
        );
        // both: robot.x (match), robot.z (mismatch); pred only: approach; teacher only:
        // gripper, object x/y/z
        assert_eq!(acc.add(&pred, &teacher), Some(0.5));
        assert_eq!(acc.slot(SlotName::RobotApproach).unsupported, 1);
        assert_eq!(acc.slot(SlotName::RobotApproach).scored, 0);
        assert_eq!(acc.slot(SlotName::RobotGripper).missed, 1);
        assert_eq!(acc.slot(SlotName::ObjectY).missed, 1);
        // identical texts score 1
        assert_eq!(acc.add(&teacher, &teacher), Some(1.0));
        let mut other = FidelityAccumulator::t2t();
        other.add(&pred, &pred);
        acc.merge(&other);
        assert_eq!(acc.examples(), 3);
        // scored: 2 + 6 + 3 = 11, correct 1 + 6 + 3 = 10
        assert!(close(acc.overall(), 10.0 / 11.0));
        assert!(close(acc.mean_example(), (0.5 + 1.0 + 1.0) / 3.0));
        let json = serde_json::to_value(acc.report()).unwrap();
        assert_eq!(json["kind"], "t2t");
        assert_eq!(json["per_slot"][0]["slot"], "robot_x");
        assert_eq!(json["per_slot"][0]["scored"], 3);
    }

    #[test]
    #[should_panic(expected = "cannot merge")]
    fn merge_rejects_other_kind() {
        FidelityAccumulator::t2o().merge(&FidelityAccumulator::t2t());
    }
}
