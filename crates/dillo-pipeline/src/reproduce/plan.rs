//! The numbers of each budget, the students and their `dillo train` configurations, and the
//! steering runs of one task.
use std::path::Path;

use dillo_model::config::{Placement, StageConfig, StudentConfig, VerdictMode};
use dillo_model::TrainConfig;
use dillo_sim::Task;
use dillo_steer::{Fallback, Selection};

use super::Budget;
use crate::commands::strings;

/// The numbers of one budget.
pub(crate) struct Plan {
    pub(crate) sac_steps: u64,
    /// Episodes per checkpoint and observation-noise level.
    pub(crate) episodes: usize,
    /// The protocol's minimum of decision-step tuples per task (reported; the run warns below it).
    pub(crate) min_tuples: usize,
    /// Epochs of the verdict head (all training tuples: it needs no language-model pass per step).
    pub(crate) head_epochs: f64,
    /// The 3-stage curriculum of the generating students.
    pub(crate) curriculum: Curriculum,
    /// Test steps each generating student describes (evenly spread; T2O / T2T are scored on them).
    pub(crate) describe_limit: usize,
    /// Test steps of each ZS / FS / CAP baseline.
    pub(crate) baseline_limit: usize,
    pub(crate) steer_episodes: usize,
    /// Base-policy episodes the counterfactual teacher labels (training variants, MT1 seed 42).
    pub(crate) cf_episodes: usize,
    /// Paired episodes of the counterfactual critic's steering run and its controls.
    pub(crate) cf_steer_episodes: usize,
}

/// The budget of a generating (description + verdict) student's curriculum on this CPU.
pub(crate) struct Curriculum {
    pub(crate) batch: usize,
    /// Training examples drawn (evenly) from the train split; the epochs count over these.
    pub(crate) max_train: usize,
    pub(crate) max_val: usize,
    pub(crate) checkpoint_every: usize,
    /// Epochs and peak learning rate of stages 1, 2 and 3.
    pub(crate) stages: [(f64, f64); 3],
}

impl Plan {
    pub(crate) fn of(b: Budget) -> Self {
        match b {
            Budget::Small => Plan {
                sac_steps: 20_000,
                episodes: 10,
                min_tuples: 0,
                head_epochs: 1.0,
                curriculum: Curriculum {
                    batch: 4,
                    max_train: 16,
                    max_val: 8,
                    checkpoint_every: 4,
                    stages: [(1.0, 1e-3), (1.0, 2e-4), (1.0, 2e-4)],
                },
                describe_limit: 8,
                baseline_limit: 2,
                steer_episodes: 6,
                cf_episodes: 2,
                cf_steer_episodes: 6,
            },
            // The curriculum is the budget of the drawer-open student (`runs/student-main.toml`):
            // 28 minutes on one core.
            Budget::Full => Plan {
                sac_steps: 250_000,
                episodes: 200,
                min_tuples: 20_000,
                head_epochs: 3.0,
                curriculum: Curriculum {
                    batch: 8,
                    max_train: 960,
                    max_val: 48,
                    checkpoint_every: 20,
                    stages: [(0.34, 1e-3), (0.75, 2e-4), (0.5, 2e-4)],
                },
                describe_limit: 150,
                baseline_limit: 40,
                steer_episodes: 50,
                // the shipped drawer-open critic's labels; 200 pairs resolve a 15-point gain
                cf_episodes: 150,
                cf_steer_episodes: 200,
            },
        }
    }
}

/// `dir/rel` as a command-line argument.
pub(crate) fn p(dir: &Path, rel: &str) -> String {
    dir.join(rel).display().to_string()
}

/// `dillo policy train` arguments of the SAC run of `task` into `out` (soccer needs the behaviour-cloning
/// term: pure SAC and plain expert seeding stalled below 25 % here).
pub fn sac_train_args(task: Task, out: &str, steps: u64) -> Vec<String> {
    let mut v = strings(&[
        "policy",
        "train",
        "--algo",
        "sac",
        "--task",
        task.name(),
        "--out",
        out,
        "--batch",
        "128",
        "--threads",
        "1",
        "--warmup",
        "500",
        "--eval-every",
        "5000",
        "--eval-episodes",
        "20",
        "--resume-every",
        "10000",
    ]);
    match task {
        Task::Soccer => v.extend(strings(&[
            "--steps",
            &steps.min(200_000).to_string(),
            "--expert-seed-episodes",
            "50",
            "--bc-warm-start",
            "5000",
            "--bc-weight",
            "1.0",
            "--seed",
            "2",
        ])),
        _ => v.extend(strings(&[
            "--steps",
            &steps.to_string(),
            "--expert-seed-episodes",
            "25",
        ])),
    }
    v
}

