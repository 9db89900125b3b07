//! The canonical slot space shared by [`crate::parse::g_parse`] (text) and
//! [`crate::extract::f_extract`] (privileged states).
//!
//! Labels serialize to the lowercase / snake_case names of the evaluation issue, and
//! [`Slots::to_json`] writes exactly
//! `{"robot":{"x":..,"y":..,"z":..,"gripper":..,"approach":..},"object":{"x":..,"y":..,"z":..,"target":..}}`
//! with `null` for a slot that is not claimed.
use serde::{Deserialize, Serialize};

/// Lateral axis in the robot's frame (x decrease = left, x increase = right).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum XLabel {
    /// x decreases.
    Left,
    /// x increases.
    Right,
    /// No lateral movement (also the parser's reading of "stationary").
    Static,
}

/// Depth axis in the robot's frame (y decrease = backward, y increase = forward).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YLabel {
    /// y increases.
    Forward,
    /// y decreases.
    Backward,
    /// No depth movement.
    Static,
}

/// Vertical axis (z decrease = down, z increase = up).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZLabel {
    /// z increases.
    Up,
    /// z decreases.
    Down,
    /// No vertical movement.
    Static,
}

/// Change of the gripper's openness.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperLabel {
    /// Openness increases (release).
    Opening,
    /// Openness decreases (grasp counts as closing).
    Closing,
    /// Openness steady.
    NoChange,
}

/// Change of the arm-to-object distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ApproachLabel {
    /// The end effector gets closer to the object.
    Approaching,
    /// The end effector moves away from the object.
    Receding,
    /// No arm-to-object distance change.
    NoChange,
}

/// Object-to-target progress, plus the drawer-specific labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetLabel {
    /// The object is at its target.
    OnTarget,
    /// The object gets closer to its target.
    Closer,
    /// The object gets farther from its target.
    Farther,
    /// (Drawer tasks) the drawer is opening.
    Opening,
    /// (Drawer tasks) the drawer is closing.
    Closing,
}

/// The robot (arm / gripper) scope.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct RobotSlots {
    /// Lateral movement of the end effector.
    pub x: Option<XLabel>,
    /// Depth movement of the end effector.
    pub y: Option<YLabel>,
    /// Vertical movement of the end effector.
    pub z: Option<ZLabel>,
    /// Gripper openness change.
    pub gripper: Option<GripperLabel>,
    /// Arm-to-object relation.
    pub approach: Option<ApproachLabel>,
}

/// The object scope.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObjectSlots {
    /// Lateral movement of the object.
    pub x: Option<XLabel>,
    /// Depth movement of the object.
    pub y: Option<YLabel>,
    /// Vertical movement of the object.
    pub z: Option<ZLabel>,
    /// Object-to-target progress (or drawer opening / closing).
    pub target: Option<TargetLabel>,
}

/// All slots of one description or one transition; `None` = not mentioned / not scored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Slots {
    /// Robot scope.
    pub robot: RobotSlots,
    /// Object scope.
    pub object: ObjectSlots,
}

/// The name of one of the nine slots, in the order of [`SlotName::ALL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlotName {
    /// `robot.x`
    RobotX,
    /// `robot.y`
    RobotY,
    /// `robot.z`
    RobotZ,
    /// `robot.gripper`
    RobotGripper,
    /// `robot.approach`
    RobotApproach,
    /// `object.x`
    ObjectX,
    /// `object.y`
    ObjectY,
    /// `object.z`
    ObjectZ,
    /// `object.target`
    ObjectTarget,
}

impl SlotName {
    /// All slots, robot first, in JSON order.
    pub const ALL: [SlotName; 9] = [
        SlotName::RobotX,
        SlotName::RobotY,
        SlotName::RobotZ,
        SlotName::RobotGripper,
        SlotName::RobotApproach,
        SlotName::ObjectX,
        SlotName::ObjectY,
        SlotName::ObjectZ,
        SlotName::ObjectTarget,
    ];

    /// Dotted name, e.g. `robot.gripper`.
    pub fn as_str(self) -> &'static str {
        match self {
            SlotName::RobotX => "robot.x",
            SlotName::RobotY => "robot.y",
            SlotName::RobotZ => "robot.z",
            SlotName::RobotGripper => "robot.gripper",
            SlotName::RobotApproach => "robot.approach",
            SlotName::ObjectX => "object.x",
            SlotName::ObjectY => "object.y",
            SlotName::ObjectZ => "object.z",
            SlotName::ObjectTarget => "object.target",
        }
    }

    /// Position in [`SlotName::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for SlotName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

