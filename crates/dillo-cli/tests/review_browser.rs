//! `dillo review` in a real browser (headless Chromium from Debian's packages, driven over the
//! DevTools protocol): a small dataset of the shipped drawer-open policy, the geometric teacher,
//! the shipped student's predictions and a steered run with the shipped critic; the page loads an
//! episode, steps through decisions by keyboard, scrubs a steered episode, and two scripted raters
//! rate a blinded study by keyboard. The saved ratings are checked, `dillo eval human` makes the
//! agreement table, and the server is probed for path traversal.
//!
//! Screenshots go to `$DILLO_REVIEW_SCREENSHOTS` (docs/review uses them), else the test's
//! temporary folder.
mod cdp;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn dillo(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "dillo {}\n{}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

struct Server {
    child: Child,
    url: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        // SIGTERM: the server exports the ratings to Parquet on the way out.
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let _ = self.child.wait();
    }
}

fn start_review(args: &[String]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .arg("review")
        .args(args)
        .args(["--addr", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .trim_end_matches('/')
        .to_string();
    Server { child, url }
}

fn get_json(url: &str) -> Value {
    ureq::get(url)
        .call()
        .unwrap()
        .body_mut()
        .read_json()
        .unwrap()
}

fn status_and_body(url: &str) -> (u16, String) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut r = agent.get(url).call().unwrap();
    (
        r.status().as_u16(),
        r.body_mut().read_to_string().unwrap_or_default(),
    )
}

/// The scripted rater: the privileged truth of the step decides. It agrees with a verdict that
/// matches the teacher's (the simulator's progress rule) and scores a fact 1 when the slot matches
/// the true transition, 0 when it contradicts it, 0.5 when the truth does not score it. `flip`
/// turns its verdict answer around (a second rater who disagrees now and then).
fn scripted_answer(server: &str, item: &Value, flip: bool) -> (bool, Vec<&'static str>) {
    let step = get_json(&format!(
        "{server}/api/step/{}/{}",
        item["episode_id"], item["decision_index"]
    ));
    let said = step["said"].as_array().unwrap();
    let teacher = said
        .iter()
        .find(|s| s["source"].as_str().unwrap().starts_with("teacher:"))
        .expect("the teacher labelled every step");
    let agree = (teacher["positive"] == item["positive"]) != flip;
    let truth: std::collections::HashMap<String, Value> = step["truth"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| (t[0].as_str().unwrap().to_string(), t[1].clone()))
        .collect();
    let keys = item["facts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| match &truth[f[0].as_str().unwrap()] {
            Value::Null => "x",
            t if t == &f[1] => "c",
            _ => "z",
        })
        .collect();
    (agree, keys)
}

