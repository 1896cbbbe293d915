"""Hand-written gradients against centred differences, float64.

Two kinds of check, each with its tolerance:

* entry by entry (`mse2c.check_gradients`): the largest error of a tensor's entries,
  relative to its largest gradient, <= 1e-7 for the layers and <= 1e-6 for one small
  model of each transition;
* directional: for a unit direction v, the centred difference (L(p + h v) - L(p - h v)) / 2h
  against <g, v>, g the analytic gradient. The scale is |g_S|, g restricted to the
  direction's support (all parameters, or one tensor): the largest slope any unit
  direction there can have, as check_gradients measures an entry against its tensor's
  largest gradient.
  The whole model, h = 1e-5: |error| <= 1e-6 |g_S| + 1e-15 |L| / h, the second term the
  round-off of two loss values that are good to about 5 float64 eps (it matters only where
  L is large: one configuration below has L = 8e4). The worst error seen on the seeds
  used here is under 5 % of that tolerance.
  The layers, h = 1: |error| <= 1e-12 |g_S|. Their scalar sum(forward * dout) is quadratic
  in the inputs jointly, so a centred difference of any step is exact but for round-off
  (the worst seen over 600 random geometries is 5e-15).

The model sweep (transition x K x decoder x stability, each term alone, A_form, U, encoder,
transition_init) is directional: three directions over all parameters at once and one on
each tensor alone, two loss calls each. `mse2c.loss` returns every term, so one pair of
calls gives the slope of the total and of each term; the checks of one term alone reuse
them (`numeric_slopes` is cached per configuration)."""

import functools
import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import mse2c
from helpers import generic_problem, small_config
import lab.fast
from lab import variants

PRIMITIVE_TOL = 1e-7            # entry by entry, the layers
MODEL_TOL = 1e-6                # entry by entry, the whole model
PRIMITIVE_DIRECTIONAL_TOL = 1e-12  # directional, the layers, at step 1
DIRECTIONAL_TOL = 1e-6          # directional, the whole model, at step H
H = 1e-5
ROUNDOFF = 1e-15                # relative round-off of a loss value, about 5 float64 eps
N_JOINT = 3                     # directions over all parameters at once, per configuration


def check_primitive(forward, backward, inputs, rng):
    """Gradient-check a layer through the scalar sum(forward(**inputs) * dout)."""
    out, _ = forward(**inputs)
    dout = rng.standard_normal(out.shape)

    def f(p):
        return float(np.sum(forward(**p)[0] * dout))

    analytic = dict(zip(inputs, backward(dout, forward(**inputs)[1])))
    return mse2c.check_gradients(f, inputs, analytic)


def unit_directions(arrays, rng, n_joint):
    """(label, {name: array}) pairs, each of norm 1: `n_joint` Gaussian directions over
    every array at once, then one on each array alone (labelled by its name)."""
    directions = []
    for i in range(n_joint):
        v = {name: rng.standard_normal(np.shape(a)) for name, a in arrays.items()}
        norm = math.sqrt(sum(float(np.vdot(d, d)) for d in v.values()))
        directions.append((f"joint{i}", {name: d / norm for name, d in v.items()}))
    for name, a in arrays.items():
        d = rng.standard_normal(np.shape(a))
        directions.append((name, {name: d / np.linalg.norm(d)}))
    return directions


def moved(arrays, v, step):
    """arrays + step v, v on some of the keys."""
    return {name: a + step * v[name] if name in v else a for name, a in arrays.items()}


def relative_error(numeric, grads, v, floor=0.0):
    """|numeric - <grads, v>| / (|grads on v's support| + floor): 0 if all vanish, inf
    if only the error does not."""
    analytic = sum(float(np.vdot(grads[name], d)) for name, d in v.items())
    scale = math.sqrt(sum(float(np.vdot(grads[name], grads[name])) for name in v)) + floor
    error = abs(numeric - analytic)
    if scale == 0:
        return 0.0 if error == 0 else math.inf
    return error / scale


