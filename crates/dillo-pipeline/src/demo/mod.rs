//! The main job: describe-then-act on one MetaWorld task, end to end, on the embedded defaults.
//!
//! Stages (each cached in the run folder; a second run reuses what is still valid):
//! 1. `verify`: the shipped policy and student are checked against their manifest;
//! 2. `load`: policy, Gemma-3 backbone, student (their shapes must agree);
//! 3. `collect`: a fresh evaluation set from held-out task variants (MT1 seed 4042 by default;
//!    training data uses 42), rolled out by the shipped policy;
//! 4. `annotate`: the geometric teacher describes and judges every decision step from privileged
//!    states;
//! 5. `predict`: the student's verdict for every step and its description for a sample of them;
//!    scored as verdict accuracy (vs the teacher) and T2O (parsed description vs the true transition);
//! 6. `steer`: paired episodes on held-out variants: the base policy, the steered policy and the
//!    judge-free controls, all on the same decision streams. The judge is the shipped
//!    counterfactual critic (argmax of its predicted q) when the folder ships one, else the student;
//! 7. `rank`: the critic's within-state AUC, regret and calibration on freshly labelled held-out
//!    states (the counterfactual teacher on a few base-policy episodes).
use std::path::{Path, PathBuf};
use std::time::Instant;

use dillo_collect::{collect, CollectConfig};
use dillo_data::{Dataset, DecisionStep, PredictionRow};
use dillo_eval::ranking::RankingMetrics;
use dillo_eval::report::true_slots;
use dillo_eval::{g_parse, FidelityAccumulator, ParseMode, Slots, VerdictMetrics, VerdictSample};
use dillo_model::critic::MlpCritic;
use dillo_model::student::{DescribeWhich, EvalOptions};
use dillo_model::Student;
use dillo_policy::{checkpoint, Device, Policy};
use dillo_sim::{Task, TaskVariant};
use dillo_steer::eval::{paired_eval, Control, NamedControl, PairedReport};
use dillo_steer::Judge;
use dillo_steer::{Fallback, Selection, SteerConfig, Steerer};
use dillo_teacher::{annotate_dataset, GeometricTeacher, VerdictRule};
use serde::{Deserialize, Serialize};

use crate::manifest::{verify, Manifest};

pub mod scratch;
mod summary;
use crate::{PipelineError, Result};

/// Bumped whenever a cached artifact's contents change meaning (part of every cache key).
const CACHE_VERSION: u32 = 3;

/// Annotation set written into the evaluation dataset.
const TEACHER_SET: &str = "geometric";

/// Which shipped judge steers the demo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SteerJudge {
    /// `critic/`: the counterfactual critic (p = predicted q), under the argmax rule.
    Critic,
    /// `student/`: the DILLO student's verdicts.
    Student,
}

impl std::str::FromStr for SteerJudge {
    type Err = PipelineError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "critic" => Ok(SteerJudge::Critic),
            "student" => Ok(SteerJudge::Student),
            _ => Err(PipelineError::Config(format!(
                "unknown steering judge '{s}' (critic or student)"
            ))),
        }
    }
}

