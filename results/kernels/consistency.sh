#!/usr/bin/env bash
# The consistency part's maps, made again under each of OpenBLAS's Haswell and Sandybridge
# kernels (docs/results.md, "Under another BLAS kernel"): seed 2 of ms-E2C(7) with the means
# decoded at lambda_1 = 40 / 7 (its map torn in Table 1's record, affine R² 0.900) and at the
# default 8 (right, 0.984); ms-E2C(3) with the means decoded at lambda_1 = 40 / 3, seeds 0 to
# 2 (every map right), and at 8, seeds 1 and 2 (both torn; seed 0 is run.sh's). Table 1's
# settings (9000 steps of 128), one BLAS thread a model, two at once. Each model's record,
# with the command that made it (NumPy's SIMD kernels included where they were held), in
# results/kernels/consistency/<kernel>/.
# Run from anywhere: ./results/kernels/consistency.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source results/kernels/train.sh
for kernel in Haswell Sandybridge; do
    train "$kernel" 2 9000 "consistency/$kernel/ms-e2c-7-mean-consistency-40-seed2" --K 7 \
        --decoder-input mean --lambda-consistency 5.714285714285714 &
    train "$kernel" 2 9000 "consistency/$kernel/ms-e2c-7-mean-seed2" --K 7 --decoder-input mean &
    wait
done
for seed in 0 1 2; do
    both "$seed" 9000 consistency "ms-e2c-3-mean-consistency-40-seed$seed" --K 3 \
        --decoder-input mean --lambda-consistency 13.333333333333334
done
for seed in 1 2; do
    both "$seed" 9000 consistency "ms-e2c-3-mean-seed$seed" --K 3 --decoder-input mean
done
