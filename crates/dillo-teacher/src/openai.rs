//! A teacher behind any OpenAI-compatible `/v1/chat/completions` server, prompted with the schema of
//! the paper's appendix and the privileged states of the chunk.
//!
//! Every answer is cached on disk, keyed by the SHA-256 of the request (and the attempt number), so a
//! rerun never pays twice. Failing requests are retried with exponential backoff; an answer without a
//! description or a verdict line counts as a failure and is retried too.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use dillo_data::{ChunkStates, DecisionStep, Verdict};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::task_info::TaskInfo;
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
        }
    }
}

/// The OpenAI-compatible teacher.
pub struct OpenAiTeacher {
    config: OpenAiConfig,
    agent: ureq::Agent,
    api_key: Option<String>,
    requests: AtomicUsize,
    cache_hits: AtomicUsize,
}

fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", parts.join(", "))
}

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

enum Failure {
    /// Worth retrying (network, 429, 5xx, unusable answer).
    Retry(String),
    /// Not worth retrying (4xx other than 429: bad model name, bad key).
    Fatal(String),
}

impl OpenAiTeacher {
    /// A teacher with the given settings (reads the API key from its variable now).
    pub fn new(config: OpenAiConfig) -> Result<Self, TeacherError> {
        if !(config.base_url.starts_with("http://") || config.base_url.starts_with("https://")) {
            return Err(TeacherError::Config(format!(
                "base URL '{}' must start with http:// or https://",
                config.base_url
            )));
        }
        if config.attempts == 0 || config.concurrency == 0 {
            return Err(TeacherError::Config(
                "attempts and concurrency must be at least 1".into(),
            ));
        }
        let api_key = std::env::var(&config.api_key_env)
            .ok()
            .filter(|k| !k.is_empty());
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(config.timeout))
            .http_status_as_error(false)
            .build()
            .into();
        Ok(Self {
            config,
            agent,
            api_key,
            requests: AtomicUsize::new(0),
            cache_hits: AtomicUsize::new(0),
        })
    }

    /// Requests sent to the server and answers served from the cache so far.
    pub fn counters(&self) -> (usize, usize) {
        (
            self.requests.load(Ordering::Relaxed),
            self.cache_hits.load(Ordering::Relaxed),
        )
    }

    fn request_body(&self, prompt: &str) -> Value {
        json!({
            "model": self.config.model,
            "messages": [{"role": "user", "content": prompt}],
            "temperature": self.config.temperature,
            "max_tokens": self.config.max_tokens,
        })
    }

    fn cache_path(&self, body: &Value, attempt: u32) -> PathBuf {
        let mut h = Sha256::new();
        h.update(body.to_string().as_bytes());
        h.update(self.config.base_url.as_bytes());
        h.update(attempt.to_le_bytes());
        let key = format!("{:x}", h.finalize());
        self.config
            .cache_dir
            .join(&key[..2])
            .join(format!("{key}.json"))
    }

    fn send(&self, body: &Value) -> Result<String, Failure> {
        let url = format!(
            "{}/chat/completions",
            self.config.base_url.trim_end_matches('/')
        );
        let mut req = self
            .agent
            .post(&url)
            .header("Content-Type", "application/json");
        if let Some(key) = &self.api_key {
            req = req.header("Authorization", format!("Bearer {key}"));
        }
        self.requests.fetch_add(1, Ordering::Relaxed);
        let mut resp = req
            .send_json(body)
            .map_err(|e| Failure::Retry(format!("request failed: {e}")))?;
        let status = resp.status().as_u16();
        let text = resp
            .body_mut()
            .read_to_string()
            .map_err(|e| Failure::Retry(format!("reading the answer: {e}")))?;
        if status == 429 || status >= 500 {
            return Err(Failure::Retry(format!(
                "HTTP {status}: {}",
                truncate(&text)
            )));
        }
        if status >= 400 {
            return Err(Failure::Fatal(format!(
                "HTTP {status}: {}",
                truncate(&text)
            )));
        }
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            Failure::Retry(format!("answer is not JSON ({e}): {}", truncate(&text)))
        })?;
        v["choices"][0]["message"]["content"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| {
                Failure::Retry(format!(
                    "no choices[0].message.content in {}",
                    truncate(&text)
                ))
            })
    }

    fn cached(&self, body: &Value, attempt: u32) -> Option<String> {
        let text = std::fs::read_to_string(self.cache_path(body, attempt)).ok()?;
        let content = serde_json::from_str::<Value>(&text).ok()?["content"]
            .as_str()?
            .to_string();
        self.cache_hits.fetch_add(1, Ordering::Relaxed);
        Some(content)
    }

    fn cached_or_send(&self, body: &Value, attempt: u32) -> Result<String, Failure> {
        if let Some(content) = self.cached(body, attempt) {
            return Ok(content);
        }
        let content = self.send(body)?;
        write_cache(&self.cache_path(body, attempt), &content).map_err(Failure::Fatal)?;
        Ok(content)
    }
}