/// Settings of the demo. Every field has a documented default in [`DemoConfig::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoConfig {
    /// The task. Default drawer-open-v3.
    pub task: Task,
    /// Shipped checkpoints folder (with `MANIFEST.json`). Default `shipped/<task>`.
    pub shipped: PathBuf,
    /// Run folder for every artifact. Default `runs/demo/<task>`.
    pub run_dir: PathBuf,
    /// Episodes rolled out for the fresh evaluation set. Default 20.
    pub eval_episodes: usize,
    /// Decision steps of the evaluation set that also get a description (evenly spread). Default 48.
    pub described: usize,
    /// Paired episodes (every arm runs each). Default 200: enough to resolve a 20-point gain.
    pub steer_episodes: usize,
    /// The judge that steers. Default none: the critic when the shipped folder has one, else the
    /// student.
    pub steer_judge: Option<SteerJudge>,
    /// Judge-free control arms on the same episodes (see `dillo_steer::eval::Control::simple`).
    /// Default deterministic, medoid, random.
    pub controls: Vec<String>,
    /// Held-out base-policy episodes labelled by the counterfactual teacher to score the critic's
    /// ranking (0: skip). Default 12.
    pub rank_episodes: usize,
    /// MT1 seed of the held-out variants: the training data uses 42, the counterfactual critic's
    /// settings were chosen on 2042, the steering reports use 1042 and 3042, so the demo's 4042 is
    /// a set no training run or setting choice saw. Default 4042.
    pub variant_seed: u32,
    /// Seed of the policy's sampling. Default 0.
    pub seed: u64,
    /// Steering settings. Default: N = [`dillo_steer::ARGMAX_CANDIDATES`], R = 1, argmax of p
    /// (chosen for the critic on the validation variants, MT1 seed 2042: it beat the paper's
    /// first-positive rule, and N = 10 beat 5; see the README).
    pub steer: SteerConfig,
}

impl DemoConfig {
    /// The defaults above for `task`.
    pub fn new(task: Task) -> Self {
        Self {
            task,
            shipped: PathBuf::from("shipped").join(task.name()),
            run_dir: PathBuf::from("runs/demo").join(task.name()),
            eval_episodes: 20,
            described: 48,
            steer_episodes: 200,
            steer_judge: None,
            controls: vec!["deterministic".into(), "medoid".into(), "random".into()],
            rank_episodes: 12,
            variant_seed: 4042,
            seed: 0,
            steer: SteerConfig {
                n: dillo_steer::ARGMAX_CANDIDATES,
                rounds: 1,
                selection: Selection::ArgMax,
                fallback: Fallback::FirstCandidate,
                ..SteerConfig::default()
            },
        }
    }

    /// Check the settings (episodes at least 1, a valid steering configuration).
    pub fn validate(&self) -> Result<()> {
        if self.eval_episodes == 0 || self.steer_episodes == 0 {
            return Err(PipelineError::Config(
                "evaluation and steering episodes must be at least 1".into(),
            ));
        }
        Steerer::new(self.steer.clone()).map_err(|e| PipelineError::Config(e.to_string()))?;
        for c in &self.controls {
            dillo_steer::eval::Control::simple(c)
                .map_err(|e| PipelineError::Config(e.to_string()))?;
        }
        Ok(())
    }
}

/// What the demo reports to its caller while it runs.
pub trait Progress {
    /// A stage starts; `total` units of work (0 when unknown).
    fn start(&mut self, stage: &'static str, total: u64);
    /// `done` units of the current stage are finished.
    fn advance(&mut self, done: u64);
    /// The current stage ended; `summary` is one line for the log.
    fn finish(&mut self, summary: &str);
}

/// A [`Progress`] that ignores everything.
pub struct Silent;

impl Progress for Silent {
    fn start(&mut self, _: &'static str, _: u64) {}
    fn advance(&mut self, _: u64) {}
    fn finish(&mut self, _: &str) {}
}

/// One scored prediction, for the printed examples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExamplePrediction {
    pub episode_id: u64,
    pub decision_index: u32,
    pub description: String,
    pub p_positive: f64,
    pub positive: bool,
    pub teacher_description: String,
    pub teacher_positive: bool,
    /// Share of the slots the description mentions that agree with the true transition.
    pub t2o: Option<f64>,
}

/// Wall time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTime {
    pub stage: String,
    pub seconds: f64,
    /// True when the stage's artifact was reused from an earlier run.
    pub cached: bool,
}

