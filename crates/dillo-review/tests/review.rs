//! The review server without a browser: what each route answers, the token rule, the study's
//! blinding, validation and resumption, bad inputs at start, and path traversal.
use std::path::{Path, PathBuf};

use dillo_collect::{collect, CollectConfig};
use dillo_data::{Dataset, PredictionRow};
use dillo_http::BackgroundServer;
use dillo_review::{CatalogSources, Review, ReviewConfig, StudyConfig};
use dillo_sim::Task;
use dillo_teacher::{GeometricTeacher, VerdictRule};
use serde_json::{json, Value};

fn shipped_policy() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shipped/drawer-open-v3/policy")
}

/// Four episodes of the shipped policy, the geometric teacher, and a method `m1` that describes
/// every third step.
fn material(dir: &Path) -> (PathBuf, PathBuf) {
    let mut cfg = CollectConfig::new(Task::DrawerOpen, vec![shipped_policy()], 4);
    cfg.episodes_per_shard = 2;
    cfg.workers = 1;
    cfg.variant_seed = 7042;
    let data = dir.join("data");
    collect(&cfg, &data, |_| true).unwrap();
    let ds = Dataset::open(&data).unwrap();
    dillo_teacher::annotate_dataset(
        &ds,
        &GeometricTeacher::new(VerdictRule::Progress, 42),
        "geometric",
        |_, _| {},
    )
    .unwrap();
    let rows: Vec<PredictionRow> = ds
        .read_all()
        .unwrap()
        .iter()
        .filter(|r| r.decision_index % 3 == 0)
        .map(|r| PredictionRow {
            episode_id: r.episode_id,
            decision_index: r.decision_index,
            method: "m1".into(),
            positive: Some(r.decision_index % 2 == 0),
            p_positive: Some(0.7),
            description: Some("The gripper moves up and to the left.".into()),
        })
        .collect();
    let preds = dir.join("m1.parquet");
    dillo_data::write_predictions(&preds, &rows).unwrap();
    (data, preds)
}

fn config(data: &Path, preds: &Path, study: Option<&Path>) -> ReviewConfig {
    ReviewConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        sources: CatalogSources {
            data: data.to_path_buf(),
            predictions: vec![preds.to_path_buf()],
            ..CatalogSources::default()
        },
        study: study.map(|s| {
            (
                s.to_path_buf(),
                StudyConfig {
                    seed: 5,
                    items_per_method: 3,
                    methods: Vec::new(),
                },
            )
        }),
        ..ReviewConfig::default()
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(0)
        .build()
        .into()
}

fn get(url: &str, auth: Option<(&str, &str)>) -> (u16, Value) {
    let mut req = agent().get(url);
    if let Some((k, v)) = auth {
        req = req.header(k, v);
    }
    let mut r = req.call().unwrap();
    let code = r.status().as_u16();
    let body = r.body_mut().read_to_string().unwrap_or_default();
    (
        code,
        serde_json::from_str(&body).unwrap_or(Value::String(body)),
    )
}

fn post(url: &str, body: &Value) -> (u16, Value) {
    let mut r = agent().post(url).send_json(body).unwrap();
    (
        r.status().as_u16(),
        r.body_mut().read_json().unwrap_or(Value::Null),
    )
}

fn start(review: Review) -> BackgroundServer {
    let router = review.router();
    BackgroundServer::start("127.0.0.1:0".parse().unwrap(), move || router).unwrap()
}

