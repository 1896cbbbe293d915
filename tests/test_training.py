"""Training: the loop lowers the loss, divergence is caught, checkpoints are exact."""

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

import mse2c
import planar
from helpers import small_config
from lab import variants


def toy_data(seed=0, n=24, T=5, D=16):
    """Binary 'images' whose bright pixel moves with the action: a learnable toy world."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, (n, T, 2)).astype(np.float32)
    position = rng.integers(0, D, size=n)[:, None] + np.concatenate(
        [np.zeros((n, 1)), np.cumsum(np.rint(2 * u[:, :, 0]), axis=1)], axis=1)
    x = np.zeros((n, T + 1, D), np.float32)
    np.put_along_axis(x, (position.astype(int) % D)[..., None], 1.0, axis=2)
    x[:, :, :4] = 1.0                                   # a fixed 'background'
    return SimpleNamespace(x=x, u=u)


def _settings(**overrides):
    """TrainSettings for the small models: no transition freeze unless asked for."""
    return mse2c.TrainSettings(**{"freeze_transition": 0, **overrides})


def small_f32(**overrides):
    return small_config(**{"dtype": "float32", "K": 2, **overrides})


def run(cfg, steps, seed=0, data=None, **kwargs):
    settings = kwargs.pop("settings", _settings(batch=8, eval_every=0))
    return mse2c.train(cfg, toy_data() if data is None else data, steps,
                       np.random.default_rng(seed), settings, verbose=False, **kwargs)


@pytest.mark.slow
def test_training_lowers_every_loss_term():
    """400 steps on the toy world, in windows of 40 steps. The bound's data terms, the
    stability term and the totals fall from their first window to below 0.8 of it (0.5 for
    stability). The two KL terms start at ~0, the value of an encoder that carries no
    information, rise as it begins to, and then fall: their last window is below
    their peak (0.9)."""
    cfg = small_f32(stability="discrete")
    state = run(cfg, 400, settings=_settings(batch=16, lr=3e-3, eval_every=0))
    windows = {k: np.asarray(v).reshape(10, 40).mean(axis=1) for k, v in state.curves.items()}
    for name in ("reconstruction", "prediction", "upper", "total"):
        assert windows[name][-1] < 0.8 * windows[name][0], (name, windows[name])
    assert windows["stability"][-1] < 0.5 * windows["stability"][0], windows["stability"]
    for name in ("kl_prior", "consistency"):
        assert windows[name][-1] < 0.9 * windows[name].max(), (name, windows[name])


def test_same_seed_gives_bit_identical_runs_and_metrics():
    cfg = small_f32()
    data = toy_data()
    a, b = run(cfg, 30, seed=3), run(cfg, 30, seed=3)
    assert all(np.array_equal(a.params[k], b.params[k]) for k in a.params)
    assert a.curves == b.curves
    assert mse2c.evaluate(a.params, cfg, data, horizon=3) == \
        mse2c.evaluate(b.params, cfg, data, horizon=3)
    c = run(cfg, 30, seed=4)
    assert not np.array_equal(a.params["enc.0.W"], c.params["enc.0.W"])


def test_checkpoint_reloads_a_model_with_bit_identical_losses(tmp_path):
    cfg = small_f32()
    data = toy_data()
    state = run(cfg, 15)
    path = tmp_path / "model.npz"
    mse2c.save(path, cfg, state, _settings(batch=8), 15, {"note": "x"})
    ckpt = mse2c.load(path)
    assert ckpt._fields == ("cfg", "state", "settings", "steps", "info")
    assert ckpt.cfg == cfg and ckpt.steps == 15 and ckpt.info == {"note": "x"}
    assert ckpt.state.step == 15 and ckpt.state.curves == state.curves
    noise = mse2c.sample_noise(cfg, 4, np.random.default_rng(0))
    x, u = data.x[:4, :3], data.u[:4, :2]
    assert mse2c.loss(ckpt.state.params, cfg, x, u, noise) == mse2c.loss(state.params, cfg, x, u, noise)
    for group in ("m", "v"):
        assert all(np.array_equal(ckpt.state.adam[group][k], state.adam[group][k])
                   for k in state.params)


@pytest.mark.parametrize("options", [dict(transition="global"), dict(norm="batch")])
def test_a_run_stopped_mid_way_resumes_bit_for_bit_from_its_checkpoint(tmp_path, options):
    """A 20-step run killed at step 10 (a KeyboardInterrupt from the callback) leaves its
    step-8 checkpoint; resumed from it, it ends with the parameters (a BatchNorm's running
    statistics among them), Adam moments, generator state, curves and evaluations of the
    uninterrupted run, to the bit."""
    cfg = small_f32(**options)
    settings = _settings(batch=8, eval_every=5, freeze_transition=9)   # spans the checkpoint
    data = toy_data()
    straight = run(cfg, 20, settings=settings, eval_data=data)

    def killed_at_10(state, terms):
        if state.step == 10:
            raise KeyboardInterrupt

    path = tmp_path / "ckpt.npz"
    with pytest.raises(KeyboardInterrupt):
        run(cfg, 20, settings=settings, eval_data=data, checkpoint=path, checkpoint_every=4,
            callback=killed_at_10)
    ckpt = mse2c.load(path)
    assert ckpt.state.step == 8 and ckpt.steps == 20
    resumed = mse2c.train(ckpt.cfg, data, ckpt.steps, None, ckpt.settings, state=ckpt.state,
                          eval_data=data, verbose=False)
    assert resumed.step == 20
    for name in straight.params:
        assert np.array_equal(resumed.params[name], straight.params[name])
        assert np.array_equal(resumed.adam["m"][name], straight.adam["m"][name])
        assert np.array_equal(resumed.adam["v"][name], straight.adam["v"][name])
    assert resumed.adam["t"] == straight.adam["t"]
    assert straight.adam["t"] == {k: 0 if mse2c.is_buffer(k) else 11 if k.startswith("trans.")
                                  else 20 for k in straight.params}
    assert resumed.rng.bit_generator.state == straight.rng.bit_generator.state
    assert resumed.curves == straight.curves and resumed.evals == straight.evals


def test_the_evaluations_along_the_way_are_both_protocols_and_on_planar_the_map(tmp_path):
    """Every eval_every steps and at the end: both metrics under both protocols, each what
    `evaluate` gives on the first test trajectories; a Planar model of Z = 2 adds its map's
    quality, `planar.map_quality` of its `latent_map`."""
    data = toy_data()
    cfg = small_f32()
    state = run(cfg, 5, settings=_settings(batch=8, eval_every=2), eval_data=data)
    assert list(state.evals) == ["step", *mse2c.EVAL_NAMES] and state.evals["step"] == [2, 4, 5]
    expected = mse2c.evaluate(state.params, cfg, data, horizon=1)
    assert [state.evals[name][-1] for name in mse2c.EVAL_NAMES] == [
        expected[name]["mean"] for name in mse2c.EVAL_NAMES]
    planar_cfg = small_f32(x_dim=planar.PIXELS, encoder_hidden=(4,), decoder_hidden=(4,))
    params = mse2c.init_params(planar_cfg, np.random.default_rng(0))
    quick = mse2c._quick_eval(params, planar_cfg, planar.load_dataset(4, 3, cache_dir=tmp_path).test)
    assert {k: quick[k] for k in ("unfolded", "affine_r2")} == planar.map_quality(
        *mse2c.latent_map(params, planar_cfg))


def test_batchnorm_running_statistics_follow_the_batches_and_evaluation_reads_them():
    """After each step every running mean and variance has moved BN_MOMENTUM of the way to
    that step's batch statistics (the first layer's rebuilt from the batch, the variance
    unbiased); Adam leaves them alone; evaluation normalises by them, so an image encodes
    the same alone as in any batch, where a training pass depends on the batch."""
    cfg, data = small_f32(norm="batch"), toy_data()
    seen = []
    state = mse2c.new_state(cfg, np.random.default_rng(0))
    before = {k: v.copy() for k, v in state.params.items()}
    rng = state.rng

    def callback(state, terms):
        seen.append({k: v.copy() for k, v in state.params.items()})

    batch_rng = np.random.default_rng(0)
    batch_rng.bit_generator.state = rng.bit_generator.state
    xb, _ = mse2c.draw_batch(data.x, data.u, cfg.K, 8, batch_rng)
    mse2c.train(cfg, data, 2, settings=_settings(batch=8, eval_every=0), state=state,
                verbose=False, callback=callback)
    pre = xb.reshape(-1, cfg.x_dim) @ before["enc.0.W"] + before["enc.0.b"]
    np.testing.assert_allclose(seen[0]["enc.0.bn_mean"], 0.1 * pre.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(seen[0]["enc.0.bn_var"], 0.9 + 0.1 * pre.var(axis=0, ddof=1),
                               rtol=1e-5)
    assert state.adam["t"]["enc.0.bn_mean"] == 0 and not np.any(state.adam["m"]["enc.0.bn_var"])
    images = data.x[:4, 0]
    alone = mse2c.encode(state.params, cfg, images[:1])[0]
    np.testing.assert_allclose(mse2c.encode(state.params, cfg, images)[0][:1], alone, rtol=1e-5)
    assert mse2c.training_notes() is None                   # here, outside a training pass
    with mse2c._training_pass():                            # as loss_and_grads and train do
        trained = [mse2c.encoder_forward(state.params, cfg, b)[0][:1] for b in (images, images[:2])]
    assert not np.allclose(trained[0], trained[1])


def test_checkpoint_is_written_atomically(tmp_path, monkeypatch):
    """A write that fails half-way leaves the previous checkpoint intact and no
    temporary file behind."""
    cfg = small_f32()
    state = run(cfg, 3)
    path = tmp_path / "ckpt.npz"
    mse2c.save(path, cfg, state)
    before = path.read_bytes()

    def broken_savez(f, **arrays):
        f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(mse2c.np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        mse2c.save(path, cfg, run(cfg, 4))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.npz"]


@pytest.fixture
def checkpoint_file(tmp_path):
    cfg = small_f32()
    path = tmp_path / "ckpt.npz"
    mse2c.save(path, cfg, run(cfg, 3))
    return path


def _rewrite(path, **changes):
    """The checkpoint at path with some arrays replaced (None: removed)."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {name: f[name] for name in f.files}
    for name, value in changes.items():
        name = name.replace("__", "/")
        if value is None:
            del arrays[name]
        else:
            arrays[name] = value
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _flip_a_byte_of_the_params(path):
    data = bytearray(path.read_bytes())
    i = data.index(b"param/enc.0.W") + 200       # inside that array's stored bytes
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _meta_with(path, **changes):
    """The checkpoint's meta JSON with some fields replaced by raw JSON text."""
    with np.load(path, allow_pickle=False) as f:
        meta = str(f["meta"])
    for key, text in changes.items():
        meta = re.sub(rf'"{key}": [^,}}]+', f'"{key}": {text}', meta)
    _rewrite(path, meta=np.array(meta))


