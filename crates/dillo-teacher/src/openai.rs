//! A teacher behind any OpenAI-compatible `/v1/chat/completions` server, prompted with the schema of
//! the paper's appendix and the privileged states of the chunk.
//!
//! Requests go through [`dillo_openai::ChatClient`]: every answer is cached on disk, keyed by the SHA-256
//! of the request (and the attempt number), so a rerun never pays twice. Failing requests are retried
//! with exponential backoff; an answer without a description or a verdict line counts as a failure and
//! is retried too.
use std::path::PathBuf;
use std::time::Duration;

use dillo_data::{ChunkStates, DecisionStep, Verdict};
use dillo_openai::{parallel_map, ChatClient, ClientConfig, ClientError};

use crate::TaskInfo;
use crate::{Teacher, TeacherError, TeacherOutput};

/// Settings of the OpenAI-compatible teacher.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenAiConfig {
    /// Base URL up to and including `/v1`, e.g. `http://127.0.0.1:8080/v1`.
    pub base_url: String,
    /// Model name sent with each request.
    pub model: String,
    /// Environment variable holding the API key; unset or empty sends no Authorization header.
    /// Default `OPENAI_API_KEY`.
    pub api_key_env: String,
    /// Per-request timeout. Default 60 s.
    pub timeout: Duration,
    /// Attempts per decision step (the authors: 3). Default 3.
    pub attempts: u32,
    /// Wait before the first retry, doubled each time (the authors: 5 s). Default 5 s.
    pub backoff: Duration,
    /// Sampling temperature (the authors: 0.2). Default 0.2.
    pub temperature: f64,
    /// Completion length limit. Default 200 tokens.
    pub max_tokens: u32,
    /// Requests in flight at once. Default 4.
    pub concurrency: usize,
    /// Folder of the response cache. Default `.cache/dillo/teacher`.
    pub cache_dir: PathBuf,
    /// Instants of the chunk shown as observations (evenly spaced, the end is the oracle). Default 4.
    pub observations: usize,
    /// Frames sent with each request, when the dataset stores them (`dillo collect --frames`): the
    /// dataset's root, a camera, and at most this many frames per chunk, evenly spread, first and last
    /// included (the authors: up to 8). Default: none (text only).
    pub frames: Option<TeacherFrames>,
}

/// Where the teacher finds the frames of a decision step.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherFrames {
    /// The dataset folder.
    pub root: PathBuf,
    /// Camera name. Default `corner3`.
    pub camera: String,
    /// Frames per chunk at most. Default 8.
    pub max_frames: usize,
}

impl TeacherFrames {
    /// Frames of `root` from `corner3`, at most 8 per chunk.
    pub fn new(root: PathBuf) -> Self {
        TeacherFrames {
            root,
            camera: "corner3".into(),
            max_frames: 8,
        }
    }

    /// The JPEG bytes to send for `step`, evenly spread over its chunk; an error when it has none.
    pub fn load(&self, step: &DecisionStep) -> Result<Vec<Vec<u8>>, TeacherError> {
        let all = dillo_data::frames::decision_frames(
            &self.root,
            step.episode_id,
            step.decision_index,
            &self.camera,
        );
        if all.is_empty() {
            return Err(TeacherError::Config(format!(
                "no '{}' frames for episode {} decision {} under {} (collect with --frames, or annotate without frames)",
                self.camera,
                step.episode_id,
                step.decision_index,
                self.root.join("frames").display()
            )));
        }
        let n = all.len().min(self.max_frames.max(1));
        let picks: Vec<usize> = if n == 1 {
            vec![all.len() - 1]
        } else {
            (0..n).map(|i| i * (all.len() - 1) / (n - 1)).collect()
        };
        picks
            .into_iter()
            .map(|i| {
                std::fs::read(&all[i].1).map_err(|e| {
                    TeacherError::Config(format!("reading {}: {e}", all[i].1.display()))
                })
            })
            .collect()
    }
}

impl Default for OpenAiConfig {
    fn default() -> Self {
        Self {
            base_url: "http://127.0.0.1:8080/v1".into(),
            model: "default".into(),
            api_key_env: "OPENAI_API_KEY".into(),
            timeout: Duration::from_secs(60),
            attempts: 3,
            backoff: Duration::from_secs(5),
            temperature: 0.2,
            max_tokens: 200,
            concurrency: 4,
            cache_dir: PathBuf::from(".cache/dillo/teacher"),
            observations: 4,
            frames: None,
        }
    }
}

/// The OpenAI-compatible teacher.
pub struct OpenAiTeacher {
    config: OpenAiConfig,
    client: ChatClient,
}

fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", parts.join(", "))
}

/// The version of [`build_prompt`]'s template, part of the teacher's id: raise it whenever the
/// template's wording or layout changes.
pub const PROMPT_VERSION: u32 = 1;

