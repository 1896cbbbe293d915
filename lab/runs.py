"""lab.runs: the multi-model runs, Table 1, the main job and its spread, and their records.

A run trains each model of its rows (`Row`) as a process of `python mse2c.py train`, in a
folder of its own with its log, command and record; the record names the model, the Training
it stands for and its machine, and `_plan` holds it to the Training the run asks for. Every
run writes run.json: its command, machine and wall time, and what it did with each model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import control
import mse2c
import planar
from control import TASKS, exact_planar_model
from lab.bench import SPEED_PROBE, machine, speed_ms
from lab.figures import (_figure_control, _figure_curves, _figure_jstep, _figure_latent_maps,
                         _figure_length, _figure_predictions, control_episodes, curve_record,
                         predicted_frames)
from lab.variants import PUBLIC_RECIPE, reference_settings
from mse2c import (EVAL_NAMES, LAMBDA_CONSISTENCY_K1, Config,
                   TrainSettings, evaluate, latent_map)

class Row(NamedTuple):
    """A model of a multi-model run: its name, train's options (argparse names: Config's and
    TrainSettings' fields, "reference"), at most `seeds` of the run's seeds (None: all), and
    `length` times the run's --steps."""
    name: str
    options: dict
    seeds: int | None = None
    length: float = 1.0


# --- the rows --------------------------------------------------------------------------

# Global E2C's lambda_1: at E2C's 40 its map tears for some seeds (docs/training.md).
LAMBDA_CONSISTENCY_GLOBAL = 100.0

TABLE1 = (Row("Non-linear E2C", dict(K=1, transition="nonlinear", stability="none")),
          Row("Global E2C", dict(K=1, transition="global", stability="none",
                                 lambda_consistency=LAMBDA_CONSISTENCY_GLOBAL)),
          Row("E2C", dict(K=1, stability="none")),
          Row("ms-E2C(3)", dict(K=3)),          # stability "discrete", the Config default
          Row("ms-E2C(5)", dict(K=5)),
          Row("ms-E2C(7)", dict(K=7)))
PAPER_TABLE1 = {"Non-linear E2C": ((9.2, 4.5), (11.7, 8.8)),
                "Global E2C": ((7.6, 5.7), (10.6, 5.2)), "E2C": ((7.6, 2.3), (10.1, 2.7)),
                "ms-E2C(3)": ((7.3, 1.7), (8.7, 1.9)), "ms-E2C(5)": ((7.6, 2.1), (7.5, 1.6)),
                "ms-E2C(7)": ((7.7, 2.0), (6.3, 0.9))}
_LINEAR = tuple(r for r in TABLE1 if r.name in ("E2C", "ms-E2C(3)", "ms-E2C(5)", "ms-E2C(7)"))
_MEANS = tuple(Row(f"{r.name}, mean", dict(r.options, decoder_input="mean")) for r in _LINEAR)
_RECIPE = tuple(Row(f"{r.name}, public recipe", {**r.options, **PUBLIC_RECIPE, **(
    {} if r.options["K"] == 1 else dict(stability="gershgorin", gersh_eps=1e-8))}, seeds=1)
    for r in _LINEAR if r.name != "ms-E2C(3)")
# Why Table 1 looks as it does (docs/results.md), a part each (PART_TITLES says what each
# tries), each row changing one thing against the row its name extends.
TABLE1_PARTS = {
    "table1": TABLE1,
    "ablation": tuple(Row(f"ms-E2C(7), {kind}", dict(K=7, stability=kind))
                      for kind in ("gershgorin", "none")),
    "mean": _MEANS,
    "consistency": tuple(Row(f"ms-E2C({K}), mean, consistency 40", dict(
        K=K, decoder_input="mean", lambda_consistency=LAMBDA_CONSISTENCY_K1 / K)) for K in (3, 7)),
    "deconv": (Row("E2C, deconv", dict(K=1, stability="none", decoder="deconv"), seeds=1),
               Row("ms-E2C(5), deconv", dict(K=5, decoder="deconv"), seeds=1)),
    "length": tuple(Row(f"{r.name}, long", r.options, seeds=3 if r in _MEANS else 1,
                        length=5) for r in TABLE1 + _MEANS + _RECIPE
                    if r.name.split(", ")[0] in ("E2C", "ms-E2C(5)", "ms-E2C(7)")),
    "recipe": _RECIPE,
    "marginal": tuple(Row(f"ms-E2C({K}), marginal", dict(K=K, decoder_input="marginal"), seeds=1)
                      for K in (3, 5, 7)),
}
DEFAULT_PARTS = ("table1", "ablation", "mean", "consistency", "deconv")  # the rest by name
PART_TITLES = {
    "ablation": "Stability ablation at K = 7 (ms-E2C(7) is the discrete criterion)",
    "mean": "The decoder sees the rollout's means (`--decoder-input mean`, the public code's)",
    "consistency": ("The consistency weight's total held at E2C's 40 (lambda_1 = 40 / K), the "
                    "means decoded"),
    "deconv": "The paper's decoder for Planar (`--decoder deconv`)",
    "length": ("Five times table1's --steps (45000 steps of 128 by default): the samples "
               "decoded and the public code's recipe whole (one seed), the means decoded "
               "(three seeds)"),
    "recipe": "The public code's recipe whole, at table1's --steps (`PUBLIC_RECIPE`)",
    "marginal": ("The other reading of (4): the predictions drawn from Q^j "
                 "(`--decoder-input marginal`)"),
}

# The main job's rows, each setting's why in docs/training.md, "The main job's settings":
# both start the transition at z' = z + 0.3 a (twice Config.B_init), E2C's cheaper step sees
# as many images and trains 1.6 times the steps, ms-E2C(5) weighs its consistency 4 times
# through the freeze.
MAIN_STEPS, MAIN_BATCH = 7500, 64
MAIN_ROWS = (Row("E2C", dict(K=1, stability="none", batch=2 * MAIN_BATCH, B_init=0.3),
                 length=1.6),
             Row("ms-E2C(5)", dict(K=5, batch=MAIN_BATCH, consistency_boost=4.0, B_init=0.3)))
# The lab-sized model (docs/teaching.md, "A lab hour"): the same world at 20 x 20, narrower
# networks, a shorter freeze; E2C and ms-E2C(3) draw a right map in well under a minute.
LAB_STEPS = 4000
_LAB = dict(side=20, x_dim=400, encoder_hidden=(100, 100), decoder_hidden=(100, 100),
            transition_hidden=(50, 50), B_init=0.3, freeze_transition=1000)
LAB_ROWS = (Row("E2C", dict(K=1, stability="none", batch=128, **_LAB)),
            Row("ms-E2C(3)", dict(K=3, batch=64, **_LAB)))
