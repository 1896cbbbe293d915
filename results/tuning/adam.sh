#!/usr/bin/env bash
# The defaults again once Adam keeps a step count per parameter (so the transition's first
# steps after the freeze are lr-sized): ms-E2C(5) and E2C, 5000 steps, seed 0, two at once
# with one BLAS thread each; compare with the "defaults" rows of run.sh and k1.sh, made
# with a single step count. Run from anywhere: ./results/tuning/adam.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 5000 --quiet \
    --out results/tuning/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
defaults-adam-per-parameter --K 5
e2c-lambda-40-adam-per-parameter --K 1 --stability none
RUNS
