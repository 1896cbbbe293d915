"""The command line (lab/cli.py): its options, its exit statuses, each command on tiny
inputs, and one end-to-end `table1` that resumes. Most commands run in-process through
`lab.cli.main`; `python mse2c.py` itself runs as a subprocess where the hand-over from
mse2c.py is what is checked."""

import ast
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import control
import mse2c
import planar
from lab import bench, cli, runs
from short_control import shorten

ROOT = Path(__file__).resolve().parent.parent


def cli_process(*args, cwd=None, timeout=120):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(ROOT / "mse2c.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def run(capsys, *args):
    """`python mse2c.py args`, in-process -> (exit status, stdout, stderr)."""
    try:
        cli.main(list(args))
        code = 0
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    """Every test in a folder of its own: no default path (data/, runs/, results/) of the
    repository is ever written."""
    monkeypatch.chdir(tmp_path)


# --- the options and the exit statuses -------------------------------------------------

@pytest.mark.parametrize("command", [[], ["train"], ["evaluate"], ["control"], ["table1"],
                                     ["main"], ["spread"], ["bench"]])
def test_help_explains_every_option(command, capsys):
    code, out, err = run(capsys, *command, "--help")
    assert code == 0 and err == ""
    assert out.startswith("usage: python mse2c.py")
    if command == []:
        assert "Exit status: 0 done; 2 the command is wrong" in " ".join(out.split())
    if command == ["train"]:
        for option in ("--K", "--transition", "--decoder", "--stability", "--steps", "--seed",
                       "--lr", "--out", "--resume", "--lambda-consistency", "--reference"):
            assert option in out
    if command == ["table1"]:
        assert "--lr 3e-4, are passed on to every model's train" in " ".join(out.split())


def test_every_model_and_training_setting_is_an_option_of_train_with_its_fields_comment():
    """train's model and training options are mse2c.Config's and TrainSettings' fields, each
    --<field> with the field's default (lambda_consistency's None: the rule of K), its
    choices where section 5 has a table, and the field's comment in mse2c.py as its help."""
    import dataclasses
    import inspect
    import re
    train = cli._build_parser().commands["train"]
    options = {a.dest: a for a in train._actions}
    for cls in (mse2c.Config, mse2c.TrainSettings):
        source = inspect.getsource(cls)
        for f in dataclasses.fields(cls):
            option = options[f.name]
            assert option.option_strings == ["--" + f.name.replace("_", "-")]
            assert option.default == f.default, f.name
            comment = re.search(rf"^    {f.name}: [^#\n]*# (.*)$", source, re.M)
            if comment:
                assert option.help.startswith(comment.group(1).replace("%", "%%")), f.name
    assert options["transition"].choices == tuple(mse2c.TRANSITIONS)
    assert options["norm"].choices == tuple(mse2c.NORMALISERS) and "batch" in mse2c.NORMALISERS
    assert options["x_dim"].help == "D; deconv needs a square image, D = side^2 (default 1600)"
    parsed = vars(train.parse_args(["--encoder-hidden", "150", "150", "150", "--x-dim", "1600",
                                    "--eval-every", "0", "--B-init", "0.3"]))
    training = runs.training_of(parsed)
    assert (training.cfg.encoder_hidden, training.cfg.B_init, training.settings.eval_every) == (
        (150, 150, 150), 0.3, 0)
    assert training == runs.training_of(vars(train.parse_args(["--B-init", "0.3",
                                                               "--eval-every", "0"])))


def test_spread_takes_its_seeds_as_a_count_a_range_or_the_held_out_ones():
    parser = cli._build_parser()
    seeds = lambda *words: parser.parse_args(["spread", *words]).seeds  # noqa: E731
    assert seeds() == list(range(10))
    assert seeds("--seeds", "3") == [0, 1, 2]
    assert seeds("--seeds", "2-4") == [2, 3, 4]
    assert seeds("--seeds", "7-7") == [7]
    assert seeds("--seeds", "held-out") == list(runs.HELD_OUT_SEEDS) == list(range(100, 120))


def test_the_documented_exit_statuses_agree_with_main():
    """main's docstring, the --help epilog and the module header say the same: 2 for a
    wrong command, found before any work; 1 for work that failed."""
    doc = " ".join(cli.main.__doc__.split())
    assert "2 when the command is wrong, found before any work" in doc
    assert "1 when the work failed" in doc
    assert cli.EXIT_STATUS.startswith("Exit status: 0 done; 2 the command is wrong")
    assert "1 the work failed" in cli.EXIT_STATUS
    assert "2 the command is wrong (found before any work); 1 the work failed" in " ".join(
        cli.__doc__.split())


def damaged(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    return str(bad)


def a_folder(tmp_path):
    (tmp_path / "a-folder").mkdir()
    return str(tmp_path / "a-folder")


def a_file(tmp_path):
    (tmp_path / "a-file").write_text("")
    return str(tmp_path / "a-file" / "out")


TINY = ["--steps", "1", "--data-n", "8", "--data-dir", "cache"]


@pytest.mark.parametrize("args, code, message", [
    (["train", "--K", "0"], 2, "K: expected a positive int, got 0"),
    (["train", "--transition", "linear"], 2, "argument --transition: invalid choice: 'linear'"),
    (["train", "--steps", "ten"], 2, "argument --steps: invalid positive integer value: 'ten'"),
    (["train", "--steps", "0"], 2, "argument --steps: expected a positive integer, got 0"),
    (["train", "--freeze-transition", "1.5"], 2,
     "argument --freeze-transition: invalid integer value: '1.5'"),
    (["train", "--lr", "fast"], 2, "argument --lr: invalid number value: 'fast'"),
    (["train", "--encoder-hidden", "150", "0"], 2,
     "argument --encoder-hidden: expected a positive integer, got 0"),
    (["spread", "--seeds", "0"], 2, "argument --seeds: expected N, A-B or held-out, got 0"),
    (["spread", "--seeds", "5-3"], 2, "argument --seeds: expected N, A-B or held-out, got 5-3"),
    (["train", "--lr", "-1", *TINY], 2, "lr: expected a positive finite number, got -1.0"),
    (["train", "--sigma-w", "0", *TINY], 2, "sigma_w: expected a positive finite number"),
    (["train", "--bogus"], 2, "unrecognized arguments: --bogus"),
    (["train", "--ste", "3"], 2, "unrecognized arguments: --ste 3"),        # no abbreviations
    (["frobnicate"], 2, "invalid choice: 'frobnicate'"),
    (["control", "x.npz", "--tasks", "0"], 2, "argument --tasks: expected a positive integer"),
    (["table1", "--lrr", "3", *TINY[2:]], 2, "unrecognized arguments: --lrr 3 (neither table1's"),
    (["table1", "--seed", "3"], 2, "argument --seed: table1 sets it for each model itself"),
    (["table1", "--K", "3"], 2, "argument --K: table1 sets it for each model itself"),
    (["table1", "--lr", "0"], 2, "lr: expected a positive finite number, got 0.0"),
    (["evaluate", "no/such/file.npz"], 1, "no/such/file.npz: no such checkpoint"),
    (["control", "no/such/file.npz"], 1, "no/such/file.npz: no such checkpoint"),
    (["evaluate", damaged], 1, "bad.npz: not a readable mse2c checkpoint"),
    (["evaluate", a_folder], 1, "a-folder: not a readable mse2c checkpoint (ValueError: it is a "
     "folder, not a checkpoint file (train writes <folder>/checkpoint.npz))"),
    (["train", "--K", "20", *TINY], 1,
     "data.x: expected trajectories of at least 21 frames (T >= 20), got 11"),
    (["train", "--out", a_file, "--quiet", *TINY], 1, "Not a directory"),
])
def test_an_error_is_one_line_on_stderr_with_the_documented_exit_status(args, code, message,
                                                                         tmp_path, capsys):
    args = [a(tmp_path) if callable(a) else a for a in args]
    status, _, err = run(capsys, *args)
    assert status == code
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("mse2c: error: ") and message in err
    if code == 2:                                          # found before any work
        assert sorted(os.listdir(tmp_path)) == []


def test_table1_refuses_an_unknown_option_before_any_work(tmp_path, capsys, monkeypatch):
    """Not after making the data and starting every worker, each to fail on it."""
    def no_data(*args, **kwargs):
        raise AssertionError("the data were made")

    monkeypatch.setattr(runs, "load_planar", no_data)
    status, out, err = run(capsys, "table1", "--lrr", "3", "--out", "t1")
    assert (status, out) == (2, "")
    assert err == ("mse2c: error: unrecognized arguments: --lrr 3 (neither table1's options "
                   "nor train's)\n")
    assert not (tmp_path / "t1").exists()


def test_table1_reads_the_options_it_passes_on_as_train_does(capsys):
    """The options passed on, as words for the workers and as values for the Training
    each model is asked for: parsed by train's own parser (3e-4 a float, --reference a
    flag), only those given."""
    parser = cli._build_parser()
    args, rest = parser.parse_known_args(["table1", "--parts", "table1", "mean", "--lr", "3e-4",
                                          "--reference", "--dtype", "float64"])
    words, options = cli._passed_on(parser.commands["train"], rest, args.parts)
    assert words == ["--lr", "3e-4", "--reference", "--dtype", "float64"]
    assert options == {"lr": 3e-4, "reference": True, "dtype": "float64"}
    with pytest.raises(SystemExit):              # the recipe's rows set both themselves
        cli._passed_on(parser.commands["train"], rest, ["table1", "recipe"])
    assert "table1 sets it for each model itself" in capsys.readouterr().err
    with pytest.raises(SystemExit):              # --reference would drop it for the recipe
        cli._passed_on(parser.commands["train"], ["--warmup", "5"], ["recipe"])
    assert "argument --warmup: the recipe's rows train with --reference" in capsys.readouterr().err


@pytest.mark.parametrize("passed_on", [[], ["--lr", "3e-4", "--warmup", "16"], ["--reference"],
                                       ["--sigma-w", "0.2", "--freeze-transition", "0"]])
def test_the_training_a_run_asks_for_is_the_one_its_worker_trains(passed_on):
    """For every row of Table 1 and the main job but the recipe's (whose --reference drops
    the training options passed on: `_passed_on` refuses them): `training_of` the row and the options
    passed on (what `_plan` asks a record for) is the Training that train's parser gives
    the worker's own command line (what the worker records)."""
    parser = cli._build_parser()
    sets_its_own = lambda row: row.options.get("reference")  # the recipe's: --reference itself
    parts = [p for p, rows in runs.TABLE1_PARTS.items()
             if not any(sets_its_own(row) for row in rows)]
    words, given = cli._passed_on(parser.commands["train"], passed_on, parts)
    rows = runs.table1_rows(tuple(runs.TABLE1_PARTS)) + runs.MAIN_ROWS
    assert any(sets_its_own(row) for row in rows)
    for row in [row for row in rows if not sets_its_own(row)]:
        argv = runs._train_argv(row.options, 2, 7, "out", ["--data-n", "40"] + words)
        worker = runs.training_of(vars(parser.parse_args(argv)))
        asked = runs.training_of({**given, **row.options, "seed": 2, "steps": 7, "data_n": 40})
        assert worker == asked and worker.record() == asked.record(), row.name


def test_python_mse2c_py_hands_over_to_the_laboratory():
    """As a user runs it: the exit status and the one line of an error come through."""
    result = cli_process("train", "--bogus")
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == "mse2c: error: unrecognized arguments: --bogus\n"


def test_imports_run_one_way_and_nothing_runs_at_import():
    """planar <- mse2c <- control <- lab: no module imports one to its right at its top
    level (mse2c hands over to lab.cli only in its __main__ block), and importing the
    laboratory prints nothing and draws in no matplotlib."""
    order = ["planar", "mse2c", "control", "lab"]
    files = {"planar": ["planar.py"], "mse2c": ["mse2c.py"], "control": ["control.py"],
             "lab": sorted(str(p.relative_to(ROOT)) for p in (ROOT / "lab").glob("*.py"))}
    for module, paths in files.items():
        later = set(order[order.index(module) + 1:])
        for path in paths:
            tree = ast.parse((ROOT / path).read_text())
            top = [node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
            names = {alias.name.split(".")[0] for node in top if isinstance(node, ast.Import)
                     for alias in node.names}
            names |= {node.module.split(".")[0] for node in top
                      if isinstance(node, ast.ImportFrom) and node.module}
            assert not names & later, (path, names & later)
    result = subprocess.run([sys.executable, "-c", "import sys, lab.cli, lab.runs, lab.figures, "
                             "lab.bench, control; print(sorted(m for m in sys.modules "
                             "if m.startswith('matplotlib')))"], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert (result.returncode, result.stdout, result.stderr) == (0, "[]\n", "")


def test_train_k_1_gets_e2cs_consistency_weight_and_global_e2c_its_own():
    parser = cli._build_parser()
    e2c = runs.training_of(vars(parser.parse_args(["train", "--K", "1"]))).cfg
    assert e2c.lambda_consistency == mse2c.LAMBDA_CONSISTENCY_K1 == 40.0
    (row,) = [row for row in runs.TABLE1 if row.name == "Global E2C"]
    argv = runs._train_argv(row.options, 0, 5, "out")
    assert runs.training_of(vars(parser.parse_args(argv))).cfg.lambda_consistency == 100.0


# --- each command on tiny inputs --------------------------------------------------------

def test_train_evaluate_and_resume(tmp_path, capsys):
    """train writes a checkpoint, metrics and the command (after the BLAS kernel and threads
    it ran under, those its record names); evaluate reproduces the metrics exactly, and
    --check holds the record to the checkpoint; --resume of a finished run retrains nothing."""
    args = ["train", "--K", "2", "--steps", "12", "--seed", "1", "--data-n", "40",
            "--data-dir", "cache", "--out", "run"]
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "")
    assert "step     12/12" in out and "state loss" in out
    run_dir = tmp_path / "run"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    blas = metrics["machine"]["blas"]
    assert (run_dir / "command.txt").read_text() == (
        f"OPENBLAS_CORETYPE={shlex.quote(str(blas['kernel']))} OPENBLAS_NUM_THREADS="
        f"{blas['threads']} python mse2c.py " + " ".join(args) + "\n")
    assert blas == bench.machine()["blas"]                   # this process's, in-process
    assert metrics["training"] == runs.training_of(vars(cli._build_parser().parse_args(args))).record()
    assert metrics["training"]["steps"] == 12 and metrics["training"]["config"]["K"] == 2
    assert metrics["steps"] == 12 and metrics["diverged"] is None and metrics["seconds"] > 0
    assert len(metrics["jstep_held"]["mean"]) == 10
    ckpt = mse2c.load(run_dir / "checkpoint.npz")
    assert ckpt.cfg.K == 2 and ckpt.state.step == 12 and ckpt.cfg.lambda_consistency == 8.0
    assert {k: ckpt.info[k] for k in ("seed", "data_n", "data_seed", "cores")} == {
        "seed": 1, "data_n": 40, "data_seed": 0, "cores": os.cpu_count()}
    data = runs.load_planar(40, cache_dir="cache")
    recomputed = json.loads(json.dumps(runs._model_metrics(ckpt, data)))
    assert metrics["model"] == runs._fingerprint(ckpt.state.params)
    assert recomputed == {k: v for k, v in metrics.items()
                          if k not in ("seconds", "speed_ms", "model", "training", "machine")}
    assert 0 < metrics["speed_ms"] == ckpt.info["speed_ms"]     # the worker's, as it started

    status, out, err = run(capsys, "evaluate", str(run_dir / "checkpoint.npz"), "--json",
                           "--data-dir", "cache")
    assert (status, err) == (0, "")
    again = json.loads(out)
    assert again == recomputed

    check = ["evaluate", str(run_dir / "checkpoint.npz"), "--data-dir", "cache", "--check"]
    status, out, err = run(capsys, *check, str(run_dir / "metrics.json"))
    assert (status, err) == (0, "")
    assert out.splitlines()[-1] == (f"{run_dir / 'metrics.json'}: its {len(recomputed)} metrics "
                                    "are the checkpoint's")
    other = dict(metrics, state_loss={"mean": 1.5, "std": 0.5}, affine_r2=0.25)
    (tmp_path / "other.json").write_text(json.dumps(other))
    status, out, err = run(capsys, *check, str(tmp_path / "other.json"))
    assert status == 1 and err.count("\n") == 1
    assert err.startswith(f"mse2c: error: {tmp_path / 'other.json'} is not the record of "
                          f"{run_dir / 'checkpoint.npz'}: its state_loss ")
    assert ", affine_r2 0.25 (the checkpoint's " in err
    assert [word for word in err.split() if word in {"state_loss", "affine_r2", "unfolded",
                                                     "next_state_loss"}] == ["state_loss",
                                                                             "affine_r2"]

    before = (run_dir / "checkpoint.npz").read_bytes()
    status, out, err = run(capsys, *args, "--resume")
    assert (status, err) == (0, "")
    assert out.splitlines()[0] == f"resuming {Path('run') / 'checkpoint.npz'} at step 12 of 12"
    assert "step " not in out.replace("at step", "")                  # nothing retrained
    assert (run_dir / "checkpoint.npz").read_bytes() == before
    assert json.loads((run_dir / "metrics.json").read_text()) == metrics


@pytest.mark.parametrize("changed, said", [
    (["--steps", "6", "--lr", "3e-4"], "settings.lr 0.001, not 0.0003; steps 3, not 6"),
    (["--data-seed", "1"], "data.seed 0, not 1"), (["--data-n", "44"], "data.n 40, not 44"),
    (["--seed", "2"], "seed 0, not 2"),
    (["--K", "2"], "config.K 1, not 2; config.lambda_consistency 40.0, not 8.0")])
def test_resume_refuses_a_checkpoint_of_another_training_in_one_line(tmp_path, capsys, changed, said):
    """`train --resume` over a checkpoint trained otherwise trains nothing and says what
    differs; its checkpoint and record stay as they were."""
    args = ["train", "--K", "1", "--steps", "3", "--data-n", "40", "--data-dir", "cache",
            "--out", "run", "--quiet"]
    assert run(capsys, *args)[0] == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    status, out, err = run(capsys, *args, "--resume", *changed)
    assert (status, out) == (1, "")
    assert err == (f"mse2c: error: {Path('run') / 'checkpoint.npz'} is of another training "
                   f"({said}): resume it with the options it was trained with, or train it "
                   "afresh without --resume\n")
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before


def test_a_stopped_retrain_leaves_no_record_of_the_old_model(tmp_path, capsys, monkeypatch):
    """A fresh train into a folder that holds another model removes that model's checkpoint
    and record before it trains: stopped on the way (here before its first checkpoint), it
    leaves nothing that a run could take for the model it was asked to train."""
    short = ["train", "--K", "1", "--steps", "3", "--data-n", "40", "--data-dir", "cache",
             "--out", "run", "--quiet"]
    assert run(capsys, *short, "--analysis", "--control-tasks", "1", "--anywhere-tasks", "1")[0] == 0
    old = runs.training_of(vars(cli._build_parser().parse_args(short)))
    assert runs._record(tmp_path / "run", None, old) is not None

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt                      # as a kill on the way would stop it

    monkeypatch.setattr(cli, "train", stopped)
    longer = [w if w != "3" else "5000" for w in short]
    with pytest.raises(KeyboardInterrupt):
        cli.main(longer)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]
    for training in (old, runs.training_of(vars(cli._build_parser().parse_args(longer)))):
        assert runs._record(tmp_path / "run", None, training) is None


def saved_exact_model(path, info=None):
    """exact_planar_model as a checkpoint of a finished run of 0 steps."""
    params, cfg = control.exact_planar_model()
    state = mse2c.new_state(cfg, np.random.default_rng(0))
    state.params = params
    mse2c.save(path, cfg, state, info=info)
    return params, cfg


def test_a_checkpoint_that_does_not_name_its_data_is_evaluated_on_the_default_and_said(
        tmp_path, capsys, monkeypatch):
    """A checkpoint written by mse2c.save without info (in a notebook, say) names no seed
    and no data set: `evaluate` takes the default data set and says so on stderr; `train
    --resume` cannot tell what it would go on with, and refuses in one line."""
    monkeypatch.setattr(planar, "DATA_N", 40)               # the default, small for the test
    saved_exact_model(tmp_path / "run" / "checkpoint.npz")
    before = (tmp_path / "run" / "checkpoint.npz").read_bytes()
    status, out, err = run(capsys, "evaluate", str(Path("run") / "checkpoint.npz"), "--json",
                           "--data-dir", "cache")
    assert status == 0
    assert err == (f"{Path('run') / 'checkpoint.npz'} does not name its data set: using the "
                   "default one (--data-n 40, data seed 0)\n")
    expected = runs._model_metrics(mse2c.load(tmp_path / "run" / "checkpoint.npz"),
                                   runs.load_planar(40, 0, "cache"))
    assert json.loads(out)["state_loss"] == expected["state_loss"]
    status, out, err = run(capsys, "train", "--resume", "--out", "run", "--data-dir", "cache")
    assert (status, out) == (1, "")
    assert err == (f"mse2c: error: {Path('run') / 'checkpoint.npz'} does not name its seed and "
                   "data set: resume it with the options it was trained with, or train it "
                   "afresh without --resume\n")
    assert (tmp_path / "run" / "checkpoint.npz").read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock", "checkpoint.npz"]


def test_control_of_the_exact_model_on_a_task_whose_answer_is_known(tmp_path, capsys):
    """Corner task seed 1 goes from (5, 5) to (3, 37), straight down through the gap at the
    left edge: with a perfect model iLQR gets there within 3 steps of the oracle, whose score
    is (steps + 1 - m) / steps for the m moves into the goal's disc; the roadmap's route of
    observed moves gets there too, later. On the task anywhere the roadmap planner ends in
    the goal. The exact model is linear: curvature 0, and its predictions are exact."""
    saved_exact_model(tmp_path / "exact.npz", info={"data_n": 400, "data_seed": 0})
    status, out, err = run(capsys, "control", str(tmp_path / "exact.npz"), "--tasks", "1",
                           "--anywhere-tasks", "1", "--seed", "1", "--json", "--data-dir", "cache")
    assert (status, err) == (0, "")
    report = json.loads(out)
    corner = report["corner"]
    assert corner["tasks"] == {"starts": [[5, 5]], "goals": [[3, 37]]}
    settings = control.ControlSettings()
    disc = [p for p in planar.valid_positions() if np.hypot(*(p - (3, 37))) <= 2]
    m = min(len(planar.shortest_path(np.array([5, 5]), p)) - 1 for p in disc)
    assert corner["oracle"] == {"score": (settings.steps + 1 - m) / settings.steps,
                                "final_distance": 0.0, "ends_in_goal": 1.0, "blocked": 0.0,
                                "repeated": 0.0}
    for planner in ("ilqr", "roadmap", "roadmap_plain"):
        assert corner[planner]["ends_in_goal"] == 1.0
        assert corner[planner]["final_distance"] <= settings.goal_radius
    oracle = corner["oracle"]["score"]
    assert oracle - 3 / settings.steps <= corner["ilqr"]["score"] <= oracle
    assert 0.5 * oracle <= corner["roadmap"]["score"] <= oracle      # round the observed moves
    start, goal = (np.array(p[0]) for p in report["anywhere"]["tasks"].values())
    assert len(planar.shortest_path(start, goal)) - 1 >= control.MIN_MOVES
    assert report["anywhere"]["roadmap"]["ends_in_goal"] == 1.0
    assert report["anywhere"]["roadmap"]["blocked"] == 0.0
    for region in ("passages", "rooms"):
        assert report["diagnosis"][region]["prediction_error"] < 1e-10
        assert report["diagnosis"][region]["wrong_move"] == 0.0
    assert report["curvature"]["taylor_error"] < 1e-20 and report["curvature"]["A_spread"] == 0.0
    status, out, err = run(capsys, "control", str(tmp_path / "exact.npz"), "--tasks", "1",
                           "--anywhere-tasks", "1", "--seed", "1", "--data-dir", "cache")
    assert (status, err) == (0, "")                  # without --json: table1's tables, of one model
    assert out == ("corner tasks (1, seed 1):\n" + runs._markdown_control({"model": [report]}, "corner")
                   + "\nanywhere tasks (1, seed 1):\n"
                   + runs._markdown_control({"model": [report]}, "anywhere") + "\n"
                   + runs._markdown_diagnosis({"model": [report]}))


# --- table1, end to end ------------------------------------------------------------------

TWO_ROWS = (runs.Row("E2C", dict(K=1, stability="none")), runs.Row("ms-E2C(3)", dict(K=3)))


def short_workers(monkeypatch):
    """Short control episodes (tests/short_control.py) here and in table1's workers."""
    shorten(monkeypatch.setattr)
    monkeypatch.setattr(runs, "_train_command", lambda argv: [
        sys.executable, str(ROOT / "tests" / "short_control.py"), *argv])


def models_record(out, folders, did):
    """What run.json says of each model folder: did, and the machine and training time its
    metrics.json names."""
    every = {f: json.loads((out / f / "metrics.json").read_text()) for f in folders}
    return {f: {"did": did, "machine": m["machine"], "seconds": m["seconds"]}
            for f, m in every.items()}


def test_tiny_table1_writes_its_tables_figures_and_records_and_trains_only_what_they_lack(
        tmp_path, capsys, monkeypatch):
    """Two rows x one seed, three steps each, two at a time, short control episodes, into a
    folder whose name has a space, with --lr 3e-4 passed on. Each worker writes its model's
    whole record, naming the training asked for. A second invocation runs no worker and
    writes run.json again, every model reused; a third, with every checkpoint gone, trains
    nothing and makes the same tables and figures from the records alone; a fourth, asking
    for four steps, trains both models again."""
    monkeypatch.setitem(runs.TABLE1_PARTS, "table1", TWO_ROWS)
    short_workers(monkeypatch)
    args = ["table1", "--parts", "table1", "--seeds", "1", "--steps", "3", "--jobs", "2",
            "--out", "t 1", "--data-dir", "cache", "--data-n", "40", "--control-tasks", "1",
            "--anywhere-tasks", "1", "--lr", "3e-4"]
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "")
    out_dir = tmp_path / "t 1"
    folders = {"e2c-seed0", "ms-e2c-3-seed0"}
    assert {p.name for p in out_dir.iterdir() if p.is_dir()} == folders
    data = runs.load_planar(40, cache_dir="cache")
    for folder in folders:
        ckpt = mse2c.load(out_dir / folder / "checkpoint.npz")
        assert ckpt.state.step == ckpt.steps == 3 and ckpt.info["seed"] == int(folder[-1])
        assert ckpt.cfg.K == (1 if folder.startswith("e2c") else 3) and ckpt.settings.lr == 3e-4
        metrics = json.loads((out_dir / folder / "metrics.json").read_text())
        assert metrics["state_loss_public"] == runs._model_metrics(ckpt, data)["state_loss_public"]
        assert metrics["training"] == runs.checkpoint_training(ckpt).record()
        assert metrics["training"]["settings"]["lr"] == 3e-4
        words = shlex.split((out_dir / folder / "command.txt").read_text())
        assert words[:2] == [f"OPENBLAS_CORETYPE={metrics['machine']['blas']['kernel']}",
                             "OPENBLAS_NUM_THREADS=1"]            # what the worker ran under
        command = words[2:]
        assert command[:3] == ["python", "mse2c.py", "train"]
        assert command[command.index("--out") + 1] == str(Path("t 1") / folder)
        assert command[command.index("--lr") + 1] == "3e-4" and "--analysis" in command
        assert metrics["machine"]["blas"]["threads"] == 1            # one a worker, two at once
        assert metrics["machine"]["numpy"] == np.__version__
        assert runs.training_of(vars(cli._build_parser().parse_args(command[2:]))).record() == \
            metrics["training"]                            # the command makes it again
        record = runs._record(out_dir / folder, {"corner": 1, "anywhere": 1})
        assert record["figures"]["model"] == runs._fingerprint(ckpt.state.params)
        assert record["analysis"]["of"]["model"] == record["figures"]["model"]
    table = runs._aggregate(TWO_ROWS, {row.name: [out_dir / f"{runs._slug(row.name)}-seed0"]
                                       for row in TWO_ROWS})
    text = (out_dir / "table1.md").read_text()
    assert text.startswith("# Table 1, reproduced\n\n" + runs._markdown_table(table))
    assert "| exact model (`exact_planar_model`) |" in text
    assert "\n| E2C | 0 | " in text and "## Stability ablation" not in text
    record = json.loads((out_dir / "run.json").read_text())
    assert set(record) == {"command", "seeds", "steps", "jobs", "threads", "train_args", "parts",
                           "data", "cores", "speed", "numpy", "simd", "blas", "cpu", "wall_seconds",
                           "models"}
    assert record["command"] == shlex.join(["python", "mse2c.py"] + args)
    assert (record["seeds"], record["steps"], record["jobs"], record["threads"]) == ([0], 3, 2, 1)
    assert record["parts"] == ["table1"]
    assert record["train_args"] == ["--lr", "3e-4"]
    assert record["data"] == {"n": 40, "T": planar.DATA_T, "seed": planar.DATA_SEED}
    assert record["cores"] == os.cpu_count() and record["speed"]["of"] == bench.SPEED_PROBE
    assert record["speed"]["loss_and_grads_ms"] > 0 and record["wall_seconds"] > 0
    assert record["models"] == models_record(out_dir, sorted(folders), "trained")
    assert text.endswith(runs._protocol_note(record))
    assert "It trained 2 of its 2 models and read the records of 0;" in text
    tables = text[:-len(runs._protocol_note(record))]
    assert json.loads((out_dir / "table1.json").read_text()) == json.loads(json.dumps(table))
    figures_made = ("latent_maps.png", "curves.png", "jstep.png", "predictions.png", "control.png")
    pictures = {figure: (out_dir / figure).read_bytes() for figure in figures_made}
    assert all(picture.startswith(b"\x89PNG") for picture in pictures.values())

    def model_files():
        return {p: p.read_bytes() for f in folders for p in sorted((out_dir / f).iterdir())}

    def reused():
        """run.json of a run that trained nothing: this run's, every model reused."""
        again = json.loads((out_dir / "run.json").read_text())
        assert {k: v for k, v in again.items() if k not in ("wall_seconds", "speed", "models")} \
            == {k: v for k, v in record.items() if k not in ("wall_seconds", "speed", "models")}
        assert again["models"] == models_record(out_dir, sorted(folders), "reused")
        assert (out_dir / "table1.md").read_text() == tables + runs._protocol_note(again)
        assert "It trained 0 of its 2 models and read the records of 2;" in tables + \
            runs._protocol_note(again)

    kept = model_files()
    with monkeypatch.context() as patch:         # the figures again, but not drawn twice
        drawn = []
        patch.setattr(runs, "_write_figures", lambda out, *rest: drawn.append("figures"))
        status, out, err = run(capsys, *args)
    assert (status, err) == (0, "") and drawn == ["figures"]
    assert model_files() == kept                 # no worker ran: logs, records, checkpoints
    reused()

    for folder in folders:                       # the records alone
        (out_dir / folder / "checkpoint.npz").unlink()
    kept = model_files()
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "")
    assert model_files() == kept
    assert json.loads((out_dir / "table1.json").read_text()) == json.loads(json.dumps(table))
    reused()
    assert {figure: (out_dir / figure).read_bytes() for figure in figures_made} == pictures

    longer = [w if w != "3" else "4" for w in args]
    with monkeypatch.context() as patch:
        patch.setattr(runs, "_write_figures", lambda out, *rest: None)
        status, out, err = run(capsys, *longer)
    assert (status, err) == (0, "")
    for folder in folders:
        metrics = json.loads((out_dir / folder / "metrics.json").read_text())
        assert metrics["steps"] == metrics["training"]["steps"] == 4
        assert mse2c.load(out_dir / folder / "checkpoint.npz").state.step == 4
    assert "4 steps each" in (out_dir / "table1.md").read_text()
    assert json.loads((out_dir / "run.json").read_text())["models"] == models_record(
        out_dir, sorted(folders), "trained")


