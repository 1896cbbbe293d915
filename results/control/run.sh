#!/usr/bin/env bash
# Control on both protocols, with the three planners, for the main job's two models (their
# checkpoints come from `python mse2c.py`). Every model of Table 1 has the same analysis in
# its record (results/table1/<model>/analysis.json, written by `python mse2c.py table1`).
# Run from anywhere: ./results/control/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
pids=()
for model in e2c-seed0 ms-e2c-5-seed0; do           # the two at once
    python mse2c.py control "results/main/$model/checkpoint.npz" --json \
        --figure "results/control/main-$model.png" > "results/control/main-$model.json" &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
