#!/usr/bin/env bash
# The main job's length: E2C and ms-E2C(5), 8000 steps, with batch 128 (the training
# default, seed 0) and with the main job's batch 64 on seeds 1 and 2; and E2C, the model
# whose map comes right last, at 7500 steps of 64 on seeds 0, 1, 2, and at 7000 on seed 0
# (the main job itself trains E2C for 12000 steps of 128). Two at a time, one BLAS thread
# each.
# Run from anywhere: ./results/tuning/main.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 8000 --quiet \
    --out results/tuning/main-job/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
ms-e2c-5-batch-128-seed0 --K 5 --seed 0
e2c-batch-128-seed0 --K 1 --stability none --seed 0
ms-e2c-5-batch-64-seed1 --K 5 --batch 64 --seed 1
e2c-batch-64-seed1 --K 1 --stability none --batch 64 --seed 1
ms-e2c-5-batch-64-seed2 --K 5 --batch 64 --seed 2
e2c-batch-64-seed2 --K 1 --stability none --batch 64 --seed 2
RUNS
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 7500 --quiet \
    --out results/tuning/main-job/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
e2c-batch-64-steps-7500-seed0 --K 1 --stability none --batch 64 --seed 0
e2c-batch-64-steps-7500-seed1 --K 1 --stability none --batch 64 --seed 1
e2c-batch-64-steps-7500-seed2 --K 1 --stability none --batch 64 --seed 2
RUNS
python mse2c.py train --steps 7000 --quiet --out results/tuning/main-job/e2c-batch-64-steps-7000-seed0 \
    --K 1 --stability none --batch 64 --seed 0 > /dev/null && echo "e2c-batch-64-steps-7000-seed0 done"