SPREAD_MODELS = {"main": (MAIN_ROWS, MAIN_STEPS), "lab": (LAB_ROWS, LAB_STEPS)}  # spread's --model
SPREAD_KERNELS = ("Haswell", "Sandybridge")   # OpenBLAS's AVX2 and AVX kernels
REFERENCE_MS = 65.0   # a slow 2-core machine's ms per loss_and_grads of ms-E2C(5), N = 128
HELD_OUT_SEEDS = range(100, 120)              # no setting was or will be chosen on them

def table1_rows(parts=DEFAULT_PARTS):
    """The rows of these parts of Table 1 (TABLE1_PARTS' order) -> (Row,)."""
    return tuple(row for part in TABLE1_PARTS if part in parts for row in TABLE1_PARTS[part])

def _row_seeds(row, seeds):
    """The seeds of a row: all of `seeds`, or its first row.seeds."""
    return list(seeds)[:row.seeds or len(seeds)]

def _row_steps(row, steps):
    """The steps of a row: `steps`, times its length."""
    return round(steps * row.length)

def _lengths(rows):
    """The rows' lengths other than 1, as run.json keeps them: name -> length."""
    return {row.name: row.length for row in rows if row.length != 1}

def load_planar(n=planar.DATA_N, seed=planar.DATA_SEED, cache_dir="data",
                side=planar.IMAGE_SIZE):
    """The Planar data set every command uses: n trajectories of planar.DATA_T steps, 75 %
    train."""
    return planar.load_dataset(n, planar.DATA_T, seed, cache_dir=cache_dir, side=side)

def lab_model(K=1):
    """The lab-sized model of LAB_ROWS (E2C at K = 1, ms-E2C(K) else) -> (Config,
    TrainSettings, steps); its data: `planar.load_dataset(side=20)`."""
    row = LAB_ROWS[0 if K == 1 else 1]
    training = training_of({**row.options, "K": K, "steps": LAB_STEPS})
    return training.cfg, training.settings, training.steps

def _slug(name):
    """A folder name for a method: "ms-E2C(7), none" -> "ms-e2c-7-none"."""
    return "-".join("".join(c if c.isalnum() else " " for c in name.lower()).split())

def _model_metrics(checkpoint, data, latent=None):
    """Everything reported of a trained model: evaluate() on the test split, the latent
    map's quality, and how the run ended. latent: its `latent_map`, if already made."""
    cfg, state = checkpoint.cfg, checkpoint.state
    metrics = evaluate(state.params, cfg, data.test)
    pos, mu = latent or latent_map(state.params, cfg)
    metrics.update(planar.map_quality(pos, mu) if cfg.z_dim == 2 else {})
    metrics.update(steps=state.step, planned_steps=checkpoint.steps, diverged=state.diverged)
    return metrics

def _write_json(path, value, compact=False):
    """JSON with a trailing newline, written atomically (planar.write_atomically)."""
    text = json.dumps(value, separators=(",", ":")) if compact else json.dumps(value, indent=1)
    planar.write_atomically(path, lambda f: f.write(text + "\n"), mode="w")


try:
    import fcntl
except ImportError:                         # Windows
    fcntl = None
    import msvcrt

@contextlib.contextmanager
def locked(folder):
    """Hold `folder` for one run: a second run on the same folder is refused at once with a
    RuntimeError of one line; the hold ends with the run, however it ends."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a+") as f:
        try:
            if fcntl is not None:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            else:
                msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)
        except OSError:
            raise RuntimeError(f"{folder} is in use by another run (it holds "
                               f"{folder / '.lock'}); wait for that run to end, or give this "
                               "one another folder") from None
        yield


# --- what a model is trained as ------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Training:
    """Everything that decides a trained model: its Config, its TrainSettings, its steps,
    its seed and its data set (n trajectories of planar.DATA_T steps from data_seed)."""
    cfg: Config
    settings: TrainSettings
    steps: int
    seed: int
    data_n: int = planar.DATA_N
    data_seed: int = planar.DATA_SEED
    data_side: int = planar.IMAGE_SIZE

    def record(self):
        """As data, the form a model's metrics.json keeps it in (lists, not tuples)."""
        side = {} if self.data_side == planar.IMAGE_SIZE else {"side": self.data_side}
        return json.loads(json.dumps({
            "config": dataclasses.asdict(self.cfg), "settings": dataclasses.asdict(self.settings),
            "steps": self.steps, "seed": self.seed,
            "data": {"n": self.data_n, "T": planar.DATA_T, "seed": self.data_seed, **side}}))

    @staticmethod
    def of_record(stored):
        """The Training a metrics.json's "training" names (a field added since takes its
        default); None if it names none."""
        try:
            data = stored["data"]
            if data["T"] != planar.DATA_T:
                return None
            return Training(Config(**stored["config"]), TrainSettings(**stored["settings"]),
                            stored["steps"], stored["seed"], data["n"], data["seed"],
                            data.get("side", planar.IMAGE_SIZE))
        except (KeyError, TypeError, ValueError):
            return None

def training_of(options):
    """The Training of `python mse2c.py train` with these options (argparse names, `vars` of
    its parsed arguments or just those given); the rest take Config's and TrainSettings'
    defaults, which are train's."""
    def given(cls):
        return {f.name: options[f.name] for f in dataclasses.fields(cls) if f.name in options}

    settings = (reference_settings() if options.get("reference")
                else TrainSettings(**given(TrainSettings)))
    return Training(Config(**given(Config)), settings, options.get("steps", 20000),
                    options.get("seed", 0), options.get("data_n", planar.DATA_N),
                    options.get("data_seed", planar.DATA_SEED),
                    options.get("side", planar.IMAGE_SIZE))

def checkpoint_training(ckpt):
    """The Training a checkpoint of `train` holds, or None if it does not say (a checkpoint
    written by mse2c.save without train's info: its seed and data set are unknown)."""
    info = ckpt.info
    if not {"seed", "data_n", "data_seed"} <= set(info):
        return None
    return Training(ckpt.cfg, ckpt.settings, ckpt.steps, info["seed"], info["data_n"],
                    info["data_seed"], info.get("data_side", planar.IMAGE_SIZE))

def held_against(ckpt, asked):
    """Why a checkpoint is not of the training asked for, or None if it is."""
    held = checkpoint_training(ckpt)
    if held == asked:
        return None
    return ("does not name its seed and data set" if held is None else
            f"is of another training ({differences(held.record(), asked.record())})")

