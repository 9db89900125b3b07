#!/usr/bin/env bash
# The sweep-into students' descriptions on 150 test-split steps of the description data, one report
# (after chain A, once the multistage student has its verdict).
set -euo pipefail; source "$(dirname "$0")/env.sh"
wait_file $O/score-multistage-e3.json
while ! grep -q "CHAIN A DONE" runs/abl-sweep/chain-a.log; do sleep 10; done
PR=runs/abl-sweep/pred; mkdir -p $PR
t $D predict --student runs/abl/sweep-desc/student --data runs/abl/data-sweep --describe --limit 150 --method descriptions-12.5k --out $PR/desc.parquet
t $D predict --student runs/abl/sweep-multistage-e3 --data runs/abl/data-sweep --describe --limit 150 --method multistage-full --out $PR/multistage.parquet
t $D predict --student shipped/sweep-into-v3/student --data runs/abl/data-sweep --describe --limit 150 --method shipped-student --out $PR/shipped.parquet
t $D eval report --data runs/abl/data-sweep --predictions $PR/desc.parquet --predictions $PR/multistage.parquet --predictions $PR/shipped.parquet --out $O/descriptions
echo DESCS DONE $(date)
