//! `results/libero/report.md` is what its `report.json` renders to with today's types: the typed
//! report (the bridge benchmark included) reads the committed JSON and writes the committed
//! markdown byte for byte.
use std::path::Path;

use dillo_libero::report::{to_markdown, Report};

#[test]
fn the_committed_libero_report_renders_from_its_json() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../results/libero");
    let json = std::fs::read_to_string(dir.join("report.json")).unwrap();
    let report: Report = serde_json::from_str(&json).unwrap();
    assert!(
        report.bridge.is_some(),
        "the committed report has a bridge section"
    );
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert_eq!(to_markdown(&report), md);
}