/// The prompt of the paper's appendix, filled with the privileged states of one chunk.
pub fn build_prompt(step: &DecisionStep, info: &TaskInfo, observations: usize) -> String {
    let s = &step.states;
    let last = (step.steps_executed as usize).min(s.len().saturating_sub(1));
    let n = observations.max(2);
    let instants: Vec<usize> = (0..n - 1).map(|i| i * last / (n - 1).max(1)).collect();
    let obs_line = |i: usize| {
        let h = ChunkStates::at3(&s.hand, i);
        let o = ChunkStates::at3(&s.object_pos, i);
        format!(
            "Gripper: {} Object: {}",
            fmt_vec(&[h[0], h[1], h[2], s.gripper[i]]),
            fmt_vec(&o)
        )
    };
    let mut input = String::new();
    for (k, &i) in instants.iter().enumerate() {
        input += &format!("- Obs {} {}\n", k + 1, obs_line(i));
    }
    input += &format!("- Oracular Info {}\n", obs_line(last));
    let outcome = if step.episode_success {
        format!(
            "the episode succeeds (at step {})",
            step.episode_success_step
        )
    } else {
        "the episode fails".to_string()
    };
    format!(
        "You are given several consecutive observations from a robotic manipulation episode. The robot must interact with an object to achieve a task.
Object: {object}
Task: {task}
Task goal: {goal}
Target position (xyz): {target}

Observation schema
- Gripper: [x, y, z, openness]
    * x, y, z (meters in a fixed world frame)
    * openness, with values in [0, 1] where 0=closed, 1=fully open
- Object: [x, y, z]
    * x, y, z (same frame as gripper)

Oracular schema (future hint)
- You will be given an Oracular block with auxiliary information about the immediate next observation (i.e., what happens right after the last observation).
- How to use it:
    * Treat the oracular information as privileged signal to resolve ambiguity and correct noise from the observation trend or action intent.
    * Never copy numbers or restate raw values; use only qualitative cues for a concise, natural-language description.
    * The oracle only refers to the *imminent* next step; do not speculate beyond it.
- Episode outcome signal: {outcome}.

Describe what will happen next, the imminent behavior after the last given observation. Focus strictly on the robot object interaction.

What to cover (in order)
1) Proximity/intent: Is the gripper moving toward or away from the object?
2) Mode of interaction: preparing to interact, aligning, executing a grasp, positioning to push/slide/deflect, maintaining or breaking contact.
3) Object reaction: is the object starting to move (and in which direction)? If the robot is not in contact, note residual motion (e.g., momentum transfer).
4) Gripper openness change: closing to grasp intent; opening to release/avoid; steady to maintain/wait.

Direction words
- Left/Right: x decrease/increase
- Backward/Forward: y decrease/increase
- Down/Up: z decrease/increase
Never say \"along the X-axis/Y-axis/Z-axis\"; use the words above.

Style constraints
- First describe the robotic arm, then the object.
- Keep it 1-3 sentences, concise, action-focused.
- Avoid hedging (e.g., \"maybe\", \"might\") unless evidence is weak.
- If the arm moves away and the object is not moving (or moving away from the target), point out potential misbehavior.
- Do not include numbers, calculations, or restate the raw observations.
- Output only the description text, then one last line: \"Verdict: Positive\" if this motion advances the task, or \"Verdict: Negative\" if it shows stagnation, erratic motion or progress away from the task.

Now produce the description for the following input:
{input}
The description is:",
        object = info.object,
        task = info.task,
        goal = info.goal,
        target = fmt_vec(&step.goal),
    )
}

/// Split an answer into the description and the verdict of its `Verdict:` line.
pub fn parse_answer(text: &str) -> Result<(String, Verdict), String> {
    let mut verdict = None;
    let mut description_lines = Vec::new();
    for line in text.lines() {
        let l = line.trim().trim_matches('*').trim();
        let lower = l.to_ascii_lowercase();
        if let Some(rest) = lower.strip_prefix("verdict") {
            let rest = rest
                .trim_start_matches([':', ' ', '*'])
                .trim_end_matches(['.', '*']);
            verdict = Verdict::parse(rest.trim());
            if verdict.is_none() {
                return Err(format!("unreadable verdict line '{l}'"));
            }
        } else if !l.is_empty() {
            description_lines.push(l.trim_start_matches("Description:").trim());
        }
    }
    let description = description_lines.join(" ").trim().to_string();
    match (description.is_empty(), verdict) {
        (true, _) => Err("empty description".into()),
        (_, None) => Err("no 'Verdict: Positive|Negative' line".into()),
        (false, Some(v)) => Ok((description, v)),
    }
}

