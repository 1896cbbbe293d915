# Sourced by this folder's scripts, from the project's root:
#   train KERNEL SEED STEPS FOLDER [OPTIONS]   one model, `python mse2c.py train` on Table 1's
#       data set under OPENBLAS_CORETYPE=KERNEL with one BLAS thread, into
#       results/kernels/FOLDER (gone on from its checkpoint if stopped), its log appended to
#       FOLDER/train.log;
#   both SEED STEPS DIR NAME [OPTIONS]         that model under Haswell and Sandybridge at
#       once, into results/kernels/DIR/<kernel>/NAME (DIR "": results/kernels/<kernel>/NAME).
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
train() {
    local kernel=$1 seed=$2 steps=$3 folder=results/kernels/$4
    shift 4
    mkdir -p "$folder"
    OPENBLAS_CORETYPE=$kernel python mse2c.py train --seed "$seed" --steps "$steps" \
        --out "$folder" --resume --data-n 4000 --data-dir data --quiet "$@" \
        >> "$folder/train.log" 2>&1
}
both() {
    local seed=$1 steps=$2 dir=$3 name=$4
    shift 4
    for kernel in Haswell Sandybridge; do
        train "$kernel" "$seed" "$steps" "${dir:+$dir/}$kernel/$name" "$@" &
    done
    wait
}
