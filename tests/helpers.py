"""Small configurations and data shared by the model tests."""

import numpy as np

import mse2c


def small_config(**overrides):
    """A model small enough for many loss calls (a few hundred parameters, a few
    milliseconds a call): 4x4 images, two stride-2 layers in the conv encoder and deconv
    decoder."""
    settings = dict(z_dim=2, u_dim=2, x_dim=16, encoder_hidden=(5,), decoder_hidden=(5,),
                    transition_hidden=(4,), conv_channels=(2, 3), deconv_channels=(3, 2),
                    sigma_w=0.3, dtype="float64")
    settings.update(overrides)
    return mse2c.Config(**settings)


def generic_problem(cfg, N=3, seed=0, jitter=0.3):
    """Parameters, data and noise at a generic point.

    init_params starts every bias at exactly 0, which can put a ReLU exactly on its kink
    (an input row of zeros); jittering every parameter moves the point off all kinks."""
    rng = np.random.default_rng(seed)
    params = {k: v + jitter * rng.standard_normal(v.shape).astype(v.dtype)
              for k, v in mse2c.init_params(cfg, rng).items()}
    x = rng.random((N, cfg.K + 1, cfg.x_dim)).astype(cfg.dtype)
    u = rng.uniform(-1, 1, (N, cfg.K, cfg.u_dim)).astype(cfg.dtype)
    noise = mse2c.sample_noise(cfg, N, rng)
    return params, x, u, noise
