//! # dillo-http
//!
//! The plumbing both HTTP servers of the project share (`dillo lm serve` and `dillo serve`): bind an
//! address, serve an axum [`Router`] until a shutdown future resolves (in-flight requests finish), in
//! the foreground until Ctrl-C / SIGTERM ([`serve_until_signal`]) or on a background thread with its
//! own runtime ([`BackgroundServer`], for tests and benchmarks). Errors are `std::io::Error`s; each
//! server wraps them in its own error type.
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::time::Duration;

use axum::Router;

/// A multi-threaded tokio runtime with two workers (the CPU does the heavy work on other threads).
pub fn runtime() -> io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
}

/// Limits of every connection the servers accept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnectionLimits {
    /// Longest wait for a request's headers, counted from when the connection is ready to read
    /// one (so an idle keep-alive connection closes after it too). Default 30 s.
    pub header_timeout: Duration,
    /// Open connections at most; one more is accepted and closed at once. Default 512.
    pub max_connections: usize,
    /// Open connections at most from one IP address, so that one client cannot take every slot
    /// of [`ConnectionLimits::max_connections`] from the others. Default 64.
    pub max_connections_per_ip: usize,
    /// How long in-flight requests may take to finish once shutdown begins; connections still
    /// open then (a client that never finishes sending, a stuck handler) are dropped, so a SIGTERM
    /// always ends the process. Default 10 s.
    pub shutdown_grace: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            header_timeout: Duration::from_secs(30),
            max_connections: 512,
            max_connections_per_ip: 64,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// Open connections per client address; a [`PeerSlot`] gives its place back when dropped.
#[derive(Default)]
struct PerPeer(std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, usize>>);

/// One connection's place in [`PerPeer`].
struct PeerSlot {
    peers: std::sync::Arc<PerPeer>,
    ip: std::net::IpAddr,
}

impl PerPeer {
    /// A place for one more connection from `ip`, unless it already holds `cap`.
    fn take(self: &std::sync::Arc<Self>, ip: std::net::IpAddr, cap: usize) -> Option<PeerSlot> {
        let mut open = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let n = open.entry(ip).or_insert(0);
        if *n >= cap {
            return None;
        }
        *n += 1;
        Some(PeerSlot {
            peers: self.clone(),
            ip,
        })
    }
}

impl Drop for PeerSlot {
    fn drop(&mut self) {
        let mut open = self.peers.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = open.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.ip);
            }
        }
    }
}

/// Bind `addr`, tell `on_bound` the bound address (useful with port 0), and serve the router made by
/// `make_router` (called inside the runtime) until `shutdown` resolves, with the default
/// [`ConnectionLimits`].
pub async fn serve(
    addr: SocketAddr,
    make_router: impl FnOnce() -> Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_bound: impl FnOnce(SocketAddr),
) -> io::Result<()> {
    serve_with_limits(
        addr,
        make_router,
        shutdown,
        on_bound,
        ConnectionLimits::default(),
    )
    .await
}

/// [`serve`] with explicit limits.
pub async fn serve_with_limits(
    addr: SocketAddr,
    make_router: impl FnOnce() -> Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_bound: impl FnOnce(SocketAddr),
    limits: ConnectionLimits,
) -> io::Result<()> {
    if limits.max_connections == 0 || limits.max_connections_per_ip == 0 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "max_connections and max_connections_per_ip must be at least 1",
        ));
    }
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| io::Error::new(e.kind(), format!("binding {addr}: {e}")))?;
    on_bound(listener.local_addr()?);
    let router = make_router();
    let slots = std::sync::Arc::new(tokio::sync::Semaphore::new(limits.max_connections));
    let peers = std::sync::Arc::new(PerPeer::default());
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                // Out of file descriptors and the like: wait a little rather than spin.
                Err(_) => {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        // Over the cap: closed at once, so a flood costs a socket for a moment, not a task.
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            drop(stream);
            continue;
        };
        let Some(peer_slot) = peers.take(peer.ip(), limits.max_connections_per_ip) else {
            drop(stream);
            continue;
        };
        // The client's address reaches handlers as axum's `ConnectInfo` (rate limits, the log).
        let service =
            hyper_util::service::TowerToHyperService::new(tower::ServiceExt::map_request(
                router.clone(),
                move |mut req: hyper::Request<hyper::body::Incoming>| {
                    req.extensions_mut()
                        .insert(axum::extract::ConnectInfo(peer));
                    req
                },
            ));
        let mut http = hyper::server::conn::http1::Builder::new();
        http.timer(hyper_util::rt::TokioTimer::new())
            .header_read_timeout(limits.header_timeout);
        let conn =
            graceful.watch(http.serve_connection(hyper_util::rt::TokioIo::new(stream), service));
        tokio::spawn(async move {
            let _ = conn.await;
            drop((slot, peer_slot));
        });
    }
    drop(listener);
    tokio::select! {
        _ = graceful.shutdown() => {},
        _ = tokio::time::sleep(limits.shutdown_grace) => {},
    }
    Ok(())
}

