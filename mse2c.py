"""mse2c: multi-step Embed to Control (ms-E2C) in plain NumPy.

A reference implementation of A. Tytarenko, *Multi-step prediction in linearized latent
state spaces for representation learning* (ms-E2C), a K-step generalisation of Embed to
Control (E2C). Every layer has a hand-written forward and backward pass; there is no
autodiff. Read it top to bottom with the paper open, section by section: 1. Config, the model;
2. primitives: linear, ReLU, the transposed convolution; 3. losses: Bernoulli NLL, Gaussian
KLs, Gershgorin stability; 4. the model: parameters, networks, the K-step rollout,
loss_and_grads; 5. extension points, where lab/variants.py plugs in; 6. the gradient check;
7. Adam; 8. training and checkpoints; 9. evaluation: the paper's metrics, the latent map;
10. the argument checks of every public function.

Left out: GPUs, and what only Table 1's experiments use (the public code's, the author's
PyTorch code: BatchNorm, orthogonal weights, A = I + v r^T, the means decoded; Non-linear E2C;
a conv encoder): lab/variants.py. Where the paper is silent or this departs from it (the mlp
decoder and the discrete stability term by default, the start z' = z + B_init a held for
the first steps, lambda_1, the initialisation): docs/choices.md.

Names: x, u are the paper's s, a; `mu_hat`, `Sigma_hat`, `z_hat` its mu^j, Sigma^j, z^_{t+j}.
    N  batch size                 K  prediction horizon (K = 1 is E2C)
    D  pixels per image (x_dim)   Z  latent size (z_dim)       U  action size (u_dim)
    M  images in one network call (N * (K + 1) for the encoder)
    C  channels, H x W  a feature map, k  kernel size; maps are stored (C, H, W, M)

The equations the backward passes undo, numbered here and in the tutorial (the paper numbers
none); (5) is the Bernoulli term (BCE); "eps" is (1)'s draw or (8)'s margin (Adam's its own):

    (1)  z_t = mu + exp(logvar / 2) * eps                      reparameterisation
    (2)  mu^j = A mu^{j-1} + B a_{t+j-1} + o,    mu^0 = mu      mean rollout
    (3)  Sigma^j = A Sigma^{j-1} A^T + Sigma_W,  Sigma^0 = diag(exp(logvar))
    (4)  z^_{t+j} = A z^_{t+j-1} + B a_{t+j-1} + o + sigma_w w_j,  z^_t = z_t
    (5)  -log Bernoulli(s | sigmoid(l)) = softplus(l) - s l
    (6)  KL(N(m1, diag v1) || N(m0, diag v0))
             = 1/2 sum_i [v1_i / v0_i + (m1_i - m0_i)^2 / v0_i - 1 + log v0_i - log v1_i]
    (7)  KL(N(m1, S1) || N(m0, diag v0))
             = 1/2 [tr(V0^-1 S1) + (m1 - m0)^T V0^-1 (m1 - m0) - Z + log det V0 - log det S1]
    (8)  Gersh(X) = sum_i max(0, X_ii + sum_{j != i} |X_ij| + eps)

`A, B, o` are computed once, at the sampled z_t, and reused for every step j = 1..K; (2)
and (3) carry the encoder's Gaussian through that linear map, Q^j = N(mu^j, Sigma^j). The
decoder scores s_t at z_t and s_{t+j} at the sample z^_{t+j} of (4), the bound's z^ ~ Q^j
read as a chain from z_t (docs/choices.md). With K = 1 and stability="none" it is E2C's loss.
"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import dataclasses
import json
import math
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

import planar

# === 1. Config =========================================================================

DECODERS, STABILITIES = ("mlp", "deconv"), ("gershgorin", "discrete", "none")
DTYPES, TRANSITION_INITS = ("float32", "float64"), ("identity", "small")
LOSS_TERMS = ("reconstruction", "prediction", "kl_prior", "consistency", "stability")
# lambda_1 by default: 8 per rollout step for K > 1; at K = 1, 40 (= 5 x 8, ms-E2C(5)'s total),
# where one consistency term must hold the map's pieces against the prior KL's pull
# (docs/choices.md).
LAMBDA_CONSISTENCY, LAMBDA_CONSISTENCY_K1 = 8.0, 40.0
# Every transposed convolution doubles the side: kernel 4, stride 2, padding 1.
CONV_KERNEL, CONV_STRIDE, CONV_PADDING = 4, 2, 1

@dataclass(frozen=True)
class Config:
    """Everything that defines a model; a field naming a table of section 5 picks its entry."""
    K: int = 5                              # prediction horizon; K = 1 (no stability) is E2C
    transition: str = "locally_linear"      # TRANSITIONS: "locally_linear" (E2C), "global"
    decoder: str = "mlp"                    # "mlp", or "deconv" (linear to a map, transposed convs)
    stability: str = "discrete"             # paper's "gershgorin" (8); "discrete" (radius < 1)
    z_dim: int = 2                          # Z
    u_dim: int = 2                          # U
    x_dim: int = 1600                       # D; deconv needs a square image, D = side^2
    encoder_hidden: tuple = (150, 150, 150)  # the encoder's hidden widths
    decoder_hidden: tuple = (200, 200)      # mlp decoder only
    transition_hidden: tuple = (100, 100)   # the trunk of locally_linear
    deconv_channels: tuple = (32, 16, 8)    # deconv: input channels of each transposed conv
    transition_init: str = "identity"       # start at z' = z + B_init a; "small": near 0, E2C's
    B_init: float = 0.15                    # latent move per unit action at the start
    sigma_w: float = 0.1                    # Sigma_W = sigma_w^2 I, the transition noise
    lambda_consistency: float | None = None  # lambda_1; None: 8, 40 at K = 1, resolved once
    lambda_stability: float = 1.0           # lambda_2
    gersh_eps: float = 1e-3                 # the margin eps of (8)
    dtype: str = "float32"                  # "float32" or "float64"
    decode_chunk: int | None = None         # images per decoder pass, speed only (decoder_nll)
    # The laboratory's options: keys of section 5's tables, the paper's entry None (built in)
    encoder: str = "mlp"                    # ENCODERS: "mlp", the dense stack alone
    conv_channels: tuple = (16, 32, 32)     # a conv encoder's channels (lab/variants.py)
    A_form: str = "full"                    # A_FORMS: "full", Z x Z free entries
    decoder_input: str = "sample"           # DECODER_INPUTS: "sample", z^_{t+j} of (4)
    norm: str = "none"                      # NORMALISERS: "none", before every hidden ReLU
    weight_init: str = "he"                 # INITIALISERS: "he", Gaussian

    def __post_init__(self):
        _check_config_fields(self)     # section 10: every field, resolving the defaults

class DivergenceError(ArithmeticError):
    """A rollout covariance (3) not positive definite; training records it as a divergence."""

def _map_side(x_dim, n_halvings, who="the model"):
    """Side of the smallest feature map after `n_halvings` stride-2 layers."""
    side = math.isqrt(x_dim)
    if side * side != x_dim or side % (2 ** n_halvings) != 0:
        raise ValueError(f"x_dim: {who} needs a square image whose side is divisible by "
                         f"2^{n_halvings}, got x_dim={x_dim}")
    return side // 2 ** n_halvings


# === 2. Primitives: forward(...) -> (out, cache), backward(dout, cache) -> grads =======

def linear_forward(x, W, b):
    """y = x W + b.  x (M, I), W (I, O), b (O,) -> y (M, O)."""
    y = x @ W
    y += b                     # in place: y can be the step's largest array
    return y, (x, W)

def linear_backward(dy, cache, need_dx=True):
    """dy (M, O) -> dx (M, I), or None with need_dx=False (the encoder's data), dW, db."""
    x, W = cache
    dx = dy @ W.T if need_dx else None          # undoes x W, in x
    dW = x.T @ dy                               # undoes x W, in W
    return dx, dW, dy.sum(axis=0)               # undoes + b, broadcast over M

def relu_forward(x):
    """y = max(x, 0), any shape."""
    return np.maximum(x, 0), x > 0

def relu_backward(dy, cache):
    """dy, the mask x > 0 (any shape) -> dx; the subgradient at 0 is 0."""
    return dy * cache


# A convolution is one matrix product over the columns of im2col: every k x k window of the
# zero-padded input, flattened; the transposed convolution is its adjoint, col2im after a
# product. Maps are stored batch last, (C, H, W, M), as cuda-convnet did: each strided slice
# copied is then a run of M contiguous numbers.

def _im2col(x, k, stride, padding, H_out, W_out):
    """Every k x k window of x zero-padded: x (C, H, W, M) -> (C, k, k, H_out, W_out, M)."""
    C, H, W, M = x.shape
    xp = np.zeros((C, H + 2 * padding, W + 2 * padding, M), dtype=x.dtype)
    xp[:, padding:padding + H, padding:padding + W] = x
    windows = sliding_window_view(xp, (k, k), axis=(1, 2))[:, ::stride, ::stride]
    return np.ascontiguousarray(windows[:, :H_out, :W_out].transpose(0, 4, 5, 1, 2, 3))

def _col2im(cols, stride, padding, H, W, start):
    """The adjoint of `_im2col`, axes in the product's order: each window of cols (k, k, C, h, w,
    M) added back where it came from, offset (i, j) of window (r, c) on padded pixel (r s + i,
    c s + j), onto start (bias (C,) or 0), unpadded -> (C, H, W, M); faster alike: lab/fast.py."""
    k, _, C, h, w, M = cols.shape
    out = np.zeros((C, H + 2 * padding, W + 2 * padding, M), dtype=cols.dtype)  # padded
    out[:, padding:padding + H, padding:padding + W] = np.reshape(start, (-1, 1, 1, 1))
    for i in range(k):
        for j in range(k):
            out[:, i:i + stride * h:stride, j:j + stride * w:stride] += cols[i, j]
    return np.ascontiguousarray(out[:, padding:padding + H, padding:padding + W])

def conv_transpose2d_forward(x, W, b, stride=1, padding=0):
    """The adjoint of a convolution in x: every pixel paints a k x k patch, scaled by W. x (C_in,
    H, W, M), W (C_in, C_out, k, k), b (C_out,) -> y (C_out, (H-1)s+k-2p, (W-1)s+k-2p, M)."""
    C_in, H, Wd, M = x.shape
    _, C_out, k, _ = W.shape
    x_flat = x.reshape(C_in, -1)
    cols = W.transpose(2, 3, 1, 0).reshape(-1, C_in) @ x_flat        # rows (k, k, C_out)
    y = _col2im(cols.reshape(k, k, C_out, H, Wd, M), stride, padding,   # the patches,
                (H - 1) * stride + k - 2 * padding,                     # added onto
                (Wd - 1) * stride + k - 2 * padding, b)                 # the bias
    return y, (x_flat, W, x.shape, stride, padding)

def conv_transpose2d_backward(dy, cache):
    """dy (C_out, H_out, W_out, M) -> dx (C_in, H, W, M), dW, db: in x, a convolution of dy."""
    x_flat, W, x_shape, stride, padding = cache
    C_in, C_out, k, _ = W.shape
    dcols = _im2col(dy, k, stride, padding, x_shape[1], x_shape[2])   # undoes _col2im
    dcols = dcols.reshape(C_out * k * k, -1)
    dx = (W.reshape(C_in, -1) @ dcols).reshape(x_shape)            # undoes W^T @ x
    # (dcols x^T)^T, not x dcols^T: OpenBLAS runs this long, thin product up to 1.5x faster.
    dW = (dcols @ x_flat.T).T.reshape(W.shape)                     # undoes W^T @ x, in W
    return dx, dW, dy.sum(axis=(1, 2, 3))


# === 3. Losses: each returns its per-sample value and its gradients together ===========

def bernoulli_nll(logits, x):
    """(5) summed over the last axis: logits, x (..., D) -> nll (...), dlogits (..., D). Plainly
    nll = sum(np.logaddexp(0, l) - x l), dlogits = sigmoid(l) - x (tests hold the two equal);
    written with softplus(l) = (l + |l|) / 2 + log1p(exp(-|l|)), sigmoid(l) = (1 + tanh(l / 2))
    / 2, finite for any finite l, and temporaries updated in place: the step's largest cost."""
    abs_logits = np.abs(logits)                         # |l|; the tail's scratch below
    nll = 0.5 * (np.sum(logits, axis=-1) + np.sum(abs_logits, axis=-1)) \
        - np.einsum("...d,...d->...", x, logits)
    tail = np.log1p(np.exp(np.negative(abs_logits, out=abs_logits), out=abs_logits), out=abs_logits)
    nll += np.sum(tail, axis=-1)                        # log1p(exp(-|l|))
    dlogits = np.multiply(logits, 0.5)                  # sigmoid(l) - x
    np.tanh(dlogits, out=dlogits)
    dlogits *= 0.5
    dlogits += 0.5
    dlogits -= x
    return nll, dlogits

def kl_gaussian_diag(m1, logvar1, m0, logvar0):
    """(6) KL(N(m1, diag exp(logvar1)) || N(m0, diag exp(logvar0))) per sample, all (N, Z) -> kl
    (N,), (dm1, dlogvar1, dm0, dlogvar0). With m0 = logvar0 = 0: the prior KL(Q_phi || N(0, I))."""
    ratio = np.exp(logvar1 - logvar0)                 # v1 / v0
    diff = m1 - m0
    scaled = diff * np.exp(-logvar0)                  # (m1 - m0) / v0
    kl = 0.5 * np.sum(ratio + diff * scaled - 1.0 + logvar0 - logvar1, axis=-1)
    dlogvar1 = 0.5 * (ratio - 1.0)                    # d/dlogvar1 of v1/v0 - log v1
    dlogvar0 = 0.5 * (1.0 - ratio - diff * scaled)    # d/dlogvar0 of the 1/v0 terms + log v0
    return kl, (scaled, dlogvar1, -scaled, dlogvar0)  # d/dm of (m1 - m0)^2 / v0

def kl_gaussian_full_diag(m1, S1, m0, logvar0):
    """(7) KL(N(m1, S1) || N(m0, diag exp(logvar0))), per sample: the consistency KL. m1 (..., Z),
    S1 (..., Z, Z) positive definite (else DivergenceError), m0, logvar0 (..., Z) -> kl (...) and
    the gradients (dm1, dS1, dm0, dlogvar0); log det S1 from a Cholesky factor."""
    Z = m1.shape[-1]
    L = cholesky(S1, "consistency")                              # S1 = L L^T
    logdet1 = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    inv_var0 = np.exp(-logvar0)
    diff = m1 - m0
    S1_diag = np.diagonal(S1, axis1=-2, axis2=-1)
    kl = 0.5 * (np.sum(S1_diag * inv_var0 + diff * diff * inv_var0 + logvar0, axis=-1)
                - Z - logdet1)
    # d log det S1 / dS1 = S1^{-1} = L^{-T} L^{-1}; solve L X = I rather than invert S1.
    eye = np.broadcast_to(np.eye(Z, dtype=S1.dtype), S1.shape)
    L_inv = np.linalg.solve(L, eye)
    S1_inv = np.swapaxes(L_inv, -1, -2) @ L_inv
    dS1 = 0.5 * (inv_var0[..., None] * eye - S1_inv)            # tr(V0^-1 S1) - log det S1
    dm1 = diff * inv_var0                                        # the Mahalanobis term
    dlogvar0 = 0.5 * (1.0 - (S1_diag + diff * diff) * inv_var0)  # the V0^-1 terms + log det V0
    return kl, (dm1, dS1, -dm1, dlogvar0)

def cholesky(S, term):
    """Lower L, S = L L^T, of a rollout covariance (3) S (..., Z, Z) of the loss term `term`;
    DivergenceError if S is not finite or not positive definite."""
    try:
        if not np.all(np.isfinite(S)):
            raise np.linalg.LinAlgError
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise DivergenceError(f"{term}: a rollout covariance Sigma_hat is not positive "
                              "definite (A_t or the encoder's variance has run away)") from None

def stability_loss(X, kind, eps):
    """(8), zero when every Gershgorin disc (so eigenvalue) is in Re < 0: the paper's test, a
    continuous-time one; "discrete", for z_{t+1} = A z_t: sum_i max(0, |X_ii| + sum_{j!=i} |X_ij|
    - 1 + eps), zero when all are in the unit circle. X (N, n, n) -> loss (N,), dX; ties get 0."""
    if kind not in ("gershgorin", "discrete"):
        raise ValueError(f"kind: expected 'gershgorin' or 'discrete', got {kind!r}")
    eps = _as_float("eps", eps)
    n, diag = X.shape[-1], np.diagonal(X, axis1=-2, axis2=-1)
    off_diag = np.sum(np.abs(X) * (1 - np.eye(n, dtype=X.dtype)), axis=-1)  # sum_{j!=i} |X_ij|
    rows = diag + off_diag + eps if kind == "gershgorin" else np.abs(diag) + off_diag - 1.0 + eps
    active = rows > 0                                             # (N, n)
    loss = np.sum(np.where(active, rows, 0), axis=-1)
    dX = np.sign(X) * active[..., :, None]                        # d|X_ij| = sign, active rows
    if kind == "gershgorin":                                      # d X_ii / d X_ii = 1, not sign
        dX[..., np.arange(n), np.arange(n)] = active
    return loss, dX


# === 4. The model ======================================================================
#
# Parameters: one flat dict, name -> array, by network "enc", "dec", "trans": dense layer i
# "<net>.<i>.W" (I, O), ".b" (O,); transposed convolutions "dec.deconv<i>.W", ".b"; the heads
# "trans.A.W", ".b", likewise B, o; the global "trans.A" (Z, Z), "trans.B" (Z, U), "trans.o" (Z,).
# ENCODERS, NORMALISERS, TRANSITIONS, ...: section 5's tables, whose None is the paper's model.

def param_specs(cfg):
    """name -> (shape, init std) of every parameter: He's std before a ReLU, else 1/sqrt(fan_in)."""
    Z, U, D, k = cfg.z_dim, cfg.u_dim, cfg.x_dim, CONV_KERNEL
    encoder, norm = ENCODERS[cfg.encoder], NORMALISERS[cfg.norm]
    dense = {"enc": ((D if encoder is None else encoder.width(cfg),) + cfg.encoder_hidden
                     + (2 * Z,), False)}          # widths, input first; relu_last
    if cfg.decoder == "mlp":
        dense["dec"] = ((Z,) + cfg.decoder_hidden + (D,), False)
    else:
        side = _map_side(D, len(cfg.deconv_channels))
        dense["dec"] = ((Z, cfg.deconv_channels[0] * side * side), True)
    if cfg.transition == "locally_linear":
        dense["trans"] = ((Z,) + cfg.transition_hidden, True)
    specs = {}
    for net, (sizes, relu_last) in dense.items():
        for i in range(len(sizes) - 1):
            relu_after = relu_last or i < len(sizes) - 2
            specs[f"{net}.{i}.W"] = ((sizes[i], sizes[i + 1]),
                                     math.sqrt((2.0 if relu_after else 1.0) / sizes[i]))
            specs[f"{net}.{i}.b"] = ((sizes[i + 1],), 0.0)
            if relu_after and norm is not None:
                specs.update(norm.specs(f"{net}.{i}", sizes[i + 1]))
    for extension in (TRANSITIONS[cfg.transition], encoder):
        specs.update({} if extension is None else extension.specs(cfg))
    if cfg.decoder == "deconv":
        channels, n = cfg.deconv_channels + (1,), len(cfg.deconv_channels)
        for i in range(n):
            # A stride-2 transposed conv feeds each output pixel from C_in k^2 / 4 inputs.
            fan_in = channels[i] * k * k / CONV_STRIDE ** 2
            specs[f"dec.deconv{i}.W"] = ((channels[i], channels[i + 1], k, k),
                                         math.sqrt((2.0 if i < n - 1 else 1.0) / fan_in))
            specs[f"dec.deconv{i}.b"] = ((channels[i + 1],), 0.0)
    if cfg.transition == "locally_linear":        # small head weights: A, B, o start near
        width = cfg.transition_hidden[-1]         # their biases (`_init_means`)
        for head, size in {"B": Z * U, "o": Z, **A_FORMS[cfg.A_form].heads(Z)}.items():
            specs[f"trans.{head}.W"] = ((width, size), 0.1 / math.sqrt(width))
            specs[f"trans.{head}.b"] = ((size,), 0.0)
    elif cfg.transition == "global":
        std = 0.0 if cfg.transition_init == "identity" else 0.1     # exactly at the start
        specs.update({"trans.A": ((Z, Z), std), "trans.B": ((Z, U), std), "trans.o": ((Z,), 0.0)})
    return specs

def _init_means(cfg):
    """name -> the value a parameter starts around, where not 0: "identity": z' = z + B_init a
    (the heads' biases at I, B_init I; the global A, B there); a normaliser's."""
    Z, U, norm = cfg.z_dim, cfg.u_dim, NORMALISERS[cfg.norm]
    means = {} if norm is None else norm.means(param_specs(cfg))
    if cfg.transition_init == "small" or TRANSITIONS[cfg.transition] is not None:
        return means
    A, B = np.eye(Z), cfg.B_init * np.eye(Z, U)
    if cfg.transition == "global":
        return {"trans.A": A, "trans.B": B, **means}
    return {"trans.B.b": B.ravel(), **A_FORMS[cfg.A_form].start(Z), **means}

def init_params(cfg, rng):
    """A fresh parameter dict, name -> array of cfg.dtype, drawn from rng by INITIALISERS
    (the reference's: N(0, std^2); the paper names none), then moved to `_init_means`."""
    _check_types(cfg=cfg, rng=rng)
    draw, params = INITIALISERS[cfg.weight_init], {}
    for name, (shape, std) in param_specs(cfg).items():
        params[name] = draw(name, shape, std, rng, params)
    for name, mean in _init_means(cfg).items():
        params[name] = params[name] + mean
    return {name: p.astype(cfg.dtype) for name, p in params.items()}

def sample_noise(cfg, n, rng):
    """The standard-normal draws of one step, kept so a gradient check can hold them fixed.
    eps (n, Z) reparameterises z_t (1); w (n, K, Z) drives the sampled rollout (4)."""
    _check_types(cfg=cfg, rng=rng)
    n = _as_int("n", n)
    return {"eps": rng.standard_normal((n, cfg.z_dim)).astype(cfg.dtype),
            "w": rng.standard_normal((n, cfg.K, cfg.z_dim)).astype(cfg.dtype)}


# --- networks -----------------------------------------------------------------

def mlp_forward(params, cfg, net, h, n_layers, relu_last=False):
    """Dense layers "<net>.0" .. "<net>.<n_layers-1>", ReLUs between (a normaliser of
    NORMALISERS before each): h (M, I) -> (M, O), caches."""
    norm, caches = NORMALISERS[cfg.norm], []
    for i in range(n_layers):
        layer = f"{net}.{i}"
        h, linear = linear_forward(h, params[layer + ".W"], params[layer + ".b"])
        normed = relu = None
        if i < n_layers - 1 or relu_last:
            if norm is not None:
                h, normed = norm.forward(params, layer, h)
                normed = (norm, normed)
            h, relu = relu_forward(h)
        caches.append((linear, normed, relu))
    return h, caches

def mlp_backward(dh, caches, net, grads, need_dx=True):
    """dh (M, O) -> dh (M, I) (None if not needed); writes the layers' gradients into grads."""
    for i in reversed(range(len(caches))):
        linear, normed, relu = caches[i]
        if relu is not None:
            dh = relu_backward(dh, relu)                             # undoes the ReLU
        if normed is not None:                                       # undoes the normaliser
            dh = normed[0].backward(dh, normed[1], f"{net}.{i}", grads)
        dh, grads[f"{net}.{i}.W"], grads[f"{net}.{i}.b"] = linear_backward(
            dh, linear, need_dx=need_dx or i > 0)
    return dh

def encoder_forward(params, cfg, x):
    """Q_phi: x (M, D) -> mu (M, Z), logvar (M, Z), cache (an encoder of ENCODERS first)."""
    encoder, h, first = ENCODERS[cfg.encoder], x, None
    if encoder is not None:
        h, first = encoder.forward(params, cfg, x)
    out, caches = mlp_forward(params, cfg, "enc", h, len(cfg.encoder_hidden) + 1)
    return out[:, :cfg.z_dim], out[:, cfg.z_dim:], (caches, first)

def encoder_backward(dmu, dlogvar, cache, cfg, grads):
    """dmu, dlogvar (M, Z) -> None (x is data); writes the encoder's gradients into grads."""
    caches, first = cache
    dh = mlp_backward(np.concatenate([dmu, dlogvar], axis=1),     # undoes the split
                      caches, "enc", grads, need_dx=first is not None)
    if first is not None:
        ENCODERS[cfg.encoder].backward(dh, first, grads)

def decoder_forward(params, cfg, z):
    """P_theta: z (M, Z) -> Bernoulli logits (M, D), cache."""
    if cfg.decoder == "mlp":
        logits, caches = mlp_forward(params, cfg, "dec", z, len(cfg.decoder_hidden) + 1)
        return logits, (caches, [])
    M, n = z.shape[0], len(cfg.deconv_channels)
    side = _map_side(cfg.x_dim, n)
    h, caches = mlp_forward(params, cfg, "dec", z, 1, relu_last=True)
    h = h.T.reshape(cfg.deconv_channels[0], side, side, M)          # batch last
    deconv_caches = []
    for i in range(n):
        h, deconv = conv_transpose2d_forward(h, params[f"dec.deconv{i}.W"],
                                             params[f"dec.deconv{i}.b"], CONV_STRIDE, CONV_PADDING)
        h, relu = relu_forward(h) if i < n - 1 else (h, None)
        deconv_caches.append((deconv, relu))
    return np.ascontiguousarray(h.reshape(cfg.x_dim, M).T), (caches, deconv_caches)

def decoder_backward(dlogits, cache, cfg, grads):
    """dlogits (M, D) -> dz (M, Z); writes the decoder's gradients into grads."""
    (caches, deconv_caches), dh = cache, dlogits
    if deconv_caches:
        M, side = dlogits.shape[0], math.isqrt(cfg.x_dim)
        dh = np.ascontiguousarray(dlogits.T).reshape(1, side, side, M)
        for i in reversed(range(len(deconv_caches))):
            deconv, relu = deconv_caches[i]
            if relu is not None:
                dh = relu_backward(dh, relu)
            dh, grads[f"dec.deconv{i}.W"], grads[f"dec.deconv{i}.b"] = \
                conv_transpose2d_backward(dh, deconv)
        dh = dh.reshape(-1, M).T                                    # undoes the reshape to a map
    return mlp_backward(dh, caches, "dec", grads)

def _add_gradients(grads, more):
    """grads += more, key by key, for a network used several times (chunks, K steps)."""
    for name, g in more.items():
        grads[name] = grads[name] + g if name in grads else g

def decoder_nll(params, cfg, z, x, dnll=None, grads=None):
    """(5) of each x (M, D) decoded from z (M, Z), and, given grads and dnll (M,) = d loss/d term,
    the backward, decode_chunk images at a time (None: 64 for deconv, all for mlp). -> nll, dz."""
    chunk = cfg.decode_chunk or (64 if cfg.decoder == "deconv" else z.shape[0])
    nll = np.empty(z.shape[0], dtype=z.dtype)
    dz = None if grads is None else np.empty_like(z)
    for start in range(0, z.shape[0], chunk):
        rows = slice(start, start + chunk)
        logits, cache = decoder_forward(params, cfg, z[rows])
        nll[rows], dlogits = bernoulli_nll(logits, x[rows])
        if grads is None:
            continue
        dlogits *= dnll[rows, None]
        chunk_grads = {}
        dz[rows] = decoder_backward(dlogits, cache, cfg, chunk_grads)
        _add_gradients(grads, chunk_grads)                     # summed over the chunks
    return nll, dz

def transition_forward(params, cfg, z):
    """Q_psi's matrices at z_t: z (N, Z) -> A (N, Z, Z), B (N, Z, U), o (N, Z), cache: an MLP
    trunk and linear heads (E2C's; A_t by A_FORMS), or global: free, shared by every sample."""
    N, Z, U = z.shape[0], cfg.z_dim, cfg.u_dim
    if cfg.transition == "global":
        # Copies, not views: an optimiser updating params in place must not change them.
        A, B, o = (np.repeat(params[f"trans.{name}"][None], N, axis=0) for name in "ABo")
        return A, B, o, None
    h, trunk = mlp_forward(params, cfg, "trans", z, len(cfg.transition_hidden), relu_last=True)
    form = A_FORMS[cfg.A_form]
    heads = {head: linear_forward(h, params[f"trans.{head}.W"], params[f"trans.{head}.b"])
             for head in ("B", "o", *form.heads(Z))}
    B, o = heads["B"][0].reshape(N, Z, U), heads["o"][0]
    return form.matrix({head: out for head, (out, _) in heads.items()}, N, Z), B, o, (trunk, heads)

def transition_backward(dA, dB, do, cache, cfg, grads):
    """dA (N, Z, Z), dB (N, Z, U), do (N, Z) -> dz (N, Z), or None for global."""
    if cfg.transition == "global":
        grads["trans.A"], grads["trans.B"], grads["trans.o"] = \
            dA.sum(axis=0), dB.sum(axis=0), do.sum(axis=0)          # undoes the broadcast
        return None
    trunk, heads = cache
    dheads = {"B": dB.reshape(len(do), -1), "o": do, **A_FORMS[cfg.A_form].backward(
        dA, {head: out for head, (out, _) in heads.items()})}
    dh = 0
    for head, dout in dheads.items():
        dh_head, grads[f"trans.{head}.W"], grads[f"trans.{head}.b"] = \
            linear_backward(dout, heads[head][1])
        dh = dh + dh_head                                           # h feeds every head
    return mlp_backward(dh, trunk, "trans", grads)


# --- the K-step rollout -------------------------------------------------------

def _matvec(A, x):
    """Batched A x: A (N, P, Q), x (N, Q) -> (N, P)."""
    return np.einsum("npq,nq->np", A, x)

def _outer(x, y):
    """Batched x y^T: (..., P), (..., Q) -> (..., P, Q)."""
    return x[..., :, None] * y[..., None, :]

def linear_rollout_forward(A, B, o, mu, var, z, u, w, sigma_w):
    """The K-step mean (2), covariance (3) and samples (4): A, B, o at z_t; mu, var (N, Z)
    Q_phi(s_t)'s; z the sample; u (N, K, U); w (N, K, Z) -> mu_hat, Sigma_hat, z_hat, cache."""
    K = u.shape[1]
    Sigma_W = sigma_w ** 2 * np.eye(A.shape[-1], dtype=A.dtype)
    means, Sigmas, samples = [mu], [var[:, :, None] * np.eye(A.shape[-1], dtype=A.dtype)], [z]
    At = np.swapaxes(A, 1, 2)
    for j in range(K):
        drive = _matvec(B, u[:, j]) + o                             # B a_{t+j} + o, j from 0
        means.append(_matvec(A, means[-1]) + drive)                 # (2)
        Sigmas.append(A @ Sigmas[-1] @ At + Sigma_W)                # (3)
        samples.append(_matvec(A, samples[-1]) + drive + sigma_w * w[:, j])  # (4)
    return (np.stack(means[1:], axis=1), np.stack(Sigmas[1:], axis=1),
            np.stack(samples[1:], axis=1), (A, u, means, Sigmas, samples))

def linear_rollout_backward(dmu_hat, dSigma_hat, dz_hat, cache):
    """Reverse of (2)-(4), step K first: dmu_hat, dSigma_hat, dz_hat -> dA, dB, do, and the
    start's dmu (N, Z), dvar (N, Z), dz (N, Z)."""
    A, u, means, Sigmas, samples = cache
    At = np.swapaxes(A, 1, 2)
    dA, dB, do = np.zeros_like(A), np.zeros(A.shape[:2] + u.shape[2:], A.dtype), 0
    dmean, dSigma, dsample = 0, 0, 0
    for j in reversed(range(u.shape[1])):
        dmean = dmean + dmu_hat[:, j]                # mu^{j+1} feeds the loss and mu^{j+2}
        dSigma = dSigma + dSigma_hat[:, j]
        dsample = dsample + dz_hat[:, j]
        ddrive = dmean + dsample                     # (2) and (4) share B a + o
        dB = dB + _outer(ddrive, u[:, j])
        do = do + ddrive
        # (3), S = Sigmas[j] = Sigma^j, G = dSigma^{j+1}: tr(G^T d(A S A^T)) = <(G + G^T) A S, dA>
        dA = (dA + _outer(dmean, means[j])                          # (2)
              + _outer(dsample, samples[j])                         # (4)
              + (dSigma + np.swapaxes(dSigma, 1, 2)) @ A @ Sigmas[j])  # (3)
        dmean = _matvec(At, dmean)                   # (2): A mu^{j-1}
        dsample = _matvec(At, dsample)               # (4): A z^_{t+j-1}
        dSigma = At @ dSigma @ A                     # (3): A Sigma^{j-1} A^T
    dvar = np.diagonal(dSigma, axis1=1, axis2=2)     # undoes Sigma^0 = diag(var)
    return dA, dB, do, dmean, dvar, dsample


# --- forward and loss ---------------------------------------------------------

def _forward(params, cfg, x, u, noise):
    """Everything but the decoder, on checked inputs, keeping what backward needs; "decoded"
    holds the latents the decoder scores, z_t then the K predictions (N (K+1), Z)."""
    N, K, Z, D = x.shape[0], cfg.K, cfg.z_dim, cfg.x_dim
    mu, logvar, enc_cache = encoder_forward(params, cfg, x.reshape(N * (K + 1), D))
    mu, logvar = mu.reshape(N, K + 1, Z), logvar.reshape(N, K + 1, Z)
    std = np.exp(0.5 * logvar[:, 0])
    z = mu[:, 0] + std * noise["eps"]                                        # (1)
    if TRANSITIONS[cfg.transition] is None:                   # the paper's: (2)-(4)
        A, B, o, trans_cache = transition_forward(params, cfg, z)
        mu_hat, Sigma_hat, z_hat, roll_cache = linear_rollout_forward(
            A, B, o, mu[:, 0], std * std, z, u, noise["w"], cfg.sigma_w)
    else:                                                      # another (section 5)
        A = B = o = trans_cache = None
        mu_hat, Sigma_hat, z_hat, roll_cache = TRANSITIONS[cfg.transition].rollout_forward(
            params, cfg, z, u, noise["w"])
    out = {"mu": mu, "logvar": logvar, "z": z, "A": A, "B": B, "o": o,
           "mu_hat": mu_hat, "Sigma_hat": Sigma_hat, "z_hat": z_hat}
    predictions = DECODER_INPUTS[cfg.decoder_input].forward(out, noise)     # z_hat: (4)
    out["decoded"] = np.concatenate([z[:, None], predictions], axis=1).reshape(-1, Z)
    return out, (enc_cache, trans_cache, roll_cache, std)

def forward(params, cfg, x, u, noise):
    """Run the model (arguments as `loss_and_grads`) -> {"mu", "logvar", "z", "A", "B", "o" (None
    for section 5's transitions), "mu_hat", "Sigma_hat", "z_hat", "decoded", "logits"}."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    with _training_pass():
        out = _forward(params, cfg, x, u, noise)[0]
        out["logits"] = decoder_forward(params, cfg, out["decoded"])[0].reshape(x.shape)
    return out

def default_weights(cfg):
    """The weight of each loss term in the total: 1 for the bound's terms, lambda_1, lambda_2."""
    return {"reconstruction": 1.0, "prediction": 1.0, "kl_prior": 1.0,
            "consistency": cfg.lambda_consistency, "stability": cfg.lambda_stability}

def _loss_terms(cfg, out, nll, weight):
    """Every term's batch mean (Python floats) and the per-sample gradients of all but the
    Bernoulli ones (`decoder_nll`'s). nll (N, K+1): (5) of s_t, then s_{t+1..t+K}."""
    mu, logvar = out["mu"], out["logvar"]
    kl_prior, dkl_prior = kl_gaussian_diag(
        mu[:, 0], logvar[:, 0], np.zeros_like(mu[:, 0]), np.zeros_like(logvar[:, 0]))
    kl_cons, dkl_cons = kl_gaussian_full_diag(
        out["mu_hat"], out["Sigma_hat"], mu[:, 1:], logvar[:, 1:])   # (N, K)
    stab, dstab = np.zeros(nll.shape[0], dtype=nll.dtype), {}
    if cfg.stability != "none" and out["A"] is not None:
        for name in ("A", "B") if cfg.u_dim == cfg.z_dim else ("A",):   # (8) needs X_ii
            loss_X, dstab[name] = stability_loss(out[name], cfg.stability, cfg.gersh_eps)
            stab = stab + loss_X
    per_sample = {"reconstruction": nll[:, 0], "prediction": nll[:, 1:].sum(axis=1),
                  "kl_prior": kl_prior, "consistency": kl_cons.sum(axis=1), "stability": stab}
    terms = {name: float(np.mean(v)) for name, v in per_sample.items()}
    terms["upper"] = terms["reconstruction"] + terms["prediction"] + terms["kl_prior"]
    terms["total"] = sum(weight[name] * terms[name] for name in LOSS_TERMS)
    return terms, (dkl_prior, dkl_cons, dstab)

def loss(params, cfg, x, u, noise, weights=None):
    """The loss alone, without the backward pass: -> (total, terms), as `loss_and_grads`."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    with _training_pass():
        out = _forward(params, cfg, x, u, noise)[0]
        nll, _ = decoder_nll(params, cfg, out["decoded"], x.reshape(-1, cfg.x_dim))
    terms = _loss_terms(cfg, out, nll.reshape(x.shape[:2]), _check_weights(cfg, weights))[0]
    return terms["total"], terms

def loss_and_grads(params, cfg, x, u, noise, weights=None):
    """L = L_upper + lambda_1 L_consistency + lambda_2 L_stability, batch means, and its gradient.
    L_upper = NLL(s_t | z_t) + sum_j NLL(s_{t+j} | z^_{t+j}) + KL(Q_phi(s_t) || N(0, I)), NLL (5);
    L_consistency = sum_j KL(Q^j || Q_phi(s_{t+j})) (7); L_stability = Gersh(A_t) + Gersh(B_t) (8),
    B's term at U = Z only. x (N, K+1, D) in [0, 1], u (N, K, U), noise (`sample_noise`, held
    fixed); weights: overrides of `default_weights`. -> loss, grads (but the buffers'), terms."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    with _training_pass():
        return _loss_and_grads(params, cfg, x, u, noise, _check_weights(cfg, weights))

def _loss_and_grads(params, cfg, x, u, noise, weight):
    """`loss_and_grads` on checked inputs (`train` checks its data once, not every step)."""
    out, (enc_cache, trans_cache, roll_cache, std) = _forward(params, cfg, x, u, noise)
    N, K, Z = x.shape[0], cfg.K, cfg.z_dim
    scale = {name: weight[name] / N for name in LOSS_TERMS}   # batch mean and weights, once
    grads = {}
    # --- the decoder, forward and backward together: `decoder_nll` runs each chunk of
    # images forward and straight back, while its activations are still in cache ----------
    dnll = np.empty((N, K + 1), dtype=x.dtype)       # d loss / d (each image's term (5))
    dnll[:, 0], dnll[:, 1:] = scale["reconstruction"], scale["prediction"]
    nll, dz_all = decoder_nll(params, cfg, out["decoded"], x.reshape(-1, cfg.x_dim),
                              dnll.ravel(), grads)
    terms, (dkl_prior, dkl_cons, dstab) = _loss_terms(cfg, out, nll.reshape(N, K + 1), weight)

    # --- backward through the KLs, the rollout, the transition and the encoder --------
    dz_all = dz_all.reshape(N, K + 1, Z)                        # z_t, then the K predictions
    dmu_prior, dlogvar_prior = (scale["kl_prior"] * g for g in dkl_prior[:2])           # (6)
    dmu_hat, dSigma_hat, dmu_next, dlogvar_next = (scale["consistency"] * g
                                                   for g in dkl_cons)                   # (7)
    dmu_hat, dSigma_hat, dz_hat = DECODER_INPUTS[cfg.decoder_input].backward(
        dz_all[:, 1:], dmu_hat, dSigma_hat, out, noise)       # the predictions' into (2)-(4)
    if TRANSITIONS[cfg.transition] is None:
        dA, dB, do, dmu_rollout, dvar_rollout, dz_rollout = linear_rollout_backward(
            dmu_hat, dSigma_hat, dz_hat, roll_cache)                          # (2)-(4)
        if "A" in dstab:
            dA = dA + scale["stability"] * dstab["A"]                         # (8)
        if "B" in dstab:
            dB = dB + scale["stability"] * dstab["B"]
        dz_transition = transition_backward(dA, dB, do, trans_cache, cfg, grads)
    else:
        dz_rollout = TRANSITIONS[cfg.transition].rollout_backward(
            dmu_hat, dSigma_hat, dz_hat, roll_cache, cfg, grads)
        dz_transition = dmu_rollout = dvar_rollout = 0

    # z_t feeds the decoder, the sampled rollout (4) and the transition network; mu_t and
    # logvar_t feed z_t (1), the prior KL (6) and the rollout's start (2), (3). Summed here:
    # by (1) dz/dlogvar = eps std / 2, by Sigma^0 = diag(exp(logvar)) of (3) dvar/dlogvar = std^2.
    dz = dz_all[:, 0] + dz_rollout + (0 if dz_transition is None else dz_transition)
    dmu = np.concatenate([(dz + dmu_prior + dmu_rollout)[:, None], dmu_next], axis=1)
    dlogvar_t = dlogvar_prior + dz * noise["eps"] * std * 0.5 + dvar_rollout * std * std
    dlogvar = np.concatenate([dlogvar_t[:, None], dlogvar_next], axis=1)   # (N, K+1, Z)
    encoder_backward(dmu.reshape(N * (K + 1), Z), dlogvar.reshape(N * (K + 1), Z),
                     enc_cache, cfg, grads)
    return terms["total"], {name: grads[name].reshape(params[name].shape)
                            for name in params if not is_buffer(name)}, terms


# === 5. Extension points ===============================================================
#
# The laboratory's options (lab/variants.py) are entries of these tables, keyed by a Config
# field's value; the paper's is each first entry (TRANSITIONS' second: Global E2C), the others
# come with `import lab.variants`. An entry is called where its table is looked up above; its
# .check(cfg), if any, refuses a Config it does not fit; a student's plugs in (docs/teaching.md).
#   TRANSITIONS cfg.transition: None (the paper's linear rollout (2)-(4)), or another rollout
#   ENCODERS cfg.encoder: None, or layers before the dense stack; A_FORMS cfg.A_form: A_t
#   NORMALISERS cfg.norm: None, or a layer before each hidden ReLU; BUFFERS: its untrained
#       parameters, which its after_step(params, training_notes()) sets after each step
#   INITIALISERS cfg.weight_init: (name, shape, std, rng, params drawn so far) -> an array
#   DECODER_INPUTS cfg.decoder_input: the K latents decoded; backward -> (dmu, dSigma, dz_hat)

TRANSITIONS = {"locally_linear": None, "global": None}
ENCODERS = {"mlp": None}
NORMALISERS = {"none": None}
INITIALISERS = {"he": lambda name, shape, std, rng, params: rng.standard_normal(shape) * std}
A_FORMS = {"full": SimpleNamespace(
    heads=lambda Z: {"A": Z * Z}, matrix=lambda heads, N, Z: heads["A"].reshape(N, Z, Z),
    backward=lambda dA, heads: {"A": dA.reshape(dA.shape[0], -1)},
    start=lambda Z: {"trans.A.b": np.eye(Z).ravel()})}
DECODER_INPUTS = {"sample": SimpleNamespace(
    forward=lambda out, noise: out["z_hat"],
    backward=lambda dz_pred, dmu_hat, dSigma_hat, out, noise: (dmu_hat, dSigma_hat, dz_pred))}
BUFFERS = set()
_NOTES = contextvars.ContextVar("mse2c_training_notes", default=None)

def is_buffer(name):
    """Whether params[name] is a buffer (its name ends in one of BUFFERS): no gradient trains it."""
    return name.endswith(tuple(BUFFERS))

def training_notes():
    """In a training pass (`loss_and_grads`, `loss`, `forward`, `train`'s steps), the dict a
    normaliser notes the batch in; None in evaluation."""
    return _NOTES.get()

@contextlib.contextmanager
def _training_pass():
    token = _NOTES.set({})
    try:
        yield _NOTES.get()
    finally:
        _NOTES.reset(token)


# === 6. Gradient check =================================================================

def check_gradients(f, params, grads, h=1e-5, keys=None):
    """Centred differences in float64 against the analytic grads. f: params -> the loss (or
    (total, terms)); params: float64, perturbed in place and restored; keys: default all but
    buffers. -> {key: max |g - n| / max(max |g|, max |n|)}, scaled by the tensor's largest
    gradient, or 0 where all lie within the round-off 16 eps |f| / h (a gradient that vanishes)."""
    h, keys = _as_float("h", h), [k for k in params if not is_buffer(k)] if keys is None else keys
    if isinstance(keys, str) or not set(keys) <= set(params) & set(grads):
        raise ValueError(f"keys: expected a list of names in params and grads, got {keys!r}")
    value = lambda: (lambda out: out[0] if isinstance(out, tuple) else out)(f(params))  # noqa: E731
    errors = {}
    for key in keys:
        p, analytic = params[key], np.asarray(grads[key], dtype=np.float64)
        if p.dtype != np.float64 or analytic.shape != p.shape:
            raise ValueError(f"params[{key!r}], grads[{key!r}]: expected float64 parameters "
                             f"(Config(dtype='float64')) and a gradient of the same shape, got "
                             f"{p.dtype} {p.shape} and {analytic.shape}")
        numeric, size = np.empty(p.shape), 0.0
        for index in np.ndindex(p.shape):
            old = p[index]
            p[index] = old + h
            up = value()
            p[index] = old - h
            down = value()
            p[index] = old
            numeric[index] = (up - down) / (2 * h)
            size = max(size, abs(up), abs(down))
        scale = max(np.max(np.abs(analytic)), np.max(np.abs(numeric)))
        errors[key] = (0.0 if scale <= 16 * np.finfo(np.float64).eps * size / h else
                       float(np.max(np.abs(analytic - numeric)) / scale))
    return errors

def check_gradients_by_term(params, cfg, x, u, noise, h=1e-5, keys=None):
    """`check_gradients` of each loss term alone (its weight 1, the others 0), so that a large
    term hides no small one's wrong gradient. -> {term: {key: error}}."""
    errors = {}
    for term in LOSS_TERMS:
        alone = {name: float(name == term) for name in LOSS_TERMS}
        grads = loss_and_grads(params, cfg, x, u, noise, alone)[1]
        errors[term] = check_gradients(lambda p: loss(p, cfg, x, u, noise, alone), params,
                                       grads, h, keys)
    return errors


# === 7. Optimiser ======================================================================

def adam_init(params):
    """Adam's state for params: a step count t per parameter and moments m, v, all zero."""
    return {"t": {name: 0 for name in params},
            "m": {name: np.zeros_like(p) for name, p in params.items()},
            "v": {name: np.zeros_like(p) for name, p in params.items()}}

def adam_step(params, grads, state, lr=1e-3, beta1=0.9, beta2=0.999, eps=1e-8):
    """One step of Adam (Kingma and Ba, 2015), in place: m = b1 m + (1 - b1) g, v = b2 v +
    (1 - b2) g^2, p -= lr m^ / (sqrt(v^) + eps), m^ = m / (1 - b1^t), v^ = v / (1 - b2^t). A
    parameter missing from grads keeps value, moments and t (PyTorch's for a .grad of None): one
    held still (`freeze_transition`) is released at t = 1, its first steps of size lr."""
    lr, eps, beta1, beta2 = _check_adam_args(params, grads, state, lr, beta1, beta2, eps)
    for name, g in grads.items():
        m, v = state["m"][name], state["v"][name]
        t = state["t"][name] = state["t"][name] + 1
        m_scale, v_scale = 1.0 - beta1 ** t, 1.0 - beta2 ** t
        m *= beta1
        m += (1.0 - beta1) * g
        v *= beta2
        v += (1.0 - beta2) * g * g
        params[name] -= m / (np.sqrt(v / v_scale) + eps) * (lr / m_scale)


# === 8. Training =======================================================================
#
# One loop: draw a batch, loss_and_grads, check, (weight decay, clip), adam_step, log; all a
# run needs to go on is one TrainState, which a checkpoint holds whole.

SCHEDULES = ("constant", "cosine", "step")

@dataclass(frozen=True)
class TrainSettings:
    """A training run's knobs besides the Config and the steps (docs/training.md)."""
    batch: int = 128                    # windows of K + 1 frames per step
    lr: float = 1e-3                    # Adam's learning rate at its peak
    schedule: str = "cosine"            # "constant"; "cosine" to lr_final; "step" halves each 3rd
    lr_final: float = 1e-5              # where "cosine" ends
    warmup: int = 0                     # steps of linear warm-up from 0 to lr
    weight_decay: float = 0.0           # L2 added to the gradient, as PyTorch's Adam does
    clip_norm: float = 0.0              # clip the global gradient norm to this; 0: off
    freeze_transition: int = 2000       # steps the transition holds its start; not the paper's
    consistency_boost: float = 1.0      # lambda_1 x this in the freeze (consistency_factor)
    eval_every: int = 1000              # steps between test-set evaluations (0: none)

    def __post_init__(self):
        _check_settings_fields(self)

def learning_rate(settings, steps, step):
    """The learning rate of step `step` (1-based) of a run of `steps` steps."""
    lr, warmup = settings.lr, settings.warmup
    if warmup and step <= warmup:
        return lr * step / warmup
    if settings.schedule == "cosine":
        done = (step - warmup) / max(1, steps - warmup)
        return settings.lr_final + 0.5 * (lr - settings.lr_final) * (1 + math.cos(math.pi * done))
    if settings.schedule == "step":
        return lr * 0.5 ** min(2, 3 * (step - 1) // steps)
    return lr

def consistency_factor(settings, step):
    """lambda_1's factor at step `step` (1-based): consistency_boost up to the freeze's end,
    then linearly down to 1 over a quarter of its length (1 throughout at the default boost)."""
    boost, freeze = settings.consistency_boost, settings.freeze_transition
    return boost + (1.0 - boost) * min(1.0, max(0, step - freeze) / max(1, freeze // 4))

@dataclass
class TrainState:
    """Everything a run needs to go on, bit for bit: curves, per step, each term, "lr",
    "grad_norm"; evals, per evaluation, "step", EVAL_NAMES, the map's "unfolded", "affine_r2"."""
    params: dict
    adam: dict
    rng: np.random.Generator
    step: int = 0
    curves: dict = field(default_factory=dict)
    evals: dict = field(default_factory=dict)
    diverged: str | None = None

def new_state(cfg, rng):
    """A fresh TrainState: parameters drawn from rng, Adam at zero."""
    return TrainState(params=(params := init_params(cfg, rng)), adam=adam_init(params), rng=rng)

def draw_batch(x, u, K, batch, rng):
    """`batch` windows of K + 1 frames, uniform over trajectories and start offsets.
    x (N, T+1, D), u (N, T, U) -> x (batch, K+1, D), u (batch, K, U)."""
    starts = rng.integers(x.shape[1] - K, size=batch)
    rows = rng.integers(x.shape[0], size=batch)[:, None]
    frames = starts[:, None] + np.arange(K + 1)
    return x[rows, frames], u[rows, frames[:, :-1]]

def _first_non_finite(terms, grads, dtype):
    """-> the gradient norm and what is not finite in a step (a term, a gradient, Adam's g^2)."""
    norm = math.sqrt(sum(float(np.vdot(g, g)) if g.dtype == np.float64 else
                         float(np.sum(np.square(g, dtype=np.float64))) for g in grads.values()))
    problems = [f"the {name} term is {terms[name]}" for name in LOSS_TERMS + ("total",)
                if not math.isfinite(terms[name])]
    problems += [f"the gradient of {name} has {np.sum(~np.isfinite(g))} non-finite entries"
                 for name, g in grads.items()
                 if not math.isfinite(norm) and not np.all(np.isfinite(g))]
    if not norm < math.sqrt(np.finfo(dtype).max):
        problems.append(f"the gradient norm {norm:.3g} overflows {dtype} when squared")
    return norm, (problems or [None])[0]

def train(cfg, data, steps, rng=None, settings=None, *, state=None, eval_data=None,
          verbose=True, callback=None, checkpoint=None, checkpoint_every=1000, info=None):
    """Train `cfg` for `steps` steps in all on data (a planar.Dataset, or a split x (N, T+1, D),
    u (N, T, U), T >= K), from rng (a Generator) or from state (a TrainState of `load`);
    eval_data: scored every eval_every steps; callback(state, terms) after each step; checkpoint:
    a path written every checkpoint_every steps and at the end, with info ("seconds": the time
    trained so far). A step whose loss or gradient is not finite, or whose covariance (3) is not
    positive definite, is not applied: the run stops, `state.diverged` naming the step and term."""
    settings = TrainSettings() if settings is None else settings
    steps, checkpoint_every, x, u = _check_train_args(cfg, steps, rng, settings, state, data,
                                                      eval_data, checkpoint, checkpoint_every)
    state = new_state(cfg, rng) if state is None else state
    _check_params(state.params, cfg, finite=True)
    params, adam, norm = state.params, state.adam, NORMALISERS[cfg.norm]
    weight = default_weights(cfg)
    first_step, started, earlier = state.step, time.perf_counter(), (info or {}).get("seconds", 0.0)
    last_line, recent, evaluating = started, [], 0.0
    if verbose and state.step < steps <= settings.freeze_transition:
        print(f"the transition holds its start for all {steps} steps (freeze_transition = "
              f"{settings.freeze_transition}): this run does not train it", flush=True)
    while state.step < steps and state.diverged is None:
        step = state.step + 1
        lr = learning_rate(settings, steps, step)
        weight["consistency"] = cfg.lambda_consistency * consistency_factor(settings, step)
        xb, ub = draw_batch(x, u, cfg.K, settings.batch, state.rng)
        noise = sample_noise(cfg, settings.batch, state.rng)
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"), \
                    _training_pass() as notes:
                _, grads, terms = _loss_and_grads(params, cfg, xb, ub, noise, weight)
                if step <= settings.freeze_transition:   # the transition keeps its start:
                    grads = {name: g for name, g in grads.items()       # Adam leaves it be
                             if not name.startswith("trans.")}
                for name, g in grads.items() if settings.weight_decay else ():
                    g += settings.weight_decay * params[name]
                grad_norm, problem = _first_non_finite(terms, grads, cfg.dtype)
        except DivergenceError as error:
            problem = str(error)
        if problem is not None:
            state.diverged = f"step {step}: {problem}"
            if verbose:
                print(f"diverged at {state.diverged}; the parameters of step {step - 1} are kept",
                      flush=True)
        else:
            if settings.clip_norm and grad_norm > settings.clip_norm:
                for g in grads.values():
                    g *= settings.clip_norm / grad_norm
            adam_step(params, grads, adam, lr=lr)
            if norm is not None:
                norm.after_step(params, notes)
            state.step = step
            for name, value in list(terms.items()) + [("lr", lr), ("grad_norm", grad_norm)]:
                state.curves.setdefault(name, []).append(value)
            if eval_data is not None and settings.eval_every and (
                    step % settings.eval_every == 0 or step == steps):
                began = time.perf_counter()          # not counted in the examples per second
                for name, value in {"step": step, **_quick_eval(params, cfg, eval_data)}.items():
                    state.evals.setdefault(name, []).append(value)
                evaluating += time.perf_counter() - began
            if callback is not None:
                callback(state, terms)
            recent.append(terms)
        now = time.perf_counter()
        if verbose and recent and not state.diverged and (now - last_line > 5 or step == steps):
            short = zip(LOSS_TERMS + ("total",), ("rec", "pred", "kl", "cons", "stab", "total"))
            means = "  ".join(f"{s} {np.mean([t[k] for t in recent]):.2f}" for k, s in short)
            rate = len(recent) * settings.batch / (now - last_line - evaluating)
            left = time.gmtime((steps - step) * (now - started) / (step - first_step))
            print(f"step {step:>6}/{steps}  {means}  |  {rate:6.0f} ex/s  "
                  f"{time.strftime('%H:%M:%S', left)} left", flush=True)
            last_line, recent, evaluating = now, [], 0.0
        if checkpoint is not None and (step % checkpoint_every == 0 or step == steps
                                       or state.diverged is not None):
            if info is not None:
                info["seconds"] = earlier + time.perf_counter() - started
            save(checkpoint, cfg, state, settings, steps, info)
    return state

# --- checkpoints: one .npz of plain arrays, read with allow_pickle=False: "param/<name>",
# "adam_m/<name>", "adam_v/<name>", "curve/<name>", "eval/<name>", and "meta", a JSON string
# of the rest (Config, TrainSettings, step counts, generator state, divergence, info).

CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "mse2c-checkpoint", 2

class CheckpointError(ValueError):
    """A file that is not a complete, intact mse2c checkpoint; the message names it."""

Checkpoint = collections.namedtuple("Checkpoint", "cfg state settings steps info")  # `load`'s

def save(path, cfg, state, settings=None, steps=None, info=None):
    """Write cfg, the TrainState, settings and planned steps to path (.npz), atomically."""
    settings = TrainSettings() if settings is None else settings
    if not isinstance(state.rng.bit_generator, np.random.PCG64):
        raise ValueError("state.rng: a checkpoint keeps a PCG64 generator's state (default_rng)")
    meta = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": dataclasses.asdict(cfg), "settings": dataclasses.asdict(settings),
            "steps": state.step if steps is None else int(steps), "step": state.step,
            "adam_t": state.adam["t"], "rng": state.rng.bit_generator.state,
            "diverged": state.diverged, "info": {} if info is None else info}
    arrays = {"meta": np.array(json.dumps(meta))}
    for prefix, group in (("param", state.params), ("adam_m", state.adam["m"]),
                          ("adam_v", state.adam["v"])):
        arrays.update({f"{prefix}/{name}": value for name, value in group.items()})
    for prefix, group in (("curve", state.curves), ("eval", state.evals)):
        arrays.update({f"{prefix}/{name}": np.asarray(values, dtype=np.float64)
                       for name, values in group.items()})
    planar.write_atomically(path, lambda f: np.savez(f, **arrays))

def load(path):
    """Read a checkpoint of `save` -> Checkpoint, which trains on bit for bit. A missing, damaged
    or foreign file, or one whose model needs lab/variants.py, raises CheckpointError."""
    path = Path(path)
    try:
        if path.is_dir():
            raise ValueError("it is a folder, not a checkpoint file (train writes "
                             "<folder>/checkpoint.npz)")
        if path.exists() and not zipfile.is_zipfile(path):   # NumPy would suggest pickles
            raise ValueError("it is not a .npz archive")
        with np.load(path, allow_pickle=False) as f:
            groups = {"meta": {"": f["meta"]}}
            for name in f.files:
                prefix, _, key = name.partition("/")
                groups.setdefault(prefix, {})[key] = f[name]
        meta = json.loads(str(groups.pop("meta")[""]))
        if (meta.get("format"), meta.get("version")) != (CHECKPOINT_FORMAT, CHECKPOINT_VERSION):
            raise ValueError(f"format {meta.get('format')!r} version {meta.get('version')!r}, this "
                             f"mse2c reads {CHECKPOINT_VERSION}: delete it to train it again")
        cfg, settings = Config(**meta["config"]), TrainSettings(**meta["settings"])
        step, counts = int(meta["step"]), meta["adam_t"]
        for prefix in ("param", "adam_m", "adam_v"):
            _check_params(groups.get(prefix), cfg, name=f"its {prefix} arrays")
        curves = {k: v.tolist() for k, v in groups.get("curve", {}).items()}
        bad = [n for n, t in (counts.items() if isinstance(counts, dict) else ())
               if type(t) is not int or not 0 <= t <= step]
        if bad or set(counts) != set(groups["param"]) or {len(v) for v in curves.values()} - {step}:
            raise ValueError(f"its curves or adam_t: expected one value per step, a step count "
                             f"in [0, {step}] per parameter, got adam_t {bad[:1] or counts!r:.50}")
        rng = np.random.Generator(getattr(np.random, meta["rng"]["bit_generator"])())
        rng.bit_generator.state = meta["rng"]
        state = TrainState(params=groups["param"], rng=rng, step=step, curves=curves,
                           adam={"t": counts, "m": groups["adam_m"], "v": groups["adam_v"]},
                           evals={k: v.tolist() for k, v in groups.get("eval", {}).items()},
                           diverged=meta["diverged"])
        return Checkpoint(cfg, state, settings, int(meta["steps"]), meta["info"])
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as error:          # a damaged file can fail in any of NumPy's, zipfile's
        raise CheckpointError(f"{path}: not a readable mse2c checkpoint "   # or json's ways
                              f"({type(error).__name__}: {error})") from None


# === 9. Evaluation =====================================================================
#
# Every metric encodes a frame to its mean, mu_phi(s_t), and follows the transition's mean,
# a deterministic function of the parameters; beside them, the paper's two metrics as the
# public code measures them, from a sample z_t of a fixed seed.

PUBLIC_EVAL_SEED = 0
EVAL_NAMES = ("state_loss", "next_state_loss", "state_loss_public", "next_state_loss_public")

def encode(params, cfg, x, chunk=2048):
    """Q_phi's mean and log-variance of every image: x (M, D) -> mu, logvar (M, Z)."""
    _check_params(params, cfg)
    x = np.asarray(x)
    _as_finite("x", x, ("M", cfg.x_dim), cfg.dtype, "pixel values", bounds=(0, 1))
    parts = [encoder_forward(params, cfg, x[i:i + chunk])[:2] for i in range(0, len(x), chunk)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

def mean_step(params, cfg, z, u, at=None):
    """Q^1's mean (2): z (N, Z), u (N, U) -> A_t z + B_t u + o_t (N, Z), the transition taken at
    `at` (default z; the public code's protocol: at z_t); section 5's transitions: f(at, u)."""
    at = z if at is None else at
    if TRANSITIONS[cfg.transition] is not None:
        return TRANSITIONS[cfg.transition].step(params, cfg, at, u)
    A, B, o, _ = transition_forward(params, cfg, at)
    return _matvec(A, z) + _matvec(B, u) + o                              # (2), j = 1

def predict_means(params, cfg, z, u, hold=True):
    """The mean rollout from z (N, Z) under u (N, J, U) -> (N, J, Z), the transition held at z
    (hold=True, as (2)) or re-evaluated at each mean (a controller's); runaways quietly inf."""
    _check_params(params, cfg)
    z = _as_finite("z", z, ("N", cfg.z_dim), cfg.dtype)
    u = _as_finite("u", u, (z.shape[0], "J", cfg.u_dim), cfg.dtype)
    start, means = (z if hold and TRANSITIONS[cfg.transition] is None else None), []
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(u.shape[1]):
            z = mean_step(params, cfg, z, u[:, j], at=start)
            means.append(z)
    return np.stack(means, axis=1)

def _nll(params, cfg, z, x):
    """Term (5) of each x (M, D) decoded from z (M, Z) -> (M,); inf where z is not finite."""
    with np.errstate(invalid="ignore", over="ignore"):
        nll = decoder_nll(params, cfg, np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0), x)[0]
    nll[~np.all(np.isfinite(z), axis=1) | ~np.isfinite(nll)] = np.inf
    return nll

def _mean_std(values, axis=None):
    """{"mean", "std"} over test samples, float64; both inf where a sample is (a runaway)."""
    values = np.asarray(values, dtype=np.float64)
    finite = np.all(np.isfinite(values), axis=axis)
    with np.errstate(over="ignore", invalid="ignore"):     # inf samples, huge losses: inf
        mean, std = values.mean(axis=axis), values.std(axis=axis)
    return {"mean": np.where(finite, mean, np.inf).tolist(),
            "std": np.where(finite & ~np.isnan(std), std, np.inf).tolist()}

def evaluate(params, cfg, data, horizon=10):
    """The paper's two metrics and the j-step loss, nats per image, on a split x (N, T+1, D),
    u (N, T, U): state loss -log P(s_t | mu_phi(s_t)), next state loss -log P(s_{t+1} | mu^1);
    j-step, j <= horizon: j steps of the mean from s_0, held ("held", (2)) or re-evaluated.
    "_public", as the public code measures: the state loss at z_t of (1) (eps of PUBLIC_EVAL_SEED),
    the next at A_t mu + B_t a + o_t, A_t at z_t. -> {name: {"mean", "std"} over test samples}."""
    _check_params(params, cfg)
    x, u = _check_split("data", data, cfg)
    N, T, D, Z = x.shape[0], x.shape[1] - 1, cfg.x_dim, cfg.z_dim
    mu, logvar = (m.reshape(N, T + 1, Z) for m in encode(params, cfg, x.reshape(-1, D)))
    mu_t, s_t, s_next = mu[:, :T].reshape(-1, Z), x[:, :T].reshape(-1, D), x[:, 1:].reshape(-1, D)
    u_t = u.reshape(N * T, -1)
    one_step = predict_means(params, cfg, mu_t, u_t[:, None])[:, 0]
    eps = np.random.default_rng(PUBLIC_EVAL_SEED).standard_normal(mu_t.shape, dtype=mu_t.dtype)
    z_t = mu_t + np.exp(0.5 * logvar[:, :T].reshape(-1, Z)) * eps                 # (1)
    with np.errstate(invalid="ignore", over="ignore"):
        public_step = mean_step(params, cfg, mu_t, u_t, at=z_t)   # from mu_t, at z_t
    result = {"state_loss": _mean_std(_nll(params, cfg, mu_t, s_t)),
              "next_state_loss": _mean_std(_nll(params, cfg, one_step, s_next)),
              "state_loss_public": _mean_std(_nll(params, cfg, z_t, s_t)),
              "next_state_loss_public": _mean_std(_nll(params, cfg, public_step, s_next))}
    J = min(horizon, T)
    for hold, name in ((True, "jstep_held"), (False, "jstep_reevaluated")):
        means = predict_means(params, cfg, mu[:, 0], u[:, :J], hold=hold)
        nll = _nll(params, cfg, means.reshape(N * J, -1), x[:, 1:J + 1].reshape(-1, D))
        result[name] = _mean_std(nll.reshape(N, J), axis=0)
    return result

def _quick_eval(params, cfg, data, n=300):
    """EVAL_NAMES on the first n trajectories and, on Planar at Z = 2, the map's quality."""
    metrics = evaluate(params, cfg, SimpleNamespace(x=data.x[:n], u=data.u[:n]), horizon=1)
    planar_2d = cfg.z_dim == 2 and planar.side_of(cfg.x_dim) is not None
    quality = planar.map_quality(*latent_map(params, cfg)) if planar_2d else {}
    return {**{name: metrics[name]["mean"] for name in EVAL_NAMES}, **quality}

def latent_map(params, cfg):
    """The paper's Fig 2: every valid Planar position's mean -> pos (M, 2) int, mu (M, Z)."""
    _check_params(params, cfg)
    pos = planar.valid_positions()
    images = planar.render(pos, cfg.dtype, planar.side_of(cfg.x_dim)).reshape(len(pos), -1)
    return pos, encode(params, cfg, images)[0]


# === 10. Argument checks ===============================================================
#
# Bad input raises a ValueError naming the argument, what was expected and what was given;
# apart, so that the maths above reads without them.

def _check_config_fields(cfg):
    """Config's fields, checked and cast (to int, Python float, tuple); lambda_1's None resolved."""
    extensions = {"transition": TRANSITIONS, "encoder": ENCODERS, "A_form": A_FORMS,
                  "decoder_input": DECODER_INPUTS, "norm": NORMALISERS, "weight_init": INITIALISERS}
    for name, allowed in {"decoder": DECODERS, "stability": STABILITIES, "dtype": DTYPES,
                          "transition_init": TRANSITION_INITS, **extensions}.items():
        if (value := getattr(cfg, name)) not in allowed:
            lab = ("; the laboratory's options are there after `import lab.variants`"
                   if name in extensions else "")
            raise ValueError(f"{name}: expected one of {tuple(allowed)}, got {value!r}{lab}")
    if cfg.lambda_consistency is None:
        object.__setattr__(cfg, "lambda_consistency",
                           LAMBDA_CONSISTENCY_K1 if cfg.K == 1 else LAMBDA_CONSISTENCY)
    for name in ("K", "z_dim", "u_dim", "x_dim") + ("decode_chunk",) * (cfg.decode_chunk
                                                                        is not None):
        object.__setattr__(cfg, name, _as_int(name, getattr(cfg, name)))
    for name in ("encoder_hidden", "decoder_hidden", "transition_hidden", "conv_channels",
                 "deconv_channels"):
        value = getattr(cfg, name)
        if not isinstance(value, (tuple, list)) or not all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0
                for v in value):
            raise ValueError(f"{name}: expected a tuple of positive ints, got {value!r}")
        object.__setattr__(cfg, name, tuple(int(v) for v in value))
    for name in ("sigma_w", "gersh_eps", "B_init", "lambda_consistency", "lambda_stability"):
        object.__setattr__(cfg, name, _as_float(name, getattr(cfg, name), name not in
                                                ("sigma_w", "gersh_eps")))
    for name, needed in (("transition_hidden", cfg.transition != "global"),
                         ("deconv_channels", cfg.decoder == "deconv")):
        if needed and not getattr(cfg, name):
            raise ValueError(f"{name}: expected at least one width for transition="
                             f"{cfg.transition!r}, decoder={cfg.decoder!r}, got ()")
    if cfg.decoder == "deconv":
        _map_side(cfg.x_dim, len(cfg.deconv_channels), "decoder='deconv'")
    for name, table in extensions.items():
        getattr(table[getattr(cfg, name)], "check", lambda cfg: None)(cfg)

def _check_settings_fields(settings):
    """TrainSettings' fields, each checked and cast (lr_final > 0 too: Adam needs lr > 0)."""
    if settings.schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {SCHEDULES}, got {settings.schedule!r}")
    for name in ("batch", "warmup", "freeze_transition", "eval_every"):
        object.__setattr__(settings, name, _as_int(name, getattr(settings, name), name != "batch"))
    for name in ("lr", "lr_final", "weight_decay", "clip_norm", "consistency_boost"):
        object.__setattr__(settings, name, _as_float(name, getattr(settings, name),
                                                     name in ("weight_decay", "clip_norm")))

def _as_int(name, value, zero_ok=False):
    """value as a Python int, positive (or, with zero_ok, non-negative), or a ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1 - zero_ok:
        raise ValueError(f"{name}: expected a {'non-negative' if zero_ok else 'positive'} int, "
                         f"got {value!r}")
    return int(value)

def _as_float(name, value, zero_ok=False):
    """A positive (or non-negative) finite number as a Python float (a float64 promotes float32)."""
    if isinstance(value, bool) or not (isinstance(value, (int, float, np.integer, np.floating))
                                       and math.isfinite(value)
                                       and (value >= 0 if zero_ok else value > 0)):
        raise ValueError(f"{name}: expected a {'non-negative' if zero_ok else 'positive'} "
                         f"finite number, got {value!r}")
    return float(value)

def _check_types(**given):
    """Each argument of its kind (cfg a Config, rng a Generator, settings a TrainSettings)."""
    kinds = {"cfg": (Config, "a mse2c.Config"), "rng": (np.random.Generator, "a numpy Generator"),
             "settings": (TrainSettings, "a mse2c.TrainSettings")}
    for name, value in given.items():
        if not isinstance(value, kinds[name][0]):
            raise ValueError(f"{name}: expected {kinds[name][1]}, got {type(value).__name__}")

def _as_finite(name, value, shape, dtype, what="values", bounds=None):
    """value as a finite array of dtype (within bounds), or a ValueError naming it; min and max
    are NaN or infinite exactly when an entry is (checked after the cast: float32 overflows)."""
    expected = "(" + ", ".join(str(s) for s in shape) + ")"
    try:
        arr = np.asarray(value)
    except ValueError as error:                  # ragged nested lists
        raise ValueError(f"{name}: expected an array of shape {expected}, got {error}") from None
    if arr.ndim != len(shape) or any(not isinstance(s, str) and s != a
                                     for s, a in zip(shape, arr.shape)) or arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty array of shape {expected}, got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
            or arr.dtype == bool):
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    cast = arr.astype(dtype, copy=False)
    low, high = cast.min(), cast.max()
    if not (np.isfinite(low) and np.isfinite(high)):
        where = f" as {dtype}" if np.all(np.isfinite(arr)) else ""
        raise ValueError(f"{name}: expected finite values, got {np.sum(~np.isfinite(cast))} "
                         f"non-finite entries{where}")
    if bounds is not None and not (bounds[0] <= low and high <= bounds[1]):
        raise ValueError(f"{name}: expected {what} in [{bounds[0]}, {bounds[1]}], got range "
                         f"[{low}, {high}]")
    return cast

def _check_params(params, cfg, finite=False, name="params"):
    """params: init_params(cfg)'s dict (names, shapes, cfg.dtype), finite if asked; a Config,
    TrainState or Checkpoint in its place is named."""
    if isinstance(params, Config):
        raise ValueError(f"{name}: expected the parameter dict, got a Config: the arguments "
                         "are (params, cfg, ...)")
    _check_types(cfg=cfg)
    specs, kind = param_specs(cfg), type(params).__name__
    if not isinstance(params, dict) or set(params) != set(specs):
        hint = {"TrainState": " (give state.params)", "Checkpoint": " (give ckpt.state.params)",
                "dict": " {}: another Config's parameters?"}.get(kind, "")
        raise ValueError(f"{name}: expected the dict of init_params(cfg), keys {sorted(specs)}, "
                         f"got {kind}{hint.format(sorted(params) if kind == 'dict' else '')}")
    for key, (shape, _) in specs.items():
        p = params[key]
        if not isinstance(p, np.ndarray) or p.shape != shape or p.dtype != np.dtype(cfg.dtype):
            got = (p.shape, p.dtype) if isinstance(p, np.ndarray) else type(p).__name__
            raise ValueError(f"{name}[{key!r}]: expected an array of shape {shape} and dtype "
                             f"{cfg.dtype} (cfg's), got {got}: another Config's parameters?")
        if finite and not np.all(np.isfinite(p)):
            raise ValueError(f"{name}[{key!r}]: expected finite values, got "
                             f"{np.sum(~np.isfinite(p))} non-finite entries")

def _check_split(name, data, cfg, least_T=1):
    """A split x (N, T+1, D) in [0, 1], u (N, T, U), T >= least_T (planar's data.test) -> x, u."""
    if hasattr(data, "train"):
        raise ValueError(f"{name}: expected one split, such as data.test, got a whole data set "
                         f"({type(data).__name__}): give the split to score")
    if not (hasattr(data, "x") and hasattr(data, "u")):
        raise ValueError(f"{name}: expected a split with x (N, T+1, {cfg.x_dim}) and u (N, T, "
                         f"{cfg.u_dim}), such as data.test, got {type(data).__name__}")
    x = _as_finite(f"{name}.x", data.x, ("N", "T+1", cfg.x_dim), cfg.dtype, "pixel values", (0, 1))
    if x.shape[1] < least_T + 1:
        raise ValueError(f"{name}.x: expected trajectories of at least {least_T + 1} frames "
                         f"(T >= {least_T}), got {x.shape[1]}")
    return x, _as_finite(f"{name}.u", data.u, (x.shape[0], x.shape[1] - 1, cfg.u_dim), cfg.dtype)

def _check_inputs(params, cfg, x, u, noise):
    """Validate everything a forward pass takes; returns x, u, noise cast to cfg.dtype."""
    _check_params(params, cfg, finite=True)
    x = _as_finite("x", x, ("N", cfg.K + 1, cfg.x_dim), cfg.dtype, "pixel values", bounds=(0, 1))
    N, K = x.shape[0], cfg.K
    u = _as_finite("u", u, (N, K, cfg.u_dim), cfg.dtype)
    if not isinstance(noise, dict) or set(noise) != {"eps", "w"}:
        got = sorted(noise) if isinstance(noise, dict) else type(noise).__name__
        raise ValueError(f"noise: expected a dict with keys ['eps', 'w'] (sample_noise), got {got}")
    return x, u, {"eps": _as_finite("noise['eps']", noise["eps"], (N, cfg.z_dim), cfg.dtype),
                  "w": _as_finite("noise['w']", noise["w"], (N, K, cfg.z_dim), cfg.dtype)}

def _check_weights(cfg, weights):
    """`default_weights(cfg)` with the caller's, None or {term: non-negative float}."""
    if weights is not None and not isinstance(weights, dict):
        raise ValueError(f"weights: expected a dict of term -> float, got {type(weights).__name__}")
    if unknown := set(weights or {}) - set(LOSS_TERMS):
        raise ValueError(f"weights: expected keys among {LOSS_TERMS}, got {sorted(unknown)}")
    return {**default_weights(cfg), **{name: _as_float(f"weights[{name!r}]", w, zero_ok=True)
                                       for name, w in (weights or {}).items()}}

def _check_adam_args(params, grads, state, lr, beta1, beta2, eps):
    """adam_step's arguments -> lr, eps, beta1, beta2 as Python floats."""
    lr, eps = _as_float("lr", lr), _as_float("eps", eps)
    for name, beta in (("beta1", beta1), ("beta2", beta2)):
        if not _as_float(name, beta, zero_ok=True) < 1:
            raise ValueError(f"{name}: expected a float in [0, 1), got {beta!r}")
    if not set(grads) <= set(params):
        raise ValueError(f"grads: expected keys among those of params, {sorted(params)}, "
                         f"got {sorted(set(grads) - set(params))} besides")
    if not (isinstance(state.get("t"), dict) and set(params) <= set(state["t"])):
        raise ValueError("state: expected adam_init(params)'s dict, with a step count t per "
                         f"parameter, got t = {state.get('t')!r:.60}")
    return lr, eps, float(beta1), float(beta2)

def _check_train_args(cfg, steps, rng, settings, state, data, eval_data, checkpoint,
                      checkpoint_every):
    """What `train` is given, its trajectories checked whole -> steps, checkpoint_every, x, u."""
    _check_types(cfg=cfg, settings=settings)
    if state is None:
        _check_types(rng=rng)
    elif rng is not None or not isinstance(state, TrainState):
        raise ValueError("state: expected a TrainState to resume (with rng=None: the state "
                         f"carries its generator), got state={type(state).__name__}, "
                         f"rng={type(rng).__name__}")
    generator = (rng if state is None else state.rng).bit_generator
    if checkpoint is not None and not isinstance(generator, np.random.PCG64):
        raise ValueError("rng: a checkpointed run needs a PCG64 generator (np.random.default_rng"
                         "), whose state a checkpoint keeps as JSON")
    if eval_data is not None:
        _check_split("eval_data", eval_data, cfg)
    return (_as_int("steps", steps), _as_int("checkpoint_every", checkpoint_every),
            *_check_split("data", getattr(data, "train", data), cfg, least_T=cfg.K))


if __name__ == "__main__":
    from lab.cli import main    # the command line lives in the laboratory, lab/
    main()
