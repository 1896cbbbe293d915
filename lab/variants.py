"""lab.variants: the options that only Table 1's experiments use, plugged into mse2c's
extension points (mse2c.py, section 5) when this module is imported.

    option                                     Config field and value       extension point
    BatchNorm before every hidden ReLU          norm="batch"                 NORMALISERS
    orthogonal dense weights, PyTorch's biases  weight_init="orthogonal"     INITIALISERS
    A_t = I + v r^T, the public code's          A_form="rank1"               A_FORMS
    the rollout's means decoded                 decoder_input="mean"         DECODER_INPUTS
    draws of Q^j decoded                        decoder_input="marginal"     DECODER_INPUTS
    Non-linear E2C, z' = f(z, a) + noise        transition="nonlinear"       TRANSITIONS
    a convolutional encoder                     encoder="conv"               ENCODERS

The first five are the public code's choices (docs/reference.md), the last two the two other
readings of the paper's (4) (docs/choices.md); each is explained and put in its table below.
Every name here is the option's own: mse2c's paper path carries none of them.
"""

import math
from types import SimpleNamespace

import numpy as np

import mse2c
from mse2c import (CONV_KERNEL, CONV_PADDING, CONV_STRIDE, _add_gradients, _im2col,
                   _map_side, _outer, cholesky, mlp_backward, mlp_forward, relu_backward,
                   relu_forward)

def _refusing(field, *rules):
    """An entry's .check(cfg) from rules (refused, why): the first whose refused(cfg) holds
    raises ValueError("<field>: <cfg's value> <why>"), why formatted with cfg."""
    def check(cfg):
        for refused, why in rules:
            if refused(cfg):
                raise ValueError(f"{field}: {getattr(cfg, field)!r} {why.format(cfg=cfg)}")
    return check

_DENSE_ONLY = (lambda cfg: cfg.encoder == "conv" or cfg.decoder == "deconv",
               "applies to the dense networks, the public code's, got encoder={cfg.encoder!r}, "
               "decoder={cfg.decoder!r}")


# --- BatchNorm (norm="batch"), the public code's ------------------------------------
#
# y = gamma x^ + beta, x^ = (x - m) / sqrt(v + BN_EPS) per feature, before every hidden ReLU
# of the dense networks. In a training pass m, v are the batch's, noted in training_notes()
# for `train` to move the running statistics towards after the step; in evaluation they are
# the running ones, kept in params as buffers (docs/training.md).

BN_EPS, BN_MOMENTUM = 1e-5, 0.1             # PyTorch's BatchNorm1d defaults

def batchnorm_forward(x, gamma, beta, running=None):
    """x (M, F), gamma, beta (F,); running: (mean, var) in evaluation, None in training (the
    batch's). -> y, cache; the cache's last entry, in training, is (m, v M / (M - 1))."""
    M = x.shape[0]
    m, v = (x.mean(axis=0), x.var(axis=0)) if running is None else running
    batch = (m, v * (M / max(1, M - 1))) if running is None else None   # the variance unbiased
    inv_std = 1.0 / np.sqrt(v + BN_EPS)
    x_hat = (x - m) * inv_std
    return gamma * x_hat + beta, (x_hat, inv_std, gamma, batch)

def batchnorm_backward(dy, cache):
    """dy (M, F) -> dx (M, F), dgamma (F,), dbeta (F,). In training m and v depend on every
    row, which adds the two mean terms; in evaluation the map is affine."""
    x_hat, inv_std, gamma, batch = cache
    dx_hat = dy * gamma                                              # undoes gamma x^
    if batch is None:
        dx = dx_hat * inv_std                                        # fixed m, v
    else:                                                            # undoes x^ of m, v
        dx = inv_std * (dx_hat - dx_hat.mean(axis=0) - x_hat * (dx_hat * x_hat).mean(axis=0))
    return dx, (dy * x_hat).sum(axis=0), dy.sum(axis=0)

def _bn_forward(params, layer, h):
    notes = mse2c.training_notes()
    running = (params[layer + ".bn_mean"], params[layer + ".bn_var"]) if notes is None else None
    h, cache = batchnorm_forward(h, params[layer + ".bn_gamma"], params[layer + ".bn_beta"],
                                 running)
    if notes is not None:
        notes[layer] = cache[-1]                                     # the batch's m, v
    return h, cache

