"""mse2c: multi-step Embed to Control (ms-E2C) in plain NumPy.

A reference implementation of A. Tytarenko, *Multi-step prediction in linearized latent
state spaces for representation learning* (ms-E2C), a K-step generalisation of Embed to
Control (E2C). Every layer has a hand-written forward and backward pass; there is no
autodiff. Read it top to bottom with the paper open:

    1. Config                      the model's options, all in one dataclass
    2. Primitives                  linear, ReLU, BatchNorm, 2-D convolution and its transpose
    3. Losses                      Bernoulli NLL, Gaussian KLs, Gershgorin stability
    4. The model                   parameters, networks, the K-step rollout, loss_and_grads
    5. Gradient check              centred differences in float64, term by term
    6. Optimiser                   Adam
    7. Training                    the loop, divergence, checkpoints
    8. Evaluation                  the paper's metrics, j-step losses, the latent map
    9. Argument checks             what every public function checks of its input

Left out: GPUs. BatchNorm, the public code's, is an option (norm="batch"); plain ReLU MLPs
train without it. Beside it: `planar.py`, the world and its data; `control.py`, planning;
`lab/`, the command line.

Names: the code's x, u are the paper's images s and actions a; `mu_hat`, `Sigma_hat`,
`z_hat` hold the paper's mu^j, Sigma^j, z^_{t+j} for j = 1..K. "eps" is three things: the
standard-normal draw of (1) (noise["eps"]), the margin of (8) (`gersh_eps`) and Adam's guard.

Symbols, used in every shape comment:

    N  batch size                 K  prediction horizon (K = 1 is E2C)
    D  pixels per image (x_dim)   Z  latent size (z_dim)       U  action size (u_dim)
    M  images in one network call (N * (K + 1) for the encoder)
    C  channels, H x W  a feature map, k  kernel size; maps are stored (C, H, W, M)

The equations the backward passes undo, numbered here and in the tutorial notebook (the
paper numbers none); (5) is the Bernoulli term, `bernoulli_nll`, NLL below (many codes' BCE):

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

`A, B, o` are computed once, at the sampled z_t, and reused for every step j = 1..K; (2) and
(3) carry the encoder's Gaussian through that linear map: the exact law of (4), were `A, B, o`
constants (the global transition). With K = 1 and stability="none" the loss is E2C's, exactly.
The decoder scores s_t at z_t and s_{t+j} at z^_{t+j}, as the paper's bound has it, or with
decoder_input="mean" at Q^j's mean (mu^j of (2) if linear), as the public code does, or with
decoder_input="marginal" at a draw mu^j + L_j w_j of Q^j itself (L_j L_j^T = Sigma^j), the
other reading of (4): given z_t, (4)'s law is Q^j only where A, B, o are constants.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

import planar

# =============================================================================
# 1. Config
# =============================================================================

TRANSITIONS = ("locally_linear", "global", "nonlinear")
A_FORMS = ("full", "rank1")
ENCODERS = ("mlp", "conv")
DECODERS = ("mlp", "deconv")
DECODER_INPUTS = ("sample", "mean", "marginal")
STABILITIES = ("gershgorin", "discrete", "none")
DTYPES = ("float32", "float64")
TRANSITION_INITS = ("identity", "small")
NORMS = ("none", "batch")
WEIGHT_INITS = ("he", "orthogonal")
LOSS_TERMS = ("reconstruction", "prediction", "kl_prior", "consistency", "stability")
# lambda_1 by default: 8 per rollout step for K > 1; 40 (ms-E2C(5)'s K lambda_1) at K = 1,
# where one consistency term must hold the map's pieces against the prior KL's pull. Global
# E2C's row of Table 1 uses 100: at 40 its map tears for some seeds (docs/training.md).
LAMBDA_CONSISTENCY, LAMBDA_CONSISTENCY_K1 = 8.0, 40.0
LAMBDA_CONSISTENCY_GLOBAL = 100.0

# Every convolution halves (transposed, doubles) the side: kernel 4, stride 2, padding 1.
CONV_KERNEL, CONV_STRIDE, CONV_PADDING = 4, 2, 1


@dataclass(frozen=True)
class Config:
    """Everything that defines a model; its floats are Python floats, so float32 stays float32."""

    K: int = 5                              # prediction horizon; K = 1 (no stability) is E2C
    transition: str = "locally_linear"      # "locally_linear" (E2C), "global", "nonlinear"
    A_form: str = "full"                    # locally_linear only: "full" Z x Z, or "rank1" I + v r^T
    encoder: str = "mlp"                    # "mlp", or "conv" (stride-2 convolutions, then the MLP)
    decoder: str = "mlp"                    # "mlp", or "deconv" (linear to a map, transposed convs)
    decoder_input: str = "sample"           # what the K predictions decode: "sample", z^_{t+j}
                                            # of (4), the paper's; "mean", Q^j's, the public code's;
                                            # "marginal", a draw of Q^j: (4)'s other reading
    stability: str = "discrete"             # "discrete" (radius < 1), "gershgorin" (8), "none"
    z_dim: int = 2                          # Z
    u_dim: int = 2                          # U
    x_dim: int = 1600                       # D; conv/deconv need a square image, D = side^2
    encoder_hidden: tuple = (150, 150, 150)
    decoder_hidden: tuple = (200, 200)      # mlp decoder only
    transition_hidden: tuple = (100, 100)   # trunk of locally_linear, body of nonlinear
    norm: str = "none"                      # "batch": a BatchNorm before every hidden ReLU, the
                                            # public code's (dense networks, linear transitions)
    weight_init: str = "he"                 # "orthogonal": dense weights orthogonal, biases
                                            # uniform in +-1/sqrt(fan_in), the public code's
    conv_channels: tuple = (16, 32, 32)     # conv encoder: channels after each stride-2 conv
    deconv_channels: tuple = (32, 16, 8)    # deconv: input channels of each transposed conv
    transition_init: str = "identity"       # "identity": start at z' = z + B_init a (nonlinear:
                                            # a fixed skip); "small": A, B, o near 0, E2C's
    B_init: float = 0.15                    # latent move per unit action at the start
    sigma_w: float = 0.1                    # Sigma_W = sigma_w^2 I, the transition noise
    lambda_consistency: float | None = None  # lambda_1; None: 8, or 40 at K = 1 (E2C's code:
                                            # 0.25), resolved anew by replace(cfg, K=...)
    lambda_stability: float = 1.0           # lambda_2
    gersh_eps: float = 1e-3                 # the margin eps of (8)
    dtype: str = "float32"
    decode_chunk: int | None = None         # images per decoder pass, speed only (decoder_nll)

    def __post_init__(self):
        _check_config_fields(self)     # section 9: every field, resolving the defaults


class DivergenceError(ArithmeticError):
    """A rollout covariance (3) not positive definite; training records it as a divergence."""


def _map_side(x_dim, n_halvings, who="the model"):
    """Side of the smallest feature map after `n_halvings` stride-2 layers."""
    side = math.isqrt(x_dim)
    if side * side != x_dim or side % (2 ** n_halvings) != 0:
        raise ValueError(f"x_dim: {who} needs a square image whose side is divisible by "
                         f"2^{n_halvings}, got x_dim={x_dim}")
    return side // 2 ** n_halvings


# =============================================================================
# 2. Primitives: forward(...) -> (out, cache), backward(dout, cache) -> grads
# =============================================================================

def linear_forward(x, W, b):
    """y = x W + b.  x (M, I), W (I, O), b (O,) -> y (M, O)."""
    y = x @ W
    y += b                     # in place: y can be the step's largest array
    return y, (x, W)


def linear_backward(dy, cache, need_dx=True):
    """dy (M, O) -> dx (M, I) or None, dW (I, O), db (O,). need_dx=False skips dx where the
    input is data (the encoder's first layer): it would be the step's largest product."""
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


BN_EPS, BN_MOMENTUM = 1e-5, 0.1             # PyTorch's BatchNorm1d defaults


def batchnorm_forward(x, gamma, beta, running=None):
    """y = gamma x^ + beta, x^ = (x - m) / sqrt(v + BN_EPS), per feature: x (M, F), gamma,
    beta (F,). Training (running=None): m, v the batch's mean and (biased) variance;
    evaluation: running = (mean, var), the running statistics. -> y, cache; the cache's
    last entry, in training, is (m, v M / (M - 1)), for `update_running_statistics`."""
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


# Feature maps are stored batch last, (C, H, W, M), as cuda-convnet did: a convolution is
# one matrix product over im2col columns, and every strided slice im2col copies is a run of
# M contiguous numbers, not a row of H_out numbers at one call overhead each.

def _pad(x, padding):
    """x (C, H, W, M) -> (C, H + 2p, W + 2p, M), zero-padded: np.pad without its overhead."""
    C, H, W, M = x.shape
    xp = np.zeros((C, H + 2 * padding, W + 2 * padding, M), dtype=x.dtype)
    xp[:, padding:padding + H, padding:padding + W] = x
    return xp


def _im2col(x, k, stride, H_out, W_out):
    """Every k x k window at the given stride: x (C, H, W, M) -> (C, k, k, H_out, W_out, M)."""
    windows = sliding_window_view(x, (k, k), axis=(1, 2))[:, ::stride, ::stride]
    return np.ascontiguousarray(windows[:, :H_out, :W_out].transpose(0, 4, 5, 1, 2, 3))


def _span(i, stride, padding, n_windows, n):
    """Window r's kernel offset i sits on pixel r * stride + i - padding of an axis of n
    pixels: -> the slice (maybe empty) of the n_windows windows whose offset i is inside."""
    r0 = max(0, -((i - padding) // stride))
    r1 = min(n_windows, (n - 1 - i + padding) // stride + 1)
    return slice(r0, r1) if r0 < r1 else slice(0, 0)


def _col2im(cols, stride, padding, H, W, start):
    """The adjoint of `_im2col` of the zero-padded map: add every window back where it came
    from, dropping what falls on the padding. cols (k, k, C, h, w, M), offsets first,
    overwritten; start: a bias (C,) or 0 -> out (C, H, W, M), the unpadded map. Plainly:

        out = start; for i, j < k, r < h, c < w: out[:, r s + i - p, c s + j - p] +=
        cols[i, j, :, r, c] where that pixel is inside the map (a test holds the two equal).

    Faster: offset i puts window r on pixel r s + i - p = s (r + di) + phase_i, (di, phase_i)
    = divmod(i - p, s): one phase per offset. Stored phase by phase, an offset is one add of two
    contiguous runs, (di w + dj) M apart; windows on the padding (they would wrap) are zeroed."""
    (k, _, C, h, w, M), s = cols.shape, stride
    row_windows = [_span(i, s, padding, h, H) for i in range(k)]   # those inside
    column_windows = [_span(j, s, padding, w, W) for j in range(k)]
    for i, windows in enumerate(row_windows):                  # the rest: zeroed
        cols[i, :, :, :windows.start] = cols[i, :, :, windows.stop:] = 0
    for j, windows in enumerate(column_windows):
        cols[:, j, :, :, :windows.start] = cols[:, j, :, :, windows.stop:] = 0
    # A phase holds ceil(H / s) x ceil(W / s) pixels: zero windows pad a block to that shape.
    h_phase, w_phase = max(h, -(-H // s)), max(w, -(-W // s))
    if (h_phase, w_phase) != (h, w):
        cols = np.pad(cols, ((0, 0),) * 3 + ((0, h_phase - h), (0, w_phase - w), (0, 0)))
    # Pixel (y, x) of channel c is phases[y % s, x % s, c, y // s, x // s].
    phases = np.empty((s, s, C, h_phase, w_phase, M), dtype=cols.dtype)
    phases[...] = np.reshape(start, (-1, 1, 1, 1))
    flat, n = phases.reshape(s, s, -1), C * h_phase * w_phase * M
    for i, rows in enumerate(row_windows):
        di, phase_i = divmod(i - padding, s)           # window r lands on phase row r + di
        for j, columns in enumerate(column_windows):
            if rows.start == rows.stop or columns.start == columns.stop:
                continue                               # every window is on the padding
            dj, phase_j = divmod(j - padding, s)
            shift, run = (di * w_phase + dj) * M, cols[i, j].reshape(-1)
            if shift >= 0:
                flat[phase_i, phase_j, shift:] += run[:n - shift]
            else:
                flat[phase_i, phase_j, :n + shift] += run[-shift:]
    out = phases.transpose(2, 3, 0, 4, 1, 5).reshape(C, h_phase * s, w_phase * s, M)  # interleave
    return np.ascontiguousarray(out[:, :H, :W])


def conv2d_forward(x, W, b, stride=1, padding=0):
    """Cross-correlation, as deep-learning libraries define convolution.
    x (C_in, H, W, M), W (C_out, C_in, k, k), b (C_out,)
    -> y (C_out, (H + 2p - k) // s + 1, (W + 2p - k) // s + 1, M)."""
    C_in, H, Wd, M = x.shape
    C_out, _, k, _ = W.shape
    H_out, W_out = (H + 2 * padding - k) // stride + 1, (Wd + 2 * padding - k) // stride + 1
    cols = _im2col(_pad(x, padding), k, stride, H_out, W_out).reshape(C_in * k * k, -1)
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
    # (cols dy^T)^T, not dy cols^T: OpenBLAS runs this long, thin product up to 1.5x faster.
    dW = (cols @ dy_flat.T).T.reshape(W.shape)                       # undoes W @ cols
    dx = None
    if need_dx:
        dcols = W.transpose(2, 3, 1, 0).reshape(-1, C_out) @ dy_flat   # rows (k, k, C_in)
        dx = _col2im(dcols.reshape(k, k, C_in, H_out, W_out, M), stride, padding,
                     x_shape[1], x_shape[2], 0)                  # undoes _im2col and _pad
    return dx, dW, dy.sum(axis=(1, 2, 3))


def conv_transpose2d_forward(x, W, b, stride=1, padding=0):
    """The adjoint of conv2d in x: every input pixel paints a k x k patch, scaled by W.
    x (C_in, H, W, M), W (C_in, C_out, k, k), b (C_out,)
    -> y (C_out, (H - 1) s + k - 2p, (W - 1) s + k - 2p, M)."""
    C_in, H, Wd, M = x.shape
    _, C_out, k, _ = W.shape
    x_flat = x.reshape(C_in, -1)
    cols = W.transpose(2, 3, 1, 0).reshape(-1, C_in) @ x_flat        # rows (k, k, C_out)
    y = _col2im(cols.reshape(k, k, C_out, H, Wd, M), stride, padding,   # the patches,
                (H - 1) * stride + k - 2 * padding,                     # added onto
                (Wd - 1) * stride + k - 2 * padding, b)                 # the bias
    return y, (x_flat, W, x.shape, stride, padding)


def conv_transpose2d_backward(dy, cache):
    """dy (C_out, H_out, W_out, M) -> dx (C_in, H, W, M), dW (C_in, C_out, k, k), db (C_out,)."""
    x_flat, W, x_shape, stride, padding = cache
    C_in, C_out, k, _ = W.shape
    dcols = _im2col(_pad(dy, padding), k, stride, x_shape[1], x_shape[2])  # undoes _col2im,
    dcols = dcols.reshape(C_out * k * k, -1)                      # and its dropped padding
    dx = (W.reshape(C_in, -1) @ dcols).reshape(x_shape)            # undoes W^T @ x
    dW = (dcols @ x_flat.T).T.reshape(W.shape)                     # undoes W^T @ x, in W
    return dx, dW, dy.sum(axis=(1, 2, 3))


# =============================================================================
# 3. Losses: each returns its per-sample value and its gradients together
# =============================================================================

def bernoulli_nll(logits, x):
    """(5) summed over the last axis: logits, x (..., D) -> nll (...), dlogits (..., D). Plainly

        nll = sum(np.logaddexp(0, l) - x l),    dlogits = sigmoid(l) - x,

    written below with softplus(l) = max(l, 0) + log1p(exp(-|l|)) and sigmoid(l) = (1 +
    tanh(l / 2)) / 2, finite for any finite l, updating temporaries in place: this is the
    largest elementwise cost of a step (the tests hold it to the plain form)."""
    abs_logits = np.abs(logits)
    # sum max(l, 0) = (sum l + sum |l|) / 2: no array for max(l, 0).
    nll = 0.5 * (np.sum(logits, axis=-1) + np.sum(abs_logits, axis=-1)) \
        - np.einsum("...d,...d->...", x, logits)
    tail = np.negative(abs_logits, out=abs_logits)
    np.exp(tail, out=tail)
    np.log1p(tail, out=tail)                            # log1p(exp(-|l|))
    nll += np.sum(tail, axis=-1)
    dlogits = np.multiply(logits, 0.5)                  # sigmoid(l) - x, eq. (5)'s gradient
    np.tanh(dlogits, out=dlogits)
    dlogits *= 0.5
    dlogits += 0.5
    dlogits -= x
    return nll, dlogits


def kl_gaussian_diag(m1, logvar1, m0, logvar0):
    """(6) KL(N(m1, diag exp(logvar1)) || N(m0, diag exp(logvar0))), per sample.
    All inputs (N, Z) -> kl (N,), and the gradients (dm1, dlogvar1, dm0, dlogvar0).
    With m0 = logvar0 = 0 it is the prior term KL(Q_phi || N(0, I))."""
    ratio = np.exp(logvar1 - logvar0)                 # v1 / v0
    diff = m1 - m0
    scaled = diff * np.exp(-logvar0)                  # (m1 - m0) / v0
    kl = 0.5 * np.sum(ratio + diff * scaled - 1.0 + logvar0 - logvar1, axis=-1)
    dlogvar1 = 0.5 * (ratio - 1.0)                    # d/dlogvar1 of v1/v0 - log v1
    dlogvar0 = 0.5 * (1.0 - ratio - diff * scaled)    # d/dlogvar0 of the 1/v0 terms + log v0
    return kl, (scaled, dlogvar1, -scaled, dlogvar0)  # d/dm of (m1 - m0)^2 / v0


def kl_gaussian_full_diag(m1, S1, m0, logvar0):
    """(7) KL(N(m1, S1) || N(m0, diag exp(logvar0))), per sample: the consistency KL.
    m1 (N, Z), S1 (N, Z, Z) symmetric positive definite, m0 and logvar0 (N, Z) -> kl (N,),
    and the gradients (dm1 (N, Z), dS1 (N, Z, Z), dm0, dlogvar0). log det S1 comes from a
    Cholesky factor; an S1 that is not finite or not positive definite raises DivergenceError."""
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
    """Lower L with S = L L^T, S (..., Z, Z) a rollout covariance (3) of the loss term `term`;
    one that is not finite or not positive definite raises DivergenceError."""
    try:
        if not np.all(np.isfinite(S)):
            raise np.linalg.LinAlgError
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise DivergenceError(f"{term}: a rollout covariance Sigma_hat is not positive "
                              "definite (A_t or the encoder's variance has run away)") from None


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


def stability_loss(X, kind, eps):
    """(8) and its discrete-time twin, per sample, with their subgradients.
    kind "gershgorin": sum_i max(0, X_ii + sum_{j!=i} |X_ij| + eps). Zero means every
        Gershgorin disc, and so every eigenvalue, lies in Re < 0 (continuous-time stable).
    kind "discrete":   sum_i max(0, |X_ii| + sum_{j!=i} |X_ij| - 1 + eps). Zero means
        every disc lies inside the unit circle: spectral radius < 1.
    X (N, n, n) -> loss (N,), dX (N, n, n); ties (a row or an entry exactly 0) get 0."""
    if kind not in ("gershgorin", "discrete"):
        raise ValueError(f"kind: expected 'gershgorin' or 'discrete', got {kind!r}")
    eps = _as_float("eps", eps)
    n = X.shape[-1]
    diag = np.diagonal(X, axis1=-2, axis2=-1)
    off_diag = np.sum(np.abs(X) * (1 - np.eye(n, dtype=X.dtype)), axis=-1)  # sum_{j!=i} |X_ij|
    rows = diag + off_diag + eps if kind == "gershgorin" else np.abs(diag) + off_diag - 1.0 + eps
    active = rows > 0                                             # (N, n)
    loss = np.sum(np.where(active, rows, 0), axis=-1)
    dX = np.sign(X) * active[..., :, None]                        # d|X_ij| = sign, active rows
    if kind == "gershgorin":                                      # d X_ii / d X_ii = 1, not sign
        dX[..., np.arange(n), np.arange(n)] = active
    return loss, dX


# =============================================================================
# 4. The model
# =============================================================================
#
# Parameters live in one flat dict, name -> array, prefixed by network: "enc", "dec", "trans".
# Dense layer i is "<net>.<i>.W" (I, O) and "<net>.<i>.b" (O,); conv layers "enc.conv<i>.W"
# and ".b", transposed ones "dec.deconv<i>.W" and ".b"; the transition's heads "trans.A.W",
# "trans.A.b", likewise B and o (v and r for A = I + v r^T); the global transition's free
# matrices are plain "trans.A" (Z, Z), "trans.B" (Z, U), "trans.o" (Z,).

def _dense_sizes(cfg):
    """Layer widths of every dense stack, input first."""
    Z, U, D = cfg.z_dim, cfg.u_dim, cfg.x_dim
    enc_in = (D if cfg.encoder == "mlp" else
              cfg.conv_channels[-1] * _map_side(D, len(cfg.conv_channels)) ** 2)
    sizes = {"enc": (enc_in,) + cfg.encoder_hidden + (2 * Z,)}
    if cfg.decoder == "mlp":
        sizes["dec"] = (Z,) + cfg.decoder_hidden + (D,)
    else:
        side = _map_side(D, len(cfg.deconv_channels))
        sizes["dec"] = (Z, cfg.deconv_channels[0] * side * side)
    if cfg.transition == "locally_linear":
        sizes["trans"] = (Z,) + cfg.transition_hidden
    elif cfg.transition == "nonlinear":
        sizes["trans"] = (Z + U,) + cfg.transition_hidden + (Z,)
    return sizes


def param_specs(cfg):
    """name -> (shape, init std) for every parameter of the model `cfg` describes."""
    Z, U = cfg.z_dim, cfg.u_dim
    specs = {}
    for net, sizes in _dense_sizes(cfg).items():
        n_layers = len(sizes) - 1
        for i in range(n_layers):
            # He init before a ReLU, 1/sqrt(fan_in) for a network's output layer.
            relu_after = (i < n_layers - 1 or (net == "trans" and cfg.transition == "locally_linear")
                          or (net == "dec" and cfg.decoder == "deconv"))
            gain = 2.0 if relu_after else 1.0
            std = math.sqrt(gain / sizes[i])
            if (net == "trans" and cfg.transition == "nonlinear" and i == n_layers - 1
                    and cfg.transition_init == "identity"):
                std = 0.1 / math.sqrt(sizes[i])     # g small: f starts near z + B_init a
            specs[f"{net}.{i}.W"] = ((sizes[i], sizes[i + 1]), std)
            specs[f"{net}.{i}.b"] = ((sizes[i + 1],), 0.0)
            if relu_after and cfg.norm == "batch":   # gamma, beta; the running mean, variance
                for part in ("bn_gamma", "bn_beta", "bn_mean", "bn_var"):
                    specs[f"{net}.{i}.{part}"] = ((sizes[i + 1],), 0.0)
    k = CONV_KERNEL
    if cfg.encoder == "conv":
        channels = (1,) + cfg.conv_channels
        for i in range(len(cfg.conv_channels)):
            specs[f"enc.conv{i}.W"] = ((channels[i + 1], channels[i], k, k),
                                       math.sqrt(2.0 / (channels[i] * k * k)))
            specs[f"enc.conv{i}.b"] = ((channels[i + 1],), 0.0)
    if cfg.decoder == "deconv":
        channels = cfg.deconv_channels + (1,)
        n = len(cfg.deconv_channels)
        for i in range(n):
            # A stride-2 transposed conv feeds each output pixel from C_in k^2 / 4 inputs.
            fan_in = channels[i] * k * k / CONV_STRIDE ** 2
            gain = 2.0 if i < n - 1 else 1.0
            specs[f"dec.deconv{i}.W"] = ((channels[i], channels[i + 1], k, k),
                                         math.sqrt(gain / fan_in))
            specs[f"dec.deconv{i}.b"] = ((channels[i + 1],), 0.0)
    if cfg.transition == "locally_linear":
        # Small head weights: A, B, o start near their means (`_init_means`).
        width = cfg.transition_hidden[-1]
        head_std = 0.1 / math.sqrt(width)
        heads = {"B": Z * U, "o": Z}
        heads.update({"A": Z * Z} if cfg.A_form == "full" else {"v": Z, "r": Z})
        for head, size in heads.items():
            specs[f"trans.{head}.W"] = ((width, size), head_std)
            specs[f"trans.{head}.b"] = ((size,), 0.0)
    elif cfg.transition == "global":
        std = 0.0 if cfg.transition_init == "identity" else 0.1     # exactly at the start
        specs.update({"trans.A": ((Z, Z), std), "trans.B": ((Z, U), std), "trans.o": ((Z,), 0.0)})
    return specs


def _init_means(cfg):
    """name -> the value a parameter starts around, where it is not 0: a BatchNorm's gamma
    and running variance 1; transition_init="identity": z' = z + B_init a (A_t's bias at I,
    B_t's at B_init I; the global A and B exactly there); "small": A, B, o near 0, as E2C's
    heads. A = I + v r^T starts near I either way; nonlinear gets there by its skip
    (`nonlinear_step_forward`)."""
    Z, U = cfg.z_dim, cfg.u_dim
    ones = {name: 1.0 for name in param_specs(cfg) if name.endswith((".bn_gamma", ".bn_var"))}
    if cfg.transition_init == "small" or cfg.transition == "nonlinear":
        return ones
    A, B = np.eye(Z), cfg.B_init * np.eye(Z, U)
    if cfg.transition == "global":
        return {"trans.A": A, "trans.B": B, **ones}
    means = {"trans.B.b": B.ravel(), **ones}
    if cfg.A_form == "full":
        means["trans.A.b"] = A.ravel()
    return means


def init_params(cfg, rng):
    """A fresh parameter dict, name -> array of cfg.dtype, drawn from rng (a Generator):
    Gaussian weights (He before ReLUs), zero biases but the transition's (`_init_means`);
    weight_init="orthogonal": each dense W orthogonal (`_orthogonal`), each of its biases
    uniform in +-1/sqrt(fan_in), PyTorch's nn.Linear default (the means added on top)."""
    _check_types(cfg=cfg, rng=rng)
    params = {}
    for name, (shape, std) in param_specs(cfg).items():
        if cfg.weight_init == "orthogonal" and name.endswith(".W"):
            params[name] = _orthogonal(rng.standard_normal(shape))
        elif cfg.weight_init == "orthogonal" and name.endswith(".b"):
            fan_in = params[name[:-1] + "W"].shape[0]
            params[name] = rng.uniform(-1.0, 1.0, shape) / math.sqrt(fan_in)
        else:
            params[name] = rng.standard_normal(shape) * std
    for name, mean in _init_means(cfg).items():
        params[name] = params[name] + mean
    return {name: p.astype(cfg.dtype) for name, p in params.items()}


def _orthogonal(a):
    """The orthogonal factor Q of a Gaussian matrix a (I, O) (Q's columns orthonormal, or
    its rows when I < O), signs fixed by R's diagonal so that Q is uniform (Haar), as
    torch.nn.init.orthogonal_ (gain 1)."""
    wide = a.shape[0] < a.shape[1]
    q, r = np.linalg.qr(a.T if wide else a)
    q = q * np.sign(np.diagonal(r))
    return q.T if wide else q


def is_buffer(name):
    """Whether params[name] is a BatchNorm's running statistic: kept, not trained."""
    return name.endswith((".bn_mean", ".bn_var"))


def sample_noise(cfg, n, rng):
    """The standard-normal draws of one step, kept so a gradient check can hold them fixed.
    eps (n, Z) reparameterises z_t (1); w (n, K, Z) drives the sampled rollout (4)."""
    _check_types(cfg=cfg, rng=rng)
    n = _as_int("n", n)
    return {"eps": rng.standard_normal((n, cfg.z_dim)).astype(cfg.dtype),
            "w": rng.standard_normal((n, cfg.K, cfg.z_dim)).astype(cfg.dtype)}


# --- networks -----------------------------------------------------------------

def mlp_forward(params, net, h, n_layers, relu_last=False, stats=None):
    """Dense layers "<net>.0" .. "<net>.<n_layers-1>", ReLUs between: h (M, I) -> (M, O).
    norm="batch" (params hold "<net>.<i>.bn_gamma") puts a BatchNorm before each ReLU: the
    batch's statistics in a training pass (stats, a dict, gets each layer's mean and
    unbiased variance), the running ones else (stats None: evaluation)."""
    caches = []
    for i in range(n_layers):
        layer = f"{net}.{i}"
        h, linear = linear_forward(h, params[layer + ".W"], params[layer + ".b"])
        norm = relu = None
        if i < n_layers - 1 or relu_last:
            if layer + ".bn_gamma" in params:
                running = None if stats is not None else (params[layer + ".bn_mean"],
                                                          params[layer + ".bn_var"])
                h, norm = batchnorm_forward(h, params[layer + ".bn_gamma"],
                                            params[layer + ".bn_beta"], running)
                if stats is not None:
                    stats[layer] = norm[-1]                     # the batch's m, v
            h, relu = relu_forward(h)
        caches.append((linear, norm, relu))
    return h, caches


def mlp_backward(dh, caches, net, grads, need_dx=True):
    """dh (M, O) -> dh (M, I), or None if not needed; writes "<net>.<i>.W/b" (and the
    BatchNorm's "bn_gamma", "bn_beta") into grads."""
    for i in reversed(range(len(caches))):
        linear, norm, relu = caches[i]
        if relu is not None:
            dh = relu_backward(dh, relu)                             # undoes the ReLU
        if norm is not None:                                         # undoes the BatchNorm
            dh, grads[f"{net}.{i}.bn_gamma"], grads[f"{net}.{i}.bn_beta"] = \
                batchnorm_backward(dh, norm)
        dh, grads[f"{net}.{i}.W"], grads[f"{net}.{i}.b"] = linear_backward(
            dh, linear, need_dx=need_dx or i > 0)
    return dh


def update_running_statistics(params, stats):
    """After a training step, in place: each BatchNorm's running mean and variance move a
    BN_MOMENTUM of the way to the step's (stats from `mlp_forward`), as PyTorch's."""
    for layer, (mean, var) in stats.items():
        for name, value in ((".bn_mean", mean), (".bn_var", var)):
            params[layer + name] *= 1.0 - BN_MOMENTUM
            params[layer + name] += BN_MOMENTUM * value


def encoder_forward(params, cfg, x, stats=None):
    """Q_phi: x (M, D) -> mu (M, Z), logvar (M, Z). stats: as `mlp_forward` (training)."""
    M, Z = x.shape[0], cfg.z_dim
    h, conv_caches = x, []
    if cfg.encoder == "conv":
        side = math.isqrt(cfg.x_dim)
        h = x.T.reshape(1, side, side, M)                             # batch last
        for i in range(len(cfg.conv_channels)):
            h, conv = conv2d_forward(h, params[f"enc.conv{i}.W"], params[f"enc.conv{i}.b"],
                                     CONV_STRIDE, CONV_PADDING)
            h, relu = relu_forward(h)
            conv_caches.append((conv, relu))
        h = h.reshape(-1, M).T                                        # (M, C H W)
    out, mlp_caches = mlp_forward(params, "enc", h, len(cfg.encoder_hidden) + 1, stats=stats)
    return out[:, :Z], out[:, Z:], (mlp_caches, conv_caches)


def encoder_backward(dmu, dlogvar, cache, cfg, grads):
    """dmu, dlogvar (M, Z) -> None (x is data); writes the encoder's gradients into grads."""
    mlp_caches, conv_caches = cache
    dout = np.concatenate([dmu, dlogvar], axis=1)                 # undoes the split
    dh = mlp_backward(dout, mlp_caches, "enc", grads, need_dx=bool(conv_caches))
    if conv_caches:
        dh = dh.T.reshape(conv_caches[-1][1].shape)                # undoes the flattening
        for i in reversed(range(len(conv_caches))):
            conv, relu = conv_caches[i]
            dh, grads[f"enc.conv{i}.W"], grads[f"enc.conv{i}.b"] = conv2d_backward(
                relu_backward(dh, relu), conv, need_dx=i > 0)


def decoder_forward(params, cfg, z, stats=None):
    """P_theta: z (M, Z) -> Bernoulli logits (M, D). stats: as `mlp_forward` (training)."""
    if cfg.decoder == "mlp":
        logits, caches = mlp_forward(params, "dec", z, len(cfg.decoder_hidden) + 1, stats=stats)
        return logits, (caches, [])
    M, n = z.shape[0], len(cfg.deconv_channels)
    side = _map_side(cfg.x_dim, n)
    h, caches = mlp_forward(params, "dec", z, 1, relu_last=True)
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
    caches, deconv_caches = cache
    dh = dlogits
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


def decoder_nll(params, cfg, z, x, dnll=None, grads=None, stats=None):
    """The Bernoulli term (5) of every image and, given `grads`, its backward pass through
    the decoder, cfg.decode_chunk images at a time, each chunk's activations still in cache
    for its backward (None: 64 for deconv, fastest at N = 128, K = 5; all for mlp). z (M, Z),
    x (M, D); dnll (M,) with grads: d loss / d (each image's term); stats: as `mlp_forward`
    (training; a BatchNorm model decodes in one chunk) -> nll (M,), dz or None."""
    chunk = cfg.decode_chunk or (64 if cfg.decoder == "deconv" else z.shape[0])
    nll = np.empty(z.shape[0], dtype=z.dtype)
    dz = None if grads is None else np.empty_like(z)
    for start in range(0, z.shape[0], chunk):
        rows = slice(start, start + chunk)
        logits, cache = decoder_forward(params, cfg, z[rows], stats)
        nll[rows], dlogits = bernoulli_nll(logits, x[rows])
        if grads is None:
            continue
        dlogits *= dnll[rows, None]
        chunk_grads = {}
        dz[rows] = decoder_backward(dlogits, cache, cfg, chunk_grads)
        _add_gradients(grads, chunk_grads)                     # summed over the chunks
    return nll, dz


def transition_forward(params, cfg, z, stats=None):
    """Q_psi's matrices at z_t: z (N, Z) -> A (N, Z, Z), B (N, Z, U), o (N, Z).
    locally_linear: an MLP trunk on z_t and linear heads (E2C's); global: free parameters,
    the same for every sample (Global E2C). nonlinear has none (`nonlinear_rollout_forward`).
    stats: as `mlp_forward` (training)."""
    N, Z, U = z.shape[0], cfg.z_dim, cfg.u_dim
    if cfg.transition == "global":
        # Copies, not views: an optimiser updating params in place must not change them.
        A, B, o = (np.repeat(params[f"trans.{name}"][None], N, axis=0) for name in "ABo")
        return A, B, o, None
    h, trunk = mlp_forward(params, "trans", z, len(cfg.transition_hidden), relu_last=True,
                           stats=stats)
    heads = {head: linear_forward(h, params[f"trans.{head}.W"], params[f"trans.{head}.b"])
             for head in (("A",) if cfg.A_form == "full" else ("v", "r")) + ("B", "o")}
    B, o = heads["B"][0].reshape(N, Z, U), heads["o"][0]
    if cfg.A_form == "full":
        A = heads["A"][0].reshape(N, Z, Z)
    else:
        v, r = heads["v"][0], heads["r"][0]
        A = np.eye(Z, dtype=z.dtype) + v[:, :, None] * r[:, None, :]  # A = I + v r^T
    return A, B, o, (trunk, heads)


def transition_backward(dA, dB, do, cache, cfg, grads):
    """dA (N, Z, Z), dB (N, Z, U), do (N, Z) -> dz (N, Z), or None for global."""
    if cfg.transition == "global":
        grads["trans.A"], grads["trans.B"], grads["trans.o"] = \
            dA.sum(axis=0), dB.sum(axis=0), do.sum(axis=0)          # undoes the broadcast
        return None
    trunk, heads = cache
    N = do.shape[0]
    dheads = {"B": dB.reshape(N, -1), "o": do}
    if cfg.A_form == "full":
        dheads["A"] = dA.reshape(N, -1)
    else:
        v, r = heads["v"][0], heads["r"][0]
        dheads["v"] = np.einsum("nij,nj->ni", dA, r)                # undoes v r^T
        dheads["r"] = np.einsum("nij,ni->nj", dA, v)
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
    """The paper's K-step mean (2), covariance (3) and sampled (4) rollout.
    A (N, Z, Z), B (N, Z, U), o (N, Z): the transition at z_t, reused for every step;
    mu, var (N, Z): Q_phi(s_t)'s mean and diagonal variance; z (N, Z): the sample z_t;
    u (N, K, U) actions; w (N, K, Z) standard-normal noise; sigma_w a float.
    -> mu_hat (N, K, Z), Sigma_hat (N, K, Z, Z), z_hat (N, K, Z), cache."""
    K = u.shape[1]
    Sigma_W = sigma_w ** 2 * np.eye(A.shape[-1], dtype=A.dtype)
    means, Sigmas, samples = [mu], [var[:, :, None] * np.eye(A.shape[-1], dtype=A.dtype)], [z]
    At = np.swapaxes(A, 1, 2)
    for j in range(K):
        drive = _matvec(B, u[:, j]) + o                             # B a_{t+j-1} + o
        means.append(_matvec(A, means[-1]) + drive)                 # (2)
        Sigmas.append(A @ Sigmas[-1] @ At + Sigma_W)                # (3)
        samples.append(_matvec(A, samples[-1]) + drive + sigma_w * w[:, j])  # (4)
    return (np.stack(means[1:], axis=1), np.stack(Sigmas[1:], axis=1),
            np.stack(samples[1:], axis=1), (A, u, means, Sigmas, samples))


def linear_rollout_backward(dmu_hat, dSigma_hat, dz_hat, cache):
    """Reverse of (2)-(4), step K first. dmu_hat (N, K, Z), dSigma_hat (N, K, Z, Z),
    dz_hat (N, K, Z) -> dA (N, Z, Z), dB (N, Z, U), do (N, Z), and the gradients at the
    start: dmu (N, Z), dvar (N, Z), dz (N, Z)."""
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
        dA = (dA + _outer(dmean, means[j])                          # (2)
              + _outer(dsample, samples[j])                         # (4)
              + (dSigma + np.swapaxes(dSigma, 1, 2)) @ A @ Sigmas[j])  # (3): A S A^T
        dmean = _matvec(At, dmean)                   # (2): A mu^{j-1}
        dsample = _matvec(At, dsample)               # (4): A z^_{t+j-1}
        dSigma = At @ dSigma @ A                     # (3): A Sigma^{j-1} A^T
    dvar = np.diagonal(dSigma, axis1=1, axis2=2)     # undoes Sigma^0 = diag(var)
    return dA, dB, do, dmean, dvar, dsample


def _skip_B(cfg, dtype):
    """B_init I (Z, U), nonlinear's fixed skip from a: zero-padded or cut when U != Z."""
    return cfg.B_init * np.eye(cfg.z_dim, cfg.u_dim, dtype=dtype)


def nonlinear_step_forward(params, cfg, z, a):
    """Non-linear E2C's mean f(z, a): z (N, Z), a (N, U) -> (f (N, Z), cache).
    transition_init="identity": f = z + B_init I a + g([z, a]), g an MLP with a small last
    layer: the skip moves where f starts, not what f can be; "small": f = g, E2C's."""
    g, cache = mlp_forward(params, "trans", np.concatenate([z, a], axis=1),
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
    """Non-linear E2C: z^_{t+j} = f(z^_{t+j-1}, a_{t+j-1}) + sigma_w w_j, f from
    `nonlinear_step_forward`; Q^j = N(f(z^_{t+j-1}, a_{t+j-1}), Sigma_W), the exact law of
    each sample given the one before it. Shapes as in `linear_rollout_forward`."""
    N, K, Z = u.shape[0], u.shape[1], cfg.z_dim
    Sigma = np.broadcast_to(cfg.sigma_w ** 2 * np.eye(Z, dtype=z.dtype), (N, K, Z, Z))
    means, samples, caches = [], [z], []
    for j in range(K):
        mean, cache = nonlinear_step_forward(params, cfg, samples[-1], u[:, j])
        means.append(mean)
        samples.append(mean + cfg.sigma_w * w[:, j])
        caches.append(cache)
    return np.stack(means, axis=1), Sigma, np.stack(samples[1:], axis=1), caches


def nonlinear_rollout_backward(dmu_hat, dz_hat, caches, cfg, grads):
    """dmu_hat, dz_hat (N, K, Z) -> dz (N, Z) at z_t; f's gradients, summed over K, into grads."""
    dsample = np.zeros_like(dz_hat[:, -1])
    for j in reversed(range(len(caches))):
        dsample = dsample + dz_hat[:, j]
        step = {}
        # z^_{t+j} = f(...) + sigma_w w_j: its gradient flows into the mean f(...) too.
        dsample, _ = nonlinear_step_backward(dmu_hat[:, j] + dsample, caches[j], cfg, step)
        _add_gradients(grads, step)                   # f is shared by the K steps
    return dsample


# --- forward and loss ---------------------------------------------------------

def _forward(params, cfg, x, u, noise, stats):
    """Everything but the decoder, on checked inputs, keeping what backward needs; a
    training pass (stats: as `mlp_forward`)."""
    N, K, Z, D = x.shape[0], cfg.K, cfg.z_dim, cfg.x_dim
    mu, logvar, enc_cache = encoder_forward(params, cfg, x.reshape(N * (K + 1), D), stats)
    mu, logvar = mu.reshape(N, K + 1, Z), logvar.reshape(N, K + 1, Z)
    std = np.exp(0.5 * logvar[:, 0])
    z = mu[:, 0] + std * noise["eps"]                                        # (1)
    if cfg.transition == "nonlinear":
        A = B = o = trans_cache = None
        mu_hat, Sigma_hat, z_hat, roll_cache = nonlinear_rollout_forward(
            params, cfg, z, u, noise["w"])
    else:
        A, B, o, trans_cache = transition_forward(params, cfg, z, stats)
        mu_hat, Sigma_hat, z_hat, roll_cache = linear_rollout_forward(
            A, B, o, mu[:, 0], std * std, z, u, noise["w"], cfg.sigma_w)
    out = {"mu": mu, "logvar": logvar, "z": z, "A": A, "B": B, "o": o,
           "mu_hat": mu_hat, "Sigma_hat": Sigma_hat, "z_hat": z_hat}
    if cfg.decoder_input == "marginal":      # z^_{t+j} = mu^j + L_j w_j, L_j L_j^T = Sigma^j
        out["L_hat"] = cholesky(Sigma_hat, "prediction")
        out["z_hat"] = mu_hat + np.einsum("nkpq,nkq->nkp", out["L_hat"], noise["w"])
    return out, (enc_cache, trans_cache, roll_cache, std)


def _decoded_latents(cfg, out):
    """The latents the decoder scores, z_t then the K predictions: the samples z^_{t+1..t+K}
    of (4) (decoder_input="sample"; "marginal": drawn from Q^j), or the means of Q^1..Q^K
    ("mean"). -> (N (K+1), Z)."""
    predictions = out["mu_hat"] if cfg.decoder_input == "mean" else out["z_hat"]
    z_all = np.concatenate([out["z"][:, None], predictions], axis=1)      # (N, K+1, Z)
    return z_all.reshape(-1, z_all.shape[2])


def forward(params, cfg, x, u, noise):
    """Run the model: x (N, K+1, D) images in [0, 1], u (N, K, U) actions, noise from
    `sample_noise` -> dict: "mu", "logvar" (N, K+1, Z) the encoder on every frame; "z" (N, Z)
    the sample z_t; "A" (N, Z, Z), "B" (N, Z, U), "o" (N, Z) the transition at z_t (None for
    nonlinear); "mu_hat" (N, K, Z) and "Sigma_hat" (N, K, Z, Z) the laws Q^j of (2), (3);
    "z_hat" (N, K, Z) the samples (4) (decoder_input="marginal": mu^j + L_j w_j, drawn from
    Q^j, with "L_hat" (N, K, Z, Z) the Cholesky factors of Sigma_hat); "logits" (N, K+1, D)
    the decoder at z_t, then at z^_{t+1..t+K} (decoder_input="mean": at mu_hat). A training
    pass, as `loss`: a BatchNorm (norm="batch") normalises by this batch's statistics."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    stats = {}                                   # the batch statistics, dropped
    out = _forward(params, cfg, x, u, noise, stats)[0]
    logits, _ = decoder_forward(params, cfg, _decoded_latents(cfg, out), stats)
    out["logits"] = logits.reshape(x.shape)
    return out


def default_weights(cfg):
    """The weight of each loss term in the total: 1 for the bound's terms, lambda_1, lambda_2."""
    return {"reconstruction": 1.0, "prediction": 1.0, "kl_prior": 1.0,
            "consistency": float(cfg.lambda_consistency), "stability": cfg.lambda_stability}


def _stability_matrices(cfg):
    """The matrices L_stability covers: A_t, and B_t when it is square (U = Z)."""
    if cfg.stability == "none" or cfg.transition == "nonlinear":
        return ()
    return ("A", "B") if cfg.u_dim == cfg.z_dim else ("A",)


def _weights(cfg, weights):
    """default_weights(cfg) with the caller's overrides, as Python floats."""
    return {**default_weights(cfg), **_check_weights(weights)}


def _loss_terms(cfg, out, nll, weight):
    """Every term per sample, with the gradient of each per-sample value but the Bernoulli
    ones (`decoder_nll` backpropagates those itself), and the batch means as Python floats.
    nll (N, K+1): the Bernoulli term (5) of s_t, then of s_{t+1..t+K}."""
    mu, logvar = out["mu"], out["logvar"]
    kl_prior, dkl_prior = kl_gaussian_diag(
        mu[:, 0], logvar[:, 0], np.zeros_like(mu[:, 0]), np.zeros_like(logvar[:, 0]))
    kl_cons, dkl_cons = kl_gaussian_full_diag(
        out["mu_hat"], out["Sigma_hat"], mu[:, 1:], logvar[:, 1:])   # (N, K)
    stab, dstab = np.zeros(nll.shape[0], dtype=nll.dtype), {}
    for name in _stability_matrices(cfg):
        loss_X, dstab[name] = stability_loss(out[name], cfg.stability, cfg.gersh_eps)
        stab = stab + loss_X
    per_sample = {"reconstruction": nll[:, 0], "prediction": nll[:, 1:].sum(axis=1),
                  "kl_prior": kl_prior, "consistency": kl_cons.sum(axis=1), "stability": stab}
    terms = {name: float(np.mean(v)) for name, v in per_sample.items()}
    terms["upper"] = terms["reconstruction"] + terms["prediction"] + terms["kl_prior"]
    terms["total"] = sum(weight[name] * terms[name] for name in LOSS_TERMS)
    return terms, (dkl_prior, dkl_cons, dstab)


def loss(params, cfg, x, u, noise, weights=None):
    """The loss alone, without the backward pass: -> (total, terms), as `loss_and_grads`
    (a training pass, as theirs)."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    stats = {}
    out = _forward(params, cfg, x, u, noise, stats)[0]
    nll, _ = decoder_nll(params, cfg, _decoded_latents(cfg, out), x.reshape(-1, cfg.x_dim),
                         stats=stats)
    terms, _ = _loss_terms(cfg, out, nll.reshape(x.shape[:2]), _weights(cfg, weights))
    return terms["total"], terms


def loss_and_grads(params, cfg, x, u, noise, weights=None):
    """L = L_upper + lambda_1 L_consistency + lambda_2 L_stability, batch means, and its
    gradient for every parameter:
    L_upper = NLL(s_t | z_t) + sum_j NLL(s_{t+j} | z^_{t+j}) + KL(Q_phi(s_t) || N(0, I)),
    NLL (5) at the decoder's logits; decoder_input="mean" scores s_{t+j} at Q^j's mean:
    mu^j of (2) for a linear transition, f(z^_{t+j-1}, a_{t+j-1}) for the nonlinear one;
    L_consistency = sum_j KL(Q^j || Q_phi(s_{t+j})), gradients into both sides;
    L_stability = Gersh(A_t) + Gersh(B_t) ("discrete": the spectral-radius form), A_t's
    alone when B_t is not square, zero for the nonlinear transition.

    params from `init_params`; x (N, K+1, D) images in [0, 1]; u (N, K, U) actions; noise
    from `sample_noise` (held fixed: the loss is a deterministic function); weights:
    overrides of `default_weights(cfg)`, e.g. {"prediction": 0.0} to check a term alone.
    A training pass: a BatchNorm (norm="batch") normalises by the batch's statistics.
    -> loss (float), grads (params' keys and shapes, but the running statistics: `is_buffer`),
    terms (floats: "reconstruction", "prediction", "kl_prior", "upper", "consistency",
    "stability", unweighted, and "total", the weighted sum)."""
    x, u, noise = _check_inputs(params, cfg, x, u, noise)
    return _loss_and_grads(params, cfg, x, u, noise, _weights(cfg, weights))


def _loss_and_grads(params, cfg, x, u, noise, weight, stats=None):
    """`loss_and_grads` on checked inputs (`train` checks its data once, not every step): a
    training pass, whose BatchNorms' batch statistics go into `stats` (`mlp_forward`), where
    `train` reads them, or, when it is None, are dropped."""
    stats = {} if stats is None else stats
    out, (enc_cache, trans_cache, roll_cache, std) = _forward(params, cfg, x, u, noise, stats)
    N, K, Z = x.shape[0], cfg.K, cfg.z_dim
    scale = {name: weight[name] / N for name in LOSS_TERMS}   # batch mean and weights, once
    grads = {}
    # --- the decoder, forward and backward together: `decoder_nll` runs each chunk of
    # images forward and straight back, while its activations are still in cache ----------
    dnll = np.empty((N, K + 1), dtype=x.dtype)       # d loss / d (each image's term (5))
    dnll[:, 0], dnll[:, 1:] = scale["reconstruction"], scale["prediction"]
    nll, dz_all = decoder_nll(params, cfg, _decoded_latents(cfg, out), x.reshape(-1, cfg.x_dim),
                              dnll.ravel(), grads, stats)
    terms, (dkl_prior, dkl_cons, dstab) = _loss_terms(cfg, out, nll.reshape(N, K + 1), weight)

    # --- backward through the KLs, the rollout, the transition and the encoder --------
    dz_all = dz_all.reshape(N, K + 1, Z)                               # z_t, then z^_{t+1..t+K}
    dmu_prior, dlogvar_prior = (scale["kl_prior"] * g for g in dkl_prior[:2])           # (6)
    dmu_hat, dSigma_hat, dmu_next, dlogvar_next = (scale["consistency"] * g for g in dkl_cons)  # (7)

    dz_hat = dz_all[:, 1:]                                             # the K predictions
    if cfg.decoder_input == "mean":                  # they decode Q^j's means, not (4)
        dmu_hat, dz_hat = dmu_hat + dz_hat, np.zeros_like(dz_hat)
    elif cfg.decoder_input == "marginal":            # mu^j + L_j w_j, not (4)
        dSigma_hat = dSigma_hat + cholesky_backward(out["L_hat"], _outer(dz_hat, noise["w"]))
        dmu_hat, dz_hat = dmu_hat + dz_hat, np.zeros_like(dz_hat)
    if cfg.transition == "nonlinear":
        dz_rollout = nonlinear_rollout_backward(dmu_hat, dz_hat, roll_cache, cfg, grads)
        dz_transition = dmu_rollout = dvar_rollout = 0
    else:
        dA, dB, do, dmu_rollout, dvar_rollout, dz_rollout = linear_rollout_backward(
            dmu_hat, dSigma_hat, dz_hat, roll_cache)                          # (2)-(4)
        if "A" in dstab:
            dA = dA + scale["stability"] * dstab["A"]                         # (8)
        if "B" in dstab:
            dB = dB + scale["stability"] * dstab["B"]
        dz_transition = transition_backward(dA, dB, do, trans_cache, cfg, grads)

    # z_t feeds the decoder, the sampled rollout (4) and the transition network; mu_t and
    # logvar_t feed z_t (1), the prior KL (6) and the rollout's start (2), (3). Summed here.
    dz = dz_all[:, 0] + dz_rollout + (0 if dz_transition is None else dz_transition)
    dmu = np.concatenate([(dz + dmu_prior + dmu_rollout)[:, None], dmu_next], axis=1)
    dlogvar_t = dlogvar_prior + dz * noise["eps"] * std * 0.5 + dvar_rollout * std * std
    dlogvar = np.concatenate([dlogvar_t[:, None], dlogvar_next], axis=1)   # (N, K+1, Z)
    encoder_backward(dmu.reshape(N * (K + 1), Z), dlogvar.reshape(N * (K + 1), Z),
                     enc_cache, cfg, grads)
    return terms["total"], {name: grads[name].reshape(params[name].shape)
                            for name in params if not is_buffer(name)}, terms


# =============================================================================
# 5. Gradient check
# =============================================================================

def check_gradients(f, params, grads, h=1e-5, keys=None):
    """Compare analytic gradients with centred differences, entry by entry, in float64.
    f: params -> the loss, a float or (total, terms) as `loss` gives it; params: float64
    arrays (a model of Config(dtype="float64")), perturbed in place and restored; grads:
    the analytic gradients, same keys and shapes; h > 0, the step; keys: default all but
    the BatchNorms' running statistics (`is_buffer`).
    -> {key: max_i |g_i - n_i| / max(max_i |g_i|, max_i |n_i|)}, 0 where both vanish: every
    |g_i| and |n_i| within the differences' round-off, 16 float64 eps |f| / h (a bias just
    before a BatchNorm, whose mean takes it out).
    Each entry's error is scaled by its tensor's largest gradient, not by itself: an entry
    near zero has a relative error of order round-off / h whatever the code."""
    h = _as_float("h", h)
    keys = [k for k in params if not is_buffer(k)] if keys is None else keys
    if isinstance(keys, str) or not set(keys) <= set(params) & set(grads):
        raise ValueError(f"keys: expected a list of names present in params and grads, "
                         f"got {keys!r}")
    def value():                                 # f may give (total, terms), as loss does
        out = f(params)
        return out[0] if isinstance(out, tuple) else out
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
    """`check_gradients` of each loss term alone (weights: that term 1, the others 0): a small
    term's wrong gradient is not hidden by a large one. Arguments as `loss_and_grads`, then h
    and keys as `check_gradients`. -> {term: {key: error}}."""
    errors = {}
    for term in LOSS_TERMS:
        alone = {name: float(name == term) for name in LOSS_TERMS}
        grads = loss_and_grads(params, cfg, x, u, noise, alone)[1]
        errors[term] = check_gradients(lambda p: loss(p, cfg, x, u, noise, alone), params,
                                       grads, h, keys)
    return errors


# =============================================================================
# 6. Optimiser
# =============================================================================

def adam_init(params):
    """Adam's state for params: a step count t per parameter and moments m, v, all zero."""
    return {"t": {name: 0 for name in params},
            "m": {name: np.zeros_like(p) for name, p in params.items()},
            "v": {name: np.zeros_like(p) for name, p in params.items()}}


def adam_step(params, grads, state, lr=1e-3, beta1=0.9, beta2=0.999, eps=1e-8):
    """One step of Adam (Kingma and Ba, 2015, Algorithm 1), in place on params and state:

        m = beta1 m + (1 - beta1) g,    v = beta2 v + (1 - beta2) g^2,
        p = p - lr m^ / (sqrt(v^) + eps),  m^ = m / (1 - beta1^t),  v^ = v / (1 - beta2^t).

    params: a dict of arrays; grads: gradients for some or all of them; state from
    `adam_init(params)`. A parameter missing from grads keeps its value, moments and step
    count t, as in PyTorch for a .grad of None: one held still (`freeze_transition`) is
    released at t = 1, so its first steps are of size lr, not several times it."""
    lr, eps = _as_float("lr", lr), _as_float("eps", eps)
    beta1, beta2 = _as_float("beta1", beta1, zero_ok=True), _as_float("beta2", beta2, zero_ok=True)
    for name, beta in (("beta1", beta1), ("beta2", beta2)):
        if beta >= 1:
            raise ValueError(f"{name}: expected a float in [0, 1), got {beta!r}")
    if not set(grads) <= set(params):
        raise ValueError(f"grads: expected keys among those of params, {sorted(params)}, "
                         f"got {sorted(set(grads) - set(params))} besides")
    if not (isinstance(state.get("t"), dict) and set(params) <= set(state["t"])):
        raise ValueError("state: expected adam_init(params)'s dict, with a step count t per "
                         f"parameter, got t = {state.get('t')!r:.60}")
    for name, g in grads.items():
        m, v = state["m"][name], state["v"][name]
        t = state["t"][name] = state["t"][name] + 1
        m_scale, v_scale = 1.0 - beta1 ** t, 1.0 - beta2 ** t
        m *= beta1
        m += (1.0 - beta1) * g
        v *= beta2
        v += (1.0 - beta2) * g * g
        params[name] -= m / (np.sqrt(v / v_scale) + eps) * (lr / m_scale)


# =============================================================================
# 7. Training
# =============================================================================
#
# One loop: draw a batch, loss_and_grads, check, (weight decay, clip), adam_step, log; all a
# run needs to go on is one TrainState, which a checkpoint holds whole.

SCHEDULES = ("constant", "cosine", "step")


@dataclass(frozen=True)
class TrainSettings:
    """The knobs of a training run besides the Config and the steps. The defaults train best
    here (docs/training.md, "The defaults"); `reference_settings()` gives the public code's."""

    batch: int = 128                    # windows of K + 1 frames per step
    lr: float = 1e-3                    # Adam's learning rate at its peak
    schedule: str = "cosine"            # "constant"; "cosine" to lr_final; "step" halves each 3rd
    lr_final: float = 1e-5              # where "cosine" ends
    warmup: int = 0                     # steps of linear warm-up from 0 to lr
    weight_decay: float = 0.0           # L2 added to the gradient, as PyTorch's Adam (1e-3)
    clip_norm: float = 0.0              # clip the global gradient norm to this; 0: off
    freeze_transition: int = 2000       # steps the transition holds z' = z + B_init a
    consistency_boost: float = 1.0      # lambda_1 x this in the freeze (consistency_factor)
    eval_every: int = 1000              # steps between test-set evaluations (0: none)

    def __post_init__(self):
        _check_settings_fields(self)


def reference_settings():
    """The public ms-E2C code's optimiser: Adam, lr 1e-4, weight decay 1e-3, batch 128."""
    return TrainSettings(batch=128, lr=1e-4, schedule="constant", weight_decay=1e-3,
                         freeze_transition=0)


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
    """Everything a run needs to go on, bit for bit: params, adam (`adam_init`); rng, which
    draws the parameters, every batch and noise sample; step, steps done; curves: a float per
    step of each term, "lr", "grad_norm"; evals: a float per evaluation of "step", of
    EVAL_NAMES and, on Planar at Z = 2, "unfolded", "affine_r2"; diverged: None, or why it
    stopped."""

    params: dict
    adam: dict
    rng: np.random.Generator
    step: int = 0
    curves: dict = field(default_factory=dict)
    evals: dict = field(default_factory=dict)
    diverged: str | None = None


def new_state(cfg, rng):
    """A fresh TrainState: parameters drawn from rng, Adam at zero."""
    params = init_params(cfg, rng)
    return TrainState(params=params, adam=adam_init(params), rng=rng)


def _windows(data):
    """x (N, T+1, D), u (N, T, U) of a split, or of a planar.Dataset's train split."""
    split = data.train if hasattr(data, "train") else data
    return split.x, split.u


def draw_batch(x, u, K, batch, rng):
    """`batch` windows of K + 1 frames, uniform over trajectories and start offsets.
    x (N, T+1, D), u (N, T, U) -> x (batch, K+1, D), u (batch, K, U)."""
    starts = rng.integers(x.shape[1] - K, size=batch)
    rows = rng.integers(x.shape[0], size=batch)[:, None]
    frames = starts[:, None] + np.arange(K + 1)
    return x[rows, frames], u[rows, frames[:, :-1]]


def _first_non_finite(terms, grads, grad_norm, dtype):
    """What is not finite in a step, or None: a loss term, a gradient, or a gradient so
    large that its square, Adam's second moment, overflows the parameters' dtype."""
    for name in LOSS_TERMS + ("total",):
        if not math.isfinite(terms[name]):
            return f"the {name} term is {terms[name]}"
    if not math.isfinite(grad_norm):                 # then some gradient is not finite
        for name, g in grads.items():
            if not np.all(np.isfinite(g)):
                return f"the gradient of {name} has {np.sum(~np.isfinite(g))} non-finite entries"
    if not grad_norm < math.sqrt(np.finfo(dtype).max):
        return f"the gradient norm {grad_norm:.3g} overflows {np.dtype(dtype).name} when squared"
    return None


def _global_norm(grads):
    """sqrt(sum of every squared gradient entry), in float64: float32 squares can overflow."""
    return math.sqrt(sum(float(np.vdot(g, g)) if g.dtype == np.float64 else
                         float(np.sum(np.square(g, dtype=np.float64))) for g in grads.values()))


def train(cfg, data, steps, rng=None, settings=None, *, state=None, eval_data=None,
          verbose=True, callback=None, checkpoint=None, checkpoint_every=1000, info=None):
    """Train the model `cfg` for `steps` steps in all (a resumed run counts the steps done).
    data: a planar.Dataset (its train split) or a split with x (N, T+1, D), u (N, T, U),
    T >= K; rng: a numpy.random.Generator for a fresh run (it draws the parameters, every
    batch and every noise sample); state: a TrainState to resume instead (from `load`);
    settings: default TrainSettings(); eval_data: a split on which state and next state
    loss are measured every settings.eval_every steps; verbose: progress every 5 seconds;
    callback(state, terms): after every step; checkpoint: a path, written every
    `checkpoint_every` steps and at the end; info: a dict saved in it, its "seconds" the
    training time so far, earlier runs' included.

    A step whose loss or gradient is not finite (or overflows Adam's second moment), or whose
    covariance (3) is not positive definite, is not applied: the run stops, its params those
    before it, `state.diverged` naming the step and term. -> the TrainState."""
    settings = TrainSettings() if settings is None else settings
    steps, checkpoint_every = _check_train_args(cfg, steps, rng, settings, state,
                                                checkpoint, checkpoint_every)
    state = new_state(cfg, rng) if state is None else state
    x, u = _check_train_data(state.params, cfg, data)
    params, adam, run_rng, weight = state.params, state.adam, state.rng, _weights(cfg, None)
    first_step, started = state.step, time.perf_counter()
    last_line, since_line, evaluating = started, [], 0.0
    if verbose and state.step < steps <= settings.freeze_transition:
        print(f"the transition holds its start for all {steps} steps (TrainSettings.freeze_"
              f"transition = {settings.freeze_transition}): this run does not train it", flush=True)
    earlier = 0.0 if info is None else info.get("seconds", 0.0)

    def save_checkpoint():
        if info is not None:
            info["seconds"] = earlier + time.perf_counter() - started
        save(checkpoint, cfg, state, settings, steps, info)

    while state.step < steps and state.diverged is None:
        step = state.step + 1
        lr = learning_rate(settings, steps, step)
        weight["consistency"] = cfg.lambda_consistency * consistency_factor(settings, step)
        xb, ub = draw_batch(x, u, cfg.K, settings.batch, run_rng)
        noise = sample_noise(cfg, settings.batch, run_rng)
        stats = {}                                   # the BatchNorms' batch statistics
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                _, grads, terms = _loss_and_grads(params, cfg, xb, ub, noise, weight, stats)
                if step <= settings.freeze_transition:   # the transition keeps its start:
                    grads = {name: g for name, g in grads.items()       # Adam leaves it be
                             if not name.startswith("trans.")}
                if settings.weight_decay:
                    for name, g in grads.items():
                        g += settings.weight_decay * params[name]
                grad_norm = _global_norm(grads)
            problem = _first_non_finite(terms, grads, grad_norm, cfg.dtype)
        except DivergenceError as error:
            problem = str(error)
        if problem is not None:
            state.diverged = f"step {step}: {problem}"
            if verbose:
                print(f"diverged at {state.diverged}; the parameters of step {step - 1} are kept",
                      flush=True)
            break
        if settings.clip_norm and grad_norm > settings.clip_norm:
            for g in grads.values():
                g *= settings.clip_norm / grad_norm
        adam_step(params, grads, adam, lr=lr)
        update_running_statistics(params, stats)
        state.step = step
        for name, value in list(terms.items()) + [("lr", lr), ("grad_norm", grad_norm)]:
            state.curves.setdefault(name, []).append(value)
        if eval_data is not None and settings.eval_every and (
                step % settings.eval_every == 0 or step == steps):
            began = time.perf_counter()              # not counted in the examples per second
            record = {"step": step, **_quick_eval(params, cfg, eval_data)}
            for name, value in record.items():
                state.evals.setdefault(name, []).append(value)
            evaluating += time.perf_counter() - began
        if callback is not None:
            callback(state, terms)
        since_line.append(terms)
        now = time.perf_counter()
        if verbose and (now - last_line > 5.0 or step == steps):
            rate = (step - first_step) / (now - started)
            print(_progress_line(step, steps, since_line, len(since_line) * settings.batch
                                 / (now - last_line - evaluating), (steps - step) / rate), flush=True)
            last_line, since_line, evaluating = now, [], 0.0
        if checkpoint is not None and (step % checkpoint_every == 0 or step == steps):
            save_checkpoint()
    if checkpoint is not None and state.diverged is not None:
        save_checkpoint()
    return state


def _progress_line(step, steps, recent, examples_per_second, seconds_left):
    """step | each term, averaged since the last line | examples/s | time left."""
    short = {"reconstruction": "rec", "prediction": "pred", "kl_prior": "kl",
             "consistency": "cons", "stability": "stab", "total": "total"}
    means = "  ".join(f"{label} {np.mean([t[name] for t in recent]):.2f}"
                      for name, label in short.items())
    left = time.strftime("%H:%M:%S", time.gmtime(seconds_left))
    return f"step {step:>6}/{steps}  {means}  |  {examples_per_second:6.0f} ex/s  {left} left"


# --- checkpoints ---------------------------------------------------------------
# A checkpoint is one .npz of plain arrays, read with allow_pickle=False: "param/<name>",
# "adam_m/<name>", "adam_v/<name>", "curve/<name>", "eval/<name>", and "meta", a JSON string
# of the rest (Config, TrainSettings, step counts, generator state, divergence, info).

CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "mse2c-checkpoint", 2


class CheckpointError(ValueError):
    """A file that is not a complete, intact mse2c checkpoint. The message names the file."""


@dataclass
class Checkpoint:
    """What `load` returns: everything `save` wrote."""

    cfg: Config
    state: TrainState
    settings: TrainSettings
    steps: int                  # the run's planned length
    info: dict


def save(path, cfg, state, settings=None, steps=None, info=None):
    """Write cfg, the TrainState, settings and planned steps to path (.npz), atomically."""
    path = Path(path)
    settings = TrainSettings() if settings is None else settings
    _check_checkpointable(state.rng)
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load(path):
    """Read a checkpoint written by `save` -> Checkpoint. The model it holds gives
    bit-identical losses, and `train(..., state=checkpoint.state)` goes on bit for bit.
    A missing, truncated, tampered or foreign file raises CheckpointError naming it."""
    path = Path(path)
    try:
        if path.exists() and not zipfile.is_zipfile(path):   # NumPy would suggest pickles
            raise ValueError("it is not a .npz archive")
        with np.load(path, allow_pickle=False) as f:
            arrays = {name: f[name] for name in f.files}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
        if meta.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint version {meta.get('version')!r}, this mse2c reads "
                             f"{CHECKPOINT_VERSION}: delete it to train the model again")
        cfg, settings = Config(**meta["config"]), TrainSettings(**meta["settings"])
        groups = {}
        for name, value in arrays.items():
            prefix, _, key = name.partition("/")
            groups.setdefault(prefix, {})[key] = value
        specs = param_specs(cfg)
        for prefix in ("param", "adam_m", "adam_v"):
            group = groups.get(prefix, {})
            if set(group) != set(specs) or any(
                    group[k].shape != shape or group[k].dtype != np.dtype(cfg.dtype)
                    for k, (shape, _) in specs.items()):
                raise ValueError(f"its {prefix} arrays do not match the model its config "
                                 f"describes")
        curves = {k: v.tolist() for k, v in groups.get("curve", {}).items()}
        if any(len(v) != meta["step"] for v in curves.values()):
            raise ValueError(f"its curves do not have one value per step ({meta['step']})")
        counts, step = meta["adam_t"], int(meta["step"])    # Adam's: an int in [0, step] each
        if not (isinstance(counts, dict) and set(counts) == set(specs)):
            raise ValueError("its adam_t: expected a step count for each parameter of the model")
        for name, t in counts.items():
            if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= step:
                raise ValueError(f"its adam_t[{name!r}]: expected an int in [0, {step}], got {t!r}")
        rng = np.random.Generator(getattr(np.random, meta["rng"]["bit_generator"])())
        rng.bit_generator.state = meta["rng"]
        state = TrainState(params=groups["param"], rng=rng, step=step,
                           adam={"t": counts,
                                 "m": groups["adam_m"], "v": groups["adam_v"]}, curves=curves,
                           evals={k: v.tolist() for k, v in groups.get("eval", {}).items()},
                           diverged=meta["diverged"])
        return Checkpoint(cfg=cfg, state=state, settings=settings, steps=int(meta["steps"]),
                          info=meta["info"])
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as error:          # a damaged file can fail in any of NumPy's, zipfile's
        raise CheckpointError(f"{path}: not a readable mse2c checkpoint "   # or json's ways
                              f"({type(error).__name__}: {error})") from None


# =============================================================================
# 8. Evaluation
# =============================================================================
#
# Every metric encodes a frame to its mean, mu_phi(s_t), and follows the transition's mean:
# a deterministic function of the parameters. Beside them, the paper's two metrics as the
# public code measures them, from a sample z_t drawn from a fixed seed (`evaluate`).

PUBLIC_EVAL_SEED = 0
EVAL_NAMES = ("state_loss", "next_state_loss", "state_loss_public", "next_state_loss_public")


def encode(params, cfg, x, chunk=2048):
    """Q_phi's mean and log-variance of every image: x (M, D) -> mu, logvar (M, Z)."""
    parts = [encoder_forward(params, cfg, x[i:i + chunk])[:2] for i in range(0, len(x), chunk)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def predict_means(params, cfg, z, u, hold=True):
    """The transition's mean rollout from z (N, Z) under actions u (N, J, U) -> (N, J, Z).
    hold=True: A_t, B_t, o_t evaluated once at z and held, as ms-E2C's rollout (2) does;
    hold=False: re-evaluated at each predicted mean, as a controller uses the model (the
    same for global and nonlinear). A runaway overflows quietly; `_nll` scores it inf."""
    means = []
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(u.shape[1]):
            if cfg.transition == "nonlinear":
                z, _ = nonlinear_step_forward(params, cfg, z, u[:, j])
            else:
                if j == 0 or not hold:                  # at z_t, or at each predicted mean
                    A, B, o, _ = transition_forward(params, cfg, z)
                z = _matvec(A, z) + _matvec(B, u[:, j]) + o                  # (2)
            means.append(z)
    return np.stack(means, axis=1)


def _nll(params, cfg, z, x):
    """Term (5) of each x (M, D) decoded from z (M, Z) -> (M,); inf where z is not finite."""
    with np.errstate(invalid="ignore", over="ignore"):
        nll = decoder_nll(params, cfg, np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0), x)[0]
    nll[~np.all(np.isfinite(z), axis=1) | ~np.isfinite(nll)] = np.inf
    return nll


def _mean_std(values, axis=None):
    """Mean and standard deviation over test samples, in float64; both inf where a sample
    is inf (a runaway rollout). -> {"mean", "std"}: floats, or lists along the other axis."""
    values = np.asarray(values, dtype=np.float64)
    finite = np.all(np.isfinite(values), axis=axis)
    with np.errstate(over="ignore", invalid="ignore"):     # inf samples, huge losses: inf
        mean, std = values.mean(axis=axis), values.std(axis=axis)
    return {"mean": np.where(finite, mean, np.inf).tolist(),
            "std": np.where(finite & ~np.isnan(std), std, np.inf).tolist()}


def evaluate(params, cfg, data, horizon=10):
    """The paper's two metrics and the j-step prediction loss, in nats summed over the D
    pixels, on a split x (N, T+1, D), u (N, T, U), T >= 1 (e.g. planar's test split).
    state loss: -log P(s_t | mu_phi(s_t)), every frame s_t, t < T, of every trajectory;
    next state loss: -log P(s_{t+1} | mu^1), one step of the transition's mean from
    mu_phi(s_t) under a_t, every t < T; j-step loss, j = 1..min(horizon, T): from s_0,
    j steps of the mean, held ("held", the paper's rollout) or re-evaluated ("reevaluated").
    As the public code measures them ("..._public"): the state loss at z_t = mu_phi(s_t) +
    sigma_phi(s_t) eps (1), eps from PUBLIC_EVAL_SEED, the next state loss at A_t mu_phi(s_t)
    + B_t a_t + o_t with A_t, B_t, o_t at that z_t.
    -> {"state_loss": {"mean", "std"}, "next_state_loss": {...}, "state_loss_public": {...},
    "next_state_loss_public": {...}, "jstep_held": {"mean": [J], "std": [J]},
    "jstep_reevaluated": {...}}, mean and std over test samples."""
    if hasattr(data, "train"):
        raise ValueError("data: expected one split, such as data.test, got a whole data set "
                         f"({type(data).__name__}): give the split to score")
    x, u = _windows(data)
    N, T, D, Z = x.shape[0], x.shape[1] - 1, cfg.x_dim, cfg.z_dim
    mu, logvar = (m.reshape(N, T + 1, Z) for m in encode(params, cfg, x.reshape(-1, D)))
    mu_t, s_t, s_next = mu[:, :T].reshape(-1, Z), x[:, :T].reshape(-1, D), x[:, 1:].reshape(-1, D)
    u_t = u.reshape(N * T, -1)
    one_step = predict_means(params, cfg, mu_t, u_t[:, None])[:, 0]
    eps = np.random.default_rng(PUBLIC_EVAL_SEED).standard_normal(mu_t.shape, dtype=mu_t.dtype)
    z_t = mu_t + np.exp(0.5 * logvar[:, :T].reshape(-1, Z)) * eps                 # (1)
    with np.errstate(invalid="ignore", over="ignore"):    # the public code's one step: from
        if cfg.transition == "nonlinear":                 # mu_t, A_t, B_t, o_t at z_t;
            public_step = nonlinear_step_forward(params, cfg, z_t, u_t)[0]   # Q^1's mean
        else:
            A, B, o, _ = transition_forward(params, cfg, z_t)
            public_step = _matvec(A, mu_t) + _matvec(B, u_t) + o                 # (2), j = 1
    result = {"state_loss": _mean_std(_nll(params, cfg, mu_t, s_t)),
              "next_state_loss": _mean_std(_nll(params, cfg, one_step, s_next)),
              "state_loss_public": _mean_std(_nll(params, cfg, z_t, s_t)),
              "next_state_loss_public": _mean_std(_nll(params, cfg, public_step, s_next))}
    J = min(horizon, T)
    for hold, name in ((True, "jstep_held"), (False, "jstep_reevaluated")):
        means = predict_means(params, cfg, mu[:, 0], u[:, :J], hold=hold)
        nll = _nll(params, cfg, means.reshape(N * J, -1),
                   x[:, 1:J + 1].reshape(-1, D)).reshape(N, J)
        result[name] = _mean_std(nll, axis=0)
    return result


def _quick_eval(params, cfg, data, n=300):
    """Both metrics under both protocols (`evaluate`) on the first n test trajectories and,
    for a Planar model of Z = 2, the latent map's quality (`planar.map_quality`): the curves."""
    x, u = _windows(data)
    metrics = evaluate(params, cfg, SimpleNamespace(x=x[:n], u=u[:n]), horizon=1)
    planar_2d = (cfg.z_dim, cfg.x_dim) == (2, planar.PIXELS)
    quality = planar.map_quality(*latent_map(params, cfg)) if planar_2d else {}
    return {**{name: metrics[name]["mean"] for name in EVAL_NAMES}, **quality}


def latent_map(params, cfg):
    """The paper's Fig 2: every valid Planar position's mean -> pos (M, 2) int, mu (M, Z)."""
    pos = planar.valid_positions()
    images = planar.render(pos, cfg.dtype).reshape(len(pos), -1)
    return pos, encode(params, cfg, images)[0]


# =============================================================================
# 9. Argument checks
# =============================================================================
#
# Bad input raises a ValueError that names the argument, what was expected and what was
# given. The checks live here, apart, so that the maths above reads without them.

def _check_config_fields(cfg):
    """Config's fields, checked and cast (to int, to Python float); lambda_1's None resolved."""
    for name, allowed in (("transition", TRANSITIONS), ("A_form", A_FORMS), ("encoder", ENCODERS),
                          ("decoder", DECODERS), ("decoder_input", DECODER_INPUTS),
                          ("stability", STABILITIES), ("dtype", DTYPES),
                          ("transition_init", TRANSITION_INITS), ("norm", NORMS),
                          ("weight_init", WEIGHT_INITS)):
        value = getattr(cfg, name)
        if value not in allowed:
            raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
    for name in ("K", "z_dim", "u_dim", "x_dim"):
        object.__setattr__(cfg, name, _as_int(name, getattr(cfg, name)))
    if cfg.decode_chunk is not None:                   # None: see decoder_nll
        object.__setattr__(cfg, "decode_chunk",
                           _as_int("decode_chunk", cfg.decode_chunk, 1, " or None"))
    for name in ("encoder_hidden", "decoder_hidden", "transition_hidden",
                 "conv_channels", "deconv_channels"):
        value = getattr(cfg, name)
        if not (isinstance(value, (tuple, list)) and all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1
                for v in value)):
            raise ValueError(f"{name}: expected a tuple of positive ints, got {value!r}")
        object.__setattr__(cfg, name, tuple(int(v) for v in value))
    if cfg.lambda_consistency is None or type(cfg.lambda_consistency) is _Resolved:
        object.__setattr__(cfg, "lambda_consistency", _Resolved(  # again after a replace(K=)
            LAMBDA_CONSISTENCY_K1 if cfg.K == 1 else LAMBDA_CONSISTENCY))
    for name, zero_ok in (("sigma_w", False), ("gersh_eps", False), ("B_init", True),
                          ("lambda_consistency", True), ("lambda_stability", True)):
        if type(value := getattr(cfg, name)) is not _Resolved:
            object.__setattr__(cfg, name, _as_float(name, value, zero_ok))
    for name, needed in (("transition_hidden", cfg.transition != "global"),
                         ("conv_channels", cfg.encoder == "conv"),
                         ("deconv_channels", cfg.decoder == "deconv")):
        if needed and not getattr(cfg, name):
            raise ValueError(f"{name}: expected at least one width for transition="
                             f"{cfg.transition!r}, encoder={cfg.encoder!r}, decoder="
                             f"{cfg.decoder!r}, got ()")
    if cfg.A_form != "full" and cfg.transition != "locally_linear":
        raise ValueError(f"A_form: {cfg.A_form!r} applies to transition='locally_linear' "
                         f"only, got transition={cfg.transition!r}")
    for name, value, public in (("norm", cfg.norm, "batch"), ("weight_init", cfg.weight_init,
                                                                "orthogonal")):
        if value == public and (cfg.encoder == "conv" or cfg.decoder == "deconv"):
            raise ValueError(f"{name}: {public!r} applies to the dense networks, the public "
                             f"code's, got encoder={cfg.encoder!r}, decoder={cfg.decoder!r}")
    if cfg.weight_init == "orthogonal" and cfg.transition_init == "identity":
        raise ValueError("weight_init: 'orthogonal' starts the transition where the public code "
                         "does, with no small heads: it takes transition_init='small', got "
                         "'identity'")
    if cfg.norm == "batch" and (cfg.transition == "nonlinear" or cfg.decode_chunk is not None):
        raise ValueError("norm: 'batch' takes its statistics over one pass of each network, "
                         f"got transition={cfg.transition!r} (nonlinear: K passes), "
                         f"decode_chunk={cfg.decode_chunk!r} (expected None)")
    if cfg.decoder_input == "marginal" and cfg.transition == "nonlinear":
        raise ValueError("decoder_input: 'marginal' needs a linear transition's Sigma^j (3), "
                         "got transition='nonlinear'")
    if cfg.encoder == "conv":
        _map_side(cfg.x_dim, len(cfg.conv_channels), "encoder='conv'")
    if cfg.decoder == "deconv":
        _map_side(cfg.x_dim, len(cfg.deconv_channels), "decoder='deconv'")


class _Resolved(float):
    """A default Config resolved from None: `dataclasses.replace` resolves it anew."""


def _check_settings_fields(settings):
    """TrainSettings' fields, each checked and cast (lr_final > 0 too: Adam needs lr > 0)."""
    if settings.schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {SCHEDULES}, got {settings.schedule!r}")
    for name, least in (("batch", 1), ("warmup", 0), ("freeze_transition", 0), ("eval_every", 0)):
        object.__setattr__(settings, name, _as_int(name, getattr(settings, name), least))
    for name, zero_ok in (("lr", False), ("lr_final", False), ("weight_decay", True),
                          ("clip_norm", True), ("consistency_boost", False)):
        object.__setattr__(settings, name, _as_float(name, getattr(settings, name), zero_ok))


def _as_int(name, value, least=1, or_else=""):
    """value as a Python int >= least (1: positive, 0: non-negative), or a ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise ValueError(f"{name}: expected a {('non-negative', 'positive')[least]} int"
                         f"{or_else}, got {value!r}")
    return int(value)


def _as_float(name, value, zero_ok=False):
    """A positive (or, with zero_ok, non-negative) finite number as a Python float: a NumPy
    float64 scalar would promote float32 arrays, a Python float does not. An int is one."""
    if isinstance(value, bool) or not (isinstance(value, (int, float, np.integer, np.floating))
                                       and math.isfinite(value)
                                       and (value >= 0 if zero_ok else value > 0)):
        raise ValueError(f"{name}: expected a {'non-negative' if zero_ok else 'positive'} "
                         f"finite number, got {value!r}")
    return float(value)


def _check_types(**given):
    """Each argument of its kind (cfg a Config, rng a Generator, settings a TrainSettings)."""
    kinds = {"cfg": (Config, "a mse2c.Config"),
             "settings": (TrainSettings, "a mse2c.TrainSettings"),
             "rng": (np.random.Generator, "a numpy.random.Generator")}
    for name, value in given.items():
        if not isinstance(value, kinds[name][0]):
            raise ValueError(f"{name}: expected {kinds[name][1]}, got {type(value).__name__}")


def _as_finite(name, value, shape, dtype, what="values", bounds=None):
    """value as a finite array of dtype (within bounds, if given), or a ValueError naming it."""
    expected = "(" + ", ".join(str(s) for s in shape) + ")"
    try:
        arr = np.asarray(value)
    except ValueError as error:                  # ragged nested lists
        raise ValueError(f"{name}: expected an array of shape {expected}, got {error}") from None
    if arr.ndim != len(shape) or any(not isinstance(s, str) and s != a
                                     for s, a in zip(shape, arr.shape)):
        raise ValueError(f"{name}: expected shape {expected}, got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
            or arr.dtype == bool):
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    if arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty array of shape {expected}, got {arr.shape}")
    # Finite before the cast, and after it: a float64 value can overflow float32.
    # min and max are NaN or infinite exactly when some entry is: two passes, not three.
    cast = arr.astype(dtype, copy=False)
    for candidate, where in ((arr, ""), (cast, f" as {dtype}")):
        low, high = candidate.min(), candidate.max()
        if not (np.isfinite(low) and np.isfinite(high)):
            raise ValueError(f"{name}: expected finite values, got "
                             f"{np.sum(~np.isfinite(candidate))} non-finite entries{where}")
        if bounds is not None and not (bounds[0] <= low and high <= bounds[1]):
            raise ValueError(f"{name}: expected {what} in [{bounds[0]}, {bounds[1]}], got "
                             f"range [{low}, {high}]")
        if cast is arr:
            break
    return cast


def _check_inputs(params, cfg, x, u, noise):
    """Validate everything a forward pass takes; returns x, u, noise cast to cfg.dtype."""
    _check_types(cfg=cfg)
    dtype = np.dtype(cfg.dtype)
    specs = param_specs(cfg)
    if not isinstance(params, dict) or set(params) != set(specs):
        got = sorted(params) if isinstance(params, dict) else type(params).__name__
        raise ValueError(f"params: expected the keys of init_params(cfg), {sorted(specs)}, "
                         f"got {got}")
    for name, (shape, _) in specs.items():
        p = params[name]
        if not isinstance(p, np.ndarray) or p.shape != shape or p.dtype != dtype:
            got = (p.shape, p.dtype) if isinstance(p, np.ndarray) else type(p).__name__
            raise ValueError(f"params[{name!r}]: expected an array of shape {shape} and dtype "
                             f"{dtype} (cfg.dtype), got {got}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"params[{name!r}]: expected finite values, got "
                             f"{np.sum(~np.isfinite(p))} non-finite entries")
    x = _as_finite("x", x, ("N", cfg.K + 1, cfg.x_dim), dtype, "pixel values", bounds=(0, 1))
    N, K = x.shape[0], cfg.K
    u = _as_finite("u", u, (N, K, cfg.u_dim), dtype)
    if not isinstance(noise, dict) or set(noise) != {"eps", "w"}:
        got = sorted(noise) if isinstance(noise, dict) else type(noise).__name__
        raise ValueError(f"noise: expected a dict with keys ['eps', 'w'] (sample_noise), got {got}")
    noise = {"eps": _as_finite("noise['eps']", noise["eps"], (N, cfg.z_dim), dtype),
             "w": _as_finite("noise['w']", noise["w"], (N, K, cfg.z_dim), dtype)}
    return x, u, noise


def _check_weights(weights):
    """The caller's loss weights, None or {term: non-negative float} -> a dict of floats."""
    if weights is None:
        return {}
    if not isinstance(weights, dict):
        raise ValueError(f"weights: expected a dict of term -> float, got {type(weights).__name__}")
    if unknown := set(weights) - set(LOSS_TERMS):
        raise ValueError(f"weights: expected keys among {LOSS_TERMS}, got {sorted(unknown)}")
    return {name: _as_float(f"weights[{name!r}]", value, zero_ok=True)
            for name, value in weights.items()}


def _check_train_args(cfg, steps, rng, settings, state, checkpoint, checkpoint_every):
    """What `train` is given, but the data: -> steps and checkpoint_every as ints."""
    _check_types(cfg=cfg, settings=settings)
    steps = _as_int("steps", steps)
    if state is None:
        _check_types(rng=rng)
    elif rng is not None or not isinstance(state, TrainState):
        raise ValueError("state: expected a TrainState to resume (with rng=None: the state "
                         f"carries its generator), got state={type(state).__name__}, "
                         f"rng={type(rng).__name__}")
    if checkpoint is not None:
        _check_checkpointable(rng if state is None else state.rng)
    return steps, _as_int("checkpoint_every", checkpoint_every)


def _check_train_data(params, cfg, data):
    """The trajectories `train` draws its windows from, checked whole -> x (N, T+1, D),
    u (N, T, U) in cfg.dtype."""
    x, u = _windows(data)
    if x.ndim != 3 or x.shape[1] < cfg.K + 1:
        raise ValueError(f"data: expected trajectories x (N, T+1, D) with T >= K = {cfg.K}, "
                         f"got x of shape {x.shape}")
    _check_inputs(params, cfg, x[:1, :cfg.K + 1], u[:1, :cfg.K],
                  sample_noise(cfg, 1, np.random.default_rng(0)))
    x = _as_finite("x", x, x.shape, cfg.dtype, "pixel values", bounds=(0, 1))  # all of it, once
    return x, _as_finite("u", u, (x.shape[0], x.shape[1] - 1, cfg.u_dim), cfg.dtype)


def _check_checkpointable(rng):
    """Checkpoints store the generator's state as JSON: PCG64's (np.random.default_rng)."""
    if not isinstance(rng.bit_generator, np.random.PCG64):
        raise ValueError(f"rng: a checkpointed run needs a PCG64 generator "
                         f"(numpy.random.default_rng), got {type(rng.bit_generator).__name__}")



if __name__ == "__main__":
    from lab.cli import main    # the command line lives in the laboratory, lab/
    main()
