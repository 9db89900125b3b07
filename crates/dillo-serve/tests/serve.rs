//! The service over HTTP on loopback: a tiny random student answers like the student itself,
//! descriptions come for exactly the asked candidates, bad requests get JSON errors naming the field,
//! deadlines are honoured with a slow judge, concurrent clients share batches, and the Python client
//! passes its own tests against the real server.
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{DType, Device};
use dillo_lm::hf::random_backbone;
use dillo_lm::GemmaConfig;
use dillo_model::student::EvalOptions;
use dillo_model::{Normalizer, Prediction, Student, StudentConfig};
use dillo_serve::api::{Defaults, Limits, ServiceInfo};
use dillo_serve::client::{evaluate_body, Client};
use dillo_serve::engine::SharedJudge;
use dillo_serve::student::{student_info, PolicyShape};
use dillo_serve::{RunningServer, ServeConfig, ServeError};
use dillo_steer::{Judge, SteerError};
use serde_json::{json, Value};

const DZ: usize = 6;
const K: usize = 2;
const A: usize = 4;

fn tiny_student() -> Student {
    let bb = random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap();
    let vocab = Student::description_vocab(&bb, ["the arm goes left".to_string()].into_iter());
    let cfg = StudentConfig {
        lora_r: 2,
        max_description_tokens: 4,
        ..StudentConfig::default()
    };
    Student::new(bb, cfg, Normalizer::identity(DZ, K * A), vocab).unwrap()
}

fn shape() -> PolicyShape {
    PolicyShape {
        k: Some(K),
        action_dim: Some(A),
        tasks: vec!["drawer-open-v3".into()],
    }
}

/// A saved tiny student, its info, and the student itself.
fn saved_student(dir: &Path, limits: Limits) -> (Arc<Student>, ServiceInfo) {
    let s = tiny_student();
    let path = dir.join("student");
    s.save(&path, json!({"test": true})).unwrap();
    let info = student_info(&path, shape(), Defaults::default(), limits).unwrap();
    (Arc::new(s), info)
}

fn inputs(seed: usize, n: usize) -> (Vec<f32>, Vec<Vec<f32>>) {
    let z = (0..DZ)
        .map(|j| ((seed * 7 + j) as f32 * 0.37).sin())
        .collect();
    let c = (0..n)
        .map(|i| {
            (0..K * A)
                .map(|j| ((seed * 5 + i * 3 + j) as f32 * 0.91).cos() * 0.8)
                .collect()
        })
        .collect();
    (z, c)
}

fn start(judge: SharedJudge, info: ServiceInfo) -> RunningServer {
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        ..ServeConfig::default()
    };
    RunningServer::start(judge, info, cfg).unwrap()
}

/// A raw POST: (status, JSON body).
fn post_raw(url: &str, body: &[u8]) -> (u16, Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut r = agent
        .post(url)
        .header("Content-Type", "application/json")
        .send(body)
        .unwrap();
    let status = r.status().as_u16();
    let v: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    (status, v)
}

