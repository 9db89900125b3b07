//! A headless OpenGL context through EGL, loaded at run time (`libEGL.so.1`): Mesa's software
//! rasteriser on a CPU-only machine, a GPU driver where there is one. Surfaceless: MuJoCo renders
//! into its own offscreen framebuffer, so no window or pbuffer is needed.
use std::ffi::c_void;
use std::os::raw::{c_char, c_int, c_uint};

use super::RenderError;

type Display = *mut c_void;
type Config = *mut c_void;
type Context = *mut c_void;
type Bool = c_uint;

const EGL_NONE: c_int = 0x3038;
const EGL_RED_SIZE: c_int = 0x3024;
const EGL_GREEN_SIZE: c_int = 0x3023;
const EGL_BLUE_SIZE: c_int = 0x3022;
const EGL_ALPHA_SIZE: c_int = 0x3021;
const EGL_DEPTH_SIZE: c_int = 0x3025;
const EGL_STENCIL_SIZE: c_int = 0x3026;
const EGL_RENDERABLE_TYPE: c_int = 0x3040;
const EGL_OPENGL_BIT: c_int = 0x0008;
const EGL_SURFACE_TYPE: c_int = 0x3033;
const EGL_PBUFFER_BIT: c_int = 0x0001;
const EGL_OPENGL_API: c_uint = 0x30A2;
const EGL_PLATFORM_SURFACELESS_MESA: c_uint = 0x31DD;

type GetProcAddress = unsafe extern "C" fn(*const c_char) -> *mut c_void;
type GetPlatformDisplay = unsafe extern "C" fn(c_uint, *mut c_void, *const isize) -> Display;
type GetDisplay = unsafe extern "C" fn(*mut c_void) -> Display;
type Initialize = unsafe extern "C" fn(Display, *mut c_int, *mut c_int) -> Bool;
type ChooseConfig =
    unsafe extern "C" fn(Display, *const c_int, *mut Config, c_int, *mut c_int) -> Bool;
type BindApi = unsafe extern "C" fn(c_uint) -> Bool;
type CreateContext = unsafe extern "C" fn(Display, Config, Context, *const c_int) -> Context;
type MakeCurrent = unsafe extern "C" fn(Display, *mut c_void, *mut c_void, Context) -> Bool;
type DestroyContext = unsafe extern "C" fn(Display, Context) -> Bool;
type GetError = unsafe extern "C" fn() -> c_int;

/// A current EGL context on this thread (released and destroyed on drop).
pub(crate) struct EglContext {
    _lib: libloading::Library,
    display: Display,
    context: Context,
    make_current: MakeCurrent,
    destroy: DestroyContext,
}

fn unavailable(why: impl Into<String>) -> RenderError {
    RenderError::Unavailable(format!(
        "{} (install Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri; `scripts/setup.sh` does when it can)",
        why.into()
    ))
}

