//! # dillo-review
//!
//! `dillo review`: a local web page to look at what a student foresaw and to run the paper's human
//! validation study.
//!
//! - [`catalog`]: the dataset's decision steps, the teacher's and each method's descriptions and
//!   verdicts (with the T2O slots that matched and missed), and a steering run's decisions.
//! - [`frames`]: the frames before and after a chunk, from the dataset or rendered on demand
//!   (the episode rolled out again, or the steered episode replayed), cached.
//! - [`study`]: a seeded, blinded sample of items and the raters' ratings (append-only JSONL,
//!   exported to Parquet); `dillo eval human` ([`dillo_eval::human`]) turns them into tables.
//! - [`server`]: the routes; the page (HTML, CSS and script, no build step, nothing fetched from
//!   elsewhere) is embedded in the binary.
//!
//! Safe by default: it binds loopback, another address needs a token (the service's rule,
//! [`dillo_http::check_bind`]), and no route maps a path onto the file system.
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub mod catalog;
pub mod frames;
pub mod server;
pub mod study;

pub use catalog::{Catalog, CatalogSources};
pub use frames::{FrameKey, FrameService, FrameSettings};
pub use study::{Study, StudyConfig};

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum ReviewError {
    #[error(transparent)]
    Data(#[from] dillo_data::DataError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
}

impl ReviewError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        ReviewError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Everything `dillo review` needs. Defaults on the fields.
#[derive(Debug, Clone)]
pub struct ReviewConfig {
    /// Listen address. Default 127.0.0.1:8091 (loopback).
    pub addr: SocketAddr,
    /// Token required of every request (`/?token=...` once, then a cookie). Required for an
    /// address other than loopback. Default none.
    pub token: Option<String>,
    /// What to show.
    pub sources: CatalogSources,
    /// Frames.
    pub frames: FrameSettings,
    /// The study folder and its settings (None: no rating mode).
    pub study: Option<(PathBuf, StudyConfig)>,
}

impl Default for ReviewConfig {
    fn default() -> Self {
        ReviewConfig {
            addr: "127.0.0.1:8091".parse().expect("a valid address"),
            token: None,
            sources: CatalogSources::default(),
            frames: FrameSettings::default(),
            study: None,
        }
    }
}

/// A loaded review: the shared state behind the router.
pub struct Review {
    pub state: Arc<server::ReviewState>,
}

impl Review {
    /// Checks the settings and loads everything (an error names the file or setting at fault).
    pub fn load(cfg: &ReviewConfig) -> Result<Self, ReviewError> {
        dillo_http::check_bind(
            cfg.addr,
            cfg.token.as_deref(),
            "--token-file, or DILLO_REVIEW_TOKEN",
        )
        .map_err(ReviewError::Invalid)?;
        let catalog = Arc::new(Catalog::load(&cfg.sources)?);
        let study = match &cfg.study {
            Some((dir, sc)) => Some(Study::open_or_create(dir, &catalog, sc)?),
            None => None,
        };
        let frames = FrameService::start(catalog.clone(), cfg.frames.clone());
        Ok(Review {
            state: Arc::new(server::ReviewState {
                catalog,
                frames,
                study,
                token: cfg.token.clone(),
                steer_frames: cfg.frames.steer.is_some(),
            }),
        })
    }

    /// The router.
    pub fn router(&self) -> axum::Router {
        server::router(self.state.clone())
    }

    /// Exports the study's ratings to Parquet (when there is a study with ratings).
    pub fn export_ratings(&self) -> Result<Option<PathBuf>, ReviewError> {
        match &self.state.study {
            Some(s) if !s.ratings().is_empty() => s.export().map(Some),
            _ => Ok(None),
        }
    }
}

/// Serves the page until Ctrl-C or SIGTERM; `on_bound` hears the bound address. The ratings are
/// exported to Parquet at the end (they are already safe in the JSONL log).
pub fn serve(
    cfg: &ReviewConfig,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<Option<PathBuf>, ReviewError> {
    let review = Review::load(cfg)?;
    let router = review.router();
    dillo_http::serve_until_signal(cfg.addr, move || router, on_bound)
        .map_err(|e| ReviewError::Invalid(format!("serving {}: {e}", cfg.addr)))?;
    review.export_ratings()
}
