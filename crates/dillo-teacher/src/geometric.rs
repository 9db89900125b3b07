//! The geometric privileged teacher: deterministic descriptions and verdicts from the privileged
//! states along the chunk.
//!
//! A description follows the paper's teacher prompt: first the arm (direction with the paper's words
//! — x: left/right, y: backward/forward, z: down/up — proximity/intent toward or away from the object,
//! gripper change), then the object (reaction, progress toward the target), then misbehaviour when the
//! arm drifts away while the object is not progressing. Phrasings are drawn from several equivalent
//! templates with a seeded generator (seed, episode, decision), so the student learns language rather
//! than one template, and the same data and seed always give the same text.
use dillo_data::{DecisionStep, Verdict};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::motion::{sign, ChunkMotion, MotionThresholds};
use crate::task_info::ProgressKind;
use crate::TaskInfo;
use crate::{Teacher, TeacherError, TeacherOutput};

/// How verdicts are decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerdictRule {
    /// The authors' code: every chunk of a successful episode is Positive, every other Negative.
    EpisodeOutcome,
    /// The paper's definition: Negative for stagnation, erratic motion or progress away from the task,
    /// judged from the privileged future; the episode outcome breaks ties.
    Progress,
}

impl std::str::FromStr for VerdictRule {
    type Err = TeacherError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "episode-outcome" => Ok(VerdictRule::EpisodeOutcome),
            "progress" => Ok(VerdictRule::Progress),
            other => Err(TeacherError::Config(format!(
                "unknown verdict rule '{other}' (episode-outcome | progress)"
            ))),
        }
    }
}

impl VerdictRule {
    /// Name used in teacher ids.
    pub fn name(self) -> &'static str {
        match self {
            VerdictRule::EpisodeOutcome => "episode-outcome",
            VerdictRule::Progress => "progress",
        }
    }
}

/// The geometric teacher. Defaults: `Progress` verdicts, seed 42, [`MotionThresholds::default`].
#[derive(Debug, Clone)]
pub struct GeometricTeacher {
    /// Verdict rule.
    pub rule: VerdictRule,
    /// Seed of the phrasing choices.
    pub seed: u64,
    /// Movement thresholds.
    pub thresholds: MotionThresholds,
}

impl Default for GeometricTeacher {
    fn default() -> Self {
        Self {
            rule: VerdictRule::Progress,
            seed: 42,
            thresholds: MotionThresholds::default(),
        }
    }
}

/// Join words as "a", "a and b", "a, b and c".
fn join_words(words: &[&str]) -> String {
    match words {
        [] => String::new(),
        [a] => a.to_string(),
        [init @ .., last] => format!("{} and {last}", init.join(", ")),
    }
}

fn direction_words(delta: [f64; 3], eps: f64) -> Vec<&'static str> {
    let mut out = Vec::new();
    match sign(delta[0], eps) {
        1 => out.push("right"),
        -1 => out.push("left"),
        _ => {}
    }
    match sign(delta[1], eps) {
        1 => out.push("forward"),
        -1 => out.push("backward"),
        _ => {}
    }
    match sign(delta[2], eps) {
        1 => out.push("up"),
        -1 => out.push("down"),
        _ => {}
    }
    out
}

fn pick<'a>(rng: &mut ChaCha8Rng, options: &[&'a str]) -> &'a str {
    options.choose(rng).copied().unwrap_or("")
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

impl GeometricTeacher {
    /// A teacher with the given rule and seed and default thresholds.
    pub fn new(rule: VerdictRule, seed: u64) -> Self {
        Self {
            rule,
            seed,
            ..Self::default()
        }
    }

    fn rng_for(&self, step: &DecisionStep) -> ChaCha8Rng {
        let key = self
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(step.episode_id.wrapping_mul(1_000_003))
            .wrapping_add(step.decision_index as u64);
        ChaCha8Rng::seed_from_u64(key)
    }