/// The students of one task: the paper's model and its ablations.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum StudentKind {
    /// The full 3-stage curriculum, token-first verdicts, description + verdict loss (the paper's DILLO).
    Multistage,
    /// The verdict head trained verdict-only from the multistage student's stage-2 checkpoint: the
    /// paper's "verdict only" ablation, and the fast judge steering deploys.
    VerdictOnlyHead,
    /// Stage 3 alone (description + verdict) from a fresh student: the paper's "stage-3 only" ablation.
    Stage3Only,
}

impl StudentKind {
    pub(crate) const ALL: [StudentKind; 3] = [
        StudentKind::Multistage,
        StudentKind::VerdictOnlyHead,
        StudentKind::Stage3Only,
    ];

    /// Folder under the task's run folder.
    pub(crate) fn dir(self) -> &'static str {
        match self {
            StudentKind::Multistage => "student-main",
            StudentKind::VerdictOnlyHead => "student-head",
            StudentKind::Stage3Only => "student-stage3-only",
        }
    }

    /// Its final checkpoint, written by `dillo train`.
    pub(crate) fn checkpoint(self, dir: &Path) -> String {
        p(dir, &format!("{}/student", self.dir()))
    }

    /// Method name of its predictions (the report's row).
    pub(crate) fn method(self) -> &'static str {
        match self {
            StudentKind::Multistage => "dillo-token-first",
            StudentKind::VerdictOnlyHead => "dillo-head",
            StudentKind::Stage3Only => "dillo-stage3-only",
        }
    }

    /// Whether it generates descriptions (and so is scored for T2O / T2T).
    pub(crate) fn describes(self) -> bool {
        self != StudentKind::VerdictOnlyHead
    }

    /// Its `dillo train` configuration, as the training code's own config value.
    pub(crate) fn config(self, dir: &Path, plan: &Plan) -> TrainConfig {
        let c = &plan.curriculum;
        let stages = |epochs: [f64; 3], lrs: [f64; 3]| {
            [0, 1, 2].map(|i| StageConfig {
                epochs: epochs[i],
                lr: lrs[i],
            })
        };
        let curriculum_lrs = c.stages.map(|(_, lr)| lr);
        // The generating students share the curriculum's budget; they differ in the stages they run.
        let generating = |[stage1, stage2, stage3]: [StageConfig; 3]| TrainConfig {
            student: StudentConfig {
                placement: Placement::PromptFirst,
                verdict: VerdictMode::TokenFirst,
                max_description_tokens: 48,
                ..StudentConfig::default()
            },
            data: p(dir, "data"),
            annotations: "geometric".into(),
            out: p(dir, self.dir()),
            stage1,
            stage2,
            stage3,
            desc_weight: 1.0,
            batch_size: c.batch,
            max_train_examples: c.max_train,
            max_val_examples: c.max_val,
            checkpoint_every: c.checkpoint_every,
            threads: 1,
            ..TrainConfig::default()
        };
        match self {
            StudentKind::Multistage => {
                generating(stages(c.stages.map(|(epochs, _)| epochs), curriculum_lrs))
            }
            StudentKind::Stage3Only => {
                generating(stages([0.0, 0.0, c.stages[2].0], curriculum_lrs))
            }
            // Every training tuple, at the fresh linear layer's own learning rate.
            StudentKind::VerdictOnlyHead => {
                let [stage1, stage2, stage3] = stages(
                    [0.0, 0.0, plan.head_epochs],
                    [c.stages[0].1, c.stages[1].1, 1e-3],
                );
                let base = generating([stage1, stage2, stage3]);
                TrainConfig {
                    student: StudentConfig {
                        verdict: VerdictMode::Head,
                        ..base.student.clone()
                    },
                    init_from: p(dir, "student-main/after-stage2"),
                    batch_size: 64,
                    max_train_examples: 0,
                    max_val_examples: 64,
                    checkpoint_every: 200,
                    desc_weight: 0.0,
                    ..base
                }
            }
        }
    }

    /// What the student is, in the first line of its TOML.
    pub(crate) fn what(self) -> &'static str {
        match self {
            StudentKind::Multistage => "the 3-stage curriculum, token-first verdicts",
            StudentKind::Stage3Only => "stage 3 alone from a fresh student, token-first verdicts",
            StudentKind::VerdictOnlyHead => {
                "the verdict head, verdict-only, from the multistage student's stage-2 checkpoint"
            }
        }
    }

    /// [`StudentKind::config`] as the TOML file `dillo train --config` reads (every field written).
    pub(crate) fn config_toml(self, dir: &Path, plan: &Plan) -> String {
        let body = self
            .config(dir, plan)
            .to_toml()
            .expect("a train config always serialises");
        format!(
            "# written by `dillo reproduce metaworld`: {}\n{body}",
            self.what()
        )
    }
}

