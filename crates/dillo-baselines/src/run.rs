//! Running a baseline over a dataset split: examples with a teacher description, 3 demonstrations per
//! example drawn (seeded) from the train split of the same task, greedy generation with the student's
//! decoding settings, and one predictions table per method.
//!
//! A run is resumable: every finished example is appended (and flushed) to
//! `OUT/<method>.partial.jsonl`; a restarted run skips what is there (a torn last line is dropped).
//! `OUT/<method>.run.json` records the settings, and a rerun with other settings is refused.
//! `OUT/<method>.parquet` (the shared predictions schema, descriptions only) is written atomically at
//! the end of each run, and `OUT/<method>.prompt.txt` shows the first prompt.
use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use dillo_data::annotations::load_annotations;
use dillo_data::predictions::{write_predictions, PredictionRow};
use dillo_data::{AnnotationStatus, Dataset, Split, Splits};
use dillo_lm::generate::generate_from_ids;
use dillo_lm::{apply_chat_template, Backbone, ChatMessage, GenerationConfig};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::prompt::{build_prompt, clean_generation, Demo, Method, PromptInput, TaskText};
use crate::render::{last_instant, render_observation, ObservationText};
use crate::BaselineError;

/// Version of the prompts and of the cleaning of generations; part of a run's settings so a change
/// never mixes with old outputs.
pub const PROMPT_VERSION: u32 = 2;

/// One decision step as the baselines see it.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineExample {
    /// Episode id.
    pub episode_id: u64,
    /// Decision index within the episode.
    pub decision_index: u32,
    /// Task name.
    pub task: String,
    /// Target position.
    pub target: [f64; 3],
    /// `o_t` as text.
    pub obs_t: ObservationText,
    /// The true `o_{t+k}` as text.
    pub obs_tk: ObservationText,
    /// The teacher's description (demonstrations use it; the judge's reference).
    pub description: String,
}

impl BaselineExample {
    fn demo(&self) -> Demo {
        Demo {
            obs_t: self.obs_t.clone(),
            obs_tk: self.obs_tk.clone(),
            description: self.description.clone(),
        }
    }
}

/// The evaluated examples and the demonstration pools.
#[derive(Debug, Clone, Default)]
pub struct BaselineData {
    /// Examples of the evaluated split, in dataset order (the order `dillo predict` uses).
    pub examples: Vec<BaselineExample>,
    /// Train-split examples by task (the demonstration pools).
    pub train_by_task: BTreeMap<String, Vec<BaselineExample>>,
}

/// Loads the rows of `split` with an `ok` annotation of the set `annotations` (the references) and
/// the train pools. Uses `meta/splits.json`; without it every row is train, and `test` is an error.
pub fn load_baseline_data(
    dataset: &Dataset,
    annotations: &str,
    split: Split,
) -> Result<BaselineData, BaselineError> {
    let test = Splits::test_episodes_of(dataset, split)?;
    let ann = load_annotations(dataset, annotations)?;
    if ann.is_empty() {
        return Err(BaselineError::Config(format!(
            "{} has no annotations named '{annotations}'",
            dataset.root().display()
        )));
    }
    let mut data = BaselineData::default();
    for shard in &dataset.info().shards {
        for r in dataset.read_shard(shard)? {
            let Some(a) = ann.get(&(r.episode_id, r.decision_index)) else {
                continue;
            };
            if a.status != AnnotationStatus::Ok {
                continue;
            }
            let ex = BaselineExample {
                episode_id: r.episode_id,
                decision_index: r.decision_index,
                task: r.task.clone(),
                target: r.goal,
                obs_t: render_observation(&r, 0),
                obs_tk: render_observation(&r, last_instant(&r)),
                description: a.description.clone(),
            };
            let is_test = test.contains(&r.episode_id);
            if !is_test {
                data.train_by_task
                    .entry(r.task.clone())
                    .or_default()
                    .push(ex.clone());
            }
            if is_test == (split == Split::Test) {
                data.examples.push(ex);
            }
        }
    }
    Ok(data)
}