#[test]
fn routes_answer_and_the_study_is_blind_checked_and_resumable() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, preds) = material(tmp.path());
    let study_dir = tmp.path().join("study");
    let review = Review::load(&config(&data, &preds, Some(&study_dir))).unwrap();
    let server = start(review);
    let url = server.url();

    let (code, info) = get(&format!("{url}/api/info"), None);
    assert_eq!(code, 200);
    assert_eq!(info["teacher"], "geometric");
    assert_eq!(info["methods"], json!(["m1"]));
    assert_eq!(info["study"]["items"], 6);
    let (_, episodes) = get(&format!("{url}/api/episodes"), None);
    assert_eq!(episodes.as_array().unwrap().len(), 4);
    let (code, page) = get(&format!("{url}/"), None);
    assert_eq!(code, 200);
    assert!(page.as_str().unwrap().contains("/assets/app.js"));

    // A step m1 described: the teacher first, then m1 with its slots against the truth.
    let ep = episodes[0]["episode_id"].as_u64().unwrap();
    let (code, step) = get(&format!("{url}/api/step/{ep}/0"), None);
    assert_eq!(code, 200);
    let said = step["said"].as_array().unwrap();
    assert_eq!(said[0]["source"], "teacher:geometric");
    assert_eq!(said[1]["source"], "m1");
    assert!(said[1]["slots"]
        .as_array()
        .unwrap()
        .iter()
        .any(|s| s["slot"] == "robot.z"));
    assert!(step["previous"].is_null() && step["next"] == 1);
    assert_eq!(get(&format!("{url}/api/step/{ep}/9999"), None).0, 404);
    assert_eq!(
        get(&format!("{url}/api/frame/step/{ep}/0/sideways"), None).0,
        404
    );
    // No steering records: the steered view says so.
    assert_eq!(get(&format!("{url}/api/steer"), None).1, json!([]));
    assert_eq!(get(&format!("{url}/api/steer/0"), None).0, 404);

    // The study: the page never learns the method; ratings are checked before they are saved.
    let (code, next) = get(&format!("{url}/api/study/next?rater=ann"), None);
    assert_eq!(code, 200);
    assert_eq!(
        (next["done"].as_u64(), next["total"].as_u64()),
        (Some(0), Some(6))
    );
    let item = next["item"].clone();
    assert!(item.get("method").is_none());
    let facts = item["facts"].as_array().unwrap().len();
    let id = item["item_id"].as_u64().unwrap();
    let rating = |scores: Vec<f64>, rater: &str, item: u64| json!({ "rater": rater, "item_id": item, "verdict_agree": true, "fact_scores": scores });
    for (bad, why) in [
        (rating(vec![1.0; facts + 1], "ann", id), "facts to score"),
        (rating(vec![0.7; facts], "ann", id), "0, 0.5, 1"),
        (rating(vec![1.0; facts], "ann", 999), "no item"),
        (rating(vec![1.0; facts], "a/b", id), "rater"),
    ] {
        if bad["fact_scores"].as_array().unwrap().is_empty() && why == "0, 0.5, 1" {
            continue; // a description without facts has no score to get wrong
        }
        let (code, body) = post(&format!("{url}/api/study/rating"), &bad);
        assert_eq!(code, 422, "{bad}: {body}");
        assert!(body["error"].as_str().unwrap().contains(why), "{body}");
    }
    assert_eq!(
        post(&format!("{url}/api/study/rating"), &json!({"rater": 3})).0,
        400
    );
    assert_eq!(get(&format!("{url}/api/study/next"), None).0, 400);
    let (code, _) = post(
        &format!("{url}/api/study/rating"),
        &rating(vec![1.0; facts], "ann", id),
    );
    assert_eq!(code, 200);
    let (_, next) = get(&format!("{url}/api/study/next?rater=ann"), None);
    assert_eq!(next["done"], 1);
    assert_ne!(next["item"]["item_id"].as_u64(), Some(id));
    // Another rater sees the items in another order, from the start.
    let (_, other) = get(&format!("{url}/api/study/next?rater=bob"), None);
    assert_eq!(other["done"], 0);

    // Nothing outside the page and the data is served.
    for probe in [
        "/assets/../../Cargo.toml",
        "/assets/..%2f..%2fCargo.toml",
        "/..%2f..%2f..%2fetc%2fpasswd",
        "/api/frame/step/..%2f..%2fetc/passwd/before",
        "/api/frame/steer/0/0/..%2f..%2fCargo.toml",
    ] {
        let (code, body) = get(&format!("{url}{probe}"), None);
        assert!((400..500).contains(&code), "{probe}: {code}");
        let text = body.to_string();
        assert!(
            !text.contains("[workspace]") && !text.contains("root:"),
            "{probe}: {text}"
        );
    }
    server.shutdown().unwrap();

    // Reopened with the same settings: the same items, the rating kept. Other settings: refused.
    let again = Review::load(&config(&data, &preds, Some(&study_dir))).unwrap();
    let study = again.state.study.as_ref().unwrap();
    assert_eq!(study.ratings().len(), 1);
    assert_eq!(study.spec().items.len(), 6);
    assert!(again.export_ratings().unwrap().unwrap().is_file());
    let mut other = config(&data, &preds, Some(&study_dir));
    other.study.as_mut().unwrap().1.seed = 6;
    let e = Review::load(&other)
        .err()
        .expect("other settings")
        .to_string();
    assert!(e.contains("other settings"), "{e}");
}

