"""The command line, run as a user runs it: subprocesses of `python mse2c.py`."""

import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import mse2c
from lab import runs

ROOT = Path(__file__).resolve().parent.parent


def cli(*args, cwd=None, timeout=600):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(ROOT / "mse2c.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("command", [[], ["train"], ["evaluate"], ["control"], ["table1"],
                                     ["main"], ["bench"]])
def test_help_explains_every_option(command):
    result = cli(*command, "--help")
    assert result.returncode == 0 and result.stderr == ""
    assert "usage: python mse2c.py" in result.stdout
    if command == ["train"]:
        for option in ("--K", "--transition", "--decoder", "--stability", "--steps", "--seed",
                       "--lr", "--out", "--resume", "--lambda-consistency", "--reference"):
            assert option in result.stdout


@pytest.mark.parametrize("args, message", [
    (["train", "--K", "0"], "argument --K: expected a positive integer, got 0"),
    (["train", "--transition", "linear"], "argument --transition: invalid choice: 'linear'"),
    (["train", "--steps", "ten"], "argument --steps: invalid _positive_int value: 'ten'"),
    (["train", "--lr", "-1", "--steps", "1", "--data-n", "8"], "lr: expected a positive finite float"),
    (["train", "--sigma-w", "0", "--steps", "1", "--data-n", "8"], "sigma_w: expected a positive"),
    (["train", "--bogus"], "unrecognized arguments: --bogus"),
    (["evaluate", "no/such/file.npz"], "no/such/file.npz: no such checkpoint"),
    (["control", "no/such/file.npz"], "no/such/file.npz: no such checkpoint"),
    (["control", "x.npz", "--tasks", "0"], "argument --tasks: expected a positive integer"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
])
def test_bad_options_give_one_line_and_a_non_zero_exit(args, message, tmp_path):
    result = cli(*args, "--data-dir", str(tmp_path / "data"), cwd=tmp_path) \
        if args[0] in ("train", "evaluate") else cli(*args, cwd=tmp_path)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mse2c: error:"), result.stderr
    assert message in lines[0]
    assert "Traceback" not in result.stderr


def test_evaluate_of_a_damaged_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    result = cli("evaluate", str(bad), cwd=tmp_path)
    assert result.returncode == 1
    assert result.stderr.startswith(f"mse2c: error: {bad}: not a readable mse2c checkpoint")
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_tiny_train_then_evaluate_then_resume(tmp_path):
    """train writes a checkpoint, metrics and the command; evaluate reproduces the metrics
    exactly; --resume of a finished run retrains nothing."""
    data = tmp_path / "data"
    args = ["train", "--K", "2", "--steps", "12", "--seed", "1", "--data-n", "40",
            "--data-dir", str(data), "--out", str(tmp_path / "run")]
    result = cli(*args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "step     12/12" in result.stdout and "state loss" in result.stdout
    run = tmp_path / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    assert (run / "command.txt").read_text().strip() == "python mse2c.py " + " ".join(args)
    assert metrics["steps"] == 12 and metrics["diverged"] is None
    assert len(metrics["jstep_held"]["mean"]) == 10
    ckpt = mse2c.load(run / "checkpoint.npz")
    assert ckpt.cfg.K == 2 and ckpt.state.step == 12 and ckpt.info["seed"] == 1
    assert ckpt.cfg.lambda_consistency == 8.0

    evaluated = cli("evaluate", str(run / "checkpoint.npz"), "--json", "--data-dir", str(data))
    assert evaluated.returncode == 0, evaluated.stderr
    again = json.loads(evaluated.stdout)
    for key in ("state_loss", "next_state_loss", "jstep_held", "jstep_reevaluated",
                "unfolded", "affine_r2"):
        assert again[key] == metrics[key]

    figure = tmp_path / "control.png"
    controlled = cli("control", str(run / "checkpoint.npz"), "--tasks", "1", "--json",
                     "--figure", str(figure), "--data-dir", str(data))
    assert controlled.returncode == 0, controlled.stderr
    report = json.loads(controlled.stdout)
    assert set(report) == {"model", "roadmap", "oracle", "tasks", "curvature"}
    for planner in ("model", "roadmap"):
        assert 0 <= report[planner]["score"] <= 1
    assert report["oracle"]["ends_in_goal"] == 1.0
    assert figure.stat().st_size > 10_000

    before = (run / "checkpoint.npz").read_bytes()
    resumed = cli(*args, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0 and "resuming" in resumed.stdout
    assert "step " not in resumed.stdout.replace("at step", "")       # nothing retrained
    assert (run / "checkpoint.npz").read_bytes() == before


@pytest.mark.slow
def test_tiny_table1_runs_every_row_and_is_resumable(tmp_path):
    """All eight models (six rows and the two ablation rows) for one seed, three steps
    each; the table, the figures and the run record are written; a second run loads
    every model instead of training it."""
    out = tmp_path / "t1"
    args = ["table1", "--seeds", "1", "--steps", "3", "--out", str(out),
            "--data-dir", str(tmp_path / "data"), "--data-n", "60", "--control-tasks", "1"]
    result = cli(*args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr + result.stdout
    table = (out / "table1.md").read_text()
    for name, _ in runs.TABLE1_ROWS + runs.ABLATION_ROWS:
        assert f"| {name} |" in table or f"| {name} (" in table
    assert "7.3 ± 1.7" in table                                   # the paper's ms-E2C(3)
    assert "| oracle (shortest path on the true grid) |" in table
    assert "| exact model, made by hand (`exact_planar_model`) |" in table
    for figure in ("latent_maps.png", "curves.png", "jstep.png", "predictions.png", "control.png"):
        assert (out / figure).stat().st_size > 10_000
    record = json.loads((out / "run.json").read_text())
    assert record["command"] == "python mse2c.py " + " ".join(args)
    assert record["cores"] == os.cpu_count() and record["wall_seconds"] > 0
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == sorted(f"{runs._slug(n)}-seed0" for n, _ in
                             runs.TABLE1_ROWS + runs.ABLATION_ROWS)
    # E2C's checkpoint lost: the second run trains it again. Its cached analysis (control,
    # curvature) claims another model: it is made again, not reused.
    stale = json.loads((out / "e2c-seed0" / "analysis.json").read_text())
    stale["control"]["score"], stale["of"]["model"] = 123.0, "0" * 16
    (out / "e2c-seed0" / "analysis.json").write_text(json.dumps(stale))
    # Global E2C's analysis was made before the roadmap: made again, the model kept.
    older = json.loads((out / "global-e2c-seed0" / "analysis.json").read_text())
    del older["roadmap"]
    (out / "global-e2c-seed0" / "analysis.json").write_text(json.dumps(older))
    (out / "e2c-seed0" / "checkpoint.npz").unlink()
    kept = [f for f in folders if f != "e2c-seed0"]
    stamps = {f: (out / f / "checkpoint.npz").stat().st_mtime_ns for f in kept}
    again = cli(*args, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert {f: (out / f / "checkpoint.npz").stat().st_mtime_ns for f in kept} == stamps
    assert (out / "e2c-seed0" / "checkpoint.npz").exists()
    analysis = json.loads((out / "e2c-seed0" / "analysis.json").read_text())
    assert 0 <= analysis["control"]["score"] <= 1
    retrained = mse2c.load(out / "e2c-seed0" / "checkpoint.npz")
    assert retrained.cfg.K == 1 and retrained.cfg.lambda_consistency == 40.0   # by default
    assert mse2c.load(out / "global-e2c-seed0" / "checkpoint.npz").cfg.lambda_consistency == 100.0
    assert analysis["of"] == {"model": runs._fingerprint(retrained.state.params), "tasks": 1}
    assert 0 <= analysis["roadmap"]["score"] <= 1
    remade = json.loads((out / "global-e2c-seed0" / "analysis.json").read_text())
    assert remade["of"] == older["of"] and 0 <= remade["roadmap"]["score"] <= 1
    assert json.loads((out / "table1.json").read_text())["E2C"]["runs"] == 1
    invocations = json.loads((out / "run.json").read_text())["invocations"]
    assert [i["models_trained"] for i in invocations] == [len(folders), 1]


def test_run_record_adds_up_resumed_invocations_and_restarts_when_all_models_are_new(tmp_path):
    """A resumed run (some models loaded) adds an invocation; one that trained every model
    made the models of the earlier ones obsolete, so the record starts again."""
    def record(trained, seconds):
        return runs._run_record(tmp_path, ["table1"], time.perf_counter() - seconds, trained,
                                 2, seeds=[0], steps=5, jobs=1, train_args=[], data_n=40)

    assert [i["models_trained"] for i in record(2, 100)["invocations"]] == [2]
    resumed = record(1, 50)
    assert [i["models_trained"] for i in resumed["invocations"]] == [2, 1]
    assert resumed["wall_seconds"] == pytest.approx(150, abs=1)
    again = record(2, 80)
    assert [i["models_trained"] for i in again["invocations"]] == [2]
    assert again["wall_seconds"] == pytest.approx(80, abs=1)
    assert json.loads((tmp_path / "run.json").read_text()) == again


def test_progress_shows_only_this_run_of_a_log_that_holds_an_earlier_one(tmp_path):
    """A model folder committed with its train.log (results/main on a fresh clone) gets the
    new run's lines appended; the progress must not show the old run's last line as news."""
    (tmp_path / "train.log").write_text("step 8000/8000 of an earlier run\n")
    stream = io.StringIO()
    runs._run_parallel([("model", tmp_path, ["train", "--help"])], jobs=1, stream=stream)
    shown = stream.getvalue()
    assert "model: done" in shown and "earlier run" not in shown
    assert "usage:" in (tmp_path / "train.log").read_text()     # the run did write to it
