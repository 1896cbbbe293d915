"""Tests of mse2c's input checks: bad input raises a ValueError that names the argument,
and float32 in gives float32 out.

Every case starts from one valid call on a small model and breaks exactly one thing, so
the error can only come from that thing.
"""

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import mse2c
from helpers import small_config as helpers_small_config
from lab import figures

N = 3


def small_config(**overrides):
    """The shared small model at K = 2: the messages below quote its shapes."""
    return helpers_small_config(**{"K": 2, **overrides})


def valid_call(cfg, seed=0):
    """params, x (N, K+1, D) in [0, 1], u (N, K, U), noise: a call that must succeed."""
    rng = np.random.default_rng(seed)
    params = mse2c.init_params(cfg, rng)
    noise = mse2c.sample_noise(cfg, N, rng)
    x = rng.uniform(size=(N, cfg.K + 1, cfg.x_dim)).astype(cfg.dtype)
    u = rng.standard_normal((N, cfg.K, cfg.u_dim)).astype(cfg.dtype)
    return {"params": params, "x": x, "u": u, "noise": noise}


def set_entry(array, index, value):
    array = array.copy()
    array[index] = value
    return array


def replace(d, key, value):
    return {**d, key: value}


def without(d, key):
    return {k: v for k, v in d.items() if k != key}


# Each case: (id, how to break the valid call, the message it must raise). The small
# config has N = 3, K + 1 = 3, D = 16, U = 2, Z = 2; "enc.0.W" is (16, 5).
BAD_CALLS = [
    ("x_wrong_ndim", lambda a: replace(a, "x", a["x"][0]),
     r"^x: expected a non-empty array of shape \(N, 3, 16\), got \(3, 16\)$"),
    ("x_wrong_horizon", lambda a: replace(a, "x", a["x"][:, :2]),
     r"^x: expected a non-empty array of shape \(N, 3, 16\), got \(3, 2, 16\)$"),
    ("x_wrong_pixels", lambda a: replace(a, "x", a["x"][..., :15]),
     r"^x: expected a non-empty array of shape \(N, 3, 16\), got \(3, 3, 15\)$"),
    ("x_nan", lambda a: replace(a, "x", set_entry(a["x"], (1, 2, 3), np.nan)),
     r"^x: expected finite values"),
    ("x_below_0", lambda a: replace(a, "x", set_entry(a["x"], (0, 1, 2), -0.01)),
     r"^x: expected pixel values in \[0, 1\]"),
    ("x_above_1", lambda a: replace(a, "x", set_entry(a["x"], (2, 0, 5), 1.01)),
     r"^x: expected pixel values in \[0, 1\]"),
    ("u_batch_mismatch", lambda a: replace(a, "u", a["u"][:2]),
     r"^u: expected a non-empty array of shape \(3, 2, 2\), got \(2, 2, 2\)$"),
    ("u_horizon_mismatch", lambda a: replace(a, "u", a["u"][:, :1]),
     r"^u: expected a non-empty array of shape \(3, 2, 2\), got \(3, 1, 2\)$"),
    ("u_action_size_mismatch", lambda a: replace(a, "u", a["u"][..., :1]),
     r"^u: expected a non-empty array of shape \(3, 2, 2\), got \(3, 2, 1\)$"),
    ("u_nan", lambda a: replace(a, "u", set_entry(a["u"], (0, 0, 0), np.nan)),
     r"^u: expected finite values"),
    ("u_inf", lambda a: replace(a, "u", set_entry(a["u"], (2, 1, 1), -np.inf)),
     r"^u: expected finite values"),
    ("noise_missing_w", lambda a: replace(a, "noise", without(a["noise"], "w")),
     r"^noise: expected a dict with keys \['eps', 'w'\]"),
    ("noise_not_a_dict", lambda a: replace(a, "noise", a["noise"]["eps"]),
     r"^noise: expected a dict"),
    ("noise_eps_wrong_shape", lambda a: replace(a, "noise", replace(a["noise"], "eps",
                                                                    a["noise"]["eps"][:2])),
     r"^noise\['eps'\]: expected a non-empty array of shape \(3, 2\), got \(2, 2\)$"),
    ("noise_w_wrong_shape", lambda a: replace(a, "noise", replace(a["noise"], "w",
                                                                  a["noise"]["w"][:, :1])),
     r"^noise\['w'\]: expected a non-empty array of shape \(3, 2, 2\), got \(3, 1, 2\)$"),
    ("noise_w_nan", lambda a: replace(a, "noise", replace(
        a["noise"], "w", set_entry(a["noise"]["w"], (0, 0, 0), np.nan))),
     r"^noise\['w'\]: expected finite values"),
    ("params_missing_key", lambda a: replace(a, "params", without(a["params"], "enc.0.W")),
     r"^params: expected the dict of init_params\(cfg\), keys \[.*\], got dict \[.*\]"),
    ("params_extra_key", lambda a: replace(a, "params", replace(a["params"], "enc.9.W",
                                                                np.zeros((1, 1)))),
     r"^params: expected the dict of init_params\(cfg\), keys \[.*\], got dict \[.*'enc\.9\.W'"),
    ("params_wrong_shape", lambda a: replace(a, "params", replace(
        a["params"], "enc.0.W", a["params"]["enc.0.W"][:, :4])),
     r"^params\['enc\.0\.W'\]: expected an array of shape \(16, 5\) and dtype float64 \(cfg's\), "
     r"got \(\(16, 4\), dtype\('float64'\)\)"),
    ("params_wrong_dtype", lambda a: replace(a, "params", replace(
        a["params"], "enc.0.W", a["params"]["enc.0.W"].astype(np.float32))),
     r"^params\['enc\.0\.W'\]: expected .* dtype float64 \(cfg's\), got \(\(16, 5\), "
     r"dtype\('float32'\)\)"),
    ("params_not_an_array", lambda a: replace(a, "params", replace(
        a["params"], "dec.0.b", a["params"]["dec.0.b"].tolist())),
     r"^params\['dec\.0\.b'\]: expected an array"),
    ("params_nan", lambda a: replace(a, "params", replace(
        a["params"], "trans.A.W", set_entry(a["params"]["trans.A.W"], (0, 0), np.nan))),
     r"^params\['trans\.A\.W'\]: expected finite values, got 1 non-finite entries$"),
    ("x_complex", lambda a: replace(a, "x", a["x"] + 0j),
     r"^x: expected a real numeric array, got dtype complex128$"),
    ("x_ragged", lambda a: replace(a, "x", [a["x"][0].tolist(), a["x"][1, :2].tolist()]),
     r"^x: expected an array of shape \(N, 3, 16\), got"),
]


