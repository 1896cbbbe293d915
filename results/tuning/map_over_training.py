"""The latent map's quality as a model trains: E2C (or another K) at the main job's
settings, one seed and batch, the map's two measures (planar.map_quality) and three loss
terms of the step every 500 steps. What tells a weak seed from a strong one early.

    OPENBLAS_NUM_THREADS=1 OPENBLAS_CORETYPE=Haswell python results/tuning/map_over_training.py SEED BATCH STEPS [K [BOOST [B_INIT]]]

(BOOST: TrainSettings.consistency_boost, 1 by default, the main job's ms-E2C(5) has 4;
B_INIT: Config.B_init, 0.15 by default, the main job's models have 0.3)

prints one line per 500 steps: seed, batch, step, unfolded, affine R², then the step's
reconstruction, prior KL and consistency terms."""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

import mse2c  # noqa: E402
import planar  # noqa: E402
from lab import runs  # noqa: E402

seed, batch, steps = (int(word) for word in sys.argv[1:4])
K = int(sys.argv[4]) if len(sys.argv) > 4 else 1
boost = float(sys.argv[5]) if len(sys.argv) > 5 else 1.0
B_init = float(sys.argv[6]) if len(sys.argv) > 6 else mse2c.Config.B_init
cfg = mse2c.Config(K=K, stability="none" if K == 1 else "discrete", B_init=B_init)
data = runs.load_planar()


def every_500(state, terms):
    if state.step % 500 == 0:
        quality = planar.map_quality(*mse2c.latent_map(state.params, cfg))
        print(seed, batch, state.step, f"{quality['unfolded']:.3f}", f"{quality['affine_r2']:.3f}",
              f"{terms['reconstruction']:.1f}", f"{terms['kl_prior']:.2f}",
              f"{terms['consistency']:.2f}", flush=True)


started = time.perf_counter()
mse2c.train(cfg, data, steps, np.random.default_rng(seed), mse2c.TrainSettings(batch=batch, consistency_boost=boost),
            verbose=False, callback=every_500)
print(f"done in {time.perf_counter() - started:.0f} s", flush=True)
