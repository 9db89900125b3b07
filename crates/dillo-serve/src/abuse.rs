//! A bounded abuse test on loopback: valid clients run a paced control loop against the service,
//! first alone (the baseline), then while abusers send from another loopback address
//! (127.0.0.2 by default):
//!
//! - **slow**: headers sent a byte at a time and never finished (slowloris), and bodies that stop
//!   short of their `Content-Length`;
//! - **lying**: `Content-Length: 10000000000` with no body, and bodies over the size limit;
//! - **idle**: connections opened and left silent, more than the per-client cap;
//! - **bad payloads**: malformed JSON, NaN, 1e30 actions, wrong dimensions, as fast as possible.
//!
//! The report says what each abuser got back (status counts, connections refused at the cap),
//! whether any abusive connection was still open at the end (a hang), the valid requests' p50/p99
//! in both phases and their errors, and this process's resident memory (the server runs inside it).
//! Everything is bounded: each abuser stops at the phase's end, and every socket has a read timeout.
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{IpAddr, SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use serde::Serialize;
use serde_json::json;

use crate::api::ServiceInfo;
use crate::client::{evaluate_body, Client};
use crate::load::percentile;
use crate::{Result, ServeError};

/// Abuse-test settings.
#[derive(Debug, Clone)]
pub struct AbuseConfig {
    /// Valid clients, each a control loop. Default 2.
    pub valid_clients: usize,
    /// Requests per second of each valid client. Default 50.
    pub valid_rate_hz: f64,
    /// Candidates per valid request. Default 5.
    pub candidates: usize,
    /// Length of each phase (baseline, then abuse). Default 10 s.
    pub phase: Duration,
    /// Source address of the first abuser (idle connections); the slow, lying and bad-payload
    /// abusers use the next three addresses, so each meets its own per-client limits. Default
    /// 127.0.0.2.
    pub abuser_ip: std::net::Ipv4Addr,
    /// Slow connections (half of them slowloris headers, half short bodies). Default 40.
    pub slow: usize,
    /// Idle connections opened at once. Default 200 (over the default per-client cap of 64).
    pub idle: usize,
    /// Threads sending bad payloads back to back. Default 2.
    pub bad_payload_threads: usize,
    /// Lying or oversized requests (one connection each). Default 40.
    pub lying: usize,
    /// How long after the phase's end an abusive connection may stay open before it counts as
    /// hung: longer than the service's header and body timeouts. Default 35 s (the defaults
    /// are 30 s and 10 s).
    pub grace: Duration,
    /// Seed of the valid requests' inputs. Default 0.
    pub seed: u64,
}

impl Default for AbuseConfig {
    fn default() -> Self {
        AbuseConfig {
            valid_clients: 2,
            valid_rate_hz: 50.0,
            candidates: 5,
            phase: Duration::from_secs(10),
            abuser_ip: std::net::Ipv4Addr::new(127, 0, 0, 2),
            slow: 40,
            idle: 200,
            bad_payload_threads: 2,
            lying: 40,
            grace: Duration::from_secs(35),
            seed: 0,
        }
    }
}

/// The valid clients' view of one phase.
#[derive(Debug, Clone, Serialize)]
pub struct ValidStats {
    pub requests: usize,
    pub errors: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub first_error: Option<String>,
}

/// What the abuse test measured.
#[derive(Debug, Clone, Serialize)]
pub struct AbuseReport {
    pub baseline: ValidStats,
    pub under_abuse: ValidStats,
    /// Per abuse kind: what came back (`"400"`, `"413"`, `"closed"`, ...) and how often.
    pub outcomes: BTreeMap<String, BTreeMap<String, usize>>,
    /// Idle connections the server closed at once (over the per-client cap).
    pub idle_refused: usize,
    /// Idle connections it kept open (at most the per-client cap).
    pub idle_held: usize,
    /// Abusive connections not closed by the server by the end (each would be a hang).
    pub hung: usize,
    /// Resident memory of this process before, after, and at its peak (KiB, from /proc).
    pub rss_before_kib: Option<u64>,
    pub rss_after_kib: Option<u64>,
    pub rss_peak_kib: Option<u64>,
    pub wall_s: f64,
}

/// A field of /proc/self/status, in KiB (Linux only).
fn proc_status_kib(field: &str) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(field))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// A connection to `to` from `from` (port chosen by the system).
fn connect_from(from: IpAddr, to: SocketAddr) -> std::io::Result<TcpStream> {
    let domain = socket2::Domain::for_address(to);
    let s = socket2::Socket::new(domain, socket2::Type::STREAM, None)?;
    s.bind(&SocketAddr::new(from, 0).into())?;
    s.connect_timeout(&to.into(), Duration::from_secs(5))?;
    let s: TcpStream = s.into();
    s.set_read_timeout(Some(Duration::from_millis(200)))?;
    Ok(s)
}

