//! A small blocking client of the service (the Rust twin of `clients/python/dillo_client.py`).
use std::time::Duration;

use serde_json::{json, Value};

use crate::api::{EvaluateResponse, ServiceInfo};
use crate::{Result, ServeError};

/// A blocking client (safe to share between threads).
pub struct Client {
    base: String,
    agent: ureq::Agent,
    /// `Authorization` header value, when the service wants a bearer token.
    auth: Option<String>,
}

/// The body of an evaluate request: `options` may be `Value::Null` for the service's defaults.
pub fn evaluate_body(
    task: Option<&str>,
    latent: &[f32],
    candidates: &[Vec<f32>],
    options: Value,
) -> Value {
    let mut body = json!({"latent": latent, "candidates": candidates});
    if let Some(t) = task {
        body["task"] = json!(t);
    }
    if !options.is_null() {
        body["options"] = options;
    }
    body
}

impl Client {
    /// A client of the service at `base_url` (e.g. `http://127.0.0.1:8090`), giving up on a request
    /// after `timeout`.
    pub fn new(base_url: &str, timeout: Duration) -> Result<Self> {
        if !base_url.starts_with("http://") && !base_url.starts_with("https://") {
            return Err(ServeError::Invalid(format!(
                "base URL '{base_url}' must start with http:// or https://"
            )));
        }
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(timeout))
            .http_status_as_error(false)
            .build()
            .into();
        Ok(Client {
            base: base_url.trim_end_matches('/').to_string(),
            agent,
            auth: None,
        })
    }

    /// Send `Authorization: Bearer TOKEN` with every request (a service started with a token).
    pub fn with_token(mut self, token: &str) -> Self {
        self.auth = Some(format!("Bearer {token}"));
        self
    }

    fn answer(
        &self,
        url: &str,
        resp: std::result::Result<ureq::http::Response<ureq::Body>, ureq::Error>,
    ) -> Result<Value> {
        let mut resp = resp.map_err(|e| ServeError::Transport {
            url: url.to_string(),
            message: e.to_string(),
        })?;
        let status = resp.status().as_u16();
        let text = resp
            .body_mut()
            .read_to_string()
            .map_err(|e| ServeError::Transport {
                url: url.to_string(),
                message: format!("reading the answer: {e}"),
            })?;
        let v: Value = serde_json::from_str(&text).map_err(|e| ServeError::Transport {
            url: url.to_string(),
            message: format!("the answer is not JSON ({e})"),
        })?;
        if status >= 400 {
            return Err(ServeError::Http {
                status,
                message: v["error"]["message"].as_str().unwrap_or(&text).to_string(),
            });
        }
        Ok(v)
    }

    fn get(&self, path: &str) -> Result<Value> {
        let url = format!("{}{path}", self.base);
        let mut req = self.agent.get(&url);
        if let Some(a) = &self.auth {
            req = req.header("Authorization", a);
        }
        let r = req.call();
        self.answer(&url, r)
    }

    /// `GET /v1/health`.
    pub fn health(&self) -> Result<Value> {
        self.get("/v1/health")
    }

    /// `GET /v1/info`.
    pub fn info(&self) -> Result<ServiceInfo> {
        let v = self.get("/v1/info")?;
        serde_json::from_value(v).map_err(|e| ServeError::Invalid(format!("/v1/info: {e}")))
    }

    /// `POST /v1/evaluate` with a body from [`evaluate_body`].
    pub fn evaluate(&self, body: &Value) -> Result<EvaluateResponse> {
        let url = format!("{}/v1/evaluate", self.base);
        let mut req = self
            .agent
            .post(&url)
            .header("Content-Type", "application/json");
        if let Some(a) = &self.auth {
            req = req.header("Authorization", a);
        }
        let r = req.send_json(body);
        let v = self.answer(&url, r)?;
        serde_json::from_value(v).map_err(|e| ServeError::Invalid(format!("/v1/evaluate: {e}")))
    }
}
