//! The batching engine: two worker lanes, one for verdicts and one for descriptions, so a slow
//! description never holds up another client's verdicts. Each lane waits for a job, then takes every
//! job already queued (up to a candidate budget, optionally waiting a short window for more), drops
//! the ones whose deadline has passed, and judges the rest in one call of the [`Judge`] per task.
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dillo_model::{DescribeGroup, EvalGroup};
use dillo_steer::Judge;
use tokio::sync::oneshot;

/// A judge the engine can share between its lanes.
pub type SharedJudge = Arc<dyn Judge + Send + Sync>;

/// Engine settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineConfig {
    /// Most candidates judged in one batch (a request is never split). Default 256.
    pub max_batch_candidates: usize,
    /// Requests that may wait in each lane; more are refused as busy. Default 64.
    pub max_queue: usize,
    /// How long a lane waits for more requests after the first before starting a batch. Default 0:
    /// batch what is already queued (requests that arrive while a batch runs join the next one).
    pub batch_window: Duration,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            max_batch_candidates: 256,
            max_queue: 64,
            batch_window: Duration::ZERO,
        }
    }
}

/// One decision's inputs, shared by the verdict and the description jobs without copies.
#[derive(Debug)]
pub struct Candidates {
    /// The task's canonical name.
    pub task: String,
    pub latent: Vec<f32>,
    pub chunks: Vec<Vec<f32>>,
}

/// What a lane reports for one job.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchOutcome<T> {
    pub value: T,
    /// Time the job waited before its batch started.
    pub queued: Duration,
    /// Time the batch took.
    pub compute: Duration,
    /// Jobs in the batch.
    pub batch_requests: usize,
    /// Candidates in the batch.
    pub batch_candidates: usize,
}

/// The reply of a lane: the outcome, or the judge's error message.
pub type Reply<T> = Result<BatchOutcome<T>, String>;

struct Job<T> {
    data: Arc<Candidates>,
    /// Which candidates (descriptions) and their verdicts; all candidates for verdicts.
    which: Vec<(usize, bool)>,
    expires: Option<Instant>,
    enqueued: Instant,
    reply: oneshot::Sender<Reply<T>>,
}

impl<T> Job<T> {
    fn size(&self) -> usize {
        if self.which.is_empty() {
            self.data.chunks.len()
        } else {
            self.which.len()
        }
    }
}

/// The lane is full (or stopped).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Busy {
    /// `max_queue` requests are already waiting.
    Full,
    /// The engine is shutting down.
    Stopped,
}

/// The running engine (stops its lanes when dropped).
pub struct Engine {
    verdicts: Option<SyncSender<Job<Vec<f64>>>>,
    descriptions: Option<SyncSender<Job<Vec<String>>>>,
    queued: Arc<[AtomicUsize; 2]>,
    dropped: Arc<Dropped>,
    threads: Vec<JoinHandle<()>>,
}

/// Jobs a lane dropped unjudged.
#[derive(Debug, Default)]
struct Dropped {
    /// Their client had gone (its request future was dropped, e.g. on a disconnect).
    cancelled: AtomicU64,
    /// Their deadline had passed (the client already had the fallback).
    expired: AtomicU64,
}

impl Engine {
    /// Start the two lanes over `judge`.
    pub fn start(judge: SharedJudge, cfg: EngineConfig) -> Self {
        let queued = Arc::new([AtomicUsize::new(0), AtomicUsize::new(0)]);
        let dropped = Arc::new(Dropped::default());
        let (vtx, vrx) = sync_channel(cfg.max_queue.max(1));
        let (dtx, drx) = sync_channel(cfg.max_queue.max(1));
        let mut threads = Vec::new();
        {
            let (judge, cfg, queued, dropped) =
                (judge.clone(), cfg.clone(), queued.clone(), dropped.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("dillo-verdicts".into())
                    .spawn(move || {
                        run_lane(vrx, &cfg, &queued[0], &dropped, |task, jobs| {
                            verdict_batch(&*judge, task, jobs)
                        })
                    })
                    .expect("spawn the verdict lane"),
            );
        }
        {
            let (queued, dropped) = (queued.clone(), dropped.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("dillo-descriptions".into())
                    .spawn(move || {
                        run_lane(drx, &cfg, &queued[1], &dropped, |task, jobs| {
                            describe_batch(&*judge, task, jobs)
                        })
                    })
                    .expect("spawn the description lane"),
            );
        }
        Engine {
            verdicts: Some(vtx),
            descriptions: Some(dtx),
            queued,
            dropped,
            threads,
        }
    }

    /// Requests waiting or running in the (verdict, description) lanes.
    pub fn queued(&self) -> (usize, usize) {
        (
            self.queued[0].load(Ordering::Relaxed),
            self.queued[1].load(Ordering::Relaxed),
        )
    }

