"""lab.cli: the command line, `python mse2c.py [command]`: main (the default), train,
evaluate, control, table1, spread and bench, each explained by its --help (docs/cli.md).

Every folder a command writes holds the command that made it. Exit status: 0 done; 2 the
command is wrong (found before any work); 1 the work failed (see `main`).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

import mse2c
import planar
import control
from control import TASKS
from lab.bench import bench, machine, speed_ms
from lab.figures import _figure_control, control_episodes
from lab.runs import (DEFAULT_PARTS, HELD_OUT_SEEDS, MAIN_ROWS, MAIN_STEPS, PART_TITLES,
                      SPREAD_KERNELS, SPREAD_MODELS, TABLE1_PARTS, _analysis, _figures_record,
                      _markdown_control, _markdown_diagnosis, _model_metrics, _remove_record,
                      _write_json, command_line, command_main, command_spread, command_table1,
                      held_against, load_planar, locked, table1_rows, training_of)
from lab.variants import reference_settings
from mse2c import Config, TrainSettings, latent_map, load, train

def command_train(args, argv):
    """Train one model on the Planar data set into OUT, held while it runs, and evaluate it:
    OUT/checkpoint.npz, then its record (figures.json, with --analysis analysis.json, last
    metrics.json: docs/evaluation.md) and command.txt. A fresh run removes OUT's old record
    first; --resume goes on from a checkpoint, which must hold the training asked for.

    -> the metrics."""
    out = Path(args.out)
    path, asked = out / "checkpoint.npz", training_of(vars(args))
    with locked(out):
        if args.resume and path.exists():
            ckpt = load(path)
            why = held_against(ckpt, asked)
            if why is not None:
                raise ValueError(f"{path} {why}: resume it with the options it was trained "
                                 "with, or train it afresh without --resume")
            state, info = ckpt.state, dict(ckpt.info)
            if not args.quiet:
                print(f"resuming {path} at step {state.step} of {ckpt.steps}", flush=True)
        else:
            _remove_record(out)
            state, info = None, {"seed": args.seed, "data_n": args.data_n,
                                 "data_seed": args.data_seed, "cores": os.cpu_count(),
                                 "machine": machine()}
            info.update({} if args.side == planar.IMAGE_SIZE else {"data_side": args.side})
        data = load_planar(args.data_n, args.data_seed, args.data_dir, args.side)
        if state is None or (state.step < asked.steps and state.diverged is None):
            info.setdefault("speed_ms", round(speed_ms(), 1))  # this worker's, as it starts
            train(asked.cfg, data, asked.steps, None if state else np.random.default_rng(args.seed),
                  asked.settings, state=state, eval_data=data.test, verbose=not args.quiet,
                  checkpoint=path, info=info)    # saved at the end, its "seconds" with it
        ckpt = load(path)
        latent = latent_map(ckpt.state.params, ckpt.cfg)
        figures = _figures_record(ckpt, data, latent)
        metrics = {**_model_metrics(ckpt, data, latent), "seconds": ckpt.info.get("seconds"),
                   "speed_ms": ckpt.info.get("speed_ms"), "model": figures["model"],
                   "training": asked.record(), "machine": machine()}
        _write_json(out / "figures.json", figures, compact=True)
        if args.analysis:
            _analysis(out, ckpt, data, {"corner": args.control_tasks,
                                        "anywhere": args.anywhere_tasks})
        _write_json(out / "metrics.json", metrics)      # last: the record is whole
        (out / "command.txt").write_text(command_line(argv) + "\n")
    if not args.quiet:
        print(_metrics_line(metrics))
    return metrics

def _metrics_line(metrics):
    s, n = metrics["state_loss"], metrics["next_state_loss"]
    line = (f"state loss {s['mean']:.2f} ± {s['std']:.2f}   next state loss "
            f"{n['mean']:.2f} ± {n['std']:.2f}   (public code's protocol: "
            f"{metrics['state_loss_public']['mean']:.2f} / "
            f"{metrics['next_state_loss_public']['mean']:.2f})")
    if "unfolded" in metrics:
        line += f"   map: unfolded {metrics['unfolded']:.3f}, affine R² {metrics['affine_r2']:.3f}"
    return line + (f"   DIVERGED at {metrics['diverged']}" if metrics.get("diverged") else "")

def _checkpoint_and_data(args):
    """The checkpoint args.checkpoint and the data set it was trained on; for one that does
    not name it (written by mse2c.save, not by train), the default one, said on stderr."""
    ckpt = load(args.checkpoint)
    info = ckpt.info
    if not {"data_n", "data_seed"} <= set(info):
        print(f"{args.checkpoint} does not name its data set: using the default one (--data-n "
              f"{planar.DATA_N}, data seed {planar.DATA_SEED})", file=sys.stderr, flush=True)
    return ckpt, load_planar(info.get("data_n", planar.DATA_N),
                             info.get("data_seed", planar.DATA_SEED), args.data_dir,
                             info.get("data_side", planar.IMAGE_SIZE))

def command_evaluate(args, argv=None):
    """Evaluate a checkpoint on the test split of the data it was trained on: both losses,
    the j-step losses and the latent map's quality. --check holds a record's metrics.json to
    it: every metric the record names must be the checkpoint's.

    -> the metrics."""
    metrics = _model_metrics(*_checkpoint_and_data(args))
    print(json.dumps(metrics, indent=1) if args.json else _metrics_line(metrics))
    if args.check:
        stored = json.loads(Path(args.check).read_text())
        differ = [key for key, value in metrics.items() if key in stored and stored[key] != value]
        if differ:
            raise ValueError(f"{args.check} is not the record of {args.checkpoint}: its "
                             + ", ".join(f"{k} {stored[k]!r:.40} (the checkpoint's "
                                         f"{metrics[k]!r:.40})" for k in differ))
        print(f"{args.check}: its {len(set(metrics) & set(stored))} metrics are the checkpoint's")
    return metrics

def command_control(args, argv=None):
    """Receding-horizon iLQR in a checkpoint's latent space on both protocols (docs/control.md),
    the corner tasks and tasks anywhere, with every planner, beside the oracle; the diagnosis
    of the one-step predictions and the curvature: table1's tables, of one model.

    -> the report, `control.analysis`."""
    ckpt, data = _checkpoint_and_data(args)
    params, cfg = ckpt.state.params, ckpt.cfg
    tasks = {"corner": args.tasks, "anywhere": args.anywhere_tasks}
    report = control.analysis(params, cfg, data, tasks, seed=args.seed)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for protocol, n in tasks.items():
            print(f"{protocol} tasks ({n}, seed {args.seed}):\n"
                  + _markdown_control({"model": [report]}, protocol))
        print(_markdown_diagnosis({"model": [report]}), end="")
    if args.figure:
        episodes = control_episodes(params, cfg, data, report["anywhere"], seed=args.seed)
        _figure_control({"model": episodes}, {"model": latent_map(params, cfg)},
                        Path(args.figure), methods=("model",))
    return report

class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit status 2, no usage dump, and
    which takes no abbreviations: `table1 --seed 3` must not be read as --seeds 3."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, allow_abbrev=False, **kwargs)

    def error(self, message):
        self.exit(2, f"mse2c: error: {message}\n")

def _seeds(text):
    """Seeds as "N" (0 .. N-1) or "A-B" (A to B, both in): "held-out" is HELD_OUT_SEEDS."""
    if text == "held-out":
        return list(HELD_OUT_SEEDS)
    low, _, high = text.partition("-")
    seeds = list(range(int(low))) if not high else list(range(int(low), int(high) + 1))
    if not seeds:
        raise argparse.ArgumentTypeError(f"expected N, A-B or held-out, got {text}")
    return seeds

def _typed(name, cast, least=None):
    """An argparse type whose error names what it expects: "invalid positive integer value"."""
    def parse(text):
        value = cast(text)
        if least is not None and value < least:
            raise argparse.ArgumentTypeError(f"expected a {name}, got {text}")
        return value
    parse.__name__ = name
    return parse


POSITIVE, INTEGER, NUMBER = _typed("positive integer", int, 1), _typed("integer", int), \
    _typed("number", float)
SEEDS = _typed("seeds (N, A-B or held-out)", _seeds)

def _option(p, option, help, default=None, shown=None, **kwargs):
    """p's option, its default said once, at the end of its help: "(default X)", X `shown` if
    given, else the default itself (a list's words); nothing if neither is."""
    if shown is None and default is not None:
        shown = " ".join(map(str, default)) if isinstance(default, (tuple, list)) else default
    p.add_argument(option, default=default, **kwargs,
                   help=help if shown is None else f"{help} (default {shown})")

# The fields whose option is a choice: mse2c's lists, section 5's tables (lab/variants.py's too).
CHOICES = {"transition": mse2c.TRANSITIONS, "encoder": mse2c.ENCODERS,
           "decoder": mse2c.DECODERS, "stability": mse2c.STABILITIES, "dtype": mse2c.DTYPES,
           "A_form": mse2c.A_FORMS, "transition_init": mse2c.TRANSITION_INITS,
           "decoder_input": mse2c.DECODER_INPUTS, "norm": mse2c.NORMALISERS,
           "weight_init": mse2c.INITIALISERS, "schedule": mse2c.SCHEDULES}

def _add_fields(group, cls):
    """An option --<field> for every field of the dataclass cls: its type, its choices, its
    declared default (lambda_consistency's None, the rule of K, not cls()'s resolved value)
    and as its help the field's comment in mse2c.py."""
    comments = dict(re.findall(r"^    (\w+): [^#\n]*# (.*)$", inspect.getsource(cls), re.M))
    for f in dataclasses.fields(cls):
        kind = f.type.split(" |")[0]
        typed = ({"choices": tuple(CHOICES[f.name])} if f.name in CHOICES else
                 {"type": POSITIVE, "nargs": "+"} if kind == "tuple" else
                 {"type": {"int": INTEGER, "float": NUMBER}.get(kind, str)})
        _option(group, f"--{f.name.replace('_', '-')}",
                comments.get(f.name, f.name).replace("%", "%%"), f.default, **typed)

def _add_data_options(p, size=True):
    """--data-dir, and with size --data-n: where the Planar data set is cached, and its size."""
    _option(p, "--data-dir", "folder of the Planar data cache", "data")
    if size:
        _option(p, "--data-n", "trajectories in the data set, 75%% for training", planar.DATA_N,
                type=POSITIVE)

def _add_run_options(p, out, steps, steps_help="steps per model", shown=None):
    """What every command that trains takes: --steps, --out and the data set's options."""
    _option(p, "--steps", steps_help, steps, shown, type=POSITIVE)
    _option(p, "--out", "output folder", out)
    _add_data_options(p)

def _add_checkpoint(p, printed):
    """What a command on a checkpoint of train takes: CHECKPOINT, --json, --data-dir."""
    p.add_argument("checkpoint", help="a checkpoint.npz written by train")
    p.add_argument("--json", action="store_true", help=f"print {printed} as JSON")
    _add_data_options(p, size=False)

def _add_tasks(p, corner_option, corner, anywhere):
    """corner_option and --anywhere-tasks: the control tasks of each protocol, their helps."""
    _option(p, corner_option, corner, TASKS["corner"], type=POSITIVE)
    _option(p, "--anywhere-tasks", anywhere, TASKS["anywhere"], type=POSITIVE)

def _part_help(part):
    """A part of Table 1 as --parts names it: its rows, and what it tries (PART_TITLES)."""
    rows = TABLE1_PARTS[part]
    seeds = ", one seed" if all(row.seeds == 1 for row in rows) else ""
    return f"{part} ({len(rows)} rows{seeds}): {PART_TITLES.get(part, 'Table 1')}"

def _row_options(parts=tuple(TABLE1_PARTS)):
    """The train options the rows of these parts of Table 1 set, each for its models."""
    return {"--" + key.replace("_", "-") for row in table1_rows(parts) for key in row.options}


# The options of train that table1 sets for each model itself, so that none is passed on.
_SET_BY_TABLE1 = {"--seed", "--steps", "--out", "--resume", "--data-n", "--data-dir",
                  "--data-seed", "--analysis", "--control-tasks", "--anywhere-tasks"}
EXIT_STATUS = ("Exit status: 0 done; 2 the command is wrong (an unknown command or option, a "
               "value its option does not take or the model's settings refuse), found before "
               "any work; 1 the work failed (a checkpoint that cannot be read, a model whose "
               "training failed, a file that cannot be written). Errors are one line on stderr.")

def _build_parser():
    """-> the parser; parser.commands holds each command's parser by name, its args.run the
    command's function of (args, argv)."""
    parser = _Parser(prog="python mse2c.py", description=mse2c.__doc__.split("\n")[0] + " With no "
                     "command: the main job (train E2C and ms-E2C(5), write results/main/).",
                     epilog=EXIT_STATUS)
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    parser.commands = sub.choices

    def command(name, run, help, description=None):    # by default, run's first paragraph
        p = sub.add_parser(name, help=help, description=description or run.__doc__.split("\n\n")[0])
        p.set_defaults(run=run)
        return p

    t = command("train", command_train, "train one model; write OUT/checkpoint.npz, metrics.json")
    asked = training_of({})                    # train's defaults: the Training of no options
    _add_run_options(t, "runs/train", asked.steps, "Adam steps")
    _option(t, "--seed", "seed of the run's generator", asked.seed, type=INTEGER)
    _option(t, "--data-seed", "seed of the data set", asked.data_seed, type=INTEGER)
    _option(t, "--side", "the images' side; 20 is the lab-sized world's (--x-dim 400)",
            asked.data_side, type=int, choices=planar.SIDES)
    t.add_argument("--resume", action="store_true", help="go on from OUT/checkpoint.npz if it "
                   "exists, which must hold the training asked for (a finished run is only "
                   "re-evaluated)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--analysis", action="store_true", help="also write OUT/analysis.json: "
                   "control, the diagnosis, the curvature (what table1 reports of every model)")
    _add_tasks(t, "--control-tasks", "with --analysis: corner tasks",
               "with --analysis: tasks anywhere")
    _add_fields(t.add_argument_group("model (mse2c.Config)"), Config)
    o = t.add_argument_group("training (mse2c.TrainSettings)")
    _add_fields(o, TrainSettings)
    public, own = dataclasses.asdict(reference_settings()), dataclasses.asdict(TrainSettings())
    o.add_argument("--reference", action="store_true", help="the public code's optimiser "
                   "(lab.variants.reference_settings) in place of these options: "
                   + ", ".join(f"{k} {v}" for k, v in public.items() if v != own[k]))

    e = command("evaluate", command_evaluate, "evaluate a checkpoint on its test split")
    _add_checkpoint(e, "every metric")
    e.add_argument("--check", metavar="METRICS", help="a metrics.json that must hold these numbers")

    c = command("control", command_control, "control with a checkpoint's latent model")
    _add_checkpoint(c, "the numbers")
    _add_tasks(c, "--tasks", "corner tasks", "tasks anywhere")
    _option(c, "--seed", "seed of the tasks", 0, type=INTEGER)
    c.add_argument("--figure", help="also draw, into this PNG, the tasks anywhere that the plain "
                   "roadmap planner fails, before and after")

    r = command("table1", command_table1, "reproduce Table 1 and its experiments", (
        "Train every row of the parts of Table 1 for each seed, in parallel processes, and "
        "write OUT/table1.md and the figures; models whose whole record is in OUT are read, not "
        "trained. Options of train, such as --lr 3e-4, are passed on to every model's train, "
        "but for those table1 sets itself (--seed, --resume, --data-seed and what the rows "
        "set: " + ", ".join(sorted(_row_options())) + ")."))
    _option(r, "--seeds", "seeds per method", 3, type=POSITIVE)
    _add_run_options(r, "results/table1", 9000)
    _option(r, "--jobs", "models trained at once, one BLAS thread each", os.cpu_count() or 1,
            "the cores", type=POSITIVE)
    _option(r, "--parts", "which parts to run: " + "; ".join(map(_part_help, TABLE1_PARTS)),
            list(DEFAULT_PARTS), nargs="+", choices=tuple(TABLE1_PARTS))
    _option(r, "--models", "folder of the models' folders", shown="OUT")
    _add_tasks(r, "--control-tasks", "corner control tasks per model",
               "control tasks anywhere per model")

    q = command("main", command_main, "the main job (what `python mse2c.py` runs)",
                "Train E2C and ms-E2C(5), print the two metrics, write metrics, curves, latent "
                "maps and predicted frames.")
    _add_run_options(q, "results/main", MAIN_STEPS, "ms-E2C(5)'s steps; E2C's are "
                     f"{MAIN_ROWS[0].length} times as many")
    _option(q, "--seed", "seed of both models", 0, type=INTEGER)

    w = command("spread", command_spread, "the main job's models over seeds and BLAS kernels", (
        "Train the main job's two models for each seed under each OpenBLAS kernel, each with "
        "its record in OUT/<kernel>/, and write OUT/spread.md, spread.json (each measure's band, "
        "the rate of right maps with Wilson's 95 % interval) and wrong_maps.png. A whole record "
        "of its training, kernel and threads is kept."))
    _option(w, "--seeds", "seeds: N (0 to N-1), A-B (both in) or held-out "
            f"({HELD_OUT_SEEDS[0]}-{HELD_OUT_SEEDS[-1]}, the seeds no setting was chosen on)",
            list(range(10)), "10", type=SEEDS)
    _option(w, "--kernels", "OpenBLAS kernels (OPENBLAS_CORETYPE)", list(SPREAD_KERNELS),
            nargs="+")
    _option(w, "--model", "main: the main job's two models; lab: the lab-sized E2C and "
            "ms-E2C(3) (docs/teaching.md)", "main", choices=tuple(SPREAD_MODELS))
    _add_run_options(w, "results/spread", None, shown="the model's: " + ", ".join(
        f"{name} {steps}" for name, (_, steps) in SPREAD_MODELS.items()))
    _option(w, "--jobs", "models trained at once", os.cpu_count() or 1, "the cores", type=POSITIVE)
    _option(w, "--threads", "BLAS threads a model (1: as the main job runs them on 2 cores)", 1,
            type=POSITIVE)

    b = command("bench", lambda args, argv: bench(args.N, args.K, args.repeats, decode_chunk=
                args.decode_chunk), "time loss_and_grads for the mlp and deconv decoders",
                "Time loss_and_grads and an Adam step, float32, for both decoders (docs/speed.md).")
    given = inspect.signature(bench).parameters          # bench's own defaults
    _option(b, "--N", "windows per call", given["N"].default, type=POSITIVE)
    _option(b, "--K", "the model's horizon, ms-E2C(K)", given["K"].default, type=POSITIVE)
    _option(b, "--repeats", "timed calls; the best is given", given["repeats"].default,
            type=POSITIVE)
    _option(b, "--decode-chunk", "images per decoder pass", shown="64 for deconv, all for mlp",
            type=POSITIVE)
    return parser

def _passed_on(train_parser, rest, parts=DEFAULT_PARTS):
    """The options table1 passes on to every `train` (rest, those it does not know itself),
    checked before any work as `train` parses them: exit 2 on one that train does not know
    either, or one that table1 sets for each model itself (a row of `parts` among them).
    -> (rest, the options given: their argparse names -> values, for `training_of`)."""
    dests, unset = vars(train_parser.parse_args([])), object()
    given, unknown = train_parser.parse_known_args(
        rest, namespace=argparse.Namespace(**{dest: unset for dest in dests}))
    if unknown:
        train_parser.error(f"unrecognized arguments: {' '.join(unknown)} (neither table1's "
                           "options nor train's)")
    options = {dest: value for dest, value in vars(given).items() if value is not unset}
    settings, set_by_rows = {f.name for f in dataclasses.fields(TrainSettings)}, _row_options(parts)
    for dest in options:
        option = "--" + dest.replace("_", "-")
        if option in _SET_BY_TABLE1 | set_by_rows:
            train_parser.error(f"argument {option}: table1 sets it for each model itself; "
                               "it is not passed on to train")
        if dest in settings and "--reference" in set_by_rows:
            train_parser.error(f"argument {option}: the recipe's rows train with --reference, "
                               "which sets every training setting: run that part apart")
    return list(rest), options

def _check_values(parser, args):
    """The values the model's own checks refuse (Config, TrainSettings), found before any
    work: exit 2. For table1, those of every row with the options passed on."""
    asked = [vars(args)] if args.command == "train" else [
        {**args.train_options, **row.options} for row in table1_rows(args.parts)]
    for options in asked:
        try:
            training_of(options)
        except ValueError as error:
            parser.error(str(error))

def main(argv=None):
    """The command line: `python mse2c.py [command] [options]`, argv without the program
    (default sys.argv[1:]; none: the main job). Every error is one line on stderr,
    "mse2c: error: ...", and a non-zero exit (EXIT_STATUS): 2 when the command is wrong,
    found before any work; 1 when the work failed."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _build_parser()
    args, rest = parser.parse_known_args(argv or ["main"])
    if args.command == "table1":                                       # e.g. --lr 3e-4
        args.train_args, args.train_options = _passed_on(parser.commands["train"], rest, args.parts)
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.command in ("train", "table1"):
        _check_values(parser, args)
    try:
        args.run(args, argv)
    except (ValueError, RuntimeError, OSError) as error:
        parser.exit(1, f"mse2c: error: {error}\n")