impl OpenAiTeacher {
    /// A teacher with the given settings (reads the API key from its variable now).
    pub fn new(config: OpenAiConfig) -> Result<Self, TeacherError> {
        if config.concurrency == 0 {
            return Err(TeacherError::Config(
                "attempts and concurrency must be at least 1".into(),
            ));
        }
        let client = ChatClient::new(ClientConfig {
            base_url: config.base_url.clone(),
            model: config.model.clone(),
            api_key_env: config.api_key_env.clone(),
            timeout: config.timeout,
            attempts: config.attempts,
            backoff: config.backoff,
            cache_dir: Some(config.cache_dir.clone()),
        })
        .map_err(|e| TeacherError::Config(e.to_string()))?;
        Ok(Self { config, client })
    }

    /// Requests sent to the server and answers served from the cache so far.
    pub fn counters(&self) -> (usize, usize) {
        self.client.counters()
    }
}

impl Teacher for OpenAiTeacher {
    /// `openai-<model>-<hash>`: the hash covers what shapes the prompt and the answer (the
    /// prompt's version, temperature, length limit, observations, frames), so that a set
    /// annotated with other settings is never taken for this one's.
    fn id(&self) -> String {
        let c = &self.config;
        let settings = format!(
            "prompt v{PROMPT_VERSION}; temperature {}; max_tokens {}; observations {}; frames {:?}",
            c.temperature,
            c.max_tokens,
            c.observations,
            c.frames.as_ref().map(|f| (&f.camera, f.max_frames))
        );
        let hash = dillo_data::checksum::sha256_hex(settings.as_bytes());
        format!("openai-{}-{}", c.model, &hash[..12])
    }

    fn annotate(&self, step: &DecisionStep) -> Result<TeacherOutput, TeacherError> {
        let info = TaskInfo::for_task(&step.task)?;
        let prompt = build_prompt(step, &info, self.config.observations);
        let body = match &self.config.frames {
            Some(f) => self.client.user_request_with_images(
                &prompt,
                &f.load(step)?,
                self.config.temperature,
                self.config.max_tokens,
            ),
            None => {
                self.client
                    .user_request(&prompt, self.config.temperature, self.config.max_tokens)
            }
        };
        match self.client.complete(&body, parse_answer) {
            Ok(c) => Ok(TeacherOutput {
                description: c.value.0,
                verdict: c.value.1,
                attempts: c.attempts,
            }),
            Err(ClientError::Fatal { url, message }) => Err(TeacherError::Server { url, message }),
            Err(ClientError::BadAnswer {
                attempts, message, ..
            })
            | Err(ClientError::Unreachable {
                attempts, message, ..
            }) => Err(TeacherError::BadAnswer { attempts, message }),
            Err(e) => Err(TeacherError::Config(e.to_string())),
        }
    }

    fn annotate_many(&self, steps: &[DecisionStep]) -> Vec<Result<TeacherOutput, TeacherError>> {
        parallel_map(steps, self.config.concurrency, |s| self.annotate(s), |_| {})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_id_changes_with_every_setting_that_shapes_the_labels() {
        let dir = std::env::temp_dir();
        let id = |c: OpenAiConfig| {
            OpenAiTeacher::new(OpenAiConfig {
                cache_dir: dir.clone(),
                ..c
            })
            .unwrap()
            .id()
        };
        let base = id(OpenAiConfig::default());
        assert!(base.starts_with("openai-default-"), "{base}");
        assert_eq!(base, id(OpenAiConfig::default()), "deterministic");
        for other in [
            OpenAiConfig {
                temperature: 0.7,
                ..OpenAiConfig::default()
            },
            OpenAiConfig {
                observations: 6,
                ..OpenAiConfig::default()
            },
            OpenAiConfig {
                max_tokens: 64,
                ..OpenAiConfig::default()
            },
            OpenAiConfig {
                frames: Some(TeacherFrames::new("d".into())),
                ..OpenAiConfig::default()
            },
        ] {
            assert_ne!(base, id(other));
        }
        // Where the answers are cached or how often a request is retried does not change them.
        assert_eq!(
            base,
            id(OpenAiConfig {
                attempts: 9,
                ..OpenAiConfig::default()
            })
        );
    }

    #[test]
    fn answers_are_split_into_description_and_verdict() {
        let (d, v) =
            parse_answer("The gripper moves left.\nThe ball stays.\nVerdict: Negative").unwrap();
        assert_eq!(d, "The gripper moves left. The ball stays.");
        assert_eq!(v, Verdict::Negative);
        let (_, v) = parse_answer("Description: The arm rises.\n**Verdict: positive.**").unwrap();
        assert_eq!(v, Verdict::Positive);
        assert!(parse_answer("The arm rises.")
            .unwrap_err()
            .contains("no 'Verdict"));
        assert!(parse_answer("Verdict: Positive")
            .unwrap_err()
            .contains("empty description"));
        assert!(parse_answer("x\nVerdict: maybe")
            .unwrap_err()
            .contains("unreadable verdict"));
    }
}
