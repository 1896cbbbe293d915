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

The first five are the public code's choices (docs/reference.md), the means and draws the
two other readings of the paper's (4); each is explained beside its code below. Every name
here is the option's own: mse2c's paper path carries none of them.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

import mse2c
from mse2c import (CONV_KERNEL, CONV_PADDING, CONV_STRIDE, _add_gradients, _im2col,
                   _map_side, _outer, cholesky, mlp_backward, mlp_forward, relu_backward,
                   relu_forward)

def _refuse(field, value, why):
    raise ValueError(f"{field}: {value!r} {why}")

def _dense_only(field, value, cfg):
    if cfg.encoder == "conv" or cfg.decoder == "deconv":
        _refuse(field, value, f"applies to the dense networks, the public code's, got "
                f"encoder={cfg.encoder!r}, decoder={cfg.decoder!r}")


# --- BatchNorm (norm="batch"), the public code's ------------------------------------
#
# y = gamma x^ + beta, x^ = (x - m) / sqrt(v + BN_EPS) per feature, before every hidden ReLU
# of the dense networks. In a training pass (mse2c.training_notes() is a dict) m and v are the
# batch's mean and biased variance, noted for `train`, which moves the running statistics a
# BN_MOMENTUM of the way to them after the step (the variance unbiased, as PyTorch's); in
# evaluation m and v are the running statistics, kept in params as buffers.

BN_EPS, BN_MOMENTUM = 1e-5, 0.1             # PyTorch's BatchNorm1d defaults

def batchnorm_forward(x, gamma, beta, running=None):
    """x (M, F), gamma, beta (F,); running: (mean, var) in evaluation, None in training (the
    batch's). -> y, cache; the cache's last entry, in training, is (m, v M / (M - 1))."""
    batch = None
    if running is None:
        m, v = x.mean(axis=0), x.var(axis=0)
        batch = (m, v * (x.shape[0] / max(1, x.shape[0] - 1)))      # the variance unbiased
    else:
        m, v = running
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
    """After a training step, in place: each running mean and variance moves a BN_MOMENTUM
    of the way to the step's (notes: layer -> (m, v), from the step's training pass)."""
    for layer, (mean, var) in notes.items():
        for name, value in ((".bn_mean", mean), (".bn_var", var)):
            params[layer + name] *= 1.0 - BN_MOMENTUM
            params[layer + name] += BN_MOMENTUM * value

def _bn_check(cfg):
    _dense_only("norm", "batch", cfg)
    if cfg.transition == "nonlinear" or cfg.decode_chunk is not None:
        _refuse("norm", "batch", "takes its statistics over one pass of each network, got "
                f"transition={cfg.transition!r} (nonlinear: K passes), decode_chunk="
                f"{cfg.decode_chunk!r} (expected None)")


BATCHNORM = SimpleNamespace(
    specs=lambda layer, width: {f"{layer}.{part}": ((width,), 0.0)
                                for part in ("bn_gamma", "bn_beta", "bn_mean", "bn_var")},
    means=lambda specs: {name: 1.0 for name in specs if name.endswith((".bn_gamma", ".bn_var"))},
    forward=_bn_forward, backward=_bn_backward, after_step=update_running_statistics,
    check=_bn_check)


# --- orthogonal weights (weight_init="orthogonal"), the public code's -----------------

def orthogonal(a):
    """The orthogonal factor Q of a Gaussian matrix a (I, O) (Q's columns orthonormal, or
    its rows when I < O), signs fixed by R's diagonal so that Q is uniform (Haar), as
    torch.nn.init.orthogonal_ (gain 1)."""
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

def _orthogonal_check(cfg):
    _dense_only("weight_init", "orthogonal", cfg)
    if cfg.transition_init == "identity":
        _refuse("weight_init", "orthogonal", "starts the transition where the public code "
                "does, with no small heads: it takes transition_init='small', got 'identity'")


ORTHOGONAL = _orthogonal_draw
ORTHOGONAL.check = _orthogonal_check


# --- A_t = I + v r^T (A_form="rank1"), the public code's -------------------------------
#
# Two heads v, r (Z each) instead of A's Z x Z: A_t starts near I whatever the heads' start.