@pytest.mark.parametrize("entry", ["forward", "loss_and_grads"])
@pytest.mark.parametrize("name, breaks, message", BAD_CALLS, ids=[c[0] for c in BAD_CALLS])
def test_bad_model_input_raises_value_error_naming_it(entry, name, breaks, message):
    cfg = small_config()
    args = valid_call(cfg)
    getattr(mse2c, entry)(cfg=cfg, **args)                  # the unbroken call succeeds
    with pytest.raises(ValueError, match=message):
        getattr(mse2c, entry)(cfg=cfg, **breaks(args))


@pytest.mark.parametrize("weights, message", [
    ([("prediction", 0.0)], r"^weights: expected a dict of term -> float, got list$"),
    ({"prediction": "0"}, r"^weights\['prediction'\]: expected a non-negative finite number"),
    ({"consistency": math.nan}, r"^weights\['consistency'\]: expected a non-negative finite"),
    ({"stability": -1.0}, r"^weights\['stability'\]: expected a non-negative finite"),
], ids=["list", "string", "nan", "negative"])
def test_bad_loss_weight_raises_value_error_naming_it(weights, message):
    cfg = small_config()
    with pytest.raises(ValueError, match=message):
        mse2c.loss_and_grads(cfg=cfg, weights=weights, **valid_call(cfg))


@pytest.mark.parametrize("entry", ["init_params", "sample_noise"])
def test_non_config_raises_value_error_naming_cfg(entry):
    args = (3,) if entry == "sample_noise" else ()
    with pytest.raises(ValueError, match=r"^cfg: expected a mse2c.Config, got dict\b"):
        getattr(mse2c, entry)(dataclasses.asdict(small_config()), *args,
                              np.random.default_rng(0))