/// The demonstrations of `method` for `ex`: [`Method::demos`] distinct train examples of the same
/// task (never `ex` itself), drawn with a generator seeded by `seed` and the example's key, so FS
/// and CAP see the same demonstrations and a rerun the same prompt.
pub fn demos_for(
    data: &BaselineData,
    ex: &BaselineExample,
    method: Method,
    seed: u64,
) -> Result<Vec<Demo>, BaselineError> {
    let n = method.demos();
    if n == 0 {
        return Ok(Vec::new());
    }
    let pool: Vec<&BaselineExample> = data
        .train_by_task
        .get(&ex.task)
        .map(|p| {
            p.iter()
                .filter(|d| (d.episode_id, d.decision_index) != (ex.episode_id, ex.decision_index))
                .collect()
        })
        .unwrap_or_default();
    if pool.len() < n {
        return Err(BaselineError::Config(format!(
            "{} needs {n} train examples of task {} for demonstrations, the split has {}",
            method.as_str(),
            ex.task,
            pool.len()
        )));
    }
    let key = seed
        ^ ex.episode_id.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (ex.decision_index as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(key);
    Ok(rand::seq::index::sample(&mut rng, pool.len(), n)
        .into_iter()
        .map(|i| pool[i].demo())
        .collect())
}

/// The full prompt of `method` for `ex`.
pub fn prompt_for(
    data: &BaselineData,
    ex: &BaselineExample,
    method: Method,
    seed: u64,
) -> Result<String, BaselineError> {
    let input = PromptInput {
        task: TaskText::for_task(&ex.task)?,
        target: ex.target,
        obs_t: ex.obs_t.clone(),
        obs_tk: ex.obs_tk.clone(),
    };
    build_prompt(method, &input, &demos_for(data, ex, method, seed)?)
}

/// Something that continues a prompt with a description.
pub trait Describer {
    /// The model's identity (recorded with the run's settings).
    fn id(&self) -> String;
    /// Decoding settings (recorded with the run's settings).
    fn settings(&self) -> Value;
    /// The cleaned description for `prompt` (`None` when the model produced nothing usable).
    fn describe(&self, prompt: &str) -> Result<Option<String>, BaselineError>;
}

/// The student's backbone, decoding greedily with the student's settings (64 new tokens, repetition
/// penalty 1.15, no repeated 4-grams). With `chat`, the prompt is wrapped as a user turn of the Gemma
/// chat template; without (default; our Gemma-3-270M is the base model), it is continued as plain
/// text after BOS.
pub struct BackboneDescriber<'a> {
    bb: &'a Backbone,
    /// Decoding settings.
    pub gen: GenerationConfig,
    /// Wrap prompts in the chat template.
    pub chat: bool,
}

impl<'a> BackboneDescriber<'a> {
    /// The student's decoding settings on `bb`.
    pub fn new(bb: &'a Backbone, chat: bool) -> Self {
        BackboneDescriber {
            bb,
            gen: GenerationConfig {
                max_new_tokens: 64,
                repetition_penalty: 1.15,
                no_repeat_ngram_size: 4,
                ..Default::default()
            },
            chat,
        }
    }
}

impl Describer for BackboneDescriber<'_> {
    fn id(&self) -> String {
        let i = self.bb.info();
        format!("{} ({})", i.name, i.source)
    }

    fn settings(&self) -> Value {
        json!({"generation": self.gen, "chat_template": self.chat})
    }

    fn describe(&self, prompt: &str) -> Result<Option<String>, BaselineError> {
        let ids = if self.chat {
            let text = apply_chat_template(&[ChatMessage::new("user", prompt)], true)?;
            self.bb.tokenizer().encode(&text, false)
        } else {
            self.bb.tokenizer().encode(prompt, true)
        };
        let ctx = self.bb.config().max_position_embeddings;
        if ids.len() + self.gen.max_new_tokens > ctx {
            return Err(BaselineError::Config(format!(
                "prompt of {} tokens plus {} new tokens exceeds the model's context of {ctx}",
                ids.len(),
                self.gen.max_new_tokens
            )));
        }
        let out = generate_from_ids(self.bb, &ids, 1, None, &self.gen)?;
        Ok(clean_generation(
            &self.bb.tokenizer().decode(&out.tokens[0], true),
        ))
    }
}

/// Settings of a baseline run.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineConfig {
    /// At most this many examples, the first in dataset order (0 = all).
    pub limit: usize,
    /// Seed of the demonstration draw.
    pub seed: u64,
    /// Annotation set of the demonstrations' descriptions.
    pub annotations: String,
    /// Evaluated split (recorded with the settings).
    pub split: Split,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        BaselineConfig {
            limit: 0,
            seed: 0,
            annotations: "geometric".into(),
            split: Split::Test,
        }
    }
}

/// What a run of one method did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodReport {
    /// `zs`, `fs` or `cap`.
    pub method: String,
    /// Examples in the predictions table.
    pub examples: usize,
    /// Generated in this run.
    pub generated: usize,
    /// Taken from an earlier (killed or shorter) run.
    pub resumed: usize,
    /// Examples whose generation was empty (description null).
    pub empty: usize,
    /// The predictions table.
    pub predictions: PathBuf,
}

#[derive(Debug, Serialize, Deserialize)]
struct PartialLine {
    episode_id: u64,
    decision_index: u32,
    description: Option<String>,
}