fn truncate(s: &str) -> String {
    s.chars().take(300).collect()
}

fn write_cache(path: &Path, content: &str) -> Result<(), String> {
    let dir = path.parent().expect("cache path has a folder");
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let tmp = path.with_extension(format!("tmp.{}", std::process::id()));
    let body = json!({ "content": content }).to_string();
    std::fs::write(&tmp, body).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

impl Teacher for OpenAiTeacher {
    fn id(&self) -> String {
        format!("openai-{}", self.config.model)
    }

    fn annotate(&self, step: &DecisionStep) -> Result<TeacherOutput, TeacherError> {
        let info = TaskInfo::for_task(&step.task)?;
        let body = self.request_body(&build_prompt(step, &info, self.config.observations));
        // A usable answer cached by an earlier run, whichever attempt produced it, is never paid again.
        for attempt in 0..self.config.attempts {
            if let Some(content) = self.cached(&body, attempt) {
                if let Ok((description, verdict)) = parse_answer(&content) {
                    return Ok(TeacherOutput {
                        description,
                        verdict,
                        attempts: attempt + 1,
                    });
                }
            }
        }
        let mut last_error = String::new();
        for attempt in 0..self.config.attempts {
            if attempt > 0 {
                std::thread::sleep(self.config.backoff * 2u32.pow(attempt - 1));
            }
            match self.cached_or_send(&body, attempt) {
                Ok(content) => match parse_answer(&content) {
                    Ok((description, verdict)) => {
                        return Ok(TeacherOutput {
                            description,
                            verdict,
                            attempts: attempt + 1,
                        })
                    }
                    Err(e) => last_error = format!("{e} in answer '{}'", truncate(&content)),
                },
                Err(Failure::Retry(e)) => last_error = e,
                Err(Failure::Fatal(e)) => {
                    return Err(TeacherError::Server {
                        url: self.config.base_url.clone(),
                        message: e,
                    })
                }
            }
        }
        Err(TeacherError::BadAnswer {
            attempts: self.config.attempts,
            message: last_error,
        })
    }

    fn annotate_many(&self, steps: &[DecisionStep]) -> Vec<Result<TeacherOutput, TeacherError>> {
        let next = AtomicUsize::new(0);
        let results: Mutex<Vec<Option<Result<TeacherOutput, TeacherError>>>> =
            Mutex::new((0..steps.len()).map(|_| None).collect());
        std::thread::scope(|scope| {
            for _ in 0..self.config.concurrency.min(steps.len().max(1)) {
                scope.spawn(|| loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= steps.len() {
                        break;
                    }
                    let r = self.annotate(&steps[i]);
                    results.lock().expect("no panics while holding the lock")[i] = Some(r);
                });
            }
        });
        results
            .into_inner()
            .expect("threads joined")
            .into_iter()
            .map(|r| r.expect("every index was processed"))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