def primitive_directional_errors(forward, backward, inputs, rng, n=3):
    """The layer's scalar f = sum(forward(**inputs) * dout) along n directions over all
    inputs at once and n on each input alone: -> {label: relative error}. f is quadratic
    in the inputs jointly, so the centred difference at step 1 is exact but for round-off."""
    out, cache = forward(**inputs)
    dout = rng.standard_normal(out.shape)
    analytic = dict(zip(inputs, backward(dout, cache)))

    def f(p):
        return float(np.sum(forward(**p)[0] * dout))

    errors = {}
    for repeat in range(n):
        for label, v in unit_directions(inputs, rng, n_joint=1):
            numeric = (f(moved(inputs, v, 1.0)) - f(moved(inputs, v, -1.0))) / 2.0
            errors[f"{label}.{repeat}"] = relative_error(numeric, analytic, v)
    return errors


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
    "conv2d": (variants.conv2d_forward, variants.conv2d_backward, lambda i, o, k: (o, i, k, k)),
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
        forward_side, backward_side = float(np.vdot(y, dy)), float(np.vdot(x, dx))
        assert abs(forward_side - backward_side) <= 1e-12 * (1 + abs(backward_side)), \
            (H, W, k, stride, padding)
        checked += 1
    assert checked > 1000


def test_col2im_equals_an_independent_loop_on_every_small_geometry():
    """mse2c's plain `_col2im` (strided adds, one per kernel offset) equals a loop over every
    window and offset that adds each entry onto its pixel of the unpadded map (those on the
    padding dropped), to round-off; lab.fast's phase form, which the command line runs, equals
    the plain form bit for bit."""
    rng = np.random.default_rng(9)
    checked = 0
    for H, W, k, s, p in SMALL_GEOMETRIES:
        h, w = (H + 2 * p - k) // s + 1, (W + 2 * p - k) // s + 1
        if min(h, w) < 1:
            continue
        cols, start = rng.standard_normal((k, k, 2, h, w, 3)), rng.standard_normal(2)
        plain = np.broadcast_to(start[:, None, None, None], (2, H, W, 3)).copy()
        for i, j, r, c in itertools.product(range(k), range(k), range(h), range(w)):
            if 0 <= r * s + i - p < H and 0 <= c * s + j - p < W:
                plain[:, r * s + i - p, c * s + j - p] += cols[i, j, :, r, c]
        reference = lab.fast.plain_col2im(cols.copy(), s, p, H, W, start)
        np.testing.assert_allclose(reference, plain, rtol=0, atol=1e-12,
                                   err_msg=str((H, W, k, s, p)))
        assert np.array_equal(lab.fast.col2im(cols.copy(), s, p, H, W, start), reference), \
            (H, W, k, s, p)
        checked += 1
    assert checked > 1000


@settings(max_examples=60, deadline=None)
@given(layer=st.sampled_from(sorted(CONVOLUTIONS)), H=st.integers(1, 6), W=st.integers(1, 6),
       k=st.integers(1, 7), stride=st.integers(1, 3), padding=st.integers(0, 4),
       seed=st.integers(0, 2 ** 32 - 1))
def test_convolution_gradients_hold_for_random_small_geometries(layer, H, W, k, stride,
                                                                padding, seed):
    """Tiny maps, big padding, strides wider than the kernel: kernel offsets that cover
    no pixel, or only padding, are where slice arithmetic goes wrong. Directional: three
    directions on x, W and b each, and three on all of them at once (CONV_CASES above are
    checked entry by entry)."""
    forward, backward, kernel_shape = CONVOLUTIONS[layer]
    assume(min(output_sides(layer, H, W, k, stride, padding)) >= 1)
    rng = np.random.default_rng(seed)
    inputs = {"x": rng.standard_normal((2, H, W, 2)),
              "W": rng.standard_normal(kernel_shape(2, 3, k)), "b": rng.standard_normal(3)}
    errors = primitive_directional_errors(lambda x, W, b: forward(x, W, b, stride, padding),
                                          backward, inputs, rng)
    assert max(errors.values()) <= PRIMITIVE_DIRECTIONAL_TOL, errors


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
    y, _ = variants.conv2d_forward(x.transpose(1, 2, 3, 0), Wt, b, stride, padding)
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
    y, _ = variants.conv2d_forward(x, kernel, np.zeros(C_out), stride, padding)
    probe = rng.standard_normal(y.shape)
    # conv2d reads W as (C_out, C_in, k, k); its adjoint reads the same array as
    # (C_in of the adjoint, C_out of the adjoint): no transpose.
    back, _ = mse2c.conv_transpose2d_forward(probe, kernel,
                                             np.zeros(C_in), stride, padding)
    assert back.shape == x.shape
    assert np.isclose(np.sum(y * probe), np.sum(x * back), rtol=1e-12)


