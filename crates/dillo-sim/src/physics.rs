//! A thin layer over `mujoco-rs`: load a scene, look names up once, read and write the arrays the
//! tasks use. Everything MuJoCo-specific and `unsafe` lives here.
use std::path::Path;

use mujoco_rs::mujoco_c::{mj_rnePostConstraint, mjtState};
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};

use crate::SimError;

pub(crate) type Vec3 = [f64; 3];

/// Physics state spec used by snapshots: everything that determines the future of the simulation.
const STATE_SPEC: u32 = mjtState::mjSTATE_INTEGRATION as u32;

/// A MuJoCo model and its data.
pub(crate) struct Physics {
    data: MjData<Box<MjModel>>,
}

// SAFETY: MjData<Box<MjModel>> exclusively owns both the model and the data; moving them to another
// thread is sound (mujoco-rs marks it Send when the model holder is Send, Box<MjModel> is).
unsafe impl Send for Physics {}

impl Physics {
    /// Compile a scene from an XML file (includes resolve relative to it).
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let model = MjModel::from_xml(path).map_err(|e| SimError::ModelLoad {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(Self {
            data: MjData::new(Box::new(model)),
        })
    }

    fn id(&self, kind: MjtObjBase, label: &'static str, name: &str) -> Result<usize, SimError> {
        self.data
            .model()
            .name_to_id(kind, name)
            .ok_or_else(|| SimError::MissingName {
                kind: label,
                name: name.to_string(),
            })
    }
    pub fn body_id(&self, name: &str) -> Result<usize, SimError> {
        self.id(MjtObjBase::mjOBJ_BODY, "body", name)
    }
    pub fn site_id(&self, name: &str) -> Result<usize, SimError> {
        self.id(MjtObjBase::mjOBJ_SITE, "site", name)
    }
    pub fn geom_id(&self, name: &str) -> Result<usize, SimError> {
        self.id(MjtObjBase::mjOBJ_GEOM, "geom", name)
    }
    pub fn camera_id(&self, name: &str) -> Result<usize, SimError> {
        self.id(MjtObjBase::mjOBJ_CAMERA, "camera", name)
    }
    /// Names of the model's cameras, in id order.
    pub fn camera_names(&self) -> Vec<String> {
        let n = self.data.model().ffi().ncam as usize;
        (0..n)
            .filter_map(|i| {
                self.data
                    .model()
                    .id_to_name(MjtObjBase::mjOBJ_CAMERA, i)
                    .map(str::to_string)
            })
            .collect()
    }
    /// Raw pointers for the renderer (valid while `self` lives and is not moved).
    pub fn raw(
        &mut self,
    ) -> (
        *mut mujoco_rs::mujoco_c::mjModel,
        *mut mujoco_rs::mujoco_c::mjData,
    ) {
        // SAFETY: the pointers are only used by the renderer while the physics lives, on one thread.
        unsafe {
            let m = self.data.model_mut().ffi_mut() as *mut _;
            (m, self.data.ffi_mut() as *mut _)
        }
    }
    pub fn actuator_count(&self) -> usize {
        self.data.model().ffi().nu as usize
    }
    pub fn nq(&self) -> usize {
        self.data.model().ffi().nq as usize
    }
    pub fn timestep(&self) -> f64 {
        self.data.model().opt().timestep
    }

    /// Set every weld equality's data to MetaWorld's mocap weld (`reset_mocap_welds`): the first 11
    /// values (MuJoCo 3.17 has 12 per constraint; the last is left as compiled).
    pub fn reset_mocap_welds(&mut self) {
        use mujoco_rs::mujoco_c::mjtEq;
        const WELD: [f64; 11] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0];
        let welds: Vec<usize> = (self.data.model().eq_type().iter())
            .enumerate()
            .filter(|(_, t)| **t == mjtEq::mjEQ_WELD)
            .map(|(i, _)| i)
            .collect();
        // SAFETY: eq_data rows are indexed within neq; the values are plain numbers.
        let eq_data = unsafe { self.data.model_mut().eq_data_mut() };
        for i in welds {
            eq_data[i][..11].copy_from_slice(&WELD);
        }
    }

