"""The laboratory's multi-model runs (lab/runs.py), layer by layer on small fake inputs:
the table's numbers, its Markdown, the run record, the worker pool, the analysis cache."""

import dataclasses
import io
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import control
import mse2c
import planar
from helpers import small_config
from lab import bench, figures, runs
from lab.variants import PUBLIC_RECIPE


def write_metrics(folder, state, next_state, jstep, unfolded, affine_r2, diverged=None):
    """A model folder's metrics.json as `train` writes it, with the numbers given:
    state, next_state: (mean, std); jstep: the j-step means (held; re-evaluated is 10x);
    the public code's protocol: state loss 4 more, std 1 more, next state loss 2 less."""
    folder.mkdir(parents=True)
    metrics = {"state_loss": {"mean": state[0], "std": state[1]},
               "next_state_loss": {"mean": next_state[0], "std": next_state[1]},
               "state_loss_public": {"mean": state[0] + 4, "std": state[1] + 1},
               "next_state_loss_public": {"mean": next_state[0] - 2, "std": next_state[1]},
               "jstep_held": {"mean": list(jstep), "std": [0.0] * len(jstep)},
               "jstep_reevaluated": {"mean": [10 * j for j in jstep], "std": [0.0] * len(jstep)},
               "unfolded": unfolded, "affine_r2": affine_r2, "steps": 5, "planned_steps": 5,
               "diverged": diverged, "seconds": 60.0 * state[0]}
    (folder / "metrics.json").write_text(json.dumps(metrics))


@pytest.fixture
def three_seeds(tmp_path):
    """Two methods of three seeds each, with numbers whose aggregates are known."""
    rows = (runs.Row("E2C", {}), runs.Row("mine", {}))
    folders = {row.name: [tmp_path / f"{runs._slug(row.name)}-seed{s}" for s in range(3)]
               for row in rows}
    e2c, mine = folders["E2C"], folders["mine"]
    write_metrics(e2c[0], (10.0, 3.0), (20.0, 1.0), (1, 2, 3), 1.0, 0.99)
    write_metrics(e2c[1], (12.0, 4.0), (22.0, 2.0), (3, 4, 5), 0.96, 0.95)   # R² not above 0.95
    write_metrics(e2c[2], (14.0, 0.0), (30.0, 2.0), (5, 6, 7), 0.5, 0.99, "step 7: it ran away")
    for folder, value in zip(mine, (1.0, 1.0, 1.0)):
        write_metrics(folder, (value, 0.5), (value, 0.5), (value,), 1.0, 1.0)
    return rows, folders


def test_aggregate_pools_the_seeds_of_each_method(three_seeds):
    """mean: the mean of the models' means; std: the root mean square of their stds (the
    test samples' spread); seed_std: the spread (ddof 0) of their means across seeds."""
    table = runs._aggregate(*three_seeds)
    e2c = table["E2C"]
    assert (e2c["runs"], e2c["diverged"], e2c["right_maps"]) == (3, 1, 1)
    assert e2c["state_loss"] == pytest.approx(
        {"mean": 12.0, "std": math.sqrt((9 + 16 + 0) / 3), "seed_std": math.sqrt(8 / 3)})
    assert e2c["next_state_loss"] == pytest.approx(
        {"mean": 24.0, "std": math.sqrt((1 + 4 + 4) / 3), "seed_std": math.sqrt(56 / 3)})
    assert e2c["state_loss_public"] == pytest.approx(
        {"mean": 16.0, "std": math.sqrt((16 + 25 + 1) / 3), "seed_std": math.sqrt(8 / 3)})
    assert e2c["next_state_loss_public"] == pytest.approx(
        {"mean": 22.0, "std": math.sqrt((1 + 4 + 4) / 3), "seed_std": math.sqrt(56 / 3)})
    assert e2c["jstep_held"] == [3.0, 4.0, 5.0]
    assert e2c["jstep_reevaluated"] == [30.0, 40.0, 50.0]
    assert e2c["unfolded"] == pytest.approx({"mean": 2.46 / 3, "seed_std": np.std([1, 0.96, 0.5])})
    assert e2c["affine_r2"] == pytest.approx({"mean": 2.93 / 3, "seed_std": np.std([0.99, 0.95, 0.99])})
    assert [s["diverged"] for s in e2c["seeds"]] == [None, None, "step 7: it ran away"]
    assert [s["state_loss"]["mean"] for s in e2c["seeds"]] == [10.0, 12.0, 14.0]
    mine = table["mine"]
    assert mine["state_loss"] == {"mean": 1.0, "std": 0.5, "seed_std": 0.0}
    assert (mine["diverged"], mine["right_maps"]) == (0, 3)


def test_markdown_table_shows_the_pooled_numbers_beside_the_papers(three_seeds):
    text = runs._markdown_table(runs._aggregate(*three_seeds))
    lines = text.splitlines()
    assert lines[0] == ("| method | state loss | next state loss | public code's protocol: "
                        "state loss | next state loss | map unfolded | map affine R² "
                        "| right maps | paper: state loss | paper: next state loss |")
    assert lines[2] == ("| E2C (1 of 3 diverged) | 12.00 ± 2.89 (± 1.63) | 24.00 ± 1.73 (± 4.32) "
                        "| 16.00 ± 3.74 (± 1.63) | 22.00 ± 1.73 (± 4.32) "
                        "| 0.820 (± 0.227) | 0.977 (± 0.019) | 1 of 3 | 7.6 ± 2.3 | 10.1 ± 2.7 |")
    assert lines[3] == ("| mine | 1.00 ± 0.50 (± 0.00) | 1.00 ± 0.50 (± 0.00) | 5.00 ± 1.50 "
                        "(± 0.00) | -1.00 ± 0.50 (± 0.00) | 1.000 (± 0.000) "
                        "| 1.000 (± 0.000) | 3 of 3 | - | - |")
    assert len(lines) == 4
    without = runs._markdown_table(runs._aggregate(*three_seeds), paper=False).splitlines()
    assert without[3] == lines[3].rsplit(" - | - |", 1)[0]


def test_a_one_seed_table_gives_no_spread_across_seeds(three_seeds):
    """A method of one seed has no spread across seeds: no "(± ...)" in its cells."""
    rows, folders = three_seeds
    table = runs._aggregate(rows, {name: fs[:1] for name, fs in folders.items()})
    lines = runs._markdown_table(table).splitlines()
    assert lines[2] == ("| E2C | 10.00 ± 3.00 | 20.00 ± 1.00 | 14.00 ± 4.00 | 18.00 ± 1.00 "
                        "| 1.000 | 0.990 | 1 of 1 | 7.6 ± 2.3 | 10.1 ± 2.7 |")
    assert "(±" not in "".join(lines)


def test_markdown_runs_has_a_row_per_model(three_seeds):
    lines = runs._markdown_runs(runs._aggregate(*three_seeds)).splitlines()
    assert lines[2:5] == ["| E2C | 0 | 10.00 | 20.00 | 14.00 | 18.00 | 1.000 | 0.990 | - | 10.0 |",
                          "| E2C | 1 | 12.00 | 22.00 | 16.00 | 20.00 | 0.960 | 0.950 | - | 12.0 |",
                          "| E2C | 2 | 14.00 | 30.00 | 18.00 | 28.00 | 0.500 | 0.990 | step 7: it "
                          "ran away | 14.0 |"]
    assert len(lines) == 2 + 6


def planner(score, blocked=0.0):
    return {"score": score, "final_distance": 10 * score, "ends_in_goal": float(score > 0.5),
            "blocked": blocked, "repeated": blocked / 2}


def region(error):
    return {"prediction_error": error, "wrong_move": error / 10, "blocked_choice": error / 20,
            "grid_step": 1 - error, "coverage": 1 + error}


def analysis(score, taylor, spread):
    protocol = {"ilqr": planner(score), "roadmap": planner(score / 2, blocked=4 * score),
                "roadmap_plain": planner(score / 4)}
    return {"corner": protocol, "anywhere": protocol,
            "diagnosis": {"passages": region(2 * score), "rooms": region(score)},
            "curvature": {"taylor_error": taylor, "A_spread": spread}}