# --- the whole model ---------------------------------------------------------------

TERMS = ("total",) + mse2c.LOSS_TERMS


@settings(max_examples=30, deadline=None)
@given(M=st.integers(3, 9), F=st.integers(1, 5), scale=st.floats(0.1, 10.0),
       seed=st.integers(0, 2 ** 32 - 1))
def test_batchnorm_gradients_match_differences_in_training_and_evaluation(M, F, scale, seed):
    """Training: the batch's mean and variance depend on every row, which the backward pass
    must carry; evaluation: fixed running statistics, an affine map. Both at step 1e-5, on
    batches of 3 to 9 rows of any spread (2 rows normalise to +-1 whatever x: a slope of
    round-off alone)."""
    rng = np.random.default_rng(seed)
    x = scale * rng.standard_normal((M, F))
    gamma, beta = rng.uniform(0.5, 2, F), rng.standard_normal(F)
    running = (rng.standard_normal(F), rng.uniform(0.5, 2, F))
    for stats in (None, running):
        errors = check_primitive(
            lambda x, gamma, beta: variants.batchnorm_forward(x, gamma, beta, stats),
            lambda d, c: variants.batchnorm_backward(d, c), {"x": x, "gamma": gamma, "beta": beta},
            rng)
        assert max(errors.values()) <= PRIMITIVE_TOL, (stats is None, errors)