def test_gradient_checker_rejects_bad_arguments():
    params = {"a": np.zeros(3)}
    f = lambda p: float(np.sum(p["a"] ** 2))  # noqa: E731
    with pytest.raises(ValueError, match=r"grads\['a'\]: expected float64 .* same shape"):
        mse2c.check_gradients(f, params, {"a": np.ones(1)})
    with pytest.raises(ValueError, match=r"^h: expected a positive finite number, got 0$"):
        mse2c.check_gradients(f, params, {"a": np.zeros(3)}, h=0)
    with pytest.raises(ValueError, match=r"^keys: expected a list of names"):
        mse2c.check_gradients(f, params, {"a": np.zeros(3)}, keys="a")


def test_gradient_checker_perturbs_non_contiguous_parameters():
    base = np.arange(12.0).reshape(3, 4)
    params = {"a": base[:, ::2]}                       # a strided view of base
    f = lambda p: float(np.sum(p["a"] ** 3))  # noqa: E731
    errors = mse2c.check_gradients(f, params, {"a": 3 * params["a"] ** 2})
    assert errors["a"] < 1e-9
    np.testing.assert_array_equal(base, np.arange(12.0).reshape(3, 4))   # restored


def test_unknown_loss_weight_raises_value_error_naming_weights():
    cfg = small_config()
    args = valid_call(cfg)
    mse2c.loss_and_grads(cfg=cfg, weights={"prediction": 0.0}, **args)
    with pytest.raises(ValueError, match=r"^weights: expected keys among .*'smoothness'"):
        mse2c.loss_and_grads(cfg=cfg, weights={"prediction": 0.0, "smoothness": 1.0}, **args)


@pytest.mark.parametrize("entry", ["forward", "loss_and_grads"])
def test_empty_batch_raises_value_error_naming_x(entry):
    cfg = small_config()
    args = valid_call(cfg)
    empty = {"params": args["params"], "x": args["x"][:0], "u": args["u"][:0],
             "noise": {k: v[:0] for k, v in args["noise"].items()}}
    with pytest.raises(ValueError, match=r"^x:"):
        getattr(mse2c, entry)(cfg=cfg, **empty)