ANALYSES = {"E2C": [analysis(0.2, 1e-3, 0.1), analysis(0.4, 3e-3, 0.3)],
            "Non-linear E2C": [analysis(0.5, 0.01, None), analysis(0.5, 0.03, None)]}
EXACT = {"corner": {"ilqr": planner(0.25), "roadmap": planner(0.8), "roadmap_plain": planner(0.7),
                    "oracle": planner(0.8)},
         "diagnosis": {"passages": region(0.0), "rooms": region(0.0)},
         "curvature": {"taylor_error": 2e-4, "A_spread": 5e-4}}


def test_markdown_control_gives_mean_and_spread_across_models_then_the_references():
    lines = runs._markdown_control(ANALYSES, "corner", EXACT).splitlines()
    assert lines[2] == ("| E2C | 0.300 ± 0.100 | 0.00 ± 0.00 | 0.150 ± 0.050 | 19 % "
                        "| 1.50 ± 0.50 | 0.00 ± 0.00 | 1.20 ± 0.40 | 0.60 ± 0.20 "
                        "| 0.075 ± 0.025 | 0.00 ± 0.00 |")
    assert lines[3].startswith("| Non-linear E2C | 0.500 ± 0.000 | 0.00 ± 0.00 | 0.250 ± 0.000 | 31 % |")
    assert lines[4] == ("| exact model (`exact_planar_model`) | 0.250 | 0.00 | 0.800 | 100 % "
                        "| 8.00 | 1.00 | 0.00 | 0.00 | 0.700 | 1.00 |")
    assert lines[5] == ("| oracle (shortest path on the true grid) | - | - | 0.800 | 100 % | 8.00 "
                        "| 1.00 | 0 | 0 | - | - |")
    assert lines[6].startswith("| PCC, as PC3 reports it | 0.566 ± 0.032 |")
    anywhere = runs._markdown_control(ANALYSES, "anywhere", {"anywhere": EXACT["corner"]})
    assert "PCC" not in anywhere and anywhere.splitlines()[2] == lines[2]


def test_markdown_control_of_models_alone_scores_them_against_their_own_tasks_oracle():
    """As the control command prints one model: no exact row; the oracle of its own tasks."""
    alone = {"model": [dict(ANALYSES["E2C"][0], corner={**ANALYSES["E2C"][0]["corner"],
                                                        "oracle": planner(0.4)})]}
    lines = runs._markdown_control(alone, "corner").splitlines()
    assert lines[2].startswith("| model | 0.200 ± 0.000 | 0.00 ± 0.00 | 0.100 ± 0.000 | 25 % |")
    assert lines[3].startswith("| oracle (shortest path on the true grid) | - | - | 0.400 |")
    assert "exact model" not in "".join(lines) and lines[4].startswith("| PCC")
    assert "exact model" not in runs._markdown_diagnosis(alone)


def test_markdown_diagnosis_gives_each_region_and_the_curvature_per_method():
    lines = runs._markdown_diagnosis(ANALYSES, EXACT).splitlines()
    assert lines[2] == ("| E2C | 0.600 | 6.0 % | 3.0 % | 0.40 | 0.300 | 3.0 % | 1.5 % | 0.70 "
                        "| 1.60 / 1.30 | 0.0020 | 0.2000 |")
    assert lines[3].endswith("| 2.00 / 1.50 | 0.0200 | - |")          # no A_t: non-linear
    assert lines[4] == ("| exact model (`exact_planar_model`) | 0.000 | 0.0 % | 0.0 % | 1.00 "
                        "| 0.000 | 0.0 % | 0.0 % | 1.00 | 1.00 / 1.00 | 0.0002 | 0.0005 |")
    del EXACT["curvature"]                  # never computed: not shown as a number
    try:
        with pytest.raises(KeyError):
            runs._markdown_diagnosis(ANALYSES, EXACT)
    finally:
        EXACT["curvature"] = {"taylor_error": 2e-4, "A_spread": 5e-4}


# --- the run record -----------------------------------------------------------------

MODEL_MACHINE = {"numpy": "1.0", "blas": {"library": "openblas", "version": "0.3",
                                          "kernel": "Haswell", "threads": 1}, "cpu": "C"}


def run_plan(out, did, machines=None, seconds=None):
    """A Plan of E2C models in out/e2c-seed<s>, one per entry of `did` ("trains", "resumes",
    "reused", as `_plan` says), each with its whole record (`model_folder`), naming
    machines[s] (None: no machine) and seconds[s] of training; a did of None: the worker
    left no record (its training failed), the Plan says "trains"."""
    plan = runs.Plan([], {}, {"E2C": []}, {})
    for s, d in enumerate(did):
        folder, training = out / f"e2c-seed{s}", asked_training(seed=s)
        if d is not None:
            model_folder(folder, training, machine=(machines or {}).get(s, MODEL_MACHINE),
                         seconds=(seconds or {}).get(s, 60.0 * (s + 1)))
        plan.folders["E2C"].append(folder)
        plan.training[folder], plan.did[folder] = training, d or "trains"
    return plan


def record(out, argv, seconds, plan, ms=21.5):
    """The record of a run of `seconds` on a machine of 2 cores at `ms` per call, which did
    what `plan` says."""
    machine = {"cores": 2, "speed": {"loss_and_grads_ms": ms, "of": bench.SPEED_PROBE},
               **MODEL_MACHINE}
    return runs._run_record(out, argv, time.perf_counter() - seconds, plan, machine,
                            seeds=[0, 1], steps=5, jobs=2, train_args=["--lr", "3e-4"], data_n=40)


def test_run_record_says_how_to_make_the_result_again_and_nothing_else(tmp_path):
    """The command, its settings, the machine, the wall time, and per model (its folder in
    out) what the run did, the machine its record names and its training time."""
    plan = run_plan(tmp_path, ["trains", "reused"], machines={1: None}, seconds={1: None})
    first = record(tmp_path, ["table1", "--seeds", "2", "--out", "my results"], 100, plan)
    assert first == {"command": "python mse2c.py table1 --seeds 2 --out 'my results'",
                     "seeds": [0, 1], "steps": 5, "jobs": 2, "train_args": ["--lr", "3e-4"],
                     "data": {"n": 40, "T": 10, "seed": 0}, "cores": 2,
                     "speed": {"loss_and_grads_ms": 21.5, "of": bench.SPEED_PROBE},
                     **MODEL_MACHINE, "wall_seconds": pytest.approx(100, abs=1),
                     "models": {"e2c-seed0": {"did": "trained", "machine": MODEL_MACHINE,
                                              "seconds": 60.0},
                                "e2c-seed1": {"did": "reused", "machine": None, "seconds": None}}}
    assert json.loads((tmp_path / "run.json").read_text()) == first


def test_a_run_record_is_of_this_run_and_says_what_it_did_with_each_model(tmp_path):
    """Every run writes run.json afresh: its own command, machine and wall time (a run that
    goes on from a stopped one's checkpoints does not add the earlier time: each model's
    training time is in its own entry). A rerun that trains nothing says every model was
    reused, with the machine and training time its record names; a model whose worker left
    no whole record is "unfinished"."""
    plan = run_plan(tmp_path, ["trains", "trains"])
    assert [m["did"] for m in record(tmp_path, ["table1"], 100, plan)["models"].values()] == \
        ["trained", "trained"]
    plan.did = dict.fromkeys(plan.did, "reused")                 # finished: nothing trained
    for ms in (99.0, 98.0):
        again = record(tmp_path, ["table1"], 10, plan, ms=ms)
        assert json.loads((tmp_path / "run.json").read_text()) == again
        assert again["wall_seconds"] == pytest.approx(10, abs=1)
        assert again["speed"]["loss_and_grads_ms"] == ms
        assert again["models"] == {f"e2c-seed{s}": {"did": "reused", "machine": MODEL_MACHINE,
                                                    "seconds": 60.0 * (s + 1)} for s in (0, 1)}
    resumed = run_plan(tmp_path / "r", ["resumes", None])        # the second worker failed
    (tmp_path / "r" / "run.json").write_text("{not json")          # an earlier one, broken
    made = record(tmp_path / "r", ["table1", "--steps", "9"], 30, resumed)
    assert made["wall_seconds"] == pytest.approx(30, abs=1)
    assert made["command"] == "python mse2c.py table1 --steps 9"
    assert made["models"] == {"e2c-seed0": {"did": "resumed", "machine": MODEL_MACHINE,
                                            "seconds": 60.0},
                              "e2c-seed1": {"did": "unfinished", "machine": None, "seconds": None}}
    assert json.loads((tmp_path / "r" / "run.json").read_text()) == made