def test_batchnorm_normalises_by_the_batch_when_training_and_by_the_running_statistics_else():
    rng = np.random.default_rng(4)
    x = 3.0 + 2.0 * rng.standard_normal((50, 3))
    y, cache = variants.batchnorm_forward(x, np.ones(3), np.zeros(3))
    np.testing.assert_allclose(y.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(y.var(axis=0), x.var(axis=0) / (x.var(axis=0) + variants.BN_EPS))
    mean, var = cache[3]                        # the running statistics' update: unbiased
    np.testing.assert_allclose(var, x.var(axis=0, ddof=1))
    np.testing.assert_allclose(mean, x.mean(axis=0))
    y, cache = variants.batchnorm_forward(x, 2 * np.ones(3), np.ones(3), (mean, var))
    np.testing.assert_allclose(y, 2 * (x - mean) / np.sqrt(var + variants.BN_EPS) + 1)
    assert cache[3] is None
    one = variants.batchnorm_forward(x[:1], 2 * np.ones(3), np.ones(3), (mean, var))[0]
    np.testing.assert_array_equal(one, y[:1])   # a row's output is its own, whatever the batch


def alone(term):
    return {name: float(name == term) for name in mse2c.LOSS_TERMS}


def conv_pairing(decoder):
    """The deconv runs pair with the conv encoder, so every layer type is in some run."""
    return "conv" if decoder == "deconv" else "mlp"


@functools.cache
def numeric_slopes(cfg, seed=0):
    """Centred differences of every term along N_JOINT + (number of tensors) unit
    directions, at generic_problem(cfg, seed): -> directions, {term: one slope per
    direction}, "total" at the default weights. Cached: the checks of each term alone
    share one configuration's loss calls."""
    params, x, u, noise = generic_problem(cfg, seed=seed)
    directions = unit_directions(params, np.random.default_rng(seed + 1), N_JOINT)
    slopes, sizes = {term: [] for term in TERMS}, {term: [] for term in TERMS}
    for _, v in directions:
        up, down = (mse2c.loss(moved(params, v, step), cfg, x, u, noise)[1] for step in (H, -H))
        for term in TERMS:
            slopes[term].append((up[term] - down[term]) / (2 * H))
            sizes[term].append(max(abs(up[term]), abs(down[term])))
    return directions, slopes, sizes


def analytic_gradient(cfg, term="total", seed=0):
    """loss_and_grads' gradient of the total (default weights) or of one term alone; 0 for
    the BatchNorms' running statistics, which a training pass does not read."""
    params, x, u, noise = generic_problem(cfg, seed=seed)
    grads = mse2c.loss_and_grads(params, cfg, x, u, noise,
                                 None if term == "total" else alone(term))[1]
    return {**{k: np.zeros_like(p) for k, p in params.items() if mse2c.is_buffer(k)}, **grads}


def directional_errors(cfg, term="total", seed=0, grads=None):
    """{direction: |numeric - analytic| / |g_S|} for `term`, see the module docstring."""
    grads = analytic_gradient(cfg, term, seed) if grads is None else grads
    directions, slopes, sizes = numeric_slopes(cfg, seed)
    return {label: relative_error(numeric, grads, v, ROUNDOFF * size / H / DIRECTIONAL_TOL)
            for (label, v), numeric, size in zip(directions, slopes[term], sizes[term])}


def assert_directional(cfg, term="total", seed=0):
    """Every direction of `cfg` within DIRECTIONAL_TOL, for `term`; -> the gradient."""
    grads = analytic_gradient(cfg, term, seed)
    errors = directional_errors(cfg, term, seed, grads)
    worst = sorted(errors.items(), key=lambda item: -item[1])[:3]
    assert worst[0][1] <= DIRECTIONAL_TOL, (term, worst)
    return grads


GRID = list(itertools.product(mse2c.TRANSITIONS, (1, 2, 4), mse2c.DECODERS))


@pytest.mark.parametrize("stability", mse2c.STABILITIES)
@pytest.mark.parametrize("transition, K, decoder", GRID)
def test_total_loss_gradient_matches_directional_differences(transition, K, decoder,
                                                             stability):
    cfg = small_config(K=K, transition=transition, decoder=decoder, stability=stability,
                       encoder=conv_pairing(decoder))
    assert_directional(cfg)


@pytest.mark.parametrize("term", ["reconstruction", "prediction", "kl_prior", "consistency"])
@pytest.mark.parametrize("transition, K, decoder", GRID)
def test_each_term_alone_matches_directional_differences(transition, K, decoder, term):
    cfg = small_config(K=K, transition=transition, decoder=decoder,
                       encoder=conv_pairing(decoder))
    assert_directional(cfg, term)


@pytest.mark.parametrize("stability", ["gershgorin", "discrete"])
@pytest.mark.parametrize("transition, A_form",
                         [("locally_linear", "full"), ("locally_linear", "rank1"),
                          ("global", "full")])
@pytest.mark.parametrize("K", [1, 4])
def test_stability_term_alone_matches_directional_differences(transition, A_form, K,
                                                              stability):
    cfg = small_config(K=K, transition=transition, A_form=A_form, stability=stability,
                       gersh_eps=0.5)
    grads = assert_directional(cfg, "stability")
    trans = [k for k in grads if k.startswith("trans")]
    assert any(np.any(grads[k] != 0) for k in trans), "the check must exercise active rows"


@pytest.mark.parametrize("K", [1, 3])
def test_rank_one_transition_gradient_matches_directional_differences(K):
    assert_directional(small_config(K=K, A_form="rank1"))


@pytest.mark.parametrize("u_dim, encoder, decoder", [(1, "mlp", "mlp"), (3, "mlp", "deconv"),
                                                    (2, "conv", "mlp")])
def test_gradient_with_non_square_B_and_other_pairings_matches_directional_differences(
        u_dim, encoder, decoder):
    """B (Z x U) not square, so the stability term covers A alone; and the conv encoder
    with the mlp decoder, which the grid above never pairs."""
    assert_directional(small_config(K=3, u_dim=u_dim, encoder=encoder, decoder=decoder,
                                    gersh_eps=0.5))


@pytest.mark.parametrize("transition_init", mse2c.TRANSITION_INITS)
@pytest.mark.parametrize("u_dim", [1, 2, 3])
def test_nonlinear_transition_gradient_with_and_without_its_skip(transition_init, u_dim):
    """f = z + B_init a + g (identity start, B_init I not square when U != Z) and f = g."""
    assert_directional(small_config(K=3, transition="nonlinear",
                                    transition_init=transition_init, u_dim=u_dim))


@pytest.mark.parametrize("term", ["total", "prediction"])
@pytest.mark.parametrize("transition, K", list(itertools.product(mse2c.TRANSITIONS, (1, 3))))
def test_decoding_the_means_gradient_matches_directional_differences(transition, K, term):
    """decoder_input="mean": the K predictions decode Q^j's means, so their gradient flows
    into the mean rollout (2) (nonlinear: f at the previous sample), not into (4)."""
    assert_directional(small_config(K=K, transition=transition, decoder_input="mean",
                                    gersh_eps=0.5), term)


@pytest.mark.parametrize("term", ["total", "prediction"])
@pytest.mark.parametrize("transition, K", list(itertools.product(("locally_linear", "global"),
                                                                 (1, 3))))
def test_decoding_draws_of_q_gradient_matches_directional_differences(transition, K, term):
    """decoder_input="marginal": z^_{t+j} = mu^j + L_j w_j, L_j the Cholesky factor of
    Sigma^j, so the prediction term's gradient flows into the mean (2) and through
    `cholesky_backward` into the covariance rollout (3)."""
    assert_directional(small_config(K=K, transition=transition, decoder_input="marginal",
                                    gersh_eps=0.5), term)


# Entry by entry, one small model of each transition: the directional checks above see
# a wrong gradient through a few projections; these see every entry. K = 2, so the rollout's
# backward runs over more than one step, and every term is on (gersh_eps = 0.5 makes the
# stability rows active).
ENTRYWISE_MODELS = {
    "locally_linear": dict(),
    "global": dict(encoder="conv", decoder="deconv"),
    "nonlinear": dict(u_dim=3),
}


def tiny_config(**overrides):
    """2 x 2 images; one stride-2 layer in the conv encoder and the deconv decoder."""
    return small_config(**{"K": 2, "x_dim": 4, "encoder_hidden": (3,), "decoder_hidden": (3,),
                           "transition_hidden": (3,), "conv_channels": (2,),
                           "deconv_channels": (2,), "stability": "gershgorin",
                           "gersh_eps": 0.5, **overrides})


@pytest.mark.parametrize("transition, decoder_input", [
    (t, d) for t, d in itertools.product(mse2c.TRANSITIONS, mse2c.DECODER_INPUTS)
    if (t, d) != ("nonlinear", "marginal")])         # a Q^j to draw from needs Sigma^j (3)
def test_every_gradient_entry_matches_differences(transition, decoder_input):
    cfg = tiny_config(transition=transition, decoder_input=decoder_input,
                      **ENTRYWISE_MODELS[transition])
    params, x, u, noise = generic_problem(cfg)
    _, grads, terms = mse2c.loss_and_grads(params, cfg, x, u, noise)
    errors = mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise)[0], params,
                                   grads)
    assert max(errors.values()) <= MODEL_TOL, errors
    on = [name for name in mse2c.LOSS_TERMS if terms[name] > 0]
    assert on == list(mse2c.LOSS_TERMS[:-1 if transition == "nonlinear" else None]), terms