/// Serve on a fresh runtime until Ctrl-C or SIGTERM, then shut down gracefully.
pub fn serve_until_signal(
    addr: SocketAddr,
    make_router: impl FnOnce() -> Router,
    on_bound: impl FnOnce(SocketAddr),
) -> io::Result<()> {
    serve_until_signal_with_limits(addr, ConnectionLimits::default(), make_router, on_bound)
}

/// [`serve_until_signal`] with explicit limits.
pub fn serve_until_signal_with_limits(
    addr: SocketAddr,
    limits: ConnectionLimits,
    make_router: impl FnOnce() -> Router,
    on_bound: impl FnOnce(SocketAddr),
) -> io::Result<()> {
    runtime()?.block_on(serve_with_limits(
        addr,
        make_router,
        shutdown_signal(),
        on_bound,
        limits,
    ))
}

/// Resolves on Ctrl-C (SIGINT) or, on Unix, SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {},
                    _ = term.recv() => {},
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// A server on its own thread and runtime. [`BackgroundServer::shutdown`] stops it gracefully;
/// dropping it does too.
pub struct BackgroundServer {
    /// The bound address.
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<io::Result<()>>>,
}

impl BackgroundServer {
    /// Start serving in the background; returns once the socket is bound (or with the bind error).
    pub fn start(
        addr: SocketAddr,
        make_router: impl FnOnce() -> Router + Send + 'static,
    ) -> io::Result<Self> {
        Self::start_with_limits(addr, ConnectionLimits::default(), make_router)
    }

    /// [`BackgroundServer::start`] with explicit limits.
    pub fn start_with_limits(
        addr: SocketAddr,
        limits: ConnectionLimits,
        make_router: impl FnOnce() -> Router + Send + 'static,
    ) -> io::Result<Self> {
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || -> io::Result<()> {
            let tx = addr_tx.clone();
            let r = runtime().and_then(|rt| {
                rt.block_on(serve_with_limits(
                    addr,
                    make_router,
                    async move {
                        let _ = stop_rx.await;
                    },
                    move |a| {
                        let _ = tx.send(Ok(a));
                    },
                    limits,
                ))
            });
            if let Err(e) = &r {
                let _ = addr_tx.send(Err(io::Error::new(e.kind(), e.to_string())));
            }
            r
        });
        let addr = match addr_rx.recv() {
            Ok(Ok(a)) => a,
            Ok(Err(e)) => return Err(e),
            Err(_) => return Err(io::Error::other("the server thread ended before binding")),
        };
        Ok(BackgroundServer {
            addr,
            stop: Some(stop_tx),
            thread: Some(thread),
        })
    }

    /// The base URL, e.g. `http://127.0.0.1:40123`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Stop accepting connections, finish in-flight requests, join the thread.
    pub fn shutdown(mut self) -> io::Result<()> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> io::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(io::Error::other("the server thread panicked")),
            None => Ok(()),
        }
    }
}

impl Drop for BackgroundServer {
    fn drop(&mut self) {
        let _ = self.stop_and_join();
    }
}

/// The bearer-token rule both servers apply: a non-loopback address is served only with a token
/// (anyone who can reach the port could use it), and a token is never blank or split by
/// whitespace. `how` names where the token comes from, for the error (e.g. `--token-file`).
pub fn check_bind(addr: SocketAddr, token: Option<&str>, how: &str) -> Result<(), String> {
    match token {
        Some(t) if t.trim().is_empty() || t.chars().any(char::is_whitespace) => {
            Err("the bearer token is empty or holds whitespace".into())
        }
        None if !addr.ip().is_loopback() => Err(format!(
            "{addr} is not a loopback address: serving it needs a bearer token ({how}), or bind 127.0.0.1"
        )),
        _ => Ok(()),
    }
}

