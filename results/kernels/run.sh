#!/usr/bin/env bash
# Table 1's claims with the least margin, made again under each of OpenBLAS's Haswell and
# Sandybridge kernels (docs/results.md, "Under another BLAS kernel"): seed 0 of E2C and
# ms-E2C(3) with the means decoded, and of E2C and ms-E2C(5) with the deconv decoder, at
# Table 1's settings (9000 steps of 128), one BLAS thread a model, two at once: about 85
# minutes on 2 cores at 45 ms per loss_and_grads (the E2C deconv pair 187 s at 34 ms).
# Each model's record in results/kernels/<kernel>/.
# Run from anywhere: ./results/kernels/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
train() {                                       # kernel, folder, options
    local kernel=$1 folder=results/kernels/$1/$2
    shift 2
    mkdir -p "$folder"
    OPENBLAS_CORETYPE=$kernel python mse2c.py train --seed 0 --steps 9000 --out "$folder" \
        --resume --data-n 4000 --data-dir data --quiet "$@" >> "$folder/train.log" 2>&1
}
for kernel in Haswell Sandybridge; do
    train "$kernel" ms-e2c-3-mean-seed0 --K 3 --decoder-input mean &
    train "$kernel" e2c-mean-seed0 --K 1 --stability none --decoder-input mean &
    wait
done
for kernel in Haswell Sandybridge; do
    train "$kernel" ms-e2c-5-deconv-seed0 --K 5 --decoder deconv &
done
wait
for kernel in Haswell Sandybridge; do
    train "$kernel" e2c-deconv-seed0 --K 1 --stability none --decoder deconv &
done
wait
