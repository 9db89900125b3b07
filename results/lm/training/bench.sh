#!/usr/bin/env bash
# Before / after of the fused training ops (issue 20): `dillo bench train` and the dillo side of
# `dillo bench peer`, alternating an old and a new binary, one thread each.
# Usage: results/lm/training/bench.sh OLD_DILLO NEW_DILLO DATA OUT_DIR [ROUNDS]
set -euo pipefail
old=$1 new=$2 data=$3 out=$4 rounds=${5:-2}
mkdir -p "$out"
export RAYON_NUM_THREADS=1
for round in $(seq 1 "$rounds"); do
  for arm in old new; do
    bin=$old; [ "$arm" = new ] && bin=$new
    "$bin" bench train --data "$data" --batch 8 --steps 3 --threads 1 --out "$out/train-$arm-$round.json" | tail -5
    # the dillo side of the peer configuration only: the peer "python" is `false`, so the run
    # stops after dillo's round, whose line is kept
    "$bin" bench peer --python /bin/false --rounds 1 --steps 2 --threads 1 2>&1 | grep "round 1/1 dillo" \
      | tee "$out/peer-dillo-$arm-$round.txt" || true
  done
done
