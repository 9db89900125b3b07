//! # dillo-openai
//!
//! A blocking client for any OpenAI-compatible `/v1/chat/completions` server (vLLM, llama.cpp,
//! `dillo lm serve`, a hosted API), shared by the OpenAI-compatible teacher and the LLM judge.
//!
//! - Every answer is cached on disk under `cache_dir/<2 hex>/<sha256>.json`, keyed by the SHA-256 of
//!   the request body (model, messages, sampling settings), the base URL and the attempt number, so a
//!   rerun (or a killed run that restarts) never pays twice.
//! - Network errors, HTTP 429 and 5xx are retried with exponential backoff; other 4xx (bad model
//!   name, bad key) fail at once; a caller-supplied `accept` check can reject answers and have them
//!   retried too.
//! - [`parallel_map`] runs calls with bounded concurrency, in order.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

/// Settings of a [`ChatClient`].
#[derive(Debug, Clone, PartialEq)]
pub struct ClientConfig {
    /// Base URL up to and including `/v1`, e.g. `http://127.0.0.1:8080/v1`.
    pub base_url: String,
    /// Model name sent with each request.
    pub model: String,
    /// Environment variable holding the API key; unset or empty sends no Authorization header.
    /// Default `OPENAI_API_KEY`.
    pub api_key_env: String,
    /// Per-request timeout. Default 60 s.
    pub timeout: Duration,
    /// Attempts per request. Default 3.
    pub attempts: u32,
    /// Wait before the first retry, doubled each time. Default 5 s.
    pub backoff: Duration,
    /// Folder of the response cache; `None` disables caching. Default `.cache/dillo/openai`.
    pub cache_dir: Option<PathBuf>,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            base_url: "http://127.0.0.1:8080/v1".into(),
            model: "default".into(),
            api_key_env: "OPENAI_API_KEY".into(),
            timeout: Duration::from_secs(60),
            attempts: 3,
            backoff: Duration::from_secs(5),
            cache_dir: Some(PathBuf::from(".cache/dillo/openai")),
        }
    }
}

/// Errors of the client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Bad settings (URL scheme, zero attempts).
    #[error("{0}")]
    Config(String),
    /// The server refused the request in a way retrying cannot fix (HTTP 4xx other than 429).
    #[error("server {url}: {message}")]
    Fatal {
        /// The base URL.
        url: String,
        /// What the server said.
        message: String,
    },
    /// Every attempt failed without an answer: network errors, timeouts, 429 or 5xx.
    #[error("server {url} did not answer after {attempts} attempts: {message}")]
    Unreachable {
        /// The base URL.
        url: String,
        /// Attempts made.
        attempts: u32,
        /// The last failure.
        message: String,
    },
    /// The server answered, but `accept` rejected every answer.
    #[error("unusable answer after {attempts} attempts: {message}")]
    BadAnswer {
        /// Attempts made.
        attempts: u32,
        /// Why the last answer was rejected.
        message: String,
        /// The last answer's text.
        content: String,
    },
    /// Cache I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// An accepted answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Completion<T> {
    /// What `accept` made of the answer.
    pub value: T,
    /// The answer's text.
    pub content: String,
    /// 1-based number of the attempt that produced it.
    pub attempts: u32,
    /// Served from the disk cache.
    pub cached: bool,
}

/// Why one attempt failed.
enum Failure {
    /// Worth retrying (network, 429, 5xx, an answer without content).
    Retry(String),
    /// Not worth retrying.
    Fatal(String),
}

/// A blocking OpenAI-compatible chat-completions client (safe to share between threads).
pub struct ChatClient {
    config: ClientConfig,
    agent: ureq::Agent,
    api_key: Option<String>,
    requests: AtomicUsize,
    cache_hits: AtomicUsize,
}