def _bn_backward(dh, cache, layer, grads):
    dh, grads[layer + ".bn_gamma"], grads[layer + ".bn_beta"] = batchnorm_backward(dh, cache)
    return dh

def update_running_statistics(params, notes):
    """After a step, in place: each running m, v moves BN_MOMENTUM of the way to notes[layer]."""
    for layer, (mean, var) in notes.items():
        for name, value in ((".bn_mean", mean), (".bn_var", var)):
            params[layer + name] *= 1.0 - BN_MOMENTUM
            params[layer + name] += BN_MOMENTUM * value

mse2c.BUFFERS.update({".bn_mean", ".bn_var"})
mse2c.NORMALISERS["batch"] = SimpleNamespace(
    specs=lambda layer, width: {f"{layer}.bn_{part}": ((width,), 0.0)
                                for part in ("gamma", "beta", "mean", "var")},
    means=lambda specs: {name: 1.0 for name in specs if name.endswith((".bn_gamma", ".bn_var"))},
    forward=_bn_forward, backward=_bn_backward, after_step=update_running_statistics,
    check=_refusing("norm", _DENSE_ONLY, (
        lambda cfg: cfg.transition == "nonlinear" or cfg.decode_chunk is not None,
        "takes its statistics over one pass of each network, got transition={cfg.transition!r}"
        " (nonlinear: K passes), decode_chunk={cfg.decode_chunk!r} (expected None)")))


# --- orthogonal weights (weight_init="orthogonal"), the public code's -----------------

def orthogonal(a):
    """The orthogonal factor Q of a Gaussian a (I, O) (columns orthonormal, or rows if I < O),
    signs fixed by R's diagonal so Q is uniform (Haar), as torch.nn.init.orthogonal_ (gain 1)."""
    wide = a.shape[0] < a.shape[1]
    q, r = np.linalg.qr(a.T if wide else a)
    q = q * np.sign(np.diagonal(r))
    return q.T if wide else q

def _orthogonal_draw(name, shape, std, rng, params):
    """Each dense W orthogonal, each of its biases uniform in +-1/sqrt(fan_in), PyTorch's
    nn.Linear default; everything else as the paper's initialiser."""
    if name.endswith(".W"):
        return orthogonal(rng.standard_normal(shape))
    if name.endswith(".b"):
        return rng.uniform(-1.0, 1.0, shape) / math.sqrt(params[name[:-1] + "W"].shape[0])
    return rng.standard_normal(shape) * std

_orthogonal_draw.check = _refusing("weight_init", _DENSE_ONLY, (
    lambda cfg: cfg.transition_init == "identity", "starts the transition where the public "
    "code does, with no small heads: it takes transition_init='small', got 'identity'"))
mse2c.INITIALISERS["orthogonal"] = _orthogonal_draw


# --- A_t = I + v r^T (A_form="rank1"), the public code's -------------------------------
#
# Two heads v, r (Z each) instead of A's Z x Z: A_t starts near I whatever the heads' start.

mse2c.A_FORMS["rank1"] = SimpleNamespace(
    heads=lambda Z: {"v": Z, "r": Z}, start=lambda Z: {},
    matrix=lambda heads, N, Z: np.eye(Z, dtype=heads["v"].dtype)
    + heads["v"][:, :, None] * heads["r"][:, None, :],              # A = I + v r^T
    backward=lambda dA, heads: {"v": np.einsum("nij,nj->ni", dA, heads["r"]),  # undoes v r^T
                                "r": np.einsum("nij,ni->nj", dA, heads["v"])},
    check=_refusing("A_form", (lambda cfg: cfg.transition != "locally_linear",
                               "applies to transition='locally_linear' only, got "
                               "transition={cfg.transition!r}")))


# --- the decoder inputs (decoder_input="mean", "marginal") ---------------------------
#
# The paper's bound decodes the samples z^_{t+j} of (4), whose law given z_t is Q^j only for
# the global transition. Two other readings (docs/choices.md): "mean" decodes Q^j's mean mu^j
# (2) (nonlinear: f(z^_{t+j-1}, a_{t+j-1})), as the public code does; "marginal" a draw
# mu^j + L_j w_j of Q^j itself, L_j L_j^T = Sigma^j (3), a linear transition's, its gradient
# reaching Sigma^j through L_j (`cholesky_backward`).