#[test]
fn the_service_answers_like_the_student_and_refuses_bad_requests_in_json() {
    let dir = tempfile::tempdir().unwrap();
    let (student, info) = saved_student(
        dir.path(),
        Limits {
            max_body_bytes: 4096,
            ..Limits::default()
        },
    );
    let server = start(student.clone(), info.clone());
    let client = Client::new(&server.url(), Duration::from_secs(60)).unwrap();
    assert_eq!(client.info().unwrap(), info);
    assert_eq!(client.health().unwrap()["status"], "ok");

    let (z, c) = inputs(1, 4);
    let want = student
        .evaluate("drawer-open-v3", &z, &c, &EvalOptions::default())
        .unwrap();
    let got = client
        .evaluate(&evaluate_body(None, &z, &c, Value::Null))
        .unwrap();
    assert_eq!(got.candidates.len(), 4);
    for (g, w) in got.candidates.iter().zip(&want) {
        assert!((g.p_positive.unwrap() - w.p_positive).abs() < 1e-6);
        assert!(g.description.is_none());
    }
    let p: Vec<f64> = want.iter().map(|w| w.p_positive).collect();
    let expect = dillo_steer::select(&p, 0.5, dillo_steer::Selection::MaxPPositive)
        .unwrap_or_else(|| dillo_steer::fall_back(&p, dillo_steer::Fallback::HighestP));
    assert_eq!(got.selected, expect);
    assert!(!got.deadline_missed);

    // Descriptions for exactly the asked candidates, equal to the student's own.
    let sel = client
        .evaluate(&evaluate_body(
            None,
            &z,
            &c,
            json!({"descriptions": "selected"}),
        ))
        .unwrap();
    let described: Vec<usize> = sel
        .candidates
        .iter()
        .filter(|x| x.description.is_some())
        .map(|x| x.index)
        .collect();
    assert_eq!(described, vec![sel.selected]);
    let all = client
        .evaluate(&evaluate_body(None, &z, &c, json!({"descriptions": "all"})))
        .unwrap();
    let pos: Vec<bool> = want.iter().map(|w| w.p_positive >= 0.5).collect();
    let texts = student
        .describe_candidates("drawer-open-v3", &z, &c, &pos, &EvalOptions::default())
        .unwrap();
    for (x, t) in all.candidates.iter().zip(&texts) {
        assert_eq!(x.description.as_ref(), Some(t));
    }
    assert!(all.timing_ms.descriptions.is_some());

    // Errors: JSON, with the field named.
    let url = format!("{}/v1/evaluate", server.url());
    let (status, v) = post_raw(
        &url,
        br#"{"latent":[1,2],"candidates":[[1,2,3,4,5,6,7,8]]}"#,
    );
    assert_eq!(status, 400);
    assert_eq!(v["error"]["param"], "latent");
    assert!(v["error"]["message"].as_str().unwrap().contains("D_z=6"));
    let (status, v) = post_raw(
        &url,
        br#"{"latent":[NaN,0,0,0,0,0],"candidates":[[1,2,3,4,5,6,7,8]]}"#,
    );
    assert_eq!(status, 400);
    assert!(v["error"]["message"].as_str().unwrap().contains("finite"));
    let big = evaluate_body(None, &z, &vec![c[0].clone(); 60], Value::Null).to_string();
    assert!(big.len() > 4096);
    let (status, v) = post_raw(&url, big.as_bytes());
    assert_eq!(status, 413, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("4096"));
    let (status, v) = post_raw(&format!("{}/v1/nothing", server.url()), b"{}");
    assert_eq!(status, 404);
    assert!(v["error"]["message"]
        .as_str()
        .unwrap()
        .contains("/v1/evaluate"));
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    assert_eq!(agent.get(&url).call().unwrap().status().as_u16(), 405);
    match client.evaluate(&json!({"latent": z, "candidates": c, "task": "soccer-v3"})) {
        Err(ServeError::Http {
            status: 400,
            message,
        }) => {
            assert!(message.contains("serves drawer-open-v3"), "{message}")
        }
        other => panic!("{other:?}"),
    }
    let h = client.health().unwrap();
    // Four refused evaluate requests (404 and 405 never reach the endpoint).
    assert_eq!(h["refused"], 4, "{h}");
    assert_eq!(h["served"], 3, "{h}");
    server.shutdown().unwrap();
}

/// p(Positive) = (latent[0] + 1) / 2; sleeps in verdicts and descriptions; counts batch sizes.
struct SlowJudge {
    verdict_delay: Duration,
    describe_delay: Duration,
    batches: std::sync::Mutex<Vec<usize>>,
}

impl Judge for SlowJudge {
    fn judge(&self, _: &str, z: &[f32], c: &[Vec<f32>]) -> Result<Vec<Prediction>, SteerError> {
        let p = ((z[0] as f64) + 1.0) / 2.0;
        Ok(c.iter()
            .map(|_| Prediction {
                positive: p >= 0.5,
                p_positive: p,
                description: None,
            })
            .collect())
    }

    fn judge_many(
        &self,
        task: &str,
        groups: &[(&[f32], &[Vec<f32>])],
    ) -> Result<Vec<Vec<Prediction>>, SteerError> {
        std::thread::sleep(self.verdict_delay);
        self.batches.lock().unwrap().push(groups.len());
        groups.iter().map(|(z, c)| self.judge(task, z, c)).collect()
    }

    fn describes(&self) -> bool {
        true
    }