def differences(held, asked):
    """Where two Training records differ, in one line: "steps 3, not 6; settings.lr 0.001,
    not 0.0003"; "" if they do not."""
    def leaves(value, prefix=""):
        if not isinstance(value, dict):
            return {prefix[:-1]: value}
        return {k: v for key, item in value.items()
                for k, v in leaves(item, f"{prefix}{key}.").items()}

    held, asked = leaves(held), leaves(asked)
    return "; ".join(f"{key} {held.get(key)}, not {asked.get(key)}"
                     for key in {**held, **asked} if held.get(key) != asked.get(key))

def _train_argv(options, seed, steps, out, passed_on=()):
    """The `python mse2c.py train` arguments of one model; options by their argparse names,
    {"K": 1} -> --K 1, a tuple a word each, a flag {"reference": True} -> --reference."""
    argv = ["train", "--seed", str(seed), "--steps", str(steps), "--out", str(out), "--resume"]
    for key, value in options.items():
        argv.append("--" + key.replace("_", "-"))
        argv += ([] if value is True else list(map(str, value))
                 if isinstance(value, (tuple, list)) else [str(value)])
    return argv + list(passed_on)

def _train_command(argv):
    """The process that runs `python mse2c.py` with argv: this Python, this mse2c."""
    return [sys.executable, str(Path(mse2c.__file__).resolve())] + list(argv)

def command_line(argv):
    """The shell line that makes a result again: the BLAS kernel and threads this process
    runs under (and the numpy SIMD kernels it was held to, if it was), then `python mse2c.py`
    and argv."""
    blas = machine()["blas"]
    env = {"OPENBLAS_CORETYPE": blas["kernel"], "OPENBLAS_NUM_THREADS": blas["threads"]}
    if os.environ.get("NPY_DISABLE_CPU_FEATURES"):
        env["NPY_DISABLE_CPU_FEATURES"] = os.environ["NPY_DISABLE_CPU_FEATURES"]
    return " ".join(f"{k}={shlex.quote(str(v))}" for k, v in env.items()) + " " + shlex.join(
        ["python", "mse2c.py"] + list(argv))

def _lines_since(path, start):
    """The lines of the file at path from byte `start` on (this run's part of its log)."""
    with open(path, "rb") as f:
        f.seek(start)
        return f.read().decode(errors="replace").splitlines()