def cholesky_backward(L, dL):
    """dS (..., Z, Z) from dL through S = L L^T (Murray 2016, "Differentiation of the Cholesky
    decomposition"): P = tril(L^T dL), its diagonal halved; dS = L^-T P L^-1, symmetrised (S
    is symmetric). dL's upper triangle, where L holds zeros, is ignored."""
    P = np.tril(np.swapaxes(L, -1, -2) @ np.tril(dL))
    P = P - 0.5 * P * np.eye(L.shape[-1], dtype=L.dtype)
    L_inv = np.linalg.inv(L)
    dS = np.swapaxes(L_inv, -1, -2) @ P @ L_inv
    return 0.5 * (dS + np.swapaxes(dS, -1, -2))

MEAN = SimpleNamespace(
    forward=lambda out, noise: out["mu_hat"],
    backward=lambda dz_pred, dmu_hat, dSigma_hat, out, noise: (
        dmu_hat + dz_pred, dSigma_hat, np.zeros_like(dz_pred)))

def _marginal_forward(out, noise):
    out["L_hat"] = cholesky(out["Sigma_hat"], "prediction")
    out["z_hat"] = out["mu_hat"] + np.einsum("nkpq,nkq->nkp", out["L_hat"], noise["w"])
    return out["z_hat"]

def _marginal_backward(dz_pred, dmu_hat, dSigma_hat, out, noise):
    """As MEAN's, with the draw's path to Sigma^j through its Cholesky factor L_hat."""
    dSigma_hat = dSigma_hat + cholesky_backward(out["L_hat"], _outer(dz_pred, noise["w"]))
    return MEAN.backward(dz_pred, dmu_hat, dSigma_hat, out, noise)

mse2c.DECODER_INPUTS.update(mean=MEAN, marginal=SimpleNamespace(
    forward=_marginal_forward, backward=_marginal_backward,
    check=_refusing("decoder_input", (lambda cfg: cfg.transition == "nonlinear", "needs a linear "
                                      "transition's Sigma^j (3), got transition='nonlinear'"))))


# --- Non-linear E2C (transition="nonlinear") ------------------------------------------
#
# Table 1's first row: z^_{t+j} = f(z^_{t+j-1}, a_{t+j-1}) + sigma_w w_j, f an MLP on [z, a],
# Q^j = N(f(...), Sigma_W) the exact law of each sample given the one before it (docs/choices.md).
# transition_init="identity": f = z + B_init I a + g([z, a]), g with a small last layer (the
# skip moves where f starts, not what f can be); "small": f = g, E2C's.

def _skip_B(cfg, dtype):
    """B_init I (Z, U), the fixed skip from a: zero-padded or cut when U != Z."""
    return cfg.B_init * np.eye(cfg.z_dim, cfg.u_dim, dtype=dtype)

def nonlinear_specs(cfg):
    """The parameters of g: dense layers "trans.<i>", (Z + U) -> hidden -> Z."""
    sizes = (cfg.z_dim + cfg.u_dim,) + cfg.transition_hidden + (cfg.z_dim,)
    specs, last = {}, len(sizes) - 2
    for i, (n_in, n_out) in enumerate(zip(sizes, sizes[1:])):
        std = math.sqrt((1.0 if i == last else 2.0) / n_in)
        if i == last and cfg.transition_init == "identity":
            std = 0.1 / math.sqrt(n_in)              # g small: f starts near z + B_init a
        specs[f"trans.{i}.W"] = ((n_in, n_out), std)
        specs[f"trans.{i}.b"] = ((n_out,), 0.0)
    return specs

def nonlinear_step_forward(params, cfg, z, a):
    """f(z, a): z (N, Z), a (N, U) -> (f (N, Z), cache)."""
    g, cache = mlp_forward(params, cfg, "trans", np.concatenate([z, a], axis=1),
                           len(cfg.transition_hidden) + 1)
    if cfg.transition_init == "small":
        return g, cache
    return z + a @ _skip_B(cfg, z.dtype).T + g, cache

