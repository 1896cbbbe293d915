"""The rollout and the loss assembled as the paper writes them."""

import subprocess
import sys

import numpy as np
import pytest

import mse2c
from helpers import generic_problem, small_config


def test_forward_exposes_the_rollout_with_documented_shapes():
    cfg = small_config(K=3, u_dim=1)
    params, x, u, noise = generic_problem(cfg, N=4)
    out = mse2c.forward(params, cfg, x, u, noise)
    N, K, Z, U, D = 4, 3, cfg.z_dim, cfg.u_dim, cfg.x_dim
    expected = {"mu": (N, K + 1, Z), "logvar": (N, K + 1, Z), "z": (N, Z), "A": (N, Z, Z),
                "B": (N, Z, U), "o": (N, Z), "mu_hat": (N, K, Z), "Sigma_hat": (N, K, Z, Z),
                "z_hat": (N, K, Z), "decoded": (N * (K + 1), Z), "logits": (N, K + 1, D)}
    assert set(out) == set(expected)
    assert {k: out[k].shape for k in expected} == expected
    # the latents the decoder scores: z_t, then the sampled predictions z^_{t+j} of (4)
    np.testing.assert_array_equal(out["decoded"].reshape(N, K + 1, Z),
                                  np.concatenate([out["z"][:, None], out["z_hat"]], axis=1))


def test_sample_is_the_reparameterised_encoder_mean():
    cfg = small_config(K=2)
    params, x, u, noise = generic_problem(cfg)
    out = mse2c.forward(params, cfg, x, u, noise)
    z = out["mu"][:, 0] + np.exp(0.5 * out["logvar"][:, 0]) * noise["eps"]
    np.testing.assert_allclose(out["z"], z, rtol=1e-14)


def test_rollout_recurrences_hold_step_by_step():
    """(2)-(4) rebuilt with explicit per-sample matrix products."""
    cfg = small_config(K=4)
    params, x, u, noise = generic_problem(cfg, N=2)
    out = mse2c.forward(params, cfg, x, u, noise)
    for n in range(2):
        A, B, o = out["A"][n], out["B"][n], out["o"][n]
        mean, Sigma, sample = out["mu"][n, 0], np.diag(np.exp(out["logvar"][n, 0])), out["z"][n]
        for j in range(cfg.K):
            mean = A @ mean + B @ u[n, j] + o
            Sigma = A @ Sigma @ A.T + cfg.sigma_w ** 2 * np.eye(cfg.z_dim)
            sample = A @ sample + B @ u[n, j] + o + cfg.sigma_w * noise["w"][n, j]
            np.testing.assert_allclose(out["mu_hat"][n, j], mean, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out["Sigma_hat"][n, j], Sigma, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out["z_hat"][n, j], sample, rtol=1e-12, atol=1e-14)


def test_sampled_rollout_has_the_law_of_the_mean_and_covariance_rollout():
    """Monte Carlo over eps and w with A, B, o held fixed: the samples (4) have mean (2)
    and covariance (3), within 6 standard errors."""
    rng = np.random.default_rng(0)
    n, K, Z, U = 200_000, 3, 2, 2
    A = np.array([[0.9, -0.4], [0.3, 0.7]])
    B = np.array([[1.0, 0.2], [-0.5, 0.8]])
    o = np.array([0.1, -0.2])
    mu, var = np.array([0.5, -1.0]), np.array([0.3, 0.05])
    u = np.broadcast_to(rng.uniform(-1, 1, (1, K, U)), (n, K, U))
    eps, w = rng.standard_normal((n, Z)), rng.standard_normal((n, K, Z))
    rep = lambda a: np.broadcast_to(a, (n,) + a.shape)  # noqa: E731
    mu_hat, Sigma_hat, z_hat, _ = mse2c.linear_rollout_forward(
        rep(A), rep(B), rep(o), rep(mu), rep(var), mu + np.sqrt(var) * eps, u, w, 0.2)
    for j in range(K):
        m, S = mu_hat[0, j], Sigma_hat[0, j]
        samples = z_hat[:, j]
        assert np.all(np.abs(samples.mean(0) - m) <= 6 * np.sqrt(np.diag(S) / n))
        centred = samples - m
        cov = centred.T @ centred / n
        se = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S ** 2) / n)
        assert np.all(np.abs(cov - S) <= 6 * se), (cov, S)


