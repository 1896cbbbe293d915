"""The edges a first lab meets: what a teacher building one from the documents runs into
when a call is made as the documents suggest, and what it must say when it is wrong."""

import json
import re
import warnings

import numpy as np
import pytest

import mse2c
import planar
from helpers import generic_problem, small_config
from lab import figures
from test_training import _settings, small_f32, toy_data


def test_check_gradients_takes_loss_as_it_is():
    """`mse2c.loss` gives (total, terms): the checker takes it whole, as docs/api.md shows."""
    cfg = small_config()
    params, x, u, noise = generic_problem(cfg, N=2)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)
    errors = mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise), params, grads,
                                   keys=["trans.A.W", "dec.1.b"])
    assert max(errors.values()) < 1e-6


def test_a_float32_model_in_the_checker_names_the_config_that_fixes_it():
    cfg = small_config(dtype="float32")
    params, x, u, noise = generic_problem(cfg, N=2)
    _, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)
    with pytest.raises(ValueError, match=r"expected float64 parameters \(Config\(dtype='float64'\)\)"):
        mse2c.check_gradients(lambda p: mse2c.loss(p, cfg, x, u, noise), params, grads)
    cast = {k: v.astype(np.float64) for k, v in params.items()}        # the parameters alone
    with pytest.raises(ValueError, match=r"dtype float32 \(cfg's\), got"):
        mse2c.loss(cast, cfg, x, u, noise)


def test_evaluate_refuses_a_whole_data_set():
    """Given the Dataset, not a split, it would score one of them silently."""
    cfg = small_f32()
    data = toy_data()
    whole = planar.Dataset(train=data, test=data)
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"^data: expected one split, such as data\.test, got a "
                                         r"whole data set \(Dataset\)"):
        mse2c.evaluate(params, cfg, whole)
    assert mse2c.evaluate(params, cfg, whole.test)["state_loss"]["mean"] > 0     # a split


def test_a_run_shorter_than_the_freeze_says_that_it_does_not_train_the_transition(capsys):
    cfg = small_f32()
    state = mse2c.train(cfg, toy_data(), 3, np.random.default_rng(0),
                        mse2c.TrainSettings(batch=4, freeze_transition=5))
    first = capsys.readouterr().out.splitlines()[0]
    assert first == ("the transition holds its start for all 3 steps (freeze_transition = 5): "
                     "this run does not train it")
    start = mse2c.init_params(cfg, np.random.default_rng(0))
    assert all(np.array_equal(state.params[k], start[k]) for k in start if k.startswith("trans."))
    mse2c.train(cfg, toy_data(), 6, np.random.default_rng(0),
                mse2c.TrainSettings(batch=4, freeze_transition=5))
    assert "does not train it" not in capsys.readouterr().out


def test_the_last_progress_line_leaves_the_evaluation_out_of_its_rate(capsys, monkeypatch):
    """A clock that moves 1 ms a call, and an evaluation that takes 1000 s: the examples per
    second of the last line are those of the steps alone."""
    clock = [0.0]

    def tick():
        clock[0] += 0.001
        return clock[0]

    quick = mse2c._quick_eval

    def slow_eval(*args, **kwargs):
        clock[0] += 1000.0
        return quick(*args, **kwargs)

    monkeypatch.setattr(mse2c.time, "perf_counter", tick)
    monkeypatch.setattr(mse2c, "_quick_eval", slow_eval)
    data = toy_data()
    mse2c.train(small_f32(), data, 4, np.random.default_rng(0), _settings(batch=4, eval_every=4),
                eval_data=data)
    last = capsys.readouterr().out.splitlines()[-1]
    rate = float(re.search(r"\|\s+(\d+) ex/s", last).group(1))
    assert rate > 100, last                           # with the evaluation in: 4 * 4 / 1000 s


def test_a_file_that_is_not_an_archive_is_refused_without_a_word_of_pickles(tmp_path):
    path = tmp_path / "checkpoint.npz"
    path.write_text("not a checkpoint")
    with pytest.raises(mse2c.CheckpointError) as error:
        mse2c.load(path)
    assert str(error.value) == (f"{path}: not a readable mse2c checkpoint (ValueError: it is "
                                "not a .npz archive)")
    assert "pickle" not in str(error.value)