def nonlinear_step_backward(df, cache, cfg, grads):
    """df (N, Z) -> (dz (N, Z), da (N, U)); writes g's gradients into grads."""
    dinput = mlp_backward(df, cache, "trans", grads)
    dz, da = dinput[:, :cfg.z_dim], dinput[:, cfg.z_dim:]     # undoes the concatenation
    if cfg.transition_init == "small":
        return dz, da
    return dz + df, da + df @ _skip_B(cfg, df.dtype)             # undoes z + a B^T

def nonlinear_rollout_forward(params, cfg, z, u, w):
    """z (N, Z) the sample z_t, u (N, K, U), w (N, K, Z) -> mu_hat (N, K, Z), Sigma_hat
    (N, K, Z, Z), z_hat (N, K, Z), cache, as mse2c.linear_rollout_forward."""
    N, K, Z = u.shape[0], u.shape[1], cfg.z_dim
    Sigma = np.broadcast_to(cfg.sigma_w ** 2 * np.eye(Z, dtype=z.dtype), (N, K, Z, Z))
    means, samples, caches = [], [z], []
    for j in range(K):
        mean, cache = nonlinear_step_forward(params, cfg, samples[-1], u[:, j])
        means.append(mean)
        samples.append(mean + cfg.sigma_w * w[:, j])
        caches.append(cache)
    return np.stack(means, axis=1), Sigma, np.stack(samples[1:], axis=1), caches

def nonlinear_rollout_backward(dmu_hat, dSigma_hat, dz_hat, caches, cfg, grads):
    """dmu_hat, dz_hat (N, K, Z) -> dz (N, Z) at z_t; f's gradients, summed over K, into
    grads. Sigma_hat is the constant Sigma_W: dSigma_hat has nowhere to go."""
    dsample = np.zeros_like(dz_hat[:, -1])
    for j in reversed(range(len(caches))):
        dsample = dsample + dz_hat[:, j]
        step = {}
        # z^_{t+j} = f(...) + sigma_w w_j: its gradient flows into the mean f(...) too.
        dsample, _ = nonlinear_step_backward(dmu_hat[:, j] + dsample, caches[j], cfg, step)
        _add_gradients(grads, step)                   # f is shared by the K steps
    return dsample

def nonlinear_jacobians(params, cfg, z, a):
    """f(z, a) and its Jacobians, one backward pass of f per output: z (P, Z), a (P, U) ->
    f (P, Z), F_z (P, Z, Z), F_a (P, Z, U)."""
    out, cache = nonlinear_step_forward(params, cfg, z, a)
    rows = [nonlinear_step_backward(np.tile(unit, (len(out), 1)), cache, cfg, {})
            for unit in np.eye(cfg.z_dim, dtype=out.dtype)]           # d f_i / d z, d a
    return out, np.stack([dz for dz, _ in rows], axis=1), np.stack([da for _, da in rows], axis=1)

mse2c.TRANSITIONS["nonlinear"] = SimpleNamespace(
    specs=nonlinear_specs, rollout_forward=nonlinear_rollout_forward,
    rollout_backward=nonlinear_rollout_backward, jacobians=nonlinear_jacobians,
    step=lambda params, cfg, z, u: nonlinear_step_forward(params, cfg, z, u)[0])


# --- the convolutional encoder (encoder="conv") ---------------------------------------
#
# Stride-2 convolutions (kernel 4, padding 1) with ReLUs, conv_channels wide, then the dense
# stack on the flattened map. The convolution is the deconv decoder's adjoint: in x, its
# forward is mse2c.conv_transpose2d_backward's product, its backward conv_transpose2d_forward's.

def conv2d_forward(x, W, b, stride=1, padding=0):
    """Cross-correlation, as deep-learning libraries define convolution: x (C_in, H, W, M),
    W (C_out, C_in, k, k), b (C_out,) -> y (C_out, (H+2p-k) // s + 1, (W+2p-k) // s + 1, M)."""
    C_in, H, Wd, M = x.shape
    C_out, _, k, _ = W.shape
    H_out, W_out = (H + 2 * padding - k) // stride + 1, (Wd + 2 * padding - k) // stride + 1
    cols = _im2col(x, k, stride, padding, H_out, W_out).reshape(C_in * k * k, -1)
    y = (W.reshape(C_out, -1) @ cols).reshape(C_out, H_out, W_out, M)
    y += b[:, None, None, None]
    return y, (cols, W, x.shape, stride, padding)

