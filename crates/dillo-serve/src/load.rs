//! A bounded loopback load test: for each concurrency level, that many client threads send
//! evaluate requests (random latents and chunks of the service's dimensions) until the level's
//! request count or time cap is reached; latency is measured at the client, end to end.
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use serde::Serialize;
use serde_json::{json, Value};

use crate::api::ServiceInfo;
use crate::client::{evaluate_body, Client};
use crate::Result;

/// Load-test settings.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Concurrency levels. Default 1, 4, 16.
    pub clients: Vec<usize>,
    /// Requests per level (shared by its clients). Default 200.
    pub requests: usize,
    /// Time cap per level. Default 60 s.
    pub max_duration: Duration,
    /// Candidates per request. Default 5.
    pub candidates: usize,
    /// Request options (e.g. `{"descriptions": "selected"}`); Null for the defaults.
    pub options: Value,
    /// Seed of the random inputs. Default 0.
    pub seed: u64,
}

impl Default for LoadConfig {
    fn default() -> Self {
        LoadConfig {
            clients: vec![1, 4, 16],
            requests: 200,
            max_duration: Duration::from_secs(60),
            candidates: 5,
            options: Value::Null,
            seed: 0,
        }
    }
}

/// One concurrency level's results.
#[derive(Debug, Clone, Serialize)]
pub struct LoadResult {
    pub clients: usize,
    /// Answered requests.
    pub requests: usize,
    /// Requests that failed (HTTP error or transport).
    pub errors: usize,
    /// Answers with `deadline_missed`.
    pub deadline_missed: usize,
    pub wall_s: f64,
    pub throughput_rps: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    /// Mean requests per verdict batch, as the service reported.
    pub mean_batch_requests: f64,
    /// The first error, if any.
    pub first_error: Option<String>,
}

/// Nearest-rank percentile of sorted values.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Run the load test against the service at `url`.
pub fn run_load(url: &str, cfg: &LoadConfig) -> Result<Vec<LoadResult>> {
    let probe = Client::new(url, Duration::from_secs(30))?;
    let info = probe.info()?;
    let mut out = Vec::new();
    for &clients in &cfg.clients {
        out.push(run_level(url, &info, cfg, clients.max(1))?);
    }
    Ok(out)
}

fn random_request(info: &ServiceInfo, n: usize, rng: &mut impl Rng, options: &Value) -> Value {
    let latent: Vec<f32> = (0..info.latent_dim)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let chunks: Vec<Vec<f32>> = (0..n)
        .map(|_| {
            (0..info.chunk_dim)
                .map(|_| rng.gen_range(-1.0..1.0))
                .collect()
        })
        .collect();
    let task = (info.tasks.len() != 1).then(|| {
        info.tasks
            .first()
            .map(String::as_str)
            .unwrap_or("drawer-open-v3")
    });
    evaluate_body(task, &latent, &chunks, options.clone())
}

fn run_level(
    url: &str,
    info: &ServiceInfo,
    cfg: &LoadConfig,
    clients: usize,
) -> Result<LoadResult> {
    let next = AtomicUsize::new(0);
    let latencies = Mutex::new(Vec::with_capacity(cfg.requests));
    let errors = AtomicUsize::new(0);
    let missed = AtomicUsize::new(0);
    let batch_sum = AtomicUsize::new(0);
    let first_error = Mutex::new(None::<String>);
    let start = Instant::now();
    std::thread::scope(|s| -> Result<()> {
        let mut handles = Vec::new();
        for c in 0..clients {
            let client = Client::new(url, Duration::from_secs(60))?;
            let (next, latencies, errors, missed, batch_sum, first_error) = (
                &next,
                &latencies,
                &errors,
                &missed,
                &batch_sum,
                &first_error,
            );
            handles.push(s.spawn(move || {
                let mut rng =
                    rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ (c as u64 * 0x9e37));
                while next.fetch_add(1, Ordering::Relaxed) < cfg.requests
                    && start.elapsed() < cfg.max_duration
                {
                    let body = random_request(info, cfg.candidates, &mut rng, &cfg.options);
                    let t = Instant::now();
                    match client.evaluate(&body) {
                        Ok(r) => {
                            latencies
                                .lock()
                                .expect("latencies")
                                .push(t.elapsed().as_secs_f64() * 1e3);
                            if r.deadline_missed {
                                missed.fetch_add(1, Ordering::Relaxed);
                            }
                            batch_sum
                                .fetch_add(r.batch.map_or(0, |b| b.requests), Ordering::Relaxed);
                        }
                        Err(e) => {
                            errors.fetch_add(1, Ordering::Relaxed);
                            first_error
                                .lock()
                                .expect("error")
                                .get_or_insert(e.to_string());
                        }
                    }
                }
            }));
        }
        for h in handles {
            let _ = h.join();
        }
        Ok(())
    })?;
    let wall_s = start.elapsed().as_secs_f64();
    let mut lat = latencies.into_inner().expect("latencies");
    lat.sort_by(f64::total_cmp);
    let requests = lat.len();
    Ok(LoadResult {
        clients,
        requests,
        errors: errors.into_inner(),
        deadline_missed: missed.into_inner(),
        wall_s,
        throughput_rps: requests as f64 / wall_s,
        p50_ms: percentile(&lat, 50.0),
        p95_ms: percentile(&lat, 95.0),
        p99_ms: percentile(&lat, 99.0),
        mean_batch_requests: batch_sum.into_inner() as f64 / requests.max(1) as f64,
        first_error: first_error.into_inner().expect("error"),
    })
}

/// The results as a markdown table, with how they were measured.
pub fn markdown(results: &[LoadResult], cfg: &LoadConfig, what: &str) -> String {
    let mut s = format!(
        "Load test of {what}: loopback HTTP, {} candidates per request, options {}, up to {} requests or {:.0} s per level; latency measured at the client, end to end.\n\n",
        cfg.candidates,
        if cfg.options.is_null() { json!("defaults") } else { cfg.options.clone() },
        cfg.requests,
        cfg.max_duration.as_secs_f64()
    );
    s.push_str("| clients | requests | errors | deadline missed | throughput (req/s) | p50 ms | p95 ms | p99 ms | requests per batch |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in results {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            r.clients,
            r.requests,
            r.errors,
            r.deadline_missed,
            r.throughput_rps,
            r.p50_ms,
            r.p95_ms,
            r.p99_ms,
            r.mean_batch_requests
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::percentile;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 95.0), 95.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}