    /// The lanes' queue depths and the jobs they dropped unjudged, for `/metrics`.
    pub fn gauges(&self) -> crate::observe::EngineGauges {
        crate::observe::EngineGauges {
            queued: self.queued(),
            cancelled: self.dropped.cancelled.load(Ordering::Relaxed),
            expired: self.dropped.expired.load(Ordering::Relaxed),
        }
    }

    /// Queue the verdicts of every candidate of `data`; the answer arrives on the receiver (which is
    /// dropped unanswered when `expires` passes before the batch starts).
    pub fn submit_verdicts(
        &self,
        data: Arc<Candidates>,
        expires: Option<Instant>,
    ) -> Result<oneshot::Receiver<Reply<Vec<f64>>>, Busy> {
        submit(
            self.verdicts.as_ref(),
            &self.queued[0],
            data,
            Vec::new(),
            expires,
        )
    }

    /// Queue descriptions of the candidates `which` (index, verdict) of `data`.
    pub fn submit_descriptions(
        &self,
        data: Arc<Candidates>,
        which: Vec<(usize, bool)>,
        expires: Option<Instant>,
    ) -> Result<oneshot::Receiver<Reply<Vec<String>>>, Busy> {
        assert!(!which.is_empty(), "nothing to describe");
        submit(
            self.descriptions.as_ref(),
            &self.queued[1],
            data,
            which,
            expires,
        )
    }
}