    /// The description of a chunk; the misbehaviour remark appears only with a Negative verdict, so the
    /// text never contradicts the label.
    pub fn describe(
        &self,
        step: &DecisionStep,
        info: &TaskInfo,
        m: &ChunkMotion,
        verdict: Verdict,
    ) -> String {
        let mut rng = self.rng_for(step);
        let t = self.thresholds;
        let obj = info.object.as_ref();
        let mut sentences = Vec::new();

        // 1) the arm: direction, gripper change, proximity/intent
        let subject = pick(
            &mut rng,
            &[
                "The gripper",
                "The arm",
                "The end-effector",
                "The robot arm",
            ],
        );
        let dirs = direction_words(m.hand_delta, t.axis);
        let mut arm = if dirs.is_empty() {
            format!(
                "{subject} {}",
                pick(
                    &mut rng,
                    &["holds its position", "stays in place", "barely moves"]
                )
            )
        } else {
            let dist = m.hand_distance();
            let adverb = if dist < 0.01 {
                pick(&mut rng, &["slightly ", "a little ", "marginally "])
            } else if dist > 0.06 {
                pick(&mut rng, &["quickly ", "swiftly ", ""])
            } else {
                ""
            };
            let verb = pick(&mut rng, &["moves", "shifts", "travels", "heads"]);
            format!("{subject} {verb} {adverb}{}", join_words(&dirs))
        };
        match sign(m.gripper_delta, t.gripper) {
            1 => {
                arm += pick(
                    &mut rng,
                    &[
                        " while opening",
                        ", opening its fingers",
                        " as its fingers open",
                    ],
                )
            }
            -1 => {
                arm += pick(
                    &mut rng,
                    &[
                        " while closing",
                        ", closing its fingers",
                        " as it closes its grip",
                    ],
                )
            }
            _ => {
                if rng.gen_bool(0.3) {
                    arm += pick(
                        &mut rng,
                        &[" with the gripper steady", ", its grip unchanged"],
                    );
                }
            }
        }
        let reach = sign(m.reach_start - m.reach_end, t.distance);
        match reach {
            1 => {
                arm += &format!(
                    "{} {obj}",
                    pick(
                        &mut rng,
                        &[
                            ", approaching the",
                            ", moving toward the",
                            ", getting closer to the"
                        ]
                    )
                )
            }
            -1 => {
                arm += &format!(
                    "{} {obj}",
                    pick(
                        &mut rng,
                        &[
                            ", moving away from the",
                            ", pulling away from the",
                            ", drifting away from the"
                        ]
                    )
                )
            }
            _ => {}
        }
        sentences.push(format!("{arm}."));

        // 2) interaction mode, when close to the object
        if m.touched {
            let verb = match info.progress {
                ProgressKind::DrawerOpen => "pulling on the handle",
                ProgressKind::PickAndPlace => pick(&mut rng, &["gripping it", "holding it"]),
                ProgressKind::ObjectToGoal => {
                    pick(&mut rng, &["pushing it", "in firm contact with it"])
                }
            };
            sentences.push(format!("It is touching the {obj}, {verb}."));
        } else if m.reach_xy_end < 0.02 && m.height_above_object > 0.03 {
            sentences.push(format!(
                "It is {} above the {obj}.",
                pick(&mut rng, &["aligning", "positioned", "hovering"])
            ));
        }

        // 3) the object: reaction and progress
        let moved = direction_words(m.object_delta, t.axis);
        let progress = sign(m.target_start - m.target_end, t.distance);
        let noun = capitalise(&format!("the {obj}"));
        if moved.is_empty() {
            sentences.push(format!(
                "{noun} {}.",
                pick(
                    &mut rng,
                    &["remains stationary", "stays in place", "does not move"]
                )
            ));
        } else {
            let verb = match info.progress {
                ProgressKind::DrawerOpen => "slides",
                ProgressKind::ObjectToGoal if obj == "ball" => "rolls",
                ProgressKind::ObjectToGoal => "slides",
                ProgressKind::PickAndPlace => "moves",
            };
            let mut s = format!("{noun} {verb} {}", join_words(&moved));
            match (info.progress, progress) {
                (ProgressKind::DrawerOpen, 1) => {
                    s += pick(&mut rng, &[", opening further", " as it opens"])
                }
                (ProgressKind::DrawerOpen, -1) => {
                    s += pick(&mut rng, &[", closing again", " as it closes"])
                }
                (ProgressKind::ObjectToGoal | ProgressKind::PickAndPlace, 1) => {
                    s += &format!(
                        "{} {}",
                        pick(&mut rng, &[", getting closer to the", ", toward the"]),
                        info.target_noun
                    )
                }
                (ProgressKind::ObjectToGoal | ProgressKind::PickAndPlace, -1) => {
                    s += &format!(
                        "{} {}",
                        pick(
                            &mut rng,
                            &[", farther from the", ", drifting away from the"]
                        ),
                        info.target_noun
                    )
                }
                _ => {}
            }
            sentences.push(format!("{s}."));
        }
        if m.success_end {
            sentences.push(match info.progress {
                ProgressKind::DrawerOpen => format!("The {obj} is now fully open."),
                ProgressKind::ObjectToGoal | ProgressKind::PickAndPlace => {
                    format!("The {obj} is {} the {}.", info.placed, info.target_noun)
                }
            });
        }

        // 4) misbehaviour
        if verdict == Verdict::Negative && reach == -1 && progress <= 0 && !m.success_end {
            sentences.push(
                pick(
                    &mut rng,
                    &[
                        "This looks like a misstep: the arm is leaving the task.",
                        "This drifts away from the task.",
                        "The motion does not help the task.",
                    ],
                )
                .to_string(),
            );
        }
        // Keep to 1-3 sentences: the arm, then the most informative of the rest, object last.
        if sentences.len() > 3 {
            let last = sentences.len() - 1;
            let keep = [0, sentences.len() - 2, last];
            sentences = keep.iter().map(|&i| sentences[i].clone()).collect();
            sentences.dedup();
        }
        sentences.join(" ")
    }

