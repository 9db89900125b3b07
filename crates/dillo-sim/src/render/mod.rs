//! Offscreen RGB rendering of a MetaWorld scene from its named cameras, on the same MuJoCo 3.17
//! library as the physics, through a headless EGL context (Mesa's software rasteriser on a CPU).
//!
//! ```no_run
//! use dillo_sim::render::{RenderConfig, Renderer};
//! use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
//! let mut env = MetaWorldEnv::new(Task::DrawerOpen)?;
//! env.reset(&Reset::variant(&TaskVariant::mt1(Task::DrawerOpen, 42, 0)?))?;
//! let mut r = Renderer::new(&mut env, RenderConfig::default())?;
//! r.render(&mut env, "corner")?.save_png(std::path::Path::new("frame.png"))?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! A [`Renderer`] belongs to the thread that made it (its OpenGL context is current there) and to the
//! environment it was made for. Where EGL or an OpenGL driver is missing, [`Renderer::new`] returns
//! [`RenderError::Unavailable`] saying what to install; nothing else in the crate needs rendering.
mod egl;
mod image;

use std::marker::PhantomData;

use mujoco_rs::mujoco_c::{
    mjModel, mjrContext, mjrRect, mjr_defaultContext, mjr_freeContext, mjr_makeContext,
    mjr_readPixels, mjr_render, mjr_setBuffer, mjtCamera, mjtCatBit, mjtFontScale, mjtFramebuffer,
    mjvCamera, mjvOption, mjvScene, mjv_defaultCamera, mjv_defaultOption, mjv_defaultScene,
    mjv_freeScene, mjv_makeScene, mjv_updateScene,
};

pub use image::Frame;

use crate::MetaWorldEnv;

/// Errors of rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No usable OpenGL on this machine; the message says what is missing and what to install.
    #[error("rendering unavailable: {0}")]
    Unavailable(String),
    /// The camera name is not in the scene.
    #[error("no camera '{name}' in the scene (cameras: {known})")]
    UnknownCamera { name: String, known: String },
    /// A bad size or an environment the renderer was not made for.
    #[error("{0}")]
    Invalid(String),
    /// Rendering or encoding failed.
    #[error("rendering failed: {0}")]
    Failed(String),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// Frame size. Defaults: 320 x 240 (the authors' VLM teacher gets small frames; a figure may ask for more).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RenderConfig {
    pub width: u32,
    pub height: u32,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            width: 320,
            height: 240,
        }
    }
}

/// An offscreen renderer for one environment's scene.
pub struct Renderer {
    // Field order = drop order: MuJoCo's GL objects go before the context they live in.
    context: Box<mjrContext>,
    scene: Box<mjvScene>,
    option: Box<mjvOption>,
    egl: std::mem::ManuallyDrop<egl::EglContext>,
    model: *const mjModel,
    width: u32,
    height: u32,
    /// The OpenGL context is current on the creating thread only.
    _not_send: PhantomData<*const ()>,
}

/// MuJoCo loads its OpenGL function pointers into process-wide globals when a context is made, so
/// two threads rendering at once crash; every MuJoCo GL call in the process is serialised here.
static GL_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn gl_lock() -> std::sync::MutexGuard<'static, ()> {
    GL_LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// Most geoms in a scene (MetaWorld scenes have a few hundred).
const MAX_GEOM: i32 = 2000;

fn zeroed<T>() -> Box<T> {
    let layout = std::alloc::Layout::new::<T>();
    // SAFETY: MuJoCo's plain-C structs are valid when zeroed (the default functions fill them after);
    // the allocation has T's layout (non-zero size for these structs) and is owned by the Box.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout) as *mut T;
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(p)
    }
}

