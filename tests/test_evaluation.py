"""Evaluation: every metric against a direct, sample-by-sample computation."""

from types import SimpleNamespace

import numpy as np
import pytest

import mse2c
import planar
from helpers import generic_problem, small_config


def direct_bce(logits, x):
    """-log Bernoulli(x | sigmoid(l)), summed over pixels, the textbook way in float64."""
    p = 1.0 / (1.0 + np.exp(-np.asarray(logits, dtype=np.float64)))
    return -np.sum(x * np.log(p) + (1 - x) * np.log1p(-p))


def problem(transition, T=3, N=4, seed=0):
    cfg = small_config(K=1, transition=transition)
    params, _, _, _ = generic_problem(cfg, seed=seed, jitter=0.1)
    rng = np.random.default_rng(seed + 1)
    x = (rng.random((N, T + 1, cfg.x_dim)) < 0.4).astype(np.float64)
    u = rng.uniform(-1, 1, (N, T, cfg.u_dim))
    return cfg, params, SimpleNamespace(x=x, u=u)


def one_step(params, cfg, z, a):
    """The transition's mean from one latent z (Z,) under one action a (U,)."""
    if cfg.transition == "nonlinear":
        g, _ = mse2c.mlp_forward(params, cfg, "trans", np.concatenate([z, a])[None],
                                 len(cfg.transition_hidden) + 1)
        assert cfg.transition_init == "identity" and cfg.u_dim == cfg.z_dim
        return z + cfg.B_init * a + g[0]                 # the skip of the identity start
    A, B, o, _ = mse2c.transition_forward(params, cfg, z[None])
    return A[0] @ z + B[0] @ a + o[0]


@pytest.mark.parametrize("transition", mse2c.TRANSITIONS)
def test_metrics_equal_a_direct_computation_sample_by_sample(transition):
    cfg, params, data = problem(transition)
    metrics = mse2c.evaluate(params, cfg, data, horizon=3)
    N, T = data.u.shape[:2]
    encode = lambda s: mse2c.encoder_forward(params, cfg, s[None])[0][0]      # noqa: E731
    decode = lambda z: mse2c.decoder_forward(params, cfg, z[None])[0][0]      # noqa: E731
    state, following = [], []
    for n in range(N):
        for t in range(T):
            mu = encode(data.x[n, t])
            state.append(direct_bce(decode(mu), data.x[n, t]))
            following.append(direct_bce(decode(one_step(params, cfg, mu, data.u[n, t])),
                                        data.x[n, t + 1]))
    for key, values in (("state_loss", state), ("next_state_loss", following)):
        assert metrics[key]["mean"] == pytest.approx(np.mean(values), rel=1e-10)
        assert metrics[key]["std"] == pytest.approx(np.std(values), rel=1e-8)
    held, reevaluated = np.zeros((N, T)), np.zeros((N, T))
    for n in range(N):
        z0 = encode(data.x[n, 0])
        if transition == "nonlinear":
            fixed = None
        else:
            A, B, o, _ = mse2c.transition_forward(params, cfg, z0[None])
            fixed = (A[0], B[0], o[0])
        z_held, z_re = z0, z0
        for j in range(T):
            a = data.u[n, j]
            z_held = one_step(params, cfg, z_held, a) if fixed is None else \
                fixed[0] @ z_held + fixed[1] @ a + fixed[2]
            z_re = one_step(params, cfg, z_re, a)
            held[n, j] = direct_bce(decode(z_held), data.x[n, j + 1])
            reevaluated[n, j] = direct_bce(decode(z_re), data.x[n, j + 1])
    np.testing.assert_allclose(metrics["jstep_held"]["mean"], held.mean(axis=0), rtol=1e-10)
    np.testing.assert_allclose(metrics["jstep_held"]["std"], held.std(axis=0), rtol=1e-8)
    np.testing.assert_allclose(metrics["jstep_reevaluated"]["mean"], reevaluated.mean(axis=0),
                               rtol=1e-10)
    np.testing.assert_allclose(metrics["jstep_reevaluated"]["std"], reevaluated.std(axis=0),
                               rtol=1e-8)
    assert metrics["jstep_held"]["mean"][0] == pytest.approx(
        np.mean(following[::T]), rel=1e-10)             # j = 1 from s_0 is a next state loss
    if transition == "locally_linear":                  # holding differs from re-evaluating
        assert not np.allclose(held[:, 1:], reevaluated[:, 1:])
    else:                                               # global, nonlinear: the same
        np.testing.assert_allclose(held, reevaluated, rtol=1e-10)