    /// The verdict of a chunk.
    pub fn judge(&self, step: &DecisionStep, m: &ChunkMotion) -> Verdict {
        let positive = match self.rule {
            VerdictRule::EpisodeOutcome => step.episode_success,
            VerdictRule::Progress => self.progress_positive(step, m),
        };
        if positive {
            Verdict::Positive
        } else {
            Verdict::Negative
        }
    }

    fn progress_positive(&self, step: &DecisionStep, m: &ChunkMotion) -> bool {
        let eps = self.thresholds.distance;
        if m.success_end {
            return true;
        }
        let target = sign(m.target_start - m.target_end, eps);
        if target == 1 {
            return true;
        }
        if target == -1 {
            return false;
        }
        // The object did not progress: judge the arm.
        let stagnant = m.hand_distance() < 2.0 * self.thresholds.axis;
        let erratic = m.hand_path > 0.02 && m.hand_path > 3.0 * m.hand_distance();
        if stagnant || erratic {
            return false;
        }
        let approaching = sign(m.reach_start - m.reach_end, eps) == 1
            || sign(m.reach_xy_start - m.reach_xy_end, eps) == 1;
        if approaching {
            return true;
        }
        // Close to the object and neither approaching nor pushing: the episode outcome decides.
        m.reach_end < 0.05 && step.episode_success
    }
}

impl Teacher for GeometricTeacher {
    fn id(&self) -> String {
        format!("geometric-{}-s{}", self.rule.name(), self.seed)
    }

    fn annotate(&self, step: &DecisionStep) -> Result<TeacherOutput, TeacherError> {
        let info = TaskInfo::for_task(&step.task)?;
        let m = ChunkMotion::of(step, info.success_radius);
        let verdict = self.judge(step, &m);
        Ok(TeacherOutput {
            description: self.describe(step, &info, &m, verdict),
            verdict,
            attempts: 1,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn join_words_reads_naturally() {
        assert_eq!(join_words(&["left"]), "left");
        assert_eq!(join_words(&["left", "up"]), "left and up");
        assert_eq!(
            join_words(&["left", "forward", "up"]),
            "left, forward and up"
        );
    }

    #[test]
    fn direction_words_use_the_papers_axes() {
        assert_eq!(
            direction_words([0.01, -0.01, 0.0], 0.002),
            vec!["right", "backward"]
        );
        assert_eq!(
            direction_words([-0.003, 0.003, -0.01], 0.002),
            vec!["left", "forward", "down"]
        );
        assert!(direction_words([0.001, -0.001, 0.0019], 0.002).is_empty());
    }
}