def test_first_step_of_a_long_horizon_equals_the_one_step_model():
    """Nothing depends on K but how far the rollout goes: parameter shapes agree, and the
    first step of K = 4 equals K = 1 (E2C) on the same first transition."""
    cfg4, cfg1 = small_config(K=4), small_config(K=1)
    params, x, u, noise = generic_problem(cfg4)
    assert {k: v.shape for k, v in mse2c.init_params(cfg1, np.random.default_rng(0)).items()} \
        == {k: v.shape for k, v in params.items()}
    out4 = mse2c.forward(params, cfg4, x, u, noise)
    out1 = mse2c.forward(params, cfg1, x[:, :2], u[:, :1],
                         {"eps": noise["eps"], "w": noise["w"][:, :1]})
    for key in ("mu_hat", "Sigma_hat", "z_hat"):
        np.testing.assert_allclose(out4[key][:, 0], out1[key][:, 0], rtol=1e-13)


def naive_bce(logits, x):
    p = 1 / (1 + np.exp(-logits))
    return -np.sum(x * np.log(p) + (1 - x) * np.log(1 - p), axis=-1)


def logaddexp_bce(logits, x):
    """(5) as -x log sigmoid(l) - (1 - x) log(1 - sigmoid(l)), each log through np.logaddexp:
    the naive formula above, but finite where a long rollout drives |l| past 37."""
    return np.sum(x * np.logaddexp(0, -logits) + (1 - x) * np.logaddexp(0, logits), axis=-1)


def full_kl(m1, S1, m0, S0):
    """KL between full-covariance Gaussians by inverse and slogdet: another route to (7)."""
    S0_inv = np.linalg.inv(S0)
    d = m0 - m1
    return 0.5 * (np.trace(S0_inv @ S1) + d @ S0_inv @ d - len(m1)
                  + np.linalg.slogdet(S0)[1] - np.linalg.slogdet(S1)[1])


def gersh_loop(X, eps):
    return sum(max(0.0, X[i, i] + sum(abs(X[i, j]) for j in range(len(X)) if j != i) + eps)
               for i in range(len(X)))


@pytest.mark.parametrize("stability", ["none", "gershgorin"])
def test_K1_loss_is_the_E2C_loss(stability):
    """E2C (Watter et al. 2015) written out for one transition, sample by sample: exactly
    E2C with stability="none", E2C plus the paper's Gershgorin term by default."""
    cfg = small_config(K=1, stability=stability, lambda_consistency=0.7,
                       lambda_stability=0.3, gersh_eps=0.2)
    params, x, u, noise = generic_problem(cfg, N=4)
    total, terms = mse2c.loss(params, cfg, x, u, noise)
    out = mse2c.forward(params, cfg, x, u, noise)
    rec, pred, kl, cons, stab = [], [], [], [], []
    for n in range(4):
        mu0, var0 = out["mu"][n, 0], np.exp(out["logvar"][n, 0])
        mu1, var1 = out["mu"][n, 1], np.exp(out["logvar"][n, 1])
        A, B, o = out["A"][n], out["B"][n], out["o"][n]
        z = mu0 + np.sqrt(var0) * noise["eps"][n]
        z1 = A @ z + B @ u[n, 0] + o + cfg.sigma_w * noise["w"][n, 0]
        logits = mse2c.decoder_forward(params, cfg, np.stack([z, z1]))[0]
        rec.append(naive_bce(logits[0], x[n, 0]))
        pred.append(naive_bce(logits[1], x[n, 1]))
        kl.append(full_kl(mu0, np.diag(var0), np.zeros(2), np.eye(2)))
        cons.append(full_kl(A @ mu0 + B @ u[n, 0] + o,
                            A @ np.diag(var0) @ A.T + cfg.sigma_w ** 2 * np.eye(2),
                            mu1, np.diag(var1)))
        stab.append(gersh_loop(A, 0.2) + gersh_loop(B, 0.2) if stability != "none" else 0.0)
    expected = {"reconstruction": np.mean(rec), "prediction": np.mean(pred),
                "kl_prior": np.mean(kl), "consistency": np.mean(cons), "stability": np.mean(stab)}
    for name, value in expected.items():
        assert terms[name] == pytest.approx(value, rel=1e-10, abs=1e-300), name
    assert total == pytest.approx(expected["reconstruction"] + expected["prediction"]
                                  + expected["kl_prior"] + 0.7 * expected["consistency"]
                                  + 0.3 * expected["stability"], rel=1e-10)
    assert (expected["stability"] > 0) == (stability != "none")


