#!/usr/bin/env bash
# Table 1's order with the samples decoded, ms-E2C(3) ahead of E2C (docs/results.md, "Under
# another BLAS kernel"), made again under each of OpenBLAS's Haswell and Sandybridge kernels:
# seeds 0, 1 and 2 of both, at Table 1's settings (9000 steps of 128), one BLAS thread a
# model, two at once. Each model's record, with the command that made it (NumPy's SIMD
# kernels included where they were held), in results/kernels/order/<kernel>/<model>-seed<s>/.
# Run from anywhere: ./results/kernels/order.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source results/kernels/train.sh
for seed in 0 1 2; do
    for kernel in Haswell Sandybridge; do
        train "$kernel" "$seed" 9000 "order/$kernel/ms-e2c-3-seed$seed" --K 3 &
        train "$kernel" "$seed" 9000 "order/$kernel/e2c-seed$seed" --K 1 --stability none &
        wait
    done
done