/// What the demo measured of the student (when the shipped folder has one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudentEval {
    /// Decision steps in the evaluation set, and how many got a description.
    pub eval_steps: usize,
    pub described_steps: usize,
    /// Verdict accuracy and balanced accuracy against the geometric teacher.
    pub verdict_acc: f64,
    pub verdict_balanced_acc: f64,
    /// Teacher's positive share on the evaluation set (the majority baseline is max(p, 1 - p)).
    pub teacher_positive_share: f64,
    /// T2O with the improved parser (and the paper's reference parser).
    pub t2o: Option<f64>,
    pub t2o_reference: Option<f64>,
    /// T2T: parsed prediction vs parsed teacher text (improved parser).
    pub t2t: Option<f64>,
    /// Mean milliseconds per student verdict call (one candidate) and per description.
    pub verdict_ms_mean: f64,
    pub describe_ms_mean: f64,
    pub examples: Vec<ExamplePrediction>,
}

/// Everything the demo measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoReport {
    pub task: String,
    pub manifest: Manifest,
    /// The student's verdicts and descriptions (None when the folder ships no student).
    pub student: Option<StudentEval>,
    pub steering: PairedReport,
    pub steer_config: SteerConfig,
    /// The judge that steered (`critic` or `student`).
    pub steer_judge: SteerJudge,
    /// The critic's ranking of held-out candidates against the counterfactual teacher.
    pub ranking: Option<RankingMetrics>,
    pub stages: Vec<StageTime>,
    pub wall_s: f64,
}

/// A JSON artifact with the key of the inputs that made it: reused only when the key matches.
#[derive(Serialize, Deserialize)]
struct Cached<T> {
    /// What the artifact was made from.
    key: serde_json::Value,
    value: T,
}

fn read_cached<T: for<'de> Deserialize<'de>>(path: &Path, key: &serde_json::Value) -> Option<T> {
    let text = std::fs::read_to_string(path).ok()?;
    let c: Cached<T> = serde_json::from_str(&text).ok()?;
    (&c.key == key).then_some(c.value)
}

fn write_cached<T: Serialize>(path: &Path, key: &serde_json::Value, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(&Cached {
        key: key.clone(),
        value,
    })
    .expect("serialisable");
    dillo_data::dataset::write_atomic(path, text.as_bytes())
        .map_err(|e| PipelineError::artifact(path, e))
}

struct Timer<'a> {
    stages: &'a mut Vec<StageTime>,
}

impl Timer<'_> {
    fn run<T>(&mut self, stage: &str, f: impl FnOnce() -> Result<(T, bool)>) -> Result<T> {
        let t = Instant::now();
        let (v, cached) = f()?;
        self.stages.push(StageTime {
            stage: stage.into(),
            seconds: t.elapsed().as_secs_f64(),
            cached,
        });
        Ok(v)
    }
}

/// Forwards finished episode pairs to a [`Progress`].
struct EpisodeProgress<'a>(&'a mut dyn Progress);

impl dillo_steer::eval::EvalObserver for EpisodeProgress<'_> {
    fn episode_done(&mut self, done: usize) {
        self.0.advance(done as u64);
    }
}

/// Load the student for `policy`, refusing a shape mismatch with a clear message.
pub fn load_student(dir: &Path, policy: &dyn Policy) -> Result<Student> {
    let meta = Student::read_meta(dir).map_err(|e| PipelineError::artifact(dir, e))?;
    check_student_fits(
        dir,
        &meta,
        policy.latent_dim(),
        policy.k() * policy.action_dim(),
    )?;
    load_saved_student(dir)
}

/// Refuse the student at `dir` (its `config.json` read as `meta`) unless it reads latents of
/// `latent_dim` values and chunks of `chunk_dim` (`k x action_dim`) values.
pub(crate) fn check_student_fits(
    dir: &Path,
    meta: &dillo_model::checkpoint::CheckpointMeta,
    latent_dim: usize,
    chunk_dim: usize,
) -> Result<()> {
    if meta.latent_dim != latent_dim || meta.chunk_dim != chunk_dim {
        return Err(PipelineError::artifact(
            dir,
            format!(
                "student expects D_z={} and chunks of {} values, the policy gives D_z={latent_dim} and k x action_dim = {chunk_dim}",
                meta.latent_dim, meta.chunk_dim
            ),
        ));
    }
    Ok(())
}