impl ChatClient {
    /// A client with the given settings (reads the API key from its variable now).
    pub fn new(config: ClientConfig) -> Result<Self, ClientError> {
        if !(config.base_url.starts_with("http://") || config.base_url.starts_with("https://")) {
            return Err(ClientError::Config(format!(
                "base URL '{}' must start with http:// or https://",
                config.base_url
            )));
        }
        if config.attempts == 0 {
            return Err(ClientError::Config("attempts must be at least 1".into()));
        }
        let api_key = std::env::var(&config.api_key_env)
            .ok()
            .filter(|k| !k.is_empty());
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(config.timeout))
            .http_status_as_error(false)
            .build()
            .into();
        Ok(Self {
            config,
            agent,
            api_key,
            requests: AtomicUsize::new(0),
            cache_hits: AtomicUsize::new(0),
        })
    }

    /// The settings.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// Requests sent to the server and answers served from the cache so far.
    pub fn counters(&self) -> (usize, usize) {
        (
            self.requests.load(Ordering::Relaxed),
            self.cache_hits.load(Ordering::Relaxed),
        )
    }

    /// The body of a one-message (user) request with the configured model.
    pub fn user_request(&self, prompt: &str, temperature: f64, max_tokens: u32) -> Value {
        json!({
            "model": self.config.model,
            "messages": [{"role": "user", "content": prompt}],
            "temperature": temperature,
            "max_tokens": max_tokens,
        })
    }

    /// [`ChatClient::user_request`] with JPEG images after the text, as base64 `data:` URLs in
    /// OpenAI's `image_url` content parts (what vision servers such as vLLM and llama.cpp accept).
    pub fn user_request_with_images(
        &self,
        prompt: &str,
        jpegs: &[Vec<u8>],
        temperature: f64,
        max_tokens: u32,
    ) -> Value {
        use base64::Engine;
        let mut content = vec![json!({"type": "text", "text": prompt})];
        for j in jpegs {
            let b64 = base64::engine::general_purpose::STANDARD.encode(j);
            content.push(json!({"type": "image_url",
                "image_url": {"url": format!("data:image/jpeg;base64,{b64}")}}));
        }
        json!({
            "model": self.config.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": temperature,
            "max_tokens": max_tokens,
        })
    }

    /// Where the answer to `body` at `attempt` (0-based) is cached, if caching is on.
    pub fn cache_path(&self, body: &Value, attempt: u32) -> Option<PathBuf> {
        let dir = self.config.cache_dir.as_ref()?;
        let mut h = Sha256::new();
        h.update(body.to_string().as_bytes());
        h.update(self.config.base_url.as_bytes());
        h.update(attempt.to_le_bytes());
        let key = format!("{:x}", h.finalize());
        Some(dir.join(&key[..2]).join(format!("{key}.json")))
    }

    /// The cached answer to `body` at `attempt`, if any.
    pub fn cached(&self, body: &Value, attempt: u32) -> Option<String> {
        let text = std::fs::read_to_string(self.cache_path(body, attempt)?).ok()?;
        let content = serde_json::from_str::<Value>(&text).ok()?["content"]
            .as_str()?
            .to_string();
        self.cache_hits.fetch_add(1, Ordering::Relaxed);
        Some(content)
    }

    fn send(&self, body: &Value) -> Result<String, Failure> {
        let url = format!(
            "{}/chat/completions",
            self.config.base_url.trim_end_matches('/')
        );
        let mut req = self
            .agent
            .post(&url)
            .header("Content-Type", "application/json");
        if let Some(key) = &self.api_key {
            req = req.header("Authorization", format!("Bearer {key}"));
        }
        self.requests.fetch_add(1, Ordering::Relaxed);
        let mut resp = req
            .send_json(body)
            .map_err(|e| Failure::Retry(format!("request failed: {e}")))?;
        let status = resp.status().as_u16();
        let text = resp
            .body_mut()
            .read_to_string()
            .map_err(|e| Failure::Retry(format!("reading the answer: {e}")))?;
        if status == 429 || status >= 500 {
            return Err(Failure::Retry(format!(
                "HTTP {status}: {}",
                truncate(&text)
            )));
        }
        if status >= 400 {
            return Err(Failure::Fatal(format!(
                "HTTP {status}: {}",
                truncate(&text)
            )));
        }
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            Failure::Retry(format!("answer is not JSON ({e}): {}", truncate(&text)))
        })?;
        v["choices"][0]["message"]["content"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| {
                Failure::Retry(format!(
                    "no choices[0].message.content in {}",
                    truncate(&text)
                ))
            })
    }

    fn cached_or_send(&self, body: &Value, attempt: u32) -> Result<(String, bool), Failure> {
        if let Some(content) = self.cached(body, attempt) {
            return Ok((content, true));
        }
        let content = self.send(body)?;
        if let Some(path) = self.cache_path(body, attempt) {
            write_cache(&path, &content).map_err(Failure::Fatal)?;
        }
        Ok((content, false))
    }

    /// Sends `body` (retrying failures with backoff) until `accept` takes an answer. A usable answer
    /// cached by an earlier run, whichever attempt produced it, is returned without a request.
    pub fn complete<T>(
        &self,
        body: &Value,
        accept: impl Fn(&str) -> Result<T, String>,
    ) -> Result<Completion<T>, ClientError> {
        for attempt in 0..self.config.attempts {
            if let Some(content) = self.cached(body, attempt) {
                if let Ok(value) = accept(&content) {
                    return Ok(Completion {
                        value,
                        content,
                        attempts: attempt + 1,
                        cached: true,
                    });
                }
            }
        }
        let mut last_error = String::new();
        let mut last_answer: Option<String> = None;
        for attempt in 0..self.config.attempts {
            if attempt > 0 {
                std::thread::sleep(self.config.backoff * 2u32.pow(attempt - 1));
            }
            match self.cached_or_send(body, attempt) {
                Ok((content, cached)) => match accept(&content) {
                    Ok(value) => {
                        return Ok(Completion {
                            value,
                            content,
                            attempts: attempt + 1,
                            cached,
                        })
                    }
                    Err(e) => {
                        last_error = format!("{e} in answer '{}'", truncate(&content));
                        last_answer = Some(content);
                    }
                },
                Err(Failure::Retry(e)) => last_error = e,
                Err(Failure::Fatal(e)) => {
                    return Err(ClientError::Fatal {
                        url: self.config.base_url.clone(),
                        message: e,
                    })
                }
            }
        }
        Err(match last_answer {
            Some(content) => ClientError::BadAnswer {
                attempts: self.config.attempts,
                message: last_error,
                content,
            },
            None => ClientError::Unreachable {
                url: self.config.base_url.clone(),
                attempts: self.config.attempts,
                message: last_error,
            },
        })
    }

    /// [`ChatClient::complete`] that accepts any answer: only transport failures are retried.
    pub fn complete_text(&self, body: &Value) -> Result<Completion<()>, ClientError> {
        self.complete(body, |_| Ok(()))
    }
}

