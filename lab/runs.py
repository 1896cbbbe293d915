"""lab.runs: the multi-model runs, the main job and Table 1, and their reports.

A command that trains several models runs each as a process of `python mse2c.py train`,
`jobs` at a time with the cores' BLAS threads shared out between them, each in a folder of
its own with its log, its command and its record. A record says what it is: metrics.json
holds the model's fingerprint and the Training it stands for (Config, TrainSettings, steps,
seed, data set), and a run compares that with the Training it asks for (`_plan`). A model
whose folder holds its checkpoint of that training goes on from it, so a stopped run goes
on where it stopped; a checkpoint of another training is trained again from the start; for
Table 1 a model whose folder holds its whole record of that training is not run at all.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import mse2c
import planar
import control
from control import (TASKS, control_report, curvature, diagnosis, exact_planar_model,
                     latent_roadmap, planners)
from lab.bench import SPEED_PROBE, machine, speed_ms
from lab.figures import (_figure_control, _figure_curves, _figure_jstep, _figure_latent_maps,
                         _figure_length, _figure_predictions, control_episodes, curve_record,
                         predicted_frames)
from mse2c import (LAMBDA_CONSISTENCY_GLOBAL, LAMBDA_CONSISTENCY_K1, Config, TrainSettings,
                   evaluate, latent_map, reference_settings)

MAIN_STEPS, MAIN_BATCH = 7500, 64           # per model in the main job: both models in under
                                            # 10 minutes on 2 cores (docs/training.md)


TABLE1_ROWS = (                             # name, Config overrides; the paper's Table 1
    ("Non-linear E2C", dict(K=1, transition="nonlinear", stability="none")),
    ("Global E2C", dict(K=1, transition="global", stability="none",
                        lambda_consistency=LAMBDA_CONSISTENCY_GLOBAL)),
    ("E2C", dict(K=1, stability="none")),
    ("ms-E2C(3)", dict(K=3)),               # stability "discrete", the Config default
    ("ms-E2C(5)", dict(K=5)),
    ("ms-E2C(7)", dict(K=7)),
)


PAPER_TABLE1 = {"Non-linear E2C": ((9.2, 4.5), (11.7, 8.8)), "Global E2C": ((7.6, 5.7), (10.6, 5.2)),
                "E2C": ((7.6, 2.3), (10.1, 2.7)), "ms-E2C(3)": ((7.3, 1.7), (8.7, 1.9)),
                "ms-E2C(5)": ((7.6, 2.1), (7.5, 1.6)), "ms-E2C(7)": ((7.7, 2.0), (6.3, 0.9))}


ABLATION_ROWS = tuple((f"ms-E2C(7), {kind}", dict(K=7, stability=kind)) for kind in ("gershgorin", "none"))

# Why Table 1 looks as it does (docs/results.md): the decoder sees the rollout's means, as in
# the public code; the consistency weight's total held at E2C's 40 (lambda_1 = 40 / K; at
# K = 5 that is the default 8, so ms-E2C(5) needs no row of its own); the paper's decoder.
MEAN_ROWS = tuple((f"{name}, mean", dict(overrides, decoder_input="mean"))
                  for name, overrides in TABLE1_ROWS if name in ("E2C", "ms-E2C(3)", "ms-E2C(5)",
                                                                  "ms-E2C(7)"))
CONSISTENCY_INPUT = "mean"                  # the decoder input that does better in MEAN_ROWS
CONSISTENCY_ROWS = tuple((f"ms-E2C({K}), {CONSISTENCY_INPUT}, consistency 40",
                          dict(K=K, decoder_input=CONSISTENCY_INPUT,
                               lambda_consistency=LAMBDA_CONSISTENCY_K1 / K)) for K in (3, 7))
DECONV_ROWS = (("E2C, deconv", dict(K=1, stability="none", decoder="deconv")),
               ("ms-E2C(5), deconv", dict(K=5, decoder="deconv")))

# Table 1's untested causes (docs/results.md, "Table 1's untested causes"), one part each:
# the public code's recipe whole (docs/reference.md), at Table 1's length: its networks
# (BatchNorm, orthogonal weights, A = I + v r^T from no identity start), float64, its
# optimiser (`--reference`), lambda_1 = 0.25 on the summed terms, the means decoded,
# Gershgorin at eps 1e-8 for K > 1;
PUBLIC_RECIPE = dict(norm="batch", weight_init="orthogonal", A_form="rank1",
                     transition_init="small", dtype="float64", reference=True,
                     lambda_consistency=0.25, decoder_input="mean")
RECIPE_ROWS = tuple((f"{name}, public recipe", {**overrides, **PUBLIC_RECIPE, **(
    {} if overrides["K"] == 1 else dict(stability="gershgorin", gersh_eps=1e-8))})
    for name, overrides in TABLE1_ROWS if name in ("E2C", "ms-E2C(5)", "ms-E2C(7)"))
# the author's length, five times Table 1's (the public code trains about 78 times as long),
# with the samples decoded, the means decoded and the recipe whole;
LENGTH_ROWS = tuple((f"{name}, long", overrides) for name, overrides in TABLE1_ROWS + MEAN_ROWS
                    + RECIPE_ROWS if name.split(", ")[0] in ("E2C", "ms-E2C(5)", "ms-E2C(7)"))
# and the other reading of (4): the K predictions drawn from Q^j itself.
MARGINAL_ROWS = tuple((f"ms-E2C({K}), marginal", dict(K=K, decoder_input="marginal")) for K in (3, 5, 7))

TABLE1_PARTS = {"table1": TABLE1_ROWS, "ablation": ABLATION_ROWS, "mean": MEAN_ROWS,
                "consistency": CONSISTENCY_ROWS, "deconv": DECONV_ROWS, "length": LENGTH_ROWS,
                "recipe": RECIPE_ROWS, "marginal": MARGINAL_ROWS}
DEFAULT_PARTS = ("table1", "ablation", "mean", "consistency", "deconv")  # the long ones by name
PART_SEEDS = {"deconv": 1, "length": 1, "recipe": 1, "marginal": 1}   # at most this many seeds
PART_LENGTH = {"length": 5}    # a part's steps, in table1's --steps


def table1_rows(parts=DEFAULT_PARTS):
    """The rows `table1` trains, part by part (TABLE1_PARTS' order): -> ((name, overrides),)."""
    return tuple(row for part in TABLE1_PARTS if part in parts for row in TABLE1_PARTS[part])


def _part_of(name):
    """The part of Table 1 (TABLE1_PARTS) a row belongs to; None for another row."""
    return next((p for p, rows in TABLE1_PARTS.items() if name in dict(rows)), None)


def _row_seeds(name, seeds):
    """The seeds of a row: all of `seeds`, or the first PART_SEEDS[part] of them."""
    return seeds[:PART_SEEDS.get(_part_of(name), len(seeds))]


def _row_steps(name, steps, lengths=None):
    """The steps of a row: `steps`, times PART_LENGTH[part] in a long part, or times
    lengths[name] when the run gives its rows lengths of their own (MAIN_LENGTHS)."""
    if lengths is not None:
        return round(steps * lengths.get(name, 1))
    return steps * PART_LENGTH.get(_part_of(name), 1)


def load_planar(n=planar.DATA_N, seed=planar.DATA_SEED, cache_dir="data"):
    """The Planar data set every command uses: n trajectories of planar.DATA_T steps, 75 % train."""
    return planar.load_dataset(n, planar.DATA_T, seed, cache_dir=cache_dir)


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
    """JSON with a trailing newline, written atomically through a temporary file of its
    own (two writers of one file never share one); compact: on one line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(value, separators=(",", ":")) if compact else json.dumps(value, indent=1)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


try:
    import fcntl
except ImportError:                         # Windows
    fcntl = None
    import msvcrt


@contextlib.contextmanager
def locked(folder):
    """Hold `folder` for one run: a second run on the same folder (its models, its
    tables) is refused at once with a RuntimeError of one line, and the hold ends with
    the run, however it ends (the operating system drops it with the process)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a+") as f:
        try:
            if fcntl is not None:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            else:
                msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)
        except OSError:
            raise RuntimeError(f"{folder} is in use by another run (it holds {folder / '.lock'}); "
                               "wait for that run to end, or give this one another folder") from None
        yield