/// Load the student saved in `dir` on the backbone its configuration names (the cached Gemma-3 270M
/// when it names none).
pub fn load_saved_student(dir: &Path) -> Result<Student> {
    let meta = Student::read_meta(dir).map_err(|e| PipelineError::artifact(dir, e))?;
    Student::load(dir, backbone_for(&meta.student.backbone)?)
        .map_err(|e| PipelineError::artifact(dir, e))
}

/// The backbone a student configuration names: a `.gguf` file or a Hugging Face folder, or the
/// cached Gemma-3 270M when it names none.
pub fn backbone_for(name: &str) -> Result<dillo_lm::Backbone> {
    let opts = dillo_lm::LoadOptions::default();
    if name.is_empty() {
        dillo_lm::load_default(&opts)
    } else {
        dillo_lm::load_backbone(Path::new(name), &opts)
    }
    .map_err(|e| PipelineError::stage("load", format!("backbone: {e} (run `make setup`)")))
}

/// Load the shipped critic for `policy` (its input sizes checked).
pub fn load_critic(dir: &Path, policy: &dyn Policy) -> Result<MlpCritic> {
    if !dir.is_dir() {
        return Err(PipelineError::artifact(
            dir,
            "no critic shipped here: steer with the student (--steer-judge student) or ship one \
             (dillo counterfactual ship)",
        ));
    }
    load_critic_for(dir, policy)
}

/// Load the critic saved in `dir` and check that it takes `policy`'s latents and chunks.
pub(crate) fn load_critic_for(dir: &Path, policy: &dyn Policy) -> Result<MlpCritic> {
    let c = MlpCritic::load(dir).map_err(|e| PipelineError::artifact(dir, e))?;
    let (dz, da) = c.dims();
    if dz != policy.latent_dim() || da != policy.k() * policy.action_dim() {
        return Err(PipelineError::artifact(
            dir,
            format!(
                "critic takes D_z={dz} and chunks of {da} values, the policy gives {} and {}",
                policy.latent_dim(),
                policy.k() * policy.action_dim()
            ),
        ));
    }
    Ok(c)
}

/// Label `cfg.rank_episodes` held-out base episodes with the counterfactual teacher (cached in the
/// run folder) and score the critic's ranking on them.
fn rank_critic(
    cfg: &DemoConfig,
    critic: &MlpCritic,
    policy: &dyn Policy,
    shipped_key: &serde_json::Value,
) -> Result<(RankingMetrics, bool)> {
    use dillo_teacher::counterfactual::CounterfactualConfig;
    use dillo_teacher::labelling::{label_run, LabelRunConfig};
    let dir = cfg.run_dir.join("rank-groups");
    let run = LabelRunConfig {
        teacher: CounterfactualConfig {
            n: cfg.steer.n,
            // a seed apart from the steering episodes' streams
            seed: cfg.seed.wrapping_add(1),
            ..CounterfactualConfig::default()
        },
        episodes: cfg.rank_episodes,
        episodes_per_unit: 1,
        workers: 2,
        ..LabelRunConfig::default()
    };
    let task = cfg.task;
    let make_env =
        move || -> std::result::Result<Box<dyn dillo_sim::Env>, dillo_teacher::TeacherError> {
            dillo_sim::MetaWorldEnv::new(task)
                .map(|e| Box::new(e) as Box<dyn dillo_sim::Env>)
                .map_err(|e| dillo_teacher::TeacherError::Config(e.to_string()))
        };
    let variants = TaskVariant::mt1_all(cfg.task, cfg.variant_seed);
    let provenance = serde_json::json!({"version": CACHE_VERSION, "shipped": shipped_key, "variant_seed": cfg.variant_seed});
    // labels of other shipped checkpoints or settings are stale: label again
    if let Ok(old) = dillo_data::groups::GroupsDir::open(&dir) {
        if old.info().config["inputs"] != provenance
            || old.info().config["teacher"] != serde_json::to_value(&run.teacher).expect("json")
            || old.info().config["episodes"] != run.episodes
        {
            std::fs::remove_dir_all(&dir).map_err(|e| PipelineError::io(&dir, e))?;
        }
    }
    let r = label_run(
        &dir,
        &make_env,
        policy,
        cfg.task.name(),
        &dillo_sim::Start::variants(&variants),
        provenance,
        &run,
        &|_, _| {},
    )
    .map_err(|e| PipelineError::stage("rank", e))?;
    let m = crate::counterfactual::evaluate_critic(critic, &[dir.as_path()])?;
    Ok((m, r.units_labelled == 0))
}

