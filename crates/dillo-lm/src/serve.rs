//! An OpenAI-compatible HTTP server backed by a [`Backbone`]: `GET /v1/models` and
//! `POST /v1/chat/completions` (non-streaming). Bad requests get OpenAI-style JSON errors
//! (`{"error": {"message", "type", "param", "code"}}`); at most `max_concurrency` generations run at once and
//! at most `max_queue` more wait (beyond that: 429); shutdown is graceful (in-flight requests finish).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};
use tokio::sync::Semaphore;

use crate::chat::{apply_chat_template, ChatMessage};
use crate::error::{LmError, Result};
use crate::generate::{generate_from_ids, GenerationConfig};
use crate::model::Backbone;

/// Server settings (defaults: 127.0.0.1:8089, 1 concurrent generation, 8 queued, 128 max tokens, at most
/// 512 new tokens per request, n <= 8).
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Listen address.
    pub addr: SocketAddr,
    /// Model id reported by `/v1/models` and accepted in requests (`"default"` is accepted too).
    pub model_id: String,
    /// Generations running at the same time (default 1: the CPU is the limit).
    pub max_concurrency: usize,
    /// Requests allowed to wait for a slot (default 8); more get HTTP 429.
    pub max_queue: usize,
    /// `max_tokens` when the request gives none (default 128).
    pub default_max_tokens: usize,
    /// Upper bound of `max_tokens` (default 512).
    pub max_tokens_limit: usize,
    /// Upper bound of `n` (default 8).
    pub max_n: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            addr: "127.0.0.1:8089".parse().unwrap(),
            model_id: "gemma-3-270m".into(),
            max_concurrency: 1,
            max_queue: 8,
            default_max_tokens: 128,
            max_tokens_limit: 512,
            max_n: 8,
        }
    }
}

struct AppState {
    bb: Arc<Backbone>,
    cfg: ServeConfig,
    queue: Semaphore,
    workers: Semaphore,
}

/// An OpenAI-style error response.
fn error(
    status: StatusCode,
    kind: &str,
    message: impl Into<String>,
    param: Option<&str>,
) -> Response {
    let body = json!({"error": {"message": message.into(), "type": kind, "param": param,
        "code": status.canonical_reason().map(|s| s.to_lowercase().replace(' ', "_"))}});
    (status, Json(body)).into_response()
}

fn bad(message: impl Into<String>, param: Option<&str>) -> Response {
    error(
        StatusCode::BAD_REQUEST,
        "invalid_request_error",
        message,
        param,
    )
}

/// The router (exposed for embedding into other servers).
pub fn router(bb: Arc<Backbone>, cfg: ServeConfig) -> Router {
    let state = Arc::new(AppState {
        queue: Semaphore::new(cfg.max_concurrency.max(1) + cfg.max_queue),
        workers: Semaphore::new(cfg.max_concurrency.max(1)),
        bb,
        cfg,
    });
    Router::new()
        .route("/v1/models", get(models).fallback(method_not_allowed))
        .route(
            "/v1/chat/completions",
            post(chat_completions).fallback(method_not_allowed),
        )
        .fallback(not_found)
        .with_state(state)
}

async fn not_found() -> Response {
    error(
        StatusCode::NOT_FOUND,
        "invalid_request_error",
        "unknown endpoint (this server has /v1/models and /v1/chat/completions)",
        None,
    )
}

async fn method_not_allowed() -> Response {
    error(
        StatusCode::METHOD_NOT_ALLOWED,
        "invalid_request_error",
        "method not allowed on this endpoint",
        None,
    )
}

async fn models(State(st): State<Arc<AppState>>) -> Response {
    Json(json!({"object": "list", "data": [
        {"id": st.cfg.model_id, "object": "model", "created": 0, "owned_by": "dillo"}]}))
    .into_response()
}

/// A parsed chat request.
struct ChatRequest {
    messages: Vec<ChatMessage>,
    gen: GenerationConfig,
    n: usize,
    stop: Vec<String>,
}

