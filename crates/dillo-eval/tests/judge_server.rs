//! The judge end to end over HTTP: a scripted stub server (right recall and preference bookkeeping),
//! `dillo_lm::serve` on a tiny random Gemma (the pipeline runs, caches, and reports its non-JSON
//! answers as unparseable), and a server that does not answer.
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use dillo_eval::judge::{
    judge_facts, summarize_facts, ItemStatus, JudgeError, JudgeItem, JudgeSettings,
};
use dillo_eval::preference::{run_preference, PositionMode, PreferenceItem};
use dillo_openai::{ChatClient, ClientConfig};
use serde_json::{json, Value};

/// A loopback HTTP/1.1 server answering each chat request with `answer(prompt)`.
fn stub(answer: fn(&str) -> String) -> (String, Arc<AtomicUsize>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let count = Arc::new(AtomicUsize::new(0));
    let seen = count.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let mut stream = stream.unwrap();
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let mut len = 0;
            loop {
                let mut line = String::new();
                reader.read_line(&mut line).unwrap();
                if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    len = v.trim().parse().unwrap();
                }
                if line == "\r\n" || line.is_empty() {
                    break;
                }
            }
            let mut buf = vec![0; len];
            reader.read_exact(&mut buf).unwrap();
            seen.fetch_add(1, Ordering::SeqCst);
            let req: Value = serde_json::from_slice(&buf).unwrap();
            let prompt = req["messages"][0]["content"].as_str().unwrap().to_string();
            let body = json!({"choices": [{"message": {"role": "assistant", "content": answer(&prompt)}}]})
                .to_string();
            let reply = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            stream.write_all(reply.as_bytes()).unwrap();
        }
    });
    (format!("http://{addr}/v1"), count)
}

fn client(url: &str, cache: Option<&std::path::Path>, attempts: u32) -> ChatClient {
    ChatClient::new(ClientConfig {
        base_url: url.into(),
        model: "judge".into(),
        api_key_env: "DILLO_TEST_NO_KEY".into(),
        timeout: Duration::from_secs(120),
        attempts,
        backoff: Duration::from_millis(5),
        cache_dir: cache.map(|p| p.to_path_buf()),
    })
    .unwrap()
}

fn item(e: u64, method: &str, candidate: Option<&str>) -> JudgeItem {
    JudgeItem {
        episode_id: e,
        decision_index: 0,
        method: method.into(),
        reference: "The gripper moves left and closes. The drawer stays still.".into(),
        candidate: candidate.map(String::from),
    }
}

/// Fact answers chosen by the candidate: "good" -> 1, 1, 0.5 (recall 5/6); "bad" -> 0, 0, 0.5;
/// "garbled" -> not JSON.
fn scripted(prompt: &str) -> String {
    if prompt.contains("RESPONSES:") {
        // preference: the response containing "best" wins, wherever it is shown
        let resp = prompt.split("RESPONSES:\n").nth(1).unwrap();
        let pos = resp.lines().position(|l| l.contains("best")).unwrap() + 1;
        return format!(
            "```json\n{{\"example_id\": \"x\", \"winner_index\": {pos}, \"reason\": \"r\"}}\n```"
        );
    }
    let cand = prompt.split("CANDIDATE:\n").nth(1).unwrap();
    let s = if cand.contains("good") {
        [1.0, 1.0, 0.5]
    } else if cand.contains("bad") {
        [0.0, 0.0, 0.5]
    } else {
        return "The candidate is quite close to the reference.".into();
    };
    json!({"facts": [
        {"aspect": "lateral", "fact": "gripper moves left", "score": s[0]},
        {"aspect": "gripper", "fact": "gripper closes", "score": s[1]},
        {"aspect": "object state", "fact": "drawer still", "score": s[2]},
    ]})
    .to_string()
}