# --- what a model is trained as ------------------------------------------------

@dataclass(frozen=True)
class Training:
    """Everything that decides a trained model: its Config, its TrainSettings, its steps,
    its seed and its data set (n trajectories of planar.DATA_T steps from data_seed).
    Where it is trained, its data's cache and its analysis do not count."""

    cfg: Config
    settings: TrainSettings
    steps: int
    seed: int
    data_n: int = planar.DATA_N
    data_seed: int = planar.DATA_SEED

    def record(self):
        """As data, the form a model's metrics.json keeps it in (lists, not tuples)."""
        return json.loads(json.dumps({
            "config": dataclasses.asdict(self.cfg), "settings": dataclasses.asdict(self.settings),
            "steps": self.steps, "seed": self.seed,
            "data": {"n": self.data_n, "T": planar.DATA_T, "seed": self.data_seed}}))

    @staticmethod
    def of_record(stored):
        """The Training a metrics.json's "training" names, read through today's Config and
        TrainSettings (a field added since takes its default); None if it names none."""
        try:
            if stored["data"]["T"] != planar.DATA_T:
                return None
            return Training(Config(**stored["config"]), TrainSettings(**stored["settings"]),
                            stored["steps"], stored["seed"], stored["data"]["n"],
                            stored["data"]["seed"])
        except (KeyError, TypeError, ValueError):
            return None


def training_of(options):
    """The Training of `python mse2c.py train` with these options: a dict of its argparse
    names (`vars` of its parsed arguments, or just those given; `K`, `lr`, `data_n`, ...).
    What is not given takes the defaults of Config and TrainSettings, which are train's."""
    def given(cls):
        return {f.name: options[f.name] for f in dataclasses.fields(cls) if f.name in options}

    settings = reference_settings() if options.get("reference") else TrainSettings(**given(TrainSettings))
    return Training(Config(**given(Config)), settings, options.get("steps", 20000),
                    options.get("seed", 0), options.get("data_n", planar.DATA_N),
                    options.get("data_seed", planar.DATA_SEED))


def checkpoint_training(ckpt):
    """The Training a checkpoint of `train` holds, or None if it does not say (a checkpoint
    written by mse2c.save without train's info: its seed and data set are unknown)."""
    info = ckpt.info
    if not {"seed", "data_n", "data_seed"} <= set(info):
        return None
    return Training(ckpt.cfg, ckpt.settings, ckpt.steps, info["seed"], info["data_n"],
                    info["data_seed"])


def differences(held, asked):
    """Where two Training records differ, in one line: "steps 3, not 6; settings.lr 0.001,
    not 0.0003"; "" if they do not."""
    def leaves(value, prefix=""):
        if isinstance(value, dict):
            return {k: v for key, item in value.items() for k, v in leaves(item, f"{prefix}{key}.").items()}
        return {prefix[:-1]: value}

    held, asked = leaves(held), leaves(asked)
    return "; ".join(f"{key} {held.get(key)}, not {asked.get(key)}"
                     for key in dict.fromkeys(list(held) + list(asked)) if held.get(key) != asked.get(key))


def _option_words(options):
    """train's options of a dict of their argparse names: {"K": 1} -> ["--K", "1"]; a flag
    {"reference": True} -> ["--reference"]."""
    return [word for key, value in options.items()
            for word in ("--" + key.replace("_", "-"),) + (() if value is True else (str(value),))]


def _train_argv(overrides, seed, steps, out, settings_args=()):
    """The `python mse2c.py train` arguments of one model."""
    return (["train", "--seed", str(seed), "--steps", str(steps), "--out", str(out), "--resume"]
            + _option_words(overrides) + list(settings_args))


def _train_command(argv):
    """The process that runs `python mse2c.py` with argv: this Python, this mse2c."""
    return [sys.executable, str(Path(mse2c.__file__).resolve())] + list(argv)


def _lines_since(path, start):
    """The lines of the file at path from byte `start` on (this run's part of its log)."""
    with open(path, "rb") as f:
        f.seek(start)
        return f.read().decode(errors="replace").splitlines()