fn parse_request(st: &AppState, body: &[u8]) -> std::result::Result<ChatRequest, Response> {
    let v: Value = serde_json::from_slice(body)
        .map_err(|e| bad(format!("request body is not valid JSON: {e}"), None))?;
    let obj = v
        .as_object()
        .ok_or_else(|| bad("request body must be a JSON object", None))?;
    match obj.get("model") {
        Some(Value::String(m)) if m == &st.cfg.model_id || m == "default" => {}
        Some(Value::String(m)) => {
            return Err(error(
                StatusCode::NOT_FOUND,
                "invalid_request_error",
                format!(
                    "the model `{m}` does not exist (this server has `{}`)",
                    st.cfg.model_id
                ),
                Some("model"),
            ))
        }
        Some(_) => return Err(bad("`model` must be a string", Some("model"))),
        None => return Err(bad("you must provide a model parameter", Some("model"))),
    }
    if obj.get("stream").and_then(|s| s.as_bool()).unwrap_or(false) {
        return Err(bad(
            "streaming is not supported by this server",
            Some("stream"),
        ));
    }
    let msgs = obj
        .get("messages")
        .and_then(|m| m.as_array())
        .ok_or_else(|| bad("`messages` must be an array", Some("messages")))?;
    if msgs.is_empty() {
        return Err(bad("`messages` must not be empty", Some("messages")));
    }
    let mut messages = Vec::new();
    for m in msgs {
        let role = m
            .get("role")
            .and_then(|r| r.as_str())
            .ok_or_else(|| bad("each message needs a string `role`", Some("messages")))?;
        if !matches!(role, "system" | "user" | "assistant" | "developer") {
            return Err(bad(format!("unsupported role `{role}`"), Some("messages")));
        }
        let content = match m.get("content") {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Array(parts)) => {
                let mut s = String::new();
                for p in parts {
                    match (
                        p.get("type").and_then(|t| t.as_str()),
                        p.get("text").and_then(|t| t.as_str()),
                    ) {
                        (Some("text"), Some(t)) => s.push_str(t),
                        _ => {
                            return Err(bad(
                                "only text content parts are supported",
                                Some("messages"),
                            ))
                        }
                    }
                }
                s
            }
            _ => {
                return Err(bad(
                    "each message needs a string `content`",
                    Some("messages"),
                ))
            }
        };
        let role = if role == "developer" { "system" } else { role };
        messages.push(ChatMessage::new(role, &content));
    }
    let num = |k: &str| obj.get(k).filter(|x| !x.is_null());
    let mut gen = GenerationConfig {
        max_new_tokens: st.cfg.default_max_tokens,
        ..Default::default()
    };
    for key in ["max_tokens", "max_completion_tokens"] {
        if let Some(x) = num(key) {
            let m = x
                .as_u64()
                .filter(|&m| m >= 1)
                .ok_or_else(|| bad(format!("`{key}` must be a positive integer"), Some(key)))?;
            if m as usize > st.cfg.max_tokens_limit {
                return Err(bad(
                    format!("`{key}` is at most {}", st.cfg.max_tokens_limit),
                    Some(key),
                ));
            }
            gen.max_new_tokens = m as usize;
        }
    }
    if let Some(x) = num("temperature") {
        let t = x
            .as_f64()
            .filter(|t| (0.0..=2.0).contains(t))
            .ok_or_else(|| {
                bad(
                    "`temperature` must be a number in [0, 2]",
                    Some("temperature"),
                )
            })?;
        gen.temperature = t;
    }
    if let Some(x) = num("top_p") {
        gen.top_p = x
            .as_f64()
            .filter(|t| *t > 0.0 && *t <= 1.0)
            .ok_or_else(|| bad("`top_p` must be a number in (0, 1]", Some("top_p")))?;
    }
    if let Some(x) = num("seed") {
        gen.seed =
            x.as_i64()
                .ok_or_else(|| bad("`seed` must be an integer", Some("seed")))? as u64;
    }
    if let Some(x) = num("repetition_penalty") {
        gen.repetition_penalty = x.as_f64().filter(|t| *t > 0.0).ok_or_else(|| {
            bad(
                "`repetition_penalty` must be positive",
                Some("repetition_penalty"),
            )
        })?;
    }
    if let Some(x) = num("no_repeat_ngram_size") {
        gen.no_repeat_ngram_size = x.as_u64().ok_or_else(|| {
            bad(
                "`no_repeat_ngram_size` must be an integer",
                Some("no_repeat_ngram_size"),
            )
        })? as usize;
    }
    let n = match num("n") {
        Some(x) => x
            .as_u64()
            .filter(|&n| n >= 1 && n as usize <= st.cfg.max_n)
            .ok_or_else(|| {
                bad(
                    format!("`n` must be an integer in [1, {}]", st.cfg.max_n),
                    Some("n"),
                )
            })? as usize,
        None => 1,
    };
    let stop = match num("stop") {
        None => Vec::new(),
        Some(Value::String(s)) => vec![s.clone()],
        Some(Value::Array(a)) if a.len() <= 4 && a.iter().all(|x| x.is_string()) => {
            a.iter().map(|x| x.as_str().unwrap().to_string()).collect()
        }
        Some(_) => {
            return Err(bad(
                "`stop` must be a string or up to 4 strings",
                Some("stop"),
            ))
        }
    };
    Ok(ChatRequest {
        messages,
        gen,
        n,
        stop,
    })
}

