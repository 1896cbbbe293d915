#!/usr/bin/env bash
# The consistency part's torn map, made again under each of OpenBLAS's Haswell and Sandybridge
# kernels (docs/results.md, "Under another BLAS kernel"): seed 2 of ms-E2C(7) with the means
# decoded at lambda_1 = 40 / 7 (its map torn in Table 1's record, affine R² 0.900) and at the
# default 8 (right, 0.984), at Table 1's settings (9000 steps of 128), one BLAS thread a
# model, two at once. Each model's record, with the command that made it (NumPy's SIMD
# kernels included where they were held), in results/kernels/consistency/<kernel>/.
# Run from anywhere: ./results/kernels/consistency.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
train() {                                       # kernel, folder, options
    local kernel=$1 folder=results/kernels/consistency/$1/$2
    shift 2
    mkdir -p "$folder"
    OPENBLAS_CORETYPE=$kernel python mse2c.py train --seed 2 --steps 9000 --out "$folder" \
        --resume --data-n 4000 --data-dir data --quiet "$@" >> "$folder/train.log" 2>&1
}
for kernel in Haswell Sandybridge; do
    train "$kernel" ms-e2c-7-mean-consistency-40-seed2 --K 7 --decoder-input mean \
        --lambda-consistency 5.714285714285714 &
    train "$kernel" ms-e2c-7-mean-seed2 --K 7 --decoder-input mean &
    wait
done
