"""Hand-written gradients against centred differences, float64.

Tolerances (max error relative to the tensor's largest gradient, see check_gradients):
primitives 1e-7, the whole model 1e-6."""

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import mse2c
from helpers import generic_problem, small_config

PRIMITIVE_TOL = 1e-7
MODEL_TOL = 1e-6


def check_primitive(forward, backward, inputs, rng):
    """Gradient-check a layer through the scalar sum(forward(**inputs) * dout)."""
    out, _ = forward(**inputs)
    dout = rng.standard_normal(out.shape)

    def f(p):
        return float(np.sum(forward(**p)[0] * dout))

    analytic = dict(zip(inputs, backward(dout, forward(**inputs)[1])))
    return mse2c.check_gradients(f, inputs, analytic)


def test_linear_gradients_match_differences():
    rng = np.random.default_rng(0)
    inputs = {"x": rng.standard_normal((4, 3)), "W": rng.standard_normal((3, 5)),
              "b": rng.standard_normal(5)}
    errors = check_primitive(mse2c.linear_forward, mse2c.linear_backward, inputs, rng)
    assert max(errors.values()) <= PRIMITIVE_TOL, errors


def test_linear_backward_can_skip_the_input_gradient():
    rng = np.random.default_rng(1)
    x, W, b = rng.standard_normal((4, 3)), rng.standard_normal((3, 2)), np.zeros(2)
    _, cache = mse2c.linear_forward(x, W, b)
    dy = rng.standard_normal((4, 2))
    dx, dW, db = mse2c.linear_backward(dy, cache, need_dx=False)
    full = mse2c.linear_backward(dy, cache)
    assert dx is None
    np.testing.assert_array_equal(dW, full[1])
    np.testing.assert_array_equal(db, full[2])


def test_relu_gradient_matches_differences_away_from_zero():
    rng = np.random.default_rng(2)
    # Entries at least 0.1 from the kink, so a step of 1e-5 never crosses it.
    x = rng.choice([-1.0, 1.0], (5, 7)) * rng.uniform(0.1, 2.0, (5, 7))
    errors = check_primitive(lambda x: mse2c.relu_forward(x),
                             lambda d, c: (mse2c.relu_backward(d, c),), {"x": x}, rng)
    assert errors["x"] <= PRIMITIVE_TOL


CONV_CASES = [  # (C_in, C_out, H, W, k, stride, padding)
    (1, 2, 5, 5, 3, 1, 0), (2, 3, 6, 5, 3, 2, 1), (2, 2, 8, 8, 4, 2, 1), (3, 1, 7, 6, 2, 3, 2)]


CONVOLUTIONS = {  # name: (forward, backward, kernel shape from (C_in, C_out, k))
    "conv2d": (mse2c.conv2d_forward, mse2c.conv2d_backward, lambda i, o, k: (o, i, k, k)),
    "conv_transpose2d": (mse2c.conv_transpose2d_forward, mse2c.conv_transpose2d_backward,
                         lambda i, o, k: (i, o, k, k)),
}


@pytest.mark.parametrize("layer", CONVOLUTIONS)
@pytest.mark.parametrize("C_in, C_out, H, W, k, stride, padding", CONV_CASES)
def test_convolution_gradients_match_differences(layer, C_in, C_out, H, W, k, stride, padding):
    forward, backward, kernel_shape = CONVOLUTIONS[layer]
    rng = np.random.default_rng(3)
    inputs = {"x": rng.standard_normal((C_in, H, W, 2)),
              "W": rng.standard_normal(kernel_shape(C_in, C_out, k)),
              "b": rng.standard_normal(C_out)}
    errors = check_primitive(lambda x, W, b: forward(x, W, b, stride, padding), backward,
                             inputs, rng)
    assert max(errors.values()) <= PRIMITIVE_TOL, errors


