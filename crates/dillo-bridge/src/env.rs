//! [`BridgeEnv`]: an environment process behind dillo-sim's [`Env`] trait.
use std::cell::RefCell;

use dillo_sim::{
    Contact, Env, EnvSpec, PrivilegedState, Reset, SimError, Snapshot, Step, StepInfo, TaskVariant,
};
use serde_json::Value;

use crate::error::{BridgeError, Result};
use crate::process::{BridgeCommand, BridgeProcess};
use crate::protocol::{self, Hello, Op, PROTOCOL_VERSION};

/// An RGB frame from [`BridgeEnv::render`].
#[derive(Debug, Clone, PartialEq)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes, row-major, top row first.
    pub rgb: Vec<u8>,
}

/// An environment in another process.
///
/// [`Env::reset`] starts an episode of the current task (see [`BridgeEnv::set_task`]) from the
/// stored initial state its [`Reset`] names; [`BridgeEnv::reset_task`] names both. The privileged
/// state of [`Env::privileged_state`] is read from the environment's JSON (missing core fields get
/// neutral values; the contact part is there only when the JSON reports one of its fields);
/// [`BridgeEnv::privileged_json`] returns all of it (every object's pose for LIBERO).
pub struct BridgeEnv {
    proc: RefCell<BridgeProcess>,
    hello: Hello,
    spec: EnvSpec,
    task: String,
    init_state: usize,
    steps: usize,
    in_episode: bool,
}

fn sim_err(env: &str, e: BridgeError) -> SimError {
    SimError::External {
        env: env.to_string(),
        message: e.to_string(),
    }
}

impl BridgeEnv {
    /// Start the process, exchange HELLO and select `task` (the first task if `None`).
    pub fn spawn(cmd: &BridgeCommand, task: Option<&str>) -> Result<Self> {
        let mut proc = BridgeProcess::spawn(cmd)?;
        let body = proc.call(Op::Hello, b"{}")?;
        let hello: Hello = serde_json::from_slice(&body).map_err(|e| BridgeError::Protocol {
            env: proc.name().to_string(),
            op: "hello",
            message: format!("not a HELLO answer: {e}"),
        })?;
        if hello.protocol != PROTOCOL_VERSION {
            return Err(BridgeError::Protocol {
                env: hello.name.clone(),
                op: "hello",
                message: format!(
                    "speaks protocol {}, this build speaks {PROTOCOL_VERSION}",
                    hello.protocol
                ),
            });
        }
        if hello.tasks.is_empty() || hello.obs_dim == 0 || hello.action_dim == 0 {
            return Err(BridgeError::Protocol {
                env: hello.name.clone(),
                op: "hello",
                message: "no tasks, or a zero observation/action length".into(),
            });
        }
        proc.set_name(&hello.name);
        let spec = EnvSpec {
            name: hello.name.clone(),
            obs_dim: hello.obs_dim,
            action_dim: hello.action_dim,
            max_episode_steps: hello.max_steps,
            control_dt: hello.control_dt.unwrap_or(0.0),
        };
        let mut env = Self {
            proc: RefCell::new(proc),
            task: hello.tasks[0].clone(),
            hello,
            spec,
            init_state: 0,
            steps: 0,
            in_episode: false,
        };
        if let Some(t) = task {
            env.set_task(t)?;
        }
        Ok(env)
    }

    /// What the environment said about itself.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// The task [`Env::reset`] starts.
    pub fn task(&self) -> &str {
        &self.task
    }

    /// Select the task of the next [`Env::reset`]; it must be one HELLO listed.
    pub fn set_task(&mut self, task: &str) -> Result<()> {
        if !self.hello.tasks.iter().any(|t| t == task) {
            let mut known = self.hello.tasks.clone();
            known.truncate(10);
            return Err(BridgeError::InvalidInput(format!(
                "environment `{}` has no task '{task}' (it has {} tasks: {}{})",
                self.hello.name,
                self.hello.tasks.len(),
                known.join(", "),
                if self.hello.tasks.len() > 10 {
                    ", ..."
                } else {
                    ""
                }
            )));
        }
        self.task = task.to_string();
        Ok(())
    }

