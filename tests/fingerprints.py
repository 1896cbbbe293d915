"""The fingerprints of the model's numbers: for every Config variant a committed record
holds (each option, each transition, both decoders, both dtypes), the outputs of
`loss_and_grads` on fixed inputs, and of 20 training steps (the parameters, Adam's moments,
the curves, the evaluations along the way), then `evaluate`, the latent map and control's
one-step linearisation of the trained model. Each array is kept as the SHA-256 of its
bytes, so that "identical" means np.array_equal, bit for bit, with its sum and its sum of
absolute values for a machine with no fixture of its own. A fixture is of a BLAS kernel
and of numpy's SIMD kernels (`lab.bench.numpy_simd`): both change float32's last digits.

    python tests/fingerprints.py     writes tests/fixtures/fingerprints-<kernel>-<simd>.json

under OPENBLAS_CORETYPE=<kernel> for another BLAS kernel and NPY_DISABLE_CPU_FEATURES for
narrower SIMD (docs/tests.md); one BLAS thread either way. tests/test_fingerprints.py compares.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import threadpoolctl

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import control          # noqa: E402
import mse2c            # noqa: E402
import planar           # noqa: E402
import lab.variants     # noqa: E402,F401  (the laboratory's options)
from lab.bench import machine  # noqa: E402

FIXTURES = Path(__file__).resolve().parent / "fixtures"

RECIPE = dict(norm="batch", weight_init="orthogonal", A_form="rank1", transition_init="small",
              dtype="float64", lambda_consistency=0.25, decoder_input="mean")
REFERENCE = dict(batch=8, lr=1e-4, schedule="constant", weight_decay=1e-3, freeze_transition=0)

# name -> (Config overrides, TrainSettings overrides); every variant a committed record holds.
VARIANTS = {
    "e2c": (dict(K=1, stability="none"), {}),
    "e2c-main": (dict(K=1, stability="none", B_init=0.3), {}),
    "ms-e2c-3": (dict(K=3), {}),
    "ms-e2c-5-main": (dict(K=5, B_init=0.3), dict(consistency_boost=4.0)),
    "ms-e2c-7-gershgorin": (dict(K=7, stability="gershgorin"), {}),
    "ms-e2c-3-float64": (dict(K=3, dtype="float64"), {}),
    "global": (dict(K=1, transition="global", stability="none", lambda_consistency=100.0), {}),
    "nonlinear": (dict(K=1, transition="nonlinear", stability="none"), {}),
    "e2c-deconv": (dict(K=1, stability="none", decoder="deconv"), {}),
    "ms-e2c-5-deconv": (dict(K=5, decoder="deconv"), {}),
    "e2c-mean": (dict(K=1, stability="none", decoder_input="mean"), {}),
    "ms-e2c-3-mean-40": (dict(K=3, decoder_input="mean", lambda_consistency=40 / 3), {}),
    "ms-e2c-3-marginal": (dict(K=3, decoder_input="marginal"), {}),
    "e2c-recipe": (dict(K=1, stability="none", **RECIPE), REFERENCE),
    "ms-e2c-5-recipe": (dict(K=5, stability="gershgorin", gersh_eps=1e-8, **RECIPE), REFERENCE),
    "e2c-small-start": (dict(K=1, stability="none", transition_init="small"), {}),
}


def _digest(value):
    """[sha256 of the bytes, sum, sum of |.|] of an array (in float64 for the sums)."""
    a = np.ascontiguousarray(np.asarray(value))
    f = a.astype(np.float64)
    return [hashlib.sha256(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes()).hexdigest()[:20],
            float(np.sum(f)), float(np.sum(np.abs(f)))]


def _leaves(value, prefix=""):
    """Every array or number of a nested dict/list, by path."""
    if isinstance(value, dict):
        return {k: v for key in sorted(value) for k, v in _leaves(value[key], f"{prefix}{key}/").items()}
    if value is None or isinstance(value, str):
        return {prefix[:-1]: value}
    return {prefix[:-1]: _digest(value)}


def _data():
    return planar.load_dataset(24, 10, 0)


def fingerprint(name):
    """name -> {path: digest}: the variant's loss_and_grads, training and evaluations, on
    one BLAS thread (a thread count of its own gives other float32 sums)."""
    with threadpoolctl.threadpool_limits(limits=1, user_api="blas"):
        return _fingerprint(name)


def _fingerprint(name):
    overrides, settings = VARIANTS[name]
    cfg = mse2c.Config(**overrides)
    rng = np.random.default_rng(7)
    data = _data()
    params = mse2c.init_params(cfg, rng)
    x, u = mse2c.draw_batch(data.train.x, data.train.u, cfg.K, 6, rng)
    noise = mse2c.sample_noise(cfg, 6, rng)
    loss, grads, terms = mse2c.loss_and_grads(params, cfg, x, u, noise)
    out = {"init": params, "loss": np.float64(loss), "grads": grads,
           "terms": {k: np.float64(v) for k, v in terms.items()}}
    full = dict(dict(batch=8, freeze_transition=10, eval_every=10), **settings)
    ts = mse2c.TrainSettings(**full)
    state = mse2c.train(cfg, data, 20, np.random.default_rng(3), ts, eval_data=data.test,
                        verbose=False)
    out["train"] = {"params": state.params, "adam_m": state.adam["m"], "adam_v": state.adam["v"],
                    "curves": {k: np.asarray(v) for k, v in state.curves.items()},
                    "evals": {k: np.asarray(v) for k, v in state.evals.items()},
                    "diverged": state.diverged}
    p = state.params
    metrics = mse2c.evaluate(p, cfg, data.test)
    out["evaluate"] = {k: ({kk: np.asarray(vv) for kk, vv in v.items()} if isinstance(v, dict)
                           else np.asarray(v)) for k, v in metrics.items()}
    pos, mu = mse2c.latent_map(p, cfg)
    out["latent_map"] = mu
    z = mu[::97].astype(cfg.dtype)
    a = np.random.default_rng(5).uniform(-3, 3, (len(z), cfg.u_dim)).astype(cfg.dtype)
    out["latent_step"] = list(control.latent_step(p, cfg, z, a))
    p64 = {k: v.astype(np.float64) for k, v in p.items()}
    cfg64 = dataclasses.replace(cfg, dtype="float64")
    out["jacobians"] = list(control.transition_jacobians(p64, cfg64, z.astype(np.float64),
                                                         a.astype(np.float64)))
    out["decoded"] = mse2c.decoder_forward(p, cfg, z)[0]
    return _leaves({k: (dict(enumerate(v)) if isinstance(v, list) else v) for k, v in out.items()})


def machine_name():
    """This machine's fixture name: the BLAS kernel and numpy's SIMD kernels."""
    here = machine()
    return f"{here['blas']['kernel']}-{here['simd']}"


def main():
    FIXTURES.mkdir(exist_ok=True)
    prints = {name: fingerprint(name) for name in VARIANTS}
    path = FIXTURES / f"fingerprints-{machine_name()}.json"
    here = machine()
    path.write_text(json.dumps({"kernel": here["blas"]["kernel"], "simd": here["simd"],
                                "variants": prints}, indent=0) + "\n")
    print(f"wrote {path}: {len(prints)} variants, "
          f"{sum(len(v) for v in prints.values())} arrays")


if __name__ == "__main__":
    main()