    fn describe(
        &self,
        _: &str,
        _: &[f32],
        c: &[Vec<f32>],
        _: &[bool],
    ) -> Result<Option<Vec<String>>, SteerError> {
        std::thread::sleep(self.describe_delay);
        Ok(Some(vec!["slowly".into(); c.len()]))
    }
}

fn slow_info() -> ServiceInfo {
    ServiceInfo {
        student_id: "slow".into(),
        backbone: "none".into(),
        verdict_mode: "test".into(),
        latent_dim: DZ,
        chunk_dim: K * A,
        k: Some(K),
        action_dim: Some(A),
        tasks: vec!["drawer-open-v3".into()],
        describes: true,
        defaults: Defaults::default(),
        limits: Limits::default(),
        ood_stats: None,
    }
}

#[test]
fn a_deadline_is_honoured_and_the_late_answer_carries_the_fallback() {
    let judge = Arc::new(SlowJudge {
        verdict_delay: Duration::from_millis(3000),
        describe_delay: Duration::ZERO,
        batches: Default::default(),
    });
    let server = start(judge, slow_info());
    let client = Client::new(&server.url(), Duration::from_secs(60)).unwrap();
    let (z, c) = inputs(2, 3);
    for (fallback, want) in [("first-candidate", 0), ("last-refused", 2)] {
        let t = Instant::now();
        let r = client
            .evaluate(&evaluate_body(
                None,
                &z,
                &c,
                json!({"deadline_ms": 100, "fallback": fallback}),
            ))
            .unwrap();
        // Functional, not a timing threshold: the judge needs 3 s, the answer may not wait for it.
        assert!(
            t.elapsed() < Duration::from_millis(2500),
            "{:?}",
            t.elapsed()
        );
        assert!(r.deadline_missed && r.fallback);
        assert_eq!(r.selected, want);
        assert!(r
            .candidates
            .iter()
            .all(|x| x.verdict.is_none() && x.p_positive.is_none()));
        assert!(r.batch.is_none());
    }
    drop(server);

    // Verdicts in time, descriptions late: the verdicts and the selection stand.
    let judge = Arc::new(SlowJudge {
        verdict_delay: Duration::ZERO,
        describe_delay: Duration::from_millis(3000),
        batches: Default::default(),
    });
    let server = start(judge, slow_info());
    let client = Client::new(&server.url(), Duration::from_secs(60)).unwrap();
    let t = Instant::now();
    let r = client
        .evaluate(&evaluate_body(
            None,
            &z,
            &c,
            json!({"deadline_ms": 500, "descriptions": "all"}),
        ))
        .unwrap();
    assert!(
        t.elapsed() < Duration::from_millis(2500),
        "{:?}",
        t.elapsed()
    );
    assert!(r.deadline_missed);
    assert!(r
        .candidates
        .iter()
        .all(|x| x.p_positive.is_some() && x.description.is_none()));
    let h = client.health().unwrap();
    assert_eq!(h["deadline_missed"], 1, "{h}");
}

