"""lab.bench: the speed of `loss_and_grads`, in milliseconds per call and GFLOP/s."""

from __future__ import annotations

import math
import platform
import time
from pathlib import Path

import numpy as np

from mse2c import (DECODERS, Config, adam_init, adam_step, init_params, loss_and_grads,
                   param_specs, sample_noise)

def _matmul_flops(cfg, N):
    """2 x the multiply-adds of the dense and conv layers in one loss_and_grads call, the
    dominant cost: each weight is used once forward and twice backward (dx and dW)."""
    M, side = N * (cfg.K + 1), math.isqrt(cfg.x_dim)
    transition_rows = N * (cfg.K if cfg.transition == "nonlinear" else 1)
    flops = 0
    for name, (shape, _) in param_specs(cfg).items():
        if not name.endswith(".W"):
            continue
        uses = transition_rows if name.startswith("trans") else M
        if name.startswith("enc.conv"):       # every output pixel of conv i
            uses *= (side // 2 ** (int(name[8:].split(".")[0]) + 1)) ** 2
        elif name.startswith("dec.deconv"):   # every input pixel of transposed conv i
            n = len(cfg.deconv_channels)
            uses *= (side // 2 ** (n - int(name[10:].split(".")[0]))) ** 2
        # The first encoder layer reads data: its backward computes dW only.
        first = name == ("enc.conv0.W" if cfg.encoder == "conv" else "enc.0.W")
        flops += (2 if first else 3) * 2 * uses * math.prod(shape)
    return flops

def _best_seconds(f, repeats):
    f()                                                               # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        f()
        times.append(time.perf_counter() - start)
    return min(times)

def _problem(cfg, N, rng):
    """The model cfg at its starting point and one batch of N windows of sparse images,
    all drawn from rng: params, x (N, K+1, D), u (N, K, U), noise."""
    params = init_params(cfg, rng)
    x = (rng.random((N, cfg.K + 1, cfg.x_dim)) < 0.05).astype(np.float32)
    u = rng.uniform(-1, 1, (N, cfg.K, cfg.u_dim)).astype(np.float32)
    return params, x, u, sample_noise(cfg, N, rng)


SPEED_PROBE = "loss_and_grads of ms-E2C(5), mlp decoder, N = 128, float32, best of 5 calls"

def speed_ms(repeats=5, seed=0):
    """The machine's speed, as a run record states it: milliseconds per loss_and_grads call
    as SPEED_PROBE says, the best of `repeats` calls after a warm-up."""
    cfg = Config(K=5, decoder="mlp", dtype="float32")
    params, x, u, noise = _problem(cfg, 128, np.random.default_rng(seed))
    return 1e3 * _best_seconds(lambda: loss_and_grads(params, cfg, x, u, noise), repeats)

def bench(N=128, K=5, repeats=20, seed=0, decode_chunk=None):
    """Milliseconds per loss_and_grads call, and per step with Adam, float32, for both
    decoders; prints a table. decode_chunk: Config.decode_chunk (None: its default)."""
    rng = np.random.default_rng(seed)
    chunk = "default" if decode_chunk is None else decode_chunk
    here = machine()
    blas = here["blas"]
    print(f"loss_and_grads, N={N}, K={K}, float32, decode_chunk={chunk}, best of {repeats} "
          f"calls; {blas['library']} {blas['kernel']}, BLAS threads: {blas['threads']}, "
          f"numpy's SIMD: {here['simd']}")
    print(f"{'decoder':>8} {'ms/call':>9} {'GFLOP/s':>9} {'+Adam ms':>9}")
    for decoder in DECODERS:
        cfg = Config(K=K, decoder=decoder, decode_chunk=decode_chunk)
        params, x, u, noise = _problem(cfg, N, rng)
        best = _best_seconds(lambda: loss_and_grads(params, cfg, x, u, noise), repeats)
        state = adam_init(params)
        # a small learning rate keeps the parameters, and so the timing, where they were
        step = _best_seconds(lambda: adam_step(params, loss_and_grads(
            params, cfg, x, u, noise)[1], state, lr=1e-6), repeats)
        print(f"{decoder:>8} {best * 1e3:9.1f} {_matmul_flops(cfg, N) / best / 1e9:9.1f} "
              f"{step * 1e3:9.1f}")

def _cpu_model():
    """The CPU's model name, as the operating system gives it ("" if it says none)."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()

def _numpy_blas(libraries):
    """Of threadpoolctl's libraries, the BLAS that NumPy calls: the one in NumPy's folder
    (SciPy, once imported, brings a BLAS of its own), else the first. {} if none."""
    blas = [i for i in libraries if i.get("user_api") == "blas"]
    home = str(Path(np.__file__).resolve().parent)
    return next((i for i in blas if str(Path(i.get("filepath", "")).resolve()).startswith(home)),
                blas[0] if blas else {})

def numpy_simd():
    """The widest of numpy's own SIMD kernels (its ufuncs: exp, log, sums) that it runs here,
    as numpy names it: "X86_V3" (AVX2), "X86_V4" or "AVX512_ICL" (AVX-512), ... It is picked
    at import by the CPU, and NPY_DISABLE_CPU_FEATURES narrows it; float32 results differ in
    their last digits between two of them as between two BLAS kernels. None if unknown."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:                                   # numpy 1
        from numpy.core import _multiarray_umath as umath
    features = getattr(umath, "__cpu_features__", {})
    runs = [t for t in getattr(umath, "__cpu_dispatch__", ()) if features.get(t)]
    return runs[-1] if runs else None

def machine():
    """What a run's float32 numbers depend on besides the code and its settings: numpy's
    version and its SIMD kernels (`numpy_simd`), the BLAS library numpy calls, its version,
    the kernel it runs (OpenBLAS picks it by CPU, or takes OPENBLAS_CORETYPE) and its threads,
    read by threadpoolctl; and the CPU's model. Two runs that differ on another machine
    differ here too, or not."""
    import threadpoolctl
    blas = _numpy_blas(threadpoolctl.threadpool_info())
    return {"numpy": np.__version__, "simd": numpy_simd(),
            "blas": {"library": blas.get("internal_api"), "version": blas.get("version"),
                     "kernel": blas.get("architecture"), "threads": blas.get("num_threads")},
            "cpu": _cpu_model()}
