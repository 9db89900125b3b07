//! Table-driven tests of `g_parse` in both modes: hand-written sentences covering every slot,
//! every alias and every known trap of the reference parser.
//!
//! Each row: text, expected slots in reference mode, expected slots in improved mode
//! (`SAME` = as reference). A spec lists only the mentioned slots, as `key=label` with keys
//! rx ry rz g a (robot x, y, z, gripper, approach) and ox oy oz t (object x, y, z, target);
//! every slot not listed must be null.
use dillo_eval::{g_parse, ParseMode, SlotName, Slots};

const SAME: &str = "<same>";

const ROWS: &[(&str, &str, &str)] = &[
    // --- the paper's teacher example, aliases, every slot -----------------------------------
    (
        "The gripper moves slightly right, forward, and up while closing, suggesting it's \
         attempting to align with and grasp the object. The object remains stationary.",
        "rx=right ry=forward rz=up g=closing ox=static oy=static oz=static",
        SAME,
    ),
    (
        "The gripper moves left and down toward the ball.",
        "rx=left rz=down a=approaching",
        SAME,
    ),
    (
        "The arm moves to the right and backward, away from the cube.",
        "rx=right ry=backward a=receding",
        SAME,
    ),
    (
        "The end-effector rises while the gripper opens.",
        "rz=up g=opening",
        SAME,
    ),
    (
        "The end effector lowers toward the puck and grasps it.",
        "rz=down a=approaching",
        // grasp words in an object clause belong to the gripper
        "rz=down a=approaching g=closing",
    ),
    (
        "The claw releases the block, which drops down.",
        "g=opening oz=down",
        SAME,
    ),
    (
        "The fingers close around the soccer ball.",
        "g=closing",
        SAME,
    ),
    ("The robot lifts the ball upward.", "rz=up oz=up", SAME),
    ("The hand retreats from the ball.", "a=receding", SAME),
    (
        "Moving slightly left and downward while opening.",
        "rx=left rz=down g=opening",
        SAME,
    ),
    ("<success> The gripper moves left.</s>", "rx=left", SAME),
    ("The end-effector moves -x and +z.", "rx=left rz=up", SAME),
    (
        "The gripper maintains its distance from the ball.",
        "a=no_change",
        SAME,
    ),
    (
        "The arm shows no vertical movement and moves right.",
        "rz=static rx=right",
        SAME,
    ),
    (
        "The gripper stays open as it moves forward.",
        "g=no_change ry=forward",
        SAME,
    ),
    (
        "The gripper maintains its grip on the ball while lifting it.",
        "g=no_change oz=up",
        SAME,
    ),
    (
        "The arm moves up and down, staying open.",
        "g=no_change",
        SAME,
    ),
    (
        "The gripper lifts; the object stays in place.",
        "rz=up ox=static oy=static oz=static",
        SAME,
    ),
    // --- object slots ---------------------------------------------------------------------------
    ("The drawer slides open.", "t=opening", SAME),
    ("The drawer is pushed closed.", "t=closing", SAME),
    (
        "The ball rolls to the left, farther from the goal.",
        "ox=left t=farther",
        SAME,
    ),
    (
        "The puck slides forward toward the goal.",
        "oy=forward t=closer",
        SAME,
    ),
    ("The ball reaches the goal.", "t=on_target", SAME),
    (
        "The puck moves closer to the target and reaches the target.",
        "t=on_target",
        SAME,
    ),
    (
        "The cube is lifted up and moves to the right.",
        "oz=up ox=right",
        SAME,
    ),
    (
        "The block stays still.",
        "ox=static oy=static oz=static",
        SAME,
    ),
    (
        "The puck is knocked away from the target.",
        "t=farther",
        SAME,
    ),
    // --- contradictions -------------------------------------------------------------------------
    (
        "The gripper moves left and then right while descending.",
        "rz=down",
        SAME,
    ),
    (
        "The gripper moves forward and down. Then the gripper moves backward.",
        "rz=down",
        SAME,
    ),
    // --- trap: "pick up" ------------------------------------------------------------------------
    (
        "The gripper moves forward to pick up the cube.",
        "ry=forward rz=up",
        "ry=forward",
    ),
    (
        "The gripper picks up the ball and lifts it.",
        "rz=up oz=up",
        "oz=up",
    ),
    ("The gripper lines up with the cube.", "rz=up", ""),
    ("The arm slows down near the ball.", "rz=down", ""),
    // --- trap: "open the drawer" ----------------------------------------------------------------
    (
        "The gripper pulls to open the drawer.",
        "g=opening",
        "t=opening",
    ),
    (
        "The arm moves back to open the drawer further.",
        "ry=backward g=opening",
        "ry=backward t=opening",
    ),
    (
        "The drawer slides backward. It keeps opening.",
        "oy=backward g=opening",
        "oy=backward t=opening",
    ),
    // --- trap: bare "back" ----------------------------------------------------------------------
    (
        "The gripper returns back to its original position.",
        "ry=backward",
        "",
    ),
    (
        "The arm moves back and forth near the handle.",
        "ry=backward",
        "",
    ),
    (
        "The gripper pulls back, moving away from the drawer handle.",
        "ry=backward a=receding",
        SAME,
    ),
    ("The gripper backs up slightly.", "rz=up", "ry=backward"),
    // --- "toward", "right", gripper idioms ------------------------------------------------------
    (
        "The arm moves toward the front of the table.",
        "ry=forward a=approaching",
        "ry=forward",
    ),
    (
        "The gripper moves left toward the goal.",
        "rx=left a=approaching",
        "rx=left",
    ),
    (
        "The ball rolls toward the gripper.",
        "t=closer",
        "a=approaching",
    ),
    (
        "The gripper descends right above the ball.",
        "rz=down rx=right",
        "rz=down",
    ),
    (
        "The gripper closes in on the puck.",
        "g=closing",
        "a=approaching",
    ),
    (
        "The gripper closes the gap to the soccer ball.",
        "g=closing",
        "a=approaching",
    ),
    (
        "The gripper opens, preparing to grasp the ball.",
        "",
        "g=opening",
    ),
    ("The gripper starts to grasp the cube.", "g=closing", SAME),
    (
        "The gripper approaches the drawer handle, aligning to grasp it.",
        "a=approaching",
        SAME,
    ),
    // --- negation -------------------------------------------------------------------------------
    (
        "The gripper does not move left; it moves forward.",
        "rx=left ry=forward ox=static oy=static oz=static",
        "ry=forward",
    ),
    (
        "The gripper opens without lifting.",
        "g=opening rz=up",
        "g=opening",
    ),
    // --- stationarity scope ---------------------------------------------------------------------
    (
        "The gripper remains stationary while closing.",
        "g=closing ox=static oy=static oz=static",
        "g=closing rx=static ry=static rz=static",
    ),
    (
        "The gripper remains motionless, but the ball rolls forward.",
        "ox=static oy=static oz=static",
        "rx=static ry=static rz=static oy=forward",
    ),
    (
        "The block is not moving and the gripper opens.",
        "ox=static oy=static oz=static t=opening",
        "ox=static oy=static oz=static g=opening",
    ),
    // --- clause order, pronouns, hyphens, decimals ----------------------------------------------
    (
        "The ball rolls left as the gripper pushes it forward.",
        "ox=left oy=forward",
        "ox=left ry=forward",
    ),
    (
        "The ball is pushed by the gripper. It rolls left.",
        "rx=left",
        "ox=left",
    ),
    (
        "The gripper nears the handle. It then closes.",
        "g=closing",
        SAME,
    ),
    (
        "On the left-hand side, the ball rolls forward.",
        "rx=left oy=forward",
        "ox=left oy=forward",
    ),
    (
        "The gripper moves 0.5 cm left and the drawer opens.",
        "ox=left t=opening",
        "rx=left t=opening",
    ),
];