BAD_CONFIGS = [
    ("unknown_transition", dict(transition="linear"), r"^transition: expected one of"),
    ("unknown_decoder", dict(decoder="conv"), r"^decoder: expected one of"),
    ("unknown_encoder", dict(encoder="deconv"), r"^encoder: expected one of"),
    ("unknown_stability", dict(stability="lyapunov"), r"^stability: expected one of"),
    ("unknown_A_form", dict(A_form="diagonal"), r"^A_form: expected one of"),
    ("unknown_dtype", dict(dtype="float16"), r"^dtype: expected one of"),
    ("K_zero", dict(K=0), r"^K: expected a positive int, got 0$"),
    ("K_float", dict(K=2.0), r"^K: expected a positive int, got 2\.0$"),
    ("K_bool", dict(K=True), r"^K: expected a positive int"),
    ("decode_chunk_zero", dict(decode_chunk=0), r"^decode_chunk: expected a positive int, got 0$"),
    ("sigma_w_negative", dict(sigma_w=-0.1), r"^sigma_w: expected a positive finite"),
    ("sigma_w_bool", dict(sigma_w=True), r"^sigma_w: expected a positive finite number, got True$"),
    ("encoder_hidden_int", dict(encoder_hidden=5), r"^encoder_hidden: expected a tuple"),
    ("transition_hidden_empty", dict(transition_hidden=()),
     r"^transition_hidden: expected at least one width"),
    ("conv_channels_empty", dict(encoder="conv", conv_channels=()),
     r"^encoder: 'conv' needs at least one width in conv_channels, got \(\)$"),
    ("sigma_w_nan", dict(sigma_w=math.nan), r"^sigma_w:"),
    ("lambda_consistency_negative", dict(lambda_consistency=-0.25), r"^lambda_consistency:"),
    ("lambda_stability_negative", dict(lambda_stability=-1.0), r"^lambda_stability:"),
    ("rank1_with_global", dict(A_form="rank1", transition="global"), r"^A_form: 'rank1'"),
    ("batch_norm_with_conv", dict(norm="batch", encoder="conv"), r"^norm: 'batch' applies to the dense"),
    ("orthogonal_with_deconv", dict(weight_init="orthogonal", decoder="deconv",
                                    transition_init="small"),
     r"^weight_init: 'orthogonal' applies to the dense networks"),
    ("orthogonal_with_the_identity_start", dict(weight_init="orthogonal"),
     r"^weight_init: 'orthogonal' .* takes transition_init='small', got 'identity'$"),
    ("batch_norm_with_nonlinear", dict(norm="batch", transition="nonlinear"),
     r"^norm: 'batch' takes its statistics over one pass"),
    ("batch_norm_in_chunks", dict(norm="batch", decode_chunk=4), r"decode_chunk=4 \(expected None\)"),
    ("unknown_norm", dict(norm="layer"), r"^norm: expected one of \('none', 'batch'\), got 'layer'(;|$)"),
    ("marginal_with_nonlinear", dict(decoder_input="marginal", transition="nonlinear"),
     r"^decoder_input: 'marginal' needs a linear transition's Sigma\^j \(3\), got transition='nonlinear'$"),
    ("deconv_not_square", dict(decoder="deconv", x_dim=15), r"^x_dim: decoder='deconv'"),
    ("deconv_side_not_divisible", dict(decoder="deconv", x_dim=36, deconv_channels=(8, 4)),
     r"^x_dim: decoder='deconv' needs a square image whose side is divisible by 2\^2, "
     r"got x_dim=36$"),
    ("deconv_side_not_divisible_three_layers",
     dict(decoder="deconv", x_dim=144, deconv_channels=(8, 4, 2)),
     r"^x_dim: .*2\^3, got x_dim=144$"),
]


@pytest.mark.parametrize("overrides, message", [c[1:] for c in BAD_CONFIGS],
                         ids=[c[0] for c in BAD_CONFIGS])
def test_bad_config_raises_value_error_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        small_config(**overrides)


@pytest.mark.parametrize("overrides", [dict(A_form="rank1"),
                                       dict(decoder="deconv", x_dim=64, deconv_channels=(8, 4)),
                                       dict(decoder="deconv", x_dim=36, deconv_channels=(4,))])
def test_near_miss_configs_build_a_model_that_runs(overrides):
    """Just inside what the checks allow: the config is accepted, and its model decodes
    images of its own size, with a finite loss and finite gradients."""
    cfg = small_config(**overrides)
    args = valid_call(cfg)
    out = mse2c.forward(cfg=cfg, **args)
    assert out["logits"].shape == (N, cfg.K + 1, cfg.x_dim)
    loss, grads, _ = mse2c.loss_and_grads(cfg=cfg, **args)
    assert math.isfinite(loss) and all(np.all(np.isfinite(g)) for g in grads.values())


@pytest.mark.parametrize("rng", [np.random.RandomState(0), 0, None],
                         ids=["RandomState", "int", "None"])
@pytest.mark.parametrize("call", ["init_params", "sample_noise"])
def test_non_generator_rng_raises_value_error_naming_rng(call, rng):
    cfg = small_config()
    args = (cfg, rng) if call == "init_params" else (cfg, N, rng)
    with pytest.raises(ValueError, match=r"^rng: expected a numpy Generator, got "):
        getattr(mse2c, call)(*args)


@pytest.mark.parametrize("n", [0, -1, 2.0, True], ids=["zero", "negative", "float", "bool"])
def test_sample_noise_rejects_a_non_positive_int_count(n):
    with pytest.raises(ValueError, match=r"^n: expected a positive int"):
        mse2c.sample_noise(small_config(), n, np.random.default_rng(0))


