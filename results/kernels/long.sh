#!/usr/bin/env bash
# The closest order of Table 1's long rows with the means decoded, made again under
# OpenBLAS's Sandybridge kernel (docs/results.md, "Under another BLAS kernel"): seed 2 of E2C
# and ms-E2C(5), 0.08 nats apart one step ahead under Haswell (results/table1), at 45000
# steps of 128, one BLAS thread a model, two at once. Each model's record, with the command
# that made it (NumPy's SIMD kernels included where they were held), in
# results/kernels/Sandybridge/<model>-seed2/.
# Run from anywhere: ./results/kernels/long.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source results/kernels/train.sh
train Sandybridge 2 45000 Sandybridge/e2c-mean-long-seed2 --K 1 --stability none \
    --decoder-input mean &
train Sandybridge 2 45000 Sandybridge/ms-e2c-5-mean-long-seed2 --K 5 --decoder-input mean &
wait
