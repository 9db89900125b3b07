# Shared by the sweep-into ablation's scripts (issue 20): one binary, one thread, the same episodes.
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1 DILLO_THREADS=1
D=runs/abl-sweep/bin/dillo
P=shipped/sweep-into-v3/policy
G=runs/cf/sweepw-train-42; V=runs/cf/sweepw-val-2042; H=runs/cfh/sweep-3042
O=results/counterfactual/ablation/sweep-into; mkdir -p $O
# N = 5 and argmax like the other tasks' ablations; the discount 0.99 that the shipped sweep-into judges chose on MT1 2042.
STEER="--task sweep-into-v3 --policy $P --selection argmax --n 5 --episodes 200 --variant-seed 3042"
Q="--groups $G --validation $V --discount 0.99 --threads 1 --no-progress"
t() { echo "== $* $(date)"; /usr/bin/time -f "wall %e s" "$@"; }
wait_for() { while kill -0 "$1" 2>/dev/null; do sleep 10; done; }
wait_file() { while [ ! -e "$1" ]; do sleep 10; done; }
steer() { t $D steer eval $STEER --student runs/abl/sweep-$1 --out $O/steer-$1.json; t $D counterfactual eval-critic --student runs/abl/sweep-$1 --groups $H --out $O/score-$1.json; }