def _meta_set(path, **values):
    """The checkpoint's meta with some fields set to other (well-formed) JSON values."""
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
    meta.update(values)
    _rewrite(path, meta=np.array(json.dumps(meta)))


def _every_step_count(path, value):
    with np.load(path, allow_pickle=False) as f:
        counts = json.loads(str(f["meta"]))["adam_t"]
    _meta_set(path, adam_t={name: value for name in counts})


def _flag_the_first_member_encrypted(path):
    data = bytearray(path.read_bytes())
    data[data.index(b"PK\x01\x02") + 8] |= 0x01   # the central directory's flag bits
    path.write_bytes(bytes(data))


DAMAGES = {
    "missing": lambda p: p.unlink(),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "empty": lambda p: p.write_bytes(b""),
    "not a zip": lambda p: p.write_text("hello"),
    "a flipped byte": _flip_a_byte_of_the_params,
    "foreign npz": lambda p: np.savez(p, weights=np.zeros(3)),
    "pickled object": lambda p: np.save(open(p, "wb"), np.array([{"a": 1}], dtype=object)),
    "bad meta json": lambda p: _rewrite(p, meta=np.array("{not json")),
    "other format": lambda p: _rewrite(p, meta=np.array('{"format": "x", "version": 1}')),
    "missing parameter": lambda p: _rewrite(p, **{"param__enc.0.W": None}),
    "wrong shape": lambda p: _rewrite(p, **{"param__enc.0.W": np.zeros((2, 2), np.float32)}),
    "wrong dtype": lambda p: _rewrite(p, **{"adam_m__enc.0.W": np.zeros((16, 5))}),
    "short curve": lambda p: _rewrite(p, **{"curve__total": np.zeros(1)}),
    "an encrypted member": _flag_the_first_member_encrypted,
    "infinite step counts": lambda p: _every_step_count(p, float("inf")),
    "negative step counts": lambda p: _every_step_count(p, -1),
    "one step count for all": lambda p: _meta_set(p, adam_t=3),
    "step counts missing": lambda p: _meta_set(p, adam_t={"enc.0.W": 3}),
    "step counts past the step": lambda p: _every_step_count(p, 10 ** 6),
    "an older version": lambda p: _meta_set(p, version=1),
    "a step that is a string": lambda p: _meta_with(p, step='"three"'),
}


