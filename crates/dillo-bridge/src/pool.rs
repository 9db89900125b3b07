//! [`BridgePool`]: N environment processes for parallel rollouts.
use std::sync::Mutex;

use crate::env::BridgeEnv;
use crate::error::Result;
use crate::process::BridgeCommand;

/// N copies of one environment, each in its own process.
pub struct BridgePool {
    envs: Vec<BridgeEnv>,
}

impl BridgePool {
    /// Start `n` processes of `cmd` (in parallel: each one's start-up can take seconds).
    pub fn spawn(cmd: &BridgeCommand, n: usize, task: Option<&str>) -> Result<Self> {
        let n = n.max(1);
        let started: Vec<Result<BridgeEnv>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..n)
                .map(|_| s.spawn(|| BridgeEnv::spawn(cmd, task)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("spawning thread panicked"))
                .collect()
        });
        Ok(Self {
            envs: started.into_iter().collect::<Result<_>>()?,
        })
    }

    /// Number of workers.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the pool is empty (never, once spawned).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The workers, e.g. to reset them one by one.
    pub fn envs_mut(&mut self) -> &mut [BridgeEnv] {
        &mut self.envs
    }

    /// Run `job` on every item, spreading the items over the workers (each worker takes the next
    /// item when it is free); results come back in the order of `items`. The first error stops
    /// the hand-out of further items and is returned.
    pub fn map<T, R, E>(
        &mut self,
        items: Vec<T>,
        job: impl Fn(&mut BridgeEnv, T) -> std::result::Result<R, E> + Sync,
    ) -> std::result::Result<Vec<R>, E>
    where
        T: Send,
        R: Send,
        E: Send,
    {
        let n = items.len();
        let queue = Mutex::new(items.into_iter().enumerate());
        let failed = std::sync::atomic::AtomicBool::new(false);
        let mut parts: Vec<Vec<(usize, std::result::Result<R, E>)>> = std::thread::scope(|s| {
            let handles: Vec<_> = self
                .envs
                .iter_mut()
                .map(|env| {
                    let (queue, failed, job) = (&queue, &failed, &job);
                    s.spawn(move || {
                        let mut done = Vec::new();
                        loop {
                            if failed.load(std::sync::atomic::Ordering::Relaxed) {
                                break;
                            }
                            let next = queue.lock().unwrap_or_else(|p| p.into_inner()).next();
                            let Some((i, item)) = next else { break };
                            let r = job(env, item);
                            if r.is_err() {
                                failed.store(true, std::sync::atomic::Ordering::Relaxed);
                            }
                            done.push((i, r));
                        }
                        done
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("worker thread panicked"))
                .collect()
        });
        let mut all: Vec<(usize, std::result::Result<R, E>)> = parts.drain(..).flatten().collect();
        all.sort_by_key(|(i, _)| *i);
        let mut out = Vec::with_capacity(n);
        for (_, r) in all {
            out.push(r?);
        }
        Ok(out)
    }
}