def discrete_loop(X, eps):
    """The spectral-radius twin of (8): sum_i max(0, |X_ii| + sum_{j != i} |X_ij| - 1 + eps)."""
    return sum(max(0.0, abs(X[i, i]) + sum(abs(X[i, j]) for j in range(len(X)) if j != i)
                   - 1.0 + eps) for i in range(len(X)))


STABILITY_LOOPS = {"gershgorin": gersh_loop, "discrete": discrete_loop}


def rebuilt_terms(params, cfg, x, u, noise):
    """Every term of the loss written out from the paper's equations, one sample at a time,
    from the module's network forward passes alone (the encoder, the transition network or
    the nonlinear transition's MLP, the decoder): -> the batch mean of each term."""
    K, Z, eye = cfg.K, cfg.z_dim, np.eye(cfg.z_dim)
    Sigma_W = cfg.sigma_w ** 2 * eye
    terms = {name: [] for name in mse2c.LOSS_TERMS}
    for n in range(x.shape[0]):
        mu, logvar, _ = mse2c.encoder_forward(params, cfg, x[n])      # Q_phi of every frame
        var = np.exp(logvar)                                           # (K+1, Z)
        z = mu[0] + np.sqrt(var[0]) * noise["eps"][n]                  # (1)
        if cfg.transition != "nonlinear":
            A, B, o = (m[0] for m in mse2c.transition_forward(params, cfg, z[None])[:3])
        mean, Sigma, sample = mu[0], np.diag(var[0]), z
        decoded, consistency = [z], 0.0     # what the decoder scores: z_t, then K predictions
        for j in range(1, K + 1):
            a, w = u[n, j - 1], noise["w"][n, j - 1]
            if cfg.transition == "nonlinear":
                # f(z, a) = z + B_init I a + g([z, a]) (identity start) or g (small start);
                # Q^j = N(f(z^_{t+j-1}, a_{t+j-1}), Sigma_W).
                g = mse2c.mlp_forward(params, cfg, "trans", np.concatenate([sample, a])[None],
                                      len(cfg.transition_hidden) + 1)[0][0]
                skip = sample + cfg.B_init * np.eye(Z, cfg.u_dim) @ a
                mean = g + (skip if cfg.transition_init == "identity" else 0.0)
                Sigma, sample = Sigma_W, mean + cfg.sigma_w * w
            else:
                mean = A @ mean + B @ a + o                            # (2)
                Sigma = A @ Sigma @ A.T + Sigma_W                      # (3)
                sample = A @ sample + B @ a + o + cfg.sigma_w * w      # (4)
            consistency += full_kl(mean, Sigma, mu[j], np.diag(var[j]))   # (7)
            if cfg.decoder_input == "marginal":                        # a draw of Q^j
                decoded.append(mean + np.linalg.cholesky(Sigma) @ w)
            else:
                decoded.append(mean if cfg.decoder_input == "mean" else sample)
        logits = mse2c.decoder_forward(params, cfg, np.stack(decoded))[0]  # (K+1, D)
        terms["reconstruction"].append(logaddexp_bce(logits[0], x[n, 0]))     # (5)
        terms["prediction"].append(sum(logaddexp_bce(logits[j], x[n, j])
                                       for j in range(1, K + 1)))
        terms["kl_prior"].append(full_kl(mu[0], np.diag(var[0]), np.zeros(Z), eye))  # (6)
        terms["consistency"].append(consistency)
        stability = 0.0
        if cfg.stability != "none" and cfg.transition != "nonlinear":
            loop = STABILITY_LOOPS[cfg.stability]                              # (8)
            stability = loop(A, cfg.gersh_eps) + (loop(B, cfg.gersh_eps)
                                                  if B.shape[0] == B.shape[1] else 0.0)
        terms["stability"].append(stability)
    return {name: float(np.mean(values)) for name, values in terms.items()}