def test_protocol_note_names_the_command_the_machine_and_where_the_columns_are_explained(tmp_path):
    """...and how many models the run trained and read, how many of those read name no
    machine, and their training times summed (here 1800 + 3600 s)."""
    plan = run_plan(tmp_path, ["trains", "reused"], machines={1: None},
                    seconds={0: 1800.0, 1: 3600.0})
    note = runs._protocol_note(record(tmp_path, ["main"], 90, plan))
    assert note == ("\nMean ± std over test samples (± std across seeds, in brackets); seeds "
                    "[0, 1], 5 steps each. Map columns: see docs/evaluation.md, \"How the maps "
                    "are judged\"; a map is right when both are above 0.95. Made by `python "
                    "mse2c.py main` in 1.5 min on 2 cores, at 21.5 ms per loss_and_grads of "
                    "ms-E2C(5), mlp decoder, N = 128, float32, best of 5 calls; numpy 1.0, "
                    "openblas 0.3, C. It trained 1 of its 2 models and read the records of 1 "
                    "(1 of which name no machine); their training times sum to 1.5 h "
                    "(run.json, per model).\n")
    plan = run_plan(tmp_path / "all", ["reused", "reused"], seconds={0: 1800.0, 1: 1800.0})
    note = runs._protocol_note(record(tmp_path / "all", ["main"], 90, plan))
    assert note.endswith("C. It trained 0 of its 2 models and read the records of 2; their "
                         "training times sum to 1.0 h (run.json, per model).\n")
    one_seed = runs._protocol_note({**record(tmp_path / "all", ["main"], 90, plan), "seeds": [0]})
    assert one_seed.startswith("\nMean ± std over test samples; seeds [0], 5 steps each.")


def recorded_process(out, code_inside, planned=True):
    """A process that runs `code_inside` within `_recorded`, after its run has planned one
    trained model in out (if planned; its machine measured as 1.0 ms): -> the process, done."""
    script = f"""
import sys, time
from pathlib import Path
from types import SimpleNamespace
sys.path[:0] = [{str(Path(runs.__file__).resolve().parent.parent)!r},
                {str(Path(__file__).resolve().parent)!r}]
from lab import runs
import test_runs
runs.speed_ms = lambda: 1.0
runs.load_planar = lambda n, cache_dir: None
out = Path(sys.argv[1])
runs._run = lambda plan: vars(plan).update(vars(test_runs.run_plan(out, ["trains"])))
args = SimpleNamespace(data_n=40, data_dir=None)
with runs._recorded(out, ["main", "--steps", "3"], args, dict(
        seeds=[0], steps=3, jobs=1, threads=1, train_args=[])) as (run, _):
    {"run()" if planned else "pass"}
{code_inside}
"""
    return subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True,
                          text=True, timeout=120)


def test_a_run_stopped_by_sigterm_writes_its_record(tmp_path):
    """`_recorded` writes run.json however the run ends: a SIGTERM (a kill, a job's time
    limit) ends the process with status 143 and the record written, with the machine
    measured before the work and the models as they are."""
    done = recorded_process(tmp_path, "    import os, signal\n"
                                      "    os.kill(os.getpid(), signal.SIGTERM)\n"
                                      "    time.sleep(30)\n    print('not stopped')")
    assert done.returncode == 143 and "not stopped" not in done.stdout, done.stderr
    made = json.loads((tmp_path / "run.json").read_text())
    assert made["command"] == "python mse2c.py main --steps 3"
    assert made["speed"]["loss_and_grads_ms"] == 1.0 and made["cores"] == os.cpu_count()
    assert made["models"] == {"e2c-seed0": {"did": "trained", "machine": MODEL_MACHINE,
                                            "seconds": 60.0}}
    assert made["wall_seconds"] < 30
    done = recorded_process(tmp_path / "failed", "    raise RuntimeError('it broke')")
    assert done.returncode == 1 and "RuntimeError: it broke" in done.stderr
    assert json.loads((tmp_path / "failed" / "run.json").read_text())["models"] == made["models"]
    done = recorded_process(tmp_path / "early", "    raise RuntimeError('it broke')", False)
    assert done.returncode == 1 and not (tmp_path / "early" / "run.json").exists()  # none planned


def test_the_machines_speed_is_the_best_of_timed_loss_and_grads_calls_of_ms_e2c_5(monkeypatch):
    """speed_ms times ms-E2C(5) with the mlp decoder on 128 float32 windows: a warm-up call
    and `repeats` timed ones, of which it keeps the fastest."""
    calls, clock = [], iter([0.0, 0.030, 1.0, 1.012, 2.0, 2.050])    # 30, 12, 50 ms

    def fake(params, cfg, x, u, noise):
        calls.append((cfg.K, cfg.decoder, cfg.transition, x.shape, x.dtype, u.shape))

    monkeypatch.setattr(bench, "loss_and_grads", fake)
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(clock))
    assert bench.speed_ms(repeats=3) == pytest.approx(12.0)
    assert calls == [(5, "mlp", "locally_linear", (128, 6, 1600), np.float32, (128, 5, 2))] * 4


def test_machine_record_holds_the_cores_a_measured_speed_and_what_the_numbers_depend_on(monkeypatch):
    monkeypatch.setattr(runs, "speed_ms", lambda: 21.54)
    monkeypatch.setattr(runs, "machine", lambda: {"numpy": "1.0", "blas": {"kernel": "K"}, "cpu": "C"})
    assert runs._machine() == {"cores": os.cpu_count(),
                               "speed": {"loss_and_grads_ms": 21.5, "of": bench.SPEED_PROBE},
                               "numpy": "1.0", "blas": {"kernel": "K"}, "cpu": "C"}


def test_the_machine_is_read_as_the_process_runs_it():
    """numpy's version, the BLAS library, its kernel and its threads as threadpoolctl reads
    them in a process with one BLAS thread, the CPU's model."""
    import threadpoolctl
    code = "import json, numpy, lab.bench; print(json.dumps(lab.bench.machine()))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(runs.__file__).parent.parent,
                          env=dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
                                   MKL_NUM_THREADS="1"))
    read = json.loads(done.stdout)
    blas = bench._numpy_blas(threadpoolctl.threadpool_info())          # NumPy's, not SciPy's
    assert "numpy" in blas["filepath"] or len([i for i in threadpoolctl.threadpool_info()
                                               if i["user_api"] == "blas"]) == 1
    assert read["numpy"] == np.__version__
    assert read["blas"] == {"library": blas["internal_api"], "version": blas["version"],
                            "kernel": blas.get("architecture"), "threads": 1}
    assert isinstance(read["cpu"], str)
    assert read["simd"] == bench.numpy_simd()