@pytest.mark.parametrize("damage", DAMAGES)
def test_damaged_checkpoint_raises_checkpoint_error_naming_the_file(checkpoint_file, damage):
    DAMAGES[damage](checkpoint_file)
    with pytest.raises(mse2c.CheckpointError, match=str(checkpoint_file.name)) as error:
        mse2c.load(checkpoint_file)
    assert isinstance(error.value, ValueError)
    assert "\n" not in str(error.value)


# --- divergence -------------------------------------------------------------------

def _step_params(cfg, steps, **kwargs):
    """Train, remembering the parameters every step started from."""
    seen = {}

    def remember(state, terms):
        seen[state.step] = {k: v.copy() for k, v in state.params.items()}

    state = run(cfg, steps, callback=remember, **kwargs)
    return state, seen


def test_growing_rollout_covariance_stops_the_run_and_keeps_the_last_good_parameters():
    """A recipe that breaks the rollout: rank-one A, K = 4, transition weights scaled up
    8x. The rollout covariance leaves the positive-definite cone within a few steps: the
    run records it, names the step and the term, and keeps the parameters that step
    started from."""
    cfg = small_f32(A_form="rank1", K=4, stability="none")
    rng = np.random.default_rng(0)
    state = mse2c.new_state(cfg, rng)
    for name in state.params:
        if name.startswith("trans."):
            state.params[name] *= 8.0
    data = toy_data(T=4)
    with pytest.raises(mse2c.DivergenceError, match="not positive definite"):
        mse2c.loss_and_grads(state.params, cfg, data.x[:8], data.u[:8],
                             mse2c.sample_noise(cfg, 8, rng))
    seen = {0: {k: v.copy() for k, v in state.params.items()}}

    def remember(s, terms):
        seen[s.step] = {k: v.copy() for k, v in s.params.items()}

    out = mse2c.train(cfg, data, 50, None, _settings(batch=8), state=state,
                      verbose=False, callback=remember)
    step = out.step + 1
    assert out.diverged == (f"step {step}: consistency: a rollout covariance Sigma_hat is not "
                            "positive definite (A_t or the encoder's variance has run away)")
    assert step < 50 and set(out.adam["t"].values()) == {out.step} and len(out.curves["total"]) == out.step
    assert all(np.array_equal(out.params[k], seen[out.step][k]) for k in out.params)


