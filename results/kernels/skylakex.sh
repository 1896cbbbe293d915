#!/usr/bin/env bash
# The two maps of the consistency part that the BLAS kernel moved (docs/results.md, "Under
# another BLAS kernel"), made again under OpenBLAS's SkylakeX kernel, which needs a CPU with
# AVX-512: seed 0 of ms-E2C(3) with the means decoded at lambda_1 = 40 / 3, and seed 2 of
# ms-E2C(7) with the means decoded at 8, at Table 1's settings, one BLAS thread a model, two
# at once (165 and 297 s at 24 ms per loss_and_grads, their records' seconds and speed_ms).
# Each model's record in results/kernels/skylakex/.
# Run from anywhere: ./results/kernels/skylakex.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source results/kernels/train.sh
train SkylakeX 2 9000 skylakex/ms-e2c-7-mean-seed2 --K 7 --decoder-input mean &
train SkylakeX 0 9000 skylakex/ms-e2c-3-mean-consistency-40-seed0 --K 3 --decoder-input mean \
    --lambda-consistency 13.333333333333334 &
wait