MULTI_STEP_CASES = [  # K, and the model's options besides the small defaults
    (3, dict(stability="gershgorin")),
    (3, dict(stability="discrete", u_dim=1)),               # B not square: A alone
    (3, dict(A_form="rank1", stability="gershgorin")),
    (3, dict(transition="global", stability="discrete", encoder="conv", decoder="deconv")),
    (3, dict(transition="nonlinear", u_dim=3)),
    (2, dict(stability="none", decoder="deconv")),
    (2, dict(transition="nonlinear", transition_init="small")),
    (3, dict(decoder_input="mean", stability="gershgorin")),    # the predictions decode means
    (3, dict(decoder_input="mean", transition="global", A_form="full")),
    (3, dict(decoder_input="mean", transition="nonlinear")),
    (3, dict(decoder_input="marginal", stability="gershgorin")),  # they decode draws of Q^j
    (2, dict(decoder_input="marginal", transition="global", encoder="conv", decoder="deconv")),
]


@pytest.mark.parametrize("K, options", MULTI_STEP_CASES,
                         ids=["-".join(map(str, (K, *o.values()))) for K, o in MULTI_STEP_CASES])
def test_multi_step_loss_is_the_papers_loss_written_out(K, options):
    """The K-step loss rebuilt sample by sample: the mean and covariance rollouts (2), (3)
    and the sampled one (4) as matrix products, a Bernoulli term (5) for z_t and every
    z^_{t+j} (decoder_input="mean": every mean of Q^j; "marginal": mu^j + chol(Sigma^j) w_j),
    the prior KL (6) and a consistency KL (7) per step by inverse and slogdet,
    the stability term (8) by loops on A_t (and B_t when square). Every term and the
    weighted total agree with the module to 1e-10."""
    cfg = small_config(K=K, lambda_consistency=0.7, lambda_stability=0.3, gersh_eps=0.2,
                       **options)
    params, x, u, noise = generic_problem(cfg, N=4)
    total, terms = mse2c.loss(params, cfg, x, u, noise)
    expected = rebuilt_terms(params, cfg, x, u, noise)
    for name, value in expected.items():
        assert terms[name] == pytest.approx(value, rel=1e-10, abs=1e-300), name
    assert total == pytest.approx(expected["reconstruction"] + expected["prediction"]
                                  + expected["kl_prior"] + 0.7 * expected["consistency"]
                                  + 0.3 * expected["stability"], rel=1e-10)
    # The comparison has power: every term the model has is on.
    has_stability = cfg.stability != "none" and cfg.transition != "nonlinear"
    assert all(value > 0 for name, value in expected.items() if name != "stability")
    assert (expected["stability"] > 0) == has_stability


def test_decoding_the_means_frees_a_linear_model_of_the_rollout_noise():
    """decoder_input="mean": with a linear transition no term depends on w, the noise of
    (4); with the samples, or draws of Q^j, the prediction term does. The nonlinear
    transition's Q^j starts from the previous sample, so its prediction term keeps w."""
    for transition, depends in (("locally_linear", False), ("global", False), ("nonlinear", True)):
        for decoder_input in mse2c.DECODER_INPUTS:
            if (transition, decoder_input) == ("nonlinear", "marginal"):
                continue                             # refused: test_inputs
            cfg = small_config(K=3, transition=transition, decoder_input=decoder_input)
            params, x, u, noise = generic_problem(cfg)
            other = dict(noise, w=noise["w"] + 1.0)
            a, b = (mse2c.loss(params, cfg, x, u, n)[1] for n in (noise, other))
            expect = depends or decoder_input != "mean"
            assert (a["prediction"] != b["prediction"]) == expect, (transition, decoder_input)
            assert a["reconstruction"] == b["reconstruction"]