def test_non_finite_loss_stops_the_run_naming_the_term_and_keeps_the_parameters():
    """A decoder weight of 3e38 sends the float32 logits, and the reconstruction term, to
    infinity at step 7 (set by the callback after step 6). Step 7 is not applied."""
    cfg = small_f32()
    seen = {}

    def break_after_6(state, terms):
        seen[state.step] = {k: v.copy() for k, v in state.params.items()}
        if state.step == 6:
            state.params["dec.1.W"][...] = 3e38

    state = run(cfg, 20, callback=break_after_6)
    assert state.diverged.startswith("step 7: the reconstruction term is")
    assert state.step == 6 and len(state.curves["total"]) == 6
    assert set(state.adam["t"].values()) == {6}
    assert all(np.array_equal(state.params[k], seen[6][k]) for k in state.params
               if k != "dec.1.W")
    assert np.all(state.params["dec.1.W"] == np.float32(3e38))   # as step 7 received it


def test_gradient_too_large_for_adam_stops_the_run():
    """A decoder weight of 1e30 keeps the loss finite but makes gradients whose float32
    squares (Adam's second moment) overflow: the run stops before Adam sees them."""
    cfg = small_f32()

    def huge_after_3(state, terms):
        if state.step == 3:
            state.params["dec.1.W"][...] = 1e30

    state = run(cfg, 20, callback=huge_after_3)
    assert state.diverged.startswith("step 4: the gradient norm")
    assert state.diverged.endswith("overflows float32 when squared")
    assert state.step == 3 and all(np.all(np.isfinite(v)) for v in state.adam["v"].values())


