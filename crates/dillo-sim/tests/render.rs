//! Offscreen rendering of the three tasks. Where this machine has no EGL/OpenGL the tests fail, saying
//! what to install (`make setup` does it); `--skip render` deselects them on purpose.
use dillo_sim::render::{probe, RenderConfig, RenderError, Renderer};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};

fn require_renderer() {
    match probe() {
        Ok(()) => {}
        Err(RenderError::Unavailable(why)) => {
            assert!(
                why.contains("install"),
                "the reason must say what to install: {why}"
            );
            panic!("rendering unavailable here: {why} (or pass --skip render)");
        }
        Err(e) => panic!("{e}"),
    }
}

fn spread(rgb: &[u8]) -> f64 {
    let mean = rgb.iter().map(|&v| v as f64).sum::<f64>() / rgb.len() as f64;
    (rgb.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / rgb.len() as f64).sqrt()
}

#[test]
fn each_task_renders_a_deterministic_nontrivial_frame_from_its_cameras() {
    require_renderer();
    for task in Task::ALL {
        let mut env = MetaWorldEnv::new(task).unwrap();
        env.reset(&Reset::variant(&TaskVariant::mt1(task, 42, 0).unwrap()))
            .unwrap();
        let cfg = RenderConfig {
            width: 160,
            height: 120,
        };
        let mut r = Renderer::new(&mut env, cfg).unwrap();
        let a = r.render(&mut env, "corner").unwrap();
        assert_eq!((a.width, a.height, a.rgb.len()), (160, 120, 160 * 120 * 3));
        assert!(spread(&a.rgb) > 10.0, "{task}: a flat frame");
        assert_eq!(
            r.render(&mut env, "corner").unwrap(),
            a,
            "{task}: same state, same frame"
        );
        let top = r.render(&mut env, "topview").unwrap();
        assert_ne!(top, a, "{task}: another camera, another frame");
        // The arm moves: the frame changes.
        for _ in 0..20 {
            env.step(&[1.0, 0.0, 0.0, 0.0]).unwrap();
        }
        assert_ne!(
            r.render(&mut env, "corner").unwrap(),
            a,
            "{task}: the scene moved"
        );
        match r.render(&mut env, "nowhere") {
            Err(RenderError::UnknownCamera { known, .. }) => assert!(known.contains("corner")),
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn a_renderer_refuses_another_environment_and_a_bad_size() {
    require_renderer();
    let mut a = MetaWorldEnv::new(Task::DrawerOpen).unwrap();
    let mut b = MetaWorldEnv::new(Task::DrawerOpen).unwrap();
    let mut r = Renderer::new(&mut a, RenderConfig::default()).unwrap();
    assert!(matches!(
        r.render(&mut b, "corner"),
        Err(RenderError::Invalid(_))
    ));
    let e = Renderer::new(
        &mut a,
        RenderConfig {
            width: 0,
            height: 10,
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("frame size"), "{e}");
}