fn run_settings(method: Method, describer: &dyn Describer, cfg: &BaselineConfig) -> Value {
    json!({
        "method": method.as_str(),
        "prompt_version": PROMPT_VERSION,
        "model": describer.id(),
        "decoding": describer.settings(),
        "seed": cfg.seed,
        "annotations": cfg.annotations,
        "split": cfg.split,
        "observations": "text: Gripper [hand xyz, opening] Object [xyz] from privileged chunk states",
    })
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), BaselineError> {
    dillo_data::dataset::write_atomic(path, bytes).map_err(BaselineError::from)
}

/// Reads the finished lines of a partial file (a torn or unreadable line ends it) and rewrites the
/// file with exactly those lines.
fn read_partial(path: &Path) -> Result<HashMap<(u64, u32), Option<String>>, BaselineError> {
    let mut done = HashMap::new();
    if !path.is_file() {
        return Ok(done);
    }
    let text = std::fs::read_to_string(path).map_err(|e| BaselineError::io(path, e))?;
    let mut good = String::new();
    for line in text.split_inclusive('\n') {
        if !line.ends_with('\n') {
            break;
        }
        let Ok(p) = serde_json::from_str::<PartialLine>(line) else {
            break;
        };
        done.insert((p.episode_id, p.decision_index), p.description);
        good.push_str(line);
    }
    if good.len() != text.len() {
        write_atomic(path, good.as_bytes())?;
    }
    Ok(done)
}

/// Runs `method` over `data.examples` (the first `cfg.limit`) into `out_dir`, resuming an earlier
/// run with the same settings. `on_progress(done, total)` is called after each example.
pub fn run_method(
    data: &BaselineData,
    method: Method,
    describer: &dyn Describer,
    cfg: &BaselineConfig,
    out_dir: &Path,
    mut on_progress: impl FnMut(usize, usize),
) -> Result<MethodReport, BaselineError> {
    std::fs::create_dir_all(out_dir).map_err(|e| BaselineError::io(out_dir, e))?;
    let name = method.as_str();
    let settings = run_settings(method, describer, cfg);
    let run_path = out_dir.join(format!("{name}.run.json"));
    if run_path.is_file() {
        let text =
            std::fs::read_to_string(&run_path).map_err(|e| BaselineError::io(&run_path, e))?;
        let old: Value = serde_json::from_str(&text).map_err(|e| BaselineError::Mismatch {
            path: run_path.clone(),
            message: format!("unreadable run settings ({e})"),
        })?;
        if old != settings {
            return Err(BaselineError::Mismatch {
                path: run_path,
                message: format!(
                    "this folder holds a {name} run with other settings ({old}); now: {settings}. \
                     Use another --out or delete the {name}.* files"
                ),
            });
        }
    } else {
        let text = serde_json::to_string_pretty(&settings).expect("JSON value");
        write_atomic(&run_path, text.as_bytes())?;
    }
    let examples: &[BaselineExample] = if cfg.limit > 0 {
        &data.examples[..cfg.limit.min(data.examples.len())]
    } else {
        &data.examples
    };
    if examples.is_empty() {
        return Err(BaselineError::Config(
            "no examples: the split has no annotated decision steps".into(),
        ));
    }
    let partial_path = out_dir.join(format!("{name}.partial.jsonl"));
    let mut done = read_partial(&partial_path)?;
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&partial_path)
        .map_err(|e| BaselineError::io(&partial_path, e))?;
    let total = examples.len();
    let mut resumed = 0;
    let mut generated = 0;
    for (i, ex) in examples.iter().enumerate() {
        let key = (ex.episode_id, ex.decision_index);
        if let Entry::Vacant(slot) = done.entry(key) {
            let prompt = prompt_for(data, ex, method, cfg.seed)?;
            if i == 0 {
                write_atomic(
                    &out_dir.join(format!("{name}.prompt.txt")),
                    prompt.as_bytes(),
                )?;
            }
            let description = describer.describe(&prompt)?;
            let line = serde_json::to_string(&PartialLine {
                episode_id: ex.episode_id,
                decision_index: ex.decision_index,
                description: description.clone(),
            })
            .expect("serializable");
            writeln!(file, "{line}")
                .and_then(|_| file.flush())
                .map_err(|e| BaselineError::io(&partial_path, e))?;
            slot.insert(description);
            generated += 1;
        } else {
            resumed += 1;
        }
        on_progress(i + 1, total);
    }
    let rows: Vec<PredictionRow> = examples
        .iter()
        .map(|ex| PredictionRow {
            episode_id: ex.episode_id,
            decision_index: ex.decision_index,
            method: name.into(),
            positive: None,
            p_positive: None,
            description: done[&(ex.episode_id, ex.decision_index)].clone(),
        })
        .collect();
    let empty = rows.iter().filter(|r| r.description.is_none()).count();
    let predictions = out_dir.join(format!("{name}.parquet"));
    write_predictions(&predictions, &rows)?;
    Ok(MethodReport {
        method: name.into(),
        examples: rows.len(),
        generated,
        resumed,
        empty,
        predictions,
    })
}
