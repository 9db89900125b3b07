//! The appendix prompts of the baselines (paper, "Baselines Prompts" and the Few-Shot Captioning
//! figure).
//!
//! All three share the Zero-Shot base prompt: the task facts (object, task, goal, target position),
//! the observation schema, what to describe and the style rules. Few-Shot appends three
//! demonstrations (`Example i:` with `- Obs 1` and `- Description`); Few-Shot Captioning adds the
//! *Oracular schema* block and an `- Oracular Info` line (the true `o_{t+k}`) to the demonstrations
//! and to the input. One adaptation: the appendix opens with "several consecutive observations"; our
//! input is the single observation `o_t`, so the opening sentence says so.
use serde::{Deserialize, Serialize};

use crate::render::{fmt_vec, ObservationText};
use crate::BaselineError;

/// A baseline method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Zero-Shot: `o_t` and the task.
    Zs,
    /// Few-Shot: `o_t`, the task and 3 demonstrations.
    Fs,
    /// Few-Shot Captioning: `o_t`, the true `o_{t+k}` and 3 demonstrations (an oracle).
    Cap,
}

impl Method {
    /// All methods, in the paper's order.
    pub const ALL: [Method; 3] = [Method::Zs, Method::Fs, Method::Cap];

    /// `zs`, `fs` or `cap` (the predictions table's `method`).
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Zs => "zs",
            Method::Fs => "fs",
            Method::Cap => "cap",
        }
    }

    /// Demonstrations in the prompt (0 or 3).
    pub fn demos(self) -> usize {
        match self {
            Method::Zs => 0,
            Method::Fs | Method::Cap => 3,
        }
    }

    /// Whether the prompt shows the future observation.
    pub fn sees_future(self) -> bool {
        self == Method::Cap
    }
}

impl std::str::FromStr for Method {
    type Err = BaselineError;
    fn from_str(s: &str) -> Result<Self, BaselineError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "zs" | "zero-shot" => Ok(Method::Zs),
            "fs" | "few-shot" => Ok(Method::Fs),
            "cap" | "captioning" => Ok(Method::Cap),
            other => Err(BaselineError::Config(format!(
                "unknown baseline method '{other}' (zs | fs | cap)"
            ))),
        }
    }
}

/// The task facts of the prompt's header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskText {
    /// `Object:` line, e.g. `drawer`.
    pub object: String,
    /// `Task:` line.
    pub task: String,
    /// `Task goal:` line.
    pub goal: String,
}

impl TaskText {
    /// The facts of a MetaWorld task (from the teacher's task table).
    pub fn for_task(task: &str) -> Result<Self, BaselineError> {
        let info = dillo_teacher::TaskInfo::for_task(task)
            .map_err(|e| BaselineError::Config(e.to_string()))?;
        Ok(TaskText {
            object: info.object.into(),
            task: info.task.into(),
            goal: info.goal.into(),
        })
    }
}

/// The input of one prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptInput {
    /// Task facts.
    pub task: TaskText,
    /// Target position (xyz).
    pub target: [f64; 3],
    /// `o_t`.
    pub obs_t: ObservationText,
    /// `o_{t+k}` (used by [`Method::Cap`] only).
    pub obs_tk: ObservationText,
}

/// One demonstration: observations and the teacher's description.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    /// `o_t`.
    pub obs_t: ObservationText,
    /// `o_{t+k}` (shown by [`Method::Cap`] only).
    pub obs_tk: ObservationText,
    /// The teacher's description `d_T`.
    pub description: String,
}

const OBSERVATION_SCHEMA: &str = "Observation schema
- Gripper: [x, y, z, openness]
    * x, y, z (meters in a fixed world frame)
    * openness, with values in [0, 1] where 0=closed, 1=fully open
- Object: [x, y, z]
    * x, y, z (same frame as gripper)
";

const ORACULAR_SCHEMA: &str = "Oracular schema (future hint)
- You will be given an Oracular block with auxiliary information about the immediate next observation (i.e., what happens right after the last observation).
- How to use it:
    * Treat the oracular information as privileged signal to resolve ambiguity and correct noise from the observation trend or action intent.
    * Never copy numbers or restate raw values; use only qualitative cues for a concise, natural-language description.
    * The oracle only refers to the *imminent* next step; do not speculate beyond it.