def test_a_failed_table1_worker_ends_the_run_in_one_line_naming_it(tmp_path, capsys, monkeypatch):
    """A model whose training fails (K = 50 > the data's 10 steps: only `train` finds it)
    stops table1 with exit 1 and one line naming the model and its log; the other worker,
    with 100000 steps to go, is killed. The run's record is written, each model unfinished
    (a resumed run says what it did)."""
    monkeypatch.setitem(runs.TABLE1_PARTS, "table1", (runs.Row("E2C", dict(K=1, stability="none")),
                                                      runs.Row("broken", dict(K=50))))
    monkeypatch.setattr(runs, "_train_command", lambda argv: [     # each worker names its pid
        sys.executable, "-c", f"import os, sys, runpy; sys.path.insert(0, {str(ROOT)!r}); out = sys.argv[sys.argv.index('--out') + 1]; "
        "os.makedirs(out, exist_ok=True); open(os.path.join(out, 'worker.pid'), 'w').write("
        "str(os.getpid())); sys.argv = ['mse2c.py'] + sys.argv[1:]; "
        f"runpy.run_path({str(ROOT / 'mse2c.py')!r}, run_name='__main__')", *argv])
    status, out, err = run(capsys, "table1", "--parts", "table1", "--seeds", "1", "--steps",
                           "100000", "--jobs", "2", "--out", "t1", "--data-dir", "cache",
                           "--data-n", "40")
    log = Path("t1") / "broken-seed0" / "train.log"
    assert status == 1
    assert err == ("mse2c: error: training broken, seed 0 failed (exit status 1): mse2c: error: "
                   "data.x: expected trajectories of at least 51 frames (T >= 50), got 11; its "
                   f"log: {log}\n")
    assert not (tmp_path / "t1" / "e2c-seed0" / "metrics.json").exists()
    record = json.loads((tmp_path / "t1" / "run.json").read_text())     # for its resumption
    assert record["wall_seconds"] > 0 and record["steps"] == 100000
    assert record["models"] == {name: {"did": "unfinished", "machine": None, "seconds": None}
                                for name in ("e2c-seed0", "broken-seed0")}
    pid = int((tmp_path / "t1" / "e2c-seed0" / "worker.pid").read_text())
    with pytest.raises(ProcessLookupError):               # the other worker: killed, reaped
        os.kill(pid, 0)