def test_the_predicted_frames_of_a_model_that_ran_away_are_counted_not_warned_about():
    cfg = small_f32()
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    params = {k: (v * 1e30 if k.startswith("trans.") else v).astype(np.float32) for k, v in params.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        record = figures.predicted_frames(params, cfg, toy_data(), horizon=4)
    assert record["not_finite"] >= 1 and record["shape"] == [5, cfg.x_dim]
    frames = figures._frames(record)
    assert np.all(frames[-record["not_finite"]:] == 0.0)
    fine = figures.predicted_frames(mse2c.init_params(cfg, np.random.default_rng(0)), cfg,
                                    toy_data(), horizon=4)
    assert fine["not_finite"] == 0




# --- checking gradients as docs/teaching.md does it -------------------------------------

TEACHING = dict(K=2, x_dim=4, encoder_hidden=(3,), decoder_hidden=(3,), transition_hidden=(3,),
                dtype="float64")
THRESHOLD = 1e-6                    # docs/teaching.md: correct gradients give about 1e-9


def teaching_problem(**overrides):
    """docs/teaching.md's small model, its parameters jittered off ReLU's kink, and a batch."""
    cfg = mse2c.Config(**{**TEACHING, **overrides})
    rng = np.random.default_rng(0)
    params = {k: v + 0.3 * rng.standard_normal(v.shape) for k, v in mse2c.init_params(cfg, rng).items()}
    x = rng.random((2, cfg.K + 1, cfg.x_dim))
    u = rng.uniform(-1, 1, (2, cfg.K, cfg.u_dim))
    return params, cfg, x, u, mse2c.sample_noise(cfg, 2, rng)


def worst_by_term(params, cfg, x, u, noise):
    return {term: max(errors.values()) for term, errors in
            mse2c.check_gradients_by_term(params, cfg, x, u, noise).items()}


def scaled(f, which, factor):
    """f with its returned gradient number `which` (of the tuple after the value) scaled."""
    def wrong(*args, **kwargs):
        value, grads = f(*args, **kwargs)
        grads = list(grads) if isinstance(grads, tuple) else grads
        if isinstance(grads, list):
            grads[which] = factor * grads[which]
            return value, tuple(grads)
        return value, factor * grads
    return wrong


BUGS = {   # one line wrong each, in a function a student may write: (name, replacement, term)
    "the prior KL's d logvar, times 1.1": (
        "kl_gaussian_diag", lambda f: scaled(f, 1, 1.1), "kl_prior"),
    "the stability subgradient's sign": (
        "stability_loss", lambda f: scaled(f, 0, -1.0), "stability"),
    "the consistency KL's d Sigma, halved": (
        "kl_gaussian_full_diag", lambda f: scaled(f, 1, 0.5), "consistency"),
    "Bernoulli's d logits, 1 % too large": (
        "bernoulli_nll", lambda f: scaled(f, 0, 1.01), "reconstruction"),
    "ReLU's backward without its mask": (
        "relu_backward", lambda f: (lambda dy, cache: dy), "reconstruction"),
    "the rollout's backward dropping d Sigma": (
        "linear_rollout_backward", lambda f: (lambda dmu, dSigma, dz, cache: f(dmu, 0 * dSigma, dz, cache)),
        "consistency"),
}


def test_the_check_by_term_passes_correct_gradients_well_under_its_threshold():
    worst = worst_by_term(*teaching_problem())
    assert set(worst) == set(mse2c.LOSS_TERMS)
    assert max(worst.values()) < THRESHOLD / 20, worst


@pytest.mark.parametrize("bug", BUGS)
def test_the_check_by_term_catches_each_one_line_bug(bug, monkeypatch):
    """Each bug, patched into the module as a student's replacement would be, makes the
    term it lives in fail the documented check."""
    name, wrong, term = BUGS[bug]
    monkeypatch.setattr(mse2c, name, wrong(getattr(mse2c, name)))
    worst = worst_by_term(*teaching_problem())
    assert worst[term] > THRESHOLD, (bug, worst)


def _teaching_blocks():
    """docs/teaching.md's Python code blocks, in order: one program."""
    from pathlib import Path
    text = (Path(__file__).resolve().parent.parent / "docs" / "teaching.md").read_text()
    return "\n".join(block.split("```", 1)[0] for block in text.split("```python\n")[1:])


def test_the_code_of_docs_teaching_md_runs_as_written(tmp_path, monkeypatch, capsys):
    """Every code block of the page, run in order as one program (the lab-sized model's
    training at 300 steps, its data set's cache in a folder of the test's), each check it
    makes holding, every replaced function put back."""
    import functools
    from lab import runs
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(runs, "LAB_STEPS", 300)
    monkeypatch.setattr(planar, "load_dataset", functools.partial(planar.load_dataset, n=400,
                                                                  cache_dir=tmp_path))
    inputs = dict(mse2c.DECODER_INPUTS)
    exec(compile(_teaching_blocks(), "docs/teaching.md", "exec"), {"__name__": "lab"})
    assert mse2c.DECODER_INPUTS == inputs                     # put back as the page does
    out = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0].split(" {")[0].split(" ")[0] for line in out[:8]] == [
        "K", "K", "kl_gaussian_diag", "kl_gaussian_full_diag", "stability_loss", "bernoulli_nll",
        "the", "unfolded"]
    assert out[6].startswith("the means decoded, their gradient halved: ")
    assert (tmp_path / "lab-map.png").stat().st_size > 10000


