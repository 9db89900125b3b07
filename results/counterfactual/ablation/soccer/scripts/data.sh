#!/usr/bin/env bash
# Soccer ablation (issue 20): counterfactual groups and description data, one core.
set -euo pipefail
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1
D=target/release/dillo
P=shipped/soccer-v3/policy
$D counterfactual label --task soccer-v3 --policy $P --episodes 400 --finishes 2 --horizon 250 --stride 1 --label-until-step 50 --variant-seed 42 --out runs/cf/soccerw-train-42 --no-progress
$D counterfactual label --task soccer-v3 --policy $P --episodes 60 --finishes 2 --horizon 250 --stride 1 --label-until-step 50 --variant-seed 3042 --out runs/cfh/soccer-3042 --no-progress
$D counterfactual label --task soccer-v3 --policy $P --episodes 40 --finishes 2 --horizon 250 --stride 1 --label-until-step 50 --variant-seed 2042 --out runs/cf/soccerw-val-2042 --no-progress
echo LABELS DONE $(date)