    pub fn set_body_pos(&mut self, body: usize, pos: Vec3) {
        // SAFETY: changing a body's offset between steps is a supported model edit.
        unsafe { self.data.model_mut() }.body_pos_mut()[body] = pos;
    }
    pub fn set_site_pos(&mut self, site: usize, pos: Vec3) {
        // SAFETY: as above, for a site's local offset.
        unsafe { self.data.model_mut() }.site_pos_mut()[site] = pos;
    }
    pub fn reset_data(&mut self) {
        self.data.reset();
    }
    pub fn forward(&mut self) {
        self.data.forward();
    }

    /// Gymnasium's `do_simulation`: write the controls, take `n` MuJoCo steps, then
    /// `mj_rnePostConstraint` (as Gymnasium does; it only fills derived force arrays).
    pub fn simulate(&mut self, ctrl: &[f64], n: usize) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..n {
            self.data.step();
        }
        // SAFETY: model and data belong together and are valid.
        unsafe {
            let model = self.data.model().ffi() as *const _;
            mj_rnePostConstraint(model, self.data.ffi_mut());
        }
    }

    pub fn set_mocap(&mut self, pos: Vec3, quat: [f64; 4]) {
        self.data.mocap_pos_mut()[0] = pos;
        self.data.mocap_quat_mut()[0] = quat;
    }
    pub fn mocap_pos(&self) -> Vec3 {
        self.data.mocap_pos()[0]
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    /// MetaWorld's `set_state`: write qpos and qvel, then `mj_forward`.
    pub fn set_qpos_qvel(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub fn xpos(&self, body: usize) -> Vec3 {
        self.data.xpos()[body]
    }
    pub fn xquat(&self, body: usize) -> [f64; 4] {
        self.data.xquat()[body]
    }
    pub fn xmat(&self, body: usize) -> [f64; 9] {
        self.data.xmat()[body]
    }
    pub fn geom_xmat(&self, geom: usize) -> [f64; 9] {
        self.data.geom_xmat()[geom]
    }
    pub fn site_xpos(&self, site: usize) -> Vec3 {
        self.data.site_xpos()[site]
    }

    /// Sum of the normal constraint forces of the active contacts between geoms `a` and `b`.
    ///
    /// Like MetaWorld, reads `efc_force[contact.efc_address]` (a negative address indexes from the end,
    /// as NumPy does).
    pub fn contact_normal_force(&self, a: usize, b: usize) -> f64 {
        let d = self.data.ffi();
        let ncon = d.ncon.max(0) as usize;
        let nefc = d.nefc.max(0) as usize;
        if ncon == 0 || d.contact.is_null() || d.efc_force.is_null() {
            return 0.0;
        }
        // SAFETY: MuJoCo guarantees `contact` holds `ncon` entries and `efc_force` holds `nefc`.
        let (contacts, efc_force) = unsafe {
            (
                std::slice::from_raw_parts(d.contact, ncon),
                std::slice::from_raw_parts(d.efc_force, nefc),
            )
        };
        let (a, b) = (a as i32, b as i32);
        contacts
            .iter()
            .filter(|c| (c.geom1 == a || c.geom2 == a) && (c.geom1 == b || c.geom2 == b))
            .filter_map(|c| {
                let addr = if c.efc_address < 0 {
                    nefc as i64 + c.efc_address as i64
                } else {
                    c.efc_address as i64
                };
                efc_force.get(usize::try_from(addr).ok()?).copied()
            })
            .sum()
    }

    /// The full integration state (`mj_getState` with `mjSTATE_INTEGRATION`).
    pub fn state(&self) -> Vec<f64> {
        self.data.state(STATE_SPEC).into_vec()
    }
    /// Restore a state vector taken with [`Physics::state`], then `mj_forward` so derived quantities
    /// (positions, contacts) are current. Forward does not change the integration state.
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), SimError> {
        let want = self.data.model().state_size(STATE_SPEC);
        if state.len() != want {
            return Err(SimError::InvalidSnapshot(format!(
                "physics state has {} values, this scene needs {want}",
                state.len()
            )));
        }
        self.data
            .set_state(state, STATE_SPEC)
            .map_err(|e| SimError::InvalidSnapshot(e.to_string()))?;
        self.data.forward();
        Ok(())
    }
}
