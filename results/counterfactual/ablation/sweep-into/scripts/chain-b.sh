#!/usr/bin/env bash
# After the description stages: the multistage student's verdict on q (two batch orders), steered and scored.
set -euo pipefail; source "$(dirname "$0")/env.sh"
t $D train --config configs/student-sweep-full-descriptions.toml
wait_file runs/abl-sweep/LABELS_DONE
t $D counterfactual train-student $Q --verdict token-first --init runs/abl/sweep-desc/student --epochs 3 --out runs/abl/sweep-multistage-e3
steer multistage-e3
t $D counterfactual train-student $Q --verdict token-first --init runs/abl/sweep-desc/student --epochs 3 --seed 43 --out runs/abl/sweep-multistage-e3-s43
steer multistage-e3-s43
echo CHAIN B DONE $(date)