/// At most 300 characters of `s`.
pub fn truncate(s: &str) -> String {
    s.chars().take(300).collect()
}

fn write_cache(path: &Path, content: &str) -> Result<(), String> {
    let dir = path.parent().expect("cache path has a folder");
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let tmp = path.with_extension(format!(
        "tmp.{}.{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let body = json!({ "content": content }).to_string();
    std::fs::write(&tmp, body).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Applies `f` to every item with at most `concurrency` threads; results come back in input order.
/// `on_done` is called (from the worker threads, serialized) after each item with the count so far.
pub fn parallel_map<I: Sync, R: Send>(
    items: &[I],
    concurrency: usize,
    f: impl Fn(&I) -> R + Sync,
    on_done: impl Fn(usize) + Sync,
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let done = Mutex::new(0usize);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..concurrency.max(1).min(items.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                results.lock().expect("no panics while holding the lock")[i] = Some(r);
                let mut d = done.lock().expect("no panics while holding the lock");
                *d += 1;
                on_done(*d);
            });
        }
    });
    results
        .into_inner()
        .expect("threads joined")
        .into_iter()
        .map(|r| r.expect("every index was processed"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_refused() {
        assert!(ChatClient::new(ClientConfig {
            base_url: "localhost:1".into(),
            ..ClientConfig::default()
        })
        .is_err());
        assert!(ChatClient::new(ClientConfig {
            attempts: 0,
            ..ClientConfig::default()
        })
        .is_err());
    }

    #[test]
    fn cache_keys_depend_on_body_and_attempt() {
        let c = ChatClient::new(ClientConfig::default()).unwrap();
        let a = c.user_request("hi", 0.0, 8);
        let b = c.user_request("ho", 0.0, 8);
        assert_ne!(c.cache_path(&a, 0), c.cache_path(&b, 0));
        assert_ne!(c.cache_path(&a, 0), c.cache_path(&a, 1));
        assert_eq!(c.cache_path(&a, 0), c.cache_path(&a, 0));
        let off = ChatClient::new(ClientConfig {
            cache_dir: None,
            ..ClientConfig::default()
        })
        .unwrap();
        assert!(off.cache_path(&a, 0).is_none());
    }

    #[test]
    fn parallel_map_keeps_order() {
        let items: Vec<u32> = (0..50).collect();
        let out = parallel_map(&items, 4, |x| x * 2, |_| {});
        assert_eq!(out, items.iter().map(|x| x * 2).collect::<Vec<_>>());
    }

    #[test]
    fn unreachable_server_is_a_clear_error() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let c = ChatClient::new(ClientConfig {
            base_url: format!("http://127.0.0.1:{port}/v1"),
            attempts: 2,
            backoff: Duration::from_millis(1),
            cache_dir: None,
            ..ClientConfig::default()
        })
        .unwrap();
        let err = c.complete_text(&c.user_request("x", 0.0, 4)).unwrap_err();
        assert!(matches!(err, ClientError::Unreachable { attempts: 2, .. }));
        let msg = err.to_string();
        assert!(
            msg.contains("did not answer after 2 attempts") && msg.contains("request failed"),
            "{msg}"
        );
    }
}
