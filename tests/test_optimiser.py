"""Adam: Algorithm 1 of Kingma and Ba (2015), in place, float32 kept float32."""

import numpy as np
import pytest

import mse2c
from helpers import generic_problem, small_config


def adam_loop(p, grads_per_step, lr, beta1, beta2, eps):
    """Algorithm 1 written out entry by entry, for one parameter array."""
    p, m, v = p.copy(), np.zeros_like(p), np.zeros_like(p)
    for t, g in enumerate(grads_per_step, start=1):
        for i in np.ndindex(p.shape):
            m[i] = beta1 * m[i] + (1 - beta1) * g[i]
            v[i] = beta2 * v[i] + (1 - beta2) * g[i] ** 2
            m_hat, v_hat = m[i] / (1 - beta1 ** t), v[i] / (1 - beta2 ** t)
            p[i] -= lr * m_hat / (np.sqrt(v_hat) + eps)
    return p


def test_adam_equals_algorithm_1_step_by_step():
    rng = np.random.default_rng(0)
    params = {"a": rng.standard_normal((3, 4)), "b": rng.standard_normal(5)}
    grads = [{k: rng.standard_normal(v.shape) for k, v in params.items()} for _ in range(4)]
    expected = {k: adam_loop(params[k], [g[k] for g in grads], 0.01, 0.8, 0.95, 1e-3)
                for k in params}
    state = mse2c.adam_init(params)
    for g in grads:
        mse2c.adam_step(params, g, state, lr=0.01, beta1=0.8, beta2=0.95, eps=1e-3)
    assert state["t"] == {"a": 4, "b": 4}
    for k in params:
        np.testing.assert_allclose(params[k], expected[k], rtol=1e-12, atol=1e-15)


def test_first_step_moves_every_entry_by_lr_against_its_gradient():
    """With bias correction, m^ = g and v^ = g^2 at t = 1: the step is lr g / (|g| + eps)."""
    rng = np.random.default_rng(1)
    p = {"w": rng.standard_normal(50)}
    g = {"w": rng.choice([-1.0, 1.0], 50) * rng.uniform(0.5, 2.0, 50)}
    before = p["w"].copy()
    mse2c.adam_step(p, g, mse2c.adam_init(p), lr=0.1, eps=1e-12)
    np.testing.assert_allclose(p["w"] - before, -0.1 * np.sign(g["w"]), rtol=1e-10)


def test_adam_keeps_float32_and_updates_in_place():
    params = {"w": np.ones((4, 3), dtype=np.float32)}
    array = params["w"]
    state = mse2c.adam_init(params)
    mse2c.adam_step(params, {"w": np.full((4, 3), 0.5, dtype=np.float32)}, state)
    assert params["w"] is array and array.dtype == np.float32
    assert all(s["w"].dtype == np.float32 for s in (state["m"], state["v"]))
    assert np.all(array < 1)


def test_adam_trains_the_model_on_a_fixed_batch():
    """300 steps on one batch of binary images, noise held fixed, halve the loss (it
    falls from 35.4 to 17.9) and lower both Bernoulli terms."""
    cfg = small_config(K=2)
    params, x, u, noise = generic_problem(cfg, N=8, jitter=0.0)
    x = (x > 0.5).astype(x.dtype)
    _, terms0 = mse2c.loss(params, cfg, x, u, noise)
    state = mse2c.adam_init(params)
    for _ in range(300):
        mse2c.adam_step(params, mse2c.loss_and_grads(params, cfg, x, u, noise)[1], state,
                        lr=1e-2)
    _, terms = mse2c.loss(params, cfg, x, u, noise)
    assert terms["total"] < 0.6 * terms0["total"], (terms0, terms)
    assert terms["reconstruction"] < terms0["reconstruction"]
    assert terms["prediction"] < terms0["prediction"]


@pytest.mark.parametrize("kwargs, message", [
    (dict(lr=0.0), r"^lr: expected a positive finite number"),
    (dict(beta1=1.0), r"^beta1: expected a float in \[0, 1\), got 1\.0$"),
    (dict(beta2=-0.1), r"^beta2:"),
    (dict(eps=float("nan")), r"^eps:"),
])
def test_bad_hyper_parameters_raise_value_error_naming_them(kwargs, message):
    params = {"w": np.zeros(2)}
    with pytest.raises(ValueError, match=message):
        mse2c.adam_step(params, {"w": np.ones(2)}, mse2c.adam_init(params), **kwargs)


def test_gradients_with_other_keys_raise_value_error():
    params = {"w": np.zeros(2)}
    with pytest.raises(ValueError, match=r"^grads: expected keys among those of params, "
                                         r"\['w'\], got \['v'\] besides$"):
        mse2c.adam_step(params, {"v": np.ones(2)}, mse2c.adam_init(params))


def test_a_parameter_without_a_gradient_is_left_and_starts_at_t_1_when_it_gets_one():
    """Held still for 5 steps, then stepped: its first step is lr against its gradient,
    as at the start of a run (no kick from a late step's bias correction)."""
    rng = np.random.default_rng(2)
    params = {"a": rng.standard_normal(6), "b": rng.standard_normal(6)}
    state = mse2c.adam_init(params)
    held = params["b"].copy()
    for _ in range(5):
        mse2c.adam_step(params, {"a": rng.standard_normal(6)}, state, lr=0.1, eps=1e-12)
    assert np.array_equal(params["b"], held) and not np.any(state["m"]["b"])
    assert state["t"] == {"a": 5, "b": 0}
    g = rng.choice([-1.0, 1.0], 6) * rng.uniform(0.5, 2.0, 6)
    mse2c.adam_step(params, {"a": rng.standard_normal(6), "b": g}, state, lr=0.1, eps=1e-12)
    np.testing.assert_allclose(params["b"] - held, -0.1 * np.sign(g), rtol=1e-10)
    assert state["t"] == {"a": 6, "b": 1}


def test_a_state_without_a_count_per_parameter_raises_value_error():
    params = {"w": np.zeros(2)}
    state = mse2c.adam_init(params)
    state["t"] = 0                                       # the old single count
    with pytest.raises(ValueError, match=r"^state: expected adam_init\(params\)'s dict"):
        mse2c.adam_step(params, {"w": np.ones(2)}, state)


@pytest.mark.parametrize("p_dtype, g_dtype", [(np.float32, np.float32), (np.float64, np.float64),
                                              (np.float32, np.float64), (np.float64, np.float32)])
def test_adam_step_is_the_algorithm_written_out_bit_for_bit(p_dtype, g_dtype):
    """Two steps against Algorithm 1 written out with fresh arrays, in the same order of
    operations: the same bits, whatever the dtypes of the parameters and the gradients."""
    rng = np.random.default_rng(0)
    p = {"w": rng.standard_normal((7, 5)).astype(p_dtype)}
    mine, state = {"w": p["w"].copy()}, mse2c.adam_init(p)
    m, v, w = np.zeros_like(p["w"]), np.zeros_like(p["w"]), p["w"].copy()
    for t in (1, 2):
        g = rng.standard_normal((7, 5)).astype(g_dtype)
        mse2c.adam_step(mine, {"w": g}, state, lr=1e-2)
        m *= 0.9
        m += (1.0 - 0.9) * g
        v *= 0.999
        v += (1.0 - 0.999) * g * g
        step = np.sqrt(v / (1.0 - 0.999 ** t))
        step += 1e-8
        step = m / step
        step *= 1e-2 / (1.0 - 0.9 ** t)
        w -= step
        assert mine["w"].dtype == p_dtype and np.array_equal(mine["w"], w)