def _rank1_backward(dA, heads):
    return {"v": np.einsum("nij,nj->ni", dA, heads["r"]),          # undoes v r^T
            "r": np.einsum("nij,ni->nj", dA, heads["v"])}

def _rank1_check(cfg):
    if cfg.transition != "locally_linear":
        _refuse("A_form", "rank1", f"applies to transition='locally_linear' only, got "
                f"transition={cfg.transition!r}")


RANK1 = SimpleNamespace(
    heads=lambda Z: {"v": Z, "r": Z},
    matrix=lambda heads, N, Z: np.eye(Z, dtype=heads["v"].dtype)
    + heads["v"][:, :, None] * heads["r"][:, None, :],              # A = I + v r^T
    backward=_rank1_backward, start=lambda Z: {}, check=_rank1_check)


# --- the decoder inputs (decoder_input="mean", "marginal") ---------------------------
#
# The paper's bound decodes s_{t+j} at the sample z^_{t+j} of (4). Given z_t, (4)'s law is
# Q^j only where A, B, o are constants (the global transition); two other readings:
# "mean": at Q^j's mean mu^j (2) (nonlinear: f(z^_{t+j-1}, a_{t+j-1})), as the public code
#     decodes its noise-free rollout;
# "marginal": at a draw mu^j + L_j w_j of Q^j itself, L_j L_j^T = Sigma^j (3), whose
#     gradient reaches Sigma^j through the Cholesky factor (`cholesky_backward`).

def cholesky_backward(L, dL):
    """dS from dL through S = L L^T (Murray 2016, "Differentiation of the Cholesky
    decomposition"): P = the lower triangle of L^T dL, its diagonal halved; dS = L^-T P L^-1,
    symmetrised (S is symmetric, so only dS's symmetric part counts). dL's upper triangle,
    where L holds zeros, is ignored."""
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

def _marginal_check(cfg):
    if cfg.transition == "nonlinear":
        _refuse("decoder_input", "marginal", "needs a linear transition's Sigma^j (3), got "
                "transition='nonlinear'")


MARGINAL = SimpleNamespace(forward=_marginal_forward, backward=_marginal_backward,
                           check=_marginal_check)


# --- Non-linear E2C (transition="nonlinear") ------------------------------------------
#
# Table 1's first row: z^_{t+j} = f(z^_{t+j-1}, a_{t+j-1}) + sigma_w w_j, f an MLP on [z, a];
# Q^j = N(f(z^_{t+j-1}, a_{t+j-1}), Sigma_W), the exact law of each sample given the one
# before it. transition_init="identity": f = z + B_init I a + g([z, a]), g with a small last
# layer: the skip moves where f starts, not what f can be; "small": f = g, E2C's.

def _skip_B(cfg, dtype):
    """B_init I (Z, U), the fixed skip from a: zero-padded or cut when U != Z."""
    return cfg.B_init * np.eye(cfg.z_dim, cfg.u_dim, dtype=dtype)

def nonlinear_specs(cfg):
    """The parameters of g: dense layers "trans.<i>", (Z + U) -> hidden -> Z."""
    sizes = (cfg.z_dim + cfg.u_dim,) + cfg.transition_hidden + (cfg.z_dim,)
    specs = {}
    for i in range(len(sizes) - 1):
        last = i == len(sizes) - 2
        std = math.sqrt((1.0 if last else 2.0) / sizes[i])
        if last and cfg.transition_init == "identity":
            std = 0.1 / math.sqrt(sizes[i])          # g small: f starts near z + B_init a
        specs[f"trans.{i}.W"] = ((sizes[i], sizes[i + 1]), std)
        specs[f"trans.{i}.b"] = ((sizes[i + 1],), 0.0)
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
    Fz, Fa = [], []
    for i in range(cfg.z_dim):
        unit = np.zeros_like(out)
        unit[:, i] = 1.0
        dz, da = nonlinear_step_backward(unit, cache, cfg, {})          # d f_i / d z, d a
        Fz.append(dz)
        Fa.append(da)
    return out, np.stack(Fz, axis=1), np.stack(Fa, axis=1)