async fn chat_completions(State(st): State<Arc<AppState>>, body: Bytes) -> Response {
    let req = match parse_request(&st, &body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    let Ok(_queued) = st.queue.try_acquire() else {
        return error(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limit_error",
            "the server is busy: too many requests are waiting, retry later",
            None,
        );
    };
    let Ok(_slot) = st.workers.acquire().await else {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            "server_error",
            "shutting down",
            None,
        );
    };
    let bb = st.bb.clone();
    let model = st.cfg.model_id.clone();
    let res = tokio::task::spawn_blocking(move || run_chat(&bb, &req)).await;
    match res {
        Ok(Ok((choices, prompt_tokens, completion_tokens))) => {
            let created = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            let choices: Vec<Value> = choices
                .into_iter()
                .enumerate()
                .map(|(i, (text, finish))| {
                    json!({"index": i, "message": {"role": "assistant", "content": text},
                        "logprobs": null, "finish_reason": finish})
                })
                .collect();
            Json(json!({
                "id": format!("chatcmpl-{created:x}{:04x}", rand::random::<u16>()),
                "object": "chat.completion",
                "created": created,
                "model": model,
                "choices": choices,
                "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
                    "total_tokens": prompt_tokens + completion_tokens}
            }))
            .into_response()
        }
        Ok(Err(e)) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            "server_error",
            e.to_string(),
            None,
        ),
        Err(e) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            "server_error",
            e.to_string(),
            None,
        ),
    }
}

type Choices = (Vec<(String, &'static str)>, usize, usize);

fn run_chat(bb: &Backbone, req: &ChatRequest) -> Result<Choices> {
    let prompt = apply_chat_template(&req.messages, true)?;
    let ids = bb.tokenizer().encode(&prompt, false);
    let max_ctx = bb.config().max_position_embeddings;
    if ids.len() + req.gen.max_new_tokens > max_ctx {
        return Err(LmError::Invalid(format!(
            "prompt of {} tokens plus {} new tokens exceeds the context of {max_ctx}",
            ids.len(),
            req.gen.max_new_tokens
        )));
    }
    let out = generate_from_ids(bb, &ids, req.n, None, &req.gen)?;
    let mut completion = 0;
    let mut choices = Vec::new();
    for (toks, stopped) in out.tokens.iter().zip(&out.stopped) {
        completion += toks.len();
        let mut text = bb.tokenizer().decode(toks, true);
        let mut finish = if *stopped { "stop" } else { "length" };
        if let Some(cut) = req.stop.iter().filter_map(|s| text.find(s.as_str())).min() {
            text.truncate(cut);
            finish = "stop";
        }
        choices.push((text, finish));
    }
    Ok((choices, ids.len(), completion))
}

/// Serves until `shutdown` resolves, then finishes in-flight requests and returns. `on_bound` receives the
/// bound address (useful with port 0).
pub async fn serve(
    bb: Arc<Backbone>,
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<()> {
    let addr = cfg.addr;
    dillo_http::serve(addr, move || router(bb, cfg), shutdown, on_bound)
        .await
        .map_err(|e| LmError::io(addr.to_string(), e))
}

/// A server running on its own thread (own tokio runtime); [`RunningServer::shutdown`] stops it
/// gracefully, and so does dropping it.
pub struct RunningServer {
    /// The bound address.
    pub addr: SocketAddr,
    inner: dillo_http::BackgroundServer,
}

impl RunningServer {
    /// Starts serving in the background and returns once the socket is bound.
    pub fn start(bb: Arc<Backbone>, cfg: ServeConfig) -> Result<Self> {
        let addr = cfg.addr;
        let inner = dillo_http::BackgroundServer::start(addr, move || router(bb, cfg))
            .map_err(|e| LmError::Invalid(format!("server failed to start: {e}")))?;
        Ok(RunningServer {
            addr: inner.addr,
            inner,
        })
    }

    /// Stops accepting connections, waits for in-flight requests, and joins the thread.
    pub fn shutdown(self) -> Result<()> {
        self.inner
            .shutdown()
            .map_err(|e| LmError::io("server thread", e))
    }
}

/// Serves on a fresh tokio runtime until Ctrl-C (SIGINT) or SIGTERM, then shuts down gracefully.
pub fn serve_blocking(
    bb: Arc<Backbone>,
    cfg: ServeConfig,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<()> {
    let addr = cfg.addr;
    dillo_http::serve_until_signal(addr, move || router(bb, cfg), on_bound)
        .map_err(|e| LmError::io(addr.to_string(), e))
}