def test_numpys_simd_is_the_widest_kernel_it_runs_and_narrows_as_it_is_told():
    """NPY_DISABLE_CPU_FEATURES takes AVX-512 away: numpy then runs no AVX-512 kernel."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    assert bench.numpy_simd() in list(__cpu_dispatch__) + [None]
    code = "import lab.bench; print(lab.bench.numpy_simd())"
    off = " ".join(t for t, has in __cpu_features__.items()
                   if has and t.startswith(("AVX512", "X86_V4")))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(runs.__file__).parent.parent,
                          env=dict(os.environ, NPY_DISABLE_CPU_FEATURES=off))
    narrowed = done.stdout.strip()
    assert not narrowed.startswith(("AVX512", "X86_V4")), (narrowed, done.stderr[-300:])


def test_a_command_line_names_the_kernels_that_decide_its_digits(monkeypatch):
    """OPENBLAS_CORETYPE and OPENBLAS_NUM_THREADS as this process runs them, then the command;
    NPY_DISABLE_CPU_FEATURES too, quoted, when the process was started with it."""
    monkeypatch.setattr(runs, "machine", lambda: {"blas": {"kernel": "Haswell", "threads": 1}})
    monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES", raising=False)
    argv = ["train", "--out", "a b"]
    assert runs.command_line(argv) == ("OPENBLAS_CORETYPE=Haswell OPENBLAS_NUM_THREADS=1 "
                                       "python mse2c.py train --out 'a b'")
    monkeypatch.setenv("NPY_DISABLE_CPU_FEATURES", "AVX512F AVX512_SKX")
    assert runs.command_line(argv) == (
        "OPENBLAS_CORETYPE=Haswell OPENBLAS_NUM_THREADS=1 NPY_DISABLE_CPU_FEATURES='AVX512F "
        "AVX512_SKX' python mse2c.py train --out 'a b'")


def spread_metrics(state, r2, unfolded=1.0):
    return {"state_loss": {"mean": state, "std": 1.0}, "next_state_loss": {"mean": state + 0.5},
            "unfolded": unfolded, "affine_r2": r2, "seconds": 60.0 * state, "speed_ms": 130.0}


def test_the_spread_gives_each_run_and_the_band_of_each_measure_over_seeds_and_kernels():
    """Per method: each kernel's runs seed by seed, the band of each measure over every model
    and over the right maps alone, the right maps' count and rate with Wilson's interval,
    the (kernel, seed) of each wrong map, and the training minutes."""
    records = {"E2C": {"A": [spread_metrics(11.0, 0.98), spread_metrics(12.0, 0.99)],
                       "B": [spread_metrics(13.0, 0.94), spread_metrics(10.5, 0.985, 0.9)]},
               "ms-E2C(5)": {"A": [spread_metrics(9.0, 0.99), spread_metrics(9.5, 0.97)],
                             "B": [spread_metrics(9.25, 0.991), spread_metrics(9.4, 0.96)]}}
    table = runs._spread_table(records, [3, 4])
    e2c, ms = table["E2C"], table["ms-E2C(5)"]
    assert e2c["seeds"] == [3, 4]
    assert e2c["band"] == {"state_loss": [10.5, 13.0], "next_state_loss": [11.0, 13.5],
                           "unfolded": [0.9, 1.0], "affine_r2": [0.94, 0.99]}
    assert e2c["band_right"] == {"state_loss": [11.0, 12.0], "next_state_loss": [11.5, 12.5],
                                 "unfolded": [1.0, 1.0], "affine_r2": [0.98, 0.99]}
    assert (e2c["right_maps"], e2c["of"], e2c["rate"]) == (2, 4, 0.5)   # R² 0.94, unfolded 0.9 not
    assert e2c["interval"] == runs.wilson(2, 4)
    assert e2c["wrong"] == [["B", 3], ["B", 4]]
    assert e2c["runs"]["B"][1] == {"state_loss": 10.5, "next_state_loss": 11.0, "unfolded": 0.9,
                                   "affine_r2": 0.985}
    assert (ms["right_maps"], ms["of"], ms["rate"], ms["wrong"]) == (4, 4, 1.0, [])
    assert ms["band"]["state_loss"] == ms["band_right"]["state_loss"] == [9.0, 9.5]
    lines = runs._markdown_spread(table).splitlines()
    # each model's training seconds, and in brackets at 65 ms a call: half, at 130 ms measured
    assert lines[2:6] == [
        "| E2C | 3 | 11.00 / 11.50 | 1.000 | 0.980 | 660 (330) | 13.00 / 13.50 | 1.000 | 0.940 | 780 (390) |",
        "| E2C | 4 | 12.00 / 12.50 | 1.000 | 0.990 | 720 (360) | 10.50 / 11.00 | 0.900 | 0.985 | 630 (315) |",
        "| ms-E2C(5) | 3 | 9.00 / 9.50 | 1.000 | 0.990 | 540 (270) | 9.25 / 9.75 | 1.000 | 0.991 | 555 (278) |",
        "| ms-E2C(5) | 4 | 9.50 / 10.00 | 1.000 | 0.970 | 570 (285) | 9.40 / 9.90 | 1.000 | 0.960 | 564 (282) |"]
    # Wilson's 95 % interval of 2 in 4 is 0.150 to 0.850, of 4 in 4 0.510 to 1 (test_wilson)
    assert ("| E2C | 2 of 4 | 50 % (15 to 85 %) | 10.50 to 13.00 | 11.00 to 13.50 | 0.900 to "
            "1.000 | 0.940 to 0.990 |") in lines
    assert "| ms-E2C(5) | 4 of 4 | 100 % (51 to 100 %) | 9.00 to 9.50 | 9.50 to 10.00 | 1.000 " \
           "to 1.000 | 0.960 to 0.991 |" in lines
    assert lines[-3] == ("Bands over every model; E2C's right maps alone: affine R² 0.980 to "
                         "0.990, state loss 11.00 to 12.00; ms-E2C(5)'s right maps alone: affine "
                         "R² 0.960 to 0.991, state loss 9.00 to 9.50. Wrong maps: E2C seed 3 (B); "
                         "E2C seed 4 (B) (wrong_maps.png).")
    assert e2c["minutes"] == [10.5, 13.0, 46.5]              # a model's seconds: 60 x its loss
    assert ms["minutes"] == pytest.approx([9.0, 9.5, 37.15])
    assert lines[-1] == ("Its 8 models trained for 84 min in all (E2C 10.5 to 13.0 min a model, "
                         "ms-E2C(5) 9.0 to 9.5 min a model), each beside the run's other models "
                         "(metrics.json's seconds; in brackets, scaled to a machine of 65 ms "
                         f"per {bench.SPEED_PROBE} from the speed each worker measured as it "
                         "started, one BLAS thread).")
    right = runs._markdown_spread({"ms-E2C(5)": ms}).splitlines()
    assert right[-3].endswith(" Wrong maps: none.")


def test_wilsons_interval_is_the_textbook_one():
    """Wilson's score interval, (p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n), z 1.96,
    against its values worked out from that formula apart: 0 of 10 is 0 to 0.2775, 10 of 10
    0.7225 to 1, 8 of 10 0.4902 to 0.9433, 2 of 4 0.1500 to 0.8500; of none, anything."""
    def textbook(right, n, z=1.96):
        p = right / n
        centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        return [(centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)]

    for (right, n), (low, high) in {(0, 10): (0.0, 0.2775), (10, 10): (0.7225, 1.0),
                                    (8, 10): (0.4902, 0.9433), (2, 4): (0.1500, 0.8500)}.items():
        assert runs.wilson(right, n) == pytest.approx([low, high], abs=5e-5), (right, n)
        assert runs.wilson(right, n) == pytest.approx(textbook(right, n), abs=1e-12), (right, n)
    assert runs.wilson(17, 20) == pytest.approx(textbook(17, 20), abs=1e-12)
    assert runs.wilson(0, 0) == [0.0, 1.0]


# --- the worker pool ----------------------------------------------------------------

def python(code):
    return [sys.executable, "-c", code]


PROGRESS = re.compile(r"^\[ *(\d+) s\] (.+?): (.*)$")


def test_progress_lines_show_each_running_models_last_line_of_this_run(tmp_path):
    """A model folder's log can hold an earlier run (results/main on a fresh clone): the
    progress must show this run's last line, never the old run's."""
    (tmp_path / "train.log").write_text("step 8000/8000 of an earlier run\n")
    worker = python("import time\nfor i in range(1, 4):\n"
                    "    print(f'step {i}/3 of this run', flush=True); time.sleep(0.6)")
    stream = io.StringIO()
    runs.run_parallel([("model", tmp_path, worker, {})], jobs=1, stream=stream, every=0.1)
    lines = stream.getvalue().splitlines()
    parsed = [PROGRESS.match(line) for line in lines]
    assert all(parsed), lines
    assert [m.group(2) for m in parsed] == ["model"] * len(lines)
    assert lines[-1].endswith("model: done")
    said = [m.group(3) for m in parsed[:-1]]
    assert said[0] == "starting" or said[0].endswith("of this run")
    assert {s for s in said if s != "starting"} <= {f"step {i}/3 of this run" for i in (1, 2, 3)}
    assert [s for s in said if s.startswith("step")]                     # progress was shown
    seconds = [int(m.group(1)) for m in parsed]
    assert seconds == sorted(seconds)
    log = (tmp_path / "train.log").read_text()
    assert log.startswith("step 8000/8000 of an earlier run\nstep 1/3 of this run\n")


def test_a_failed_worker_stops_the_others_and_is_named_in_one_line(tmp_path):
    pid_file = tmp_path / "slow.pid"
    slow = python(f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); "
                  "time.sleep(60)")
    bad = python("import sys, time; time.sleep(0.5); print('step 1/9', flush=True); "
                 "print('mse2c: error: it broke', flush=True); sys.exit(3)")
    with pytest.raises(RuntimeError) as error:
        runs.run_parallel([("slow one", tmp_path / "slow", slow, {}),
                            ("bad one", tmp_path / "bad", bad, {})], jobs=2, stream=io.StringIO())
    assert str(error.value) == (f"training bad one failed (exit status 3): mse2c: error: it "
                                f"broke; its log: {tmp_path / 'bad' / 'train.log'}")
    pid = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):                 # killed, and reaped
        os.kill(pid, 0)


def test_each_worker_runs_with_its_own_variables_and_the_threads_asked_for(tmp_path):
    """A run's (name, folder, command, env): env set for that worker alone (spread's
    OPENBLAS_CORETYPE), over `threads` BLAS threads for every worker."""
    show = python("import json, os; print(json.dumps({k: os.environ.get(k) for k in ("
                  "'OPENBLAS_CORETYPE', 'OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS')}))")
    runs.run_parallel([("a", tmp_path / "a", show, {"OPENBLAS_CORETYPE": "Sandybridge"}),
                       ("b", tmp_path / "b", show, {})], jobs=2, stream=io.StringIO(), threads=3)
    read = {w: json.loads((tmp_path / w / "train.log").read_text()) for w in "ab"}
    assert read["a"] == {"OPENBLAS_CORETYPE": "Sandybridge", "OPENBLAS_NUM_THREADS": "3",
                         "OMP_NUM_THREADS": "3"}
    assert read["b"] == {"OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
                         "OPENBLAS_NUM_THREADS": "3", "OMP_NUM_THREADS": "3"}


def asked_training(**options):
    """The Training a run asks for: E2C's row, seed 0, 4 steps, 40 trajectories."""
    return runs.training_of({"K": 1, "stability": "none", "seed": 0, "steps": 4, "data_n": 40,
                             **options})


