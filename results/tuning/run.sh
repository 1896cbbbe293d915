#!/usr/bin/env bash
# The measurements behind the training defaults (docs/training.md, "ms-E2C(5): the
# freeze, the start, lambda_1, the stability term"). Each line trains one model on the
# Planar data set (seed 0) for 5000 steps and writes results/tuning/<name>/metrics.json;
# two at a time, one BLAS thread each. The committed numbers
# come from Adam with one step count shared by every parameter, a variant of
# mse2c.adam_step's per-parameter count; with adam_step, adam.sh shows the difference.
# Run from anywhere: ./results/tuning/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -P 2 -L 1 sh -c 'name=$0; python mse2c.py train --steps 5000 --quiet \
    --out results/tuning/$name "$@" > /dev/null && echo "$name done"' <<'RUNS'
defaults --K 5
no-freeze --K 5 --freeze-transition 0
gershgorin --K 5 --stability gershgorin
gershgorin-no-freeze --K 5 --stability gershgorin --freeze-transition 0
lambda-0.25 --K 5 --lambda-consistency 0.25
small-init --K 5 --transition-init small
recipe-small-start --K 5 --transition-init small --lambda-consistency 0.25 --stability gershgorin --freeze-transition 0
clip-5000 --K 5 --clip-norm 5000
reference --K 5 --reference
e2c-lambda-8 --K 1 --stability none --lambda-consistency 8
e2c-recipe-small-start --K 1 --stability none --transition-init small --lambda-consistency 0.25 --freeze-transition 0
RUNS
