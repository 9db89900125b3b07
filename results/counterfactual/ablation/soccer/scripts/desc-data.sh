#!/usr/bin/env bash
set -euo pipefail
cd /work/main
export DILLO_CACHE=$PWD/.cache/dillo MUJOCO_DYNAMIC_LINK_DIR=$PWD/.cache/dillo/mujoco-3.17.0/lib DILLO_PYTHON=$PWD/.cache/dillo/pyvenv/bin/python RAYON_NUM_THREADS=1
D=target/release/dillo
date
$D collect --policy shipped/soccer-v3/policy --task soccer-v3 --episodes 500 --obs-noise 0,0.05,0.1 --out runs/abl/data-soccer
$D annotate --data runs/abl/data-soccer
$D data split runs/abl/data-soccer --by variant
echo DESC DATA DONE $(date)