@pytest.mark.parametrize("transition", mse2c.TRANSITIONS)
def test_public_code_metrics_equal_its_forward_pass_sample_by_sample(transition):
    """The public code's protocol: the state loss at a sample z_t of (1), its noise drawn
    from PUBLIC_EVAL_SEED frame after frame (trajectory by trajectory); the next state
    loss one step of the mean from mu_t with the transition at that z_t (nonlinear: from
    z_t itself, the mean of Q^1)."""
    cfg, params, data = problem(transition)
    metrics = mse2c.evaluate(params, cfg, data, horizon=1)
    N, T = data.u.shape[:2]
    eps = np.random.default_rng(mse2c.PUBLIC_EVAL_SEED).standard_normal((N * T, cfg.z_dim))
    decode = lambda z: mse2c.decoder_forward(params, cfg, z[None])[0][0]      # noqa: E731
    state, following = [], []
    for n in range(N):
        for t in range(T):
            mu, logvar, _ = mse2c.encoder_forward(params, cfg, data.x[n, t][None])
            mu, std = mu[0], np.exp(0.5 * logvar[0])
            z = mu + std * eps[n * T + t]
            state.append(direct_bce(decode(z), data.x[n, t]))
            if transition == "nonlinear":
                mean = one_step(params, cfg, z, data.u[n, t])
            else:
                A, B, o, _ = mse2c.transition_forward(params, cfg, z[None])
                mean = A[0] @ mu + B[0] @ data.u[n, t] + o[0]
            following.append(direct_bce(decode(mean), data.x[n, t + 1]))
    for key, values in (("state_loss_public", state), ("next_state_loss_public", following)):
        assert metrics[key]["mean"] == pytest.approx(np.mean(values), rel=1e-10)
        assert metrics[key]["std"] == pytest.approx(np.std(values), rel=1e-8)
    # The protocols differ where the sample matters: the state loss always; the next
    # state loss but for the global transition, whose A, B, o depend on no latent.
    assert metrics["state_loss_public"]["mean"] != pytest.approx(metrics["state_loss"]["mean"])
    same = metrics["next_state_loss_public"]["mean"] == pytest.approx(
        metrics["next_state_loss"]["mean"], rel=1e-12)
    assert same == (transition == "global")


def test_the_protocols_agree_when_the_encoder_is_certain():
    """With the encoder's variance near 0 the sample is the mean: both protocols agree."""
    cfg, params, data = problem("locally_linear")
    last = len(cfg.encoder_hidden)
    params[f"enc.{last}.b"][cfg.z_dim:] = -80.0          # log-variance heads: sigma ~ 4e-18
    m = mse2c.evaluate(params, cfg, data, horizon=1)
    for key in ("state_loss", "next_state_loss"):
        assert m[key + "_public"]["mean"] == pytest.approx(m[key]["mean"], rel=1e-12)


def test_horizon_is_capped_by_the_trajectories():
    cfg, params, data = problem("locally_linear", T=3)
    metrics = mse2c.evaluate(params, cfg, data, horizon=10)
    assert len(metrics["jstep_held"]["mean"]) == 3


def test_a_runaway_rollout_scores_inf_not_nan():
    cfg, params, data = problem("global")
    params["trans.A"] = np.eye(2) * 1e200
    metrics = mse2c.evaluate(params, cfg, data, horizon=3)
    assert np.isfinite(metrics["state_loss"]["mean"])
    assert metrics["jstep_held"]["mean"][-1] == metrics["jstep_held"]["std"][-1] == np.inf


def test_latent_map_encodes_every_valid_position_to_its_mean():
    cfg = mse2c.Config(K=1)
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    pos, mu = mse2c.latent_map(params, cfg)
    assert pos.shape == (1010, 2) and mu.shape == (1010, 2)
    np.testing.assert_array_equal(pos, planar.valid_positions())
    some = [0, 500, 1009]
    images = planar.render(pos[some], np.float32).reshape(3, -1)
    np.testing.assert_allclose(mu[some], mse2c.encoder_forward(params, cfg, images)[0],
                               rtol=1e-5, atol=1e-6)         # float32, batch-size rounding


def grid(n=12):
    x, y = np.meshgrid(np.arange(n), np.arange(n))
    return np.column_stack([x.ravel(), y.ravel()])


def test_map_quality_is_perfect_for_any_affine_image_of_the_grid():
    pos = grid()
    rng = np.random.default_rng(0)
    for _ in range(5):
        M, c = rng.standard_normal((2, 2)), rng.standard_normal(2)
        quality = planar.map_quality(pos, pos @ M + c)
        assert quality["unfolded"] == 1.0
        assert quality["affine_r2"] == pytest.approx(1.0, abs=1e-12)


def test_map_quality_sees_a_mirrored_half_and_a_scrambled_map():
    pos = grid().astype(float)
    mirrored = pos.copy()
    right = pos[:, 0] >= 6
    mirrored[right, 1] = 11 - mirrored[right, 1]             # the right half flipped in y
    quality = planar.map_quality(pos.astype(int), mirrored)
    assert 0.45 < quality["unfolded"] < 0.6 and quality["affine_r2"] < 0.8
    scrambled = np.random.default_rng(0).permutation(pos)
    quality = planar.map_quality(pos.astype(int), scrambled)
    assert quality["unfolded"] < 0.6 and quality["affine_r2"] < 0.1


def test_map_quality_of_a_smooth_bend_keeps_its_orientation_but_loses_r2():
    pos = grid(20)
    angle = pos[:, 0] / 19 * np.pi                            # the grid rolled into a half ring
    radius = 5 + pos[:, 1] / 4
    bent = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    quality = planar.map_quality(pos, bent)
    assert quality["unfolded"] == 1.0 and quality["affine_r2"] < 0.9


def test_map_quality_rejects_a_latent_that_is_not_2d():
    with pytest.raises(ValueError, match=r"mu: expected shape \(144, 2\)"):
        planar.map_quality(grid(), np.zeros((144, 3)))
