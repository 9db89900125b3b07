//! A `dillo train` run in its output folder: the student made or resumed as the folder and the
//! configuration say, trained by [`crate::train::train`], checkpointed so that a killed run
//! continues where it stopped.
//!
//! The folder (`TrainConfig::out`):
//! - `checkpoint/`, `optimizer.safetensors`, `train_state.json`: the last checkpoint, AdamW's
//!   moments and where the run is; the state file is written last, so it is what makes a
//!   checkpoint count;
//! - `after-stage1/`, `after-stage2/`: each finished stage's student (a later run starts from one
//!   with `init_from`);
//! - `train_log.jsonl`: one [`LogEntry`] per line, appended across resumed parts;
//! - `student/`: the final student, with the run's provenance and stage reports.
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dillo_data::{Dataset, Split};

use crate::example::load_examples;
use crate::train::{train, LogEntry, Resume, StageReport, TrainState};
use crate::{Example, ModelError, Normalizer, Result, Student, TrainConfig};
use dillo_nn::OptimizerState;

/// The files of a run folder.
#[derive(Debug, Clone, PartialEq)]
pub struct RunFolder {
    root: PathBuf,
}

impl RunFolder {
    /// The folder at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// The last checkpoint's student.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// Where the run is ([`TrainState`] as JSON).
    pub fn state(&self) -> PathBuf {
        self.root.join("train_state.json")
    }
    /// AdamW's moments at the last checkpoint.
    pub fn optimizer(&self) -> PathBuf {
        self.root.join("optimizer.safetensors")
    }
    /// The student after finished stage `stage`.
    pub fn after_stage(&self, stage: u8) -> PathBuf {
        self.root.join(format!("after-stage{stage}"))
    }
    /// The JSONL training log.
    pub fn log(&self) -> PathBuf {
        self.root.join("train_log.jsonl")
    }
    /// The final student.
    pub fn student(&self) -> PathBuf {
        self.root.join("student")
    }
}

/// How a run began.
#[derive(Debug, Clone, PartialEq)]
pub enum RunStart {
    /// From the folder's last checkpoint.
    Resumed(TrainState),
    /// From the student at `init_from` (its architecture, the configuration's verdict mode).
    InitFrom(PathBuf),
    /// A fresh student of the configuration's architecture.
    Fresh,
}

/// Where a `dillo train` student came from: the provenance of its checkpoints.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainProvenance {
    /// The dataset folder.
    pub data: String,
    /// The annotation set it was trained on.
    pub annotations: String,
    /// Training examples.
    pub train_examples: usize,
    /// Validation examples.
    pub val_examples: usize,
    /// The run's configuration, as it was written (older runs' fields may differ from today's
    /// [`TrainConfig`], so it is kept as written).
    #[serde(default)]
    pub config: serde_json::Value,
}

/// The provenance of a finished run's final student (`student/`): where it came from, its stage
/// reports and the wall time of this part of the run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunRecord {
    /// Data and configuration.
    pub provenance: TrainProvenance,
    /// One report per stage trained.
    pub stages: Vec<crate::train::StageReport>,
    /// Wall time, seconds.
    pub wall_s: f64,
}

impl RunRecord {
    /// The record in a student's saved provenance, when a `dillo train` run wrote it.
    pub fn of(provenance: &serde_json::Value) -> Option<Self> {
        serde_json::from_value(provenance.clone()).ok()
    }
}

/// What a finished run reports.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// How it began.
    pub start: RunStart,
    /// One report per stage trained in this part of the run.
    pub stages: Vec<StageReport>,
    /// The final student's folder.
    pub student: PathBuf,
    /// Training and validation examples.
    pub train_examples: usize,
    pub val_examples: usize,
}

/// The run's training examples (the dataset's train split, capped at `max_train_examples`) and
/// validation examples (its test split; none when it has no split).
pub fn load_run_examples(cfg: &TrainConfig) -> Result<(Vec<Example>, Vec<Example>)> {
    if cfg.data.is_empty() {
        return Err(ModelError::Config(
            "the configuration needs `data = \"DATASET_DIR\"`".into(),
        ));
    }
    let ds = Dataset::open(Path::new(&cfg.data))?;
    let mut train_ex = load_examples(&ds, &cfg.annotations, Split::Train)?;
    if cfg.max_train_examples > 0 {
        train_ex.truncate(cfg.max_train_examples);
    }
    let val_ex = load_examples(&ds, &cfg.annotations, Split::Test).unwrap_or_default();
    Ok((train_ex, val_ex))
}