def output_sides(layer, H, W, k, stride, padding):
    if layer == "conv2d":
        return [(n + 2 * padding - k) // stride + 1 for n in (H, W)]
    return [(n - 1) * stride + k - 2 * padding for n in (H, W)]


SMALL_GEOMETRIES = [g for g in itertools.product(range(1, 7), range(1, 7), range(1, 8),
                                                  range(1, 4), range(5))]   # H, W, k, s, p


@pytest.mark.parametrize("layer", CONVOLUTIONS)
def test_input_gradient_is_the_adjoint_of_the_forward_pass_on_every_small_geometry(layer):
    """<forward(x), dy> = <x, backward(dy)[dx]> with no bias, exhaustively over maps of
    1-6 pixels, kernels 1-7, strides 1-3 and padding 0-4: the slice arithmetic of
    `_col2im` and of the padded `_im2col` checked without finite differences."""
    forward, backward, kernel_shape = CONVOLUTIONS[layer]
    rng = np.random.default_rng(8)
    checked = 0
    for H, W, k, stride, padding in SMALL_GEOMETRIES:
        if min(output_sides(layer, H, W, k, stride, padding)) < 1:
            continue
        x = rng.standard_normal((2, H, W, 1))
        kernel = rng.standard_normal(kernel_shape(2, 2, k))
        y, cache = forward(x, kernel, np.zeros(2), stride, padding)
        dy = rng.standard_normal(y.shape)
        dx = backward(dy, cache)[0]
        assert np.isclose(np.sum(y * dy), np.sum(x * dx), rtol=1e-12, atol=1e-12), \
            (H, W, k, stride, padding)
        checked += 1
    assert checked > 1000


@settings(max_examples=60, deadline=None)
@given(layer=st.sampled_from(sorted(CONVOLUTIONS)), H=st.integers(1, 6), W=st.integers(1, 6),
       k=st.integers(1, 7), stride=st.integers(1, 3), padding=st.integers(0, 4),
       seed=st.integers(0, 2 ** 32 - 1))
def test_convolution_gradients_hold_for_random_small_geometries(layer, H, W, k, stride,
                                                                padding, seed):
    """Tiny maps, big padding, strides wider than the kernel: kernel offsets that cover
    no pixel, or only padding, are where slice arithmetic goes wrong."""
    forward, backward, kernel_shape = CONVOLUTIONS[layer]
    assume(min(output_sides(layer, H, W, k, stride, padding)) >= 1)
    rng = np.random.default_rng(seed)
    inputs = {"x": rng.standard_normal((2, H, W, 2)),
              "W": rng.standard_normal(kernel_shape(2, 3, k)), "b": rng.standard_normal(3)}
    errors = check_primitive(lambda x, W, b: forward(x, W, b, stride, padding), backward,
                             inputs, rng)
    assert max(errors.values()) <= PRIMITIVE_TOL, errors


def naive_conv2d(x, W, b, stride, padding):
    """The definition, one output entry at a time, on batch-first images (M, C, H, W)."""
    M, C_in, H, Wd = x.shape
    C_out, _, k, _ = W.shape
    xp = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    Ho, Wo = (H + 2 * padding - k) // stride + 1, (Wd + 2 * padding - k) // stride + 1
    y = np.zeros((M, C_out, Ho, Wo))
    for m, o, i, j in itertools.product(range(M), range(C_out), range(Ho), range(Wo)):
        patch = xp[m, :, i * stride:i * stride + k, j * stride:j * stride + k]
        y[m, o, i, j] = np.sum(patch * W[o]) + b[o]
    return y


@pytest.mark.parametrize("C_in, C_out, H, W, k, stride, padding", CONV_CASES)
def test_conv2d_equals_the_loop_definition(C_in, C_out, H, W, k, stride, padding):
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, C_in, H, W))
    Wt, b = rng.standard_normal((C_out, C_in, k, k)), rng.standard_normal(C_out)
    # mse2c stores maps batch last: (C, H, W, M).
    y, _ = mse2c.conv2d_forward(x.transpose(1, 2, 3, 0), Wt, b, stride, padding)
    np.testing.assert_allclose(y.transpose(3, 0, 1, 2), naive_conv2d(x, Wt, b, stride, padding),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("C_in, C_out, H, W, k, stride, padding",
                         [c for c in CONV_CASES
                          if (c[2] + 2 * c[6] - c[4]) % c[5] == 0 == (c[3] + 2 * c[6] - c[4]) % c[5]])
def test_conv_transpose2d_is_the_adjoint_of_conv2d(C_in, C_out, H, W, k, stride, padding):
    """<conv(x), y> = <x, conv_transpose(y)> with the same kernel and no bias: the
    transposed convolution rebuilt from its definition as an adjoint."""
    rng = np.random.default_rng(6)
    x = rng.standard_normal((C_in, H, W, 2))
    kernel = rng.standard_normal((C_out, C_in, k, k))
    y, _ = mse2c.conv2d_forward(x, kernel, np.zeros(C_out), stride, padding)
    probe = rng.standard_normal(y.shape)
    # conv2d reads W as (C_out, C_in, k, k); its adjoint reads the same array as
    # (C_in of the adjoint, C_out of the adjoint): no transpose.
    back, _ = mse2c.conv_transpose2d_forward(probe, kernel,
                                             np.zeros(C_in), stride, padding)
    assert back.shape == x.shape
    assert np.isclose(np.sum(y * probe), np.sum(x * back), rtol=1e-12)


# --- the whole model ---------------------------------------------------------------

def model_errors(cfg, weights=None, seed=0):
    params, x, u, noise = generic_problem(cfg, seed=seed)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise, weights)
    errors = mse2c.check_gradients(
        lambda p: mse2c.loss(p, cfg, x, u, noise, weights)[0], params, grads)
    return errors, grads


