//! Replay reference trajectories recorded with Python MetaWorld and compare, value by value.
//!
//! Fixture format (text, optionally `.xz`-compressed), one record a line, floats as Python reprs:
//! - `EP <task> <variant> <reset vector...>` starts an episode;
//! - `R <39 obs>` is the reset observation;
//! - `S <t> <4 action values> | <39 obs> | <reward> <success 0/1>` is one step.
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use serde::Serialize;

use crate::{Env, MetaWorldEnv, Reset, SimError, Task, TaskVariant};

/// One recorded step.
#[derive(Debug, Clone)]
pub struct RecordedStep {
    pub action: [f32; 4],
    pub obs: Vec<f64>,
    pub reward: f64,
    pub success: bool,
}

/// One recorded episode.
#[derive(Debug, Clone)]
pub struct RecordedEpisode {
    pub task: Task,
    pub variant: TaskVariant,
    pub reset_obs: Vec<f64>,
    pub steps: Vec<RecordedStep>,
}

/// Result of replaying a fixture.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ParityReport {
    pub episodes: usize,
    pub steps: usize,
    pub max_obs_abs_diff: f64,
    pub max_reward_abs_diff: f64,
    pub success_mismatches: usize,
    /// Where the largest observation difference occurred: (episode, step, index); step 0 is the reset.
    pub worst_obs_at: Option<(usize, usize, usize)>,
}

impl ParityReport {
    /// True when observations and rewards agree to `tol` and every success flag matches.
    pub fn passes(&self, tol: f64) -> bool {
        self.episodes > 0
            && self.max_obs_abs_diff <= tol
            && self.max_reward_abs_diff <= tol
            && self.success_mismatches == 0
    }

    /// The one-line summary `episodes=N max_obs_abs_diff=X max_reward_abs_diff=Y success_mismatches=Z`.
    pub fn summary_line(&self) -> String {
        format!(
            "episodes={} max_obs_abs_diff={:e} max_reward_abs_diff={:e} success_mismatches={}",
            self.episodes, self.max_obs_abs_diff, self.max_reward_abs_diff, self.success_mismatches
        )
    }
}

fn fixture_err(path: &Path, line: usize, message: impl std::fmt::Display) -> SimError {
    SimError::Fixture {
        path: path.to_path_buf(),
        message: format!("line {line}: {message}"),
    }
}

fn parse_floats(path: &Path, line: usize, s: &str) -> Result<Vec<f64>, SimError> {
    s.split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| fixture_err(path, line, format!("'{t}' is not a number")))
        })
        .collect()
}

/// Read a fixture file (`.xz` is decompressed).
pub fn read_fixture(path: &Path) -> Result<Vec<RecordedEpisode>, SimError> {
    let file = std::fs::File::open(path).map_err(|source| SimError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let reader: Box<dyn Read> = if path.extension().is_some_and(|e| e == "xz") {
        Box::new(xz2::read::XzDecoder::new(file))
    } else {
        Box::new(file)
    };
    parse_fixture(path, BufReader::new(reader))
}

/// Parse fixture text from any reader; `path` is only used in error messages.
pub fn parse_fixture(path: &Path, reader: impl BufRead) -> Result<Vec<RecordedEpisode>, SimError> {
    let mut episodes: Vec<RecordedEpisode> = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let n = i + 1;
        let line = line.map_err(|e| fixture_err(path, n, e))?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (tag, rest) = line.split_once(' ').unwrap_or((line, ""));
        match tag {
            "EP" => {
                let mut parts = rest.split_whitespace();
                let task: Task = parts
                    .next()
                    .ok_or_else(|| fixture_err(path, n, "EP without a task"))?
                    .parse()
                    .map_err(|e| fixture_err(path, n, e))?;
                let index: usize = parts
                    .next()
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| fixture_err(path, n, "EP without a variant index"))?;
                let params = parse_floats(path, n, &parts.collect::<Vec<_>>().join(" "))?;
                episodes.push(RecordedEpisode {
                    task,
                    variant: TaskVariant::from_params(index, params),
                    reset_obs: Vec::new(),
                    steps: Vec::new(),
                });
            }
            "R" => {
                let ep = episodes
                    .last_mut()
                    .ok_or_else(|| fixture_err(path, n, "R before any EP"))?;
                ep.reset_obs = parse_floats(path, n, rest)?;
                if ep.reset_obs.len() != 39 {
                    return Err(fixture_err(path, n, "R needs 39 observation values"));
                }
            }
            "S" => {
                let ep = episodes
                    .last_mut()
                    .ok_or_else(|| fixture_err(path, n, "S before any EP"))?;
                let fields: Vec<&str> = rest.split('|').collect();
                if fields.len() != 3 {
                    return Err(fixture_err(path, n, "S needs three '|'-separated fields"));
                }
                let head = parse_floats(path, n, fields[0])?;
                let obs = parse_floats(path, n, fields[1])?;
                let tail = parse_floats(path, n, fields[2])?;
                if head.len() != 5 || obs.len() != 39 || tail.len() != 2 {
                    return Err(fixture_err(
                        path,
                        n,
                        "S needs <t> + 4 actions | 39 obs | reward success",
                    ));
                }
                ep.steps.push(RecordedStep {
                    action: [
                        head[1] as f32,
                        head[2] as f32,
                        head[3] as f32,
                        head[4] as f32,
                    ],
                    obs,
                    reward: tail[0],
                    success: tail[1] != 0.0,
                });
            }
            other => return Err(fixture_err(path, n, format!("unknown record '{other}'"))),
        }
    }
    if episodes.is_empty() {
        return Err(SimError::Fixture {
            path: path.to_path_buf(),
            message: "no episodes (no EP lines)".into(),
        });
    }
    Ok(episodes)
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> (f64, usize) {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .enumerate()
        .fold((0.0, 0), |(m, mi), (i, d)| {
            // A NaN difference counts as infinitely large.
            let d = if d.is_nan() { f64::INFINITY } else { d };
            if d > m {
                (d, i)
            } else {
                (m, mi)
            }
        })
}