def run_parallel(runs, jobs, stream=None, every=30.0, threads=None):
    """Run the process `command` for each (name, folder, command) in runs, or (name,
    folder, command, env) with variables to set for it (OPENBLAS_CORETYPE, say), `jobs` at
    a time, sharing the cores' BLAS threads, each writing to <folder>/train.log (appended
    to: the log may hold earlier runs). Every `every` seconds, a line per running model:
    "[<seconds> s] <name>: <its last line of this run>", the first at the start. A run that
    fails stops them all: the others are killed, and a RuntimeError of one line names it,
    its last line and its log. stream: where the lines go (default sys.stdout); threads:
    BLAS threads a run (default: the cores shared out between the jobs)."""
    stream = sys.stdout if stream is None else stream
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
                running[process] = (name, folder, log, log.tell())   # where this run's log starts
            for process in [p for p in running if p.poll() is not None]:
                name, folder, log, start = running.pop(process)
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
                for name, _, log, start in running.values():
                    lines = _lines_since(log.name, start)
                    print(f"[{now - started:6.0f} s] {name}: {lines[-1] if lines else 'starting'}",
                          file=stream, flush=True)
            time.sleep(min(0.2, every))
    finally:
        for process, (_, _, log, _) in running.items():
            process.kill()
            process.wait()
            log.close()


METRIC_KEYS = ("state_loss", "next_state_loss", "state_loss_public", "next_state_loss_public")


def _aggregate(rows, folders):
    """Per method: the metrics of its seeds pooled. Mean over seeds of each model's mean;
    "std" the test-sample spread (root mean square of the models' stds); "seed_std" the
    spread of the models' means across seeds. -> name -> dict."""
    table = {}
    for name, _ in rows:
        runs = [json.loads((f / "metrics.json").read_text()) for f in folders[name]]
        entry = {"runs": len(runs), "diverged": sum(bool(r["diverged"]) for r in runs)}
        for key in METRIC_KEYS:
            means = [r[key]["mean"] for r in runs]
            entry[key] = {"mean": float(np.mean(means)), "seed_std": float(np.std(means)),
                          "std": float(np.sqrt(np.mean([r[key]["std"] ** 2 for r in runs])))}
        for key in ("jstep_held", "jstep_reevaluated"):
            entry[key] = np.mean([r[key]["mean"] for r in runs], axis=0).tolist()
        for key in ("unfolded", "affine_r2"):
            values = [r[key] for r in runs]
            entry[key] = {"mean": float(np.mean(values)), "seed_std": float(np.std(values))}
        entry["right_maps"] = sum(r["unfolded"] > 0.95 and r["affine_r2"] > 0.95 for r in runs)
        entry["seeds"] = [{key: r.get(key) for key in METRIC_KEYS + ("unfolded", "affine_r2",
                                                                    "diverged", "seconds")}
                          for r in runs]
        table[name] = entry
    return table