    /// Start an episode of `task` from initial state `init_state`, with the adapter's own seed
    /// rule.
    pub fn reset_task(&mut self, task: &str, init_state: usize) -> Result<Vec<f64>> {
        self.reset_task_seeded(task, init_state, None)
    }

    /// [`BridgeEnv::reset_task`] with an explicit reset seed (sent only when given; an adapter
    /// whose `reset` takes no seed answers with an error naming it).
    pub fn reset_task_seeded(
        &mut self,
        task: &str,
        init_state: usize,
        seed: Option<u64>,
    ) -> Result<Vec<f64>> {
        self.set_task(task)?;
        let mut req = serde_json::json!({"task": task, "init_state": init_state});
        if let Some(seed) = seed {
            req["seed"] = seed.into();
        }
        let body = self
            .proc
            .get_mut()
            .call(Op::Reset, req.to_string().as_bytes())?;
        let obs = self.floats(&body, Op::Reset, self.hello.obs_dim)?;
        self.init_state = init_state;
        self.steps = 0;
        self.in_episode = true;
        Ok(obs)
    }

    fn floats(&self, bytes: &[u8], op: Op, expect: usize) -> Result<Vec<f64>> {
        let v = protocol::f64s(bytes).ok_or_else(|| self.malformed(op, "not an f64 array"))?;
        if expect > 0 && v.len() != expect {
            return Err(self.malformed(
                op,
                &format!("{} values where {expect} were announced", v.len()),
            ));
        }
        Ok(v)
    }

    fn malformed(&self, op: Op, message: &str) -> BridgeError {
        BridgeError::Protocol {
            env: self.hello.name.clone(),
            op: op.name(),
            message: message.to_string(),
        }
    }

    /// One step; checks the action's length and values before sending it.
    pub fn step_raw(&mut self, action: &[f64]) -> Result<(Vec<f64>, f64, u8)> {
        if action.len() != self.hello.action_dim {
            return Err(BridgeError::InvalidInput(format!(
                "action of {} values for `{}`, which takes {}",
                action.len(),
                self.hello.name,
                self.hello.action_dim
            )));
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(BridgeError::InvalidInput(format!(
                "action value {i} is {} (actions must be finite)",
                action[i]
            )));
        }
        if !self.in_episode {
            return Err(BridgeError::InvalidInput(
                "step before reset, or after the episode ended".into(),
            ));
        }
        let body = self
            .proc
            .get_mut()
            .call(Op::Step, &protocol::f64_bytes(action.iter().copied()))?;
        if body.len() < 9 {
            return Err(self.malformed(Op::Step, "answer shorter than reward + flags"));
        }
        let reward = f64::from_le_bytes(body[..8].try_into().expect("8 bytes"));
        let flags = body[8];
        let obs = self.floats(&body[9..], Op::Step, self.hello.obs_dim)?;
        self.steps += 1;
        if flags & 0b110 != 0 {
            self.in_episode = false;
        }
        Ok((obs, reward, flags))
    }

    /// All privileged state the environment reports, as JSON.
    pub fn privileged_json(&self) -> Result<Value> {
        let body = self.proc.borrow_mut().call(Op::Privileged, b"{}")?;
        serde_json::from_slice(&body).map_err(|e| self.malformed(Op::Privileged, &e.to_string()))
    }

    /// The environment's full state as numbers.
    pub fn snapshot_state(&self) -> Result<Vec<f64>> {
        if !self.hello.can_snapshot {
            return Err(BridgeError::InvalidInput(format!(
                "environment `{}` cannot snapshot",
                self.hello.name
            )));
        }
        let body = self.proc.borrow_mut().call(Op::Snapshot, b"{}")?;
        self.floats(&body, Op::Snapshot, 0)
    }

    /// Go back to a state from [`BridgeEnv::snapshot_state`].
    pub fn restore_state(&mut self, state: &[f64]) -> Result<()> {
        self.proc
            .get_mut()
            .call(Op::Restore, &protocol::f64_bytes(state.iter().copied()))?;
        Ok(())
    }

