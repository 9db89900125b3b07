#!/usr/bin/env bash
# After the labels: stage 3 only (two batch orders), the verdict head, the critic on the same groups; each steered and scored.
set -euo pipefail; source "$(dirname "$0")/env.sh"
wait_file runs/abl-sweep/LABELS_DONE
t $D counterfactual train-student $Q --verdict token-first --epochs 3 --out runs/abl/sweep-token-fresh-e3
steer token-fresh-e3
t $D counterfactual train-student $Q --verdict head --init shipped/sweep-into-v3/student --epochs 5 --out runs/abl/sweep-head
steer head
t $D counterfactual train-critic --groups $G --validation $V --discount 0.99 --out runs/abl/sweep-critic
t $D steer eval $STEER --critic runs/abl/sweep-critic --controls deterministic,medoid,random --out $O/steer-critic.json
t $D counterfactual eval-critic --critic runs/abl/sweep-critic --groups $H --out $O/score-critic.json
t $D counterfactual train-student $Q --verdict token-first --epochs 3 --seed 43 --out runs/abl/sweep-token-fresh-e3-s43
steer token-fresh-e3-s43
echo CHAIN A DONE $(date)