def rollout_draws(cfg, n, hold_eps, seed=5):
    """One window's forward n times over, w drawn anew each time, and eps too unless
    hold_eps (then z_t, A_t and Q^j are those of the first draw) -> out of forward."""
    params, x, u, _ = generic_problem(cfg, N=1)
    noise = mse2c.sample_noise(cfg, n, np.random.default_rng(seed))
    if hold_eps:
        noise["eps"][:] = noise["eps"][0]
    return mse2c.forward(params, cfg, np.repeat(x, n, axis=0), np.repeat(u, n, axis=0), noise)


def assert_law_is_q(out, tol=6.0):
    """The K predictions z^_{t+j} over the draws have Q^j's mean and covariance (Q^j of the
    first draw): each mean within tol standard errors, each covariance entry within tol of
    its standard error (the spread of the products x_p x_q over sqrt(n))."""
    z, n = out["z_hat"], out["z_hat"].shape[0]
    mean, Sigma = out["mu_hat"][0], out["Sigma_hat"][0]            # (K, Z), (K, Z, Z)
    assert np.all(np.abs(z.mean(axis=0) - mean) <= tol * np.sqrt(np.diagonal(Sigma, 0, 1, 2) / n))
    centred = z - mean
    products = centred[:, :, :, None] * centred[:, :, None, :]       # (n, K, Z, Z)
    assert np.all(np.abs(products.mean(axis=0) - Sigma) <= tol * products.std(axis=0) / np.sqrt(n))


def test_draws_of_q_have_its_law():
    """decoder_input="marginal" draws z^_{t+j} = mu^j + L_j w_j from Q^j itself, of any
    transition (here the locally linear one, A_t at z_t). The chain (4) from z_t has Q^j's
    law over eps and w when A, B, o are constants (the global transition); given z_t it has
    not: its covariance lacks A Sigma_0 A^T, the encoder's part."""
    n = 40_000
    assert_law_is_q(rollout_draws(small_config(K=3, decoder_input="marginal"), n, hold_eps=True))
    assert_law_is_q(rollout_draws(small_config(K=3, transition="global"), n, hold_eps=False))
    with pytest.raises(AssertionError):
        assert_law_is_q(rollout_draws(small_config(K=3, transition="global"), n, hold_eps=True))


@pytest.mark.parametrize("decoder", mse2c.DECODERS)
def test_decoding_in_chunks_changes_no_number(decoder):
    """decode_chunk is a speed knob: one image per decoder pass, a ragged last chunk
    and the whole batch at once give the same loss, terms and gradients."""
    results = []
    for chunk in (1, 4, 1000):
        cfg = small_config(K=2, decoder=decoder, decode_chunk=chunk)
        params, x, u, noise = generic_problem(cfg, N=5)
        results.append((mse2c.loss_and_grads(params, cfg, x, u, noise),
                        mse2c.loss(params, cfg, x, u, noise)))
    for (total, _, terms), (value, value_terms) in results:     # the same code path
        assert value == total and value_terms == terms
    (total, grads, terms), _ = results[-1]
    for (other_total, other_grads, other_terms), _ in results[:-1]:
        assert other_total == pytest.approx(total, rel=1e-13)
        assert other_terms == pytest.approx(terms, rel=1e-13)
        for name in grads:
            np.testing.assert_allclose(other_grads[name], grads[name], rtol=1e-11,
                                       atol=1e-13, err_msg=name)


def test_decoder_gradient_is_the_bound_gradient_alone():
    """theta gets only L_upper's gradient: changing lambda_1, lambda_2 leaves it as it is,
    while the encoder's gradient changes."""
    cfg = small_config(K=3, gersh_eps=0.5)
    params, x, u, noise = generic_problem(cfg)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)
    _, other, _ = mse2c.loss_and_grads(params, cfg, x, u, noise,
                                       {"consistency": 5.0, "stability": 3.0})
    dec = [k for k in grads if k.startswith("dec")]
    assert dec and all(np.array_equal(grads[k], other[k]) for k in dec)
    assert not np.allclose(grads["enc.0.W"], other["enc.0.W"])