fn x_str(l: XLabel) -> &'static str {
    match l {
        XLabel::Left => "left",
        XLabel::Right => "right",
        XLabel::Static => "static",
    }
}
fn y_str(l: YLabel) -> &'static str {
    match l {
        YLabel::Forward => "forward",
        YLabel::Backward => "backward",
        YLabel::Static => "static",
    }
}
fn z_str(l: ZLabel) -> &'static str {
    match l {
        ZLabel::Up => "up",
        ZLabel::Down => "down",
        ZLabel::Static => "static",
    }
}
fn gripper_str(l: GripperLabel) -> &'static str {
    match l {
        GripperLabel::Opening => "opening",
        GripperLabel::Closing => "closing",
        GripperLabel::NoChange => "no_change",
    }
}
fn approach_str(l: ApproachLabel) -> &'static str {
    match l {
        ApproachLabel::Approaching => "approaching",
        ApproachLabel::Receding => "receding",
        ApproachLabel::NoChange => "no_change",
    }
}
fn target_str(l: TargetLabel) -> &'static str {
    match l {
        TargetLabel::OnTarget => "on_target",
        TargetLabel::Closer => "closer",
        TargetLabel::Farther => "farther",
        TargetLabel::Opening => "opening",
        TargetLabel::Closing => "closing",
    }
}

impl Slots {
    /// No slot mentioned.
    pub fn empty() -> Self {
        Self::default()
    }

    /// The one-line JSON object of the CLI contract (`null` where unmentioned).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("slots always serialize")
    }

    /// Parse the JSON written by [`Slots::to_json`].
    pub fn from_json(s: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(s)
    }

    /// The label of one slot as its serialized name (`"left"`, `"no_change"`, ...), or `None`.
    pub fn get(&self, slot: SlotName) -> Option<&'static str> {
        match slot {
            SlotName::RobotX => self.robot.x.map(x_str),
            SlotName::RobotY => self.robot.y.map(y_str),
            SlotName::RobotZ => self.robot.z.map(z_str),
            SlotName::RobotGripper => self.robot.gripper.map(gripper_str),
            SlotName::RobotApproach => self.robot.approach.map(approach_str),
            SlotName::ObjectX => self.object.x.map(x_str),
            SlotName::ObjectY => self.object.y.map(y_str),
            SlotName::ObjectZ => self.object.z.map(z_str),
            SlotName::ObjectTarget => self.object.target.map(target_str),
        }
    }

    /// How many slots are mentioned (non-null).
    pub fn mentioned(&self) -> usize {
        SlotName::ALL
            .iter()
            .filter(|s| self.get(**s).is_some())
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_shape_and_names() {
        let mut s = Slots::empty();
        assert_eq!(
            s.to_json(),
            r#"{"robot":{"x":null,"y":null,"z":null,"gripper":null,"approach":null},"object":{"x":null,"y":null,"z":null,"target":null}}"#
        );
        s.robot.x = Some(XLabel::Left);
        s.robot.gripper = Some(GripperLabel::NoChange);
        s.robot.approach = Some(ApproachLabel::Receding);
        s.object.y = Some(YLabel::Static);
        s.object.target = Some(TargetLabel::OnTarget);
        let j = s.to_json();
        assert_eq!(
            j,
            r#"{"robot":{"x":"left","y":null,"z":null,"gripper":"no_change","approach":"receding"},"object":{"x":null,"y":"static","z":null,"target":"on_target"}}"#
        );
        assert_eq!(Slots::from_json(&j).unwrap(), s);
        assert_eq!(s.mentioned(), 5);
    }

    #[test]
    fn get_matches_serde_names() {
        // Every label's `get` string must equal its serde name.
        let s = Slots {
            robot: RobotSlots {
                x: Some(XLabel::Right),
                y: Some(YLabel::Backward),
                z: Some(ZLabel::Down),
                gripper: Some(GripperLabel::Closing),
                approach: Some(ApproachLabel::NoChange),
            },
            object: ObjectSlots {
                x: Some(XLabel::Static),
                y: Some(YLabel::Forward),
                z: Some(ZLabel::Up),
                target: Some(TargetLabel::Farther),
            },
        };
        let v: serde_json::Value = serde_json::from_str(&s.to_json()).unwrap();
        for slot in SlotName::ALL {
            let (scope, key) = slot.as_str().split_once('.').unwrap();
            assert_eq!(v[scope][key].as_str(), s.get(slot), "{slot}");
        }
        assert_eq!(s.mentioned(), 9);
    }
}
