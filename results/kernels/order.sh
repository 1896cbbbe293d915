#!/usr/bin/env bash
# Table 1's order with the samples decoded, ms-E2C(3) ahead of E2C (docs/results.md, "Under
# another BLAS kernel"), made again under each of OpenBLAS's Haswell and Sandybridge kernels:
# seeds 0, 1 and 2 of both, at Table 1's settings (9000 steps of 128), one BLAS thread a
# model, two at once. Each model's record, with the command that made it (NumPy's SIMD
# kernels included where they were held), in results/kernels/order/<kernel>/<model>-seed<s>/.
# Run from anywhere: ./results/kernels/order.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
train() {                                       # kernel, seed, folder, options
    local kernel=$1 seed=$2 folder=results/kernels/order/$1/$3-seed$2
    shift 3
    mkdir -p "$folder"
    OPENBLAS_CORETYPE=$kernel python mse2c.py train --seed "$seed" --steps 9000 --out "$folder" \
        --resume --data-n 4000 --data-dir data --quiet "$@" >> "$folder/train.log" 2>&1
}
for seed in 0 1 2; do
    for kernel in Haswell Sandybridge; do
        train "$kernel" "$seed" ms-e2c-3 --K 3 &
        train "$kernel" "$seed" e2c --K 1 --stability none &
        wait
    done
done