def test_orthogonal_init_gives_orthogonal_weights_and_pytorchs_biases():
    """weight_init="orthogonal" (with transition_init="small", the public code's start):
    each dense W (I, O) has orthonormal columns (rows when I < O), its biases lie in
    +-1/sqrt(I); a BatchNorm starts at gamma 1, beta 0, running mean 0 and variance 1; the
    He init's weights are not orthogonal."""
    cfg = small_config(weight_init="orthogonal", transition_init="small", norm="batch",
                       encoder_hidden=(20, 3))
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    dense = [k for k in params if k.endswith(".W")]
    assert len(dense) == 9                       # enc 3, dec 2, the trunk 1, the heads A, B, o
    for name in dense:
        W = params[name]
        gram = W.T @ W if W.shape[0] >= W.shape[1] else W @ W.T
        np.testing.assert_allclose(gram, np.eye(len(gram)), atol=1e-12)
        assert np.all(np.abs(params[name[:-1] + "b"]) <= 1 / np.sqrt(W.shape[0]))
    for part, value in (("bn_gamma", 1), ("bn_beta", 0), ("bn_mean", 0), ("bn_var", 1)):
        layers = [v for k, v in params.items() if k.endswith(part)]
        assert len(layers) == 4 and all(np.all(v == value) for v in layers), part
    W = mse2c.init_params(small_config(encoder_hidden=(20, 3)), np.random.default_rng(0))["enc.1.W"]
    assert not np.allclose(W.T @ W, np.eye(3), atol=0.1)


def test_global_transition_is_one_free_A_B_o_for_every_sample():
    cfg = small_config(K=3, transition="global")
    params, x, u, noise = generic_problem(cfg)
    out = mse2c.forward(params, cfg, x, u, noise)
    for name in ("A", "B", "o"):
        for n in range(x.shape[0]):
            np.testing.assert_array_equal(out[name][n], params[f"trans.{name}"])
    assert not any(k.startswith("trans.0") for k in params)


def test_rank_one_A_is_identity_plus_rank_one():
    cfg = small_config(K=2, A_form="rank1")
    params, x, u, noise = generic_problem(cfg)
    A = mse2c.forward(params, cfg, x, u, noise)["A"]
    # Z = 2: rank one means det(A - I) = 0, measured against the entries' scale.
    D = A - np.eye(cfg.z_dim)
    assert np.all(np.abs(np.linalg.det(D)) <= 1e-10 * np.sum(D * D, axis=(1, 2)))
    assert np.all(np.sum(D * D, axis=(1, 2)) > 0)


def test_nonlinear_transition_steps_a_residual_mlp_with_covariance_sigma_w():
    cfg = small_config(K=3, transition="nonlinear")
    params, x, u, noise = generic_problem(cfg)
    out = mse2c.forward(params, cfg, x, u, noise)
    assert out["A"] is None and out["B"] is None and out["o"] is None
    previous = out["z"]
    for j in range(cfg.K):
        g, _ = mse2c.mlp_forward(params, cfg, "trans", np.concatenate([previous, u[:, j]], 1),
                                 len(cfg.transition_hidden) + 1)
        assert cfg.transition_init == "identity" and cfg.u_dim == cfg.z_dim
        f = previous + cfg.B_init * u[:, j] + g          # the skip of the identity start
        np.testing.assert_allclose(out["mu_hat"][:, j], f, rtol=1e-13)
        np.testing.assert_allclose(out["z_hat"][:, j], f + cfg.sigma_w * noise["w"][:, j],
                                   rtol=1e-13)
        np.testing.assert_array_equal(out["Sigma_hat"][:, j],
                                      np.broadcast_to(cfg.sigma_w ** 2 * np.eye(2), (3, 2, 2)))
        previous = out["z_hat"][:, j]
    assert mse2c.loss(params, cfg, x, u, noise)[1]["stability"] == 0.0