/// Train `cfg`'s student on `train_ex` (validated on `val_ex`) in the folder `cfg.out`, resuming
/// its last checkpoint when there is one. `load_backbone` loads a backbone by the name a student
/// configuration holds (empty: the default one); `on_start` hears how the run began, `on_log`
/// every log line (also appended to the log file).
pub fn run_training(
    cfg: &TrainConfig,
    train_ex: &[Example],
    val_ex: &[Example],
    load_backbone: impl Fn(&str) -> Result<dillo_lm::Backbone>,
    on_start: impl FnOnce(&RunStart),
    mut on_log: impl FnMut(&LogEntry),
) -> Result<RunSummary> {
    cfg.validate()?;
    let folder = RunFolder::new(&cfg.out);
    std::fs::create_dir_all(folder.root()).map_err(|e| ModelError::io(folder.root(), e))?;
    let (mut student, resume, start) = open_student(cfg, &folder, train_ex, &load_backbone)?;
    on_start(&start);
    let log_path = folder.log();
    let mut log_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| ModelError::io(&log_path, e))?;
    let provenance = serde_json::to_value(TrainProvenance {
        data: cfg.data.clone(),
        annotations: cfg.annotations.clone(),
        train_examples: train_ex.len(),
        val_examples: val_ex.len(),
        config: serde_json::to_value(cfg).expect("a training configuration serialises"),
    })
    .expect("provenance serialises");
    let started = Instant::now();
    let mut log_error = None;
    let stages = train(
        &mut student,
        train_ex,
        val_ex,
        cfg,
        resume,
        |s, state, optimizer| save_checkpoint(&folder, s, state, optimizer, &provenance),
        |entry| {
            let line = serde_json::to_string(entry).expect("a log entry serialises");
            if let Err(e) = writeln!(log_file, "{line}") {
                log_error.get_or_insert(e);
            }
            on_log(entry);
        },
    )?;
    if let Some(e) = log_error {
        return Err(ModelError::io(&log_path, e));
    }
    let student_dir = folder.student();
    let record = RunRecord {
        provenance: serde_json::from_value(provenance).expect("just written"),
        stages: stages.clone(),
        wall_s: started.elapsed().as_secs_f64(),
    };
    student.save(
        &student_dir,
        serde_json::to_value(&record).expect("a run record serialises"),
    )?;
    Ok(RunSummary {
        start,
        stages,
        student: student_dir,
        train_examples: train_ex.len(),
        val_examples: val_ex.len(),
    })
}

/// The student the run continues: the folder's checkpoint, else `init_from`, else a fresh one.
fn open_student(
    cfg: &TrainConfig,
    folder: &RunFolder,
    train_ex: &[Example],
    load_backbone: &impl Fn(&str) -> Result<dillo_lm::Backbone>,
) -> Result<(Student, Option<Resume>, RunStart)> {
    let (ckpt, state_path) = (folder.checkpoint(), folder.state());
    if ckpt.join("config.json").is_file() && state_path.is_file() {
        let text =
            std::fs::read_to_string(&state_path).map_err(|e| ModelError::io(&state_path, e))?;
        let state: TrainState = serde_json::from_str(&text).map_err(|e| {
            ModelError::Config(format!(
                "{}: not a training state: {e}",
                state_path.display()
            ))
        })?;
        let student = Student::load(&ckpt, load_backbone(&cfg.student.backbone)?)?;
        let opt_path = folder.optimizer();
        let optimizer = if opt_path.is_file() {
            Some(OptimizerState::load(&opt_path, student.device())?)
        } else {
            None
        };
        return Ok((
            student,
            Some(Resume { state, optimizer }),
            RunStart::Resumed(state),
        ));
    }
    if !cfg.init_from.is_empty() {
        let from = Path::new(&cfg.init_from);
        let meta = Student::read_meta(from)?;
        let bb = load_backbone(&meta.student.backbone)?;
        let student = Student::load_as(from, bb, Some(cfg.student.verdict))?;
        return Ok((student, None, RunStart::InitFrom(from.to_path_buf())));
    }
    let bb = load_backbone(&cfg.student.backbone)?;
    let vocab = Student::description_vocab(&bb, train_ex.iter().map(|e| e.description.clone()));
    let norm = Normalizer::fit(train_ex)?;
    let student = Student::new(bb, cfg.student.clone(), norm, vocab)?;
    Ok((student, None, RunStart::Fresh))
}

/// One checkpoint: the student, AdamW's moments (so that a resumed stage continues exactly), a
/// finished stage's student as `after-stageN`, and the state file last.
fn save_checkpoint(
    folder: &RunFolder,
    student: &Student,
    state: TrainState,
    optimizer: &OptimizerState,
    provenance: &serde_json::Value,
) -> Result<()> {
    student.save(&folder.checkpoint(), provenance.clone())?;
    optimizer.save(&folder.optimizer())?;
    if state.step == 0 && state.stage >= 2 {
        student.save(&folder.after_stage(state.stage - 1), provenance.clone())?;
    }
    let text = serde_json::to_string(&state).expect("a training state serialises");
    dillo_atomic::write_file(&folder.state(), text.as_bytes())
        .map_err(|e| ModelError::io(e.path, e.source))
}
