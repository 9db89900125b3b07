//! Which outcome cues ([`dillo_teacher::cues`]) tell the candidates of one state apart by their
//! counterfactual q: the labelled states of a groups folder are replayed, each candidate's chunk is
//! simulated once from the state, and every cue of the state it leads to is ranked against the
//! stored q within the state, exactly as a judge's p is (within-state AUC over the candidate pairs
//! with different q). The same ranking at the cue's phrase resolution says how much of that a
//! description in words could carry.
use std::path::Path;
use std::time::Instant;

use dillo_eval::ranking::{ranking_metrics, RankedGroup};
use dillo_policy::Policy;
use dillo_sim::Task;
use dillo_teacher::cues::{at_resolution, outcome_cues, CUES};
use serde::{Deserialize, Serialize};

use crate::{PipelineError, Result};

/// How one cue ranks the candidates of the replayed states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CueRanking {
    pub name: String,
    pub meaning: String,
    /// Within-state AUC of the raw cue: above 0.5 when a larger value goes with a larger q, below
    /// when a smaller one does (0.5: no information).
    pub auc: f64,
    /// The phrase resolution the coarse ranking rounds to.
    pub resolution: f64,
    /// Within-state AUC of the cue rounded to `resolution`.
    pub auc_at_resolution: f64,
    /// Share of the pairs with different q whose rounded cues are equal (words cannot separate
    /// them).
    pub tied_at_resolution: f64,
}

/// The cue study of one groups folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CueReport {
    pub task: String,
    pub groups: String,
    pub states: usize,
    pub states_with_spread: usize,
    /// Candidate pairs of one state with different q.
    pub pairs: usize,
    pub cues: Vec<CueRanking>,
    /// Environment steps per state for the candidates' chunks.
    pub steps_per_state: f64,
    pub wall_s: f64,
}

/// Replay `groups` (labelled with `policy` on `task`) and rank every cue against q.
pub fn cue_report(
    task: Task,
    policy: &dyn Policy,
    groups: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<CueReport> {
    let start = Instant::now();
    let action_dim = policy.action_dim();
    let stage = "outcome cues";
    let replay = crate::replay::replay_groups(
        task,
        policy,
        groups,
        stage,
        |env, snap, chunks| {
            let sim = |e: dillo_sim::SimError| PipelineError::stage(stage, e);
            let mut out = Vec::with_capacity(chunks.len());
            let mut steps = 0u64;
            for chunk in chunks {
                env.restore(snap).map_err(sim)?;
                let end = dillo_sim::step_chunk(env, chunk, action_dim, usize::MAX).map_err(sim)?;
                steps += end.steps as u64;
                out.push(outcome_cues(
                    chunk,
                    action_dim,
                    &env.privileged_state().map_err(sim)?,
                ));
            }
            Ok((out, steps))
        },
        progress,
    )?;
    let ranked = |i: usize, resolution: f64| -> Vec<RankedGroup> {
        replay
            .states
            .iter()
            .map(|s| RankedGroup {
                p: s.scores
                    .iter()
                    .map(|c| at_resolution(c[i], resolution))
                    .collect(),
                q: s.q.clone(),
            })
            .collect()
    };
    let raw: Vec<_> = (0..CUES.len())
        .map(|i| ranking_metrics(&ranked(i, 0.0)))
        .collect();
    // Which states have spread, and how many pairs, depends on q alone: any cue's metrics say.
    let base = &raw[0];
    let cues = CUES
        .iter()
        .enumerate()
        .map(|(i, cue)| {
            let coarse = ranked(i, cue.resolution);
            CueRanking {
                name: cue.name.into(),
                meaning: cue.meaning.into(),
                auc: raw[i].within_state_auc,
                resolution: cue.resolution,
                auc_at_resolution: ranking_metrics(&coarse).within_state_auc,
                tied_at_resolution: tied_share(&coarse),
            }
        })
        .collect();
    Ok(CueReport {
        task: task.name().into(),
        groups: groups.display().to_string(),
        states: replay.states.len(),
        states_with_spread: base.groups_with_spread,
        pairs: base.pairs,
        cues,
        steps_per_state: replay.candidate_steps as f64 / replay.states.len().max(1) as f64,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// Share of the candidate pairs of one state with different q whose scores are equal.
fn tied_share(groups: &[RankedGroup]) -> f64 {
    let (mut pairs, mut tied) = (0usize, 0usize);
    for g in groups {
        for a in 0..g.q.len() {
            for b in a + 1..g.q.len() {
                if g.q[a] != g.q[b] {
                    pairs += 1;
                    tied += (g.p[a] == g.p[b]) as usize;
                }
            }
        }
    }
    if pairs == 0 {
        f64::NAN
    } else {
        tied as f64 / pairs as f64
    }
}

/// The markdown table of cue reports: one row per task and cue, the informative ones first.
pub fn cue_table(reports: &[CueReport]) -> String {
    let mut s = String::from(
        "| task | cue | within-state AUC | AUC in words (resolution) | pairs words cannot separate |\n|---|---|---|---|---|\n",
    );
    for r in reports {
        let mut cues: Vec<&CueRanking> = r.cues.iter().collect();
        cues.sort_by(|a, b| (b.auc - 0.5).abs().total_cmp(&(a.auc - 0.5).abs()));
        for c in cues {
            s.push_str(&format!(
                "| {} ({} states, {} pairs) | {} | {:.3} | {:.3} ({}) | {:.0} % |\n",
                r.task,
                r.states_with_spread,
                r.pairs,
                c.name,
                c.auc,
                c.auc_at_resolution,
                c.resolution,
                100.0 * c.tied_at_resolution
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_count_only_pairs_with_different_q() {
        let g = RankedGroup {
            p: vec![0.1, 0.1, 0.2],
            q: vec![0.0, 1.0, 1.0],
        };
        // Pairs with different q: (0,1) tied, (0,2) not; (1,2) has equal q.
        assert_eq!(tied_share(&[g]), 0.5);
        let none = RankedGroup {
            p: vec![0.1, 0.2],
            q: vec![1.0, 1.0],
        };
        assert!(tied_share(&[none]).is_nan());
    }

    #[test]
    fn the_table_puts_the_most_informative_cue_first() {
        let cue = |name: &str, auc: f64| CueRanking {
            name: name.into(),
            meaning: String::new(),
            auc,
            resolution: 0.01,
            auc_at_resolution: 0.5,
            tied_at_resolution: 0.9,
        };
        let r = CueReport {
            task: "drawer-open-v3".into(),
            groups: "g".into(),
            states: 10,
            states_with_spread: 4,
            pairs: 12,
            cues: vec![cue("a", 0.55), cue("b", 0.2), cue("c", 0.5)],
            steps_per_state: 25.0,
            wall_s: 1.0,
        };
        let t = cue_table(&[r]);
        let rows: Vec<&str> = t.lines().skip(2).collect();
        assert!(
            rows[0].contains("| b |") && rows[1].contains("| a |"),
            "{t}"
        );
        assert!(rows[0].contains("90 %"), "{t}");
    }
}
