#!/usr/bin/env bash
# The main job's default, samples or means decoded: E2C and ms-E2C(5) at the main job's
# 7500 steps of 64 with the rollout's means decoded (--decoder-input mean), seeds 0, 1, 2,
# beside results/main (seed 0, samples) and main.sh's E2C of 7500 steps (seeds 1, 2).
# Two at a time, one BLAS thread each. Run from anywhere: ./results/tuning/main-means.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 7500 --batch 64 \
    --decoder-input mean --quiet --out results/tuning/main-job/$name "$@" > /dev/null \
    && echo "$name done"' <<'RUNS'
ms-e2c-5-mean-batch-64-steps-7500-seed0 --K 5 --seed 0
ms-e2c-5-mean-batch-64-steps-7500-seed1 --K 5 --seed 1
ms-e2c-5-mean-batch-64-steps-7500-seed2 --K 5 --seed 2
e2c-mean-batch-64-steps-7500-seed0 --K 1 --stability none --seed 0
e2c-mean-batch-64-steps-7500-seed1 --K 1 --stability none --seed 1
e2c-mean-batch-64-steps-7500-seed2 --K 1 --stability none --seed 2
RUNS