    /// An RGB frame from `camera` (one HELLO listed).
    pub fn render(&self, camera: &str, width: u32, height: u32) -> Result<RgbFrame> {
        if !self.hello.can_render {
            return Err(BridgeError::InvalidInput(format!(
                "environment `{}` cannot render",
                self.hello.name
            )));
        }
        if !self.hello.cameras.iter().any(|c| c == camera) {
            return Err(BridgeError::InvalidInput(format!(
                "environment `{}` has no camera '{camera}' (cameras: {})",
                self.hello.name,
                self.hello.cameras.join(", ")
            )));
        }
        if width == 0 || height == 0 || width > 4096 || height > 4096 {
            return Err(BridgeError::InvalidInput(format!(
                "frame size {width}x{height} is outside 1..=4096"
            )));
        }
        let req = serde_json::json!({"camera": camera, "width": width, "height": height});
        let body = self
            .proc
            .borrow_mut()
            .call(Op::Render, req.to_string().as_bytes())?;
        if body.len() < 8 {
            return Err(self.malformed(Op::Render, "answer shorter than its size header"));
        }
        let w = u32::from_le_bytes(body[..4].try_into().expect("4 bytes"));
        let h = u32::from_le_bytes(body[4..8].try_into().expect("4 bytes"));
        let rgb = body[8..].to_vec();
        if (w, h) != (width, height) || rgb.len() != (w * h * 3) as usize {
            return Err(self.malformed(
                Op::Render,
                &format!(
                    "{w}x{h} with {} bytes for a {width}x{height} request",
                    rgb.len()
                ),
            ));
        }
        Ok(RgbFrame {
            width: w,
            height: h,
            rgb,
        })
    }

    /// The environment's scripted expert's action for the current state (`has_expert` in HELLO).
    pub fn expert_action(&self) -> Result<Vec<f64>> {
        if !self.hello.has_expert {
            return Err(BridgeError::InvalidInput(format!(
                "environment `{}` has no scripted expert",
                self.hello.name
            )));
        }
        let body = self.proc.borrow_mut().call(Op::Expert, b"{}")?;
        self.floats(&body, Op::Expert, self.hello.action_dim)
    }

    /// Ask the environment to take `steps` zero-action steps in its own process and time them:
    /// the in-process baseline for the bridge's per-step overhead. Returns seconds per step.
    pub fn bench_in_process(&mut self, steps: usize) -> Result<f64> {
        let req = serde_json::json!({"steps": steps});
        let body = self
            .proc
            .get_mut()
            .call(Op::Bench, req.to_string().as_bytes())?;
        let v: Value =
            serde_json::from_slice(&body).map_err(|e| self.malformed(Op::Bench, &e.to_string()))?;
        let secs = v["seconds"]
            .as_f64()
            .ok_or_else(|| self.malformed(Op::Bench, "no 'seconds'"))?;
        Ok(secs / steps.max(1) as f64)
    }

    /// Stop the process (also done on drop).
    pub fn close(self) {
        self.proc.into_inner().close();
    }
}

fn vec3(v: &Value, key: &str) -> Option<[f64; 3]> {
    let a = v.get(key)?.as_array()?;
    Some([
        a.first()?.as_f64()?,
        a.get(1)?.as_f64()?,
        a.get(2)?.as_f64()?,
    ])
}