GRID = list(itertools.product(mse2c.TRANSITIONS, (1, 2, 4), mse2c.DECODERS))


@pytest.mark.slow
@pytest.mark.parametrize("stability", mse2c.STABILITIES)
@pytest.mark.parametrize("transition, K, decoder", GRID)
def test_total_loss_gradient_matches_differences(transition, K, decoder, stability):
    # The deconv runs pair with the conv encoder, so every layer type is in some run.
    cfg = small_config(K=K, transition=transition, decoder=decoder, stability=stability,
                       encoder="conv" if decoder == "deconv" else "mlp")
    errors, _ = model_errors(cfg)
    assert max(errors.values()) <= MODEL_TOL, errors


def alone(term):
    return {name: float(name == term) for name in mse2c.LOSS_TERMS}


@pytest.mark.slow
@pytest.mark.parametrize("term", ["reconstruction", "prediction", "kl_prior", "consistency"])
@pytest.mark.parametrize("transition, K, decoder", GRID)
def test_each_term_alone_matches_differences(transition, K, decoder, term):
    cfg = small_config(K=K, transition=transition, decoder=decoder,
                       encoder="conv" if decoder == "deconv" else "mlp")
    errors, _ = model_errors(cfg, alone(term))
    assert max(errors.values()) <= MODEL_TOL, errors


@pytest.mark.parametrize("stability", ["gershgorin", "discrete"])
@pytest.mark.parametrize("transition, A_form",
                         [("locally_linear", "full"), ("locally_linear", "rank1"),
                          ("global", "full")])
@pytest.mark.parametrize("K", [1, 4])
def test_stability_term_alone_matches_differences(transition, A_form, K, stability):
    cfg = small_config(K=K, transition=transition, A_form=A_form, stability=stability,
                       gersh_eps=0.5)
    errors, grads = model_errors(cfg, alone("stability"))
    assert max(errors.values()) <= MODEL_TOL, errors
    trans = [k for k in grads if k.startswith("trans")]
    assert any(np.any(grads[k] != 0) for k in trans), "the check must exercise active rows"


@pytest.mark.parametrize("K", [1, 3])
def test_rank_one_transition_gradient_matches_differences(K):
    cfg = small_config(K=K, A_form="rank1")
    errors, _ = model_errors(cfg)
    assert max(errors.values()) <= MODEL_TOL, errors


def test_gradient_check_detects_a_wrong_gradient():
    """The checker itself: a gradient off by 1 % in one entry must fail the tolerance."""
    cfg = small_config(K=2)
    params, x, u, noise = generic_problem(cfg)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)
    name = "trans.A.W"
    flat = grads[name].reshape(-1)
    flat[np.argmax(np.abs(flat))] *= 1.01
    errors = mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise)[0], params,
                                   grads, keys=[name])
    assert errors[name] > 1e-3


@pytest.mark.parametrize("u_dim, encoder, decoder", [(1, "mlp", "mlp"), (3, "mlp", "deconv"),
                                                    (2, "conv", "mlp")])
def test_gradient_with_non_square_B_and_other_pairings_matches_differences(u_dim, encoder,
                                                                           decoder):
    """B (Z x U) not square, so the stability term covers A alone; and the conv encoder
    with the mlp decoder, which the grid above never pairs."""
    cfg = small_config(K=3, u_dim=u_dim, encoder=encoder, decoder=decoder, gersh_eps=0.5)
    errors, _ = model_errors(cfg)
    assert max(errors.values()) <= MODEL_TOL, errors


def test_conv2d_backward_can_skip_the_input_gradient():
    rng = np.random.default_rng(7)
    x, W = rng.standard_normal((2, 6, 6, 3)), rng.standard_normal((4, 2, 4, 4))
    dy = rng.standard_normal((4, 3, 3, 3))
    _, cache = mse2c.conv2d_forward(x, W, np.zeros(4), 2, 1)
    dx, dW, db = mse2c.conv2d_backward(dy, cache, need_dx=False)
    full = mse2c.conv2d_backward(dy, cache)
    assert dx is None and full[0].shape == x.shape
    np.testing.assert_array_equal(dW, full[1])
    np.testing.assert_array_equal(db, full[2])


@pytest.mark.parametrize("transition_init", mse2c.TRANSITION_INITS)
@pytest.mark.parametrize("u_dim", [1, 2, 3])
def test_nonlinear_transition_gradient_with_and_without_its_skip(transition_init, u_dim):
    """f = z + B_init a + g (identity start, B_init I not square when U != Z) and f = g."""
    cfg = small_config(K=3, transition="nonlinear", transition_init=transition_init,
                       u_dim=u_dim)
    errors, _ = model_errors(cfg)
    assert max(errors.values()) <= MODEL_TOL, errors
