#!/usr/bin/env bash
# Regenerate the tables and plots of this folder from the JSON reports of `dillo steer eval` in it.
# Usage: results/counterfactual/regenerate.sh [path/to/dillo]
set -euo pipefail
D=${1:-target/release/dillo}
R=results/counterfactual

# What ships (the critic, argmax, the N recorded with it: 10 for drawer-open and sweep-into, 5 for
# soccer): two held-out variant sets per task; soccer at N = 10 too, for comparison.
$D counterfactual report \
    --run "MT1 1042, N = 10=$R/n10/drawer-open-v3-1042.json" --run "MT1 3042, N = 10=$R/n10/drawer-open-v3-3042.json" \
    --run "MT1 3042, N = 5=$R/soccer3-3042.json" --run "MT1 5042, N = 5=$R/soccer3-5042.json" \
    --run "MT1 3042, N = 10 (not shipped)=$R/n10/soccer-v3-3042.json" \
    --run "MT1 5042, N = 10 (not shipped)=$R/n10/soccer-v3-5042.json" \
    --run "MT1 3042, N = 10=$R/n10/sweep-into-v3-3042.json" --run "MT1 5042, N = 10=$R/n10/sweep-into-v3-5042.json" \
    --out $R/heldout.md --plot $R/heldout.svg \
    --title "held-out steering with the shipped critics, 200 paired episodes per set"

# Every judge and control on the same episodes (N = 5): the critic with the rollout-oracle
# ceiling, then the student's verdict head and its token verdict trained on the same groups.
J=$R/judges
$D counterfactual report \
    --run "MT1 1042, MLP critic + controls=$J/critic-oracle-drawer-open-v3-1042.json" \
    --run "MT1 1042, verdict head=$J/drawer-open-v3-drawer-head-1042.json" \
    --run "MT1 1042, LLM token verdict=$J/drawer-open-v3-drawer-token-e1-1042.json" \
    --run "MT1 3042, MLP critic + controls=$J/critic-oracle-soccer-v3-3042.json" \
    --run "MT1 3042, verdict head=$J/soccer-v3-soccerw-head-d1-3042.json" \
    --run "MT1 3042, LLM token verdict=$J/soccer-v3-soccerw-token-d1-e1-3042.json" \
    --run "MT1 3042, MLP critic + controls=$J/critic-oracle-sweep-into-v3-3042.json" \
    --run "MT1 3042, verdict head=$J/sweep-into-v3-sweepw-head-d99-3042.json" \
    --run "MT1 3042, LLM token verdict=$J/sweep-into-v3-sweepw-token-d99-e1-3042.json" \
    --out $R/judges.md --plot $R/judges.svg \
    --title "every judge and control on the same episodes, N = 5, 200 paired episodes per task"

# The earlier N = 5 held-out table (the critics alone, with the controls).
$D counterfactual report --run "MT1 1042=$R/drawer-1042.json" --run "MT1 3042=$R/drawer-3042.json" \
    --run "MT1 1042, first 100 (ceiling)=$R/drawer-1042-oracle.json" \
    --run "MT1 3042=$R/soccer3-3042.json" --run "MT1 5042=$R/soccer3-5042.json" \
    --run "MT1 3042, first 40 (ceiling)=$R/soccer3-3042-oracle.json" \
    --run "MT1 3042=$R/sweep3-3042.json" --run "MT1 5042=$R/sweep3-5042.json" \
    --run "MT1 3042, first 40 (ceiling)=$R/sweep3-3042-oracle.json" \
    --out $R/heldout-n5.md --plot $R/heldout-n5.svg --title "held-out steering, N = 5, 200 paired episodes per set"

# The ceiling at the shipped N = 10 (drawer-open and sweep-into): the critic with the controls and
# the rollout oracle (M = 1) on the same episodes.
C=$R/ceiling-n10
$D counterfactual report \
    --run "MT1 1042, N = 10, critic + controls + ceiling=$C/drawer-open-v3-1042.json" \
    --run "MT1 3042, N = 10, critic + controls + ceiling=$C/sweep-into-v3-3042.json" \
    --out $C/ceiling-n10.md --title "the shipped critics against the rollout oracle at N = 10, 200 paired episodes per task"

# The value-model variant of the teacher as a steering control (value-oracle: each candidate
# simulated for its chunk only and scored by V), beside the shipped critic on the same episodes.
V=$R/value
$D counterfactual report \
    --run "MT1 1042, N = 10, critic + value oracle=$V/drawer-open-v3-1042.json" \
    --run "MT1 3042, N = 5, critic + value oracle=$V/soccer-v3-3042.json" \
    --run "MT1 3042, N = 10, critic + value oracle=$V/sweep-into-v3-3042.json" \
    --out $V/value-oracle.md --title "steering by the value model's labels (value oracle), 200 paired episodes per task"

# Critics trained on the value model's labels of the same training states (dillo counterfactual
# value-label, then train-critic with the shipped critic's settings), steered like the shipped ones.
$D counterfactual report \
    --run "MT1 1042, N = 10, critic on value labels=$V/drawer-critic-v-1042.json" \
    --run "MT1 3042, N = 5, critic on value labels=$V/soccer-critic-v-3042.json" \
    --run "MT1 3042, N = 10, critic on value labels=$V/sweep-critic-v-3042.json" \
    --out $V/critic-on-value-labels.md --title "critics trained on value-model labels, 200 paired episodes per task"