@pytest.mark.parametrize("kind", ["gershgorin", "discrete"])
@pytest.mark.parametrize("u_dim, covers_B", [(2, True), (1, False)])
def test_stability_covers_B_only_when_it_is_square(u_dim, covers_B, kind):
    cfg = small_config(K=2, u_dim=u_dim, gersh_eps=0.5, stability=kind)
    params, x, u, noise = generic_problem(cfg)
    out = mse2c.forward(params, cfg, x, u, noise)
    expected = mse2c.stability_loss(out["A"], kind, 0.5)[0]
    if covers_B:
        expected = expected + mse2c.stability_loss(out["B"], kind, 0.5)[0]
    assert mse2c.loss(params, cfg, x, u, noise)[1]["stability"] == pytest.approx(
        float(np.mean(expected)), rel=1e-12)


def test_stability_none_contributes_nothing():
    cfg = small_config(K=2, stability="none")
    params, x, u, noise = generic_problem(cfg)
    assert mse2c.loss(params, cfg, x, u, noise)[1]["stability"] == 0.0


def test_same_generator_same_numbers_and_the_global_rng_is_never_touched():
    """Randomness is explicit: init_params and sample_noise draw from the Generator they are
    given, the loss draws nothing, and numpy's global RNG keeps its state throughout."""
    cfg = small_config(K=2)
    before = np.random.get_state()[1].copy()
    runs = []
    for seed in (3, 3, 4):
        rng = np.random.default_rng(seed)
        params = mse2c.init_params(cfg, rng)
        noise = mse2c.sample_noise(cfg, 3, rng)
        x = rng.random((3, cfg.K + 1, cfg.x_dim))
        u = rng.uniform(-1, 1, (3, cfg.K, cfg.u_dim))
        runs.append(mse2c.loss_and_grads(params, cfg, x, u, noise))
    (total, grads, _), (again, grads_again, _), (other, _, _) = runs
    assert total == again != other
    assert all(np.array_equal(grads[k], grads_again[k]) for k in grads)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_import_has_no_side_effects():
    result = subprocess.run([sys.executable, "-c", "import mse2c"], capture_output=True,
                            text=True, check=True)
    assert result.stdout == "" and result.stderr == ""


def test_lambda_1_defaults_to_8_and_to_40_at_K_1():
    assert mse2c.Config(K=1).lambda_consistency == mse2c.LAMBDA_CONSISTENCY_K1 == 40.0
    assert mse2c.Config(K=2).lambda_consistency == mse2c.LAMBDA_CONSISTENCY == 8.0
    assert mse2c.Config(K=1, lambda_consistency=0.25).lambda_consistency == 0.25
    assert mse2c.default_weights(mse2c.Config(K=1))["consistency"] == 40.0


def test_nonlinear_transition_starts_near_z_plus_B_init_a_or_is_a_plain_mlp():
    """identity: f = z + B_init a + g, g smaller than a step at the start (about half of
    its RMS); small: f = g, E2C's MLP, far from z + B_init a."""
    rng = np.random.default_rng(0)
    z, a = rng.standard_normal((500, 2)), rng.uniform(-3, 3, (500, 2))
    rms = lambda v: float(np.sqrt(np.mean(v * v)))
    for init in mse2c.TRANSITION_INITS:
        cfg = mse2c.Config(K=1, transition="nonlinear", transition_init=init, dtype="float64")
        params = mse2c.init_params(cfg, rng)
        f = mse2c.predict_means(params, cfg, z, a[:, None])[:, 0]
        g, _ = mse2c.mlp_forward(params, cfg, "trans", np.concatenate([z, a], 1),
                                 len(cfg.transition_hidden) + 1)
        if init == "identity":
            np.testing.assert_allclose(f, z + cfg.B_init * a + g, rtol=1e-12)
            assert rms(g) < 0.8 * rms(cfg.B_init * a)
        else:
            np.testing.assert_array_equal(f, g)
            assert rms(f - (z + cfg.B_init * a)) > 2 * rms(cfg.B_init * a)