/// What the server did with a connection, read until it closes it or `until` passes: the status of
/// its answer, `closed` with no answer, or `open` (still open at `until`).
fn outcome(s: &mut TcpStream, until: Instant) -> String {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let mut closed = false;
    loop {
        match s.read(&mut buf) {
            Ok(0) => {
                closed = true;
                break;
            }
            Ok(n) => {
                got.extend_from_slice(&buf[..n]);
                if got.len() > 1 << 16 {
                    break;
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                if !got.is_empty() || Instant::now() >= until {
                    break;
                }
            }
            Err(_) => {
                closed = true;
                break;
            }
        }
    }
    let text = String::from_utf8_lossy(&got);
    match text.strip_prefix("HTTP/1.1 ") {
        Some(rest) => rest.chars().take(3).collect(),
        None if closed || !got.is_empty() => "closed".into(),
        None => "open".into(),
    }
}

#[derive(Default)]
struct Tally(Mutex<BTreeMap<String, BTreeMap<String, usize>>>);

impl Tally {
    fn add(&self, kind: &str, what: String) {
        let mut t = self.0.lock().unwrap_or_else(|e| e.into_inner());
        *t.entry(kind.into()).or_default().entry(what).or_insert(0) += 1;
    }
}

/// The paced valid clients for `phase`; their latencies and errors.
fn valid_phase(url: &str, info: &ServiceInfo, cfg: &AbuseConfig, salt: u64) -> Result<ValidStats> {
    let lat = Mutex::new(Vec::new());
    let errors = AtomicUsize::new(0);
    let first_error = Mutex::new(None::<String>);
    let period = Duration::from_secs_f64(1.0 / cfg.valid_rate_hz);
    std::thread::scope(|s| -> Result<()> {
        for c in 0..cfg.valid_clients {
            let client = Client::new(url, Duration::from_secs(30))?;
            let (lat, errors, first_error) = (&lat, &errors, &first_error);
            s.spawn(move || {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                    cfg.seed ^ salt ^ (c as u64).wrapping_mul(0x9e37_79b9),
                );
                let start = Instant::now();
                let mut next = start;
                while start.elapsed() < cfg.phase {
                    let latent: Vec<f32> = (0..info.latent_dim)
                        .map(|_| rng.gen_range(-0.5..0.5))
                        .collect();
                    let chunks: Vec<Vec<f32>> = (0..cfg.candidates)
                        .map(|_| {
                            (0..info.chunk_dim)
                                .map(|_| rng.gen_range(-0.5..0.5))
                                .collect()
                        })
                        .collect();
                    let task = (info.tasks.len() != 1).then_some("drawer-open-v3");
                    let body = evaluate_body(task, &latent, &chunks, serde_json::Value::Null);
                    let t = Instant::now();
                    match client.evaluate(&body) {
                        Ok(_) => lat
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push(t.elapsed().as_secs_f64() * 1e3),
                        Err(e) => {
                            errors.fetch_add(1, Ordering::Relaxed);
                            first_error
                                .lock()
                                .unwrap_or_else(|e| e.into_inner())
                                .get_or_insert(e.to_string());
                        }
                    }
                    next += period;
                    std::thread::sleep(next.saturating_duration_since(Instant::now()));
                }
            });
        }
        Ok(())
    })?;
    let mut lat = lat.into_inner().unwrap_or_else(|e| e.into_inner());
    lat.sort_by(f64::total_cmp);
    Ok(ValidStats {
        requests: lat.len(),
        errors: errors.into_inner(),
        p50_ms: percentile(&lat, 50.0),
        p99_ms: percentile(&lat, 99.0),
        max_ms: lat.last().copied().unwrap_or(f64::NAN),
        first_error: first_error.into_inner().unwrap_or_else(|e| e.into_inner()),
    })
}

/// Bad payloads, cycled: each is (kind, body).
fn bad_payloads(info: &ServiceInfo) -> Vec<(&'static str, Vec<u8>)> {
    let z = vec![0.0f32; info.latent_dim];
    let c = vec![vec![0.0f32; info.chunk_dim]];
    let mut huge = c.clone();
    huge[0][0] = 1e30;
    let nan = format!(
        "{{\"latent\": [NaN{}], \"candidates\": [[0]]}}",
        ",0".repeat(info.latent_dim.saturating_sub(1))
    );
    vec![
        ("malformed", b"{\"latent\": [1, 2,".to_vec()),
        ("non-finite", nan.into_bytes()),
        (
            "out-of-range",
            evaluate_body(None, &z, &huge, json!(null))
                .to_string()
                .into_bytes(),
        ),
        (
            "wrong-dimensions",
            evaluate_body(None, &z[..z.len().saturating_sub(1)], &c, json!(null))
                .to_string()
                .into_bytes(),
        ),
    ]
}