impl Drop for Engine {
    fn drop(&mut self) {
        self.verdicts.take();
        self.descriptions.take();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn submit<T>(
    lane: Option<&SyncSender<Job<T>>>,
    queued: &AtomicUsize,
    data: Arc<Candidates>,
    which: Vec<(usize, bool)>,
    expires: Option<Instant>,
) -> Result<oneshot::Receiver<Reply<T>>, Busy> {
    let lane = lane.ok_or(Busy::Stopped)?;
    let (tx, rx) = oneshot::channel();
    let job = Job {
        data,
        which,
        expires,
        enqueued: Instant::now(),
        reply: tx,
    };
    match lane.try_send(job) {
        Ok(()) => {
            queued.fetch_add(1, Ordering::Relaxed);
            Ok(rx)
        }
        Err(TrySendError::Full(_)) => Err(Busy::Full),
        Err(TrySendError::Disconnected(_)) => Err(Busy::Stopped),
    }
}

/// The values of one task's jobs, or the judge's error.
/// A batch's answers, one per job (a job's own error fails only that job), or the batch's error.
type GroupResult<T> = Result<Vec<Result<T, String>>, String>;

/// A lane: wait for a job, gather a batch, judge it per task, answer, repeat until the engine stops.
fn run_lane<T>(
    rx: Receiver<Job<T>>,
    cfg: &EngineConfig,
    queued: &AtomicUsize,
    dropped: &Dropped,
    judge_group: impl Fn(&str, &[Job<T>]) -> GroupResult<T>,
) {
    while let Ok(first) = rx.recv() {
        let mut size = first.size();
        let mut batch = vec![first];
        let window_end = Instant::now() + cfg.batch_window;
        let mut carry = None;
        while size < cfg.max_batch_candidates {
            let next = if cfg.batch_window.is_zero() {
                rx.try_recv().ok()
            } else {
                rx.recv_timeout(window_end.saturating_duration_since(Instant::now()))
                    .ok()
            };
            let Some(job) = next else { break };
            if size + job.size() > cfg.max_batch_candidates {
                carry = Some(job);
                break;
            }
            size += job.size();
            batch.push(job);
        }
        process(batch, queued, dropped, &judge_group);
        if let Some(job) = carry {
            process(vec![job], queued, dropped, &judge_group);
        }
    }
}

fn process<T>(
    batch: Vec<Job<T>>,
    queued: &AtomicUsize,
    dropped: &Dropped,
    judge_group: &impl Fn(&str, &[Job<T>]) -> GroupResult<T>,
) {
    let now = Instant::now();
    let n_jobs = batch.len();
    // Abandoned or expired jobs are dropped unjudged: their clients have gone, or have had the
    // fallback.
    let mut live = Vec::with_capacity(n_jobs);
    for j in batch {
        // A late job's receiver is dropped at its deadline too: expiry is checked first.
        if j.expires.is_some_and(|e| e <= now) {
            dropped.expired.fetch_add(1, Ordering::Relaxed);
        } else if j.reply.is_closed() {
            dropped.cancelled.fetch_add(1, Ordering::Relaxed);
        } else {
            live.push(j);
        }
    }
    queued.fetch_sub(n_jobs, Ordering::Relaxed);
    if live.is_empty() {
        return;
    }
    let batch_candidates: usize = live.iter().map(Job::size).sum();
    let batch_requests = live.len();
    let mut tasks: Vec<String> = Vec::new();
    for j in &live {
        if !tasks.contains(&j.data.task) {
            tasks.push(j.data.task.clone());
        }
    }
    let start = Instant::now();
    let mut groups: Vec<(Vec<Job<T>>, GroupResult<T>)> = Vec::new();
    let mut rest = live;
    for task in tasks {
        let (mine, others): (Vec<_>, Vec<_>) = rest.into_iter().partition(|j| j.data.task == task);
        rest = others;
        let r = judge_group(&task, &mine);
        groups.push((mine, r));
    }
    let compute = start.elapsed();
    for (jobs, result) in groups {
        match result {
            Ok(values) => {
                for (job, value) in jobs.into_iter().zip(values) {
                    let _ = job.reply.send(value.map(|value| BatchOutcome {
                        value,
                        queued: start.saturating_duration_since(job.enqueued),
                        compute,
                        batch_requests,
                        batch_candidates,
                    }));
                }
            }
            Err(e) => {
                for job in jobs {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }
}

fn verdict_batch(
    judge: &(dyn Judge + Send + Sync),
    task: &str,
    jobs: &[Job<Vec<f64>>],
) -> GroupResult<Vec<f64>> {
    let groups: Vec<EvalGroup<'_>> = jobs
        .iter()
        .map(|j| (j.data.latent.as_slice(), j.data.chunks.as_slice()))
        .collect();
    let preds = judge.judge_many(task, &groups).map_err(|e| e.to_string())?;
    if preds.len() != jobs.len()
        || preds
            .iter()
            .zip(jobs)
            .any(|(p, j)| p.len() != j.data.chunks.len())
    {
        return Err("the judge returned the wrong number of verdicts".into());
    }
    // A verdict is a probability or nothing: a NaN or infinite p is the judge's failure on that
    // request (a 500), never an answer a caller could select by.
    Ok(preds
        .into_iter()
        .map(|p| {
            let p: Vec<f64> = p.into_iter().map(|x| x.p_positive).collect();
            match p
                .iter()
                .position(|x| !(x.is_finite() && (0.0..=1.0).contains(x)))
            {
                Some(i) => Err(format!(
                    "the judge gave candidate {i} p = {}, not a probability",
                    p[i]
                )),
                None => Ok(p),
            }
        })
        .collect())
}

fn describe_batch(
    judge: &(dyn Judge + Send + Sync),
    task: &str,
    jobs: &[Job<Vec<String>>],
) -> GroupResult<Vec<String>> {
    // The described chunks are copied once here (the judge takes contiguous slices per group).
    let picked: Vec<(Vec<Vec<f32>>, Vec<bool>)> = jobs
        .iter()
        .map(|j| {
            j.which
                .iter()
                .map(|&(i, p)| (j.data.chunks[i].clone(), p))
                .unzip()
        })
        .collect();
    let groups: Vec<DescribeGroup<'_>> = jobs
        .iter()
        .zip(&picked)
        .map(|(j, (c, p))| (j.data.latent.as_slice(), c.as_slice(), p.as_slice()))
        .collect();
    let texts = judge
        .describe_many(task, &groups)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| "this judge gives no descriptions".to_string())?;
    if texts.len() != jobs.len()
        || texts
            .iter()
            .zip(jobs)
            .any(|(t, j)| t.len() != j.which.len())
    {
        return Err("the judge returned the wrong number of descriptions".into());
    }
    Ok(texts.into_iter().map(Ok).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use dillo_model::Prediction;
    use dillo_steer::SteerError;
    use std::sync::Mutex;

    /// p = first latent value; records the group sizes of every batched call; sleeps per call.
    struct Recorder {
        calls: Mutex<Vec<usize>>,
        delay: Duration,
    }

    impl Judge for Recorder {
        fn judge(&self, _: &str, z: &[f32], c: &[Vec<f32>]) -> Result<Vec<Prediction>, SteerError> {
            Ok(c.iter()
                .map(|_| Prediction {
                    positive: z[0] >= 0.5,
                    p_positive: z[0] as f64,
                    description: None,
                })
                .collect())
        }

        fn judge_many(
            &self,
            task: &str,
            groups: &[EvalGroup<'_>],
        ) -> Result<Vec<Vec<Prediction>>, SteerError> {
            std::thread::sleep(self.delay);
            self.calls.lock().unwrap().push(groups.len());
            groups.iter().map(|(z, c)| self.judge(task, z, c)).collect()
        }
    }

    fn data(p: f32, n: usize) -> Arc<Candidates> {
        Arc::new(Candidates {
            task: "drawer-open-v3".into(),
            latent: vec![p],
            chunks: vec![vec![0.0]; n],
        })
    }

    #[test]
    fn requests_queued_while_a_batch_runs_join_the_next_batch() {
        let judge = Arc::new(Recorder {
            calls: Mutex::new(Vec::new()),
            delay: Duration::from_millis(100),
        });
        let engine = Engine::start(judge.clone(), EngineConfig::default());
        let first = engine.submit_verdicts(data(0.1, 2), None).unwrap();
        std::thread::sleep(Duration::from_millis(30));
        // These three arrive while the first batch runs: they are judged together.
        let rest: Vec<_> = (0..3)
            .map(|i| {
                engine
                    .submit_verdicts(data(0.2 + i as f32 * 0.1, 3), None)
                    .unwrap()
            })
            .collect();
        let a = first.blocking_recv().unwrap().unwrap();
        assert_eq!(
            (a.batch_requests, a.value.clone()),
            (1, vec![0.1f32 as f64; 2])
        );
        for (i, rx) in rest.into_iter().enumerate() {
            let o = rx.blocking_recv().unwrap().unwrap();
            assert_eq!((o.batch_requests, o.batch_candidates), (3, 9));
            assert_eq!(o.value, vec![(0.2 + i as f32 * 0.1) as f64; 3]);
        }
        assert_eq!(*judge.calls.lock().unwrap(), vec![1, 3]);
        assert_eq!(engine.queued(), (0, 0));
    }

    #[test]
    fn expired_jobs_are_dropped_unjudged_and_a_full_queue_is_busy() {
        let judge = Arc::new(Recorder {
            calls: Mutex::new(Vec::new()),
            delay: Duration::from_millis(80),
        });
        let engine = Engine::start(
            judge.clone(),
            EngineConfig {
                max_queue: 2,
                ..EngineConfig::default()
            },
        );
        let running = engine.submit_verdicts(data(0.3, 1), None).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let expired = engine
            .submit_verdicts(
                data(0.3, 1),
                Some(Instant::now() + Duration::from_millis(10)),
            )
            .unwrap();
        let _waiting = engine.submit_verdicts(data(0.3, 1), None).unwrap();
        assert_eq!(
            engine.submit_verdicts(data(0.3, 1), None).unwrap_err(),
            Busy::Full
        );
        assert!(running.blocking_recv().unwrap().is_ok());
        assert!(
            expired.blocking_recv().is_err(),
            "an expired job gets no answer"
        );
        drop(engine);
        // The expired job was not judged: one call for the first, one for the waiting one.
        assert_eq!(*judge.calls.lock().unwrap(), vec![1, 1]);
    }

    #[test]
    fn a_non_finite_or_out_of_range_p_is_an_error_never_a_verdict() {
        let judge = Arc::new(Recorder {
            calls: Mutex::new(Vec::new()),
            delay: Duration::ZERO,
        });
        let engine = Engine::start(judge, EngineConfig::default());
        for bad in [f32::NAN, f32::INFINITY, 1.5] {
            let rx = engine.submit_verdicts(data(bad, 2), None).unwrap();
            let e = rx.blocking_recv().unwrap().unwrap_err();
            assert!(e.contains("not a probability"), "{e}");
        }
        let ok = engine.submit_verdicts(data(0.25, 2), None).unwrap();
        assert_eq!(ok.blocking_recv().unwrap().unwrap().value, vec![0.25; 2]);
        // In one batch with a sane request, the bad one fails alone.
        let slow = Arc::new(Recorder {
            calls: Mutex::new(Vec::new()),
            delay: Duration::from_millis(60),
        });
        let engine = Engine::start(slow.clone(), EngineConfig::default());
        let first = engine.submit_verdicts(data(0.5, 1), None).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let bad = engine.submit_verdicts(data(f32::NAN, 2), None).unwrap();
        let good = engine.submit_verdicts(data(0.75, 2), None).unwrap();
        assert!(first.blocking_recv().unwrap().is_ok());
        assert!(bad.blocking_recv().unwrap().is_err());
        let g = good.blocking_recv().unwrap().unwrap();
        assert_eq!((g.value, g.batch_requests), (vec![0.75; 2], 2));
    }

    #[test]
    fn a_judge_without_descriptions_answers_with_an_error() {
        let judge = Arc::new(Recorder {
            calls: Mutex::new(Vec::new()),
            delay: Duration::ZERO,
        });
        let engine = Engine::start(judge, EngineConfig::default());
        let rx = engine
            .submit_descriptions(data(0.3, 2), vec![(1, true)], None)
            .unwrap();
        let e = rx.blocking_recv().unwrap().unwrap_err();
        assert!(e.contains("no descriptions"), "{e}");
    }
}