def test_non_finite_gradient_stops_the_run_naming_the_parameter(monkeypatch):
    """A gradient gone NaN with a finite loss (forced by wrapping _loss_and_grads): the
    step is not applied."""
    cfg = small_f32()
    original = mse2c._loss_and_grads                    # what train calls, on checked data
    calls = []

    def nan_at_call_5(*args, **kwargs):
        total, grads, terms = original(*args, **kwargs)
        calls.append(1)
        if len(calls) == 5:
            grads["trans.B.W"][0, 0] = np.nan
        return total, grads, terms

    monkeypatch.setattr(mse2c, "_loss_and_grads", nan_at_call_5)
    state, seen = _step_params(cfg, 20)
    assert state.diverged == "step 5: the gradient of trans.B.W has 1 non-finite entries"
    assert state.step == 4
    assert all(np.array_equal(state.params[k], seen[4][k]) for k in state.params)


def test_diverged_run_is_saved_and_reloads_as_diverged(tmp_path):
    cfg = small_f32()
    path = tmp_path / "ckpt.npz"

    def inf_after_2(state, terms):
        if state.step == 2:
            state.params["dec.1.W"][...] = 3e38

    state = run(cfg, 10, callback=inf_after_2, checkpoint=path)
    ckpt = mse2c.load(path)
    assert ckpt.state.diverged == state.diverged and ckpt.state.step == 2
    again = mse2c.train(cfg, toy_data(), 10, None, ckpt.settings, state=ckpt.state, verbose=False)
    assert again.step == 2                                  # a diverged run does not go on


# --- settings and arguments ---------------------------------------------------------

def test_learning_rate_schedules():
    cosine = _settings(lr=1e-3, lr_final=1e-5, warmup=10)
    assert mse2c.learning_rate(cosine, 110, 5) == pytest.approx(5e-4)
    assert mse2c.learning_rate(cosine, 110, 10) == pytest.approx(1e-3)
    assert mse2c.learning_rate(cosine, 110, 110) == pytest.approx(1e-5)
    assert mse2c.learning_rate(cosine, 110, 60) == pytest.approx(0.5 * (1e-3 + 1e-5))
    step = _settings(lr=1e-3, schedule="step")
    assert [mse2c.learning_rate(step, 30, s) for s in (1, 10, 11, 20, 21, 30)] == \
        [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4]
    assert mse2c.learning_rate(_settings(schedule="constant"), 30, 29) == 1e-3