def test_float32_config_gives_float32_grads_and_python_float_loss_and_terms():
    cfg = small_config(dtype="float32")
    args = valid_call(cfg)
    loss, grads, terms = mse2c.loss_and_grads(cfg=cfg, **args)
    assert type(loss) is float and math.isfinite(loss)
    assert set(grads) == set(args["params"])
    for name, g in grads.items():
        assert g.dtype == np.float32 and g.shape == args["params"][name].shape, name
    assert set(terms) == {"reconstruction", "prediction", "kl_prior", "upper",
                          "consistency", "stability", "total"}
    assert all(type(v) is float for v in terms.values())
    assert loss == terms["total"]


def test_numpy_scalar_hyper_parameters_keep_float32():
    """np.float64 scalars would promote float32 arrays under NumPy 2: Config stores
    Python floats, and every gradient keeps the parameters' dtype."""
    cfg = small_config(dtype="float32", sigma_w=np.float64(0.3), gersh_eps=np.float64(0.01),
                       lambda_consistency=np.float64(0.5), lambda_stability=np.float64(2.0))
    assert all(type(getattr(cfg, name)) is float
               for name in ("sigma_w", "gersh_eps", "lambda_consistency", "lambda_stability"))
    loss, grads, _ = mse2c.loss_and_grads(cfg=cfg, **valid_call(cfg))
    assert type(loss) is float
    assert all(g.dtype == np.float32 for g in grads.values())
    loss_X, dX = mse2c.stability_loss(np.ones((2, 2, 2), np.float32), "discrete",
                                      np.float64(0.1))
    assert loss_X.dtype == np.float32 and dX.dtype == np.float32


@pytest.mark.parametrize("transition", ["locally_linear", "global", "nonlinear"])
def test_float32_config_gives_float32_forward_outputs(transition):
    cfg = small_config(dtype="float32", transition=transition)
    out = mse2c.forward(cfg=cfg, **valid_call(cfg))
    arrays = {k: v for k, v in out.items() if v is not None}
    assert {"mu", "logvar", "z", "mu_hat", "Sigma_hat", "z_hat", "logits"} <= set(arrays)
    for name, value in arrays.items():
        assert value.dtype == np.float32, name


def test_an_integer_is_a_number_where_a_float_is_expected():
    """Config(lambda_stability=1), TrainSettings(lr=1), adam_step(..., lr=1): taken as the
    float, exactly as 1.0 (a Python float, so float32 stays float32)."""
    cfg = mse2c.Config(lambda_stability=1, sigma_w=1, B_init=0)
    assert (cfg.lambda_stability, cfg.sigma_w, cfg.B_init) == (1.0, 1.0, 0.0)
    assert all(type(v) is float for v in (cfg.lambda_stability, cfg.sigma_w, cfg.B_init))
    assert mse2c.Config(lambda_stability=1) == mse2c.Config(lambda_stability=1.0)
    assert type(mse2c.TrainSettings(lr=1).lr) is float
    params = {"w": np.ones(3, np.float32)}
    by_int, by_float = dict(params), {"w": params["w"].copy()}
    state_int, state_float = mse2c.adam_init(by_int), mse2c.adam_init(by_float)
    mse2c.adam_step(by_int, {"w": np.ones(3, np.float32)}, state_int, lr=1)
    mse2c.adam_step(by_float, {"w": np.ones(3, np.float32)}, state_float, lr=1.0)
    np.testing.assert_array_equal(by_int["w"], by_float["w"])
    assert by_int["w"].dtype == np.float32


# --- the evaluation entries: evaluate, encode, predict_means, latent_map ---------------

def evaluation_call(cfg, seed=0):
    """params and a split x (N, K+1, D), u (N, K, U) that `evaluate` must score."""
    args = valid_call(cfg, seed)
    return args["params"], SimpleNamespace(x=args["x"], u=args["u"])