NONLINEAR = SimpleNamespace(
    specs=nonlinear_specs, rollout_forward=nonlinear_rollout_forward,
    rollout_backward=nonlinear_rollout_backward,
    step=lambda params, cfg, z, u: nonlinear_step_forward(params, cfg, z, u)[0],
    jacobians=nonlinear_jacobians, calls=lambda cfg: cfg.K)


# --- the convolutional encoder (encoder="conv") ---------------------------------------
#
# Stride-2 convolutions (kernel 4, padding 1) with ReLUs, conv_channels wide, then the dense
# stack on the flattened map. The convolution is the transposed one's adjoint: its forward
# is mse2c.conv_transpose2d_backward's product in x, its backward in x the transposed
# convolution's forward (mse2c's `_im2col` and `_col2im`).

def conv2d_forward(x, W, b, stride=1, padding=0):
    """Cross-correlation, as deep-learning libraries define convolution.
    x (C_in, H, W, M), W (C_out, C_in, k, k), b (C_out,)
    -> y (C_out, (H + 2p - k) // s + 1, (W + 2p - k) // s + 1, M)."""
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
    _, H_out, W_out, M = dy.shape
    dy_flat = dy.reshape(C_out, -1)
    dW = (cols @ dy_flat.T).T.reshape(W.shape)                       # undoes W @ cols
    dx = None
    if need_dx:
        dcols = W.transpose(2, 3, 1, 0).reshape(-1, C_out) @ dy_flat   # rows (k, k, C_in)
        dx = mse2c._col2im(dcols.reshape(k, k, C_in, H_out, W_out, M), stride, padding,
                     x_shape[1], x_shape[2], 0)                  # undoes _im2col
    return dx, dW, dy.sum(axis=(1, 2, 3))

def conv_specs(cfg):
    k, channels = CONV_KERNEL, (1,) + cfg.conv_channels
    specs = {}
    for i in range(len(cfg.conv_channels)):
        specs[f"enc.conv{i}.W"] = ((channels[i + 1], channels[i], k, k),
                                   math.sqrt(2.0 / (channels[i] * k * k)))
        specs[f"enc.conv{i}.b"] = ((channels[i + 1],), 0.0)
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
        _refuse("encoder", "conv", "needs at least one width in conv_channels, got ()")
    _map_side(cfg.x_dim, len(cfg.conv_channels), "encoder='conv'")


CONV = SimpleNamespace(
    width=lambda cfg: cfg.conv_channels[-1] * _map_side(cfg.x_dim, len(cfg.conv_channels)) ** 2,
    specs=conv_specs, forward=conv_encoder_forward, backward=conv_encoder_backward,
    check=_conv_check)


# --- the public code's optimiser (`train --reference`) --------------------------------

# The public code's recipe whole (docs/reference.md), as train's options: its networks
# (BatchNorm, orthogonal weights, A = I + v r^T from no identity start), float64, its
# optimiser (--reference), lambda_1 = 0.25 on the summed terms, the means decoded.
PUBLIC_RECIPE = dict(norm="batch", weight_init="orthogonal", A_form="rank1",
                     transition_init="small", dtype="float64", reference=True,
                     lambda_consistency=0.25, decoder_input="mean")

def reference_settings():
    """The public ms-E2C code's optimiser: Adam, lr 1e-4, weight decay 1e-3, batch 128."""
    return mse2c.TrainSettings(batch=128, lr=1e-4, schedule="constant", weight_decay=1e-3,
                               freeze_transition=0)


# --- plugged in ----------------------------------------------------------------------

mse2c.NORMALISERS["batch"] = BATCHNORM
mse2c.BUFFERS.update({".bn_mean", ".bn_var"})
mse2c.INITIALISERS["orthogonal"] = ORTHOGONAL
mse2c.A_FORMS["rank1"] = RANK1
mse2c.DECODER_INPUTS.update({"mean": MEAN, "marginal": MARGINAL})
mse2c.TRANSITIONS["nonlinear"] = NONLINEAR
mse2c.ENCODERS["conv"] = CONV
