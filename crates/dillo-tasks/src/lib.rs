//! # dillo-tasks
//!
//! The task registry: what the teacher, the student's prompt, the baselines and the service need
//! to know about a task (the object's name, the task and goal sentences of the paper's prompt, how
//! progress is measured, the success radius), in a crate without the simulator, so that anything
//! taking a task by name can check it without MuJoCo.
//!
//! MetaWorld tasks have hand-written facts. LIBERO tasks (`"<suite>/<task_name>"`, the bridge's
//! names) get theirs from the instruction itself: LIBERO's task names are its language instructions
//! in snake case, e.g. `libero_object/pick_up_the_ketchup_and_place_it_in_the_basket`.
use std::borrow::Cow;

/// How the task's progress shows in the privileged state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgressKind {
    /// Push an object over the table to a target position (soccer, sweep-into, LIBERO's push).
    ObjectToGoal,
    /// Pull a drawer handle to its open position.
    DrawerOpen,
    /// Grasp an object, carry it and set it in or on a target (LIBERO's pick-and-place tasks).
    PickAndPlace,
}

/// A name that is no registered task (the message says why).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no task description for '{0}'")]
pub struct UnknownTask(pub String);

/// The MetaWorld tasks of the paper, by their canonical names.
pub const METAWORLD: [&str; 3] = ["soccer-v3", "sweep-into-v3", "drawer-open-v3"];

/// The canonical name of a task given by its canonical name or, for MetaWorld, without its `-v3`
/// (`drawer-open`); an unregistered name is an error saying why.
pub fn canonical_name(name: &str) -> Result<String, UnknownTask> {
    if let Some(mw) = metaworld_name(name) {
        return Ok(mw.to_string());
    }
    let name = name.trim();
    TaskCard::for_task(name).map(|_| name.to_string())
}

/// The canonical name of a MetaWorld task given as `drawer-open-v3` or `drawer-open` (surrounding
/// spaces ignored); `None` for any other name. The one alias rule, shared with the simulator's
/// task parser.
pub fn metaworld_name(name: &str) -> Option<&'static str> {
    let name = name.trim();
    METAWORLD
        .iter()
        .find(|t| **t == name || t.trim_end_matches("-v3") == name)
        .copied()
}

/// Task facts used in descriptions and prompts.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskCard {
    /// Noun for the object: `drawer`, `ball`, `puck`, `alphabet soup`.
    pub object: Cow<'static, str>,
    /// The prompt's "Task:" line.
    pub task: Cow<'static, str>,
    /// The prompt's "Task goal:" line.
    pub goal: Cow<'static, str>,
    /// Where the object must go, in words.
    pub target_noun: Cow<'static, str>,
    /// The preposition of the object at its target: "in" (the goal, the basket) or "on" (the plate).
    pub placed: &'static str,
    /// How progress is measured.
    pub progress: ProgressKind,
    /// Object-to-target distance that counts as success (m).
    pub success_radius: f64,
}

impl TaskCard {
    /// Facts for a MetaWorld task name or a LIBERO `"<suite>/<task_name>"`.
    pub fn for_task(name: &str) -> Result<Self, UnknownTask> {
        let fixed = |object, task, goal, target_noun, progress, success_radius| TaskCard {
            object: Cow::Borrowed(object),
            task: Cow::Borrowed(task),
            goal: Cow::Borrowed(goal),
            target_noun: Cow::Borrowed(target_noun),
            placed: "in",
            progress,
            success_radius,
        };
        Ok(match name {
            "drawer-open-v3" => fixed(
                "drawer",
                "The task is to open the drawer",
                "The drawer should be opened in such a way that it reaches the target position",
                "open position",
                ProgressKind::DrawerOpen,
                0.03,
            ),
            "soccer-v3" => fixed(
                "ball",
                "The task is to push the ball into the goal",
                "The ball should end up inside the goal at the target position",
                "goal",
                ProgressKind::ObjectToGoal,
                0.07,
            ),
            "sweep-into-v3" => fixed(
                "puck",
                "The task is to sweep the puck into the hole",
                "The puck should be swept across the table into the hole at the target position",
                "hole",
                ProgressKind::ObjectToGoal,
                0.05,
            ),
            other => match other.split_once('/') {
                Some((suite, task)) if suite.starts_with("libero_") => {
                    libero(task).map_err(|why| UnknownTask(format!("{other} ({why})")))?
                }
                _ => return Err(UnknownTask(other.to_string())),
            },
        })
    }
}

