#!/usr/bin/env bash
# Counterfactual labelling as a Slurm job array: each array task labels its share of the run's units
# into one shared folder (dillo reads SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_MIN and
# SLURM_ARRAY_TASK_COUNT). Submit from the repository root after `make build`:
#   sbatch scripts/jobs/counterfactual-slurm.sh
# then, once every task has finished, check the folder (it refuses an unfinished run):
#   target/release/dillo counterfactual train-critic --groups runs/cf/train-42 --out runs/cf/critic
#SBATCH --job-name=dillo-label
#SBATCH --array=0-15
#SBATCH --cpus-per-task=2
#SBATCH --time=01:00:00
#SBATCH --output=runs/cf/slurm-%A_%a.log
set -euo pipefail
target/release/dillo counterfactual label \
  --task drawer-open-v3 --policy shipped/drawer-open-v3/policy \
  --episodes 1600 --episodes-per-unit 5 --finishes 2 --horizon 250 --stride 3 \
  --variant-seed 42 --workers "${SLURM_CPUS_PER_TASK:-1}" --no-progress \
  --out runs/cf/train-42