/// The student's part of the demo: a fresh held-out evaluation set (collect, annotate), its
/// verdicts for every step and descriptions for a sample, scored against the teacher and the
/// simulator.
fn evaluate_student(
    cfg: &DemoConfig,
    student: &Student,
    policy_dir: &Path,
    shipped_key: &serde_json::Value,
    timer: &mut Timer<'_>,
    progress: &mut dyn Progress,
) -> Result<StudentEval> {
    // --- collect + annotate: a fresh held-out evaluation set -----------------------------
    let mut ccfg = CollectConfig::new(cfg.task, vec![policy_dir.to_path_buf()], cfg.eval_episodes);
    ccfg.variant_seed = cfg.variant_seed;
    ccfg.seed = cfg.seed;
    ccfg.episodes_per_shard = 2;
    // one folder per collection configuration, so a changed setting collects anew instead of
    // being refused by the earlier folder
    let data_dir = cfg.run_dir.join(format!(
        "eval-data-{}-{}-{}",
        cfg.variant_seed, cfg.seed, cfg.eval_episodes
    ));
    let units = ccfg.units().len() as u64;
    progress.start("collect", units);
    let dataset = timer.run("collect", || {
        let report = collect(&ccfg, &data_dir, |p| {
            // The callback runs on the collector's workers: progress is printed by the caller.
            let _ = p;
            true
        })
        .map_err(|e| PipelineError::stage("collect", e))?;
        let ds = Dataset::open(&data_dir).map_err(|e| PipelineError::stage("collect", e))?;
        Ok((ds, report.units_skipped == report.units_total))
    })?;
    progress.finish(&format!(
        "{} decision steps from {} held-out episodes",
        dataset.info().total_tuples,
        cfg.eval_episodes
    ));

    let shards = dataset.info().shards.len() as u64;
    progress.start("annotate", shards);
    timer.run("annotate", || {
        let teacher = GeometricTeacher::new(VerdictRule::Progress, 42);
        let r = annotate_dataset(&dataset, &teacher, TEACHER_SET, |d, _| {
            progress.advance(d as u64)
        })
        .map_err(|e| PipelineError::stage("annotate", e))?;
        Ok(((), r.shards_done == 0))
    })?;
    progress.finish("geometric teacher: descriptions and verdicts");

    // --- predict: verdicts for every step, descriptions for a sample ------------------------
    let rows = dataset
        .read_all()
        .map_err(|e| PipelineError::stage("predict", e))?;
    let examples =
        dillo_model::example::load_examples(&dataset, TEACHER_SET, dillo_data::Split::Train)
            .map_err(|e| PipelineError::stage("predict", e))?;
    if examples.is_empty() {
        return Err(PipelineError::stage(
            "predict",
            "the evaluation set has no annotated steps",
        ));
    }
    let described: std::collections::BTreeSet<usize> = (0..cfg.described.min(examples.len()))
        .map(|i| i * examples.len() / cfg.described.min(examples.len()))
        .collect();
    let pred_path = cfg.run_dir.join("predictions.json");
    let pred_key = serde_json::json!({
        "version": CACHE_VERSION, "shipped": shipped_key, "dataset": dataset.info().total_tuples, "described": cfg.described,
        "collect": ccfg,
    });
    progress.start("predict", examples.len() as u64);
    let (preds, verdict_ms, describe_ms): (Vec<PredictionRow>, f64, f64) =
        timer.run("predict", || {
            if let Some(v) = read_cached(&pred_path, &pred_key) {
                return Ok((v, true));
            }
            let (mut out, mut v_ms, mut d_ms) = (Vec::with_capacity(examples.len()), 0.0, 0.0);
            for (i, e) in examples.iter().enumerate() {
                let describe = described.contains(&i);
                let opts = EvalOptions {
                    describe: if describe {
                        DescribeWhich::All
                    } else {
                        DescribeWhich::None
                    },
                    ..EvalOptions::default()
                };
                let t = Instant::now();
                let p = student
                    .evaluate(&e.task, &e.latent, std::slice::from_ref(&e.chunk), &opts)
                    .map_err(|err| PipelineError::stage("predict", err))?
                    .remove(0);
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if describe {
                    d_ms += ms;
                } else {
                    v_ms += ms;
                }
                out.push(PredictionRow {
                    episode_id: e.episode_id,
                    decision_index: e.decision_index,
                    method: "dillo".into(),
                    positive: Some(p.positive),
                    p_positive: Some(p.p_positive),
                    description: p.description,
                });
                progress.advance(i as u64 + 1);
            }
            let n_desc = described.len().max(1) as f64;
            let n_verd = (examples.len() - described.len()).max(1) as f64;
            let v = (out, v_ms / n_verd, d_ms / n_desc);
            write_cached(&pred_path, &pred_key, &v)?;
            Ok((v, false))
        })?;
    let rows_by_key: std::collections::HashMap<(u64, u32), &DecisionStep> = rows
        .iter()
        .map(|r| ((r.episode_id, r.decision_index), r))
        .collect();
    let (mut t2o, mut t2o_ref, mut t2t) = (
        FidelityAccumulator::t2o(),
        FidelityAccumulator::t2o(),
        FidelityAccumulator::t2t(),
    );
    let mut verdicts = Vec::with_capacity(examples.len());
    let mut scored = Vec::new();
    for (e, p) in examples.iter().zip(&preds) {
        let positive = p.positive.unwrap_or(false);
        verdicts.push(VerdictSample {
            truth: e.positive,
            predicted: positive,
            p_positive: p.p_positive,
        });
        let Some(desc) = &p.description else { continue };
        let truth = true_slots(rows_by_key[&(e.episode_id, e.decision_index)]);
        let parsed = g_parse(desc, ParseMode::Improved);
        let score = t2o.add(&parsed, &truth);
        t2o_ref.add(&g_parse(desc, ParseMode::Reference), &truth);
        let teacher: Slots = g_parse(&e.description, ParseMode::Improved);
        t2t.add(&parsed, &teacher);
        scored.push(ExamplePrediction {
            episode_id: e.episode_id,
            decision_index: e.decision_index,
            description: desc.clone(),
            p_positive: p.p_positive.unwrap_or(f64::NAN),
            positive,
            teacher_description: e.description.clone(),
            teacher_positive: e.positive,
            t2o: score,
        });
    }
    let n = examples.len() as f64;
    let metrics = VerdictMetrics::compute(&verdicts);
    let verdict_acc = metrics.accuracy.unwrap_or(f64::NAN);
    progress.finish(&format!(
        "{} verdicts, {} descriptions; verdict accuracy {:.1} %",
        examples.len(),
        described.len(),
        100.0 * verdict_acc
    ));

    // Three examples with distinct descriptions: a right Positive, a wrong verdict, a right Negative
    // (when the set has them), then whatever comes first.
    let mut examples_out: Vec<ExamplePrediction> = Vec::new();
    let wanted: [&dyn Fn(&ExamplePrediction) -> bool; 4] = [
        &|x| x.positive && x.teacher_positive,
        &|x| x.positive != x.teacher_positive,
        &|x| !x.positive && !x.teacher_positive,
        &|_| true,
    ];
    for (i, want) in wanted.iter().enumerate() {
        // one example from each of the first three kinds, then fill up from any
        let room = if i < 3 { 1 } else { 3 };
        let mut taken = 0;
        for x in &scored {
            if taken == room || examples_out.len() == 3 {
                break;
            }
            if want(x) && !examples_out.iter().any(|y| y.description == x.description) {
                examples_out.push(x.clone());
                taken += 1;
            }
        }
    }
    let positives = examples.iter().filter(|e| e.positive).count() as f64;
    Ok(StudentEval {
        eval_steps: examples.len(),
        described_steps: described.len(),
        verdict_acc,
        verdict_balanced_acc: metrics.balanced_accuracy.unwrap_or(f64::NAN),
        teacher_positive_share: positives / n,
        t2o: t2o.overall(),
        t2o_reference: t2o_ref.overall(),
        t2t: t2t.overall(),
        verdict_ms_mean: verdict_ms,
        describe_ms_mean: describe_ms,
        examples: examples_out,
    })
}