#[test]
fn a_token_guards_every_route_and_bad_inputs_are_refused_at_start() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, preds) = material(tmp.path());
    let mut cfg = config(&data, &preds, None);
    cfg.token = Some("s3cret".into());
    let server = start(Review::load(&cfg).unwrap());
    let url = server.url();
    assert_eq!(get(&format!("{url}/api/info"), None).0, 401);
    assert_eq!(get(&format!("{url}/"), None).0, 401);
    assert_eq!(
        get(
            &format!("{url}/api/info"),
            Some(("Authorization", "Bearer s3cret"))
        )
        .0,
        200
    );
    assert_eq!(
        get(
            &format!("{url}/api/info"),
            Some(("Authorization", "Bearer wrong"))
        )
        .0,
        401
    );
    // The link's token becomes a cookie.
    let r = agent().get(format!("{url}/?token=s3cret")).call().unwrap();
    assert_eq!(r.status().as_u16(), 303);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(cookie.contains("HttpOnly"));
    let pair = cookie.split(';').next().unwrap();
    assert_eq!(
        get(&format!("{url}/api/episodes"), Some(("Cookie", pair))).0,
        200
    );
    assert_eq!(get(&format!("{url}/?token=wrong"), None).0, 401);
    server.shutdown().unwrap();

    // Start-up refusals name what is wrong.
    let refuse = |cfg: ReviewConfig, want: &str| {
        let e = Review::load(&cfg).err().expect("refused").to_string();
        assert!(e.contains(want), "{e}");
    };
    let mut c = config(&data, &preds, None);
    c.addr = "0.0.0.0:0".parse().unwrap();
    refuse(c, "not a loopback address");
    let mut c = config(&data, &preds, None);
    c.sources.data = tmp.path().join("missing");
    refuse(c, "missing");
    let mut c = config(&data, &preds, None);
    c.sources.teacher = Some("llm".into());
    refuse(c, "has no annotation set 'llm' (it has: geometric)");
    let foreign = tmp.path().join("foreign.parquet");
    dillo_data::write_predictions(
        &foreign,
        &[PredictionRow {
            episode_id: 4242,
            decision_index: 0,
            method: "x".into(),
            positive: None,
            p_positive: None,
            description: None,
        }],
    )
    .unwrap();
    refuse(config(&data, &foreign, None), "another dataset");
    let records = tmp.path().join("records.jsonl");
    std::fs::write(&records, "").unwrap();
    let mut c = config(&data, &preds, None);
    c.sources.steer_records = Some(records);
    refuse(c, "no steered decisions");
    let mut c = config(&data, &preds, Some(&tmp.path().join("s2")));
    c.study.as_mut().unwrap().1.methods = vec!["nobody".into()];
    refuse(c, "method 'nobody'");
}