fn key(slot: SlotName) -> &'static str {
    match slot {
        SlotName::RobotX => "rx",
        SlotName::RobotY => "ry",
        SlotName::RobotZ => "rz",
        SlotName::RobotGripper => "g",
        SlotName::RobotApproach => "a",
        SlotName::ObjectX => "ox",
        SlotName::ObjectY => "oy",
        SlotName::ObjectZ => "oz",
        SlotName::ObjectTarget => "t",
    }
}

/// Compare all nine slots with a spec; returns the differences.
fn diff(got: &Slots, spec: &str) -> Vec<String> {
    let pairs: Vec<(&str, &str)> = spec
        .split_whitespace()
        .map(|kv| kv.split_once('=').expect("key=label"))
        .collect();
    for (k, _) in &pairs {
        assert!(
            SlotName::ALL.iter().any(|s| key(*s) == *k),
            "bad key {k} in spec {spec:?}"
        );
    }
    SlotName::ALL
        .iter()
        .filter_map(|&slot| {
            let want = pairs.iter().find(|(k, _)| *k == key(slot)).map(|p| p.1);
            let have = got.get(slot);
            (want != have).then(|| format!("{}: want {want:?}, got {have:?}", slot))
        })
        .collect()
}

#[test]
fn table_both_modes() {
    assert!(ROWS.len() >= 40, "the issue asks for at least 40 sentences");
    let mut failures = Vec::new();
    for (text, reference, improved) in ROWS {
        let improved = if *improved == SAME {
            reference
        } else {
            improved
        };
        for (mode, spec) in [
            (ParseMode::Reference, *reference),
            (ParseMode::Improved, *improved),
        ] {
            let got = g_parse(text, mode);
            let d = diff(&got, spec);
            if !d.is_empty() {
                failures.push(format!(
                    "[{mode}] {text:?}\n    {}\n    json: {}",
                    d.join("; "),
                    got.to_json()
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn every_slot_label_and_trap_is_exercised() {
    // Guards the table itself: each label of each slot appears in some expected spec, and the
    // three named traps differ between the modes.
    let all: String = ROWS
        .iter()
        .flat_map(|(_, r, i)| [*r, *i])
        .collect::<Vec<_>>()
        .join(" ");
    for (k, labels) in [
        ("rx", &["left", "right", "static"][..]),
        ("ry", &["forward", "backward", "static"]),
        ("rz", &["up", "down", "static"]),
        ("g", &["opening", "closing", "no_change"]),
        ("a", &["approaching", "receding", "no_change"]),
        ("ox", &["left", "right", "static"]),
        ("oy", &["forward", "backward", "static"]),
        ("oz", &["up", "down", "static"]),
        (
            "t",
            &["on_target", "closer", "farther", "opening", "closing"],
        ),
    ] {
        for l in labels {
            assert!(all.contains(&format!("{k}={l}")), "{k}={l} not covered");
        }
    }
    for trap in [
        "pick up the cube",
        "open the drawer",
        "back to its original",
    ] {
        let (text, _, _) = ROWS.iter().find(|r| r.0.contains(trap)).unwrap();
        assert_ne!(
            g_parse(text, ParseMode::Reference),
            g_parse(text, ParseMode::Improved),
            "{trap}"
        );
    }
    for alias in [
        "gripper",
        "arm ",
        "end-effector",
        "end effector",
        "robot",
        "hand ",
        "claw",
        "fingers",
        "drawer",
        "handle",
        " ball",
        "soccer ball",
        "puck",
        "cube",
        "block",
        "object",
    ] {
        assert!(
            ROWS.iter().any(|r| r.0.to_lowercase().contains(alias)),
            "alias {alias:?} not covered"
        );
    }
}

#[test]
fn unmentioned_is_null_and_json_is_one_line() {
    let s = g_parse("Nothing to see here.", ParseMode::Reference);
    assert_eq!(s, Slots::empty());
    let j = g_parse("The gripper moves left.", ParseMode::Improved).to_json();
    assert!(!j.contains('\n'));
    assert!(j.starts_with(r#"{"robot":{"x":"left","y":null"#), "{j}");
}

#[test]
fn mode_from_str() {
    assert_eq!(
        "reference".parse::<ParseMode>().unwrap(),
        ParseMode::Reference
    );
    assert_eq!(
        "Improved".parse::<ParseMode>().unwrap(),
        ParseMode::Improved
    );
    assert!("fancy".parse::<ParseMode>().is_err());
}
