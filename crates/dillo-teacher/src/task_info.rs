//! What a teacher needs to know about a task: the object's name, the task and goal sentences of the
//! paper's prompt, and how progress is measured.
use crate::TeacherError;

/// How the task's progress shows in the privileged state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgressKind {
    /// Bring an object to a target position (soccer, sweep-into).
    ObjectToGoal,
    /// Pull a drawer handle to its open position.
    DrawerOpen,
}

/// Task facts used in descriptions and prompts.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInfo {
    /// Noun for the object: `drawer`, `ball`, `puck`.
    pub object: &'static str,
    /// The prompt's "Task:" line.
    pub task: &'static str,
    /// The prompt's "Task goal:" line.
    pub goal: &'static str,
    /// Where the object must go, in words.
    pub target_noun: &'static str,
    /// How progress is measured.
    pub progress: ProgressKind,
    /// Object-to-target distance that counts as success (m).
    pub success_radius: f64,
}

impl TaskInfo {
    /// Facts for a MetaWorld task name.
    pub fn for_task(name: &str) -> Result<Self, TeacherError> {
        Ok(match name {
            "drawer-open-v3" => TaskInfo {
                object: "drawer",
                task: "The task is to open the drawer",
                goal:
                    "The drawer should be opened in such a way that it reaches the target position",
                target_noun: "open position",
                progress: ProgressKind::DrawerOpen,
                success_radius: 0.03,
            },
            "soccer-v3" => TaskInfo {
                object: "ball",
                task: "The task is to push the ball into the goal",
                goal: "The ball should end up inside the goal at the target position",
                target_noun: "goal",
                progress: ProgressKind::ObjectToGoal,
                success_radius: 0.07,
            },
            "sweep-into-v3" => TaskInfo {
                object: "puck",
                task: "The task is to sweep the puck into the hole",
                goal:
                    "The puck should be swept across the table into the hole at the target position",
                target_noun: "hole",
                progress: ProgressKind::ObjectToGoal,
                success_radius: 0.05,
            },
            other => return Err(TeacherError::UnknownTask(other.to_string())),
        })
    }
}