/// Words that end an object's noun phrase: what follows says where the object is, not what it is.
const QUALIFIERS: [&str; 8] = ["between", "next", "from", "on", "in", "at", "of", "to"];

/// The noun phrase at the start of `words` after an optional article, up to a qualifier.
fn noun_phrase(words: &[&str]) -> String {
    let words = match words.first() {
        Some(&"the") | Some(&"a") => &words[1..],
        _ => words,
    };
    let end = words
        .iter()
        .position(|w| QUALIFIERS.contains(w))
        .unwrap_or(words.len());
    words[..end].join(" ")
}

/// Facts from a LIBERO task name (its instruction in snake case; the all-caps scene prefix of
/// LIBERO-90 and LIBERO-10 names is dropped). Compound instructions (two objects or two steps,
/// most of LIBERO-10) and knobs have no single progress measure and are refused with the reason.
fn libero(task: &str) -> Result<TaskCard, String> {
    let words: Vec<&str> = task
        .split('_')
        .skip_while(|w| w.chars().any(|c| c.is_ascii_uppercase()))
        .filter(|w| !w.is_empty())
        .collect();
    let instruction = words.join(" ");
    let pick_place = |object: String, placed: &'static str, target: String| TaskCard {
        goal: format!("The {object} should end up {placed} the {target}").into(),
        task: format!("The task is to {instruction}").into(),
        object: object.into(),
        target_noun: target.into(),
        placed,
        progress: ProgressKind::PickAndPlace,
        success_radius: 0.05,
    };
    let unknown = |why: &str| format!("no progress measure for '{instruction}': {why}");
    // "in the top drawer of the cabinet", "on the plate", "to the front of the stove": the preposition
    // and the whole phrase after it (without its article).
    let target_of = |rest: &[&str]| -> Result<(&'static str, String), String> {
        let placed = match rest.first() {
            Some(&"in") | Some(&"inside") => "in",
            Some(&"on") => "on",
            Some(&"to") => "at",
            _ => return Err(unknown("no 'in', 'on' or 'to' target")),
        };
        let words = &rest[1..];
        let words = words.strip_prefix(&["the"]).unwrap_or(words);
        Ok((placed, words.join(" ")))
    };
    // A second verb after "and" is a second step ("open the drawer and put the bowl inside"); the
    // "and place it" of a pick-up is its own placing step.
    const VERBS: [&str; 8] = [
        "put", "place", "open", "close", "turn", "push", "pick", "stack",
    ];
    let second_step = words.windows(3).any(|w| {
        w[0] == "and" && VERBS.contains(&w[1]) && !(words.first() == Some(&"pick") && w[2] == "it")
    });
    if second_step || words.contains(&"both") || words.is_empty() {
        return Err(format!(
            "'{instruction}' has two objects or two steps: the teacher describes one"
        ));
    }
    match words.as_slice() {
        ["pick", "up", rest @ ..] => {
            let and = rest
                .windows(3)
                .position(|w| w == ["and", "place", "it"] || w == ["and", "put", "it"])
                .ok_or_else(|| unknown("no 'and place it'"))?;
            let (placed, target) = target_of(&rest[and + 3..])?;
            Ok(pick_place(noun_phrase(&rest[..and]), placed, target))
        }
        ["put", rest @ ..] => {
            let at = rest
                .iter()
                .position(|w| ["in", "on", "inside", "to"].contains(w))
                .ok_or_else(|| unknown("no 'in', 'on' or 'to' target"))?;
            let (placed, target) = target_of(&rest[at..])?;
            Ok(pick_place(noun_phrase(&rest[..at]), placed, target))
        }
        ["push", rest @ ..] => {
            let to = rest
                .iter()
                .position(|w| *w == "to")
                .ok_or_else(|| unknown("no 'to' target"))?;
            let object = noun_phrase(&rest[..to]);
            let (_, target) = target_of(&rest[to..])?;
            Ok(TaskCard {
                goal: format!("The {object} should end up at the {target}").into(),
                task: format!("The task is to {instruction}").into(),
                object: object.into(),
                target_noun: target.into(),
                placed: "at",
                progress: ProgressKind::ObjectToGoal,
                success_radius: 0.05,
            })
        }
        ["open", rest @ ..] => {
            let object = noun_phrase(rest);
            Ok(TaskCard {
                goal: format!("The {object} should be pulled fully open").into(),
                task: format!("The task is to {instruction}").into(),
                object: object.into(),
                target_noun: Cow::Borrowed("open position"),
                placed: "in",
                progress: ProgressKind::DrawerOpen,
                success_radius: 0.03,
            })
        }
        _ => Err(unknown("pick-and-place, put, push and open are known")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(name: &str) -> TaskCard {
        TaskCard::for_task(name).unwrap_or_else(|e| panic!("{name}: {e}"))
    }

    #[test]
    fn names_resolve_to_their_canonical_form_or_say_why_not() {
        assert_eq!(canonical_name("drawer-open").unwrap(), "drawer-open-v3");
        assert_eq!(canonical_name(" soccer-v3 ").unwrap(), "soccer-v3");
        let libero = "libero_object/pick_up_the_ketchup_and_place_it_in_the_basket";
        assert_eq!(canonical_name(libero).unwrap(), libero);
        assert!(canonical_name("pick")
            .unwrap_err()
            .to_string()
            .contains("'pick'"));
        let compound = "libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket";
        assert!(canonical_name(compound).is_err());
    }

    #[test]
    fn metaworld_tasks_keep_their_hand_written_facts() {
        let t = info("soccer-v3");
        assert_eq!(
            (t.object.as_ref(), t.target_noun.as_ref()),
            ("ball", "goal")
        );
        assert_eq!(t.progress, ProgressKind::ObjectToGoal);
        assert_eq!(info("drawer-open-v3").progress, ProgressKind::DrawerOpen);
        assert!(TaskCard::for_task("reach-v3").is_err());
    }

    #[test]
    fn libero_object_and_spatial_instructions_give_object_and_target() {
        let t = info("libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket");
        assert_eq!(t.object, "alphabet soup");
        assert_eq!((t.placed, t.target_noun.as_ref()), ("in", "basket"));
        assert_eq!(t.progress, ProgressKind::PickAndPlace);
        assert_eq!(
            t.task,
            "The task is to pick up the alphabet soup and place it in the basket"
        );
        assert_eq!(t.goal, "The alphabet soup should end up in the basket");
        // The object's location is a qualifier, not part of its name, even with an inner "and".
        let t = info("libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate");
        assert_eq!(
            (t.object.as_ref(), t.placed, t.target_noun.as_ref()),
            ("black bowl", "on", "plate")
        );
        let t = info("libero_spatial/pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate");
        assert_eq!(t.object, "black bowl");
    }

    #[test]
    fn libero_goal_instructions_map_to_their_progress_kind() {
        let t = info("libero_goal/put_the_wine_bottle_on_top_of_the_cabinet");
        assert_eq!(
            (t.object.as_ref(), t.placed, t.target_noun.as_ref()),
            ("wine bottle", "on", "top of the cabinet")
        );
        let t = info("libero_goal/put_the_cream_cheese_in_the_bowl");
        assert_eq!(
            (t.object.as_ref(), t.placed, t.target_noun.as_ref()),
            ("cream cheese", "in", "bowl")
        );
        let t = info("libero_goal/open_the_middle_drawer_of_the_cabinet");
        assert_eq!(
            (t.object.as_ref(), t.progress),
            ("middle drawer", ProgressKind::DrawerOpen)
        );
        let t = info("libero_goal/push_the_plate_to_the_front_of_the_stove");
        assert_eq!(
            (t.object.as_ref(), t.target_noun.as_ref()),
            ("plate", "front of the stove")
        );
        assert_eq!(t.progress, ProgressKind::ObjectToGoal);
        // LIBERO-90's scene prefix is dropped.
        let t = info("libero_90/KITCHEN_SCENE3_put_the_frying_pan_on_the_stove");
        assert_eq!(
            (t.object.as_ref(), t.placed, t.target_noun.as_ref()),
            ("frying pan", "on", "stove")
        );
        assert_eq!(t.task, "The task is to put the frying pan on the stove");
    }

    #[test]
    fn compound_and_knob_instructions_are_refused_with_the_reason() {
        for name in [
            "libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
            "libero_goal/open_the_top_drawer_and_put_the_bowl_inside",
            "libero_90/KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer_of_the_cabinet_and_close_it",
            "libero_goal/turn_on_the_stove",
        ] {
            let e = TaskCard::for_task(name).unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
            assert!(e.contains("two") || e.contains("no progress measure"), "{e}");
        }
    }
}