# The public code's networks: a BatchNorm before every hidden ReLU, orthogonal weights.
PUBLIC_NETWORKS = [dict(norm="batch"), dict(norm="batch", weight_init="orthogonal",
                                            A_form="rank1", transition_init="small"),
                   dict(norm="batch", transition="global", decoder_input="mean"),
                   dict(norm="batch", decoder_input="marginal", stability="discrete"),
                   dict(weight_init="orthogonal", transition="nonlinear", transition_init="small")]


@pytest.mark.parametrize("options", PUBLIC_NETWORKS,
                         ids=["-".join(map(str, o.values())) for o in PUBLIC_NETWORKS])
def test_the_public_codes_networks_gradients_match_differences(options):
    """Directionally (every term on, K = 3, the running statistics held still by a training
    pass: their slope 0), then entry by entry. A bias just before a BatchNorm has a true
    gradient of 0 (the batch's mean takes it out), where a relative error of two round-offs
    means nothing: `check_gradients` counts both sides within round-off as agreeing, the
    analytic one must be below 1e-10, and the loss must not move when the bias does; the
    joint directions cover it with the rest."""
    cfg = small_config(K=3, gersh_eps=0.5, **options)
    params = generic_problem(cfg)[0]
    errors = {label: e for label, e in directional_errors(cfg).items()
              if not (label.endswith(".b") and label[:-1] + "bn_gamma" in params)}
    assert max(errors.values()) <= DIRECTIONAL_TOL, errors
    cfg = tiny_config(**options)
    params, x, u, noise = generic_problem(cfg, N=4)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)
    assert set(grads) == {k for k in params if not mse2c.is_buffer(k)}
    assert ("enc.0.bn_mean" in params) == (options.get("norm") == "batch")
    before_norm = [k for k in grads if k.endswith(".b") and k[:-1] + "bn_gamma" in params]
    errors = mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise)[0], params, grads)
    assert max(errors.values()) <= MODEL_TOL and set(errors) == set(grads), errors
    for k in before_norm:
        assert np.max(np.abs(grads[k])) <= 1e-10
        old = params[k].copy()
        params[k] += 0.1
        assert mse2c.loss(params, cfg, x, u, noise)[0] == pytest.approx(
            mse2c.loss({**params, k: old}, cfg, x, u, noise)[0], rel=1e-12)
        params[k] = old