/// Run the abuse test against the service at `addr` (loopback only).
pub fn run_abuse(addr: SocketAddr, cfg: &AbuseConfig) -> Result<AbuseReport> {
    let [a, b, c, d] = cfg.abuser_ip.octets();
    let abuser = |k: u8| IpAddr::from([a, b, c, d.saturating_add(k)]);
    if !addr.ip().is_loopback() || !cfg.abuser_ip.is_loopback() || d > 250 {
        return Err(ServeError::Invalid(format!(
            "the abuse test runs on loopback only (service {addr}, abusers {})",
            cfg.abuser_ip
        )));
    }
    if cfg.valid_clients == 0 || !(cfg.valid_rate_hz.is_finite() && cfg.valid_rate_hz > 0.0) {
        return Err(ServeError::Invalid(
            "the abuse test needs at least one valid client at a positive rate".into(),
        ));
    }
    let url = format!("http://{addr}");
    let t0 = Instant::now();
    let info = Client::new(&url, Duration::from_secs(30))?.info()?;
    let rss_before_kib = proc_status_kib("VmRSS:");
    let baseline = valid_phase(&url, &info, cfg, 1)?;

    let tally = Tally::default();
    let stop = AtomicBool::new(false);
    let end = Instant::now() + cfg.phase;
    let (idle_refused, idle_held, hung) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicUsize::new(0),
    );
    let bad = bad_payloads(&info);
    let under_abuse = std::thread::scope(|s| -> Result<ValidStats> {
        let (tally, stop, bad, abuser) = (&tally, &stop, &bad, &abuser);
        let (idle_refused, idle_held, hung) = (&idle_refused, &idle_held, &hung);
        // Idle connections, all at once: those over the cap are closed at once.
        s.spawn(move || {
            let mut open = Vec::new();
            for _ in 0..cfg.idle {
                if let Ok(c) = connect_from(abuser(0), addr) {
                    open.push(c);
                }
            }
            // Time for the service to accept them all (one it has not accepted yet would look
            // open); well inside any header timeout the test runs with.
            std::thread::sleep(Duration::from_secs(1));
            // One look at each, without waiting: closed (EOF) or still open.
            let mut held = Vec::new();
            for c in open {
                let mut probe = [0u8; 1];
                let still_open = c.set_nonblocking(true).is_ok()
                    && matches!((&c).read(&mut probe), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock);
                if still_open {
                    held.push(c);
                } else {
                    idle_refused.fetch_add(1, Ordering::Relaxed);
                }
            }
            idle_held.store(held.len(), Ordering::Relaxed);
            // Held until the phase ends (or the server closes them at its header timeout).
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        // Slow clients: half trickle headers forever, half stop short of their body.
        for i in 0..cfg.slow {
            s.spawn(move || {
                let Ok(mut c) = connect_from(abuser(1), addr) else {
                    tally.add("slow", "connect failed".into());
                    return;
                };
                let kind = if i % 2 == 0 { "slow-headers" } else { "short-body" };
                if kind == "short-body" {
                    let _ = c.write_all(
                        b"POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"latent\": [",
                    );
                    let o = outcome(&mut c, end + cfg.grace);
                    if o == "open" {
                        hung.fetch_add(1, Ordering::Relaxed);
                    }
                    tally.add(kind, o);
                    return;
                }
                let head = b"POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nX-Padding: ";
                let give_up = end + cfg.grace;
                let mut sent = 0;
                let o = loop {
                    if Instant::now() > give_up {
                        hung.fetch_add(1, Ordering::Relaxed);
                        break "open".to_string();
                    }
                    let byte = head.get(sent).copied().unwrap_or(b'a');
                    if c.write_all(&[byte]).is_err() {
                        break "closed".into();
                    }
                    sent += 1;
                    let mut probe = [0u8; 256];
                    match c.read(&mut probe) {
                        Ok(0) => break "closed".into(),
                        Ok(n) => {
                            let text = String::from_utf8_lossy(&probe[..n]);
                            break text.get(9..12).unwrap_or("answer").to_string();
                        }
                        Err(e)
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(_) => break "closed".into(),
                    }
                };
                tally.add(kind, o);
            });
        }
        // Lying lengths and oversized bodies.
        s.spawn(move || {
            for i in 0..cfg.lying {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let Ok(mut c) = connect_from(abuser(2), addr) else { continue };
                let kind = if i % 2 == 0 { "lying-length" } else { "oversized" };
                let ok = if kind == "lying-length" {
                    c.write_all(b"POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Length: 10000000000\r\n\r\n")
                } else {
                    let body = vec![b' '; 2 << 20];
                    c.write_all(
                        format!("POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n", body.len())
                            .as_bytes(),
                    )
                    .and_then(|_| c.write_all(&body))
                };
                let o = match ok {
                    Ok(()) => outcome(&mut c, Instant::now() + cfg.grace),
                    // The server may answer and close before the whole body is written.
                    Err(_) => outcome(&mut c, Instant::now() + Duration::from_secs(1)),
                };
                if o == "open" {
                    hung.fetch_add(1, Ordering::Relaxed);
                }
                tally.add(kind, o);
            }
        });
        // Bad payloads back to back, on keep-alive connections.
        for t in 0..cfg.bad_payload_threads {
            s.spawn(move || {
                let mut i = t;
                while !stop.load(Ordering::Relaxed) {
                    let Ok(mut c) = connect_from(abuser(3), addr) else { continue };
                    let (kind, body) = &bad[i % bad.len()];
                    i += 1;
                    let req = format!(
                        "POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
                        body.len()
                    );
                    let o = match c.write_all(req.as_bytes()).and_then(|_| c.write_all(body)) {
                        Ok(()) => outcome(&mut c, Instant::now() + cfg.grace),
                        Err(_) => "write failed".into(),
                    };
                    if o == "open" {
                        hung.fetch_add(1, Ordering::Relaxed);
                    }
                    tally.add(kind, o);
                }
            });
        }
        let stats = valid_phase(&url, &info, cfg, 2);
        stop.store(true, Ordering::Relaxed);
        stats
    })?;
    Ok(AbuseReport {
        baseline,
        under_abuse,
        outcomes: tally.0.into_inner().unwrap_or_else(|e| e.into_inner()),
        idle_refused: idle_refused.into_inner(),
        idle_held: idle_held.into_inner(),
        hung: hung.into_inner(),
        rss_before_kib,
        rss_after_kib: proc_status_kib("VmRSS:"),
        rss_peak_kib: proc_status_kib("VmHWM:"),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// The report as markdown, with how it was measured.
pub fn markdown(r: &AbuseReport, cfg: &AbuseConfig, what: &str) -> String {
    let kib = |v: Option<u64>| v.map_or("n/a".into(), |k| format!("{:.1} MiB", k as f64 / 1024.0));
    let mut s = format!(
        "Abuse test of {what} on loopback: {} valid clients at {} Hz each ({} candidates), {:.0} s \
         alone, then {:.0} s beside abusers from {} and the next three addresses ({} slow connections, {} idle, {} lying or \
         oversized, {} bad-payload threads). Latency at the client, end to end.\n\n\
         | valid requests | answered | errors | p50 ms | p99 ms | max ms |\n|---|---|---|---|---|---|\n",
        cfg.valid_clients,
        cfg.valid_rate_hz,
        cfg.candidates,
        cfg.phase.as_secs_f64(),
        cfg.phase.as_secs_f64(),
        cfg.abuser_ip,
        cfg.slow,
        cfg.idle,
        cfg.lying,
        cfg.bad_payload_threads
    );
    for (name, v) in [("alone", &r.baseline), ("under abuse", &r.under_abuse)] {
        s.push_str(&format!(
            "| {name} | {} | {} | {:.2} | {:.2} | {:.2} |\n",
            v.requests, v.errors, v.p50_ms, v.p99_ms, v.max_ms
        ));
    }
    s.push_str("\n| abuse | what came back |\n|---|---|\n");
    for (kind, outcomes) in &r.outcomes {
        let list: Vec<String> = outcomes.iter().map(|(o, n)| format!("{o}: {n}")).collect();
        s.push_str(&format!("| {kind} | {} |\n", list.join(", ")));
    }
    s.push_str(&format!(
        "| idle | {} held open (the per-client cap), {} closed at once |\n\n\
         Hung connections: {}. Resident memory: {} before, {} after, peak {}. Wall time {:.1} s.\n",
        r.idle_held,
        r.idle_refused,
        r.hung,
        kib(r.rss_before_kib),
        kib(r.rss_after_kib),
        kib(r.rss_peak_kib),
        r.wall_s
    ));
    s
}