";

const INSTRUCTIONS: &str = "Describe what will happen next, the imminent behavior after the last given observation. Focus strictly on the robot object interaction.

What to cover (in order)
1) Proximity/intent: Is the gripper moving toward or away from the object?
2) Mode of interaction: preparing to interact, aligning, executing a grasp, positioning to push/slide/deflect, maintaining or breaking contact.
3) Object reaction: is the object starting to move (and in which direction)? If the robot is not in contact, note residual motion (e.g., momentum transfer).
4) Gripper openness change: closing to grasp intent; opening to release/avoid; steady to maintain/wait.

Direction words
- Left/Right: x decrease/increase
- Backward/Forward: y decrease/increase
- Down/Up: z decrease/increase
Never say \"along the X-axis/Y-axis/Z-axis\"; use the words above.

Style constraints
- First describe the robotic arm, then the object.
- Keep it 1-3 sentences, concise, action-focused.
- Avoid hedging (e.g., \"maybe\", \"might\") unless evidence is weak.
- If the arm moves away and the object is not moving (or moving away from the target), point out potential misbehavior.
- Do not include numbers, calculations, or restate the raw observations.
- Output only the description text.
";

fn observation_lines(method: Method, obs_t: &ObservationText, obs_tk: &ObservationText) -> String {
    let mut s = format!("- Obs 1 {}\n", obs_t.line());
    if method.sees_future() {
        s += &format!("- Oracular Info {}\n", obs_tk.line());
    }
    s
}

/// The prompt of `method` for `input`; `demos` must hold exactly [`Method::demos`] demonstrations.
pub fn build_prompt(
    method: Method,
    input: &PromptInput,
    demos: &[Demo],
) -> Result<String, BaselineError> {
    if demos.len() != method.demos() {
        return Err(BaselineError::Config(format!(
            "{} needs {} demonstrations, got {}",
            method.as_str(),
            method.demos(),
            demos.len()
        )));
    }
    let mut p = format!(
        "You are given the current observation from a robotic manipulation episode. The robot must interact with an object to achieve a task.
Object: {}
Task: {}
Task goal: {}
Target position (xyz): {}

{OBSERVATION_SCHEMA}",
        input.task.object,
        input.task.task,
        input.task.goal,
        fmt_vec(&input.target)
    );
    if method.sees_future() {
        p += "\n";
        p += ORACULAR_SCHEMA;
    }
    p += "\n";
    p += INSTRUCTIONS;
    for (i, d) in demos.iter().enumerate() {
        p += &format!(
            "\nExample {}:\n{}- Description: {}\n",
            i + 1,
            observation_lines(method, &d.obs_t, &d.obs_tk),
            d.description.trim()
        );
    }
    p += &format!(
        "\nNow produce the description for the following input:\n{}\nThe description is:",
        observation_lines(method, &input.obs_t, &input.obs_tk)
    );
    Ok(p)
}

/// Cleans a generated continuation: keeps the text before a blank line or an echoed prompt section
/// (`Example`, `Now produce`, `- Obs`), joins lines, trims spaces and enclosing quotes. `None` when
/// nothing is left.
pub fn clean_generation(text: &str) -> Option<String> {
    let mut kept = Vec::new();
    for line in text.trim_start().lines() {
        let l = line.trim();
        if l.is_empty() {
            if kept.is_empty() {
                continue;
            }
            break;
        }
        if l.starts_with("Example")
            || l.starts_with("Now produce")
            || l.starts_with("- Obs")
            || l.starts_with("- Oracular")
        {
            break;
        }
        kept.push(l.trim_start_matches("- Description:").trim());
    }
    let s = kept.join(" ");
    let s = s
        .trim()
        .trim_matches(|c| c == '"' || c == '\u{201c}' || c == '\u{201d}');
    let s = s.trim().to_string();
    (!s.is_empty()).then_some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(x: f64) -> ObservationText {
        ObservationText {
            hand: [x, 0.6, 0.2],
            gripper: 1.0,
            object: [0.0, 0.7, 0.09],
        }
    }

    fn input() -> PromptInput {
        PromptInput {
            task: TaskText::for_task("drawer-open-v3").unwrap(),
            target: [0.0, 0.539, 0.09],
            obs_t: obs(0.001),
            obs_tk: obs(-0.25),
        }
    }

    fn demos() -> Vec<Demo> {
        (0..3)
            .map(|i| Demo {
                obs_t: obs(0.1 * i as f64),
                obs_tk: obs(0.5 + i as f64),
                description: format!("Demo description {i}."),
            })
            .collect()
    }

    #[test]
    fn zero_shot_has_the_appendix_schema_and_no_future() {
        let p = build_prompt(Method::Zs, &input(), &[]).unwrap();
        for needle in [
            "Object: drawer\nTask: The task is to open the drawer\nTask goal: The drawer should be opened",
            "Target position (xyz): [0.000, 0.539, 0.090]",
            "Observation schema\n- Gripper: [x, y, z, openness]",
            "What to cover (in order)",
            "Direction words\n- Left/Right: x decrease/increase",
            "- Output only the description text.",
            "Now produce the description for the following input:\n- Obs 1 Gripper: [0.001, 0.600, 0.200, 1.000] Object: [0.000, 0.700, 0.090]\n",
        ] {
            assert!(p.contains(needle), "missing {needle:?} in\n{p}");
        }
        assert!(p.ends_with("The description is:"));
        assert!(!p.contains("Oracular"));
        assert!(!p.contains("Example"));
        assert!(!p.contains("-0.250"), "the future leaked into zero-shot");
    }

    #[test]
    fn few_shot_has_three_examples_without_the_future() {
        let p = build_prompt(Method::Fs, &input(), &demos()).unwrap();
        assert_eq!(p.matches("\nExample ").count(), 3);
        assert!(p.contains("Example 3:\n- Obs 1 Gripper: [0.200, 0.600, 0.200, 1.000]"));
        assert!(p.contains("- Description: Demo description 2.\n"));
        assert!(!p.contains("Oracular"));
        assert!(!p.contains("-0.250"));
        // examples come before the input
        assert!(p.find("Example 1:").unwrap() < p.find("Now produce").unwrap());
        assert!(build_prompt(Method::Fs, &input(), &demos()[..2]).is_err());
        assert!(build_prompt(Method::Zs, &input(), &demos()).is_err());
    }

    #[test]
    fn captioning_shows_the_true_future_with_its_schema() {
        let p = build_prompt(Method::Cap, &input(), &demos()).unwrap();
        assert!(p.contains("Oracular schema (future hint)"));
        assert_eq!(p.matches("- Oracular Info Gripper:").count(), 4);
        assert!(p.contains(
            "- Obs 1 Gripper: [0.001, 0.600, 0.200, 1.000] Object: [0.000, 0.700, 0.090]\n\
             - Oracular Info Gripper: [-0.250, 0.600, 0.200, 1.000] Object: [0.000, 0.700, 0.090]\n\nThe description is:"
        ));
        assert!(p.contains("Example 1:\n- Obs 1 Gripper: [0.000, 0.600, 0.200, 1.000] Object: [0.000, 0.700, 0.090]\n- Oracular Info Gripper: [0.500,"));
    }

    #[test]
    fn methods_parse_and_generations_are_cleaned() {
        assert_eq!("CAP".parse::<Method>().unwrap(), Method::Cap);
        assert!("vlm".parse::<Method>().is_err());
        assert_eq!(
            clean_generation(" The gripper moves left.\nThe drawer stays.\n\nExample 4:\n- Obs 1")
                .as_deref(),
            Some("The gripper moves left. The drawer stays.")
        );
        assert_eq!(
            clean_generation("- Description: Up.\nNow produce").as_deref(),
            Some("Up.")
        );
        assert_eq!(clean_generation("\n\n  "), None);
        assert_eq!(
            clean_generation("\"The arm rises.\"").as_deref(),
            Some("The arm rises.")
        );
    }
}