/// Whether two secrets are equal, in time that does not depend on where they differ.
pub fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_token_is_needed_off_loopback_and_must_be_solid() {
        let lo: SocketAddr = "127.0.0.1:1".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:1".parse().unwrap();
        assert!(super::check_bind(lo, None, "x").is_ok());
        assert!(super::check_bind(any, None, "--token-file")
            .unwrap_err()
            .contains("--token-file"));
        assert!(super::check_bind(any, Some("s3cret"), "x").is_ok());
        assert!(super::check_bind(lo, Some("a b"), "x").is_err());
        assert!(super::check_bind(lo, Some(" "), "x").is_err());
        assert!(super::same_secret(b"abc", b"abc"));
        assert!(!super::same_secret(b"abc", b"abd") && !super::same_secret(b"abc", b"ab"));
    }

    use super::*;
    use axum::routing::get;

    /// A server with `limits` on a background runtime: its address, its stop switch, its task.
    fn start_limited(
        limits: ConnectionLimits,
    ) -> (
        tokio::runtime::Runtime,
        SocketAddr,
        tokio::sync::oneshot::Sender<()>,
        tokio::task::JoinHandle<io::Result<()>>,
    ) {
        let rt = runtime().unwrap();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let server = rt.spawn(serve_with_limits(
            "127.0.0.1:0".parse().unwrap(),
            || {
                Router::new()
                    .route("/", get(|| async { "ok" }))
                    .route(
                        "/peer",
                        get(
                            |axum::extract::ConnectInfo(peer): axum::extract::ConnectInfo<
                                SocketAddr,
                            >| async move { peer.ip().to_string() },
                        ),
                    )
                    .route(
                        "/slow",
                        get(|| async {
                            tokio::time::sleep(Duration::from_secs(60)).await;
                            "late"
                        }),
                    )
            },
            async move {
                let _ = stop_rx.await;
            },
            move |a| addr_tx.send(a).unwrap(),
            limits,
        ));
        let addr = addr_rx.recv().unwrap();
        (rt, addr, stop_tx, server)
    }

    /// What the server sends on `stream` until it closes it (or 20 s pass).
    fn read_all(stream: &mut std::net::TcpStream) -> String {
        use std::io::Read;
        stream
            .set_read_timeout(Some(Duration::from_secs(20)))
            .unwrap();
        let mut out = Vec::new();
        let _ = stream.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    #[test]
    fn half_sent_headers_and_idle_connections_are_closed_at_the_header_timeout() {
        let (rt, addr, stop, server) = start_limited(ConnectionLimits {
            header_timeout: Duration::from_millis(300),
            ..ConnectionLimits::default()
        });
        use std::io::Write;
        let mut half = std::net::TcpStream::connect(addr).unwrap();
        half.write_all(b"POST / HTTP/1.1\r\nHost: x\r\nContent-Len")
            .unwrap();
        let t = std::time::Instant::now();
        let _ = read_all(&mut half);
        assert!(t.elapsed() < Duration::from_secs(15), "{:?}", t.elapsed());
        // A keep-alive connection that goes quiet after one answer is closed too.
        let mut idle = std::net::TcpStream::connect(addr).unwrap();
        idle.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let t = std::time::Instant::now();
        let answer = read_all(&mut idle);
        assert!(t.elapsed() < Duration::from_secs(15), "{:?}", t.elapsed());
        assert!(
            answer.starts_with("HTTP/1.1 200") && answer.ends_with("ok"),
            "{answer}"
        );
        stop.send(()).unwrap();
        rt.block_on(server).unwrap().unwrap();
    }

    #[test]
    fn connections_over_the_cap_are_closed_and_a_freed_slot_serves_again() {
        let (rt, addr, stop, server) = start_limited(ConnectionLimits {
            max_connections: 2,
            ..ConnectionLimits::default()
        });
        use std::io::Write;
        let held: Vec<std::net::TcpStream> = (0..2)
            .map(|_| {
                let mut s = std::net::TcpStream::connect(addr).unwrap();
                s.write_all(b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")
                    .unwrap();
                s
            })
            .collect();
        std::thread::sleep(Duration::from_millis(200));
        let mut third = std::net::TcpStream::connect(addr).unwrap();
        let _ = third.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        assert_eq!(read_all(&mut third), "", "over the cap: closed unanswered");
        drop(held);
        std::thread::sleep(Duration::from_millis(300));
        let mut again = std::net::TcpStream::connect(addr).unwrap();
        again
            .write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .unwrap();
        assert!(read_all(&mut again).starts_with("HTTP/1.1 200"));
        stop.send(()).unwrap();
        rt.block_on(server).unwrap().unwrap();
    }

    /// A connection to `addr` from the loopback address `from` (127.0.0.x: another client).
    fn connect_from(
        rt: &tokio::runtime::Runtime,
        from: &str,
        addr: SocketAddr,
    ) -> std::net::TcpStream {
        rt.block_on(async {
            let socket = tokio::net::TcpSocket::new_v4().unwrap();
            socket.bind(format!("{from}:0").parse().unwrap()).unwrap();
            socket.connect(addr).await.unwrap().into_std().unwrap()
        })
    }

    #[test]
    fn one_client_cannot_take_the_slots_of_another_and_handlers_see_the_client_address() {
        let (rt, addr, stop, server) = start_limited(ConnectionLimits {
            max_connections_per_ip: 2,
            ..ConnectionLimits::default()
        });
        use std::io::Write;
        let held: Vec<std::net::TcpStream> = (0..2)
            .map(|_| {
                let mut s = connect_from(&rt, "127.0.0.2", addr);
                s.set_nonblocking(false).unwrap();
                s.write_all(b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")
                    .unwrap();
                s
            })
            .collect();
        std::thread::sleep(Duration::from_millis(200));
        let mut third = connect_from(&rt, "127.0.0.2", addr);
        third.set_nonblocking(false).unwrap();
        let _ = third.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        assert_eq!(
            read_all(&mut third),
            "",
            "over its own cap: closed unanswered"
        );
        let mut other = std::net::TcpStream::connect(addr).unwrap();
        other
            .write_all(b"GET /peer HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .unwrap();
        let answer = read_all(&mut other);
        assert!(
            answer.starts_with("HTTP/1.1 200") && answer.ends_with("127.0.0.1"),
            "{answer}"
        );
        drop(held);
        stop.send(()).unwrap();
        rt.block_on(server).unwrap().unwrap();
    }

    #[test]
    fn shutdown_waits_for_in_flight_requests_only_as_long_as_the_grace_period() {
        let (rt, addr, stop_tx, server) = start_limited(ConnectionLimits {
            shutdown_grace: Duration::from_millis(300),
            ..ConnectionLimits::default()
        });
        // A request that will not finish, and a client that never finishes its headers.
        use std::io::Write;
        let mut slow = std::net::TcpStream::connect(addr).unwrap();
        slow.write_all(b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut half = std::net::TcpStream::connect(addr).unwrap();
        half.write_all(b"POST /slow HTTP/1.1\r\nHost: x\r\nContent-Len")
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
        let t = std::time::Instant::now();
        stop_tx.send(()).unwrap();
        rt.block_on(server).unwrap().unwrap();
        let waited = t.elapsed();
        assert!(
            waited >= Duration::from_millis(250) && waited < Duration::from_secs(30),
            "{waited:?}"
        );
    }

    #[test]
    fn a_background_server_answers_and_stops_and_a_taken_port_is_an_error() {
        let s = BackgroundServer::start("127.0.0.1:0".parse().unwrap(), || {
            Router::new().route("/", get(|| async { "ok" }))
        })
        .unwrap();
        let mut stream = std::net::TcpStream::connect(s.addr).unwrap();
        use std::io::{Read, Write};
        stream
            .write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .unwrap();
        let mut out = String::new();
        stream.read_to_string(&mut out).unwrap();
        assert!(
            out.starts_with("HTTP/1.1 200") && out.ends_with("ok"),
            "{out}"
        );
        let taken = s.addr;
        let e = BackgroundServer::start(taken, Router::new).err().unwrap();
        assert!(e.to_string().contains("binding"), "{e}");
        s.shutdown().unwrap();
    }
}
