//! One environment process: spawn, request/answer with a deadline, crash detection.
//!
//! A reader thread turns the child's stdout into frames on a channel, so every request can wait
//! with a timeout; another keeps the last few kilobytes of its stderr, which every error about the
//! process quotes. A process that misses a deadline is killed (its state is unknown after that).
use std::collections::VecDeque;
use std::io::{BufReader, Read};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::{BridgeError, Result};
use crate::protocol::{self, Op, STATUS_ERR, STATUS_OK};

/// Bytes of stderr kept for error messages.
const STDERR_TAIL: usize = 4096;

/// How to start an environment process (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeCommand {
    /// Program to run, e.g. a venv's `python`.
    pub program: String,
    /// Its arguments, e.g. the adapter script.
    pub args: Vec<String>,
    /// Extra environment variables [none].
    #[serde(default)]
    pub env: Vec<(String, String)>,
    /// Longest wait for the first answer (HELLO), which includes imports and scene loading [120 s].
    #[serde(default = "default_startup")]
    pub startup_timeout: Duration,
    /// Longest wait for any other answer [30 s].
    #[serde(default = "default_timeout")]
    pub timeout: Duration,
}

fn default_startup() -> Duration {
    Duration::from_secs(120)
}

fn default_timeout() -> Duration {
    Duration::from_secs(30)
}

impl BridgeCommand {
    /// `program args...` with the default timeouts.
    pub fn new(program: impl Into<String>, args: &[&str]) -> Self {
        Self {
            program: program.into(),
            args: args.iter().map(|s| s.to_string()).collect(),
            env: Vec::new(),
            startup_timeout: default_startup(),
            timeout: default_timeout(),
        }
    }

    /// The command line, for messages.
    pub fn display(&self) -> String {
        std::iter::once(self.program.as_str())
            .chain(self.args.iter().map(String::as_str))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// A running environment process.
pub struct BridgeProcess {
    cmd: BridgeCommand,
    child: Child,
    stdin: Option<ChildStdin>,
    frames: Receiver<std::io::Result<Vec<u8>>>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    /// Name from HELLO (the program until then).
    name: String,
    /// The first answer has arrived.
    started: bool,
}

impl BridgeProcess {
    /// Start `cmd` with piped stdin/stdout/stderr.
    pub fn spawn(cmd: &BridgeCommand) -> Result<Self> {
        let mut c = Command::new(&cmd.program);
        c.args(&cmd.args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in &cmd.env {
            c.env(k, v);
        }
        let mut child = c.spawn().map_err(|source| BridgeError::Spawn {
            program: cmd.display(),
            source,
        })?;
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr_pipe = child.stderr.take().expect("piped stderr");
        let (tx, frames) = mpsc::channel();
        std::thread::Builder::new()
            .name("dillo-bridge-stdout".into())
            .spawn(move || {
                let mut r = BufReader::new(stdout);
                loop {
                    match protocol::read_frame(&mut r) {
                        Ok(Some(f)) => {
                            if tx.send(Ok(f)).is_err() {
                                return;
                            }
                        }
                        Ok(None) => return,
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            return;
                        }
                    }
                }
            })
            .map_err(|source| BridgeError::Spawn {
                program: cmd.display(),
                source,
            })?;
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL)));
        let tail = Arc::clone(&stderr);
        std::thread::Builder::new()
            .name("dillo-bridge-stderr".into())
            .spawn(move || {
                let mut pipe = stderr_pipe;
                let mut buf = [0u8; 1024];
                while let Ok(n) = pipe.read(&mut buf) {
                    if n == 0 {
                        return;
                    }
                    let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
                    t.extend(&buf[..n]);
                    let excess = t.len().saturating_sub(STDERR_TAIL);
                    t.drain(..excess);
                }
            })
            .map_err(|source| BridgeError::Spawn {
                program: cmd.display(),
                source,
            })?;
        Ok(Self {
            stdin: child.stdin.take(),
            name: cmd.display(),
            cmd: cmd.clone(),
            child,
            frames,
            stderr,
            started: false,
        })
    }

    /// The environment's name (from HELLO), or the command line before it.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub(crate) fn set_name(&mut self, name: &str) {
        self.name = name.to_string();
    }

    /// The end of the process's stderr, as `"; stderr: ..."` (empty if nothing was written).
    pub fn stderr_tail(&self) -> String {
        let t = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        let bytes: Vec<u8> = t.iter().copied().collect();
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let text = text.trim();
        if text.is_empty() {
            String::new()
        } else {
            format!("; its stderr ends with:\n{text}")
        }
    }

    /// Exit status once the process has ended (waits up to a second for it).
    fn exit_status(&mut self) -> String {
        for _ in 0..20 {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s.to_string();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        "still running, output closed".to_string()
    }

    fn died(&mut self, op: Op) -> BridgeError {
        let status = self.exit_status();
        // Give the stderr reader a moment to drain what the process wrote before it died.
        std::thread::sleep(Duration::from_millis(50));
        BridgeError::Died {
            program: self.cmd.display(),
            op: op.name(),
            status,
            stderr: self.stderr_tail(),
        }
    }

    /// Send `op` with `body`; return the answer's body, or the environment's refusal.
    pub fn call(&mut self, op: Op, body: &[u8]) -> Result<Vec<u8>> {
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(self.died(op));
        };
        if let Err(e) = protocol::write_frame(stdin, &protocol::request(op, body)) {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                self.stdin = None;
                return Err(self.died(op));
            }
            return Err(BridgeError::Write {
                program: self.cmd.display(),
                source: e,
            });
        }
        let timeout = if self.started {
            self.cmd.timeout
        } else {
            self.cmd.startup_timeout
        };
        let frame = match self.frames.recv_timeout(timeout) {
            Ok(Ok(f)) => f,
            Ok(Err(e)) => {
                return Err(BridgeError::Protocol {
                    env: self.name.clone(),
                    op: op.name(),
                    message: format!("unreadable frame: {e}"),
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                self.stdin = None;
                return Err(self.died(op));
            }
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                self.stdin = None;
                return Err(BridgeError::Timeout {
                    program: self.cmd.display(),
                    op: op.name(),
                    timeout,
                    stderr: self.stderr_tail(),
                });
            }
        };
        self.started = true;
        match frame.split_first() {
            Some((&STATUS_OK, body)) => Ok(body.to_vec()),
            Some((&STATUS_ERR, msg)) => Err(BridgeError::Refused {
                env: self.name.clone(),
                op: op.name(),
                message: String::from_utf8_lossy(msg).into_owned(),
            }),
            Some((s, _)) => Err(BridgeError::Protocol {
                env: self.name.clone(),
                op: op.name(),
                message: format!("unknown status byte {s}"),
            }),
            None => Err(BridgeError::Protocol {
                env: self.name.clone(),
                op: op.name(),
                message: "empty answer".into(),
            }),
        }
    }

    /// Ask the process to exit and wait for it (killing it if it does not within the timeout).
    pub fn close(&mut self) {
        if self.stdin.is_some() {
            let _ = self.call(Op::Close, &[]);
        }
        self.stdin = None;
        for _ in 0..40 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for BridgeProcess {
    fn drop(&mut self) {
        self.close();
    }
}
