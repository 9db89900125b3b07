#!/usr/bin/env bash
# The soccer students' descriptions on 150 test-split steps of the description data, one report.
set -euo pipefail
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1 DILLO_THREADS=1
while kill -0 $1 2>/dev/null; do sleep 10; done
D=runs/abl-soccer/bin/dillo
P=runs/abl-soccer/pred; mkdir -p $P
t() { echo "== $* $(date)"; /usr/bin/time -f "wall %e s" "$@"; }
t $D predict --student runs/abl/soccer-desc/student --data runs/abl/data-soccer --describe --limit 150 --method descriptions-9.9k --out $P/desc.parquet
t $D predict --student runs/abl/soccer-multistage-e3 --data runs/abl/data-soccer --describe --limit 150 --method multistage-full --out $P/multistage.parquet
t $D predict --student shipped/soccer-v3/student --data runs/abl/data-soccer --describe --limit 150 --method shipped-student-no-descriptions --out $P/shipped.parquet
t $D eval report --data runs/abl/data-soccer --predictions $P/desc.parquet --predictions $P/multistage.parquet --predictions $P/shipped.parquet --out results/counterfactual/ablation/soccer/descriptions
echo DESCS DONE $(date)
