"""Tests of mse2c's losses (section 3): Bernoulli NLL, the two Gaussian KLs, Gershgorin.

Each loss is rebuilt another way and compared: the KLs against Monte Carlo, quadrature,
each other, an affine change of variables and centred differences; the stability loss
against a plain-loop reading of its docstring, the Gershgorin circle theorem and
centred differences; the Bernoulli NLL against the naive sigmoid formula. Inputs are
built constructively (never filtered), so every drawn example is a valid one.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from scipy import integrate, special

import mse2c
from lab import variants

F64 = np.float64
KINDS = ("gershgorin", "discrete")


def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def farray(shape, lo, hi):
    return arrays(F64, shape, elements=floats(lo, hi))


# ---------------------------------------------------------------------------
# Gaussian inputs, built constructively
# ---------------------------------------------------------------------------

@st.composite
def full_kl_inputs(draw, N=None, Z=None):
    """m1 (N, Z), S1 = L L^T + c I (N, Z, Z), m0, logvar0 (N, Z): always a valid KL."""
    N = draw(st.integers(1, 3)) if N is None else N
    Z = draw(st.integers(1, 4)) if Z is None else Z
    m1 = draw(farray((N, Z), -3.0, 3.0))
    L = draw(farray((N, Z, Z), -1.5, 1.5))
    c = draw(floats(0.1, 2.0))
    S1 = L @ np.swapaxes(L, -1, -2) + c * np.eye(Z)
    m0 = draw(farray((N, Z), -3.0, 3.0))
    logvar0 = draw(farray((N, Z), -2.0, 2.0))
    return m1, S1, m0, logvar0


@st.composite
def diag_kl_inputs(draw, N=None, Z=None):
    """m1, logvar1, m0, logvar0, all (N, Z)."""
    N = draw(st.integers(1, 3)) if N is None else N
    Z = draw(st.integers(1, 4)) if Z is None else Z
    return tuple(draw(farray((N, Z), -3.0, 3.0) if k % 2 == 0 else farray((N, Z), -2.0, 2.0))
                 for k in range(4))


def diag_matrix(logvar):
    """(N, Z) log-variances -> (N, Z, Z) diagonal covariances."""
    Z = logvar.shape[-1]
    return np.exp(logvar)[..., :, None] * np.eye(Z)


# ---------------------------------------------------------------------------
# Gaussian KL: value
# ---------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(full_kl_inputs(), st.booleans())
def test_kl_full_is_nonnegative_and_zero_for_identical_arguments(args, same):
    m1, S1, m0, logvar0 = args
    if same:
        m1, S1 = m0.copy(), diag_matrix(logvar0)
    kl, _ = mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)
    assert kl.shape == (m1.shape[0],)
    assert np.all(kl >= -1e-12)
    if same:
        assert np.all(np.abs(kl) < 1e-10)


@settings(max_examples=60, deadline=None)
@given(diag_kl_inputs(), st.booleans())
def test_kl_diag_is_nonnegative_and_zero_for_identical_arguments(args, same):
    m1, logvar1, m0, logvar0 = args
    if same:
        m1, logvar1 = m0.copy(), logvar0.copy()
    kl, _ = mse2c.kl_gaussian_diag(m1, logvar1, m0, logvar0)
    assert kl.shape == (m1.shape[0],)
    assert np.all(kl >= -1e-12)
    if same:
        assert np.all(np.abs(kl) < 1e-10)


def normal_logpdf(t, m, var):
    """log N(t; m, var), elementwise, written out: for numbers (scipy's frozen pdf costs
    ~100 us a call, too slow for the thousands of points an adaptive quadrature asks for)
    and for arrays."""
    return -0.5 * ((t - m) ** 2 / var + np.log(2.0 * np.pi * var))


def monte_carlo_kl(m1, S1, m0, logvar0, n, rng):
    """E_{x ~ N(m1, S1)}[log p1(x) - log p0(x)] for one sample, and its standard error,
    with the log densities written out (`normal_logpdf`) rather than taken from mse2c's
    formula.

    x = m1 + L e, e standard normal and S1 = L L^T, so that log p1(x) = sum_i log phi(e_i)
    - log det L (the change of variables); p0 is diagonal, a product of univariate normals."""
    L = np.linalg.cholesky(S1)
    e = rng.standard_normal((len(m1), n))          # samples in columns: (Z, n)
    x = m1[:, None] + L @ e
    log_p1 = normal_logpdf(e, 0.0, 1.0).sum(axis=0) - np.sum(np.log(np.diag(L)))
    log_p0 = normal_logpdf(x, m0[:, None], np.exp(logvar0)[:, None]).sum(axis=0)
    log_ratio = log_p1 - log_p0
    return log_ratio.mean(), log_ratio.std(ddof=1) / math.sqrt(n)


@settings(max_examples=15, deadline=None)
@given(full_kl_inputs(N=1))
def test_kl_full_matches_monte_carlo_within_six_standard_errors(args):
    m1, S1, m0, logvar0 = args
    kl, _ = mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)
    mean, se = monte_carlo_kl(m1[0], S1[0], m0[0], logvar0[0], 200_000,
                              np.random.default_rng(20240601))
    assert abs(kl[0] - mean) <= 6.0 * se + 1e-9


@settings(max_examples=10, deadline=None)
@given(diag_kl_inputs(N=1))
def test_kl_diag_matches_monte_carlo_within_six_standard_errors(args):
    m1, logvar1, m0, logvar0 = args
    kl, _ = mse2c.kl_gaussian_diag(m1, logvar1, m0, logvar0)
    mean, se = monte_carlo_kl(m1[0], np.diag(np.exp(logvar1[0])), m0[0], logvar0[0],
                              200_000, np.random.default_rng(7))
    assert abs(kl[0] - mean) <= 6.0 * se + 1e-9


def quadrature_kl(m1, var1, m0, var0):
    """1-D KL(N(m1, var1) || N(m0, var0)) = int p1 log(p1 / p0), by adaptive quadrature
    over m1 +- 30 standard deviations (the rest weighs less than e^-450)."""
    def integrand(t):
        log_p1 = normal_logpdf(t, m1, var1)
        return math.exp(log_p1) * (log_p1 - normal_logpdf(t, m0, var0))

    half = 30.0 * math.sqrt(var1)
    value, err = integrate.quad(integrand, m1 - half, m1 + half, points=[m1], limit=400,
                                epsabs=1e-14, epsrel=1e-11)
    return value, err


@settings(max_examples=30, deadline=None)
@given(floats(-3.0, 3.0), floats(-2.0, 2.0), floats(-3.0, 3.0), floats(-2.0, 2.0))
def test_kl_one_dimensional_matches_quadrature(m1, logvar1, m0, logvar0):
    value, err = quadrature_kl(m1, math.exp(logvar1), m0, math.exp(logvar0))
    assert err <= 1e-9
    arr = lambda v: np.array([[v]], F64)  # noqa: E731
    kl_diag, _ = mse2c.kl_gaussian_diag(arr(m1), arr(logvar1), arr(m0), arr(logvar0))
    kl_full, _ = mse2c.kl_gaussian_full_diag(arr(m1), arr(math.exp(logvar1))[None],
                                             arr(m0), arr(logvar0))
    for kl in (kl_diag[0], kl_full[0]):
        assert abs(kl - value) <= 1e-7 * abs(value) + 1e-12


@settings(max_examples=60, deadline=None)
@given(diag_kl_inputs())
def test_kl_diag_equals_kl_full_on_diagonal_covariances(args):
    m1, logvar1, m0, logvar0 = args
    kl_d, (dm1_d, dlogvar1_d, dm0_d, dlogvar0_d) = mse2c.kl_gaussian_diag(
        m1, logvar1, m0, logvar0)
    S1 = diag_matrix(logvar1)
    kl_f, (dm1_f, dS1_f, dm0_f, dlogvar0_f) = mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)
    scale = 1.0 + np.max(np.abs(kl_f))
    np.testing.assert_allclose(kl_d, kl_f, rtol=1e-12, atol=1e-12 * scale)
    for d, f in ((dm1_d, dm1_f), (dm0_d, dm0_f), (dlogvar0_d, dlogvar0_f)):
        np.testing.assert_allclose(d, f, rtol=1e-12, atol=1e-12 * (1.0 + np.max(np.abs(f))))
    # S1 = diag(exp(logvar1)): dKL/dlogvar1_i = dKL/dS1_ii * exp(logvar1_i), and the
    # gradient of a KL with a diagonal S1 and a diagonal target has no off-diagonal part.
    dS1_diag = np.diagonal(dS1_f, axis1=-2, axis2=-1)
    np.testing.assert_allclose(dlogvar1_d, dS1_diag * np.exp(logvar1), rtol=1e-12,
                               atol=1e-12 * (1.0 + np.max(np.abs(dlogvar1_d))))
    off = dS1_f * (1.0 - np.eye(m1.shape[-1]))
    assert np.all(np.abs(off) <= 1e-12 * (1.0 + np.max(np.abs(dS1_f))))


@st.composite
def affine_maps(draw, Z):
    """x -> P D x + c: a permutation P, an invertible diagonal D (either sign), a shift c.
    Returns the (Z, Z) matrix T = P D, c, and how it moves a diagonal log-variance."""
    perm = np.array(draw(st.permutations(range(Z))))
    magnitude = draw(farray((Z,), 0.2, 5.0))
    sign = np.where(draw(arrays(bool, (Z,))), -1.0, 1.0)
    d = sign * magnitude
    c = draw(farray((Z,), -3.0, 3.0))
    T = np.eye(Z)[perm] @ np.diag(d)
    return T, c, lambda logvar: (logvar + 2.0 * np.log(magnitude))[..., perm]


@settings(max_examples=60, deadline=None)
@given(st.data(), st.integers(1, 4))
def test_kl_invariant_under_permuted_diagonal_affine_map(data, Z):
    m1, S1, m0, logvar0 = data.draw(full_kl_inputs(Z=Z))
    T, c, move_logvar = data.draw(affine_maps(Z))
    kl, _ = mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)
    kl_mapped, _ = mse2c.kl_gaussian_full_diag(m1 @ T.T + c, T @ S1 @ T.T, m0 @ T.T + c,
                                               move_logvar(logvar0))
    np.testing.assert_allclose(kl_mapped, kl, rtol=1e-9, atol=1e-9)

    m1, logvar1, m0, logvar0 = data.draw(diag_kl_inputs(Z=Z))
    kl, _ = mse2c.kl_gaussian_diag(m1, logvar1, m0, logvar0)
    kl_mapped, _ = mse2c.kl_gaussian_diag(m1 @ T.T + c, move_logvar(logvar1), m0 @ T.T + c,
                                          move_logvar(logvar0))
    np.testing.assert_allclose(kl_mapped, kl, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------
# Gaussian KL: gradients by centred differences
# ---------------------------------------------------------------------------

H = 1e-6
GRAD_RTOL = 1e-6   # |numeric - analytic| <= GRAD_RTOL * max(1, max |analytic|), per gradient


def centred_difference(f, x, direction, h=H):
    """(f(x + h d) - f(x - h d)) / 2h, f scalar, x and d arrays of one shape."""
    return (f(x + h * direction) - f(x - h * direction)) / (2.0 * h)


def assert_gradient(f, x, analytic, directions):
    """For each direction d: d/dt f(x + t d) at 0 equals sum(analytic * d)."""
    tol = GRAD_RTOL * max(1.0, float(np.max(np.abs(analytic))))
    for d in directions:
        numeric = centred_difference(f, x, d)
        assert abs(numeric - np.sum(analytic * d)) <= tol


def unit_directions(shape):
    for index in np.ndindex(*shape):
        e = np.zeros(shape)
        e[index] = 1.0
        yield e


def symmetric_directions(shape):
    """(E_ij + E_ji) / 2 for i <= j, in every sample: S1 stays symmetric."""
    N, Z, _ = shape
    for n in range(N):
        for i in range(Z):
            for j in range(i, Z):
                e = np.zeros(shape)
                e[n, i, j] += 0.5
                e[n, j, i] += 0.5
                yield e


@settings(max_examples=40, deadline=None)
@given(full_kl_inputs())
def test_kl_full_gradients_match_centred_differences(args):
    m1, S1, m0, logvar0 = args
    weight = np.arange(1.0, m1.shape[0] + 1.0)      # distinct per-sample weights
    _, (dm1, dS1, dm0, dlogvar0) = mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)

    def total(m1=m1, S1=S1, m0=m0, logvar0=logvar0):
        return float(weight @ mse2c.kl_gaussian_full_diag(m1, S1, m0, logvar0)[0])

    w_vec, w_mat = weight[:, None], weight[:, None, None]
    assert_gradient(lambda v: total(m1=v), m1, w_vec * dm1, unit_directions(m1.shape))
    assert_gradient(lambda v: total(m0=v), m0, w_vec * dm0, unit_directions(m0.shape))
    assert_gradient(lambda v: total(logvar0=v), logvar0, w_vec * dlogvar0,
                    unit_directions(logvar0.shape))
    # S1 is read through its Cholesky factor (lower triangle) and its diagonal, so only
    # symmetric perturbations are meaningful; against those, sum(dS1 * Sym) is the slope.
    assert_gradient(lambda v: total(S1=v), S1, w_mat * dS1, symmetric_directions(S1.shape))


@settings(max_examples=40, deadline=None)
@given(diag_kl_inputs())
def test_kl_diag_gradients_match_centred_differences(args):
    weight = np.arange(1.0, args[0].shape[0] + 1.0)
    grads = mse2c.kl_gaussian_diag(*args)[1]
    for k in range(4):
        def total(v, k=k):
            call = list(args)
            call[k] = v
            return float(weight @ mse2c.kl_gaussian_diag(*call)[0])
        assert_gradient(total, args[k], weight[:, None] * grads[k],
                        unit_directions(args[k].shape))


# ---------------------------------------------------------------------------
# Cholesky factor of a rollout covariance (decoder_input="marginal")
# ---------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(full_kl_inputs(), st.integers(0, 2**32 - 1))
def test_cholesky_backward_matches_centred_differences(args, seed):
    """f(S) = sum(G * chol(S)), G any weights: its slope along every symmetric direction is
    sum(cholesky_backward(L, G) * d). G's upper triangle is set too: the factor holds zeros
    there, so it must not count."""
    S = args[1]
    G = np.random.default_rng(seed).uniform(-2.0, 2.0, S.shape)
    dS = variants.cholesky_backward(mse2c.cholesky(S, "test"), G)
    assert np.array_equal(dS, np.swapaxes(dS, -1, -2))
    assert_gradient(lambda v: float(np.sum(G * np.linalg.cholesky(v))), S, dS,
                    symmetric_directions(S.shape))


@settings(max_examples=20, deadline=None)
@given(full_kl_inputs(N=1))
def test_cholesky_factor_reproduces_its_matrix_and_refuses_a_bad_one(args):
    S = args[1]
    L = mse2c.cholesky(S, "prediction")
    assert np.allclose(L @ np.swapaxes(L, -1, -2), S, rtol=1e-12, atol=1e-12)
    assert np.all(np.triu(L[0], 1) == 0) and np.all(np.diagonal(L, axis1=-2, axis2=-1) > 0)
    for bad in (-S, S * np.nan):
        with pytest.raises(mse2c.DivergenceError, match="^prediction: .*not positive definite"):
            mse2c.cholesky(bad, "prediction")


# ---------------------------------------------------------------------------
# Stability loss
# ---------------------------------------------------------------------------

def stability_reference(X, kind, eps):
    """The docstring's definition, one row and one column at a time, in Python floats.
    -> loss (N,), row values (N, n) before the max."""
    N, n, _ = X.shape
    loss, rows = np.zeros(N), np.zeros((N, n))
    for s in range(N):
        for i in range(n):
            radius = 0.0
            for j in range(n):
                if j != i:
                    radius += abs(float(X[s, i, j]))
            centre = float(X[s, i, i])
            if kind == "gershgorin":
                row = centre + radius + eps
            else:
                row = abs(centre) + radius - 1.0 + eps
            rows[s, i] = row
            loss[s] += max(0.0, row)
    return loss, rows


def stability_subgradient_reference(X, kind, rows):
    """sign(X_ij) on active rows, and 1 on the diagonal for "gershgorin" (X_ii enters
    linearly there), by explicit loops."""
    N, n, _ = X.shape
    dX = np.zeros_like(X)
    for s in range(N):
        for i in range(n):
            if rows[s, i] > 0:
                for j in range(n):
                    dX[s, i, j] = 1.0 if (i == j and kind == "gershgorin") \
                        else float(np.sign(X[s, i, j]))
    return dX


@st.composite
def square_stacks(draw, lo=-1e3, hi=1e3):
    N = draw(st.integers(1, 3))
    n = draw(st.integers(1, 4))
    return draw(farray((N, n, n), lo, hi))


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 3), st.integers(1, 4), st.data(), st.sampled_from(KINDS),
       floats(1e-8, 1.0))
def test_stability_equals_loop_reference_anywhere_in_the_float_range(N, n, data, kind, eps):
    """Entries up to +-1.8e308: a row whose sum overflows is +inf in the module and in the
    Python-float loop alike, every other value agrees to round-off, and every subgradient
    is finite and the loop's on the rows clear of their kink (so the loss is >= 0 and never
    NaN)."""
    X = data.draw(arrays(F64, (N, n, n),
                         elements=st.floats(allow_nan=False, allow_infinity=False)))
    with np.errstate(over="ignore"):                # huge entries may overflow to +inf
        loss, dX = mse2c.stability_loss(X, kind, eps)
        scale = 1.0 + np.sum(np.abs(X), axis=(-2, -1))   # inf where the sum overflows
    ref_loss, rows = stability_reference(X, kind, eps)
    assert loss.shape == (N,) and np.all(np.isfinite(dX))
    np.testing.assert_array_equal(np.isinf(loss), np.isinf(ref_loss))
    finite = np.isfinite(ref_loss)
    assert np.all(np.abs(loss[finite] - ref_loss[finite]) <= 1e-12 * scale[finite])
    clear = np.isinf(rows) | (np.abs(rows) > 1e-12 * scale[:, None])
    ref_dX = stability_subgradient_reference(X, kind, rows)
    np.testing.assert_array_equal(dX[clear], ref_dX[clear])


@settings(max_examples=100, deadline=None)
@given(square_stacks(), st.sampled_from(KINDS), floats(1e-8, 1.0))
def test_stability_equals_loop_reference(X, kind, eps):
    loss, dX = mse2c.stability_loss(X, kind, eps)
    ref_loss, rows = stability_reference(X, kind, eps)
    # Round-off only: the row sums are computed in another order.
    scale = 1.0 + np.sum(np.abs(X), axis=(-2, -1))
    assert np.all(np.abs(loss - ref_loss) <= 1e-12 * scale)
    # Subgradients agree on every row not within round-off of its kink.
    ref_dX = stability_subgradient_reference(X, kind, rows)
    clear = np.abs(rows) > 1e-12 * scale[:, None]
    np.testing.assert_array_equal(dX[clear], ref_dX[clear])


def test_stability_is_finite_when_the_definition_is_finite():
    X = np.array([[[-1e308, 1e308], [0.0, -1.0]]])
    with np.errstate(over="ignore"):
        loss, _ = mse2c.stability_loss(X, "gershgorin", 1e-3)
    ref_loss, _ = stability_reference(X, "gershgorin", 1e-3)
    assert ref_loss[0] == pytest.approx(1e-3)
    assert loss[0] == pytest.approx(ref_loss[0])


@st.composite
def zero_loss_matrices(draw, kind):
    """(N, n, n) matrices whose every row satisfies its condition with a margin: draw the
    off-diagonal entries, then set the diagonal. -> X, eps, margin."""
    N = draw(st.integers(1, 3))
    n = draw(st.integers(1, 4))
    eps = draw(floats(1e-6, 0.3))
    margin = draw(floats(1e-3, 0.3))
    off = draw(farray((N, n, n), -2.0, 2.0)) * (1.0 - np.eye(n))
    radius = np.sum(np.abs(off), axis=-1)                               # (N, n)
    if kind == "gershgorin":
        diag = -(radius + eps + margin) - draw(farray((N, n), 0.0, 2.0))
    else:
        # Shrink each row to radius <= frac * budget, then |X_ii| fits in the rest.
        budget = 1.0 - eps - margin                                     # > 0.4
        frac = draw(farray((N, n), 0.0, 1.0))
        off = off * (frac * budget / np.maximum(radius, budget))[..., None]
        radius = np.sum(np.abs(off), axis=-1)
        sign = np.where(draw(arrays(bool, (N, n))), -1.0, 1.0)
        diag = sign * (budget - radius) * draw(farray((N, n), 0.0, 1.0))
    X = off + diag[..., :, None] * np.eye(n)
    return X, eps, margin


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_stability_is_zero_with_zero_subgradient_when_every_row_clears_its_bound(kind, data):
    X, eps, _ = data.draw(zero_loss_matrices(kind))
    loss, dX = mse2c.stability_loss(X, kind, eps)
    assert np.all(loss == 0) and np.all(dX == 0)


@st.composite
def near_stable_matrices(draw, kind):
    """Matrices near the loss's zero set, drawn without looking at their rows: a generic
    matrix G shifted left ("gershgorin": G - d I) or shrunk ("discrete": s G). -> X, eps."""
    N = draw(st.integers(1, 3))
    n = draw(st.integers(1, 4))
    G = draw(farray((N, n, n), -1.5, 1.5))
    eps = draw(floats(1e-6, 0.3))
    if kind == "gershgorin":
        return G - draw(floats(0.0, 6.0)) * np.eye(n), eps
    return draw(floats(0.0, 2.0)) * G, eps


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_zero_stability_loss_implies_its_eigenvalue_bound(kind, data):
    """What the loss is for, by Gershgorin's circle theorem, checked on the module's own
    verdict: where "gershgorin" is zero, every eigenvalue has Re <= -eps (continuous-time
    stable); where "discrete" is zero, every |eigenvalue| <= 1 - eps. A loss whose zero set
    were too large (a lost |.|, a sign, eps on the wrong side) would fail here."""
    X, eps = data.draw(near_stable_matrices(kind))
    loss, _ = mse2c.stability_loss(X, kind, eps)
    eigenvalues = np.linalg.eigvals(X[loss == 0])
    tol = 1e-9 * (1.0 + np.max(np.abs(X)))
    if kind == "gershgorin":
        assert np.all(eigenvalues.real <= -eps + tol)
    else:
        assert np.all(np.abs(eigenvalues) <= 1.0 - eps + tol)


MARGIN = 1e-2


@st.composite
def matrices_away_from_kinks(draw, kind):
    """X whose entries are >= MARGIN in magnitude (where |.| has its kink) and whose row
    values are >= MARGIN away from 0 (where max(0, .) has its kink). -> X, eps, active."""
    N = draw(st.integers(1, 3))
    n = draw(st.integers(1, 4))
    eps = draw(floats(1e-6, 0.1))
    active = draw(arrays(bool, (N, n)))
    sign = np.where(draw(arrays(bool, (N, n, n))), -1.0, 1.0)
    mag = draw(farray((N, n, n), MARGIN, 2.0))
    if kind == "discrete":
        # Inactive rows: entries of at most 0.2, so |X_ii| + radius <= 0.8 < 1 - eps - MARGIN.
        mag = np.where(active[..., None], mag, MARGIN + (mag - MARGIN) * (0.2 - MARGIN) / 2.0)
    eye = np.eye(n)
    X = sign * mag
    radius = np.sum(np.abs(X) * (1.0 - eye), axis=-1)
    value = draw(farray((N, n), MARGIN, 2.0))                # the row's distance from 0
    if kind == "gershgorin":
        diag = np.where(active, value, -value) - radius - eps   # the diagonal has no kink
    else:
        need = np.maximum(MARGIN, 1.0 - eps - radius + MARGIN)  # row >= MARGIN when active
        diag = np.where(active, need + value, np.abs(np.diagonal(X, axis1=-2, axis2=-1)))
        diag = diag * np.diagonal(sign, axis1=-2, axis2=-1)
    X = X * (1.0 - eye) + diag[..., :, None] * eye
    return X, eps, active


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_stability_gradient_matches_centred_differences_away_from_kinks(kind, data):
    X, eps, active = data.draw(matrices_away_from_kinks(kind))
    loss, dX = mse2c.stability_loss(X, kind, eps)
    _, rows = stability_reference(X, kind, eps)
    assert np.all(np.abs(rows) >= MARGIN / 2) and np.array_equal(rows > 0, active)
    h = 1e-5                                                  # far below MARGIN
    for index in np.ndindex(*X.shape):
        plus, minus = X.copy(), X.copy()
        plus[index] += h
        minus[index] -= h
        step = plus[index] - minus[index]                     # the step actually taken
        numeric = (mse2c.stability_loss(plus, kind, eps)[0].sum()
                   - mse2c.stability_loss(minus, kind, eps)[0].sum()) / step
        # Piecewise linear: exact up to the round-off of the loss values (<= ~1e-14).
        assert abs(numeric - dX[index]) <= 1e-8


def test_stability_subgradient_is_zero_at_zero_entries_and_at_threshold_rows():
    # Dyadic entries, so every row sum below is exact.
    eps = 0.125
    X = np.array([[[-1.0, 0.0, 0.5],       # gershgorin row: -1 + 0.5 + eps < 0, inactive
                   [0.25, 2.0, 0.0],       # active, with an exact zero entry
                   [0.5, -0.25, -0.875]]])  # -0.875 + 0.75 + 0.125 = 0: at the threshold
    loss, dX = mse2c.stability_loss(X, "gershgorin", eps)
    assert loss[0] == 2.0 + 0.25 + eps
    np.testing.assert_array_equal(dX[0], [[0, 0, 0], [1, 1, 0], [0, 0, 0]])

    X = np.array([[[0.0, 0.5, -0.25],      # discrete, active: 0.75 - 1 + 0.5 > 0
                   [0.25, 0.0, 0.25],      # 0.5 - 1 + 0.5 = 0: at the threshold
                   [0.0, 0.125, -2.0]]])   # active, with an exact zero entry
    loss, dX = mse2c.stability_loss(X, "discrete", 0.5)
    assert loss[0] == 0.25 + 1.625
    np.testing.assert_array_equal(dX[0], [[0, 1, -1], [0, 0, 0], [0, 1, -1]])


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=50, deadline=None)
@given(data=st.data(), eps=floats(1e-6, 1.0), eps_other=floats(1e-6, 1.0))
def test_stability_eps_adds_once_per_active_row(kind, data, eps, eps_other):
    # Row values (without eps) are >= MARGIN or <= -(1 + MARGIN): activity is the same
    # for every eps in (0, 1], so the loss moves by (eps - eps_other) per active row.
    X, _, active = data.draw(matrices_away_from_kinks(kind))
    n = X.shape[-1]
    eye = np.eye(n)
    radius = np.sum(np.abs(X) * (1.0 - eye), axis=-1)
    value = data.draw(farray(active.shape, MARGIN, 2.0))
    if kind == "gershgorin":
        diag = np.where(active, value, -1.0 - value) - radius
    else:
        sign = np.sign(np.diagonal(X, axis1=-2, axis2=-1))
        diag = sign * np.where(active, 1.0 + value + radius, 0.0)
        X = np.where(active[..., None], X, 0.0)              # inactive rows: all zero
    X = X * (1.0 - eye) + diag[..., :, None] * eye
    loss, dX = mse2c.stability_loss(X, kind, eps)
    loss_other, dX_other = mse2c.stability_loss(X, kind, eps_other)
    expected = active.sum(axis=-1) * (eps - eps_other)
    scale = 1.0 + np.sum(np.abs(X), axis=(-2, -1))
    assert np.all(np.abs((loss - loss_other) - expected) <= 1e-12 * scale)
    np.testing.assert_array_equal(dX, dX_other)


def test_stability_rejects_unknown_kind():
    with pytest.raises(ValueError, match=r"^kind:"):
        mse2c.stability_loss(np.zeros((1, 2, 2)), "continuous", 1e-3)


# ---------------------------------------------------------------------------
# Bernoulli NLL
# ---------------------------------------------------------------------------

@st.composite
def logits_and_targets(draw, bound):
    N = draw(st.integers(1, 3))
    D = draw(st.integers(1, 8))
    logits = draw(farray((N, D), -bound, bound))
    x = draw(farray((N, D), 0.0, 1.0))
    return logits, x


@settings(max_examples=100, deadline=None)
@given(logits_and_targets(20.0))
def test_bernoulli_equals_naive_formula_for_moderate_logits(case):
    logits, x = case
    nll, dlogits = mse2c.bernoulli_nll(logits, x)
    p = 1.0 / (1.0 + np.exp(-logits))
    naive = -np.sum(x * np.log(p) + (1.0 - x) * np.log(1.0 - p), axis=-1)
    # 1 - p loses ~1e-7 relative precision at |l| = 20: that bounds the naive side.
    np.testing.assert_allclose(nll, naive, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(dlogits, p - x, rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(logits_and_targets(700.0))
def test_bernoulli_in_place_equals_its_docstrings_plain_form(case):
    logits, x = case
    nll, dlogits = mse2c.bernoulli_nll(logits, x)
    plain = np.sum(np.logaddexp(0, logits) - x * logits, axis=-1)
    np.testing.assert_allclose(nll, plain, rtol=1e-12, atol=1e-12 * np.sum(np.abs(logits)))
    np.testing.assert_allclose(dlogits, special.expit(logits) - x, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=60, deadline=None)
@given(case=logits_and_targets(1e4))
def test_bernoulli_is_finite_for_huge_logits_and_its_gradient_is_sigmoid_minus_x(dtype, case):
    logits, x = (a.astype(dtype) for a in case)
    logits[0, 0] = dtype(1e4)                 # always include both extremes
    logits[-1, -1] = dtype(-1e4)
    nll, dlogits = mse2c.bernoulli_nll(logits, x)
    assert np.all(np.isfinite(nll)) and np.all(np.isfinite(dlogits))
    l64, x64 = logits.astype(F64), x.astype(F64)
    atol = 1e-6 if dtype == np.float32 else 1e-15
    np.testing.assert_allclose(dlogits, special.expit(l64) - x64, rtol=0, atol=atol)
    # Value against softplus in float64 (scipy's logaddexp-based log_expit).
    exact = np.sum(-x64 * special.log_expit(l64) - (1.0 - x64) * special.log_expit(-l64),
                   axis=-1)
    rtol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(nll, exact, rtol=rtol, atol=rtol * np.sum(np.abs(l64)))


@settings(max_examples=40, deadline=None)
@given(logits_and_targets(20.0))
def test_bernoulli_gradient_matches_centred_differences(case):
    logits, x = case
    weight = np.arange(1.0, logits.shape[0] + 1.0)
    _, dlogits = mse2c.bernoulli_nll(logits, x)
    assert_gradient(lambda v: float(weight @ mse2c.bernoulli_nll(v, x)[0]), logits,
                    weight[:, None] * dlogits, unit_directions(logits.shape))


# ---------------------------------------------------------------------------
# float32 in, float32 out
# ---------------------------------------------------------------------------

def test_every_loss_keeps_float32():
    rng = np.random.default_rng(3)
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    N, Z, D = 3, 2, 5
    logits, x = f32(N, D), rng.uniform(size=(N, D)).astype(np.float32)
    S1 = (np.eye(Z) + 0.1 * rng.standard_normal((N, Z, Z))).astype(np.float32)
    S1 = S1 @ np.swapaxes(S1, -1, -2)
    results = {
        "bernoulli_nll": mse2c.bernoulli_nll(logits, x),
        "kl_gaussian_diag": mse2c.kl_gaussian_diag(f32(N, Z), f32(N, Z), f32(N, Z), f32(N, Z)),
        "kl_gaussian_full_diag": mse2c.kl_gaussian_full_diag(f32(N, Z), S1, f32(N, Z),
                                                             f32(N, Z)),
        "gershgorin": mse2c.stability_loss(f32(N, Z, Z), "gershgorin", 1e-3),
        "discrete": mse2c.stability_loss(f32(N, Z, Z), "discrete", 1e-3),
    }
    for name, (value, grads) in results.items():
        grads = grads if isinstance(grads, tuple) else (grads,)
        assert value.dtype == np.float32, name
        assert all(g.dtype == np.float32 for g in grads), name


@pytest.mark.parametrize("eps", [0.0, -1e-3, True, "1e-3", math.inf])
def test_stability_rejects_a_non_positive_or_non_number_eps(eps):
    with pytest.raises(ValueError, match=r"^eps: expected a positive finite number"):
        mse2c.stability_loss(np.zeros((1, 2, 2)), "gershgorin", eps)