/// Map an environment's privileged JSON onto dillo-sim's [`PrivilegedState`]: `hand`, `tcp`,
/// `gripper_opening`, `object_pos`, `object_quat` (w, x, y, z), `goal`, `left_pad`, `right_pad`,
/// `touching`, `near_object`, `obj_to_target`, `success`, `step`; absent fields get neutral values
/// (the TCP defaults to the hand, the pads to the TCP, the quaternion to identity).
pub fn privileged_from_json(v: &Value, steps: usize) -> PrivilegedState {
    let hand = vec3(v, "hand").unwrap_or([0.0; 3]);
    let tcp = vec3(v, "tcp").unwrap_or(hand);
    let object_pos = vec3(v, "object_pos").unwrap_or([0.0; 3]);
    let goal = vec3(v, "goal").unwrap_or(object_pos);
    let quat = v
        .get("object_quat")
        .and_then(Value::as_array)
        .filter(|a| a.len() == 4)
        .and_then(|a| {
            Some([
                a[0].as_f64()?,
                a[1].as_f64()?,
                a[2].as_f64()?,
                a[3].as_f64()?,
            ])
        })
        .unwrap_or([1.0, 0.0, 0.0, 0.0]);
    let dist = ((object_pos[0] - goal[0]).powi(2)
        + (object_pos[1] - goal[1]).powi(2)
        + (object_pos[2] - goal[2]).powi(2))
    .sqrt();
    let flag = |k: &str| v.get(k).and_then(Value::as_bool).unwrap_or(false);
    let reports_contact = ["left_pad", "right_pad", "touching", "near_object"]
        .iter()
        .any(|k| v.get(*k).is_some());
    PrivilegedState {
        step: v
            .get("step")
            .and_then(Value::as_u64)
            .map_or(steps, |s| s as usize),
        hand,
        tcp,
        gripper_opening: v
            .get("gripper_opening")
            .and_then(Value::as_f64)
            .unwrap_or(0.0),
        object_pos,
        object_quat: quat,
        goal,
        obj_to_target: v
            .get("obj_to_target")
            .and_then(Value::as_f64)
            .unwrap_or(dist),
        success: flag("success"),
        contact: reports_contact.then(|| Contact {
            left_pad: vec3(v, "left_pad").unwrap_or(tcp),
            right_pad: vec3(v, "right_pad").unwrap_or(tcp),
            touching: flag("touching"),
            near_object: flag("near_object"),
        }),
    }
}

impl Env for BridgeEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Takes a stored initial state ([`Reset::init_state`], or a variant without a reset vector,
    /// by its index); the seed, when given, travels with RESET.
    fn reset(&mut self, reset: &Reset) -> std::result::Result<Vec<f64>, SimError> {
        let Some(init_state) = reset.init_state_index() else {
            return Err(SimError::InvalidVariant(format!(
                "environment `{}` starts from a stored initial state, not from a reset vector",
                self.hello.name
            )));
        };
        let task = self.task.clone();
        self.reset_task_seeded(&task, init_state, reset.seed)
            .map_err(|e| sim_err(&self.hello.name, e))
    }

    fn step(&mut self, action: &[f32]) -> std::result::Result<Step, SimError> {
        let a: Vec<f64> = action.iter().map(|&x| x as f64).collect();
        let (obs, reward, flags) = self
            .step_raw(&a)
            .map_err(|e| sim_err(&self.hello.name, e))?;
        Ok(Step {
            obs,
            reward,
            success: flags & 1 != 0,
            terminated: flags & 2 != 0,
            truncated: flags & 4 != 0,
            info: StepInfo::default(),
        })
    }

    fn privileged_state(&self) -> std::result::Result<PrivilegedState, SimError> {
        let v = self
            .privileged_json()
            .map_err(|e| sim_err(&self.hello.name, e))?;
        Ok(privileged_from_json(&v, self.steps))
    }

    fn snapshot(&self) -> std::result::Result<Snapshot, SimError> {
        let physics = self
            .snapshot_state()
            .map_err(|e| sim_err(&self.hello.name, e))?;
        Ok(Snapshot {
            env_name: format!("{}/{}", self.hello.name, self.task),
            variant: TaskVariant::from_params(self.init_state, Vec::new()),
            physics,
            task_state: Vec::new(),
            step: self.steps,
        })
    }

    fn restore(&mut self, snapshot: &Snapshot) -> std::result::Result<(), SimError> {
        let mine = format!("{}/{}", self.hello.name, self.task);
        if snapshot.env_name != mine {
            return Err(SimError::InvalidSnapshot(format!(
                "taken on {}, this environment is {mine}",
                snapshot.env_name
            )));
        }
        self.restore_state(&snapshot.physics)
            .map_err(|e| sim_err(&self.hello.name, e))?;
        self.init_state = snapshot.variant.index;
        self.steps = snapshot.step;
        self.in_episode = true;
        Ok(())
    }
}