impl Renderer {
    /// A renderer of `env`'s scene at `cfg`'s size (grows the model's offscreen buffer if needed).
    pub fn new(env: &mut MetaWorldEnv, cfg: RenderConfig) -> Result<Self, RenderError> {
        if cfg.width == 0 || cfg.height == 0 || cfg.width > 4096 || cfg.height > 4096 {
            return Err(RenderError::Invalid(format!(
                "frame size {}x{} must be within 1..=4096 on each side",
                cfg.width, cfg.height
            )));
        }
        let _gl = gl_lock();
        let egl = egl::EglContext::new()?;
        let (m, _) = env.physics_mut().raw();
        let mut scene = zeroed::<mjvScene>();
        let mut context = zeroed::<mjrContext>();
        let mut option = zeroed::<mjvOption>();
        // SAFETY: m is the live model of env; the structs are ours; the GL context is current.
        unsafe {
            let vis = &mut (*m).vis.global;
            vis.offwidth = vis.offwidth.max(cfg.width as i32);
            vis.offheight = vis.offheight.max(cfg.height as i32);
            mjv_defaultOption(&mut *option);
            mjv_defaultScene(&mut *scene);
            mjv_makeScene(m, &mut *scene, MAX_GEOM);
            mjr_defaultContext(&mut *context);
            mjr_makeContext(m, &mut *context, mjtFontScale::mjFONTSCALE_150 as i32);
            mjr_setBuffer(mjtFramebuffer::mjFB_OFFSCREEN as i32, &mut *context);
        }
        if context.currentBuffer != mjtFramebuffer::mjFB_OFFSCREEN as i32
            || context.offWidth < cfg.width as i32
        {
            return Err(RenderError::Unavailable(
                "MuJoCo could not create its offscreen framebuffer on this OpenGL driver".into(),
            ));
        }
        Ok(Renderer {
            context,
            scene,
            option,
            egl: std::mem::ManuallyDrop::new(egl),
            model: m,
            width: cfg.width,
            height: cfg.height,
            _not_send: PhantomData,
        })
    }

    /// The frame size.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Render the current state of `env` from camera `camera` (e.g. `corner`, `topview`, `gripperPOV`).
    pub fn render(&mut self, env: &mut MetaWorldEnv, camera: &str) -> Result<Frame, RenderError> {
        let cam_id =
            env.physics_mut()
                .camera_id(camera)
                .map_err(|_| RenderError::UnknownCamera {
                    name: camera.to_string(),
                    known: env.camera_names().join(", "),
                })?;
        let (m, d) = env.physics_mut().raw();
        if !std::ptr::eq(m, self.model) {
            return Err(RenderError::Invalid(
                "this renderer was made for another environment".into(),
            ));
        }
        let _gl = gl_lock();
        self.egl.make_current()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let mut cam = zeroed::<mjvCamera>();
        let viewport = mjrRect {
            left: 0,
            bottom: 0,
            width: w as i32,
            height: h as i32,
        };
        // SAFETY: model, data, scene and context are live and belong together; rgb holds w*h*3 bytes.
        unsafe {
            mjv_defaultCamera(&mut *cam);
            cam.type_ = mjtCamera::mjCAMERA_FIXED as i32;
            cam.fixedcamid = cam_id as i32;
            mjv_updateScene(
                m,
                d,
                &*self.option,
                std::ptr::null(),
                &mut *cam,
                mjtCatBit::mjCAT_ALL as i32,
                &mut *self.scene,
            );
            mjr_render(viewport, &mut *self.scene, &*self.context);
            mjr_readPixels(
                rgb.as_mut_ptr(),
                std::ptr::null_mut(),
                viewport,
                &*self.context,
            );
        }
        Ok(Frame::from_bottom_up(self.width, self.height, rgb))
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        let _gl = gl_lock();
        let _ = self.egl.make_current();
        // SAFETY: freeing what new() made, with its context current.
        unsafe {
            mjr_freeContext(&mut *self.context);
            mjv_freeScene(&mut *self.scene);
            std::mem::ManuallyDrop::drop(&mut self.egl);
        }
    }
}

/// Whether rendering works on this machine: Ok, or the reason it does not.
pub fn probe() -> Result<(), RenderError> {
    let _gl = gl_lock();
    egl::EglContext::new().map(|_| ())
}
