#!/usr/bin/env bash
# The counterfactual groups: held-out scoring (MT1 3042), validation (MT1 2042), training (MT1 42; the shipped judges' seed-0 set).
set -euo pipefail; source "$(dirname "$0")/env.sh"
L="--task sweep-into-v3 --policy $P --finishes 2 --horizon 250 --stride 1 --label-until-step 60 --no-progress"
t $D counterfactual label $L --episodes 60 --variant-seed 3042 --out $H
t $D counterfactual label $L --episodes 40 --variant-seed 2042 --out $V
t $D counterfactual label $L --episodes 400 --variant-seed 42 --out $G
touch runs/abl-sweep/LABELS_DONE; echo LABELS DONE $(date)