#[test]
fn concurrent_clients_share_a_batch_and_each_gets_its_own_answer() {
    let judge = Arc::new(SlowJudge {
        verdict_delay: Duration::from_millis(400),
        describe_delay: Duration::ZERO,
        batches: Default::default(),
    });
    let server = start(judge.clone(), slow_info());
    let url = server.url();
    let answers: Vec<(f32, dillo_serve::EvaluateResponse)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|i| {
                let url = url.clone();
                s.spawn(move || {
                    let client = Client::new(&url, Duration::from_secs(60)).unwrap();
                    let (mut z, c) = inputs(i, 2);
                    z[0] = -0.9 + 0.6 * i as f32;
                    // The first request starts a batch alone; the others arrive while it runs.
                    std::thread::sleep(Duration::from_millis(if i == 0 { 0 } else { 150 }));
                    (
                        z[0],
                        client
                            .evaluate(&evaluate_body(None, &z, &c, Value::Null))
                            .unwrap(),
                    )
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (z0, r) in &answers {
        let want = ((*z0 as f64) + 1.0) / 2.0;
        assert!(r
            .candidates
            .iter()
            .all(|x| (x.p_positive.unwrap() - want).abs() < 1e-6));
    }
    let batches = judge.batches.lock().unwrap().clone();
    assert_eq!(batches.iter().sum::<usize>(), 4);
    assert!(batches.iter().any(|&b| b >= 2), "batches {batches:?}");
    assert!(answers
        .iter()
        .any(|(_, r)| r.batch.as_ref().unwrap().requests >= 2));
}

#[test]
fn a_token_protected_service_answers_only_requests_that_carry_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let (student, info) = saved_student(dir.path(), Limits::default());
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        token: Some("s3cret-token".into()),
        ..ServeConfig::default()
    };
    let server = RunningServer::start(student, info.clone(), cfg).unwrap();
    let bare = Client::new(&server.url(), Duration::from_secs(60)).unwrap();
    assert_eq!(bare.health().unwrap()["status"], "ok", "health stays open");
    for client in [
        Client::new(&server.url(), Duration::from_secs(60)).unwrap(),
        Client::new(&server.url(), Duration::from_secs(60))
            .unwrap()
            .with_token("s3cret-tokem"),
    ] {
        match client.info() {
            Err(dillo_serve::ServeError::Http { status: 401, .. }) => {}
            other => panic!("expected 401, got {other:?}"),
        }
    }
    let (status, v) = post_raw(&format!("{}/v1/evaluate", server.url()), b"{}");
    assert_eq!(
        (status, v["error"]["type"].as_str()),
        (401, Some("unauthorized"))
    );
    let good = Client::new(&server.url(), Duration::from_secs(60))
        .unwrap()
        .with_token("s3cret-token");
    assert_eq!(good.info().unwrap(), info);
    let (z, c) = inputs(3, 2);
    let body = dillo_serve::client::evaluate_body(None, &z, &c, Value::Null);
    assert_eq!(good.evaluate(&body).unwrap().candidates.len(), 2);
    server.shutdown().unwrap();

    // A public address without a token, or a blank token, refuses to start.
    for (addr, token) in [("0.0.0.0:0", None), ("127.0.0.1:0", Some(" "))] {
        let dir = tempfile::tempdir().unwrap();
        let (student, info) = saved_student(dir.path(), Limits::default());
        let cfg = ServeConfig {
            addr: addr.parse().unwrap(),
            token: token.map(String::from),
            ..ServeConfig::default()
        };
        let e = RunningServer::start(student, info, cfg)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("token"), "{e}");
    }
}

#[test]
fn a_body_that_never_arrives_is_answered_408_at_the_body_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let (student, info) = saved_student(
        dir.path(),
        Limits {
            body_timeout_ms: 300.0,
            ..Limits::default()
        },
    );
    let server = start(student, info);
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(server.addr).unwrap();
    // Announce a body, send a little of it, then go quiet.
    s.write_all(
        b"POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
          Content-Length: 1000\r\nConnection: close\r\n\r\n{\"latent\":",
    )
    .unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    assert!(out.starts_with("HTTP/1.1 408"), "{out}");
    assert!(out.contains("did not arrive within 300 ms"), "{out}");
    // The service still answers others.
    let client = Client::new(&server.url(), Duration::from_secs(60)).unwrap();
    assert_eq!(client.health().unwrap()["status"], "ok");
}

