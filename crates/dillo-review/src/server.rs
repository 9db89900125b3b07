//! The page's HTTP routes. Everything served is either embedded in the binary (the page, its
//! script and style) or computed from the catalog by numeric keys: no route maps a request path to
//! a file, so nothing outside the dataset and run folders given at start can be read.
use std::sync::Arc;

use axum::extract::{Path as UrlPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;

use crate::catalog::Catalog;
use crate::frames::{FrameKey, FrameService};
use crate::study::{RatingInput, Study};

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const APP_CSS: &str = include_str!("assets/app.css");

/// The cookie that carries the token after `/?token=...`.
pub const TOKEN_COOKIE: &str = "dillo_review_token";

/// The state every route shares.
pub struct ReviewState {
    pub catalog: Arc<Catalog>,
    pub frames: FrameService,
    pub study: Option<Study>,
    pub token: Option<String>,
    /// Whether the steered-episode view has frames (the run's task and seed were given).
    pub steer_frames: bool,
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(json!({ "error": message.into() }))).into_response()
}

fn not_found(what: impl Into<String>) -> Response {
    error(StatusCode::NOT_FOUND, what)
}

/// The router of the review page.
pub fn router(state: Arc<ReviewState>) -> Router {
    Router::new()
        .route("/", get(index))
        .route(
            "/assets/app.js",
            get(|| async { asset(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/assets/app.css",
            get(|| async { asset(APP_CSS, "text/css; charset=utf-8") }),
        )
        .route("/api/info", get(info))
        .route("/api/episodes", get(episodes))
        .route("/api/step/{episode}/{decision}", get(step))
        .route(
            "/api/frame/step/{episode}/{decision}/{which}",
            get(step_frame),
        )
        .route("/api/steer", get(steer_list))
        .route("/api/steer/{episode}", get(steer_episode))
        .route(
            "/api/frame/steer/{episode}/{decision}/{which}",
            get(steer_frame),
        )
        .route("/api/study/next", get(study_next))
        .route("/api/study/rating", post(study_rate))
        .fallback(|| async { not_found("no such page") })
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

fn asset(body: &'static str, kind: &'static str) -> Response {
    ([(header::CONTENT_TYPE, kind)], body).into_response()
}

fn cookie_token(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == TOKEN_COOKIE)
        .map(|(_, v)| v.to_string())
}

fn query_param(req: &Request, name: &str) -> Option<String> {
    req.uri().query()?.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=')?;
        (k == name).then(|| percent_decode(v))
    })
}

/// Decodes `%XX` escapes and `+` of a query value (invalid escapes are kept as they are).
pub fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < b.len() => {
                match u8::from_str_radix(std::str::from_utf8(&b[i + 1..i + 3]).unwrap_or("zz"), 16)
                {
                    Ok(v) => {
                        out.push(v);
                        i += 2;
                    }
                    Err(_) => out.push(b'%'),
                }
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The token rule (when a token is set) and the headers every answer carries.
async fn guard(
    State(state): State<Arc<ReviewState>>,
    req: Request,
    next: axum::middleware::Next,
) -> Response {
    if let Some(token) = &state.token {
        let bearer = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::to_string);
        let ok = |t: &Option<String>| {
            t.as_deref()
                .is_some_and(|t| dillo_http::same_secret(t.as_bytes(), token.as_bytes()))
        };
        let from_query = (req.uri().path() == "/")
            .then(|| query_param(&req, "token"))
            .flatten();
        if ok(&from_query) {
            // Trade the link's token for a cookie, and drop it from the address bar.
            let mut r = (StatusCode::SEE_OTHER, [(header::LOCATION, "/")]).into_response();
            let cookie = format!("{TOKEN_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/");
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            return r;
        }
        if !ok(&bearer) && !ok(&cookie_token(req.headers())) {
            return error(
                StatusCode::UNAUTHORIZED,
                "missing or wrong token: open the page as /?token=TOKEN, or send `Authorization: Bearer TOKEN`",
            );
        }
    }
    let mut r = next.run(req).await;
    let h = r.headers_mut();
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self'; style-src 'self'; script-src 'self'",
        ),
    );
    h.entry(header::CACHE_CONTROL)
        .or_insert(HeaderValue::from_static("no-store"));
    r
}

async fn index() -> Response {
    asset(INDEX_HTML, "text/html; charset=utf-8")
}

async fn info(State(s): State<Arc<ReviewState>>) -> Response {
    let c = &s.catalog;
    Json(json!({
        "task": c.task(),
        "dataset": c.dataset().root().file_name().map(|n| n.to_string_lossy().into_owned()),
        "decision_steps": c.keys().count(),
        "teacher": c.teacher_name(),
        "methods": c.methods(),
        "steered_episodes": c.steered_episodes().len(),
        "steer_frames": s.steer_frames,
        "study": s.study.as_ref().map(|st| json!({ "items": st.spec().items.len(), "seed": st.spec().config.seed })),
    }))
    .into_response()
}