/// Who judges the candidates of a steering run.
pub(crate) enum ArmJudge {
    Student(StudentKind),
    Critic,
    Oracle,
}

/// One steering run of a task: `steer/<tag>.json`.
pub(crate) struct SteerRun {
    pub(crate) tag: &'static str,
    pub(crate) judge: ArmJudge,
    pub(crate) selection: Selection,
    pub(crate) fallback: Fallback,
    /// What it is, in the report.
    pub(crate) label: &'static str,
}

/// The steering runs of one task. The stage-3-only student is scored on verdicts and descriptions
/// only: a token-first judge costs 45-150 ms per decision on this CPU, and one such steering run
/// (the multistage student's) fits the budget.
pub(crate) const STEER_RUNS: [SteerRun; 5] = [
    SteerRun {
        tag: "head-paper",
        judge: ArmJudge::Student(StudentKind::VerdictOnlyHead),
        selection: Selection::FirstPositive,
        fallback: Fallback::FirstCandidate,
        label: "verdict head, first positive else first candidate (the paper's rule)",
    },
    SteerRun {
        tag: "head-maxp",
        judge: ArmJudge::Student(StudentKind::VerdictOnlyHead),
        selection: Selection::MaxPPositive,
        fallback: Fallback::HighestP,
        label: "verdict head, highest-p positive else highest p",
    },
    SteerRun {
        tag: "multistage-paper",
        judge: ArmJudge::Student(StudentKind::Multistage),
        selection: Selection::FirstPositive,
        fallback: Fallback::FirstCandidate,
        label: "multistage student (token-first), the paper's rule",
    },
    SteerRun {
        tag: "critic-paper",
        judge: ArmJudge::Critic,
        selection: Selection::FirstPositive,
        fallback: Fallback::FirstCandidate,
        label: "MLP critic, the paper's rule",
    },
    SteerRun {
        tag: "oracle",
        judge: ArmJudge::Oracle,
        selection: Selection::FirstPositive,
        fallback: Fallback::FirstCandidate,
        label: "oracle diagnostic: simulated outcome + teacher rule",
    },
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_student_configuration_parses_as_the_protocol_says() {
        let dir = Path::new("runs/x/soccer-v3");
        for budget in [Budget::Small, Budget::Full] {
            let plan = Plan::of(budget);
            for kind in StudentKind::ALL {
                let text = kind.config_toml(dir, &plan);
                let cfg = TrainConfig::from_toml(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
                assert_eq!(
                    cfg,
                    kind.config(dir, &plan),
                    "the TOML reads back as written"
                );
                assert!(text.starts_with("# written by `dillo reproduce metaworld`"));
                assert_eq!(cfg.data, "runs/x/soccer-v3/data");
                assert_eq!(cfg.out, format!("runs/x/soccer-v3/{}", kind.dir()));
                let epochs = [cfg.stage1.epochs, cfg.stage2.epochs, cfg.stage3.epochs];
                assert_eq!(cfg.threads, 1);
                assert_eq!(cfg.annotations, "geometric");
                assert_eq!(cfg.student.max_description_tokens, 48);
                if kind.describes() {
                    let c = &plan.curriculum;
                    assert_eq!(
                        (cfg.batch_size, cfg.max_train_examples, cfg.max_val_examples),
                        (c.batch, c.max_train, c.max_val)
                    );
                    assert_eq!(cfg.checkpoint_every, c.checkpoint_every);
                }
                match kind {
                    StudentKind::Multistage => {
                        assert!(epochs.iter().all(|&e| e > 0.0), "{epochs:?}");
                        assert_eq!(cfg.student.verdict, VerdictMode::TokenFirst);
                        assert!(cfg.init_from.is_empty() && cfg.desc_weight > 0.0);
                    }
                    StudentKind::VerdictOnlyHead => {
                        assert_eq!(epochs, [0.0, 0.0, plan.head_epochs]);
                        assert_eq!(cfg.student.verdict, VerdictMode::Head);
                        assert_eq!(cfg.init_from, "runs/x/soccer-v3/student-main/after-stage2");
                        assert_eq!(cfg.desc_weight, 0.0);
                        assert_eq!(cfg.stage3.lr, 1e-3);
                        assert_eq!(
                            (cfg.batch_size, cfg.max_train_examples, cfg.max_val_examples),
                            (64, 0, 64)
                        );
                        assert_eq!(cfg.checkpoint_every, 200);
                    }
                    StudentKind::Stage3Only => {
                        assert_eq!(epochs, [0.0, 0.0, plan.curriculum.stages[2].0]);
                        assert_eq!(cfg.stage3.lr, plan.curriculum.stages[2].1);
                        assert!(cfg.init_from.is_empty() && cfg.desc_weight > 0.0);
                    }
                }
            }
        }
    }
}