def test_reference_settings_are_the_public_codes():
    ref = variants.reference_settings()
    assert (ref.lr, ref.weight_decay, ref.batch, ref.schedule) == (1e-4, 1e-3, 128, "constant")


def test_weight_decay_adds_l2_to_the_gradient(monkeypatch):
    """With a zero loss gradient, weight decay alone drives Adam: its first step moves
    every non-zero parameter by lr against its sign."""
    cfg = small_f32()
    original = mse2c._loss_and_grads                    # what train calls, on checked data

    def zero_grads(*args, **kwargs):
        total, grads, terms = original(*args, **kwargs)
        return total, {k: np.zeros_like(g) for k, g in grads.items()}, terms

    monkeypatch.setattr(mse2c, "_loss_and_grads", zero_grads)
    rng = np.random.default_rng(0)
    state = mse2c.new_state(cfg, rng)
    start = {k: v.copy() for k, v in state.params.items()}
    settings = _settings(batch=4, lr=1e-3, schedule="constant", weight_decay=1e-3)
    mse2c.train(cfg, toy_data(), 1, None, settings, state=state, verbose=False)
    w = start["enc.0.W"].astype(np.float64)
    g = 1e-3 * w                                             # the L2 gradient, wd * p
    np.testing.assert_allclose(state.params["enc.0.W"], w - 1e-3 * g / (np.abs(g) + 1e-8),
                               rtol=1e-6, atol=1e-9)


def test_frozen_transition_keeps_its_starting_point_then_learns():
    """freeze_transition=5: the transition's parameters are exactly their initial values
    after 5 steps, while the encoder and decoder have moved; after 10 they have moved too."""
    cfg = small_f32()
    start = mse2c.init_params(cfg, np.random.default_rng(0))
    seen = {}

    def remember(state, terms):
        seen[state.step] = {k: v.copy() for k, v in state.params.items()}

    run(cfg, 10, settings=_settings(batch=8, freeze_transition=5), callback=remember)
    transition = [k for k in start if k.startswith("trans.")]
    assert transition and all(np.array_equal(seen[5][k], start[k]) for k in transition)
    assert not np.array_equal(seen[5]["enc.0.W"], start["enc.0.W"])
    assert not np.array_equal(seen[5]["dec.0.W"], start["dec.0.W"])
    assert all(not np.array_equal(seen[10][k], start[k]) for k in transition if k.endswith(".W"))


def test_clipping_bounds_the_applied_gradient_norm(monkeypatch):
    cfg = small_f32()
    seen = []
    original = mse2c.adam_step

    def record(params, grads, state, lr):
        seen.append(np.sqrt(sum(float(np.vdot(g, g)) for g in grads.values())))
        original(params, grads, state, lr=lr)

    monkeypatch.setattr(mse2c, "adam_step", record)
    state = run(cfg, 10, settings=_settings(batch=8, clip_norm=0.5, eval_every=0))
    assert max(seen) == pytest.approx(0.5, rel=1e-5)
    assert max(state.curves["grad_norm"]) > 0.5              # the raw norm is recorded


@pytest.mark.parametrize("kwargs, message", [
    (dict(batch=0), "batch: expected a positive int"),
    (dict(lr=0.0), "lr: expected a positive finite number"),
    (dict(lr=float("nan")), "lr: expected a positive"),
    (dict(schedule="linear"), "schedule: expected one of"),
    (dict(warmup=-1), "warmup: expected a non-negative int"),
    (dict(freeze_transition=1.5), "freeze_transition: expected a non-negative int"),
    (dict(lr_final=0.0), "lr_final: expected a positive finite number"),
    (dict(weight_decay=-1e-3), "weight_decay: expected a non-negative"),
    (dict(clip_norm=-1.0), "clip_norm: expected a non-negative"),
])
def test_bad_settings_raise_value_error_naming_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mse2c.TrainSettings(**kwargs)


