#!/usr/bin/env bash
# The decision-time benchmarks of README.md in this folder: `dillo bench steer` on the shipped
# students, exact inference against int8 inputs and merged adapters, in interleaved runs of one
# binary (2 rounds), 2 threads. Writes bench-<student>-<mode>-<round>.json here.
set -euo pipefail
cd "$(dirname "$0")/../../.."
D=${DILLO:-target/release/dillo}
OUT=results/lm/fast-inference
declare -A FLAGS=([exact]="" [int8]="--int8-inputs" [merged]="--merge-adapters" [fast]="--int8-inputs --merge-adapters")
for round in 1 2; do
  for mode in exact int8 merged fast; do
    # token-first verdicts (soccer's shipped student): N = 5 and 20
    $D bench steer --student shipped/soccer-v3/student --task soccer-v3 --n 5,20 --cases verdicts \
      --prompt-cache on --iters 60 --threads 2 ${FLAGS[$mode]} --out $OUT/bench-soccer-$mode-$round.json
    # the chosen candidate's description (drawer-open's shipped student, verdict head)
    $D bench steer --student shipped/drawer-open-v3/student --task drawer-open-v3 --n 5 \
      --cases verdicts,verdicts-chosen --prompt-cache on --iters 30 --threads 2 ${FLAGS[$mode]} \
      --out $OUT/bench-drawer-$mode-$round.json
  done
done
