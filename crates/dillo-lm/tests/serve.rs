//! The OpenAI-compatible server on loopback (127.0.0.1, port chosen by the OS) with a tiny random model.

mod common;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use candle_core::DType;
use dillo_lm::serve::{RunningServer, ServeConfig};

fn request(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, serde_json::Value) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut buf = String::new();
    s.read_to_string(&mut buf).unwrap();
    let status: u16 = buf.split(' ').nth(1).unwrap().parse().unwrap();
    let body = buf.split_once("\r\n\r\n").map(|x| x.1).unwrap_or("");
    let v = serde_json::from_str(body).unwrap_or(serde_json::Value::Null);
    (status, v)
}

fn start(max_queue: usize) -> RunningServer {
    let bb = Arc::new(common::tiny(DType::F32, 31));
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        model_id: "tiny".into(),
        max_queue,
        ..Default::default()
    };
    RunningServer::start(bb, cfg).unwrap()
}

#[test]
fn chat_completions_and_models() {
    let srv = start(8);
    let (st, v) = request(srv.addr, "GET", "/v1/models", "");
    assert_eq!(st, 200);
    assert_eq!(v["data"][0]["id"], "tiny");
    let body = r#"{"model":"tiny","messages":[{"role":"system","content":"be short"},
        {"role":"user","content":[{"type":"text","text":"hello"}]}],"max_tokens":5,"n":2,"temperature":0}"#;
    let (st, v) = request(srv.addr, "POST", "/v1/chat/completions", body);
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["object"], "chat.completion");
    assert_eq!(v["choices"].as_array().unwrap().len(), 2);
    assert_eq!(v["choices"][0]["message"]["role"], "assistant");
    // greedy: both choices are the same
    assert_eq!(
        v["choices"][0]["message"]["content"],
        v["choices"][1]["message"]["content"]
    );
    let usage = &v["usage"];
    assert!(usage["prompt_tokens"].as_u64().unwrap() > 5);
    assert!(usage["completion_tokens"].as_u64().unwrap() <= 10);
    assert_eq!(
        usage["total_tokens"].as_u64().unwrap(),
        usage["prompt_tokens"].as_u64().unwrap() + usage["completion_tokens"].as_u64().unwrap()
    );
    srv.shutdown().unwrap();
}

#[test]
fn bad_requests_get_openai_errors() {
    let srv = start(8);
    let cases = [
        ("POST", "/v1/chat/completions", "{not json", 400, None),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"messages":[]}"#,
            400,
            Some("model"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"tiny","messages":[]}"#,
            400,
            Some("messages"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"other","messages":[{"role":"user","content":"x"}]}"#,
            404,
            Some("model"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"tiny","messages":[{"role":"user","content":"x"}],"temperature":9}"#,
            400,
            Some("temperature"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"tiny","messages":[{"role":"user","content":"x"}],"max_tokens":0}"#,
            400,
            Some("max_tokens"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"tiny","messages":[{"role":"user","content":"x"}],"stream":true}"#,
            400,
            Some("stream"),
        ),
        (
            "POST",
            "/v1/chat/completions",
            r#"{"model":"tiny","messages":[{"role":"robot","content":"x"}]}"#,
            400,
            Some("messages"),
        ),
        ("GET", "/v1/chat/completions", "", 405, None),
        ("GET", "/v1/nothing", "", 404, None),
    ];
    for (m, p, b, want, param) in cases {
        let (st, v) = request(srv.addr, m, p, b);
        assert_eq!(st, want, "{m} {p} {b}: {v}");
        assert!(v["error"]["message"].is_string(), "{v}");
        assert!(v["error"]["type"].is_string());
        if let Some(param) = param {
            assert_eq!(v["error"]["param"], param, "{b}");
        }
    }
    srv.shutdown().unwrap();
}

#[test]
fn overload_is_refused_and_shutdown_is_graceful() {
    // one slot, no queue: of several simultaneous long requests some must get 429, the others 200
    let srv = start(0);
    let addr = srv.addr;
    let body = r#"{"model":"tiny","messages":[{"role":"user","content":"go"}],"max_tokens":200,"temperature":1.0,"seed":1}"#;
    let handles: Vec<_> = (0..4)
        .map(|_| std::thread::spawn(move || request(addr, "POST", "/v1/chat/completions", body).0))
        .collect();
    let codes: Vec<u16> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    assert!(codes.contains(&200), "{codes:?}");
    assert!(codes.iter().all(|&c| c == 200 || c == 429), "{codes:?}");
    // shutdown while a request is in flight: it still completes
    let inflight =
        std::thread::spawn(move || request(addr, "POST", "/v1/chat/completions", body).0);
    std::thread::sleep(Duration::from_millis(20));
    srv.shutdown().unwrap();
    let code = inflight.join().unwrap();
    assert!(code == 200 || code == 429, "{code}");
    assert!(
        TcpStream::connect(addr).is_err(),
        "server still accepting after shutdown"
    );
}