def _kl_with(dm0_sign=-1.0, dlogvar0_factor=1.0):
    """kl_gaussian_diag with a student's bug: dm0's sign, or dlogvar0 scaled."""
    right = mse2c.kl_gaussian_diag

    def mine(m1, logvar1, m0, logvar0):
        kl, (dm1, dlogvar1, dm0, dlogvar0) = right(m1, logvar1, m0, logvar0)
        return kl, (dm1, dlogvar1, -dm0_sign * dm0, dlogvar0_factor * dlogvar0)
    return mine


@pytest.mark.parametrize("bug", [dict(dm0_sign=1.0), dict(dlogvar0_factor=0.5)])
def test_the_whole_function_check_catches_a_dm0_sign_and_a_dlogvar0_factor(bug, monkeypatch):
    """docs/teaching.md's check_function fails a kl_gaussian_diag whose dm0 has the wrong sign
    or whose dlogvar0 is halved; the check by term, through the model, which calls the prior
    KL with m0 = logvar0 = 0 held fixed, passes both."""
    namespace = {}
    blocks = _teaching_blocks()
    exec(compile(blocks.split("rng = np.random.default_rng(0)")[0], "docs/teaching.md", "exec"),
         namespace)
    rng = np.random.default_rng(0)
    inputs = {k: 0.5 * rng.standard_normal((4, 2)) for k in ("m1", "logvar1", "m0", "logvar0")}
    assert max(namespace["check_function"](mse2c.kl_gaussian_diag, inputs).values()) < THRESHOLD
    errors = namespace["check_function"](_kl_with(**bug), inputs)
    assert errors["m0" if "dm0_sign" in bug else "logvar0"] > THRESHOLD, errors
    monkeypatch.setattr(mse2c, "kl_gaussian_diag", _kl_with(**bug))
    assert max(worst_by_term(*teaching_problem()).values()) < THRESHOLD


def test_replace_keeps_the_resolved_consistency_weight_and_resolves_it_anew_from_None():
    """lambda_consistency=None resolves once, in Config's __post_init__ (8, 40 at K = 1):
    dataclasses.replace keeps the number it resolved to, as it keeps a given one; replace
    with lambda_consistency=None resolves it anew for the new K."""
    from dataclasses import asdict, replace
    e2c, ms3 = mse2c.Config(K=1), mse2c.Config(K=3)
    assert (e2c.lambda_consistency, ms3.lambda_consistency) == (40.0, 8.0)
    assert replace(ms3, K=1).lambda_consistency == 8.0                   # kept
    assert replace(e2c, K=5).lambda_consistency == 40.0
    assert replace(ms3, K=1) == mse2c.Config(K=1, lambda_consistency=8.0) != e2c
    assert replace(ms3, K=1, lambda_consistency=None).lambda_consistency == 40.0   # anew
    assert replace(e2c, K=5, lambda_consistency=None).lambda_consistency == 8.0
    assert replace(ms3, K=1, lambda_consistency=None) == e2c
    assert replace(e2c, K=5, lambda_consistency=None) == mse2c.Config(K=5)
    assert replace(mse2c.Config(K=3, lambda_consistency=0.5), K=1).lambda_consistency == 0.5
    # the resolved default compares and stores as the plain number: records keep matching
    assert ms3 == mse2c.Config(K=3, lambda_consistency=8.0)
    assert json.loads(json.dumps(asdict(e2c)))["lambda_consistency"] == 40.0
    assert type(mse2c.default_weights(e2c)["consistency"]) is float