def test_a_checkpointed_run_needs_a_generator_whose_state_json_can_hold():
    cfg = small_f32()
    rng = np.random.Generator(np.random.MT19937(0))
    with pytest.raises(ValueError, match="rng: a checkpointed run needs a PCG64 generator"):
        mse2c.train(cfg, toy_data(), 2, rng, verbose=False, checkpoint="unused.npz")
    state = mse2c.train(cfg, toy_data(), 2, rng, verbose=False)     # without: fine
    assert state.step == 2


def test_bad_train_arguments_raise_value_error_naming_them():
    cfg = small_f32()
    data = toy_data()
    with pytest.raises(ValueError, match="steps: expected a positive int"):
        mse2c.train(cfg, data, 0, np.random.default_rng(0), verbose=False)
    with pytest.raises(ValueError, match="rng: expected a numpy Generator"):
        mse2c.train(cfg, data, 5, 0, verbose=False)
    with pytest.raises(ValueError, match="settings: expected a mse2c.TrainSettings"):
        mse2c.train(cfg, data, 5, np.random.default_rng(0), {"lr": 1e-3}, verbose=False)
    with pytest.raises(ValueError,
                       match=r"data\.x: expected trajectories of at least 7 frames \(T >= 6\)"):
        mse2c.train(small_f32(K=6), data, 5, np.random.default_rng(0), verbose=False)
    with pytest.raises(ValueError, match="x: expected pixel values in"):
        mse2c.train(cfg, SimpleNamespace(x=data.x * 2, u=data.u), 5, np.random.default_rng(0),
                    verbose=False)
    state = mse2c.new_state(cfg, np.random.default_rng(0))
    with pytest.raises(ValueError, match="state: expected a TrainState to resume"):
        mse2c.train(cfg, data, 5, np.random.default_rng(0), state=state, verbose=False)


def test_progress_lines_name_the_step_each_term_the_rate_and_the_time_left(capsys):
    cfg = small_f32()
    mse2c.train(cfg, toy_data(), 5, np.random.default_rng(0), _settings(batch=4))
    line = capsys.readouterr().out.strip().splitlines()[-1]
    for part in ("step      5/5", "rec ", "pred ", "kl ", "cons ", "stab ", "total ", "ex/s",
                 "left"):
        assert part in line
    mse2c.train(cfg, toy_data(), 5, np.random.default_rng(0), _settings(batch=4),
                verbose=False)
    assert capsys.readouterr().out == ""


def test_windows_are_k_plus_1_consecutive_frames_of_one_trajectory():
    x = np.arange(24 * 7, dtype=np.float32).reshape(24, 7, 1) * np.ones((1, 1, 3), np.float32)
    u = x[:, :6, :2] + 0.5
    xb, ub = mse2c.draw_batch(x, u, 3, 500, np.random.default_rng(0))
    assert xb.shape == (500, 4, 3) and ub.shape == (500, 3, 2)
    assert np.all(np.diff(xb[:, :, 0], axis=1) == 1)        # consecutive frames
    np.testing.assert_array_equal(ub[..., 0], xb[:, :3, 0] + 0.5)  # a_t belongs to s_t
    starts = xb[:, 0, 0] % 7
    assert set(starts.astype(int)) == {0, 1, 2, 3}             # every offset that fits


def test_a_checkpoint_of_an_older_version_says_so_and_what_to_do(checkpoint_file):
    _meta_set(checkpoint_file, version=1)
    with pytest.raises(mse2c.CheckpointError, match=r"version 1, this mse2c reads .*2\b.*"
                       r"delete it to train it again"):
        mse2c.load(checkpoint_file)


def test_a_folder_given_for_a_checkpoint_says_it_is_one_and_where_train_writes(tmp_path):
    """`train --out <folder>` writes <folder>/checkpoint.npz; the folder itself is refused
    as a folder, not as a damaged file."""
    with pytest.raises(mse2c.CheckpointError, match=rf"^{re.escape(str(tmp_path))}: .*it is a "
                       r"folder, not a checkpoint file \(train writes <folder>/checkpoint\.npz\)"):
        mse2c.load(tmp_path)