def test_a_table1_on_a_folder_another_run_holds_is_refused_in_one_line(tmp_path, capsys):
    with runs.locked(tmp_path / "t1"):
        status, out, err = run(capsys, "table1", "--parts", "table1", "--seeds", "1", "--steps",
                               "3", "--out", "t1", "--data-dir", "cache", "--data-n", "40")
    assert (status, out) == (1, "")
    assert err == (f"mse2c: error: {Path('t1')} is in use by another run (it holds "
                   f"{Path('t1') / '.lock'}); wait for that run to end, or give this one "
                   "another folder\n")
    assert sorted(p.name for p in (tmp_path / "t1").iterdir()) == [".lock"]


def test_the_main_job_reports_its_two_models_and_trains_what_it_is_asked(
        tmp_path, capsys, monkeypatch):
    """E2C and ms-E2C(5), 3 steps each on tiny data (figures not drawn: see test_figures):
    metrics.md holds their table, a note naming the wrong maps (three steps make no right
    map) that points at the held-out seeds' rate, and the note of run.json. Run again, it
    trains nothing and writes run.json again, both models reused; asked for 4 steps over the
    3-step checkpoints, it trains both again, and says so; on a fresh clone (records, no
    checkpoints) it trains, and says so."""
    drawn = []
    monkeypatch.setattr(runs, "_write_figures", lambda out, *rest: drawn.append(out))
    args = ["main", "--steps", "3", "--data-n", "40", "--data-dir", "cache", "--out", "m"]
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "") and drawn == [Path("m")]
    e2c, ms = runs.MAIN_ROWS
    table = runs._aggregate(runs.MAIN_ROWS, {
        row.name: [tmp_path / "m" / f"{runs._slug(row.name)}-seed0"] for row in runs.MAIN_ROWS})
    ckpt = mse2c.load(tmp_path / "m" / "ms-e2c-5-seed0" / "checkpoint.npz")
    assert (ckpt.cfg.K, ckpt.settings.batch, ckpt.steps, ckpt.cfg.B_init,
            ckpt.settings.consistency_boost) == (5, runs.MAIN_BATCH, 3, ms.options["B_init"], 4.0)
    ckpt = mse2c.load(tmp_path / "m" / "e2c-seed0" / "checkpoint.npz")
    assert (ckpt.cfg.K, ckpt.settings.batch, ckpt.steps, ckpt.cfg.B_init) == (
        1, 2 * runs.MAIN_BATCH, 5, e2c.options["B_init"])      # 1.6 x 3 steps, rounded
    assert e2c.options["B_init"] == ms.options["B_init"] == 0.3
    record = json.loads((tmp_path / "m" / "run.json").read_text())
    assert record["command"] == "python mse2c.py " + " ".join(args)
    assert (record["seeds"], record["steps"], record["lengths"]) == ([0], 3, {"E2C": 1.6})
    assert record["train_args"] == []
    assert record["blas"]["threads"] >= 1 and record["numpy"] == np.__version__
    names = ("e2c-seed0", "ms-e2c-5-seed0")
    assert [m["did"] for m in record["models"].values()] == ["trained", "trained"]
    assert list(record["models"]) == list(names)
    wrong = [name for name, e in table.items() if e["right_maps"] < e["runs"]]
    assert wrong == ["E2C", "ms-E2C(5)"]                     # 3 steps: no map is right
    assert (tmp_path / "m" / "metrics.md").read_text() == (
        "# The main job: E2C and ms-E2C(5) on Planar\n\n" + runs._markdown_table(table) + "\n"
        + "\n**E2C, ms-E2C(5): the map is wrong** (unfolded or affine R² not above 0.95), as it "
        "is for some seeds nobody tuned on: results/heldout/spread.md gives the rate of right "
        "maps.\n" + "\n" + runs._protocol_note(record))
    logs = {name: (tmp_path / "m" / name / "train.log").read_text() for name in names}
    status, out, err = run(capsys, *args)                # finished: nothing to do
    assert (status, err) == (0, "")
    again = json.loads((tmp_path / "m" / "run.json").read_text())
    assert [m["did"] for m in again["models"].values()] == ["reused", "reused"]
    assert [m["seconds"] for m in again["models"].values()] == [
        m["seconds"] for m in record["models"].values()]
    assert {name: (tmp_path / "m" / name / "train.log").read_text() for name in logs} == logs
    longer = [w if w != "3" else "4" for w in args]
    status, out, err = run(capsys, *longer)
    assert (status, err) == (0, "")
    for name, (was, now) in zip(logs, ((5, 6), (3, 4))):   # E2C: 1.6 times as many
        folder = Path("m") / name
        assert (f"{folder}: its checkpoint is of another training (steps {was}, not {now}): "
                "trained again from the start") in out.splitlines()
        assert mse2c.load(tmp_path / folder / "checkpoint.npz").state.step == now
        assert json.loads((tmp_path / folder / "metrics.json").read_text())["steps"] == now
    for name in logs:                                    # a fresh clone: records, no checkpoints
        (tmp_path / "m" / name / "checkpoint.npz").unlink()
    status, out, err = run(capsys, *longer)
    assert (status, err) == (0, "")
    for name in logs:
        assert (f"{Path('m') / name}: its record is whole but its checkpoint is missing: trained "
                "again") in out.splitlines()
    assert mse2c.load(tmp_path / "m" / "ms-e2c-5-seed0" / "checkpoint.npz").state.step == 4  # trained
    assert [m["did"] for m in json.loads((tmp_path / "m" / "run.json").read_text())[
        "models"].values()] == ["trained", "trained"]