BAD_EVALUATIONS = [   # (id, the call on (params, cfg, data), the message it must raise)
    ("evaluate_arguments_swapped", lambda p, c, d: mse2c.evaluate(c, p, d),
     r"^params: expected the parameter dict, got a Config: the arguments are \(params, cfg"),
    ("evaluate_another_configs_params", lambda p, c, d: mse2c.evaluate(
        p, small_config(transition="global"), d),
     r"^params: expected the dict of init_params\(cfg\), keys \[.*'trans\.A'.*\], got dict"),
    ("evaluate_params_of_another_dtype", lambda p, c, d: mse2c.evaluate(
        {k: v.astype(np.float32) for k, v in p.items()}, c, d),
     r"^params\['[a-z.0-9A-Z]+'\]: expected an array of shape .* and dtype float64 \(cfg's\)"),
    ("evaluate_not_a_split", lambda p, c, d: mse2c.evaluate(p, c, d.x),
     r"^data: expected a split with x \(N, T\+1, 16\) and u \(N, T, 2\), such as data\.test, "
     r"got ndarray$"),
    ("evaluate_x_wrong_pixels", lambda p, c, d: mse2c.evaluate(
        p, c, SimpleNamespace(x=d.x[..., :15], u=d.u)),
     r"^data\.x: expected a non-empty array of shape \(N, T\+1, 16\), got \(3, 3, 15\)$"),
    ("evaluate_one_frame", lambda p, c, d: mse2c.evaluate(
        p, c, SimpleNamespace(x=d.x[:, :1], u=d.u[:, :0])),
     r"^data\.x: expected trajectories of at least 2 frames \(T >= 1\), got 1$"),
    ("evaluate_u_wrong_length", lambda p, c, d: mse2c.evaluate(
        p, c, SimpleNamespace(x=d.x, u=d.u[:, :1])),
     r"^data\.u: expected a non-empty array of shape \(3, 2, 2\), got \(3, 1, 2\)$"),
    ("evaluate_x_above_1", lambda p, c, d: mse2c.evaluate(
        p, c, SimpleNamespace(x=d.x + 1, u=d.u)),
     r"^data\.x: expected pixel values in \[0, 1\]"),
    ("encode_arguments_swapped", lambda p, c, d: mse2c.encode(c, p, d.x[:, 0]),
     r"^params: expected the parameter dict, got a Config"),
    ("encode_frames_not_flat", lambda p, c, d: mse2c.encode(p, c, d.x),
     r"^x: expected a non-empty array of shape \(M, 16\), got \(3, 3, 16\)$"),
    ("predict_means_another_configs_params", lambda p, c, d: mse2c.predict_means(
        p, small_config(transition="global"), np.zeros((3, 2)), d.u),
     r"^params: expected the dict of init_params\(cfg\)"),
    ("predict_means_z_wrong_size", lambda p, c, d: mse2c.predict_means(
        p, c, np.zeros((3, 3)), d.u),
     r"^z: expected a non-empty array of shape \(N, 2\), got \(3, 3\)$"),
    ("predict_means_u_batch_mismatch", lambda p, c, d: mse2c.predict_means(
        p, c, np.zeros((3, 2)), d.u[:2]),
     r"^u: expected a non-empty array of shape \(3, J, 2\), got \(2, 2, 2\)$"),
    ("predict_means_z_nan", lambda p, c, d: mse2c.predict_means(
        p, c, np.full((3, 2), np.nan), d.u),
     r"^z: expected finite values, got 6 non-finite entries$"),
    ("latent_map_another_configs_params", lambda p, c, d: mse2c.latent_map(
        p, mse2c.Config(K=2)), r"^params: expected the dict of init_params\(cfg\)"),
    ("latent_map_arguments_swapped", lambda p, c, d: mse2c.latent_map(c, p),
     r"^params: expected the parameter dict, got a Config: the arguments are \(params, cfg"),
    ("model_figure_arguments_swapped", lambda p, c, d: figures.model_figure(c, p, d),
     r"^params: expected the parameter dict, got a Config"),
    ("model_figure_a_whole_data_set", lambda p, c, d: figures.model_figure(
        p, c, SimpleNamespace(train=d, test=d)), r"^data: expected one split, such as data\.test"),
    ("model_figure_not_a_split", lambda p, c, d: figures.model_figure(p, c, d.x),
     r"^data: expected a split with x \(N, T\+1, 16\) and u"),
]


@pytest.mark.parametrize("call, message", [c[1:] for c in BAD_EVALUATIONS],
                         ids=[c[0] for c in BAD_EVALUATIONS])