#[test]
fn the_review_page_works_in_a_browser_and_a_scripted_study_is_recorded() {
    let browser = cdp::find_browser().unwrap_or_else(|| {
        panic!(
            "headless Chromium is not installed: `scripts/setup.sh` installs Debian's \
             chromium-headless-shell (or set DILLO_CHROMIUM); deselect with \
             `--skip the_review_page_works_in_a_browser`"
        )
    });
    let tmp = tempfile::tempdir().unwrap();
    let t = |p: &str| tmp.path().join(p).to_string_lossy().into_owned();
    let shipped = root().join("shipped/drawer-open-v3");
    let s = |p: &str| shipped.join(p).to_string_lossy().into_owned();
    // A small dataset without frames: the page renders them by rolling the episodes out again.
    dillo(&[
        "collect",
        "--policy",
        &s("policy"),
        "--task",
        "drawer-open-v3",
        "--episodes",
        "6",
        "--variant-seed",
        "6042",
        "--episodes-per-shard",
        "3",
        "--workers",
        "1",
        "--no-progress",
        "--out",
        &t("data"),
    ]);
    dillo(&["annotate", "--data", &t("data"), "--teacher", "geometric"]);
    dillo(&[
        "data",
        "split",
        &t("data"),
        "--by",
        "episode",
        "--test-fraction",
        "0.5",
    ]);
    dillo(&[
        "predict",
        "--student",
        &s("student"),
        "--data",
        &t("data"),
        "--describe",
        "--limit",
        "5",
        "--out",
        &t("preds.parquet"),
    ]);
    dillo(&[
        "steer",
        "eval",
        "--task",
        "drawer-open-v3",
        "--policy",
        &s("policy"),
        "--critic",
        &s("critic"),
        "--episodes",
        "2",
        "--variant-seed",
        "6042",
        "--records",
        &t("records.jsonl"),
        "--no-progress",
        "--out",
        &t("steer.json"),
    ]);
    let args: Vec<String> = [
        "--data",
        &t("data"),
        "--predictions",
        &t("preds.parquet"),
        "--steer-records",
        &t("records.jsonl"),
        "--task",
        "drawer-open-v3",
        "--variant-seed",
        "6042",
        "--study",
        &t("study"),
        "--items-per-method",
        "4",
        "--study-seed",
        "3",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let server = start_review(&args);
    let url = server.url.clone();
    let shots = std::env::var("DILLO_REVIEW_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|_| tmp.path().join("shots"));
    std::fs::create_dir_all(&shots).unwrap();
    let long = Duration::from_secs(120);

    let mut b = cdp::Browser::start(&browser, &tmp.path().join("profile"), 1400, 1100);
    b.navigate(&format!("{url}/"));
    // The decision-step view: the first episode's first decision, frames and what was said.
    b.wait_for(
        "document.getElementById('step-title').textContent.startsWith('episode')",
        long,
    );
    b.wait_for_images(long);
    let title0 = b.eval("document.getElementById('step-title').textContent");
    let sources =
        b.eval("Array.from(document.querySelectorAll('#said .card')).map(c => c.dataset.source)");
    assert_eq!(sources[0], "teacher:geometric", "{sources}");
    // Walk to a step the student described.
    let described = get_json(&format!("{url}/api/episodes"));
    let mut target = None;
    'find: for ep in described.as_array().unwrap() {
        for d in ep["decisions"].as_array().unwrap() {
            let v = get_json(&format!("{url}/api/step/{}/{d}", ep["episode_id"]));
            if v["said"]
                .as_array()
                .unwrap()
                .iter()
                .any(|s| s["source"] == "dillo" && !s["description"].is_null())
            {
                target = Some((ep["episode_id"].clone(), d.clone()));
                break 'find;
            }
        }
    }
    let (ep, d) = target.expect("the student described some step");
    b.eval(&format!(
        "document.querySelector('[data-episode=\"{ep}\"][data-decision=\"{d}\"]').click()"
    ));
    b.wait_for(
        &format!("document.getElementById('step-title').textContent.startsWith('episode {ep}, decision {d} ')"),
        long,
    );
    b.wait_for_images(long);
    assert!(b.eval("document.querySelectorAll('#said .chip').length > 0") == Value::Bool(true));
    b.screenshot(&shots.join("review-decision.png"));
    // Keyboard: to a neighbouring decision and back (right then left, or left then right at the
    // episode's last kept decision).
    let view = get_json(&format!("{url}/api/step/{ep}/{d}"));
    let (there, back) = if view["next"].is_null() {
        ("ArrowLeft", "ArrowRight")
    } else {
        ("ArrowRight", "ArrowLeft")
    };
    let here = format!(
        "document.getElementById('step-title').textContent.startsWith('episode {ep}, decision {d} ')"
    );
    b.press(there);
    b.wait_for(&format!("!{here}"), long);
    b.press(back);
    b.wait_for(&here, long);
    assert_ne!(title0, Value::Null);

    // The steered-episode view: candidates with their p, the executed one, a scrubber.
    b.eval("document.getElementById('tab-steer').click()");
    b.wait_for(
        "document.querySelectorAll('#steer-grid .cand').length > 1",
        long,
    );
    b.press("ArrowRight");
    b.wait_for(
        "document.getElementById('steer-title').textContent.startsWith('decision 2 of')",
        long,
    );
    b.wait_for_images(long);
    assert_eq!(
        b.eval("document.querySelectorAll('#steer-grid .cand.chosen').length"),
        1
    );
    b.screenshot(&shots.join("review-steered.png"));

    // The rating mode: two scripted raters, by keyboard.
    for (visit, (rater, flip_every)) in [("rater-a", 0usize), ("rater-b", 3)]
        .into_iter()
        .enumerate()
    {
        // A fresh page load each time (the query string differs), straight into the rating view.
        b.navigate(&format!("{url}/?visit={visit}#rate"));
        b.wait_for(
            "document.getElementById('view-rate').classList.contains('active')",
            long,
        );
        b.eval(&format!(
            "document.getElementById('rater').value = '{rater}'"
        ));
        b.eval("document.getElementById('start-rating').click()");
        let mut rated = 0;
        loop {
            b.wait_for(
                "!document.getElementById('rating').hidden || !document.getElementById('rate-done').hidden",
                long,
            );
            if b.eval("document.getElementById('rating').hidden") == Value::Bool(true) {
                break;
            }
            let next = get_json(&format!("{url}/api/study/next?rater={rater}"));
            assert!(
                next["item"].get("method").is_none(),
                "the page must not learn the method"
            );
            let item = next["item"].clone();
            let flip = flip_every > 0 && rated % flip_every == flip_every - 1;
            let (agree, keys) = scripted_answer(&url, &item, flip);
            b.wait_for_images(long);
            b.press(if agree { "a" } else { "d" });
            for k in &keys {
                b.press(k);
            }
            b.wait_for("!document.getElementById('submit-rating').disabled", long);
            if rater == "rater-a" && rated == 1 {
                b.screenshot(&shots.join("review-rating.png"));
            }
            let before = next["done"].as_u64().unwrap();
            b.press("Enter");
            b.wait_for(
                &format!(
                    "document.getElementById('progress').textContent.startsWith('{} of')",
                    before + 1
                ),
                long,
            );
            rated += 1;
        }
        assert_eq!(rated, 8, "{rater} rated every item once");
    }
    // Resuming: a rater who is done is told so, on a new page load.
    b.navigate(&format!("{url}/?visit=resume#rate"));
    b.wait_for(
        "document.getElementById('view-rate').classList.contains('active')",
        long,
    );
    b.eval("document.getElementById('rater').value = 'rater-a'");
    b.eval("document.getElementById('start-rating').click()");
    b.wait_for("!document.getElementById('rate-done').hidden", long);
    drop(b);

    // Nothing outside the page and its data is served.
    for probe in [
        "/assets/../../../../etc/passwd",
        "/assets/..%2f..%2f..%2fCargo.toml",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/api/frame/step/..%2f..%2fetc/passwd/before",
        "/api/step/0/..%2f..",
        "/api/frame/steer/0/0/..%2F..%2Fetc%2Fpasswd",
        "/api/study/next?rater=../../etc/passwd",
    ] {
        let (code, body) = status_and_body(&format!("{url}{probe}"));
        assert!((400..500).contains(&code), "{probe}: {code}");
        assert!(
            !body.contains("root:") && !body.contains("[workspace]"),
            "{probe}: {body}"
        );
    }
    drop(server);

    // The ratings: 16 lines (2 raters x 8 items), the Parquet export, the agreement table.
    let log = tmp.path().join("study/ratings.jsonl");
    let lines = std::fs::read_to_string(&log).unwrap();
    assert_eq!(lines.lines().count(), 16);
    assert!(tmp.path().join("study/ratings.parquet").is_file());
    let table = dillo(&[
        "eval",
        "human",
        "--ratings",
        &t("study"),
        "--out",
        &t("human.md"),
    ]);
    assert!(table.contains("| teacher:geometric | 8 |"), "{table}");
    assert!(table.contains("| dillo | 8 |"), "{table}");
    assert!(table.contains("rater-a / rater-b | 8 |"), "{table}");
    std::fs::write(shots.join("review-study-table.md"), &table).unwrap();
    let _ = Path::new(&log);
}