/// Run the demo.
pub fn run_demo(cfg: &DemoConfig, progress: &mut dyn Progress) -> Result<DemoReport> {
    cfg.validate()?;
    let start = Instant::now();
    let mut stages = Vec::new();
    let mut timer = Timer {
        stages: &mut stages,
    };
    std::fs::create_dir_all(&cfg.run_dir).map_err(|e| PipelineError::io(&cfg.run_dir, e))?;

    progress.start("verify", 0);
    let manifest = timer.run("verify", || Ok((verify(&cfg.shipped)?, false)))?;
    if manifest.task != cfg.task.name() {
        return Err(PipelineError::artifact(
            &cfg.shipped,
            format!("shipped for {}, not {}", manifest.task, cfg.task),
        ));
    }
    progress.finish(&format!("{} files verified", manifest.files.len()));
    let policy_dir = cfg.shipped.join("policy");
    let student_dir = cfg.shipped.join("student");
    // Every cached artifact depends on exactly these shipped bytes.
    let shipped_key = serde_json::to_value(&manifest.files).expect("serialisable");

    progress.start("load", 0);
    let has_student = student_dir.is_dir();
    let (policy, student) = timer.run("load", || {
        let policy = checkpoint::load_any(&policy_dir, &Device::Cpu)
            .map_err(|e| PipelineError::artifact(&policy_dir, e))?;
        let student = if has_student {
            Some(load_student(&student_dir, policy.as_ref())?)
        } else {
            None
        };
        Ok(((policy, student), false))
    })?;
    // A student trained on candidate groups alone judges but was never taught to describe, and
    // its verdicts estimate q, not the geometric teacher's label: the description and verdict
    // scores do not apply to it.
    let verdicts_only = has_student
        && Student::read_meta(&student_dir)
            .ok()
            .and_then(|m| crate::counterfactual::GroupStudentRecord::of(&m.provenance))
            .is_some();
    progress.finish(match (has_student, verdicts_only) {
        (true, false) => "policy, backbone and student loaded",
        (true, true) => {
            "policy, backbone and student loaded; the student was trained on candidate groups \
             only: no descriptions or verdict accuracy"
        }
        (false, _) => "policy loaded; no student shipped: no descriptions or verdict accuracy",
    });
    let student_eval = match &student {
        Some(s) if !verdicts_only => Some(evaluate_student(
            cfg,
            s,
            &policy_dir,
            &shipped_key,
            &mut timer,
            progress,
        )?),
        _ => None,
    };

    // --- steer: paired base vs steered episodes ---------------------------------------------
    let steer_path = cfg.run_dir.join("steering.json");
    let steer_key = serde_json::json!({
        "version": CACHE_VERSION, "shipped": shipped_key, "episodes": cfg.steer_episodes, "variant_seed": cfg.variant_seed,
        "seed": cfg.seed, "steer": cfg.steer, "judge": cfg.steer_judge, "controls": cfg.controls,
    });
    let steer_judge = cfg
        .steer_judge
        .unwrap_or(if cfg.shipped.join("critic").is_dir() {
            SteerJudge::Critic
        } else {
            SteerJudge::Student
        });
    let critic = match steer_judge {
        SteerJudge::Student => None,
        SteerJudge::Critic => Some(load_critic(&cfg.shipped.join("critic"), policy.as_ref())?),
    };
    let judge: &dyn Judge = match (&critic, &student) {
        (Some(c), _) => c,
        (None, Some(s)) => s,
        (None, None) => {
            return Err(PipelineError::artifact(
                &cfg.shipped,
                "ships neither a critic nor a student: nothing to steer with",
            ))
        }
    };
    progress.start("steer", cfg.steer_episodes as u64);
    let steering: PairedReport = timer.run("steer", || {
        if let Some(v) = read_cached(&steer_path, &steer_key) {
            return Ok((v, true));
        }
        let steerer =
            Steerer::new(cfg.steer.clone()).map_err(|e| PipelineError::Config(e.to_string()))?;
        // Held-out variants not used by the evaluation set's episodes.
        let variants: Vec<TaskVariant> = TaskVariant::mt1_all(cfg.task, cfg.variant_seed)
            .into_iter()
            .cycle()
            .skip(cfg.eval_episodes)
            .take(cfg.steer_episodes)
            .collect();
        let simple: Vec<(&str, Control)> = cfg
            .controls
            .iter()
            .map(|c| Ok((c.as_str(), Control::simple(c)?)))
            .collect::<std::result::Result<_, dillo_steer::SteerError>>()
            .map_err(|e| PipelineError::Config(e.to_string()))?;
        let controls: Vec<NamedControl> = simple
            .into_iter()
            .map(|(name, control)| NamedControl { name, control })
            .collect();
        let r = paired_eval(
            policy.as_ref(),
            judge,
            &steerer,
            cfg.task,
            &variants,
            cfg.seed,
            &controls,
            &mut EpisodeProgress(&mut *progress),
        )
        .map_err(|e| PipelineError::stage("steer", e))?;
        write_cached(&steer_path, &steer_key, &r)?;
        Ok((r, false))
    })?;
    progress.finish(&format!(
        "base {}/{} vs steered {}/{}",
        steering.base.successes,
        steering.base.episodes,
        steering.steered.successes,
        steering.steered.episodes
    ));

    // --- rank: the critic against the counterfactual teacher on fresh held-out states ------
    let ranking = match (&critic, cfg.rank_episodes) {
        (Some(c), n) if n > 0 => {
            progress.start("rank", 0);
            let m = timer.run("rank", || {
                let (m, cached) = rank_critic(cfg, c, policy.as_ref(), &shipped_key)?;
                Ok((m, cached))
            })?;
            progress.finish(&format!(
                "{} held-out states: within-state AUC {:.3}",
                m.groups, m.within_state_auc
            ));
            Some(m)
        }
        _ => None,
    };

    let report = DemoReport {
        task: cfg.task.name().into(),
        manifest,
        student: student_eval,
        steering,
        steer_config: cfg.steer.clone(),
        steer_judge,
        ranking,
        stages,
        wall_s: start.elapsed().as_secs_f64(),
    };
    let out = cfg.run_dir.join("demo-report.json");
    let text = serde_json::to_string_pretty(&report).expect("serialisable");
    dillo_data::dataset::write_atomic(&out, text.as_bytes())
        .map_err(|e| PipelineError::artifact(&out, e))?;
    Ok(report)
}