/// The Python client's own tests (standard library only) against the real server on a tiny student,
/// open and token-protected: first from its folder, then installed with pip into a fresh venv
/// (offline: its only build requirement comes from the set-up's cache) and run from elsewhere.
#[test]
fn the_python_client_passes_its_tests_against_the_server() {
    let python = std::env::var("DILLO_PYTHON").unwrap_or_else(|_| "python3".into());
    if std::process::Command::new(&python)
        .arg("--version")
        .output()
        .is_err()
    {
        panic!("no Python at '{python}': set DILLO_PYTHON, or pass --skip python_client");
    }
    let clients = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../clients/python");
    let venv = tempfile::tempdir().unwrap();
    let run = |cmd: &mut std::process::Command| {
        let out = cmd.output().unwrap();
        assert!(
            out.status.success(),
            "{cmd:?}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(std::process::Command::new(&python)
        .args(["-m", "venv"])
        .arg(venv.path()));
    let venv_python = venv.path().join("bin/python");
    // The build backend comes from the set-up's cache (scripts/client-build-requirements.txt).
    let wheels = Path::new(&std::env::var("DILLO_CACHE").unwrap_or_else(|_| {
        panic!("DILLO_CACHE is not set: run through `make test`, or pass --skip python_client")
    }))
    .join("wheels");
    // From a copy: building in place would leave build/ and *.egg-info in the source folder.
    let source = tempfile::tempdir().unwrap();
    for f in ["pyproject.toml", "README.md", "dillo_client.py"] {
        std::fs::copy(clients.join(f), source.path().join(f)).unwrap();
    }
    run(std::process::Command::new(&venv_python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-index",
            "--find-links",
        ])
        .arg(&wheels)
        .arg(source.path()));
    // The installed package, not the source folder: the tests run from a folder without it.
    let elsewhere = tempfile::tempdir().unwrap();
    for f in ["test_client.py", "example_loop.py"] {
        std::fs::copy(clients.join(f), elsewhere.path().join(f)).unwrap();
    }
    for (token, py, dir) in [
        (None, Path::new(&python), clients.as_path()),
        (
            Some("py-client-token"),
            Path::new(&python),
            clients.as_path(),
        ),
        (
            Some("py-client-token"),
            venv_python.as_path(),
            elsewhere.path(),
        ),
    ] {
        let dir_ = tempfile::tempdir().unwrap();
        let (student, info) = saved_student(dir_.path(), Limits::default());
        let cfg = ServeConfig {
            addr: "127.0.0.1:0".parse().unwrap(),
            token: token.map(String::from),
            ..ServeConfig::default()
        };
        let server = RunningServer::start(student, info, cfg).unwrap();
        let mut cmd = std::process::Command::new(py);
        cmd.args(["-m", "unittest", "-v", "test_client"])
            .current_dir(dir)
            .env("DILLO_SERVE_URL", server.url())
            .env_remove("DILLO_SERVE_TOKEN")
            .env_remove("PYTHONPATH");
        if let Some(t) = token {
            cmd.env("DILLO_SERVE_TOKEN", t);
        }
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "token {token:?}, {py:?}: {stderr}");
        assert!(
            stderr.contains("Ran 10 tests") && stderr.contains("OK"),
            "{stderr}"
        );
        assert!(!stderr.contains("skipped"), "{stderr}");
        if py == venv_python {
            let check = std::process::Command::new(py)
                .args(["-c", "import dillo_client; print(dillo_client.__file__)"])
                .current_dir(dir)
                .output()
                .unwrap();
            let at = String::from_utf8_lossy(&check.stdout);
            assert!(at.contains("site-packages"), "imported from {at}");
        }
    }
}

/// Every `example_loop.py` line of the docs and the README runs as written (its URL pointed at a
/// real server on a tiny student) and reaches its summary line.
#[test]
fn the_docs_client_examples_run_as_written() {
    let python = std::env::var("DILLO_PYTHON").unwrap_or_else(|_| "python3".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let dir = tempfile::tempdir().unwrap();
    let (student, info) = saved_student(dir.path(), Limits::default());
    let server = start(student, info);
    let mut ran = 0;
    for doc in ["docs/serve.md", "README.md", "clients/python/README.md"] {
        let text = std::fs::read_to_string(root.join(doc)).unwrap();
        for line in text.lines() {
            let Some(cmd) = line
                .trim()
                .strip_prefix("python3 clients/python/example_loop.py")
            else {
                continue;
            };
            let cmd = cmd.split('#').next().unwrap();
            let args: Vec<String> = cmd
                .split_whitespace()
                .map(|a| {
                    if a.starts_with("http://127.0.0.1:") {
                        server.url()
                    } else {
                        a.to_string()
                    }
                })
                .collect();
            let out = std::process::Command::new(&python)
                .arg(root.join("clients/python/example_loop.py"))
                .args(&args)
                .env("PYTHONPATH", root.join("clients/python"))
                .output()
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success() && stdout.contains(" decisions: "),
                "{doc}: {line}\n{stdout}{}",
                String::from_utf8_lossy(&out.stderr)
            );
            ran += 1;
        }
    }
    assert!(ran >= 2, "the docs hold {ran} example lines");
}
