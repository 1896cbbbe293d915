#!/usr/bin/env bash
# Is it faster to train two models at once, one BLAS thread each (what `table1` and the
# main job do), or one after the other with both threads? Two ms-E2C(5) models of 1500
# steps each, both ways, three times (ROUNDS="1" for once), alternating. Prints the wall seconds of each.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=$(mktemp -d)
train() { python mse2c.py train --K 5 --steps 1500 --quiet --data-dir data --out "$out/$1" --seed "$2" > /dev/null; }
for round in $(seq "${ROUNDS:-3}"); do
    start=$(date +%s.%N)
    OPENBLAS_NUM_THREADS=2 train a 0; OPENBLAS_NUM_THREADS=2 train b 1
    serial=$(echo "$(date +%s.%N) - $start" | bc)
    rm -rf "$out"/*
    start=$(date +%s.%N)
    OPENBLAS_NUM_THREADS=1 train a 0 & OPENBLAS_NUM_THREADS=1 train b 1 & wait
    parallel=$(echo "$(date +%s.%N) - $start" | bc)
    rm -rf "$out"/*
    echo "round $round: one after the other, 2 threads: ${serial} s; at once, 1 thread each: ${parallel} s"
done
rm -rf "$out"