def wrong_gradient(cfg, name="trans.A.W"):
    """The total's gradient with the largest entry of `name` off by 1 %."""
    grads = analytic_gradient(cfg)
    flat = grads[name].reshape(-1)
    flat[np.argmax(np.abs(flat))] *= 1.01
    return grads


def test_gradient_check_detects_a_wrong_gradient():
    """The checker itself: a gradient off by 1 % in one entry must fail the tolerance."""
    cfg = small_config(K=2)
    params, x, u, noise = generic_problem(cfg)
    name = "trans.A.W"
    errors = mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise)[0], params,
                                   wrong_gradient(cfg, name), keys=[name])
    assert errors[name] > 1e-3


def test_gradient_check_calls_round_off_agreement_and_more_an_error():
    """A tensor whose true gradient is 0: centred differences give round-off, of order
    eps |f| / h, which agrees with an analytic 0 (error 0); an analytic gradient above the
    round-off is an error of 1."""
    params = {"a": np.zeros(3), "b": np.ones(2)}
    f = lambda p: 1e3 + float(np.sum(p["b"] ** 2)) + 0.0 * float(np.sum(p["a"]))  # noqa: E731
    right = {"a": np.zeros(3), "b": 2 * np.ones(2)}
    assert mse2c.check_gradients(f, params, right) == {"a": 0.0, "b": pytest.approx(0, abs=1e-9)}
    assert mse2c.check_gradients(f, params, {**right, "a": np.full(3, 1e-5)})["a"] == 1.0


def test_directional_check_detects_a_wrong_gradient():
    """The same 1 % error in one entry of one tensor fails the directional check by orders
    of magnitude, on that tensor's direction and on every joint one."""
    cfg = small_config(K=2)
    errors = directional_errors(cfg, grads=wrong_gradient(cfg, "trans.A.W"))
    assert errors["trans.A.W"] > 100 * DIRECTIONAL_TOL, errors
    assert all(errors[f"joint{i}"] > 10 * DIRECTIONAL_TOL for i in range(N_JOINT)), errors
    assert max(directional_errors(cfg).values()) <= DIRECTIONAL_TOL


def test_conv2d_backward_can_skip_the_input_gradient():
    rng = np.random.default_rng(7)
    x, W = rng.standard_normal((2, 6, 6, 3)), rng.standard_normal((4, 2, 4, 4))
    dy = rng.standard_normal((4, 3, 3, 3))
    _, cache = variants.conv2d_forward(x, W, np.zeros(4), 2, 1)
    dx, dW, db = variants.conv2d_backward(dy, cache, need_dx=False)
    full = variants.conv2d_backward(dy, cache)
    assert dx is None and full[0].shape == x.shape
    np.testing.assert_array_equal(dW, full[1])
    np.testing.assert_array_equal(db, full[2])