def test_step_counts_are_checked_against_the_step_naming_the_parameter(checkpoint_file):
    _every_step_count(checkpoint_file, 4)                # the checkpoint is at step 3
    # the message names the first parameter whose count is off
    with pytest.raises(mse2c.CheckpointError, match=r"adam_t: expected .*a step count in "
                                                    r"\[0, 3\] per parameter, got adam_t "
                                                    r"\['[a-z.0-9A-Z]+'\]"):
        mse2c.load(checkpoint_file)


@pytest.mark.parametrize("where, value, message", [
    ("x", 2.0, r"x: expected pixel values in \[0, 1\], got range \[0.0, 2.0\]"),
    ("x", np.nan, "x: expected finite values, got 1 non-finite entries"),
    ("u", np.inf, "u: expected finite values, got 1 non-finite entries"),
])
def test_train_checks_all_its_data_before_the_first_step(where, value, message):
    """A bad value in the last trajectory, which the first steps may never draw, stops
    train before any step: the data are checked whole once, not batch by batch."""
    data = toy_data()
    getattr(data, where)[-1, -1, -1] = value
    steps = []
    with pytest.raises(ValueError, match=message):
        run(small_f32(), 3, data=data, callback=lambda state, terms: steps.append(state.step))
    assert steps == []


def test_the_training_time_survives_a_stop(tmp_path, monkeypatch):
    """info["seconds"] is the training time so far at every checkpoint: a run stopped after
    its step-4 checkpoint and resumed ends with the time of both parts (a clock that moves
    one second per call, so every interval is known)."""
    ticks = iter(range(10 ** 6))
    monkeypatch.setattr(mse2c.time, "perf_counter", lambda: float(next(ticks)))
    cfg, data, path = small_f32(), toy_data(), tmp_path / "ckpt.npz"

    def stop_at_6(state, terms):
        if state.step == 6:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mse2c.train(cfg, data, 8, np.random.default_rng(0), _settings(batch=4), verbose=False,
                    checkpoint=path, checkpoint_every=4, info={"seconds": 100.0},
                    callback=stop_at_6)
    first = mse2c.load(path).info["seconds"]
    assert first > 100.0                                  # the earlier run's 100 s, and more
    ckpt = mse2c.load(path)
    mse2c.train(ckpt.cfg, data, 8, None, ckpt.settings, state=ckpt.state, verbose=False,
                checkpoint=path, info=dict(ckpt.info))
    final = mse2c.load(path)
    assert final.state.step == 8 and final.info["seconds"] > first


def test_the_consistency_boost_holds_through_the_freeze_then_falls_back_to_one():
    boosted = mse2c.TrainSettings(freeze_transition=2000, consistency_boost=4.0)
    factors = {step: mse2c.consistency_factor(boosted, step) for step in (1, 2000, 2250, 2500, 9000)}
    assert factors == {1: 4.0, 2000: 4.0, 2250: 2.5, 2500: 1.0, 9000: 1.0}
    plain = mse2c.TrainSettings()
    assert all(mse2c.consistency_factor(plain, step) == 1.0 for step in range(1, 5000, 7))
    with pytest.raises(ValueError, match=r"^consistency_boost: expected a positive finite number"):
        mse2c.TrainSettings(consistency_boost=0.0)


def test_a_boosted_run_weighs_the_consistency_term_by_the_factor_of_each_step():
    cfg = small_f32(stability="none")
    settings = _settings(batch=8, eval_every=0, freeze_transition=4, consistency_boost=3.0)
    state = run(cfg, 6, settings=settings)
    curves = {k: np.asarray(v) for k, v in state.curves.items()}
    unboosted = curves["reconstruction"] + curves["prediction"] + curves["kl_prior"]
    factor = np.array([mse2c.consistency_factor(settings, s) for s in range(1, 7)])
    assert list(factor) == [3.0, 3.0, 3.0, 3.0, 1.0, 1.0]
    np.testing.assert_allclose(curves["total"], unboosted + cfg.lambda_consistency * factor
                               * curves["consistency"], rtol=1e-12)