def _markdown_table(table, paper=True):
    """The table of `_aggregate` as Markdown, beside the paper's numbers."""
    head = ("| method | state loss | next state loss | public code's protocol: state loss | "
            "next state loss | map unfolded | map affine R² | right maps |")
    rule = "|---|---|---|---|---|---|---|---|"
    if paper:
        head += " paper: state loss | paper: next state loss |"
        rule += "---|---|"
    lines = [head, rule]
    for name, e in table.items():
        cells = [name + (f" ({e['diverged']} of {e['runs']} diverged)" if e["diverged"] else "")]
        for key in METRIC_KEYS:
            cells.append(f"{e[key]['mean']:.2f} ± {e[key]['std']:.2f} (± {e[key]['seed_std']:.2f})")
        for key in ("unfolded", "affine_r2"):
            cells.append(f"{e[key]['mean']:.3f} (± {e[key]['seed_std']:.3f})")
        cells.append(f"{e['right_maps']} of {e['runs']}")
        if paper:
            theirs = PAPER_TABLE1.get(name.split(",")[0])
            cells += [f"{m} ± {sd}" for m, sd in theirs] if theirs else ["-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _markdown_runs(table):
    """Every model of `_aggregate`, one row each."""
    lines = ["| method | seed | state loss | next state loss | public: state loss | "
             "next state loss | unfolded | affine R² | diverged | training, min |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, e in table.items():
        for seed, r in enumerate(e["seeds"]):
            losses = " | ".join(f"{r[key]['mean']:.2f}" for key in METRIC_KEYS)
            minutes = "-" if r["seconds"] is None else f"{r['seconds'] / 60:.1f}"
            lines.append(f"| {name} | {seed} | {losses} | {r['unfolded']:.3f} | "
                         f"{r['affine_r2']:.3f} | {r['diverged'] or '-'} | {minutes} |")
    return "\n".join(lines) + "\n"


def _folders(rows, seeds, out):
    """Where each model of a multi-model run lives: out/<method>-seed<s>. -> name -> [folder
    of each seed]."""
    return {name: [Path(out) / f"{_slug(name)}-seed{s}" for s in _row_seeds(name, seeds)]
            for name, _ in rows}


@dataclass
class Plan:
    """What a multi-model run does (`_plan`): runs, the (name, folder, command) of each
    worker; training, each model folder's Training; folders, name -> [folder of each seed];
    trains: whether a model trains at all; resumes: whether one goes on from a checkpoint."""

    runs: list
    training: dict
    folders: dict
    trains: bool
    resumes: bool


RECORD_FILES = ("metrics.json", "figures.json")
OWN_FILES = RECORD_FILES + ("analysis.json", "command.txt", "checkpoint.npz")   # not train.log


def _remove_record(folder):
    """Remove a model folder's checkpoint and record (its log stays: it is appended to)."""
    for name in OWN_FILES:
        (Path(folder) / name).unlink(missing_ok=True)


def _plan(rows, seeds, steps, out, args, tasks=None, records_suffice=True, stream=None,
          lengths=None):
    """Decide, for every (row, seed) in its folder of `_folders`, what the run does, from
    what the folder holds against the Training asked for (`training_of` the row, the seed,
    the steps and args.train_options, the options passed on):
    - its checkpoint, of that training: go on from it (`train --resume`); a finished one
      with its whole record (`_record`) is left as it is;
    - a checkpoint of another training, or of one it does not name: removed with the
      record, a line says so, and the model is trained from the start;
    - no checkpoint, but the whole record of that training: left as it is when
      records_suffice (table1: the tables and figures need the records alone), trained
      again otherwise (the main job trains on a fresh clone);
    - nothing of that training: trained.
    args: data_n, data_dir, train_args and train_options (passed on to every `train`);
    tasks: the control tasks of each model's analysis (protocol -> count), None for none;
    lengths: name -> a row's steps in `steps` (`_row_steps`), None for Table 1's.
    -> Plan."""
    stream = sys.stdout if stream is None else stream
    folders = _folders(rows, seeds, out)
    passed_on = ["--data-n", str(args.data_n), "--data-dir", args.data_dir] + list(args.train_args)
    if tasks is not None:
        passed_on += ["--analysis", "--control-tasks", str(tasks["corner"]),
                      "--anywhere-tasks", str(tasks["anywhere"])]
    runs, training, trains, resumes = [], {}, False, False
    for name, overrides in rows:
        row_steps = _row_steps(name, steps, lengths)
        for s, folder in zip(_row_seeds(name, seeds), folders[name]):
            asked = training[folder] = training_of(
                {**args.train_options, **overrides, "seed": s, "steps": row_steps, "data_n": args.data_n})
            path = folder / "checkpoint.npz"
            if path.exists():
                ckpt = mse2c.load(path)
                held = checkpoint_training(ckpt)
                if held == asked:
                    if ckpt.state.step < ckpt.steps and ckpt.state.diverged is None:
                        trains = resumes = True
                    elif _record(folder, tasks, asked) is not None:
                        continue                        # finished, and its record whole
                else:
                    why = ("does not name its seed and data set" if held is None else
                           f"is of another training ({differences(held.record(), asked.record())})")
                    print(f"{folder}: its checkpoint {why}: trained again from the start",
                          file=stream, flush=True)
                    _remove_record(folder)
                    trains = True
            elif records_suffice and _record(folder, tasks, asked) is not None:
                continue
            else:
                trains = True
            runs.append((f"{name}, seed {s}", folder,
                         _train_command(_train_argv(overrides, s, row_steps, folder, passed_on))))
    return Plan(runs, training, folders, trains, resumes)


def _compare(rows, plan, jobs, tasks=None, stream=None, threads=None):
    """Run the workers of a Plan (`_plan`), `jobs` at a time with `threads` BLAS threads
    each (`run_parallel`), the largest K first for the load balance, and read every model's
    record, which must now be whole and of the training asked for. -> (table of
    `_aggregate`, name -> [the record of each seed])."""
    runs = list(plan.runs)
    if jobs > 1:
        horizon = {folder: overrides.get("K", Config.K)
                   for name, overrides in rows for folder in plan.folders[name]}
        runs.sort(key=lambda run: -horizon[run[1]])
    run_parallel(runs, jobs, stream, threads=threads)   # runs may carry an env (command_spread)
    records = {name: [_record(f, tasks, plan.training[f]) for f in plan.folders[name]]
               for name, _ in rows}
    incomplete = [str(f) for name, _ in rows for f, r in zip(plan.folders[name], records[name])
                  if r is None]
    if incomplete:
        raise RuntimeError(f"a model's record is incomplete after its training: {incomplete[0]}")
    return _aggregate(rows, plan.folders), records


def _record(folder, tasks=None, training=None):
    """A trained model's record in its folder, everything the tables and figures need:
    metrics.json (`_model_metrics`, with the model's fingerprint and its Training),
    figures.json (`_figures_record`) and, with tasks, analysis.json (`_analysis`) of those
    task counts and the planners' settings, with every part; all of one model and, given
    a Training, of that training. -> {"metrics", "figures", "analysis" (or None)}, or None
    if a part is missing or of another model or training."""
    try:
        record = {name.split(".")[0]: json.loads((Path(folder) / name).read_text())
                  for name in RECORD_FILES + (("analysis.json",) if tasks is not None else ())}
    except (OSError, ValueError):
        return None
    model = record["metrics"].get("model")
    if model is None or record["figures"].get("model") != model:
        return None
    if training is not None and Training.of_record(record["metrics"].get("training")) != training:
        return None
    if tasks is None:
        return {**record, "analysis": None}
    if (record["analysis"].get("of") != _analysis_key(model, tasks)
            or not ANALYSIS_PARTS <= set(record["analysis"])):
        return None
    return record


def _figures_record(ckpt, data, latent=None):
    """What the figures draw of a trained model, written to its folder's figures.json:
    its fingerprint, its latent map (`latent_map`; its quality is in metrics.json), its
    curves (`lab.figures.curve_record`) and test evaluations, and its predicted frames of
    the first test trajectory (`lab.figures.predicted_frames`). latent: the map, if made."""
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


PLANNER_NAMES = {"ilqr": "iLQR", "roadmap": "roadmap + iLQR",
                 "roadmap_plain": "roadmap + iLQR, plain"}
ANALYSIS_PARTS = {"corner", "anywhere", "diagnosis", "curvature", "episodes"}


def _planner_settings():
    """What decides a model's control results besides the model, its data and the task
    counts: each planner's ControlSettings (`control.planners`) and control's constants.
    Part of the key of every analysis cache, so that a change to any of them makes the
    analyses again."""
    return json.loads(json.dumps({
        "planners": {name: dataclasses.asdict(settings)
                     for name, (settings, _) in planners(None).items()},
        "line_search": control.LINE_SEARCH, "whole_moves": control.WHOLE_MOVES,
        "min_moves": control.MIN_MOVES, "task_seed": 0}))


def _analysis_key(model, tasks):
    """The key of a model's analysis.json: its fingerprint, the task counts (protocol ->
    count, over control.TASKS) and the planners' settings (`_planner_settings`)."""
    return {"model": model, "tasks": dict(TASKS, **(tasks or {})), "planners": _planner_settings()}


def _analysis(folder, ckpt, data, tasks=None):
    """Control on both protocols with every planner, the diagnosis (`_control_analysis`),
    the curvature and the control figure's episodes (`lab.figures.control_episodes`) of a
    trained model, cached in folder/analysis.json with `_analysis_key` (the model, the
    task counts, the planners' settings): made again when it differs, and a missing part
    made alone. tasks: protocol -> count (default control.TASKS)."""
    params, cfg = ckpt.state.params, ckpt.cfg
    tasks = dict(TASKS, **(tasks or {}))
    path, key = Path(folder) / "analysis.json", _analysis_key(_fingerprint(params), tasks)
    result = _cached_json(path, "of", key) or {"of": key}
    if ANALYSIS_PARTS <= set(result):
        return result
    if not {"corner", "anywhere", "diagnosis"} <= set(result):
        result.update(_control_analysis(params, cfg, data, tasks))
    if "curvature" not in result:
        result["curvature"] = curvature(params, cfg, np.random.default_rng(0))
    if "episodes" not in result:
        result["episodes"] = control_episodes(params, cfg, data, result["anywhere"])
    _write_json(path, result)
    return result


def _cached_json(path, field, key):
    """The JSON object at path if its `field` is key (what it was made of), else None."""
    try:
        cached = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return cached if isinstance(cached, dict) and cached.get(field) == key else None


def _control_analysis(params, cfg, data, tasks=None, seed=0):
    """Every planner of `control.planners` on each protocol's tasks drawn from `seed` (the
    same for every model), and the diagnosis. tasks: protocol -> count (default
    control.TASKS). -> {protocol: {"tasks", "oracle", and a planner -> its numbers},
    "diagnosis": control.diagnosis with data's coverage}."""
    tasks = dict(TASKS, **(tasks or {}))
    roadmap = latent_roadmap(params, cfg, data.train.x)
    result = {}
    for protocol, n in tasks.items():
        entry = {}
        for name, (settings, planner_roadmap) in planners(roadmap).items():
            report = control_report(params, cfg, n, seed, settings, roadmap=planner_roadmap,
                                    protocol=protocol)
            entry[name] = report["model"]
        result[protocol] = {"tasks": report["tasks"], "oracle": report["oracle"], **entry}
    result["diagnosis"] = diagnosis(params, cfg, data)
    return result


def _markdown_control(rows, analyses, exact, protocol):
    """Control on one protocol, every planner, mean ± std across each method's models, then
    the exact model (`exact`: the `_control_analysis` of `exact_planar_model`), the oracle
    and, on the corner protocol, the papers."""
    lines = ["| method | iLQR: score | ends in goal | roadmap + iLQR: score | of the oracle | "
             "final distance | ends in goal | blocked moves | repeated | plain roadmap: score "
             "| ends in goal |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    oracle = exact[protocol]["oracle"]["score"]
    def stat(values, digits=3):
        return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"

    def cells(entries):
        get = lambda planner, key: [e[protocol][planner][key] for e in entries]
        return [stat(get("ilqr", "score")), stat(get("ilqr", "ends_in_goal"), 2),
                stat(get("roadmap", "score")),
                f"{100 * np.mean(get('roadmap', 'score')) / oracle:.0f} %" if oracle else "-",
                stat(get("roadmap", "final_distance"), 2), stat(get("roadmap", "ends_in_goal"), 2),
                stat(get("roadmap", "blocked"), 2), stat(get("roadmap", "repeated"), 2),
                stat(get("roadmap_plain", "score")), stat(get("roadmap_plain", "ends_in_goal"), 2)]

    for name, _ in rows:
        lines.append(f"| {name} | " + " | ".join(cells(analyses[name])) + " |")
    lines.append("| exact model (`exact_planar_model`) | " + " | ".join(
        c.split(" ±")[0] for c in cells([exact])) + " |")
    o = exact[protocol]["oracle"]
    lines.append(f"| oracle (shortest path on the true grid) | - | - | {o['score']:.3f} | 100 % | "
                 f"{o['final_distance']:.2f} | {o['ends_in_goal']:.2f} | 0 | 0 | - | - |")
    if protocol == "corner":
        lines += ["| PCC, as PC3 reports it | 0.566 ± 0.032 | - | - | - | - | - | - | - | - | - |",
                  "| PC3, as it reports itself | 0.744 ± 0.008 | - | - | - | - | - | - | - | - | - |"]
    return "\n".join(lines) + "\n"


def _markdown_diagnosis(rows, analyses, exact):
    """The diagnosis (`control.diagnosis`) and curvature per method, mean across its models."""
    lines = ["| method | passages: one-step error | wrong move | blocked choice | grid step | "
             "rooms: one-step error | wrong move | blocked choice | grid step | "
             "coverage, passages / rooms | Taylor error | A_t spread |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    def row(name, entries):
        cells = []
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
        return f"| {name} | " + " | ".join(cells) + " |"

    lines += [row(name, analyses[name]) for name, _ in rows]
    lines.append(row("exact model (`exact_planar_model`)", [exact]))
    return "\n".join(lines) + "\n"


def _control_sections(rows, analyses, exact, tasks):
    """The Markdown of control: a table per protocol, then the diagnosis, with their notes."""
    return [
        "\n## Control in the latent space\n",
        f"\nThe corner protocol: {tasks['corner']} tasks per model, start in [3, 7]^2, goal "
        "(37, 37), (37, 3) or (3, 37).\n\n", _markdown_control(rows, analyses, exact, "corner"),
        f"\nTasks anywhere: {tasks['anywhere']} tasks per model, start and goal anywhere in the "
        "world, at least 8 of the oracle's moves apart.\n\n",
        _markdown_control(rows, analyses, exact, "anywhere"),
        "\nBoth: 40 steps; score = the share of steps within 2 pixels of the goal; the tasks "
        "are drawn from seed 0, the same for every model. iLQR: the cost pulls towards the "
        "encoded goal (Q = 10, R = 1); roadmap + iLQR: towards the next nodes of the shortest "
        "route through the training data's moves, then the goal (R = 0.01), executing the "
        "whole move the model rates best and never a move it has seen blocked from that "
        "image; plain roadmap: the same without those two; blocked moves, repeated: per task, "
        "the roadmap planner's moves the world blocked, and those that repeated a move already "
        "blocked from that image (docs/control.md).\n",
        "\n## Why a model fails a controller, and curvature\n\n",
        _markdown_diagnosis(rows, analyses, exact),
        "\nFor every valid position and every move from it: one-step error = the distance "
        "from the transition's prediction to the encoded landing, in grid steps there; wrong "
        "move = the share for which the move predicted to land nearest is another; blocked "
        "choice = the share for which that move is blocked; grid step = the median latent "
        "distance between grid neighbours, relative to the whole map's; coverage = training "
        "transitions per position, relative to the mean. Passages: within 5 pixels of the "
        "lines through the obstacles (planar.in_passage). Taylor error: the one-step mean "
        "map's relative second-order error; A_t spread: A_t's relative spread over the valid "
        "states (docs/control.md).\n"]


def _write_figures(out, table, records, data):
    """latent_maps.png (seed 0 of each method), curves.png, jstep.png, predictions.png,
    with the records' analyses control.png, and with the long parts' models (PART_LENGTH)
    length.png, their evaluations along the way: from the models' records alone."""
    firsts = {name: rs[0]["figures"] for name, rs in records.items()}
    maps = {name: (np.asarray(firsts[name]["map"]["pos"]), np.asarray(firsts[name]["map"]["mu"]),
                   {key: rs[0]["metrics"][key] for key in ("unfolded", "affine_r2")})
            for name, rs in records.items()}
    _figure_latent_maps(maps, out / "latent_maps.png")
    long = {name for name in firsts if _part_of(name) in PART_LENGTH}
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


def _machine():
    """The machine a run is made on, measured before it trains: its cores, its speed
    (`lab.bench.speed_ms`, SPEED_PROBE), numpy, the BLAS library, its kernel and threads,
    and the CPU (`lab.bench.machine`; each model's metrics.json names its own)."""
    return {"cores": os.cpu_count(),
            "speed": {"loss_and_grads_ms": round(speed_ms(), 1), "of": SPEED_PROBE}, **machine()}


def _run_record(out, argv, started, plan, machine, **settings):
    """Write out/run.json, what it takes to make the result again: the command, its
    settings (seeds, steps, jobs, train_args; data_n, with the data set's T and seed), the
    machine (`_machine`) and the wall time since `started` (a time.perf_counter()). The
    record is of the run that made the models: a run of the same command that trains
    nothing (`plan.trains`) leaves the earlier record as it is, and one that goes on from
    an earlier one's checkpoints (`plan.resumes`) adds its time to it. -> the record."""
    path, command = out / "run.json", shlex.join(["python", "mse2c.py"] + list(argv))
    data_n = settings.pop("data_n")
    try:
        previous = json.loads(path.read_text())
    except (OSError, ValueError):
        previous = {}
    same = isinstance(previous, dict) and previous.get("command") == command \
        and "wall_seconds" in previous
    if same and not plan.trains:
        return previous
    earlier = previous["wall_seconds"] if same and plan.resumes else 0.0
    record = {"command": command, **settings,
              "data": {"n": data_n, "T": planar.DATA_T, "seed": planar.DATA_SEED},
              **machine, "wall_seconds": round(earlier + time.perf_counter() - started, 1)}
    _write_json(path, record)
    return record


def _protocol_note(record):
    """The paragraph under a run's tables: how to read them, and how they were made."""
    n = record.get("threads", 1)
    threads = "one BLAS thread" if n == 1 else f"{n} BLAS threads"
    how = (f"Each model's mean over the test samples, under each OpenBLAS kernel of "
           f"{record['kernels']} with {threads} a model" if "kernels" in record else
           "Mean ± std over test samples (± std across seeds, in brackets)")
    longer = "".join(f", the {part} part's {factor} times as many" for part, factor in
                     PART_LENGTH.items() if part in record.get("parts", ()))
    longer += "".join(f", {name} {factor} times as many" for name, factor in
                      record.get("lengths", {}).items())
    return (f"\n{how}; seeds "
            f"{record['seeds']}, {record['steps']} steps each{longer}. Map columns: see "
            f"docs/evaluation.md, \"How the maps are judged\"; a map is right when both are "
            f"above 0.95. Made by `{record['command']}` in {record['wall_seconds'] / 60:.1f} "
            f"min on {record['cores']} cores" + ("" if record["speed"] is None else
            f", at {record['speed']['loss_and_grads_ms']:.1f} ms per {record['speed']['of']}")
            + ("" if "blas" not in record else f"; numpy {record['numpy']}, "
               f"{record['blas']['library']} {record['blas']['version']}, {record['cpu']}")
            + ".\n")


def _report(out, name, title, sections, table, record, figures=True):
    """Write out/<name>.md and .json, and print the tables."""
    text = [f"# {title}\n"] + sections + [_protocol_note(record)]
    (out / f"{name}.md").write_text("\n".join(text))
    _write_json(out / f"{name}.json", table)
    print("\n".join(text))
    print(f"wrote {out}/{name}.md, {name}.json, " + ("the figures and " if figures else "") + "run.json")


PART_TITLES = {
    "ablation": "Stability ablation at K = 7 (ms-E2C(7) is the discrete criterion)",
    "mean": "The decoder sees the rollout's means (`--decoder-input mean`, the public code's)",
    "consistency": "The consistency weight's total held at E2C's 40 (lambda_1 = 40 / K), the means decoded",
    "deconv": "The paper's decoder for Planar (`--decoder deconv`)",
    "length": ("Five times table1's --steps (45000 steps of 128 by default): the samples "
               "decoded, the means decoded, the public code's recipe whole"),
    "recipe": "The public code's recipe whole, at table1's --steps (`PUBLIC_RECIPE`)",
    "marginal": "The other reading of (4): the predictions drawn from Q^j (`--decoder-input marginal`)",
}


def _part_sections(parts, table):
    """The Markdown tables of the parts of Table 1 that were run (TABLE1_PARTS), each row
    after the rows it is read against, those its name extends ("ms-E2C(3), mean" before
    "ms-E2C(3), mean, consistency 40"), the paper's numbers beside all but the ablation."""
    sections = []
    for part in (p for p in TABLE1_PARTS if p in parts):
        names = [", ".join(row.split(", ")[:i + 1])
                 for row, _ in TABLE1_PARTS[part] for i in range(row.count(", ") + 1)]
        shown = {n: table[n] for n in dict.fromkeys(names) if n in table}
        if part != "table1":
            sections.append(f"\n## {PART_TITLES[part]}\n")
        sections.append(_markdown_table(shown, paper=part != "ablation"))
    return sections


def _markdown_times(parts, table):
    """Per part of Table 1 that was run: its models and the sum of their training times
    (each model's `seconds`: its wall time, on the cores it shared with the others); the
    models whose record holds no time are counted, not taken as zero."""
    lines = ["| part | models | training time, summed over its models |", "|---|---|---|"]
    for part in TABLE1_PARTS:
        if part in parts:
            seconds = [r["seconds"] for name, _ in TABLE1_PARTS[part] for r in table[name]["seeds"]]
            known = [t for t in seconds if t is not None]
            unknown = len(seconds) - len(known)
            lines.append(f"| {part} | {len(seconds)} | {sum(known) / 60:.0f} min"
                         + (f", and {unknown} without a recorded time" if unknown else "") + " |")
    return "\n".join(lines) + "\n"


def _exact_analysis(out, data, tasks):
    """`_control_analysis` and the curvature of `exact_planar_model` on the tasks, cached
    in out/exact-model.json for those task counts, that training split (the roadmap's) and
    the planners' settings (`_planner_settings`)."""
    path = Path(out) / "exact-model.json"
    key = {"tasks": dict(TASKS, **tasks), "data": _fingerprint(vars(data.train)),
           "planners": _planner_settings()}
    cached = _cached_json(path, "of", key)
    if cached:
        return cached["analysis"]
    params, cfg = exact_planar_model()
    analysis = {**_control_analysis(params, cfg, data, tasks),
                "curvature": curvature(params, cfg, np.random.default_rng(0))}
    _write_json(path, {"of": key, "analysis": analysis})
    return analysis


def command_table1(args, argv):
    """The parts of Table 1 (TABLE1_PARTS) in args.parts, `args.seeds` seeds each: the
    models in args.models (default args.out), the tables and figures in args.out, made
    from the models' records. Both folders are held (`locked`) while it runs."""
    started, out = time.perf_counter(), Path(args.out)
    models = Path(args.models or args.out)
    with contextlib.ExitStack() as hold:
        for folder in dict.fromkeys([out, models]):
            hold.enter_context(locked(folder))
        machine = _machine()                     # before any worker runs
        data = load_planar(args.data_n, cache_dir=args.data_dir)  # made once, before the workers
        rows = table1_rows(args.parts)
        seeds = list(range(args.seeds))
        tasks = {"corner": args.control_tasks, "anywhere": args.anywhere_tasks}
        plan = _plan(rows, seeds, args.steps, models, args, tasks)
        try:
            table, records = _compare(rows, plan, args.jobs, tasks)
            sections = _part_sections(args.parts, table)
            analyses = {name: [r["analysis"] for r in records[name]] for name, _ in rows}
            sections += _control_sections(rows, analyses, _exact_analysis(out, data, tasks), tasks)
            sections += ["\n## How long each part took\n", _markdown_times(args.parts, table),
                         "\n## Every model\n", _markdown_runs(table)]
            _write_figures(out, table, records, data)
        finally:                                 # a stopped run too: its resumption adds to it
            record = _run_record(out, argv, started, plan, machine, seeds=seeds,
                                 steps=args.steps, jobs=args.jobs, train_args=args.train_args,
                                 parts=list(args.parts), data_n=args.data_n)
        _report(out, "table1", "Table 1, reproduced", sections, table, record)


# The main job's rows. Both start their transition at z' = z + MAIN_B_INIT a, a move twice
# Config.B_init's: with the default E2C folds or bends its map on some seeds and kernels
# (docs/training.md). E2C's step sees no more images than ms-E2C(5)'s (128 windows of 2
# frames against 64 of 6), and E2C, the cheaper step, trains MAIN_LENGTHS["E2C"] times
# the steps: 3.07 million images against ms-E2C(5)'s 2.88, in about ms-E2C(5)'s time.
# ms-E2C(5) weighs its consistency MAIN_BOOST times through the freeze, back to lambda_1
# 500 steps later: without it two seeds of ten fold their maps (docs/training.md).
MAIN_B_INIT, MAIN_BOOST = 0.3, 4.0
MAIN_LENGTHS = {"E2C": 1.6}
MAIN_ROWS = (("E2C", dict(K=1, stability="none", batch=2 * MAIN_BATCH, B_init=MAIN_B_INIT)),
             ("ms-E2C(5)", dict(K=5, batch=MAIN_BATCH, consistency_boost=MAIN_BOOST,
                                B_init=MAIN_B_INIT)))


def command_main(args, argv):
    """The main job: E2C and ms-E2C(5) on Planar; metrics and figures in args.out, which
    is held (`locked`) while it runs."""
    started, out = time.perf_counter(), Path(args.out)
    with locked(out):
        machine = _machine()                     # before any worker runs
        data = load_planar(args.data_n, cache_dir=args.data_dir)
        jobs = min(2, os.cpu_count() or 1)
        print(f"Training E2C and ms-E2C(5) on Planar, {jobs} at a time, for "
              f"{_row_steps('E2C', args.steps, MAIN_LENGTHS)} and {args.steps} steps (of "
              f"{2 * MAIN_BATCH} and {MAIN_BATCH} windows); progress every 30 s, output in "
              f"{out}/", flush=True)
        args.train_args, args.train_options = [], {}
        plan = _plan(MAIN_ROWS, [args.seed], args.steps, out, args, records_suffice=False,
                     lengths=MAIN_LENGTHS)
        try:
            table, records = _compare(MAIN_ROWS, plan, jobs)
            _write_figures(out, table, records, data)
        finally:                                 # a stopped run too: its resumption adds to it
            record = _run_record(out, argv, started, plan, machine, seeds=[args.seed],
                                 steps=args.steps, lengths=MAIN_LENGTHS, jobs=jobs,
                                 train_args=args.train_args, data_n=args.data_n)
        _report(out, "metrics", "The main job: E2C and ms-E2C(5) on Planar",
                [_markdown_table(table)], table, record)


# --- the main job's spread over seeds and BLAS kernels -------------------------------

SPREAD_KERNELS = ("Haswell", "Sandybridge")   # OpenBLAS's AVX2 and AVX kernels
SPREAD_KEYS = ("state_loss", "next_state_loss", "unfolded", "affine_r2")


def _kernel_run(kernel):
    """The BLAS kernel a process runs when asked for `kernel` (OPENBLAS_CORETYPE), as
    `lab.bench.machine` reads it, or None if it fails (a kernel the CPU cannot run stops
    it with an illegal instruction). OpenBLAS takes a name it does not know, or one of a
    family, for another: "Zen" runs "Haswell"."""
    probe = [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); import numpy as "
             "np; np.ones((64, 64), np.float32) @ np.ones((64, 64), np.float32); from lab.bench "
             "import machine; print(machine()['blas']['kernel'])", str(Path(__file__).resolve().parent.parent)]
    done = subprocess.run(probe, env=dict(os.environ, OPENBLAS_CORETYPE=kernel),
                          capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else None


def _spread_table(records):
    """The spread of the main job's models: records, name -> kernel -> [the metrics.json of
    each seed]. -> name -> {"runs": per kernel, per seed, the state and next state loss
    (means), the map's two measures; "band": per measure [min, max] over every kernel and
    seed; "right_maps": how many maps are right (both measures above 0.95); "of": how many
    models; "minutes": [min, max, sum] of the models' training times (metrics.json's
    seconds)}."""
    def value(metrics, key):
        return metrics[key]["mean"] if isinstance(metrics[key], dict) else metrics[key]

    table = {}
    for name, kernels in records.items():
        every = [m for ms in kernels.values() for m in ms]
        table[name] = {
            "runs": {kernel: [{key: value(m, key) for key in SPREAD_KEYS} for m in ms]
                     for kernel, ms in kernels.items()},
            "band": {key: [min(value(m, key) for m in every), max(value(m, key) for m in every)]
                     for key in SPREAD_KEYS},
            "right_maps": sum(m["unfolded"] > 0.95 and m["affine_r2"] > 0.95 for m in every),
            "of": len(every),
            "minutes": [f(m["seconds"] for m in every) / 60 for f in (min, max, sum)]}
    return table


def _markdown_spread(table):
    """The spread table: a row per model and seed, each kernel's numbers side by side,
    then each model's band."""
    kernels = list(next(iter(table.values()))["runs"])
    head = "| method | seed | " + " | ".join(f"{k}: state / next state loss | unfolded | affine R²"
                                            for k in kernels) + " |"
    lines = [head, "|---|---|" + "---|---|---|" * len(kernels)]
    for name, entry in table.items():
        for seed in range(len(entry["runs"][kernels[0]])):
            cells = [f"{r['state_loss']:.2f} / {r['next_state_loss']:.2f} | {r['unfolded']:.3f} | "
                     f"{r['affine_r2']:.3f}" for r in (entry["runs"][k][seed] for k in kernels)]
            lines.append(f"| {name} | {seed} | " + " | ".join(cells) + " |")
    lines += ["", "| method | state loss | next state loss | map unfolded | map affine R² | right maps |",
              "|---|---|---|---|---|---|"]
    for name, entry in table.items():
        b = entry["band"]
        lines.append(f"| {name} | {b['state_loss'][0]:.2f} to {b['state_loss'][1]:.2f} | "
                     f"{b['next_state_loss'][0]:.2f} to {b['next_state_loss'][1]:.2f} | "
                     f"{b['unfolded'][0]:.3f} to {b['unfolded'][1]:.3f} | "
                     f"{b['affine_r2'][0]:.3f} to {b['affine_r2'][1]:.3f} | "
                     f"{entry['right_maps']} of {entry['of']} |")
    every = [e["minutes"] for e in table.values()]
    lines += ["", f"Its {sum(e['of'] for e in table.values())} models trained for "
              f"{sum(m[2] for m in every):.0f} min in all (" + ", ".join(
                  f"{name} {e['minutes'][0]:.1f} to {e['minutes'][1]:.1f} min a model"
                  for name, e in table.items()) + "), each beside the run's other models "
              "(metrics.json's seconds)."]
    return "\n".join(lines) + "\n"


def command_spread(args, argv):
    """The main job's two models at its settings for seeds 0 .. args.seeds - 1 under each
    OpenBLAS kernel of args.kernels (OPENBLAS_CORETYPE) with args.threads BLAS threads a
    model (1: as the main job runs them on 2 cores), each in out/<kernel>/<model>-seed<s>
    with its record; spread.md and spread.json: every model's metrics and map measures, and
    the band of each. A model whose record is whole, of its training, its kernel and its
    threads, is not trained again."""
    started, out = time.perf_counter(), Path(args.out)
    with locked(out):
        for k in args.kernels:
            ran = _kernel_run(k)
            if ran != k:
                raise RuntimeError(f"--kernels {k}: " + (
                    f"this CPU ({machine()['cpu']}) cannot run it" if ran is None else
                    f"OpenBLAS runs its {ran} kernel when asked for it") + "; give kernels it runs")
        machine_now = _machine()                 # before any worker runs
        load_planar(args.data_n, cache_dir=args.data_dir)    # made once, before the workers
        seeds = list(range(args.seeds))
        args.train_args, args.train_options = [], {}
        for k in args.kernels:                   # a record made under another kernel, or
            for folders in _folders(MAIN_ROWS, seeds, out / k).values():    # threads, goes
                for f in folders:
                    try:
                        blas = json.loads((f / "metrics.json").read_text())["machine"]["blas"]
                        made = blas["kernel"], blas.get("threads")
                    except (OSError, ValueError, KeyError, TypeError):
                        continue                 # no record: _plan trains it
                    if made != (k, args.threads):
                        print(f"{f}: its record was made under the {made[0]} kernel with "
                              f"{made[1]} BLAS thread{'' if made[1] == 1 else 's'}: trained "
                              "again", flush=True)
                        _remove_record(f)
        plans = {k: _plan(MAIN_ROWS, seeds, args.steps, out / k, args, lengths=MAIN_LENGTHS)
                 for k in args.kernels}
        merged = Plan([(f"{name} ({k})", folder, command, {"OPENBLAS_CORETYPE": k})
                       for k, plan in plans.items() for name, folder, command in plan.runs],
                      {f: t for plan in plans.values() for f, t in plan.training.items()},
                      {name: [f for plan in plans.values() for f in plan.folders[name]]
                       for name, _ in MAIN_ROWS},
                      any(p.trains for p in plans.values()), any(p.resumes for p in plans.values()))
        try:                                     # each name's records: kernel by kernel
            records = _compare(MAIN_ROWS, merged, args.jobs, threads=args.threads)[1]
            n = len(seeds)
            table = _spread_table({name: {k: [r["metrics"] for r in rs[i * n:(i + 1) * n]]
                                          for i, k in enumerate(plans)}
                                   for name, rs in records.items()})
        finally:
            record = _run_record(out, argv, started, merged, machine_now, seeds=seeds,
                                 steps=args.steps, lengths=MAIN_LENGTHS, jobs=args.jobs,
                                 train_args=[], kernels=list(args.kernels), threads=args.threads,
                                 data_n=args.data_n)
        _report(out, "spread", "The main job over seeds and BLAS kernels",
                [_markdown_spread(table)], table, record, figures=False)
