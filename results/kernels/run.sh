#!/usr/bin/env bash
# Table 1's claims with the least margin, made again under each of OpenBLAS's Haswell and
# Sandybridge kernels (docs/results.md, "Under another BLAS kernel"): seed 0 of E2C and
# ms-E2C(3) with the means decoded, and of E2C and ms-E2C(5) with the deconv decoder, at
# Table 1's settings (9000 steps of 128), one BLAS thread a model, two at once: about 85
# minutes on 2 cores at 45 ms per loss_and_grads (the E2C deconv pair: 166 and 184 s at 33
# and 35 ms, their records' seconds and speed_ms).
# Each model's record in results/kernels/<kernel>/.
# Run from anywhere: ./results/kernels/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source results/kernels/train.sh
for kernel in Haswell Sandybridge; do
    train "$kernel" 0 9000 "$kernel/ms-e2c-3-mean-seed0" --K 3 --decoder-input mean &
    train "$kernel" 0 9000 "$kernel/e2c-mean-seed0" --K 1 --stability none --decoder-input mean &
    wait
done
both 0 9000 "" ms-e2c-5-deconv-seed0 --K 5 --decoder deconv
both 0 9000 "" e2c-deconv-seed0 --K 1 --stability none --decoder deconv