def model_folder(folder, training, done=None, info=True, record=True, analysis=None,
                 machine=None, seconds=None):
    """A model folder as `train` leaves it: a checkpoint of `training` at step `done`
    (default finished; None for no checkpoint; info, a dict: more of its info) and its record (metrics.json naming the
    model and the training, and if given the machine it was made on and its training time in
    seconds; figures.json), and with `analysis` task counts analysis.json."""
    folder.mkdir(parents=True, exist_ok=True)
    state = mse2c.new_state(training.cfg, np.random.default_rng(training.seed))
    model = runs._fingerprint(state.params)
    if done is not None:
        state.step = done
        state.curves = {"total": [1.0] * done}
        state.adam["t"] = {name: done for name in state.adam["t"]}
        said = {"seed": training.seed, "data_n": training.data_n, "data_seed":
                training.data_seed, **(info if isinstance(info, dict) else {})} if info is not False else {}
        mse2c.save(folder / "checkpoint.npz", training.cfg, state, training.settings,
                   training.steps, said)
    if record:
        (folder / "metrics.json").write_text(json.dumps(
            {"state_loss": 1.0, "model": model, "training": training.record(),
             **({} if machine is None else {"machine": machine}), "seconds": seconds}))
        (folder / "figures.json").write_text(json.dumps({"model": model}))
    if analysis is not None:
        (folder / "analysis.json").write_text(json.dumps(
            {"of": runs._analysis_key(model, analysis), **{p: {} for p in runs.ANALYSIS_PARTS}}))


E2C_ROW = (runs.Row("E2C", dict(K=1, stability="none")),)


def plan(tmp_path, records_suffice=True, steps=4, options=None, rows=E2C_ROW, seeds=(0,),
         kernel=None, threads=1):
    """_plan of one E2C model in tmp_path -> (Plan, what it printed)."""
    args = SimpleNamespace(data_n=40, data_dir="cache", train_args=[], train_options=options or {})
    stream = io.StringIO()
    made = runs._plan(rows, list(seeds), steps, tmp_path, args, records_suffice=records_suffice,
                      stream=stream, kernel=kernel, threads=threads)
    assert made.said == stream.getvalue().splitlines()
    return made, stream.getvalue()


def test_plan_trains_each_model_as_a_train_process_with_the_options_passed_on(tmp_path):
    """The processes of a multi-model run: `python mse2c.py train --resume` into each
    model's folder, with the row's options and the options passed on; each asks for the
    Training that train's parser gives those words (tests/test_cli.py checks that)."""
    rows = (runs.Row("E2C", dict(K=1, stability="none")), runs.Row("ms-E2C(7)", dict(K=7)))
    args = SimpleNamespace(data_n=40, data_dir="cache", train_args=["--lr", "3e-4"],
                           train_options={"lr": 3e-4})
    made = runs._plan(rows, [0, 1], 5, tmp_path, args, tasks={"corner": 2, "anywhere": 3},
                      stream=io.StringIO())
    assert made.folders == {"E2C": [tmp_path / "e2c-seed0", tmp_path / "e2c-seed1"],
                            "ms-E2C(7)": [tmp_path / "ms-e2c-7-seed0", tmp_path / "ms-e2c-7-seed1"]}
    assert [name for name, _, _, _ in made.runs] == ["E2C, seed 0", "E2C, seed 1",
                                                     "ms-E2C(7), seed 0", "ms-E2C(7), seed 1"]
    assert made.did == dict.fromkeys([f for fs in made.folders.values() for f in fs], "trains")
    assert (made.trains, made.resumes, made.said) == (True, False, [])
    name, folder, command, env = made.runs[1]
    assert folder == tmp_path / "e2c-seed1" and env == {}          # this machine's kernel
    assert command == [sys.executable, str(Path(mse2c.__file__).resolve()), "train", "--seed", "1",
                       "--steps", "5", "--out", str(folder), "--resume", "--K", "1",
                       "--stability", "none", "--data-n", "40", "--data-dir", "cache",
                       "--lr", "3e-4", "--analysis", "--control-tasks", "2", "--anywhere-tasks", "3"]
    training = made.training[folder]
    assert (training.cfg.K, training.settings.lr, training.steps, training.seed,
            training.data_n) == (1, 3e-4, 5, 1, 40)
    assert made.training[tmp_path / "ms-e2c-7-seed0"].cfg.K == 7


def test_a_whole_record_of_the_training_asked_for_is_not_run_again(tmp_path):
    """...where records suffice (table1); the main job, which needs the checkpoints, trains
    it again and says why."""
    folder = tmp_path / "e2c-seed0"
    model_folder(folder, asked_training())
    made, said = plan(tmp_path)
    assert (made.runs, made.trains, made.did, said) == ([], False, {folder: "reused"}, "")
    made, said = plan(tmp_path, records_suffice=False)           # the main job trains again
    assert [name for name, _, _, _ in made.runs] == ["E2C, seed 0"] and made.trains
    assert made.did == {folder: "trains"} and not made.resumes
    assert said == f"{folder}: its record is whole but its checkpoint is missing: trained again\n"


@pytest.mark.parametrize("changed", [dict(steps=5), dict(options={"lr": 3e-4}),
                                     dict(options={"decoder_input": "mean"}), dict(seeds=(1,))])
def test_a_record_of_another_training_is_trained_again(tmp_path, changed):
    model_folder(tmp_path / "e2c-seed0", asked_training())
    model_folder(tmp_path / "e2c-seed1", asked_training(seed=0))    # the seed it names is 0
    made, _ = plan(tmp_path, **changed)
    assert len(made.runs) == 1 and made.trains and not made.resumes
    assert list(made.did.values()) == ["trains"]


def test_a_record_of_another_data_set_is_trained_again(tmp_path):
    other = asked_training(data_seed=1)
    model_folder(tmp_path / "e2c-seed0", other)
    assert plan(tmp_path)[0].trains
    assert runs._record(tmp_path / "e2c-seed0", None, other) is not None
    assert runs._record(tmp_path / "e2c-seed0", None, asked_training()) is None