def conv2d_backward(dy, cache, need_dx=True):
    """dy (C_out, H_out, W_out, M) -> dx (C_in, H, W, M) or None, dW (C_out, C_in, k, k),
    db (C_out,)."""
    cols, W, x_shape, stride, padding = cache
    C_out, C_in, k, _ = W.shape
    dy_flat = dy.reshape(C_out, -1)
    dW = (cols @ dy_flat.T).T.reshape(W.shape)                       # undoes W @ cols
    dx = None
    if need_dx:
        dcols = W.transpose(2, 3, 1, 0).reshape(-1, C_out) @ dy_flat   # rows (k, k, C_in)
        dx = mse2c._col2im(dcols.reshape((k, k, C_in) + dy.shape[1:]), stride, padding,
                           x_shape[1], x_shape[2], 0)                 # undoes _im2col
    return dx, dW, dy.sum(axis=(1, 2, 3))

def conv_specs(cfg):
    """The convolutions "enc.conv<i>", 1 -> conv_channels, He's std."""
    k, specs = CONV_KERNEL, {}
    for i, (c_in, c_out) in enumerate(zip((1,) + cfg.conv_channels, cfg.conv_channels)):
        specs[f"enc.conv{i}.W"] = ((c_out, c_in, k, k), math.sqrt(2.0 / (c_in * k * k)))
        specs[f"enc.conv{i}.b"] = ((c_out,), 0.0)
    return specs

def conv_encoder_forward(params, cfg, x):
    """x (M, D) -> the flattened map (M, C H W), caches."""
    M, side, caches = x.shape[0], math.isqrt(cfg.x_dim), []
    h = x.T.reshape(1, side, side, M)                             # batch last
    for i in range(len(cfg.conv_channels)):
        h, conv = conv2d_forward(h, params[f"enc.conv{i}.W"], params[f"enc.conv{i}.b"],
                                 CONV_STRIDE, CONV_PADDING)
        h, relu = relu_forward(h)
        caches.append((conv, relu))
    return h.reshape(-1, M).T, caches

def conv_encoder_backward(dh, caches, grads):
    """dh (M, C H W) -> None (x is data); writes the convolutions' gradients into grads."""
    dh = dh.T.reshape(caches[-1][1].shape)                         # undoes the flattening
    for i in reversed(range(len(caches))):
        conv, relu = caches[i]
        dh, grads[f"enc.conv{i}.W"], grads[f"enc.conv{i}.b"] = conv2d_backward(
            relu_backward(dh, relu), conv, need_dx=i > 0)

def _conv_check(cfg):
    if not cfg.conv_channels:
        raise ValueError("encoder: 'conv' needs at least one width in conv_channels, got ()")
    _map_side(cfg.x_dim, len(cfg.conv_channels), "encoder='conv'")

mse2c.ENCODERS["conv"] = SimpleNamespace(
    width=lambda cfg: cfg.conv_channels[-1] * _map_side(cfg.x_dim, len(cfg.conv_channels)) ** 2,
    specs=conv_specs, forward=conv_encoder_forward, backward=conv_encoder_backward,
    check=_conv_check)


# --- the public code's recipe whole, as train's options (docs/reference.md) ----------
#
# Its networks (BatchNorm, orthogonal weights, A = I + v r^T from no identity start), float64,
# its optimiser (--reference), lambda_1 = 0.25 on the summed terms, the means decoded.

PUBLIC_RECIPE = dict(norm="batch", weight_init="orthogonal", A_form="rank1",
                     transition_init="small", dtype="float64", reference=True,
                     lambda_consistency=0.25, decoder_input="mean")

def reference_settings():
    """The public ms-E2C code's optimiser: Adam, lr 1e-4, weight decay 1e-3, batch 128."""
    return mse2c.TrainSettings(batch=128, lr=1e-4, schedule="constant", weight_decay=1e-3,
                               freeze_transition=0)
