#!/usr/bin/env bash
# seed43.sh ARM WAIT_PID: the arm trained again with another batch order (seed 43), steered and scored.
set -euo pipefail
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1 DILLO_THREADS=1
while kill -0 $2 2>/dev/null; do sleep 10; done
D=runs/abl-soccer/bin/dillo
G=runs/cf/soccerw-train-42; V=runs/cf/soccerw-val-2042; H=runs/cfh/soccer-3042
O=results/counterfactual/ablation/soccer
S="--task soccer-v3 --policy shipped/soccer-v3/policy --selection argmax --n 5 --episodes 200 --variant-seed 3042"
t() { echo "== $* $(date)"; /usr/bin/time -f "wall %e s" "$@"; }
case $1 in
  multistage-e3) init="--init runs/abl/soccer-desc/student" ;;
  token-fresh-e3) init="" ;;
esac
t $D counterfactual train-student --groups $G --validation $V --verdict token-first $init --epochs 3 --seed 43 --threads 1 --out runs/abl/soccer-$1-s43 --no-progress
t $D steer eval $S --student runs/abl/soccer-$1-s43 --out $O/steer-$1-s43.json
t $D counterfactual eval-critic --student runs/abl/soccer-$1-s43 --groups $H --out $O/score-$1-s43.json
echo SEED43 $1 DONE $(date)