def test_a_checkpoint_of_the_training_asked_for_goes_on_or_is_left_when_finished(tmp_path):
    folder = tmp_path / "e2c-seed0"
    model_folder(folder, asked_training(), done=2, record=False)
    made, said = plan(tmp_path)
    assert len(made.runs) == 1 and (made.trains, made.resumes, said) == (True, True, "")
    assert made.did == {folder: "resumes"}
    assert mse2c.load(folder / "checkpoint.npz").state.step == 2          # kept, to go on
    model_folder(folder, asked_training(), done=4)                        # finished, whole
    for records_suffice in (True, False):
        made, said = plan(tmp_path, records_suffice=records_suffice)
        assert (made.runs, made.trains, made.did, said) == ([], False, {folder: "reused"}, "")
    (folder / "figures.json").unlink()                                    # record not whole:
    before = (folder / "checkpoint.npz").read_bytes()                     # evaluated again,
    made, said = plan(tmp_path)                                           # nothing trained:
    assert len(made.runs) == 1 and not made.resumes and said == ""        # its worker (train
    assert "--resume" in made.runs[0][2]                                  # --resume) finds the
    assert (folder / "checkpoint.npz").read_bytes() == before             # checkpoint finished


@pytest.mark.parametrize("changed, said", [
    (dict(steps=6), "steps 4, not 6"),
    (dict(options={"lr": 3e-4}), "settings.lr 0.001, not 0.0003"),
    (dict(options={"sigma_w": 0.2}), "config.sigma_w 0.1, not 0.2")])
def test_a_checkpoint_of_another_training_is_removed_with_its_record_and_trained_again(
        tmp_path, changed, said):
    folder = tmp_path / "e2c-seed0"
    model_folder(folder, asked_training(), done=2, analysis={"corner": 1})
    (folder / "train.log").write_text("the earlier run\n")
    made, printed = plan(tmp_path, **changed)
    assert printed == (f"{folder}: its checkpoint is of another training ({said}): trained "
                       "again from the start\n")
    assert len(made.runs) == 1 and (made.trains, made.resumes) == (True, False)
    assert sorted(p.name for p in folder.iterdir()) == ["train.log"]      # the log is kept


def test_a_checkpoint_that_does_not_name_its_training_is_trained_again_and_said(tmp_path):
    folder = tmp_path / "e2c-seed0"
    model_folder(folder, asked_training(), done=4, info=False)
    made, printed = plan(tmp_path)
    assert printed == (f"{folder}: its checkpoint does not name its seed and data set: trained "
                       "again from the start\n")
    assert made.trains and not (folder / "checkpoint.npz").exists()


def blas_machine(kernel, threads):
    return {"numpy": "1.0", "blas": {"library": "openblas", "version": "0.3", "kernel": kernel,
                                     "threads": threads}, "cpu": "C"}


@pytest.mark.parametrize("machine, said", [
    (None, "its record names no machine"),
    (blas_machine("Sandybridge", 1), "its record was made under the Sandybridge kernel with 1 BLAS thread"),
    (blas_machine("Haswell", 2), "its record was made under the Haswell kernel with 2 BLAS threads")])
def test_under_a_kernel_a_record_of_another_machine_or_of_none_is_trained_again_and_said(
        tmp_path, machine, said):
    """spread's plan (a kernel given): a whole record of the training asked for, made under
    another kernel, with other threads or naming no machine, is removed and trained again
    under the kernel asked for (OPENBLAS_CORETYPE in its worker's env), and said; one made
    under that kernel with those threads is kept."""
    folder = tmp_path / "e2c-seed0"
    model_folder(folder, asked_training(), done=4, machine=machine)
    (folder / "train.log").write_text("the earlier run\n")
    made, printed = plan(tmp_path, kernel="Haswell", threads=1)
    assert printed == f"{folder}: {said}: trained again\n"
    assert made.did == {folder: "trains"} and not made.resumes
    assert [env for *_, env in made.runs] == [{"OPENBLAS_CORETYPE": "Haswell"}]
    assert sorted(p.name for p in folder.iterdir()) == ["train.log"]      # the log is kept
    model_folder(folder, asked_training(), machine=blas_machine("Haswell", 1))
    made, printed = plan(tmp_path, kernel="Haswell", threads=1)
    assert (made.runs, made.did, printed) == ([], {folder: "reused"}, "")
    made, printed = plan(tmp_path)                     # no kernel asked for: any machine's
    assert (made.runs, printed) == ([], "")


def test_under_a_kernel_a_checkpoint_trained_under_another_is_trained_again_and_said(tmp_path):
    """A checkpoint to go on from, of the training asked for, goes on only under the kernel
    and threads it was trained under; a checkpoint naming no machine goes on anywhere."""
    folder = tmp_path / "e2c-seed0"
    for machine, did in ((blas_machine("Haswell", 1), "resumes"), (None, "resumes"),
                         (blas_machine("Sandybridge", 1), "trains")):
        model_folder(folder, asked_training(), done=2, record=False,
                     info={} if machine is None else {"machine": machine})
        made, printed = plan(tmp_path, kernel="Haswell", threads=1)
        assert made.did == {folder: did}
    assert printed == (f"{folder}: its checkpoint was trained under the Sandybridge kernel with "
                       "1 BLAS thread: trained again from the start\n")
    assert not (folder / "checkpoint.npz").exists()


