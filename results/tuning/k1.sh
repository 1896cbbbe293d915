#!/usr/bin/env bash
# Why E2C's map comes out in misplaced pieces, and what puts them together (README,
# "The defaults, and how they were chosen"): K = 1 runs of 5000 steps on the Planar data
# set (seed 0), two at a time with one BLAS thread each, about 10 minutes on 2 cores;
# metrics in results/tuning/<name>/metrics.json. The E2C run at lambda_1 = 8 is
# e2c-lambda-8 in run.sh. Made with Adam's single step count: to get the committed
# numbers, run it at commit 4a6d10e with the nonlinear skip of commit 0b1e537, i.e. at
# commit 0b1e537 with adam_step and train's freeze as they were at 4a6d10e.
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