async fn episodes(State(s): State<Arc<ReviewState>>) -> Response {
    Json(s.catalog.episodes()).into_response()
}

async fn step(
    State(s): State<Arc<ReviewState>>,
    UrlPath((ep, d)): UrlPath<(u64, u32)>,
) -> Response {
    match s.catalog.step_view((ep, d)) {
        Some(v) => Json(v).into_response(),
        None => not_found(format!("no decision step ({ep}, {d})")),
    }
}

async fn jpeg(frames: FrameService, key: FrameKey) -> Response {
    match tokio::task::spawn_blocking(move || frames.frame(key)).await {
        Ok(Ok(bytes)) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg")),
                (
                    header::CACHE_CONTROL,
                    HeaderValue::from_static("private, max-age=3600"),
                ),
            ],
            bytes.as_ref().clone(),
        )
            .into_response(),
        Ok(Err(e)) => error(StatusCode::UNPROCESSABLE_ENTITY, e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn step_frame(
    State(s): State<Arc<ReviewState>>,
    UrlPath((ep, d, which)): UrlPath<(u64, u32, String)>,
) -> Response {
    let after = match which.as_str() {
        "before" => false,
        "after" => true,
        _ => return not_found("a step's frames are 'before' and 'after'"),
    };
    if s.catalog.step((ep, d)).is_none() {
        return not_found(format!("no decision step ({ep}, {d})"));
    }
    jpeg(
        s.frames.clone(),
        FrameKey::Step {
            episode_id: ep,
            decision_index: d,
            after,
        },
    )
    .await
}

async fn steer_list(State(s): State<Arc<ReviewState>>) -> Response {
    Json(s.catalog.steered_episodes()).into_response()
}

async fn steer_episode(State(s): State<Arc<ReviewState>>, UrlPath(ep): UrlPath<usize>) -> Response {
    match s.catalog.steer_view(ep) {
        Some(v) => Json(v).into_response(),
        None => not_found(format!("no steered episode {ep}")),
    }
}

async fn steer_frame(
    State(s): State<Arc<ReviewState>>,
    UrlPath((ep, d, which)): UrlPath<(usize, usize, String)>,
) -> Response {
    let candidate = match which.as_str() {
        "before" => None,
        c => match c.parse::<usize>() {
            Ok(j) => Some(j),
            Err(_) => return not_found("a steered frame is 'before' or a candidate index"),
        },
    };
    let Some(recs) = s.catalog.steered_records(ep) else {
        return not_found(format!("no steered episode {ep}"));
    };
    match recs.get(d) {
        None => return not_found(format!("steered episode {ep} has no decision {d}")),
        Some(r) if candidate.is_some_and(|j| j >= r.decision.candidates.len()) => {
            return not_found(format!(
                "decision {d} has no candidate {}",
                candidate.unwrap_or(0)
            ))
        }
        _ => {}
    }
    jpeg(
        s.frames.clone(),
        FrameKey::Steer {
            episode: ep,
            decision: d,
            candidate,
        },
    )
    .await
}

fn no_study() -> Response {
    not_found("no study: start `dillo review` with --study DIR")
}

async fn study_next(State(s): State<Arc<ReviewState>>, req: Request) -> Response {
    let Some(study) = &s.study else {
        return no_study();
    };
    let Some(rater) = query_param(&req, "rater") else {
        return error(StatusCode::BAD_REQUEST, "give ?rater=NAME");
    };
    match study.next(&rater) {
        Ok(n) => Json(n).into_response(),
        Err(e) => error(StatusCode::BAD_REQUEST, e.to_string()),
    }
}

async fn study_rate(State(s): State<Arc<ReviewState>>, body: axum::body::Bytes) -> Response {
    if s.study.is_none() {
        return no_study();
    }
    let input: RatingInput = match serde_json::from_slice(&body) {
        Ok(i) => i,
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("not a rating: {e}")),
    };
    let s2 = s.clone();
    let saved =
        tokio::task::spawn_blocking(move || s2.study.as_ref().expect("checked above").rate(&input))
            .await;
    match saved {
        Ok(Ok(r)) => Json(json!({ "saved": true, "item_id": r.item_id })).into_response(),
        Ok(Err(crate::ReviewError::Invalid(m))) => error(StatusCode::UNPROCESSABLE_ENTITY, m),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::percent_decode;

    #[test]
    fn query_values_decode() {
        assert_eq!(percent_decode("ann+b%2Fc"), "ann b/c");
        assert_eq!(percent_decode("%zz%4"), "%zz%4");
        assert_eq!(percent_decode("a%41"), "aA");
    }
}