def test_a_run_trains_the_largest_horizon_first_and_refuses_a_worker_that_left_no_record(
        tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(runs, "run_parallel",
                        lambda todo, jobs, stream, threads: seen.extend(todo))
    rows = (runs.Row("E2C", dict(K=1, stability="none")), runs.Row("ms-E2C(7)", dict(K=7)))
    args = SimpleNamespace(data_n=40, data_dir="cache", train_args=[], train_options={})
    with pytest.raises(RuntimeError, match="incomplete after its training: .*seed0"):
        runs._run(rows, [0], 5, tmp_path, args, 2, stream=io.StringIO())
    assert [name for name, *_ in seen] == ["ms-E2C(7), seed 0", "E2C, seed 0"]


def test_a_folder_is_held_by_one_run_at_a_time(tmp_path):
    with runs.locked(tmp_path / "out"):
        with pytest.raises(RuntimeError) as error:
            with runs.locked(tmp_path / "out"):
                pass
        assert str(error.value) == (f"{tmp_path / 'out'} is in use by another run (it holds "
                                    f"{tmp_path / 'out' / '.lock'}); wait for that run to end, "
                                    "or give this one another folder")
        with runs.locked(tmp_path / "other"):               # another folder is free
            pass
    with runs.locked(tmp_path / "out"):                     # free again once the run ends
        pass


def test_json_files_are_written_whole_by_writers_at_once(tmp_path):
    """Two threads writing one file, each through a temporary file of its own: every
    write lands, none fails, and the file always reads whole."""
    import threading
    failures, path = [], tmp_path / "shared.json"

    def writer(who):
        for i in range(150):
            try:
                runs._write_json(path, {"who": who, "i": i, "pad": "x" * 2000})
                json.loads(path.read_text())
            except Exception as error:                      # noqa: BLE001 (counted)
                failures.append(repr(error))

    threads = [threading.Thread(target=writer, args=(w,)) for w in "ab"]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []
    assert json.loads(path.read_text())["i"] == 149
    assert [p.name for p in tmp_path.iterdir()] == ["shared.json"]     # no temporary left


def test_every_record_is_written_through_the_one_atomic_writer(tmp_path, monkeypatch):
    """_write_json writes through planar.write_atomically, the project's one file writer:
    indented JSON and a newline, or compact (figures.json)."""
    seen = []
    real = planar.write_atomically
    monkeypatch.setattr(planar, "write_atomically", lambda path, write, mode="wb": (
        seen.append((Path(path).name, mode)), real(path, write, mode)))
    runs._write_json(tmp_path / "a.json", {"x": [1, 2]})
    runs._write_json(tmp_path / "b.json", {"x": [1, 2]}, compact=True)
    assert seen == [("a.json", "w"), ("b.json", "w")]
    assert (tmp_path / "a.json").read_text() == '{\n "x": [\n  1,\n  2\n ]\n}\n'
    assert (tmp_path / "b.json").read_text() == '{"x":[1,2]}\n'


def test_slugs_are_folder_names():
    assert [runs._slug(row.name) for row in runs.table1_rows(tuple(runs.TABLE1_PARTS))] == [
        "non-linear-e2c", "global-e2c", "e2c", "ms-e2c-3", "ms-e2c-5", "ms-e2c-7",
        "ms-e2c-7-gershgorin", "ms-e2c-7-none", "e2c-mean", "ms-e2c-3-mean", "ms-e2c-5-mean",
        "ms-e2c-7-mean", "ms-e2c-3-mean-consistency-40", "ms-e2c-7-mean-consistency-40",
        "e2c-deconv", "ms-e2c-5-deconv", "e2c-long", "ms-e2c-5-long", "ms-e2c-7-long",
        "e2c-mean-long", "ms-e2c-5-mean-long", "ms-e2c-7-mean-long", "e2c-public-recipe-long",
        "ms-e2c-5-public-recipe-long", "ms-e2c-7-public-recipe-long", "e2c-public-recipe",
        "ms-e2c-5-public-recipe", "ms-e2c-7-public-recipe", "ms-e2c-3-marginal",
        "ms-e2c-5-marginal", "ms-e2c-7-marginal"]
    assert runs.table1_rows() == runs.table1_rows(runs.DEFAULT_PARTS)
    assert runs.table1_rows(["table1"]) == runs.TABLE1
    assert runs.table1_rows(["mean", "table1"]) == runs.TABLE1 + runs.TABLE1_PARTS["mean"]


def test_the_parts_rows_change_one_thing_each_against_their_method():
    """Each row of a part is its method's row of Table 1 with the part's change alone, at
    the part's seeds and length: deconv, recipe and marginal one seed; the length part five
    times the steps, its rows with the means decoded every seed, the others one."""
    parts = runs.TABLE1_PARTS
    base = {row.name: row.options for row in runs.TABLE1}
    assert [row.name for row in runs.TABLE1] == list(runs.PAPER_TABLE1)
    for row in parts["ablation"]:
        assert row.options == dict(base["ms-E2C(7)"], stability=row.name.split(", ")[1])
    for row in parts["mean"]:
        assert row.options == dict(base[row.name.split(",")[0]], decoder_input="mean")
    for row in parts["consistency"]:
        K = row.options["K"]
        assert row.options == dict(base[f"ms-E2C({K})"], decoder_input="mean",
                                   lambda_consistency=40.0 / K)
        assert mse2c.Config(**row.options).lambda_consistency * K == pytest.approx(40.0)
    for row in parts["deconv"]:
        assert row.options == dict(base[row.name.split(",")[0]], decoder="deconv")
    for row in parts["recipe"]:                                # the public code's whole
        options = dict(base[row.name.split(",")[0]], **PUBLIC_RECIPE)
        if options["K"] > 1:
            options.update(stability="gershgorin", gersh_eps=1e-8)
        assert row.options == options
    methods = {row.name: row.options for row in runs.TABLE1 + parts["mean"] + parts["recipe"]}
    for row in parts["length"]:                                # the same models, longer
        assert row.options == methods[row.name.rsplit(", ", 1)[0]]
    assert {row.name.split(",")[0] for row in parts["length"]} == {"E2C", "ms-E2C(5)", "ms-E2C(7)"}
    for row in parts["marginal"]:
        assert row.options == dict(base[row.name.split(",")[0]], decoder_input="marginal")
    for part, rows in parts.items():
        for row in rows:
            seeds = (3 if ", mean, long" in row.name else
                     1 if part in ("length", "deconv", "recipe", "marginal") else None)
            assert (row.seeds, row.length) == (seeds, 5 if part == "length" else 1.0), row.name
    long_mean = next(row for row in parts["length"] if row.name == "E2C, mean, long")
    assert runs._row_seeds(parts["deconv"][0], [0, 1, 2]) == [0]
    assert runs._row_seeds(parts["mean"][0], [0, 1, 2]) == [0, 1, 2]
    assert runs._row_seeds(long_mean, [0, 1, 2, 3]) == [0, 1, 2]
    assert runs._row_seeds(parts["length"][0], [0, 1, 2]) == [0]
    assert [runs._row_steps(row, 9000) for row in (runs.TABLE1[2], long_mean, parts["recipe"][0],
                                                   runs.Row("mine", {}))] == [9000, 45000, 9000, 9000]


def test_the_main_jobs_rows_are_e2c_longer_and_ms_e2c_5_with_the_boost():
    """E2C: 1.6 times the steps over windows twice as many, no stability term; ms-E2C(5):
    the boosted consistency; both from B_init 0.3."""
    e2c, ms = runs.MAIN_ROWS
    assert (e2c.name, ms.name) == ("E2C", "ms-E2C(5)")
    assert e2c.options == dict(K=1, stability="none", batch=2 * runs.MAIN_BATCH, B_init=0.3)
    assert ms.options == dict(K=5, batch=runs.MAIN_BATCH, consistency_boost=4.0, B_init=0.3)
    assert (e2c.length, ms.length, e2c.seeds, ms.seeds) == (1.6, 1.0, None, None)
    assert [runs._row_steps(row, runs.MAIN_STEPS) for row in runs.MAIN_ROWS] == [12000, 7500]
    assert list(runs.HELD_OUT_SEEDS) == list(range(100, 120))


def test_a_long_part_trains_its_rows_longer_and_draws_their_evaluations(tmp_path):
    """table1's plan gives a long part's rows their length times the steps, in the Training
    asked for and in the command; length.png draws every evaluation of their records."""
    args = SimpleNamespace(data_n=8, data_dir=str(tmp_path), train_args=[], train_options={})
    rows = (runs.Row("E2C", dict(K=1)),) + runs.TABLE1_PARTS["length"][:1]
    plan = runs._plan(rows, [0], 7, tmp_path, args, stream=io.StringIO())
    assert [t.steps for t in plan.training.values()] == [7, 35]
    assert [command[command.index("--steps") + 1] for _, _, command, _ in plan.runs] == ["7", "35"]
    evals = {"E2C, long": {"step": [1, 2], "state_loss": [3.0, 2.0], "next_state_loss": [4.0, 3.0],
                           "state_loss_public": [5.0, 4.0], "next_state_loss_public": [6.0, 5.0],
                           "affine_r2": [0.9, 0.95]}}
    fig = figures._figure_length(evals, tmp_path / "length.png")
    drawn = [list(line.get_ydata()) for ax in fig.axes for line in ax.get_lines()]
    assert drawn == [[4.0, 3.0], [3.0, 2.0], [6.0, 5.0], [5.0, 4.0], [0.9, 0.95]]
    assert (tmp_path / "length.png").stat().st_size > 0


# --- resuming, and the analysis cache ------------------------------------

def saved_model(folder, steps, done, diverged=None, metrics=True):
    cfg = small_config(dtype="float32")
    state = mse2c.new_state(cfg, np.random.default_rng(0))
    state.step, state.diverged = done, diverged
    state.adam["t"] = {name: done for name in state.adam["t"]}
    state.curves = {"total": [1.0] * done}
    mse2c.save(folder / "checkpoint.npz", cfg, state, steps=steps)
    if metrics:
        (folder / "metrics.json").write_text("{}")
    return mse2c.load(folder / "checkpoint.npz")


def test_an_analysis_is_cached_for_its_model_and_task_counts_and_made_again_otherwise(
        tmp_path, monkeypatch):
    made = []

    def fake_control(params, cfg, data, tasks):
        made.append(tasks["anywhere"])
        return {"corner": {"roadmap": {"score": 0.7}}, "anywhere": {"roadmap": {"score": 0.5}},
                "diagnosis": {"passages": {}}, "curvature": {"taylor_error": 0.1, "A_spread": 0.2}}

    monkeypatch.setattr(control, "analysis", fake_control)
    ckpt = saved_model(tmp_path, 5, 5)
    monkeypatch.setattr(runs, "control_episodes", lambda params, cfg, data, anywhere:
                        {"shown": [anywhere["roadmap"]["score"]]})
    first = runs._analysis(tmp_path, ckpt, None, {"anywhere": 3})
    assert first == {"of": runs._analysis_key(runs._fingerprint(ckpt.state.params), {"anywhere": 3}),
                     "corner": {"roadmap": {"score": 0.7}}, "anywhere": {"roadmap": {"score": 0.5}},
                     "diagnosis": {"passages": {}}, "curvature": {"taylor_error": 0.1, "A_spread": 0.2},
                     "episodes": {"shown": [0.5]}}
    assert json.loads((tmp_path / "analysis.json").read_text()) == first
    assert runs._analysis(tmp_path, ckpt, None, {"anywhere": 3}) == first and made == [3]
    runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})             # another task count
    assert made == [3, 4]
    ckpt.state.params["enc.0.W"][0, 0] += 1.0                       # another model
    assert runs._fingerprint(ckpt.state.params) != first["of"]["model"]
    runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})
    assert made == [3, 4, 4]
    older = json.loads((tmp_path / "analysis.json").read_text())
    del older["anywhere"]                                            # made before that protocol
    (tmp_path / "analysis.json").write_text(json.dumps(older))
    assert "anywhere" in runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})
    assert made == [3, 4, 4, 4]
    older = json.loads((tmp_path / "analysis.json").read_text())
    del older["episodes"]                                            # a part made alone
    (tmp_path / "analysis.json").write_text(json.dumps(older))
    assert runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})["episodes"] == {"shown": [0.5]}
    assert made == [3, 4, 4, 4]
    (tmp_path / "analysis.json").write_text("{half a fi")
    runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})
    assert made == [3, 4, 4, 4, 4]
    monkeypatch.setattr(control, "MIN_MOVES", control.MIN_MOVES + 1)   # other planners' settings
    runs._analysis(tmp_path, ckpt, None, {"anywhere": 4})
    assert made == [3, 4, 4, 4, 4, 4]


