//! A counterfactual labelling run: many base-policy episodes, each labelled by
//! [`crate::counterfactual::label_episode`], written as a groups folder
//! ([`dillo_data::groups`]), one unit of episodes per file.
//!
//! The run is deterministic for its seed: episode `i` depends only on `(seed, i)` and its start (a variant or a stored initial state),
//! never on the order units run in, the number of worker threads, or how the units were split into
//! shards. A killed run resumes (finished units are skipped); shards of one run (`--shard i/n`, a
//! Slurm job array, a Kubernetes Indexed Job) write disjoint units into one folder, or into
//! folders that [`merge`] joins.
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use dillo_data::groups::{documented_columns, CandidateRow, GroupsDir, GroupsInfo, GROUPS_FORMAT};
use dillo_policy::Policy;
use dillo_sim::{Env, Start};
use serde::{Deserialize, Serialize};

use crate::counterfactual::{label_episode, CounterfactualConfig};
use crate::TeacherError;

/// Which part of a run this process labels: units `index, index + count, ...`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl std::str::FromStr for Shard {
    type Err = TeacherError;
    /// `i/n` with `0 <= i < n`.
    fn from_str(s: &str) -> Result<Self, TeacherError> {
        let bad = || TeacherError::Config(format!("shard '{s}': expected i/n with 0 <= i < n"));
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// The shard a job scheduler assigned through its standard variables, if any:
    /// - Slurm job arrays: `SLURM_ARRAY_TASK_ID` (less `SLURM_ARRAY_TASK_MIN`) of
    ///   `SLURM_ARRAY_TASK_COUNT`;
    /// - Kubernetes Indexed Jobs: `JOB_COMPLETION_INDEX` of `count` (Kubernetes has no variable for
    ///   the number of completions: pass it).
    ///
    /// `var` reads a variable (`std::env::var` in a binary; a map in tests).
    pub fn from_scheduler(
        var: impl Fn(&str) -> Option<String>,
        count: Option<usize>,
    ) -> Result<Option<Shard>, TeacherError> {
        let num = |name: &str| -> Result<Option<usize>, TeacherError> {
            match var(name) {
                None => Ok(None),
                Some(v) => v.trim().parse().map(Some).map_err(|_| {
                    TeacherError::Config(format!("{name}='{v}' is not a whole number"))
                }),
            }
        };
        let shard = if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let n =
                match (num("SLURM_ARRAY_TASK_COUNT")?, count) {
                    (_, Some(n)) | (Some(n), None) => n,
                    (None, None) => return Err(TeacherError::Config(
                        "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not; pass the \
                         shard count"
                            .into(),
                    )),
                };
            Shard {
                index: id.checked_sub(min).ok_or_else(|| {
                    TeacherError::Config(format!(
                        "SLURM_ARRAY_TASK_ID {id} < SLURM_ARRAY_TASK_MIN {min}"
                    ))
                })?,
                count: n,
            }
        } else if let Some(i) = num("JOB_COMPLETION_INDEX")? {
            let n = count.ok_or_else(|| {
                TeacherError::Config(
                    "JOB_COMPLETION_INDEX is set (a Kubernetes Indexed Job): pass the number of \
                     completions as the shard count"
                        .into(),
                )
            })?;
            Shard { index: i, count: n }
        } else {
            return Ok(None);
        };
        if shard.count == 0 || shard.index >= shard.count {
            return Err(TeacherError::Config(format!(
                "scheduler shard {} of {} is out of range",
                shard.index, shard.count
            )));
        }
        Ok(Some(shard))
    }
}

/// A labelling run's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRunConfig {
    /// The teacher.
    pub teacher: CounterfactualConfig,
    /// Episodes of the run (episode `i` starts from `starts[i % starts.len()]`).
    pub episodes: usize,
    /// Episodes per unit (one file each). Default 4.
    pub episodes_per_unit: usize,
    /// Worker threads in this process, each with its own environment. Default 1.
    pub workers: usize,
    /// The part of the run this process labels. Default all of it.
    pub shard: Shard,
}

impl Default for LabelRunConfig {
    fn default() -> Self {
        Self {
            teacher: CounterfactualConfig::default(),
            episodes: 100,
            episodes_per_unit: 4,
            workers: 1,
            shard: Shard::default(),
        }
    }
}

