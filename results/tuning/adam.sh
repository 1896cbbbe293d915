#!/usr/bin/env bash
# The defaults with Adam's step count per parameter (mse2c.adam_step: the transition's
# first steps after the freeze are lr-sized): ms-E2C(5) and E2C, 5000 steps, seed 0, two
# at a time with one BLAS thread each. The "defaults" run of run.sh and e2c-lambda-40 of
# k1.sh are the same models with one step count shared by every parameter
# (docs/training.md, "Adam's step count").
# Run from anywhere: ./results/tuning/adam.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 5000 --quiet \
    --out results/tuning/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
defaults-adam-per-parameter --K 5
e2c-lambda-40-adam-per-parameter --K 1 --stability none
RUNS