#[test]
fn scripted_judge_computes_recall_and_preferences() {
    let cache = tempfile::tempdir().unwrap();
    let (url, count) = stub(scripted);
    let items = vec![
        item(1, "fs", Some("good")),
        item(2, "fs", Some("bad")),
        item(3, "fs", None),
        item(1, "zs", Some("garbled")),
        item(2, "zs", Some("good too")),
    ];
    let settings = JudgeSettings {
        concurrency: 2,
        ..Default::default()
    };
    let c = client(&url, Some(cache.path()), 2);
    let done = AtomicUsize::new(0);
    let recs = judge_facts(&c, &items, &settings, |d| {
        done.store(d, Ordering::SeqCst);
    })
    .unwrap();
    assert_eq!(done.load(Ordering::SeqCst), 5);
    assert_eq!(
        count.load(Ordering::SeqCst),
        4,
        "no request for a missing candidate"
    );
    assert_eq!(recs[0].status, ItemStatus::Ok);
    assert!((recs[0].recall.unwrap() - 5.0 / 6.0).abs() < 1e-12);
    assert!((recs[1].recall.unwrap() - 1.0 / 6.0).abs() < 1e-12);
    assert_eq!(
        (recs[2].status, recs[2].recall),
        (ItemStatus::NoCandidate, Some(0.0))
    );
    assert_eq!(recs[3].status, ItemStatus::Unparseable);
    assert_eq!(
        recs[3].error.as_deref(),
        Some("no JSON object in the answer")
    );
    assert!(recs[3].answer.as_deref().unwrap().contains("quite close"));
    let s = summarize_facts(&recs);
    assert_eq!(s[0].method, "fs");
    assert!((s[0].mean_recall.unwrap() - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(
        (s[1].method.as_str(), s[1].scored, s[1].unparseable),
        ("zs", 1, 1)
    );
    assert!((s[1].mean_recall.unwrap() - 5.0 / 6.0).abs() < 1e-12);
    assert_eq!(s[2].per_aspect["object"].n, 3);
    // a rerun is served from the cache
    let again = judge_facts(
        &client(&url, Some(cache.path()), 2),
        &items,
        &settings,
        |_| {},
    )
    .unwrap();
    assert_eq!(again.iter().filter(|r| r.cached).count(), 4);
    assert_eq!(count.load(Ordering::SeqCst), 4);

    // preference: "best" is always a method's text; every order of 3 is asked once
    let pitems: Vec<PreferenceItem> = (0..2)
        .map(|e| PreferenceItem {
            episode_id: e,
            decision_index: 0,
            reference: "ref".into(),
            candidates: vec![
                ("cap".into(), "so-so".into()),
                ("dillo".into(), "the best one".into()),
                ("zs".into(), "poor".into()),
            ],
        })
        .collect();
    let (precs, rep) = run_preference(
        &c,
        &pitems,
        PositionMode::AllPermutations,
        &settings,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(precs.len(), 12);
    assert_eq!((rep.parsed, rep.unparseable), (12, 0));
    assert_eq!(rep.wins["dillo"], 12);
    assert_eq!(rep.win_rate["cap"], 0.0);
    // each position holds the winner in 2 of 6 orders
    assert_eq!(rep.position_picks, vec![4, 4, 4]);
    for r in &precs {
        assert_eq!(r.order[r.winner_position.unwrap() - 1], "dillo");
    }
    let (precs, rep) = run_preference(
        &c,
        &pitems,
        PositionMode::Random { seed: 3 },
        &settings,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(precs.len(), 2);
    assert_eq!(rep.wins["dillo"], 2);
}

#[test]
fn tiny_gemma_server_runs_the_pipeline_and_reports_unparseable_answers() {
    dillo_lm::set_threads(1);
    let mut cfg = dillo_lm::GemmaConfig::tiny();
    cfg.max_position_embeddings = 8192;
    let bb = dillo_lm::hf::random_backbone(
        &cfg,
        5,
        dillo_lm::candle_core::DType::F32,
        &dillo_lm::candle_core::Device::Cpu,
    )
    .unwrap();
    let srv = dillo_lm::serve::RunningServer::start(
        Arc::new(bb),
        dillo_lm::serve::ServeConfig {
            addr: "127.0.0.1:0".parse().unwrap(),
            model_id: "judge".into(),
            ..Default::default()
        },
    )
    .unwrap();
    let url = format!("http://{}/v1", srv.addr);
    let cache = tempfile::tempdir().unwrap();
    let settings = JudgeSettings {
        max_tokens: 12,
        ..Default::default()
    };
    let items = vec![
        item(1, "fs", Some("The gripper moves left.")),
        item(2, "zs", Some("Up.")),
    ];
    let c = client(&url, Some(cache.path()), 2);
    let recs = judge_facts(&c, &items, &settings, |_| {}).unwrap();
    assert_eq!(recs.len(), 2);
    for r in &recs {
        // a random model does not write the requested JSON
        assert_eq!(r.status, ItemStatus::Unparseable, "{r:?}");
        assert!(r.recall.is_none());
        let e = r.error.as_deref().unwrap();
        assert!(e.contains("JSON") || e.contains("field"), "{e}");
        assert!(!r.cached);
    }
    assert_eq!(c.counters().0, 2);
    let s = summarize_facts(&recs);
    assert_eq!(
        (s[2].items, s[2].unparseable, s[2].mean_recall),
        (2, 2, None)
    );
    // resumed from the cache: no new request
    let c2 = client(&url, Some(cache.path()), 2);
    let again = judge_facts(&c2, &items, &settings, |_| {}).unwrap();
    assert!(again.iter().all(|r| r.cached));
    assert_eq!(c2.counters(), (0, 2));
    // the preference study over the real server: answers recorded, unreadable ones counted
    let pitems = vec![PreferenceItem {
        episode_id: 1,
        decision_index: 0,
        reference: "ref".into(),
        candidates: vec![("a".into(), "left".into()), ("b".into(), "right".into())],
    }];
    let (precs, rep) = run_preference(
        &c,
        &pitems,
        PositionMode::Random { seed: 0 },
        &settings,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(precs.len(), 1);
    assert_eq!(rep.parsed + rep.unparseable, 1);
    srv.shutdown().unwrap();
}

#[test]
fn a_server_that_does_not_answer_stops_the_run() {
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let c = client(&format!("http://127.0.0.1:{port}/v1"), None, 2);
    let items = vec![item(1, "fs", Some("a")), item(2, "fs", Some("b"))];
    let err = judge_facts(&c, &items, &JudgeSettings::default(), |_| {}).unwrap_err();
    assert!(matches!(err, JudgeError::Server(_)));
    let msg = err.to_string();
    assert!(msg.contains("did not answer after 2 attempts"), "{msg}");
    assert_eq!(
        c.counters().0,
        2,
        "the second item is not tried after the failure"
    );
}