def test_bad_evaluation_input_raises_value_error_naming_it(call, message):
    cfg = small_config()
    params, data = evaluation_call(cfg)
    mse2c.evaluate(params, cfg, data)                       # the unbroken call succeeds
    with pytest.raises(ValueError, match=message):
        call(params, cfg, data)


@pytest.mark.parametrize("entry", ["evaluate", "encode", "predict_means", "latent_map"])
@pytest.mark.parametrize("holder", ["TrainState", "Checkpoint"])
def test_a_state_or_checkpoint_in_place_of_params_is_named_with_what_to_give(entry, holder):
    """The usual slip after `train` or `load`: the holder of the parameters, not the dict;
    the ValueError names it and the attribute that holds them."""
    cfg = small_config() if entry != "latent_map" else mse2c.Config(K=2)
    params, data = evaluation_call(small_config())
    state = mse2c.new_state(cfg, np.random.default_rng(0))
    given = state if holder == "TrainState" else mse2c.Checkpoint(
        cfg, state, mse2c.TrainSettings(), 0, {})
    calls = {"evaluate": lambda p: mse2c.evaluate(p, cfg, data),
             "encode": lambda p: mse2c.encode(p, cfg, data.x[:, 0]),
             "predict_means": lambda p: mse2c.predict_means(p, cfg, np.zeros((3, 2)), data.u),
             "latent_map": lambda p: mse2c.latent_map(p, cfg)}
    calls[entry](state.params)                              # the dict itself succeeds
    hint = r"\(give state\.params\)" if holder == "TrainState" else r"\(give ckpt\.state\.params\)"
    with pytest.raises(ValueError, match=rf"^params: expected the dict of init_params\(cfg\), "
                                         rf"keys \[.*\], got {holder} {hint}$"):
        calls[entry](given)


def test_evaluate_and_predict_means_cast_their_inputs_to_the_configs_dtype():
    """float64 data under a float32 model: scored as the same data cast to float32, and the
    means come out float32 (float64 latents and actions would promote the rollout)."""
    cfg = small_config(dtype="float32")
    params, data = evaluation_call(cfg)
    wide = SimpleNamespace(x=data.x.astype(np.float64), u=data.u.astype(np.float64))
    assert wide.x.dtype == np.float64 and data.x.dtype == np.float32
    assert mse2c.evaluate(params, cfg, wide, horizon=2) == mse2c.evaluate(params, cfg, data,
                                                                          horizon=2)
    z = np.random.default_rng(1).standard_normal((N, cfg.z_dim))
    for hold in (True, False):
        means = mse2c.predict_means(params, cfg, z, wide.u, hold=hold)
        assert means.dtype == np.float32
        np.testing.assert_array_equal(means, mse2c.predict_means(
            params, cfg, z.astype(np.float32), data.u, hold=hold))


LAB_OPTIONS = [("norm", "batch"), ("weight_init", "orthogonal"), ("A_form", "rank1"),
               ("decoder_input", "mean"), ("decoder_input", "marginal"),
               ("transition", "nonlinear"), ("encoder", "conv")]


def test_without_lab_variants_the_laboratorys_options_are_refused_saying_what_to_import():
    """mse2c alone has the paper's model only: each option of lab/variants.py is refused,
    naming the field and the import that adds it; after `import lab.variants` each builds.
    In a fresh interpreter: this suite imports lab.variants (conftest.py)."""
    script = f"""
import mse2c
for field, value in {LAB_OPTIONS!r}:
    try:
        mse2c.Config(**{{field: value}}, transition_init="small")
    except ValueError as error:
        print(error)
import lab.variants
for field, value in {LAB_OPTIONS!r}:
    mse2c.Config(**{{field: value}}, transition_init="small")
print("built")
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            check=True, cwd=Path(__file__).resolve().parent.parent)
    lines = result.stdout.splitlines()
    assert len(lines) == len(LAB_OPTIONS) + 1 and lines[-1] == "built", result.stdout
    for (field, value), line in zip(LAB_OPTIONS, lines):
        assert re.fullmatch(rf"{field}: expected one of \(.*\), got '{value}'; the laboratory's "
                            r"options are there after `import lab\.variants`", line), line
