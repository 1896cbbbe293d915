"""lab.runs: the multi-model runs, the main job and Table 1, and their reports.

A command that trains several models runs each as a process of `python mse2c.py train`,
`jobs` at a time with the cores' BLAS threads shared out between them, each in a folder of
its own with its log, its command and its record. A model whose folder holds its
checkpoint is loaded, not trained again, so a stopped run goes on where it stopped; for
Table 1 a model whose folder holds its whole record, trained as the run would train it,
is not run at all.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import mse2c
import planar
from control import (TASKS, control_report, curvature, diagnosis, exact_planar_model,
                     latent_roadmap, planners)
from lab.bench import SPEED_PROBE, speed_ms
from lab.figures import (_figure_control, _figure_curves, _figure_jstep, _figure_latent_maps,
                         _figure_predictions, control_episodes, curve_record, predicted_frames)
from mse2c import LAMBDA_CONSISTENCY_GLOBAL, LAMBDA_CONSISTENCY_K1, Config, evaluate, latent_map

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

TABLE1_PARTS = {"table1": TABLE1_ROWS, "ablation": ABLATION_ROWS, "mean": MEAN_ROWS,
                "consistency": CONSISTENCY_ROWS, "deconv": DECONV_ROWS}
PART_SEEDS = {"deconv": 1}                  # at most this many seeds: a deconv model takes hours


def table1_rows(parts=tuple(TABLE1_PARTS)):
    """The rows `table1` trains, part by part (TABLE1_PARTS' order): -> ((name, overrides),)."""
    return tuple(row for part in TABLE1_PARTS if part in parts for row in TABLE1_PARTS[part])


def _row_seeds(name, seeds):
    """The seeds of a row: all of `seeds`, or the first PART_SEEDS[part] of them."""
    part = next((p for p, rows in TABLE1_PARTS.items() if name in dict(rows)), None)
    return seeds[:PART_SEEDS.get(part, len(seeds))]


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
    """JSON with a trailing newline, written atomically; compact: on one line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    text = json.dumps(value, separators=(",", ":")) if compact else json.dumps(value, indent=1)
    tmp.write_text(text + "\n")
    os.replace(tmp, path)


def _train_argv(overrides, seed, steps, out, settings_args=()):
    """The `python mse2c.py train` arguments of one model."""
    argv = ["train", "--seed", str(seed), "--steps", str(steps), "--out", str(out), "--resume"]
    for key, value in overrides.items():
        argv += ["--" + key.replace("_", "-"), str(value)]
    return argv + list(settings_args)


def _train_command(argv):
    """The process that runs `python mse2c.py` with argv: this Python, this mse2c."""
    return [sys.executable, str(Path(mse2c.__file__).resolve())] + list(argv)


def _lines_since(path, start):
    """The lines of the file at path from byte `start` on (this run's part of its log)."""
    with open(path, "rb") as f:
        f.seek(start)
        return f.read().decode(errors="replace").splitlines()


def _run_parallel(runs, jobs, stream=None, every=30.0):
    """Run the process `command` for each (name, folder, command) in runs, `jobs` at a
    time, sharing the cores' BLAS threads, each writing to <folder>/train.log (appended
    to: the log may hold earlier runs). Every `every` seconds, a line per running model:
    "[<seconds> s] <name>: <its last line of this run>", the first at the start. A run that
    fails stops them all: the others are killed, and a RuntimeError of one line names it,
    its last line and its log. stream: where the lines go (default sys.stdout)."""
    stream = sys.stdout if stream is None else stream
    threads = str(max(1, (os.cpu_count() or 1) // jobs))     # the cores, shared out
    env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads,
               MKL_NUM_THREADS=threads)
    pending, running, started, last = list(runs), {}, time.perf_counter(), -math.inf
    try:
        while pending or running:
            while pending and len(running) < jobs:
                name, folder, command = pending.pop(0)
                Path(folder).mkdir(parents=True, exist_ok=True)
                log = open(Path(folder) / "train.log", "a")
                process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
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


def _resuming(folders):
    """Whether a run goes on from an earlier one: some of its folders (of `_folders`) hold
    a checkpoint already."""
    return any((f / "checkpoint.npz").exists() for fs in folders.values() for f in fs)


def _compare(rows, seeds, steps, out, jobs, args, tasks=None, stream=None, records_suffice=True):
    """Train every (row, seed) in its folder of `_folders`, `jobs` at a time, and read
    the records each writes (`_record`). A folder holding a checkpoint goes on from it
    (a finished model is only evaluated again); one without a checkpoint but with its
    whole record, trained as this run would train it (`_trained_as`), is not run at all
    when records_suffice (table1: the tables and figures need the records alone), and
    trained again otherwise (the main job trains).
    args: data_n, data_dir, train_args (passed on to every `train`); tasks: the control
    tasks of each model's analysis (protocol -> count), None for none.
    -> (table of `_aggregate`, name -> [the record of each seed])."""
    folders = _folders(rows, seeds, out)
    passed_on = ["--data-n", str(args.data_n), "--data-dir", args.data_dir] + list(args.train_args)
    if tasks is not None:
        passed_on += ["--analysis", "--control-tasks", str(tasks["corner"]),
                      "--anywhere-tasks", str(tasks["anywhere"])]
    runs = [(f"{name}, seed {s}", folder, _train_command(argv))
            for name, overrides in rows for s, folder in zip(_row_seeds(name, seeds), folders[name])
            for argv in [_train_argv(overrides, s, steps, folder, passed_on)]
            if (folder / "checkpoint.npz").exists() or not records_suffice
            or _record(folder, tasks) is None or not _trained_as(folder, argv)]
    if jobs > 1:                                   # the largest K first, for the load balance
        horizon = {folder: overrides.get("K", Config.K)
                   for name, overrides in rows for folder in folders[name]}
        runs.sort(key=lambda run: -horizon[run[1]])
    _run_parallel(runs, jobs, stream)
    records = {name: [_record(f, tasks) for f in folders[name]] for name, _ in rows}
    incomplete = [str(f) for name, _ in rows for f, r in zip(folders[name], records[name]) if r is None]
    if incomplete:
        raise RuntimeError(f"a model's record is incomplete after its training: {incomplete[0]}")
    return _aggregate(rows, folders), records


@functools.lru_cache(maxsize=None)
def _train_cli():
    """`python mse2c.py train`'s parser, built once, and lab.cli's readers of its arguments
    (imported here: lab.cli imports this module)."""
    from lab.cli import _build_parser, _config_from_args, _settings_from_args
    return _build_parser().commands["train"], _config_from_args, _settings_from_args


def _training(words):
    """What `python mse2c.py train` words would train: (Config, TrainSettings, steps, seed,
    data_n); SystemExit or ValueError for words train does not take."""
    parser, config_from, settings_from = _train_cli()
    args = parser.parse_args(words)
    return config_from(args), settings_from(args), args.steps, args.seed, args.data_n


def _trained_as(folder, argv):
    """Whether the model in folder was trained as `python mse2c.py` argv would train it: the
    same Config, TrainSettings, steps, seed and data set, read from its command.txt (where
    it lives, its data's cache and its analysis's task counts aside)."""
    try:
        recorded = shlex.split((Path(folder) / "command.txt").read_text())
        return recorded[:3] == ["python", "mse2c.py", "train"] and \
            _training(recorded[3:]) == _training(list(argv)[1:])
    except (OSError, SystemExit, ValueError):      # unreadable, or not a command train takes
        return False


RECORD_FILES = ("metrics.json", "figures.json")


def _record(folder, tasks=None):
    """A trained model's record in its folder, everything the tables and figures need:
    metrics.json (`_model_metrics`), figures.json (`_figures_record`) and, with tasks,
    analysis.json (`_analysis`) of those task counts with every part, of the same model.
    -> {"metrics", "figures", "analysis" (or None)}, or None if a part is missing."""
    try:
        record = {name.split(".")[0]: json.loads((Path(folder) / name).read_text())
                  for name in RECORD_FILES + (("analysis.json",) if tasks is not None else ())}
    except (OSError, ValueError):
        return None
    if tasks is None:
        return {**record, "analysis": None}
    of = record["analysis"].get("of", {})
    if (of.get("tasks") != dict(TASKS, **tasks) or of.get("model") != record["figures"].get("model")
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


def _analysis(folder, ckpt, data, tasks=None):
    """Control on both protocols with every planner, the diagnosis (`_control_analysis`),
    the curvature and the control figure's episodes (`lab.figures.control_episodes`) of a
    trained model, cached in folder/analysis.json with the model's fingerprint and the
    task counts: made again when either differs, and a missing part made alone.
    tasks: protocol -> count (default control.TASKS)."""
    params, cfg = ckpt.state.params, ckpt.cfg
    tasks = dict(TASKS, **(tasks or {}))
    path, key = Path(folder) / "analysis.json", {"model": _fingerprint(params), "tasks": tasks}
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
            values = [e["curvature"][key] for e in entries] if "curvature" in entries[0] else [0.0]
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
    and with the records' analyses control.png: from the models' records alone."""
    firsts = {name: rs[0]["figures"] for name, rs in records.items()}
    maps = {name: (np.asarray(firsts[name]["map"]["pos"]), np.asarray(firsts[name]["map"]["mu"]),
                   {key: rs[0]["metrics"][key] for key in ("unfolded", "affine_r2")})
            for name, rs in records.items()}
    _figure_latent_maps(maps, out / "latent_maps.png")
    _figure_curves({name: (f["curves"], f["evals"]) for name, f in firsts.items()},
                   out / "curves.png")
    _figure_jstep(table, out / "jstep.png")
    _figure_predictions({name: f["predictions"] for name, f in firsts.items()}, data.test,
                        out / "predictions.png")
    episodes = {name: rs[0]["analysis"]["episodes"] for name, rs in records.items()
                if rs[0]["analysis"] is not None}
    if episodes:
        _figure_control(episodes, {name: maps[name][:2] for name in episodes}, out / "control.png")


def _machine():
    """The machine a run is made on, measured before it trains: its cores, and its speed
    (`lab.bench.speed_ms`, SPEED_PROBE)."""
    return {"cores": os.cpu_count(),
            "speed": {"loss_and_grads_ms": round(speed_ms(), 1), "of": SPEED_PROBE}}


def _run_record(out, argv, started, resuming, machine, **settings):
    """Write out/run.json, what it takes to make the result again: the command, its
    settings (seeds, steps, jobs, train_args; data_n, with the data set's T and seed), the
    machine (`_machine`) and the wall time since `started` (a time.perf_counter()). A run
    `resuming` the models of an earlier one (`_resuming`) whose record, in out, is of the
    same command adds its wall time to the recorded one. -> the record."""
    path, command = out / "run.json", " ".join(["python mse2c.py"] + list(argv))
    data_n = settings.pop("data_n")
    try:
        previous = json.loads(path.read_text())
    except (OSError, ValueError):
        previous = {}
    earlier = previous.get("wall_seconds", 0.0) if (
        resuming and previous.get("command") == command) else 0.0
    record = {"command": command, **settings,
              "data": {"n": data_n, "T": planar.DATA_T, "seed": planar.DATA_SEED},
              **machine, "wall_seconds": round(earlier + time.perf_counter() - started, 1)}
    _write_json(path, record)
    return record


def _protocol_note(record):
    """The paragraph under a run's tables: how to read them, and how they were made."""
    return (f"\nMean ± std over test samples (± std across seeds, in brackets); seeds "
            f"{record['seeds']}, {record['steps']} steps each. Map columns: see "
            f"docs/evaluation.md, \"How the maps are judged\"; a map is right when both are "
            f"above 0.95. Made by `{record['command']}` in {record['wall_seconds'] / 60:.1f} "
            f"min on {record['cores']} cores" + ("" if record["speed"] is None else
            f", at {record['speed']['loss_and_grads_ms']:.1f} ms per {record['speed']['of']}")
            + ".\n")


def _report(out, name, title, sections, table, record):
    """Write out/<name>.md and .json, and print the tables."""
    text = [f"# {title}\n"] + sections + [_protocol_note(record)]
    (out / f"{name}.md").write_text("\n".join(text))
    _write_json(out / f"{name}.json", table)
    print("\n".join(text))
    print(f"wrote {out}/{name}.md, {name}.json, the figures and run.json")


PART_TITLES = {
    "ablation": "Stability ablation at K = 7 (ms-E2C(7) is the discrete criterion)",
    "mean": "The decoder sees the rollout's means (`--decoder-input mean`, the public code's)",
    "consistency": "The consistency weight's total held at E2C's 40 (lambda_1 = 40 / K), the means decoded",
    "deconv": "The paper's decoder for Planar (`--decoder deconv`)",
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
    (each model's `seconds`: its wall time, on the cores it shared with the others)."""
    lines = ["| part | models | training time, summed over its models |", "|---|---|---|"]
    for part in TABLE1_PARTS:
        if part in parts:
            seconds = [r["seconds"] or 0.0 for name, _ in TABLE1_PARTS[part]
                       for r in table[name]["seeds"]]
            lines.append(f"| {part} | {len(seconds)} | {sum(seconds) / 60:.0f} min |")
    return "\n".join(lines) + "\n"


def _exact_analysis(out, data, tasks):
    """`_control_analysis` of `exact_planar_model` on the tasks, cached in
    out/exact-model.json for those task counts and that training split (the roadmap's)."""
    path = Path(out) / "exact-model.json"
    key = {"tasks": dict(TASKS, **tasks), "data": _fingerprint(vars(data.train))}
    cached = _cached_json(path, "of", key)
    if cached:
        return cached["analysis"]
    analysis = _control_analysis(*exact_planar_model(), data, tasks)
    _write_json(path, {"of": key, "analysis": analysis})
    return analysis


def command_table1(args, argv):
    """The parts of Table 1 (TABLE1_PARTS) in args.parts, `args.seeds` seeds each: the
    models in args.models (default args.out), the tables and figures in args.out, made
    from the models' records."""
    started, out = time.perf_counter(), Path(args.out)
    models = Path(args.models or args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = _machine()                         # before any worker runs
    data = load_planar(args.data_n, cache_dir=args.data_dir)  # made once, before the workers
    rows = table1_rows(args.parts)
    seeds = list(range(args.seeds))
    folders = _folders(rows, seeds, models)
    resuming = _resuming(folders)
    tasks = {"corner": args.control_tasks, "anywhere": args.anywhere_tasks}
    try:
        table, records = _compare(rows, seeds, args.steps, models, args.jobs, args, tasks)
        sections = _part_sections(args.parts, table)
        analyses = {name: [r["analysis"] for r in records[name]] for name, _ in rows}
        sections += _control_sections(rows, analyses, _exact_analysis(out, data, tasks), tasks)
        sections += ["\n## How long each part took\n", _markdown_times(args.parts, table),
                     "\n## Every model\n", _markdown_runs(table)]
        _write_figures(out, table, records, data)
    finally:                                     # a stopped run too: its resumption adds to it
        record = _run_record(out, argv, started, resuming, machine, seeds=seeds,
                             steps=args.steps, jobs=args.jobs, train_args=args.train_args,
                             data_n=args.data_n)
    _report(out, "table1", "Table 1, reproduced", sections, table, record)


def command_main(args, argv):
    """The main job: E2C and ms-E2C(5) on Planar; metrics and figures in args.out."""
    started, out = time.perf_counter(), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = _machine()                         # before any worker runs
    data = load_planar(args.data_n, cache_dir=args.data_dir)
    rows = (("E2C", dict(K=1, stability="none")), ("ms-E2C(5)", dict(K=5)))
    jobs = min(2, os.cpu_count() or 1)
    print(f"Training E2C and ms-E2C(5) on Planar, {jobs} at a time, for {args.steps} steps "
          f"of {MAIN_BATCH} windows each; progress every 30 s, output in {out}/", flush=True)
    args.train_args = ["--batch", str(MAIN_BATCH)]
    resuming = _resuming(_folders(rows, [args.seed], out))
    try:
        table, records = _compare(rows, [args.seed], args.steps, out, jobs, args,
                                  records_suffice=False)
        _write_figures(out, table, records, data)
    finally:                                     # a stopped run too: its resumption adds to it
        record = _run_record(out, argv, started, resuming, machine, seeds=[args.seed],
                             steps=args.steps, jobs=jobs, train_args=args.train_args, data_n=args.data_n)
    _report(out, "metrics", "The main job: E2C and ms-E2C(5) on Planar",
            [_markdown_table(table)], table, record)
