//! The demo's printed summary and `DEMO_RESULT` line, from the report of a real `dillo demo` run
//! (drawer-open, 200 paired episodes; `tests/data/demo-report-drawer-open.json`).
use dillo_pipeline::demo::DemoReport;

fn report() -> DemoReport {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/demo-report-drawer-open.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_summary_shows_every_arm_and_control_with_its_numbers() {
    let r = report();
    let md = r.to_markdown(123.4);
    if std::env::var_os("DILLO_PRINT_SUMMARY").is_some() {
        print!("{md}");
    }
    let s = &r.steering;
    assert!(md.contains(&format!(
        "## dillo demo: {} ({} paired episodes",
        r.task, s.base.episodes
    )));
    assert!(md.contains(&format!("| base success | {:.1} % [", 100.0 * s.base.rate)));
    assert!(md.contains(&format!(
        "| steered success | {:.1} % [",
        100.0 * s.steered.rate
    )));
    assert!(md.contains(&format!(
        "| gain | {:+.1} pp; steered-only {} / base-only {}",
        100.0 * (s.steered.rate - s.base.rate),
        s.steered_only,
        s.base_only
    )));
    for name in s.controls.keys() {
        assert!(
            md.contains(&format!("| control: {name} (same episodes) |")),
            "{name}"
        );
    }
    assert!(md.contains("total 123.4 s"), "{md}");
    assert!(!md.contains("DEMO_RESULT"));
}

#[test]
fn the_result_line_carries_the_claim_and_its_controls() {
    let r = report();
    let line = r.result_line(9.0);
    let s = &r.steering;
    assert_eq!(line["task"], r.task.as_str());
    assert_eq!(line["base_sr"], s.base.rate);
    assert_eq!(line["steered_sr"], s.steered.rate);
    assert_eq!(line["p_value"], s.mcnemar_p);
    assert_eq!(line["steer_episodes"], s.base.episodes);
    assert_eq!(line["wall_s"], 9.0);
    let controls = line["controls"].as_object().unwrap();
    assert_eq!(controls.len(), s.controls.len());
    for (name, c) in &s.controls {
        assert_eq!(controls[name], c.arm.rate);
    }
    assert_eq!(
        line["within_state_auc"].as_f64(),
        r.ranking.as_ref().map(|m| m.within_state_auc)
    );
}
