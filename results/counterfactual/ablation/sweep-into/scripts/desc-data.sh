#!/usr/bin/env bash
# The description data (the shipped policy at observation noise 0 / 0.05 / 0.1) and the description stages 1-2.
set -euo pipefail; source "$(dirname "$0")/env.sh"
t $D collect --policy $P --task sweep-into-v3 --episodes 500 --obs-noise 0,0.05,0.1 --out runs/abl/data-sweep --no-progress
t $D annotate --data runs/abl/data-sweep
t $D data split runs/abl/data-sweep --by variant
echo DESC DATA DONE $(date)