# The judges' ranking of candidates on held-out groups (`dillo counterfactual label` on the held-out
# variants with each task's labelling recipe, then `eval-critic`): within-state AUC, regret and
# calibration of the shipped critic and of the students trained on groups.
H=$R/heldout-groups
$D counterfactual score-table \
    --score "drawer-open-v3 MT1 1042: MLP critic (shipped)=$H/critic-drawer-1042.json" \
    --score "drawer-open-v3 MT1 1042: verdict head=$H/student-drawer-head-drawer-1042.json" \
    --score "drawer-open-v3 MT1 1042: LLM token verdict=$H/student-drawer-token-e1-drawer-1042.json" \
    --score "soccer-v3 MT1 3042: MLP critic (shipped)=$H/critic-soccer-3042.json" \
    --score "soccer-v3 MT1 3042: verdict head=$H/student-soccerw-head-d1-soccer-3042.json" \
    --score "soccer-v3 MT1 3042: LLM token verdict, adapters trained (shipped student)=$H/student-soccerw-token-lora-e1-soccer-3042.json" \
    --score "sweep-into-v3 MT1 3042: MLP critic (shipped)=$H/critic-sweep-3042.json" \
    --score "sweep-into-v3 MT1 3042: verdict head (shipped student)=$H/student-sweepw-head-d99-sweep-3042.json" \
    --score "sweep-into-v3 MT1 3042: LLM token verdict=$H/student-sweepw-token-d99-e1-sweep-3042.json" \
    --out $H/judges.md

# Which describable quantities of a candidate's outcome rank the candidates of one state (`dillo
# counterfactual cues` on the same held-out groups).
$D counterfactual cue-table --report $H/cues-drawer-1042.json --report $H/cues-soccer-3042.json \
    --report $H/cues-sweep-3042.json --out $H/cues.md

# The paper's ablation on the counterfactual labels (drawer-open, MT1 1042, N = 5, argmax, 200 paired
# episodes): judges trained on the same groups (runs/cf/train-42) that differ in what came before,
# every one steered on the same episodes and decision streams and scored on the same held-out groups.
A=$R/ablation
MS="multistage: stages 1-2 on descriptions (14.4k examples), then q, 3 epochs (token verdict)"
MS2="multistage, another batch order (seed 43)"
SD="multistage, small data: the shipped student (stages 1-2 on about 1k examples), then q, 3 epochs"
SD2="multistage, small data, another batch order (seed 43)"
S1="multistage, small data, 1 epoch of q (the earlier run)"
S3="stage 3 only: no descriptions, q, 3 epochs (token verdict)"
S4="stage 3 only, another batch order (seed 43)"
HD="verdict only: the head on the shipped student's projectors, q, 5 epochs (no LLM pass)"
CR="MLP critic (shipped), q"
$D counterfactual ablation-table \
    --run "$MS=$A/steer-multistage-e3.json" --score "$MS=$A/score-multistage-e3.json" \
    --run "$MS2=$A/steer-multistage-e3-s43.json" --score "$MS2=$A/score-multistage-e3-s43.json" \
    --run "$SD=$A/steer-token-shipped-e3.json" --score "$SD=$A/score-token-shipped-e3.json" \
    --run "$SD2=$A/steer-shipped-e3-s43.json" --score "$SD2=$A/score-shipped-e3-s43.json" \
    --run "$S1=$A/steer-token-e1.json" --score "$S1=$A/score-token-e1.json" \
    --run "$S3=$A/steer-token-fresh-e3.json" --score "$S3=$A/score-token-fresh-e3.json" \
    --run "$S4=$A/steer-token-fresh-e3-s43.json" --score "$S4=$A/score-token-fresh-e3-s43.json" \
    --run "$HD=$A/steer-head.json" --score "$HD=$A/score-head.json" \
    --run "$CR=$A/steer-critic.json" --score "$CR=$A/score-critic.json" \
    --out $A/ablation.md
$D counterfactual report --run "MT1 1042, MLP critic + controls and the M = 1 rollout oracle=$A/steer-critic.json" \
    --out $A/controls.md

# One task's ablation folder DIR (soccer, sweep-into): the same six arms, each language-model arm
# with two batch orders; DESC is the description examples of the multistage arm, CRITIC the
# critic's row name. MT1 3042, N = 5, argmax, 200 paired episodes.
task_ablation() {
    local dir=$1 ms="multistage: stages 1-2 on descriptions ($2 examples), then q, 3 epochs (token verdict)"
    local ms2="multistage, another batch order (seed 43)"
    local s3="stage 3 only: no descriptions, q, 3 epochs (token verdict)"
    local s4="stage 3 only, another batch order (seed 43)"
    local hd="verdict only: the head on the shipped student's projectors, q, 5 epochs (no LLM pass)"
    local cr=$3
    $D counterfactual ablation-table \
        --run "$ms=$dir/steer-multistage-e3.json" --score "$ms=$dir/score-multistage-e3.json" \
        --run "$ms2=$dir/steer-multistage-e3-s43.json" --score "$ms2=$dir/score-multistage-e3-s43.json" \
        --run "$s3=$dir/steer-token-fresh-e3.json" --score "$s3=$dir/score-token-fresh-e3.json" \
        --run "$s4=$dir/steer-token-fresh-e3-s43.json" --score "$s4=$dir/score-token-fresh-e3-s43.json" \
        --run "$hd=$dir/steer-head.json" --score "$hd=$dir/score-head.json" \
        --run "$cr=$dir/steer-critic.json" --score "$cr=$dir/score-critic.json" \
        --out $dir/ablation.md
    $D counterfactual report --run "MT1 3042, MLP critic + controls=$dir/steer-critic.json" --out $dir/controls.md
}
# Soccer: scored on the held-out groups of runs/cfh/soccer-3042, the shipped critic.
task_ablation $A/soccer 9.9k "MLP critic (shipped), q"
# Sweep-into: every judge on the discounted target (discount 0.99), scored on runs/cfh/sweep-3042,
# the critic trained on the same groups as the students.
task_ablation $A/sweep-into 12.5k "MLP critic, the same groups, q"