def test_each_parts_time_is_the_sum_of_its_models_training_times(three_seeds, monkeypatch):
    monkeypatch.setattr(runs, "TABLE1_PARTS", {"table1": (runs.Row("E2C", {}),),
                                               "other": (runs.Row("mine", {}),),
                                               "absent": (runs.Row("none", {}),)})
    table = runs._aggregate(*three_seeds)
    lines = runs._markdown_times(["table1", "other"], table).splitlines()
    assert lines[2:] == ["| table1 | 3 | 36 min |", "| other | 3 | 3 min |"]    # 600+720+840 s
    table["E2C"]["seeds"][1]["seconds"] = None                                  # not recorded
    lines = runs._markdown_times(["table1"], table).splitlines()
    assert lines[2:] == ["| table1 | 3 | 24 min, and 1 without a recorded time |"]


def test_each_part_is_shown_beside_the_rows_it_is_read_against(monkeypatch):
    """The mean part: each method's row then its row with the means decoded; the consistency
    part: the method, the method with the means decoded, then the part's row; the ablation
    without the paper's numbers. A row not in the table (not run) is left out."""
    monkeypatch.setattr(runs, "_markdown_table", lambda t, paper=True: f"{list(t)} {paper}")
    names = [row.name for row in runs.table1_rows()]
    table = {name: {} for name in names if name != "ms-E2C(3), mean"}
    sections = runs._part_sections(["table1", "ablation", "mean", "consistency"], table)
    tables = [s for s in sections if not s.startswith("\n## ")]
    assert tables[0] == f"{[row.name for row in runs.TABLE1]} True"
    assert tables[1] == "['ms-E2C(7)', 'ms-E2C(7), gershgorin', 'ms-E2C(7), none'] False"
    assert tables[2] == ("['E2C', 'E2C, mean', 'ms-E2C(3)', 'ms-E2C(5)', 'ms-E2C(5), mean', "
                         "'ms-E2C(7)', 'ms-E2C(7), mean'] True")
    assert tables[3] == ("['ms-E2C(3)', 'ms-E2C(3), mean, consistency 40', 'ms-E2C(7)', "
                         "'ms-E2C(7), mean', 'ms-E2C(7), mean, consistency 40'] True")
    assert len(tables) == 4 and not any("deconv" in s for s in sections)


def test_the_exact_models_analysis_is_cached_for_its_task_counts_and_training_split(
        tmp_path, monkeypatch):
    made = []
    monkeypatch.setattr(control, "analysis",
                        lambda params, cfg, data, tasks: made.append(tasks) or {"n": len(made)})

    def split(first_action):
        u = np.zeros((2, 3, 2), np.float32)
        u[0, 0, 0] = first_action
        return SimpleNamespace(train=planar.Trajectories(
            x=np.zeros((2, 4, 3), np.float32), u=u, pos=np.zeros((2, 4, 2))))

    assert runs._exact_analysis(tmp_path, split(1.0), {"anywhere": 3}) == {"n": 1}
    assert runs._exact_analysis(tmp_path, split(1.0), {"anywhere": 3}) == {"n": 1}   # cached
    assert runs._exact_analysis(tmp_path, split(1.0), {"anywhere": 4}) == {"n": 2}
    assert runs._exact_analysis(tmp_path, split(-1.0), {"anywhere": 4}) == {"n": 3}  # other data
    monkeypatch.setattr(control, "WHOLE_MOVES", control.WHOLE_MOVES + 1)           # other planners
    assert runs._exact_analysis(tmp_path, split(-1.0), {"anywhere": 4}) == {"n": 4}
    assert len(made) == 4


def test_a_record_is_whole_only_with_every_part_of_one_model_and_training(tmp_path):
    """`_record`: metrics (naming the model and its training), figures and (with tasks) an
    analysis of those task counts and planners' settings, with every part, all of the
    model metrics.json names; given a Training, of that training; otherwise None."""
    tasks = {"corner": 2, "anywhere": 3}
    training = asked_training()
    model_folder(tmp_path, training, analysis=tasks)
    whole = runs._record(tmp_path, tasks, training)
    assert whole["metrics"]["training"] == training.record() and whole["figures"]["model"] == \
        whole["metrics"]["model"] == whole["analysis"]["of"]["model"]
    assert runs._record(tmp_path, None)["analysis"] is None
    assert runs._record(tmp_path, {"corner": 2, "anywhere": 4}, training) is None   # other tasks
    assert runs._record(tmp_path, tasks, asked_training(steps=5)) is None          # other training
    figures = json.loads((tmp_path / "figures.json").read_text())
    (tmp_path / "figures.json").write_text(json.dumps({"model": "def"}))            # another model
    assert runs._record(tmp_path, tasks) is None
    (tmp_path / "figures.json").write_text(json.dumps(figures))
    analysis = json.loads((tmp_path / "analysis.json").read_text())
    analysis["of"]["planners"]["min_moves"] += 1                                    # other planners
    (tmp_path / "analysis.json").write_text(json.dumps(analysis))
    assert runs._record(tmp_path, tasks) is None
    analysis["of"]["planners"]["min_moves"] -= 1
    del analysis["episodes"]                                                        # a part missing
    (tmp_path / "analysis.json").write_text(json.dumps(analysis))
    assert runs._record(tmp_path, tasks) is None
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    del metrics["model"]                                                            # an older form
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert runs._record(tmp_path, None) is None
    (tmp_path / "metrics.json").unlink()
    assert runs._record(tmp_path, None) is None


def test_the_planners_settings_key_every_analysis(monkeypatch):
    key = runs._analysis_key("abc", {"anywhere": 3})
    assert key["tasks"] == {"corner": control.TASKS["corner"], "anywhere": 3}
    assert key["planners"]["planners"]["roadmap"] == dataclasses.asdict(control.ROADMAP_SETTINGS)
    for name, value in (("MIN_MOVES", 9), ("WHOLE_MOVES", 3), ("LINE_SEARCH", (1.0, 0.5)),
                        ("ROADMAP_SETTINGS", control.ControlSettings(R=0.1, whole_moves=True))):
        with monkeypatch.context() as patch:
            patch.setattr(control, name, value)
            assert runs._analysis_key("abc", {"anywhere": 3}) != key, name
    assert runs._analysis_key("abc", {"anywhere": 3}) == key


def test_differences_names_each_field_that_differs():
    held, asked = asked_training().record(), asked_training(steps=6, lr=3e-4, data_seed=2).record()
    assert runs.differences(held, asked) == "settings.lr 0.001, not 0.0003; steps 4, not 6; data.seed 0, not 2"
    assert runs.differences(held, held) == ""