impl EglContext {
    /// Load libEGL, open a surfaceless display and make an OpenGL context current on this thread.
    pub fn new() -> Result<Self, RenderError> {
        // SAFETY: loading libEGL runs its initialisers, which are sound to run at any time.
        let lib = unsafe { libloading::Library::new("libEGL.so.1") }
            .map_err(|e| unavailable(format!("cannot load libEGL.so.1: {e}")))?;
        macro_rules! sym {
            ($name:literal, $ty:ty) => {
                // SAFETY: the symbol has this C signature in every EGL 1.4+ library.
                *unsafe { lib.get::<$ty>($name) }.map_err(|e| {
                    unavailable(format!(
                        "libEGL has no {}: {e}",
                        String::from_utf8_lossy(&$name[..$name.len() - 1])
                    ))
                })?
            };
        }
        let get_proc: GetProcAddress = sym!(b"eglGetProcAddress\0", GetProcAddress);
        let get_display: GetDisplay = sym!(b"eglGetDisplay\0", GetDisplay);
        let initialize: Initialize = sym!(b"eglInitialize\0", Initialize);
        let choose: ChooseConfig = sym!(b"eglChooseConfig\0", ChooseConfig);
        let bind: BindApi = sym!(b"eglBindAPI\0", BindApi);
        let create: CreateContext = sym!(b"eglCreateContext\0", CreateContext);
        let make_current: MakeCurrent = sym!(b"eglMakeCurrent\0", MakeCurrent);
        let destroy: DestroyContext = sym!(b"eglDestroyContext\0", DestroyContext);
        let get_error: GetError = sym!(b"eglGetError\0", GetError);
        let err = || format!("EGL error 0x{:x}", unsafe { get_error() });
        // SAFETY: plain EGL calls with valid arguments; every result is checked.
        unsafe {
            let platform = get_proc(c"eglGetPlatformDisplayEXT".as_ptr());
            let mut display: Display = std::ptr::null_mut();
            if !platform.is_null() {
                let f: GetPlatformDisplay = std::mem::transmute(platform);
                display = f(
                    EGL_PLATFORM_SURFACELESS_MESA,
                    std::ptr::null_mut(),
                    std::ptr::null(),
                );
            }
            if display.is_null() {
                display = get_display(std::ptr::null_mut());
            }
            if display.is_null() {
                return Err(unavailable(format!("no EGL display ({})", err())));
            }
            let (mut major, mut minor) = (0, 0);
            if initialize(display, &mut major, &mut minor) == 0 {
                return Err(unavailable(format!("eglInitialize failed ({})", err())));
            }
            let attribs = [
                EGL_RED_SIZE,
                8,
                EGL_GREEN_SIZE,
                8,
                EGL_BLUE_SIZE,
                8,
                EGL_ALPHA_SIZE,
                8,
                EGL_DEPTH_SIZE,
                24,
                EGL_STENCIL_SIZE,
                8,
                EGL_RENDERABLE_TYPE,
                EGL_OPENGL_BIT,
                EGL_SURFACE_TYPE,
                EGL_PBUFFER_BIT,
                EGL_NONE,
            ];
            let mut config: Config = std::ptr::null_mut();
            let mut n = 0;
            if choose(display, attribs.as_ptr(), &mut config, 1, &mut n) == 0 || n < 1 {
                return Err(unavailable(format!(
                    "no EGL config with OpenGL and 8-bit RGBA ({})",
                    err()
                )));
            }
            if bind(EGL_OPENGL_API) == 0 {
                return Err(unavailable(format!(
                    "eglBindAPI(OpenGL) failed ({})",
                    err()
                )));
            }
            let context = create(display, config, std::ptr::null_mut(), [EGL_NONE].as_ptr());
            if context.is_null() {
                return Err(unavailable(format!("eglCreateContext failed ({})", err())));
            }
            if make_current(display, std::ptr::null_mut(), std::ptr::null_mut(), context) == 0 {
                destroy(display, context);
                return Err(unavailable(format!(
                    "eglMakeCurrent without a surface failed ({}; the driver lacks EGL_KHR_surfaceless_context)",
                    err()
                )));
            }
            Ok(EglContext {
                _lib: lib,
                display,
                context,
                make_current,
                destroy,
            })
        }
    }

    /// Make this context current on the calling thread again.
    pub fn make_current(&self) -> Result<(), RenderError> {
        // SAFETY: display and context are valid until drop.
        let ok = unsafe {
            (self.make_current)(
                self.display,
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                self.context,
            )
        };
        if ok == 0 {
            return Err(RenderError::Failed("eglMakeCurrent failed".into()));
        }
        Ok(())
    }
}

impl Drop for EglContext {
    fn drop(&mut self) {
        // SAFETY: releasing and destroying our own context.
        unsafe {
            (self.make_current)(
                self.display,
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                std::ptr::null_mut(),
            );
            (self.destroy)(self.display, self.context);
        }
    }
}
