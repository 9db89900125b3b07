#!/usr/bin/env bash
# Regenerate results/libero/report.md and report.json from the stage outputs kept in this folder
# (and the experts' measurements in bridges/libero/measured/). Usage:
#   results/libero/regenerate.sh [path/to/dillo] [extra `dillo libero report` flags...]
# The counterfactual labels (`--groups`) live in runs/: pass them as extra flags when present
# (`--groups runs/libero-cf-spatial/<task>,...`); without them the label rows of the committed
# report.json are kept (`--labels-from`).
set -euo pipefail
D=${1:-target/release/dillo}
shift || true
L=results/libero
M=bridges/libero/measured
KEEP_LABELS=(--labels-from $L/report.json)
for arg in "$@"; do [[ $arg == --groups* ]] && KEEP_LABELS=(); done
$D libero report \
    --experts $M/expert_object.json,$M/expert_spatial.json,$M/expert_goal.json,$M/expert_goal_other.json,$M/expert_10.json,$M/expert_90.json \
    --act-eval $L/shipped-object-heldout-deterministic.json,$L/shipped-object-heldout-sampled.json,$L/shipped-spatial-heldout-deterministic.json,$L/shipped-spatial-heldout-sampled.json,$L/shipped-goal-heldout-deterministic.json,$L/shipped-goal-heldout-sampled.json \
    --ranking "LIBERO-Spatial critic on its own training states (in-sample)=$L/spatial-critic-training-ranking.json" \
    --steer $L/steer-spatial-critic.json \
    --bench $L/bench-both-cores-busy.json \
    "${KEEP_LABELS[@]}" "$@" --out $L
