//! Names in the MetaWorld scenes, looked up once per environment.
use super::Task;
use crate::physics::Physics;
use crate::SimError;

/// Ids of the bodies, sites and geoms the tasks read.
pub(super) struct SceneIds {
    pub hand: usize,
    pub right_claw: usize,
    pub left_claw: usize,
    pub right_pad: usize,
    pub left_pad: usize,
    pub right_end_effector: usize,
    pub left_end_effector: usize,
    pub goal_site: usize,
    pub left_pad_geom: usize,
    pub right_pad_geom: usize,
    /// The task object's geom `objGeom`, where the scene has one (the contact check uses it).
    pub object_geom: Option<usize>,
    /// The body whose position is the object's: `drawer_link`, `soccer_ball`, `obj`.
    pub object_body: usize,
    /// The body a variant moves: `drawer` (drawer-open) or `goal_whole` (soccer).
    pub task_body: Option<usize>,
}

impl SceneIds {
    pub fn find(p: &Physics, task: Task) -> Result<Self, SimError> {
        if p.actuator_count() != 2 {
            return Err(SimError::ModelLoad {
                path: task.scene().into(),
                message: format!("expected 2 gripper actuators, found {}", p.actuator_count()),
            });
        }
        let (object_body, task_body) = match task {
            Task::DrawerOpen => ("drawer_link", Some("drawer")),
            Task::Soccer => ("soccer_ball", Some("goal_whole")),
            Task::SweepInto => ("obj", None),
        };
        let expected_nq = match task {
            Task::DrawerOpen => 10,
            Task::Soccer | Task::SweepInto => 16,
        };
        if p.nq() != expected_nq {
            return Err(SimError::ModelLoad {
                path: task.scene().into(),
                message: format!("expected nq = {expected_nq}, found {}", p.nq()),
            });
        }
        Ok(Self {
            hand: p.body_id("hand")?,
            right_claw: p.body_id("rightclaw")?,
            left_claw: p.body_id("leftclaw")?,
            right_pad: p.body_id("rightpad")?,
            left_pad: p.body_id("leftpad")?,
            right_end_effector: p.site_id("rightEndEffector")?,
            left_end_effector: p.site_id("leftEndEffector")?,
            goal_site: p.site_id("goal")?,
            left_pad_geom: p.geom_id("leftpad_geom")?,
            right_pad_geom: p.geom_id("rightpad_geom")?,
            object_geom: p.geom_id("objGeom").ok(),
            object_body: p.body_id(object_body)?,
            task_body: task_body.map(|b| p.body_id(b)).transpose()?,
        })
    }
}