/// Replay every episode in a fresh environment per task (reset with the recorded vector, feed the
/// recorded actions) and compare observations, rewards and success flags.
pub fn replay(episodes: &[RecordedEpisode]) -> Result<ParityReport, SimError> {
    let mut report = ParityReport::default();
    let mut envs: Vec<(Task, MetaWorldEnv)> = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        let env = match envs.iter_mut().position(|(t, _)| *t == ep.task) {
            Some(i) => &mut envs[i].1,
            None => {
                envs.push((ep.task, MetaWorldEnv::new(ep.task)?));
                &mut envs.last_mut().expect("just pushed").1
            }
        };
        let obs = env.reset(&Reset::variant(&ep.variant))?;
        let note = |report: &mut ParityReport, step: usize, got: &[f64], want: &[f64]| {
            let (d, i) = max_abs_diff(got, want);
            if d > report.max_obs_abs_diff || report.worst_obs_at.is_none() {
                report.max_obs_abs_diff = report.max_obs_abs_diff.max(d);
                report.worst_obs_at = Some((e, step, i));
            }
        };
        if !ep.reset_obs.is_empty() {
            note(&mut report, 0, &obs, &ep.reset_obs);
        }
        for (s, rec) in ep.steps.iter().enumerate() {
            let step = env.step(&rec.action)?;
            note(&mut report, s + 1, &step.obs, &rec.obs);
            let dr = (step.reward - rec.reward).abs();
            report.max_reward_abs_diff =
                report
                    .max_reward_abs_diff
                    .max(if dr.is_nan() { f64::INFINITY } else { dr });
            if step.success != rec.success {
                report.success_mismatches += 1;
            }
            report.steps += 1;
        }
        report.episodes += 1;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_errors_name_the_line() {
        let p = Path::new("x.txt");
        let e = parse_fixture(p, "R 1 2 3\n".as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1") && e.contains("R before any EP"), "{e}");
        let e = parse_fixture(p, "EP soccer-v3 0 0.1\nS 0 1 2 3 | 4\n".as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = parse_fixture(p, "EP nope-v3 0 1\n".as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown task 'nope-v3'"), "{e}");
        let e = parse_fixture(p, "".as_bytes()).unwrap_err().to_string();
        assert!(e.contains("no episodes"), "{e}");
        let e = parse_fixture(p, "EP soccer-v3 0 abc\n".as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("'abc' is not a number"), "{e}");
    }

    #[test]
    fn nan_differences_count_as_infinite() {
        assert_eq!(
            max_abs_diff(&[1.0, f64::NAN], &[1.0, 2.0]),
            (f64::INFINITY, 1)
        );
        assert_eq!(max_abs_diff(&[1.0, 2.5], &[1.0, 2.0]), (0.5, 1));
    }
}