def test_the_spread_trains_each_seed_under_each_kernel_once(tmp_path, capsys, monkeypatch):
    """`spread` over one seed and the kernel this machine runs: each model's record names
    that kernel; run again it trains nothing and says so in run.json; a record made under
    another kernel, or naming no machine, is trained again, and said; so are records of
    another thread count. Wrong maps (three steps make no right one) are drawn in
    wrong_maps.png and named. A kernel OpenBLAS does not run as asked is refused."""
    kernel = bench.machine()["blas"]["kernel"]
    if bench.machine()["blas"]["library"] != "openblas" or not kernel:
        pytest.skip("the kernels are OpenBLAS's")
    monkeypatch.setattr(runs, "_write_figures", lambda *args: None)
    args = ["spread", "--seeds", "1", "--steps", "3", "--kernels", kernel, "--data-n", "40",
            "--data-dir", "cache", "--out", "sp"]
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "")
    table = json.loads((tmp_path / "sp" / "spread.json").read_text())
    assert list(table) == ["E2C", "ms-E2C(5)"] and table["E2C"]["of"] == 1
    assert table["E2C"]["seeds"] == [0] and table["E2C"]["right_maps"] == 0
    assert table["E2C"]["wrong"] == [[kernel, 0]] and table["E2C"]["interval"] == runs.wilson(0, 1)
    assert (tmp_path / "sp" / "wrong_maps.png").read_bytes().startswith(b"\x89PNG")
    assert f"Wrong maps: E2C seed 0 ({kernel}); ms-E2C(5) seed 0 ({kernel}) (wrong_maps.png)." in \
        (tmp_path / "sp" / "spread.md").read_text()
    names = ("e2c-seed0", "ms-e2c-5-seed0")
    folders = [tmp_path / "sp" / kernel / name for name in names]
    for folder in folders:
        metrics = json.loads((folder / "metrics.json").read_text())
        assert metrics["machine"]["blas"]["kernel"] == kernel
        assert metrics["machine"]["blas"]["threads"] == 1
        assert [table[n]["runs"][kernel][0]["affine_r2"] for n in table if
                folder.name.startswith(runs._slug(n) + "-")] == [metrics["affine_r2"]]
    record = json.loads((tmp_path / "sp" / "run.json").read_text())
    assert record["kernels"] == [kernel] and record["threads"] == 1
    assert {m: e["did"] for m, e in record["models"].items()} == {
        f"{kernel}/{name}": "trained" for name in names}
    logs = [(f / "train.log").read_text() for f in folders]
    assert run(capsys, *args)[0] == 0
    assert [(f / "train.log").read_text() for f in folders] == logs
    again = json.loads((tmp_path / "sp" / "run.json").read_text())
    assert {m: e["did"] for m, e in again["models"].items()} == {
        f"{kernel}/{name}": "reused" for name in names}
    assert [e["machine"] for e in again["models"].values()] == [
        e["machine"] for e in record["models"].values()]
    metrics = json.loads((folders[0] / "metrics.json").read_text())
    metrics["machine"]["blas"]["kernel"] = "Other"
    (folders[0] / "metrics.json").write_text(json.dumps(metrics))
    unnamed = json.loads((folders[1] / "metrics.json").read_text())
    del unnamed["machine"]                                    # a record made before machines
    (folders[1] / "metrics.json").write_text(json.dumps(unnamed))
    status, out, err = run(capsys, *args)
    assert (status, err) == (0, "")
    assert (f"{Path('sp') / kernel / 'e2c-seed0'}: its record was made under the Other kernel "
            "with 1 BLAS thread: trained again") in out.splitlines()
    assert f"{Path('sp') / kernel / 'ms-e2c-5-seed0'}: its record names no machine: trained " \
           "again" in out.splitlines()
    for folder in folders:
        made = json.loads((folder / "metrics.json").read_text())["machine"]["blas"]
        assert made["kernel"] == kernel
    status, out, err = run(capsys, *args, "--threads", "2")     # records of 1 thread: again
    assert (status, err) == (0, "")
    for folder in folders:
        assert f"{Path('sp') / kernel / folder.name}: its record was made under the {kernel} " \
               "kernel with 1 BLAS thread: trained again" in out.splitlines()
        assert json.loads((folder / "metrics.json").read_text())["machine"]["blas"]["threads"] == 2
    assert "with 2 BLAS threads a model" in (tmp_path / "sp" / "spread.md").read_text()
    status, out, err = run(capsys, "spread", "--seeds", "1", "--steps", "3", "--kernels",
                           "NoSuchKernel", "--data-dir", "cache", "--out", "sp2")
    assert status == 1 and err.startswith("mse2c: error: --kernels NoSuchKernel: ")