/// What a labelling run did (this process's part).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LabelRunReport {
    /// Units labelled now / already in the folder / of the run.
    pub units_labelled: usize,
    pub units_skipped: usize,
    pub units_total: usize,
    /// Labelled states and candidates written now.
    pub groups: usize,
    pub candidates: usize,
    /// Base episodes run now and how many succeeded.
    pub episodes: usize,
    pub base_successes: usize,
    /// Environment steps of the base episodes and of the finishes.
    pub base_steps: u64,
    pub finish_steps: u64,
    /// Groups whose candidates do not all share one q (where ranking can matter).
    pub groups_with_spread: usize,
    pub wall_s: f64,
}

impl LabelRunReport {
    /// Environment steps simulated per labelled state.
    pub fn steps_per_group(&self) -> f64 {
        (self.base_steps + self.finish_steps) as f64 / self.groups.max(1) as f64
    }
    /// Wall seconds per labelled state.
    pub fn seconds_per_group(&self) -> f64 {
        self.wall_s / self.groups.max(1) as f64
    }
}

/// Label this shard's units of the run into `out` (see the module docs). `make_env` builds one
/// environment per worker; `policy_id` and `variant_seed` name the inputs in `meta/info.json`;
/// `progress(done, total)` is called after each unit.
#[allow(clippy::too_many_arguments)]
pub fn label_run(
    out: &Path,
    make_env: &(dyn Fn() -> Result<Box<dyn Env>, TeacherError> + Sync),
    policy: &dyn Policy,
    task: &str,
    starts: &[Start],
    provenance: serde_json::Value,
    cfg: &LabelRunConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<LabelRunReport, TeacherError> {
    cfg.teacher.validate()?;
    if cfg.episodes == 0 || cfg.episodes_per_unit == 0 || cfg.workers == 0 {
        return Err(TeacherError::Config(
            "episodes, episodes per unit and workers must each be at least 1".into(),
        ));
    }
    if starts.is_empty() {
        return Err(TeacherError::Config(
            "no episode starts (task variants or initial states) to label".into(),
        ));
    }
    let units = cfg.episodes.div_ceil(cfg.episodes_per_unit);
    let info = GroupsInfo {
        format: GROUPS_FORMAT.into(),
        task: task.into(),
        latent_dim: policy.latent_dim(),
        chunk_dim: policy.k() * policy.action_dim(),
        units,
        episodes_per_unit: cfg.episodes_per_unit,
        // workers and shard do not change the labels, so they stay out of the identity
        config: serde_json::json!({
            "teacher": cfg.teacher,
            "episodes": cfg.episodes,
            "inputs": provenance,
        }),
        columns: documented_columns(),
    };
    let dir = GroupsDir::create_or_resume(out, info)?;
    let done = dir.done_units();
    let mine: Vec<usize> = (cfg.shard.index..units)
        .step_by(cfg.shard.count)
        .filter(|u| !done.contains(u))
        .collect();
    let start = Instant::now();
    let report = Mutex::new(LabelRunReport {
        units_skipped: (cfg.shard.index..units)
            .step_by(cfg.shard.count)
            .filter(|u| done.contains(u))
            .count(),
        units_total: units,
        ..Default::default()
    });
    let next = AtomicUsize::new(0);
    let failure: Mutex<Option<TeacherError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..cfg.workers.min(mine.len().max(1)) {
            s.spawn(|| {
                let mut env = match make_env() {
                    Ok(e) => e,
                    Err(e) => {
                        failure.lock().expect("failure").get_or_insert(e);
                        return;
                    }
                };
                loop {
                    if failure.lock().expect("failure").is_some() {
                        return;
                    }
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&unit) = mine.get(i) else { return };
                    match label_unit(&dir, env.as_mut(), policy, task, starts, cfg, unit) {
                        Ok(r) => {
                            let mut rep = report.lock().expect("report");
                            rep.units_labelled += 1;
                            rep.groups += r.groups;
                            rep.candidates += r.candidates;
                            rep.episodes += r.episodes;
                            rep.base_successes += r.base_successes;
                            rep.base_steps += r.base_steps;
                            rep.finish_steps += r.finish_steps;
                            rep.groups_with_spread += r.groups_with_spread;
                            progress(
                                rep.units_labelled + rep.units_skipped,
                                mine.len() + rep.units_skipped,
                            );
                        }
                        Err(e) => {
                            failure.lock().expect("failure").get_or_insert(e);
                            return;
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().expect("failure") {
        return Err(e);
    }
    let mut rep = report.into_inner().expect("report");
    rep.wall_s = start.elapsed().as_secs_f64();
    Ok(rep)
}

fn label_unit(
    dir: &GroupsDir,
    env: &mut dyn Env,
    policy: &dyn Policy,
    task: &str,
    starts: &[Start],
    cfg: &LabelRunConfig,
    unit: usize,
) -> Result<LabelRunReport, TeacherError> {
    let first = unit * cfg.episodes_per_unit;
    let last = (first + cfg.episodes_per_unit).min(cfg.episodes);
    let mut rows = Vec::new();
    let mut r = LabelRunReport::default();
    for episode in first..last {
        let start = &starts[episode % starts.len()];
        let e = label_episode(env, policy, task, start, episode as u64, &cfg.teacher)?;
        r.episodes += 1;
        r.base_successes += e.success as usize;
        r.base_steps += e.steps as u64;
        r.finish_steps += e.finish_steps;
        for g in &e.groups {
            let q: Vec<f64> = g.outcomes.iter().map(|o| o.q()).collect();
            let labels = cfg.teacher.rule.verdicts(&q);
            r.groups += 1;
            r.groups_with_spread += q.iter().any(|&x| x != q[0]) as usize;
            for (j, ((chunk, o), positive)) in
                g.chunks.iter().zip(&g.outcomes).zip(labels).enumerate()
            {
                rows.push(CandidateRow {
                    episode_id: g.episode,
                    decision_index: g.decision,
                    env_step: g.env_step,
                    task: task.into(),
                    variant_index: g.variant_index,
                    candidate: j as u32,
                    latent: g.latent.clone(),
                    chunk: chunk.clone(),
                    successes: o.successes,
                    finishes: o.finishes,
                    q: o.q(),
                    mean_steps_to_success: o.mean_steps_to_success,
                    positive,
                });
                r.candidates += 1;
            }
        }
    }
    dir.write_unit(unit, &rows)?;
    Ok(r)
}

/// Join the groups folders of one run's shards into `out` (each unit copied once; the folders must
/// share one `meta/info.json`). Fails, writing nothing, when a unit is missing from every folder.
pub fn merge(parts: &[&Path], out: &Path) -> Result<usize, TeacherError> {
    let first = parts
        .first()
        .ok_or_else(|| TeacherError::Config("nothing to merge".into()))?;
    let info = GroupsDir::open(first)?.info().clone();
    let dirs: Vec<GroupsDir> = parts
        .iter()
        .map(|p| GroupsDir::open(p))
        .collect::<Result<_, _>>()?;
    for (d, p) in dirs.iter().zip(parts) {
        if d.info() != &info {
            return Err(TeacherError::Config(format!(
                "{} was labelled with another configuration than {}",
                p.display(),
                first.display()
            )));
        }
    }
    let mut sources = Vec::with_capacity(info.units);
    for u in 0..info.units {
        let src = dirs
            .iter()
            .map(|d| d.unit_path(u))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                TeacherError::Config(format!(
                    "unit {u} of {} is in none of the folders",
                    info.units
                ))
            })?;
        sources.push(src);
    }
    let target = GroupsDir::create_or_resume(out, info)?;
    for (u, src) in sources.iter().enumerate() {
        let dst = target.unit_path(u);
        if dst == *src {
            continue;
        }
        // read and re-write, so that a corrupt part is caught here and not by a later reader
        let rows = dirs
            .iter()
            .find(|d| d.unit_path(u) == *src)
            .expect("source folder")
            .read_unit(u)?;
        target.write_unit(u, &rows)?;
    }
    Ok(sources.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn shards_parse_and_refuse_nonsense() {
        assert_eq!(
            "2/5".parse::<Shard>().unwrap(),
            Shard { index: 2, count: 5 }
        );
        for bad in ["5/5", "1/0", "x/2", "3", ""] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn scheduler_variables_give_the_shard() {
        let env = |pairs: &[(&str, &str)]| {
            let m: HashMap<String, String> = pairs
                .iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect();
            move |k: &str| m.get(k).cloned()
        };
        assert_eq!(Shard::from_scheduler(env(&[]), None).unwrap(), None);
        let slurm = env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ]);
        assert_eq!(
            Shard::from_scheduler(slurm, None).unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        let k8s = env(&[("JOB_COMPLETION_INDEX", "1")]);
        assert!(Shard::from_scheduler(&k8s, None).is_err());
        assert_eq!(
            Shard::from_scheduler(&k8s, Some(3)).unwrap(),
            Some(Shard { index: 1, count: 3 })
        );
        assert!(Shard::from_scheduler(env(&[("JOB_COMPLETION_INDEX", "3")]), Some(3)).is_err());
        assert!(Shard::from_scheduler(env(&[("JOB_COMPLETION_INDEX", "a")]), Some(3)).is_err());
    }
}
