#!/usr/bin/env bash
# Why E2C's map comes out in misplaced pieces, and what puts them together
# (docs/training.md, "K = 1"): K = 1 runs of 5000 steps on the Planar data set (seed 0),
# two at a time with one BLAS thread each; metrics in
# results/tuning/<name>/metrics.json. The E2C run at lambda_1 = 8 is e2c-lambda-8 in
# run.sh. The committed numbers come from Adam with one step count shared by every
# parameter, a variant of mse2c.adam_step's per-parameter count; with adam_step, adam.sh
# shows the difference.
# Run from anywhere: ./results/tuning/k1.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 5000 --quiet \
    --out results/tuning/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
e2c-lambda-40 --K 1 --stability none --lambda-consistency 40
e2c-batch-640 --K 1 --stability none --batch 640 --lambda-consistency 8
nonlinear-lambda-8 --K 1 --stability none --transition nonlinear --lambda-consistency 8
e2c-lambda-24 --K 1 --stability none --lambda-consistency 24
global-lambda-40 --K 1 --stability none --transition global --lambda-consistency 40
nonlinear-lambda-40 --K 1 --stability none --transition nonlinear --lambda-consistency 40
global-lambda-40-frozen --K 1 --stability none --transition global --lambda-consistency 40 --freeze-transition 5000
RUNS