def run_parallel(runs, jobs, stream=None, every=30.0, threads=None):
    """Run the process `command` for each (name, folder, command, env) in runs (env: variables
    to set for it), `jobs` at a time with `threads` BLAS threads each (default the cores shared
    out), each writing to <folder>/train.log (appended to). Every `every` seconds, a line per
    running model: "[<seconds> s] <name>: <its last line of this run>". A run that fails stops
    them all: the others are killed, and a RuntimeError of one line names it and its log."""
    threads = str(threads or max(1, (os.cpu_count() or 1) // jobs))
    env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads,
               MKL_NUM_THREADS=threads)
    pending, running, started, last = list(runs), {}, time.perf_counter(), -math.inf
    try:
        while pending or running:
            while pending and len(running) < jobs:
                name, folder, command, *own = pending.pop(0)
                Path(folder).mkdir(parents=True, exist_ok=True)
                log = open(Path(folder) / "train.log", "a")
                process = subprocess.Popen(command, env=dict(env, **(own[0] if own else {})),
                                           stdout=log, stderr=subprocess.STDOUT)
                running[process] = (name, log, log.tell())     # where this run's log starts
            for process in [p for p in running if p.poll() is not None]:
                name, log, start = running.pop(process)
                log.close()
                if process.returncode != 0:
                    lines = [line for line in _lines_since(log.name, start) if line.strip()]
                    said = f": {lines[-1].strip()[:300]}" if lines else ""
                    raise RuntimeError(f"training {name} failed (exit status "
                                       f"{process.returncode}){said}; its log: {log.name}")
                print(f"[{time.perf_counter() - started:6.0f} s] {name}: done", file=stream,
                      flush=True)
            now = time.perf_counter()
            if running and now - last >= every:
                last = now
                for name, log, start in running.values():
                    lines = _lines_since(log.name, start)
                    print(f"[{now - started:6.0f} s] {name}: {lines[-1] if lines else 'starting'}",
                          file=stream, flush=True)
            time.sleep(min(0.2, every))
    finally:
        for process, (_, log, _) in running.items():
            process.kill()
            process.wait()
            log.close()


# --- planning, training and reading the models of a run ----------------------------

RECORD_FILES = ("metrics.json", "figures.json")
OWN_FILES = RECORD_FILES + ("analysis.json", "command.txt", "checkpoint.npz")   # not train.log
ANALYSIS_PARTS = {"corner", "anywhere", "diagnosis", "curvature", "episodes"}

@dataclasses.dataclass
class Plan:
    """What a multi-model run does (`_plan`): runs, the (name, folder, command, env) of each
    worker; training, each folder's Training; folders, name -> [folder of each seed]; did,
    folder -> "trains", "resumes", "re-evaluates" or "reused"; said, the lines that told why."""
    runs: list
    training: dict
    folders: dict
    did: dict
    said: list = dataclasses.field(default_factory=list)

    @property
    def trains(self):
        return any(d in ("trains", "resumes") for d in self.did.values())

    @property
    def resumes(self):
        return "resumes" in self.did.values()

def _remove_record(folder):
    """Remove a model folder's checkpoint and record (its log stays: it is appended to)."""
    for name in OWN_FILES:
        (Path(folder) / name).unlink(missing_ok=True)

def _blas(machine):
    """(kernel, threads) of the BLAS a record's or checkpoint's "machine" names, or None."""
    blas = (machine or {}).get("blas") or {}
    return (blas["kernel"], blas.get("threads")) if blas.get("kernel") else None

def _under(blas):
    """(kernel, threads) in words: "the Haswell kernel with 1 BLAS thread"."""
    return f"the {blas[0]} kernel with {blas[1]} BLAS thread{'' if blas[1] == 1 else 's'}"

def _plan(rows, seeds, steps, out, args, tasks=None, records_suffice=True, stream=None,
          kernel=None, threads=1, plan=None):
    """Decide what the run does with each (row, seed)'s folder out/<slug>-seed<s> against the
    Training asked for (the row's options, args.train_options, the seed, the row's steps,
    args.data_n), as docs/cli.md says; a record alone suffices if records_suffice. Each model
    trained again says why on `stream`. tasks: the control tasks of each model's analysis
    (protocol -> count), None for none; kernel: OPENBLAS_CORETYPE for the workers, whose
    records must name it and `threads`; plan: a Plan to add to (none: a new one)."""
    passed_on = ["--data-n", str(args.data_n), "--data-dir", args.data_dir, *args.train_args]
    if tasks is not None:
        passed_on += ["--analysis", "--control-tasks", str(tasks["corner"]),
                      "--anywhere-tasks", str(tasks["anywhere"])]
    env = {} if kernel is None else {"OPENBLAS_CORETYPE": kernel}
    plan = Plan([], {}, {}, {}) if plan is None else plan

    def say(folder, why):
        plan.said.append(f"{folder}: {why}")
        print(plan.said[-1], file=stream, flush=True)

    for row in rows:
        row_steps = _row_steps(row, steps)
        plan.folders.setdefault(row.name, [])
        for s in _row_seeds(row, seeds):
            folder = Path(out) / f"{_slug(row.name)}-seed{s}"
            plan.folders[row.name].append(folder)
            asked = plan.training[folder] = training_of({**args.train_options, **row.options,
                                                         "seed": s, "steps": row_steps,
                                                         "data_n": args.data_n})
            path, record, did = folder / "checkpoint.npz", _record(folder, tasks, asked), "trains"
            whole, made = record is not None, record and _blas(record["metrics"].get("machine"))
            if whole and kernel is not None and made != (kernel, threads):
                say(folder, ("its record names no machine" if made is None else
                             f"its record was made under {_under(made)}") + ": trained again")
                _remove_record(folder)
                whole = False
            if path.exists():
                ckpt = mse2c.load(path)
                why, ran = held_against(ckpt, asked), _blas(ckpt.info.get("machine"))
                if why is None and kernel is not None and ran not in (None, (kernel, threads)):
                    why = f"was trained under {_under(ran)}"
                if why is not None:
                    say(folder, f"its checkpoint {why}: trained again from the start")
                    _remove_record(folder)
                elif ckpt.state.step < ckpt.steps and ckpt.state.diverged is None:
                    did = "resumes"
                else:
                    did = "reused" if whole else "re-evaluates"
            elif whole and records_suffice:
                did = "reused"
            elif whole:
                say(folder, "its record is whole but its checkpoint is missing: trained again")
            plan.did[folder] = did
            if did != "reused":
                plan.runs.append((f"{row.name}, seed {s}", folder, _train_command(
                    _train_argv(row.options, s, row_steps, folder, passed_on)), env))
    return plan

def _record(folder, tasks=None, training=None):
    """A trained model's record in its folder (docs/evaluation.md): metrics.json, figures.json
    and, with tasks, analysis.json of those task counts, all of one model and, given a
    Training, of that training. -> {"metrics", "figures", "analysis" (or None)}, or None."""
    try:
        record = {name.split(".")[0]: json.loads((Path(folder) / name).read_text())
                  for name in RECORD_FILES}
    except (OSError, ValueError):
        return None
    model = record["metrics"].get("model")
    if model is None or record["figures"].get("model") != model:
        return None
    if training is not None and Training.of_record(record["metrics"].get("training")) != training:
        return None
    if tasks is None:
        return {**record, "analysis": None}
    record["analysis"] = _cached_json(Path(folder) / "analysis.json", _analysis_key(model, tasks))
    return record if record["analysis"] and ANALYSIS_PARTS <= set(record["analysis"]) else None

@contextlib.contextmanager
def _recorded(out, argv, args, settings, held=()):
    """Around a multi-model run: out and the folders `held` locked, the machine measured
    before any worker runs, the data set made once for the workers, and out/run.json
    (`_run_record`) written however the run ends, SIGTERM included, once a model is planned.
    -> yields (run, data): run(...) is `_run`(...) with the Plan run.json reads."""
    plan = Plan([], {}, {}, {})
    with contextlib.ExitStack() as hold:
        for folder in dict.fromkeys([Path(out), *map(Path, held)]):
            hold.enter_context(locked(folder))
        started, machine_now = time.perf_counter(), _machine()
        previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
        try:
            yield (lambda *given, **options: _run(*given, plan=plan, **options),
                   load_planar(args.data_n, cache_dir=args.data_dir))
        finally:
            signal.signal(signal.SIGTERM, previous)
            if plan.did:
                _run_record(out, argv, started, plan, machine_now, data_n=args.data_n,
                            **settings)

def _run(rows, seeds, steps, out, args, jobs, tasks=None, records_suffice=True,
         kernels=(None,), threads=1, stream=None, plan=None):
    """Plan the models of every row for each seed (`_plan`) under each BLAS kernel of
    `kernels` (None: this machine's, in out; a name: OPENBLAS_CORETYPE, in out/<kernel>), run
    the workers `jobs` at a time with `threads` BLAS threads each, the largest K first for the
    load balance, and read every model's record, which must now be whole and of the training
    asked for; plan: the Plan to fill (none: a new one). -> (table of `_aggregate`, name ->
    [records] kernel by kernel)."""
    plan = Plan([], {}, {}, {}) if plan is None else plan
    for k in kernels:
        _plan(rows, seeds, steps, out if k is None else Path(out) / k, args, tasks,
              records_suffice, stream, k, threads, plan)
    horizon = {folder: t.cfg.K for folder, t in plan.training.items()}
    run_parallel(sorted(plan.runs, key=lambda run: -horizon[run[1]]) if jobs > 1 else plan.runs,
                 jobs, stream, threads=threads)
    records = {row.name: [_record(f, tasks, plan.training[f]) for f in plan.folders[row.name]]
               for row in rows}
    for row in rows:
        for folder, record in zip(plan.folders[row.name], records[row.name]):
            if record is None:
                raise RuntimeError(f"a model's record is incomplete after its training: {folder}")
    return _aggregate(rows, plan.folders), records


# --- the tables --------------------------------------------------------------------

def _aggregate(rows, folders):
    """Per method: the metrics of its seeds pooled. Mean over seeds of each model's mean;
    "std" the test-sample spread (root mean square of the models' stds); "seed_std" the
    spread of the models' means across seeds. -> name -> dict."""
    table = {}
    for row in rows:
        runs = [json.loads((f / "metrics.json").read_text()) for f in folders[row.name]]
        entry = {"runs": len(runs), "diverged": sum(bool(r["diverged"]) for r in runs)}
        for key in EVAL_NAMES:
            means = [r[key]["mean"] for r in runs]
            entry[key] = {"mean": float(np.mean(means)), "seed_std": float(np.std(means)),
                          "std": float(np.sqrt(np.mean([r[key]["std"] ** 2 for r in runs])))}
        for key in ("jstep_held", "jstep_reevaluated"):
            entry[key] = np.mean([r[key]["mean"] for r in runs], axis=0).tolist()
        for key in ("unfolded", "affine_r2"):
            values = [r[key] for r in runs]
            entry[key] = {"mean": float(np.mean(values)), "seed_std": float(np.std(values))}
        entry["right_maps"] = sum(_right(r) for r in runs)
        entry["seeds"] = [{key: r.get(key) for key in EVAL_NAMES + ("unfolded", "affine_r2",
                                                                   "diverged", "seconds")}
                          for r in runs]
        table[row.name] = entry
    return table

RIGHT = 0.95       # a map is right when its unfolded share and affine R² are both above it

def _right(metrics):
    """Whether a model's map is right: unfolded and affine R² both above RIGHT."""
    return metrics["unfolded"] > RIGHT and metrics["affine_r2"] > RIGHT

def _md(head, rows):
    """A Markdown table: its header's cells, then each row's."""
    return "\n".join(["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
                     + ["| " + " | ".join(map(str, cells)) + " |" for cells in rows]) + "\n"

def _markdown_table(table, paper=True):
    """The table of `_aggregate` as Markdown, beside the paper's numbers; the spread across
    seeds, in brackets, where a method has more than one seed."""
    head = ["method", "state loss", "next state loss", "public code's protocol: state loss",
            "next state loss", "map unfolded", "map affine R²", "right maps"]
    lines = []
    for name, e in table.items():
        def seeds(key, digits):                # the spread across seeds, if there are seeds
            return f" (± {e[key]['seed_std']:.{digits}f})" if e["runs"] > 1 else ""

        cells = [name + (f" ({e['diverged']} of {e['runs']} diverged)" if e["diverged"] else "")]
        cells += [f"{e[key]['mean']:.2f} ± {e[key]['std']:.2f}{seeds(key, 2)}"
                  for key in EVAL_NAMES]
        cells += [f"{e[key]['mean']:.3f}{seeds(key, 3)}" for key in ("unfolded", "affine_r2")]
        cells.append(f"{e['right_maps']} of {e['runs']}")
        if paper:
            theirs = PAPER_TABLE1.get(name.split(",")[0])
            cells += [f"{m} ± {sd}" for m, sd in theirs] if theirs else ["-", "-"]
        lines.append(cells)
    return _md(head + ["paper: state loss", "paper: next state loss"] * paper, lines)

def _markdown_runs(table):
    """Every model of `_aggregate`, one row each."""
    return _md(["method", "seed", "state loss", "next state loss", "public: state loss",
                "next state loss", "unfolded", "affine R²", "diverged", "training, min"],
               [[name, seed, *(f"{r[key]['mean']:.2f}" for key in EVAL_NAMES),
                 f"{r['unfolded']:.3f}", f"{r['affine_r2']:.3f}", r["diverged"] or "-",
                 "-" if r["seconds"] is None else f"{r['seconds'] / 60:.1f}"]
                for name, e in table.items() for seed, r in enumerate(e["seeds"])])

def _part_sections(parts, table):
    """The Markdown tables of the parts of Table 1 that were run, each row after the rows it
    is read against, those its name extends ("ms-E2C(3), mean" before "ms-E2C(3), mean,
    consistency 40"), the paper's numbers beside all but the ablation."""
    sections = []
    for part in (p for p in TABLE1_PARTS if p in parts):
        names = [", ".join(row.name.split(", ")[:i + 1])
                 for row in TABLE1_PARTS[part] for i in range(row.name.count(", ") + 1)]
        shown = {n: table[n] for n in dict.fromkeys(names) if n in table}
        if part != "table1":
            sections.append(f"\n## {PART_TITLES[part]}\n")
        sections.append(_markdown_table(shown, paper=part != "ablation"))
    return sections

def _markdown_times(parts, table):
    """Per part of Table 1 that was run: its models and the sum of their training times
    (each model's `seconds`, on the cores it shared with the others); models whose record
    holds no time are counted, not taken as zero."""
    lines = []
    for part in (p for p in TABLE1_PARTS if p in parts):
        seconds = [r["seconds"] for row in TABLE1_PARTS[part] for r in table[row.name]["seeds"]]
        known = [t for t in seconds if t is not None]
        unknown = len(seconds) - len(known)
        lines.append([part, len(seconds), f"{sum(known) / 60:.0f} min" + (
            f", and {unknown} without a recorded time" if unknown else "")])
    return _md(["part", "models", "training time, summed over its models"], lines)


# --- a model's figures and analysis ----------------------------------------------------

def _figures_record(ckpt, data, latent=None):
    """What the figures draw of a trained model, its figures.json (docs/evaluation.md)."""
    params, cfg, state = ckpt.state.params, ckpt.cfg, ckpt.state
    pos, mu = latent or latent_map(params, cfg)
    return {"model": _fingerprint(params),
            "map": {"pos": pos.tolist(), "mu": mu.astype(np.float64).tolist()},
            "curves": curve_record(state.curves), "evals": state.evals,
            "predictions": predicted_frames(params, cfg, data.test)}

def _fingerprint(params):
    """A short hash of a model's parameters: whether a cached analysis is of this model."""
    digest = hashlib.sha256()
    for name in sorted(params):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(params[name]).tobytes())
    return digest.hexdigest()[:16]

def _analysis_key(model, tasks):
    """The key of a model's analysis.json: its fingerprint, the task counts and the
    planners' settings."""
    return {"model": model, "tasks": dict(TASKS, **(tasks or {})),
            "planners": control.settings_key()}

def _cached_json(path, key):
    """The JSON object at path if its "of" is key (what it was made of), else None."""
    try:
        cached = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return cached if isinstance(cached, dict) and cached.get("of") == key else None

def _analysis(folder, ckpt, data, tasks=None):
    """A trained model's analysis.json (docs/evaluation.md), cached under `_analysis_key`:
    made again when it differs or misses a part of `control.analysis`; missing episodes
    alone are made alone."""
    params, cfg = ckpt.state.params, ckpt.cfg
    path, key = Path(folder) / "analysis.json", _analysis_key(_fingerprint(params), tasks)
    result = _cached_json(path, key) or {"of": key}
    if ANALYSIS_PARTS <= set(result):
        return result
    if not ANALYSIS_PARTS - {"episodes"} <= set(result):
        result.update(control.analysis(params, cfg, data, tasks))
    if "episodes" not in result:
        result["episodes"] = control_episodes(params, cfg, data, result["anywhere"])
    _write_json(path, result)
    return result

def _exact_analysis(out, data, tasks):
    """`control.analysis` of `exact_planar_model` on the tasks, cached in out/exact-model.json
    for those task counts, that training split and the planners' settings."""
    path = Path(out) / "exact-model.json"
    key = {"tasks": dict(TASKS, **tasks), "data": _fingerprint(vars(data.train)),
           "planners": control.settings_key()}
    cached = _cached_json(path, key)
    if cached:
        return cached["analysis"]
    params, cfg = exact_planar_model()
    analysis = control.analysis(params, cfg, data, tasks)
    _write_json(path, {"of": key, "analysis": analysis})
    return analysis

EXACT = "exact model (`exact_planar_model`)"

def _markdown_control(analyses, protocol, exact=None):
    """Control on one protocol, every planner, mean ± std across each method's models
    (analyses: name -> [`control.analysis` of each]), then the exact model's (if given), the
    oracle's on the same tasks and, on the corner protocol, the papers'."""
    o = (exact or next(iter(analyses.values()))[0])[protocol]["oracle"]
    oracle = o["score"]

    def stat(values, digits=3):
        return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"

    def cells(entries):
        get = lambda planner, key: [e[protocol][planner][key] for e in entries]  # noqa: E731
        return [stat(get("ilqr", "score")), stat(get("ilqr", "ends_in_goal"), 2),
                stat(get("roadmap", "score")),
                f"{100 * np.mean(get('roadmap', 'score')) / oracle:.0f} %" if oracle else "-",
                stat(get("roadmap", "final_distance"), 2), stat(get("roadmap", "ends_in_goal"), 2),
                stat(get("roadmap", "blocked"), 2), stat(get("roadmap", "repeated"), 2),
                stat(get("roadmap_plain", "score")), stat(get("roadmap_plain", "ends_in_goal"), 2)]

    lines = [[name, *cells(entries)] for name, entries in analyses.items()]
    lines += [[EXACT, *(c.split(" ±")[0] for c in cells([exact]))]] if exact else []
    lines.append(["oracle (shortest path on the true grid)", "-", "-", f"{oracle:.3f}", "100 %",
                  f"{o['final_distance']:.2f}", f"{o['ends_in_goal']:.2f}", 0, 0, "-", "-"])
    if protocol == "corner":
        lines += [["PCC, as PC3 reports it", "0.566 ± 0.032"] + ["-"] * 9,
                  ["PC3, as it reports itself", "0.744 ± 0.008"] + ["-"] * 9]
    return _md(["method", "iLQR: score", "ends in goal", "roadmap + iLQR: score",
                "of the oracle", "final distance", "ends in goal", "blocked moves", "repeated",
                "plain roadmap: score", "ends in goal"], lines)

def _markdown_diagnosis(analyses, exact=None):
    """The diagnosis (`control.diagnosis`) and curvature per method, mean across its models,
    then the exact model's (if given)."""
    def row(name, entries):
        cells = [name]
        for region in ("passages", "rooms"):
            d = [e["diagnosis"][region] for e in entries]
            cells += [f"{np.mean([x['prediction_error'] for x in d]):.3f}",
                      f"{100 * np.mean([x['wrong_move'] for x in d]):.1f} %",
                      f"{100 * np.mean([x['blocked_choice'] for x in d]):.1f} %",
                      f"{np.mean([x['grid_step'] for x in d]):.2f}"]
        cells.append(" / ".join(f"{np.mean([e['diagnosis'][r]['coverage'] for e in entries]):.2f}"
                                for r in ("passages", "rooms")))
        for key in ("taylor_error", "A_spread"):
            values = [e["curvature"][key] for e in entries]
            cells.append("-" if any(v is None for v in values) else f"{np.mean(values):.4f}")
        return cells

    measures = ["wrong move", "blocked choice", "grid step"]
    return _md(["method", "passages: one-step error", *measures, "rooms: one-step error",
                *measures, "coverage, passages / rooms", "Taylor error", "A_t spread"],
               [row(name, entries) for name, entries in analyses.items()]
               + ([row(EXACT, [exact])] if exact else []))

def _control_sections(analyses, exact, tasks):
    """The Markdown of control: a table per protocol, then the diagnosis."""
    task = control.ControlSettings()
    return [
        "\n## Control in the latent space\n",
        f"\nThe corner protocol: {tasks['corner']} tasks per model, start in [3, 7]^2, goal "
        "(37, 37), (37, 3) or (3, 37).\n\n", _markdown_control(analyses, "corner", exact),
        f"\nTasks anywhere: {tasks['anywhere']} tasks per model, start and goal anywhere, at "
        f"least {control.MIN_MOVES} of the oracle's moves apart.\n\n",
        _markdown_control(analyses, "anywhere", exact),
        f"\nBoth: {task.steps} steps; score = the share of steps within {task.goal_radius:g} pixels "
        "of the goal; the same tasks (seed 0) for every model; the planners and the columns: "
        "docs/control.md.\n",
        "\n## Why a model fails a controller, and curvature\n\n",
        _markdown_diagnosis(analyses, exact),
        "\nThe measures (one-step error in grid steps, wrong move, blocked choice, grid step, "
        "coverage, Taylor error, A_t spread): docs/control.md.\n"]

def _write_figures(out, table, records, data):
    """The figures of docs/evaluation.md, from the models' records alone (seed 0's)."""
    firsts = {name: rs[0]["figures"] for name, rs in records.items()}
    maps = {name: (np.asarray(firsts[name]["map"]["pos"]), np.asarray(firsts[name]["map"]["mu"]),
                   {key: rs[0]["metrics"][key] for key in ("unfolded", "affine_r2")})
            for name, rs in records.items()}
    _figure_latent_maps(maps, out / "latent_maps.png")
    long = firsts.keys() & {row.name for row in TABLE1_PARTS["length"]}
    _figure_curves({name: (f["curves"], f["evals"]) for name, f in firsts.items()
                    if name not in long}, out / "curves.png")
    if long:
        _figure_length({name: firsts[name]["evals"] for name in sorted(long)}, out / "length.png")
    _figure_jstep(table, out / "jstep.png")
    _figure_predictions({name: f["predictions"] for name, f in firsts.items()}, data.test,
                        out / "predictions.png")
    episodes = {name: rs[0]["analysis"]["episodes"] for name, rs in records.items()
                if rs[0]["analysis"] is not None}
    if episodes:
        _figure_control(episodes, {name: maps[name][:2] for name in episodes}, out / "control.png")


# --- the run's record ----------------------------------------------------------------

def _machine():
    """The machine a run is made on, measured before it trains: its cores, its speed
    (`lab.bench.speed_ms`), numpy, the BLAS library, its kernel and threads, the CPU."""
    return {"cores": os.cpu_count(),
            "speed": {"loss_and_grads_ms": round(speed_ms(), 1), "of": SPEED_PROBE}, **machine()}

def _run_record(out, argv, started, plan, machine, data_n, **settings):
    """Write out/run.json (docs/cli.md), its wall time since `started`. -> the record."""
    models = {}
    for folder, did in plan.did.items():
        record = _record(folder, None, plan.training[folder])
        whole, metrics = record is not None, record["metrics"] if record else {}
        models[os.path.relpath(folder, out)] = {
            "did": {"trains": "trained", "resumes": "resumed", "re-evaluates": "re-evaluated"}.get(
                did, did) if whole else "unfinished",
            "machine": metrics.get("machine"), "seconds": metrics.get("seconds")}
    record = {"command": shlex.join(["python", "mse2c.py"] + list(argv)), **settings,
              "data": {"n": data_n, "T": planar.DATA_T, "seed": planar.DATA_SEED}, **machine,
              "wall_seconds": round(time.perf_counter() - started, 1), "models": models}
    _write_json(out / "run.json", record)
    return record

def _protocol_note(record):
    """The paragraph under a run's tables: how to read them, and how they were made."""
    n = record.get("threads", 1)
    threads = "one BLAS thread" if n == 1 else f"{n} BLAS threads"
    how = (f"Each model's mean over the test samples, under each OpenBLAS kernel of "
           f"{record['kernels']} with {threads} a model" if "kernels" in record else
           "Mean ± std over test samples" + (" (± std across seeds, in brackets)"
                                              if len(record["seeds"]) > 1 else ""))
    longer = (f", the length part's {TABLE1_PARTS['length'][0].length} times as many"
              if "length" in record.get("parts", ()) else "")
    longer += "".join(f", {name} {factor} times as many" for name, factor in
                      record.get("lengths", {}).items())
    models = record.get("models", {}).values()
    trained = [m for m in models if m["did"] in ("trained", "resumed")]
    reused = [m for m in models if m["did"] == "reused"]
    unknown = sum(m["machine"] is None for m in reused)
    hours = sum(m["seconds"] or 0 for m in models) / 3600
    made = (f"It trained {len(trained)} of its {len(trained) + len(reused)} models and read the "
            f"records of {len(reused)}" + (f" ({unknown} of which name no machine)" if unknown
                                           else "")
            + f"; their training times sum to {hours:.1f} h (run.json, per model)")
    simd = f" ({record['simd']})" if record.get("simd") else ""
    return (f"\n{how}; seeds {record['seeds']}, {record['steps']} steps each{longer}. Map "
            f"columns: see docs/evaluation.md, \"How the maps are judged\"; a map is right when "
            f"both are above {RIGHT}. Made by `{record['command']}` in "
            f"{record['wall_seconds'] / 60:.1f} min on {record['cores']} cores, at "
            f"{record['speed']['loss_and_grads_ms']:.1f} ms per {record['speed']['of']}; numpy "
            f"{record['numpy']}{simd}, {record['blas']['library']} {record['blas']['version']}, "
            f"{record['cpu']}. {made}.\n")

def _report(out, name, title, sections, table, figures=True):
    """Write out/<name>.md and .json, and print the tables, over the note of out/run.json."""
    record = json.loads((out / "run.json").read_text())
    text = [f"# {title}\n"] + sections + [_protocol_note(record)]
    (out / f"{name}.md").write_text("\n".join(text))
    _write_json(out / f"{name}.json", table)
    print("\n".join(text))
    print(f"wrote {out}/{name}.md, {name}.json, " + ("the figures and " if figures else "")
          + "run.json")


# --- the commands ----------------------------------------------------------------------

def command_table1(args, argv):
    """The parts of Table 1 in args.parts, `args.seeds` seeds each: the models in args.models
    (default args.out), the tables and figures in args.out, made from the models' records."""
    out, models = Path(args.out), Path(args.models or args.out)
    rows, seeds = table1_rows(args.parts), list(range(args.seeds))
    tasks = {"corner": args.control_tasks, "anywhere": args.anywhere_tasks}
    with _recorded(out, argv, args, dict(seeds=seeds, steps=args.steps, jobs=args.jobs, threads=1,
                                         train_args=args.train_args, parts=list(args.parts)),
                   held=[models]) as (run, data):
        table, records = run(rows, seeds, args.steps, models, args, args.jobs, tasks)
        sections = _part_sections(args.parts, table)
        analyses = {row.name: [r["analysis"] for r in records[row.name]] for row in rows}
        sections += _control_sections(analyses, _exact_analysis(out, data, tasks), tasks)
        sections += ["\n## How long each part took\n", _markdown_times(args.parts, table),
                     "\n## Every model\n", _markdown_runs(table)]
        _write_figures(out, table, records, data)
    _report(out, "table1", "Table 1, reproduced", sections, table)

def command_main(args, argv):
    """The main job: E2C and ms-E2C(5) on Planar; metrics and figures in args.out."""
    out, jobs = Path(args.out), min(2, os.cpu_count() or 1)
    args.train_args, args.train_options = [], {}
    with _recorded(out, argv, args, dict(seeds=[args.seed], steps=args.steps, lengths=_lengths(
            MAIN_ROWS), jobs=jobs, threads=1, train_args=[])) as (run, data):
        print(f"Training E2C and ms-E2C(5) on Planar, {jobs} at a time, for "
              f"{_row_steps(MAIN_ROWS[0], args.steps)} and {args.steps} steps (of "
              f"{MAIN_ROWS[0].options['batch']} and {MAIN_BATCH} windows); progress every 30 s, output in "
              f"{out}/", flush=True)
        table, records = run(MAIN_ROWS, [args.seed], args.steps, out, args, jobs,
                             records_suffice=False)
        _write_figures(out, table, records, data)
    wrong = [name for name, e in table.items() if e["right_maps"] < e["runs"]]
    note = [f"\n**{', '.join(wrong)}: the map is wrong** (unfolded or affine R² not above "
            f"{RIGHT}), as it is for some seeds nobody tuned on: results/heldout/spread.md gives "
            "the rate of right maps.\n"] if wrong else []
    _report(out, "metrics", "The main job: E2C and ms-E2C(5) on Planar",
            [_markdown_table(table)] + note, table)

def wilson(right, n, z=1.96):
    """Wilson's 95 % interval for a rate of `right` in n -> [low, high]."""
    if n == 0:
        return [0.0, 1.0]
    p, spread = right / n, z * math.sqrt(right * (n - right) / n + z * z / 4) / n
    centre, scale = (p + z * z / (2 * n)), 1 + z * z / n
    return [max(0.0, (centre - spread) / scale), min(1.0, (centre + spread) / scale)]

def _spread_table(records, seeds):
    """The spread of the main job's models: records, name -> kernel -> [metrics.json of each
    seed] -> name -> {"runs": per kernel, per seed, the losses and the map's measures; "band":
    per measure [min, max] over every model, and "band_right" over the right ones;
    "right_maps", "of", "rate" with its Wilson 95 % interval; "wrong": (kernel, seed) of each
    wrong map; "minutes": [min, max, sum] of the training times}."""
    keys = ("state_loss", "next_state_loss", "unfolded", "affine_r2")

    def value(metrics, key):
        return metrics[key]["mean"] if isinstance(metrics[key], dict) else metrics[key]

    table = {}
    for name, kernels in records.items():
        every = [m for ms in kernels.values() for m in ms]
        right = [m for m in every if _right(m)]
        band = lambda ms: {key: [min(value(m, key) for m in ms), max(value(m, key) for m in ms)]  # noqa: E731
                           for key in keys} if ms else None
        table[name] = {
            "runs": {kernel: [{key: value(m, key) for key in keys} for m in ms]
                     for kernel, ms in kernels.items()},
            "seeds": list(seeds), "band": band(every), "band_right": band(right),
            "right_maps": len(right), "of": len(every), "rate": len(right) / len(every),
            "interval": wilson(len(right), len(every)),
            "wrong": [[kernel, seeds[i]] for kernel, ms in kernels.items()
                      for i, m in enumerate(ms) if not _right(m)],
            "minutes": [f(m["seconds"] for m in every) / 60 for f in (min, max, sum)],
            "seconds": {kernel: [[m["seconds"], m.get("speed_ms")] for m in ms]
                        for kernel, ms in kernels.items()}}
    return table

def _markdown_spread(table):
    """Every model and seed, each kernel side by side, then each model's band and rate."""
    kernels = list(next(iter(table.values()))["runs"])
    scaled = any(speed is not None for e in table.values() for times in e["seconds"].values()
                 for _, speed in times)     # records made before `speed_ms` was kept have none
    def time(seconds, speed):
        return f"{seconds:.0f}" + ("" if speed is None else f" ({seconds * REFERENCE_MS / speed:.0f})")

    def model(entry, k, i):
        r = entry["runs"][k][i]
        return [f"{r['state_loss']:.2f} / {r['next_state_loss']:.2f}", f"{r['unfolded']:.3f}",
                f"{r['affine_r2']:.3f}", time(*entry["seconds"][k][i])]

    def band(b):
        return [f"{b[k][0]:.{d}f} to {b[k][1]:.{d}f}" for k, d in
                (("state_loss", 2), ("next_state_loss", 2), ("unfolded", 3), ("affine_r2", 3))]

    lines = [_md(["method", "seed"] + [c for k in kernels for c in (
        f"{k}: state / next state loss", "unfolded", "affine R²",
        "training s" + (f" (at {REFERENCE_MS:.0f} ms)" if scaled else ""))],
        [[name, seed] + [c for k in kernels for c in model(entry, k, i)]
         for name, entry in table.items() for i, seed in enumerate(entry["seeds"])]),
        _md(["method", "right maps", "rate, Wilson's 95 % interval", "state loss",
             "next state loss", "map unfolded", "map affine R²"],
            [[name, f"{e['right_maps']} of {e['of']}", f"{100 * e['rate']:.0f} % ("
              f"{100 * e['interval'][0]:.0f} to {100 * e['interval'][1]:.0f} %)", *band(e["band"])]
             for name, e in table.items()]).rstrip("\n")]
    lines.append("\nBands over every model; " + "; ".join(
        f"{name}'s right maps alone: affine R² {e['band_right']['affine_r2'][0]:.3f} to "
        f"{e['band_right']['affine_r2'][1]:.3f}, state loss {e['band_right']['state_loss'][0]:.2f}"
        f" to {e['band_right']['state_loss'][1]:.2f}" for name, e in table.items() if e["band_right"])
        + ". Wrong maps: " + ("; ".join(f"{name} seed {s} ({k})" for name, e in table.items()
                                       for k, s in e["wrong"]) or "none")
        + (" (wrong_maps.png)" if any(e["wrong"] for e in table.values()) else "") + ".")
    every = [e["minutes"] for e in table.values()]
    lines += ["", f"Its {sum(e['of'] for e in table.values())} models trained for "
              f"{sum(m[2] for m in every):.0f} min in all (" + ", ".join(
                  f"{name} {e['minutes'][0]:.1f} to {e['minutes'][1]:.1f} min a model"
                  for name, e in table.items()) + "), each beside the run's other models "
              "(metrics.json's seconds" + (
                  "; in brackets, scaled to a machine of "
                  f"{REFERENCE_MS:.0f} ms per {SPEED_PROBE} from the speed each worker measured as "
                  "it started, one BLAS thread)." if scaled else
                  "; these records name no machine speed, so none is scaled).")]
    return "\n".join(lines) + "\n"

def _kernel_run(kernel):
    """The BLAS kernel a process runs when asked for `kernel` (OPENBLAS_CORETYPE), or None if
    it fails (a kernel the CPU cannot run stops it with an illegal instruction); OpenBLAS
    takes a name it does not know, or one of a family, for another: "Zen" runs "Haswell"."""
    probe = [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); import numpy as "
             "np; np.ones((64, 64), np.float32) @ np.ones((64, 64), np.float32); from lab.bench "
             "import machine; print(machine()['blas']['kernel'])", str(Path(__file__).resolve().parent.parent)]
    done = subprocess.run(probe, env=dict(os.environ, OPENBLAS_CORETYPE=kernel),
                          capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else None

def command_spread(args, argv):
    """The main job's (or the lab-sized) two models for args.seeds under each OpenBLAS kernel
    of args.kernels, and spread.md, spread.json, wrong_maps.png (docs/cli.md)."""
    out = Path(args.out)
    for k in args.kernels:
        ran = _kernel_run(k)
        if ran != k:
            raise RuntimeError(f"--kernels {k}: " + (
                f"this CPU ({machine()['cpu']}) cannot run it" if ran is None else
                f"OpenBLAS runs its {ran} kernel when asked for it") + "; give kernels it runs")
    seeds, args.train_args, args.train_options = list(args.seeds), [], {}
    rows, steps = SPREAD_MODELS[args.model]
    steps = args.steps or steps
    with _recorded(out, argv, args, dict(
            seeds=seeds, steps=steps, model=args.model, lengths=_lengths(rows), jobs=args.jobs,
            threads=args.threads, train_args=[], kernels=list(args.kernels))) as (run, _):
        _, records = run(rows, seeds, steps, out, args, args.jobs, kernels=tuple(args.kernels),
                         threads=args.threads)
        n = len(seeds)
        table = _spread_table({name: {k: [r["metrics"] for r in rs[i * n:(i + 1) * n]]
                                      for i, k in enumerate(args.kernels)}
                               for name, rs in records.items()}, seeds)
        wrong = {f"{name}, seed {seeds[i % n]} ({args.kernels[i // n]})": (
            np.asarray(r["figures"]["map"]["pos"]), np.asarray(r["figures"]["map"]["mu"]),
            r["metrics"]) for name, rs in records.items() for i, r in enumerate(rs)
            if not _right(r["metrics"])}
        if wrong:
            _figure_latent_maps(wrong, out / "wrong_maps.png")
    _report(out, "spread", f"The {args.model} job's models over seeds and BLAS kernels",
            [_markdown_spread(table)], table, figures=False)
