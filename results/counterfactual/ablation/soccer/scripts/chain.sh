#!/usr/bin/env bash
# chain.sh A|B: the soccer ablation's remaining steps on one core each.
set -euo pipefail
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1 DILLO_THREADS=1
D=runs/abl-soccer/bin/dillo
G=runs/cf/soccerw-train-42; V=runs/cf/soccerw-val-2042; H=runs/cfh/soccer-3042
O=results/counterfactual/ablation/soccer; mkdir -p $O
S="--task soccer-v3 --policy shipped/soccer-v3/policy --selection argmax --n 5 --episodes 200 --variant-seed 3042"
t() { echo "== $* $(date)"; /usr/bin/time -f "wall %e s" "$@"; }
steer() { t $D steer eval $S --student runs/abl/soccer-$1 --out $O/steer-$1.json; t $D counterfactual eval-critic --student runs/abl/soccer-$1 --groups $H --out $O/score-$1.json; }
case $1 in
A)
  while kill -0 $2 2>/dev/null; do sleep 10; done
  t $D counterfactual train-student --groups $G --validation $V --verdict token-first --init runs/abl/soccer-desc/student --epochs 3 --threads 1 --out runs/abl/soccer-multistage-e3 --no-progress
  t $D counterfactual train-student --groups $G --validation $V --verdict head --init shipped/soccer-v3/student --epochs 5 --threads 1 --out runs/abl/soccer-head --no-progress
  steer multistage-e3
  steer head ;;
B)
  while kill -0 $2 2>/dev/null; do sleep 10; done
  t $D steer eval $S --critic shipped/soccer-v3/critic --controls deterministic,medoid,random --out $O/steer-critic.json
  t $D counterfactual eval-critic --critic shipped/soccer-v3/critic --groups $H --out $O/score-critic.json
  t $D counterfactual train-student --groups $G --validation $V --verdict token-first --epochs 3 --threads 1 --out runs/abl/soccer-token-fresh-e3 --no-progress
  steer token-fresh-e3 ;;
esac
echo CHAIN $1 DONE $(date)
