//! `dillo viz`'s figures on the shipped drawer-open policy: a collected episode with its frames,
//! and a steered episode replayed from its decision records.
use dillo_pipeline::figures::{
    episode_figure, evenly_spread, steer_figure, EpisodeFigure, SteerFigure,
};
use dillo_pipeline::steer_eval::run_steer_eval;
use dillo_sim::Task;
use dillo_steer::eval::EvalObserver;
use dillo_steer::records::{DecisionRecord, RecordWriter};
use dillo_steer::SteerError;

mod common;

fn require_renderer() {
    if let Err(e) = dillo_sim::render::probe() {
        panic!(
            "offscreen rendering is unavailable ({e}): run `make setup`, or pass --skip figures"
        );
    }
}

struct Records(RecordWriter);

impl EvalObserver for Records {
    fn decision(&mut self, r: &DecisionRecord) -> Result<(), SteerError> {
        self.0.write(r)
    }
}

#[test]
fn evenly_spread_keeps_the_first_and_the_last() {
    assert_eq!(evenly_spread(10, 1), vec![0]);
    assert_eq!(evenly_spread(10, 2), vec![0, 9]);
    assert_eq!(evenly_spread(10, 4), vec![0, 3, 6, 9]);
    assert_eq!(evenly_spread(3, 3), vec![0, 1, 2]);
}

#[test]
fn figures_steered_episode_shows_every_candidates_outcome() {
    require_renderer();
    dillo_policy::set_threads(Some(1));
    let tmp = tempfile::tempdir().unwrap();
    let records = tmp.path().join("records.jsonl");
    let spec = common::shipped_critic_run(1, 3);
    let mut obs = Records(RecordWriter::create(&records).unwrap());
    run_steer_eval(&spec, &mut obs, |_| {}).unwrap();
    let decisions = obs.0.finish().unwrap();
    let fig_spec = SteerFigure {
        records: records.clone(),
        task: Task::DrawerOpen,
        variant_seed: 1042,
        episode: 0,
        camera: "corner3".into(),
        max_decisions: 2,
        width: 64,
        height: 48,
    };
    let fig = steer_figure(&fig_spec).unwrap();
    assert_eq!((fig.shown, fig.available), (2, decisions));
    assert!(fig.svg.starts_with("<svg"), "{}", &fig.svg[..80]);
    for j in 0..3 {
        assert!(fig.svg.contains(&format!("candidate {j}")), "candidate {j}");
    }
    assert!(fig.svg.contains("executed"));
    // Another variant set does not replay: the figure says so instead of drawing nonsense.
    let e = steer_figure(&SteerFigure {
        variant_seed: 7,
        ..fig_spec.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("does not replay"), "{e}");
    // A record after the episode's end cannot come from this run.
    let lines: Vec<String> = std::fs::read_to_string(&records)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    let padded = tmp.path().join("padded.jsonl");
    let last = lines.last().unwrap().clone();
    std::fs::write(&padded, [lines, vec![last]].concat().join("\n") + "\n").unwrap();
    let e = steer_figure(&SteerFigure {
        records: padded,
        ..fig_spec.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("records 1 more decisions"), "{e}");
    let e = steer_figure(&SteerFigure {
        episode: 5,
        ..fig_spec.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("no steered decision of episode 5"), "{e}");
    let e = steer_figure(&SteerFigure {
        max_decisions: 0,
        ..fig_spec
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("at least 1"), "{e}");
}

#[test]
fn figures_collected_episode_shows_its_frames_and_outcome() {
    require_renderer();
    dillo_policy::set_threads(Some(1));
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = dillo_collect::CollectConfig::new(
        Task::DrawerOpen,
        vec![common::shipped_drawer().join("policy")],
        1,
    );
    cfg.workers = 1;
    cfg.frames = Some(dillo_collect::FrameConfig {
        cameras: vec!["corner3".into()],
        width: 64,
        height: 48,
        ..Default::default()
    });
    let data = tmp.path().join("ds");
    dillo_collect::collect(&cfg, &data, |_| true).unwrap();
    let spec = EpisodeFigure {
        data: data.clone(),
        episode: 0,
        annotations: "geometric".into(),
        predictions: vec![],
        camera: None,
        max_decisions: 3,
    };
    let fig = episode_figure(&spec).unwrap();
    assert_eq!(fig.shown, fig.available.min(3));
    assert!(fig.shown >= 1);
    assert!(fig.svg.contains("corner3") && fig.svg.contains("happened"));
    let e = episode_figure(&EpisodeFigure {
        episode: 99,
        ..spec.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("no episode 99"), "{e}");
    let e = episode_figure(&EpisodeFigure {
        camera: Some("behindGripper".into()),
        ..spec
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("no 'behindGripper' frames"), "{e}");
}
