#!/usr/bin/env bash
# Why Global E2C's map tears in some seeds (docs/training.md, "Global E2C's torn map"):
# Global E2C runs of 5000 steps on the Planar data set (seed 0) with Table 1's K = 1
# settings (no stability term), one at a time with one BLAS thread, Adam's step count per
# parameter; metrics in results/tuning/<name>/metrics.json. global-lambda-40 (k1.sh) is
# seed 0 at lambda_1 = 40.
# Run from anywhere: ./results/tuning/global.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
xargs -L 1 sh -c 'name=$0; python mse2c.py train --steps 5000 --quiet \
    --out results/tuning/$name --K 1 --stability none --transition global "$@" > /dev/null \
    && echo "$name done"' <<'RUNS'
global-seed3 --seed 3
global-seed4 --seed 4
global-no-freeze --freeze-transition 0
global-B-0.05 --B-init 0.05
global-lambda-100 --lambda-consistency 100
global-lambda-100-seed1 --lambda-consistency 100 --seed 1
global-lambda-100-seed3 --lambda-consistency 100 --seed 3
RUNS
