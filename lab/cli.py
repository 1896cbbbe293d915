"""lab.cli: the command line, `python mse2c.py [command]`.

    python mse2c.py              the main job: E2C and ms-E2C(5) on Planar (`main`)
    python mse2c.py train ...    one model: checkpoint, metrics, command
    python mse2c.py evaluate CHECKPOINT [--check METRICS]
    python mse2c.py control CHECKPOINT
    python mse2c.py table1 ...   Table 1, its experiments, control, figures
    python mse2c.py spread ...   the main job over seeds and BLAS kernels, the rate of right maps
    python mse2c.py bench        the speed of loss_and_grads

Every folder a command writes holds the command that made it. Exit status: 0 done; 2 the
command is wrong (found before any work); 1 the work failed (see `main`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import json
import re
import os
import sys
from pathlib import Path

import numpy as np

import mse2c
import planar
import control
from control import TASKS, curvature
from lab.bench import bench, machine, speed_ms
from lab.figures import _figure_control, control_episodes
from lab.runs import (DEFAULT_PARTS, HELD_OUT_SEEDS, MAIN_STEPS, SPREAD_KERNELS, TABLE1_PARTS,
                      _analysis, _figures_record, _model_metrics, _remove_record, _write_json,
                      command_line, command_main, command_spread, command_table1, held_against,
                      load_planar, locked, table1_rows, training_of)
from mse2c import Config, TrainSettings, latent_map, load, train

def command_train(args, argv):
    """Train one model into args.out, which it holds while it runs: checkpoint.npz, then its
    record (figures.json, with --analysis analysis.json, then metrics.json, which names the
    model, the Training it stands for and its machine) and command.txt. A fresh run removes
    the folder's old checkpoint and record first; with --resume, an existing checkpoint must
    hold the training asked for."""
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

def _checkpoint_data(ckpt, path, data_dir):
    """The data set a checkpoint was trained on; for one that does not name it (written by
    mse2c.save, not by train), the default one, said on stderr."""
    info = ckpt.info
    if not {"data_n", "data_seed"} <= set(info):
        print(f"{path} does not name its data set: using the default one (--data-n "
              f"{planar.DATA_N}, data seed {planar.DATA_SEED})", file=sys.stderr, flush=True)
    return load_planar(info.get("data_n", planar.DATA_N), info.get("data_seed", planar.DATA_SEED),
                       data_dir, info.get("data_side", planar.IMAGE_SIZE))

def command_evaluate(args):
    """Evaluate a checkpoint on the test split of the data it was trained on; with --check,
    hold a record's metrics.json to it: every metric it names must be the same."""
    ckpt = load(args.checkpoint)
    metrics = _model_metrics(ckpt, _checkpoint_data(ckpt, args.checkpoint, args.data_dir))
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

PLANNER_NAMES = {"ilqr": "iLQR", "roadmap": "roadmap + iLQR",
                 "roadmap_plain": "roadmap + iLQR, plain"}

def command_control(args):
    """Both control protocols on a checkpoint with every planner, beside the oracle on the
    same tasks; the diagnosis and the curvature."""
    ckpt = load(args.checkpoint)
    params, cfg = ckpt.state.params, ckpt.cfg
    data = _checkpoint_data(ckpt, args.checkpoint, args.data_dir)
    tasks = {"corner": args.tasks, "anywhere": args.anywhere_tasks}
    report = {**control.analysis(params, cfg, data, tasks, seed=args.seed),
              "curvature": curvature(params, cfg, np.random.default_rng(args.seed))}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for protocol, n in tasks.items():
            print(f"{protocol} tasks ({n}):")
            for who in ("ilqr", "roadmap", "roadmap_plain", "oracle"):
                r = report[protocol][who]
                print(f"  {PLANNER_NAMES.get(who, who):>22}: score {r['score']:.3f}, final "
                      f"distance {r['final_distance']:.2f}, ends in the goal "
                      f"{r['ends_in_goal']:.2f}, blocked moves {r['blocked']:.2f} "
                      f"(repeated {r['repeated']:.2f})")
        for region, d in report["diagnosis"].items():
            print(f"{region}: one-step error {d['prediction_error']:.3f} grid steps, wrong move "
                  f"{d['wrong_move']:.3f}, blocked choice {d['blocked_choice']:.3f}, grid step "
                  f"{d['grid_step']:.2f}, coverage {d['coverage']:.2f}")
        c = report["curvature"]
        print(f"curvature: Taylor error {c['taylor_error']:.3g}, A_t spread "
              + ("-" if c["A_spread"] is None else f"{c['A_spread']:.3g}"))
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

def _seed_list(text):
    """Seeds as "N" (0 .. N-1) or "A-B" (A to B, both in): "held-out" is HELD_OUT_SEEDS."""
    if text == "held-out":
        return list(HELD_OUT_SEEDS)
    low, _, high = text.partition("-")
    seeds = list(range(int(low))) if not high else list(range(int(low), int(high) + 1))
    if not seeds:
        raise argparse.ArgumentTypeError(f"expected N, A-B or held-out, got {text}")
    return seeds


_seed_list.__name__ = "seeds (N, A-B or held-out)"

# train's options are Config's and TrainSettings' fields: each option's type, default and
# choices (section 5's tables with lab/variants.py's entries) are its field's, its help the
# field's comment in mse2c.py.
CHOICES = {"transition": mse2c.TRANSITIONS, "encoder": mse2c.ENCODERS,
           "decoder": mse2c.DECODERS, "stability": mse2c.STABILITIES, "dtype": mse2c.DTYPES,
           "A_form": mse2c.A_FORMS, "transition_init": mse2c.TRANSITION_INITS,
           "decoder_input": mse2c.DECODER_INPUTS, "norm": mse2c.NORMALISERS,
           "weight_init": mse2c.INITIALISERS, "schedule": mse2c.SCHEDULES}

@functools.cache
def _field_comments(cls):
    """name -> the comment beside each field of the dataclass cls in mse2c.py (read once)."""
    return dict(re.findall(r"^    (\w+): [^#\n]*# (.*)$", inspect.getsource(cls), re.M))

def _add_fields(group, cls):
    """An option --<field> for every field of the dataclass cls: its type, its default (cls()'s),
    its choices, and as its help the field's comment in mse2c.py."""
    defaults, comments = cls(), _field_comments(cls)
    for f in dataclasses.fields(cls):
        default, kind = getattr(defaults, f.name), f.type.split(" |")[0]
        comment = comments.get(f.name)
        extra = ({"choices": tuple(CHOICES[f.name])} if f.name in CHOICES else
                 {"type": POSITIVE, "nargs": "+"} if kind == "tuple" else
                 {"type": {"int": INTEGER, "float": NUMBER}.get(kind, str)})
        default = None if f.name == "lambda_consistency" else default
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        group.add_argument(f"--{f.name.replace('_', '-')}", default=default, **extra,
                           help=f"{comment or f.name} (default {shown})"
                           .replace("%", "%%"))

def _add_data_options(p, size=False):
    p.add_argument("--data-dir", default="data",
                   help="folder of the Planar data cache (default: data)")
    if size:
        p.add_argument("--data-n", type=POSITIVE, default=planar.DATA_N, help="trajectories in "
                       f"the data set, 75%% for training (default {planar.DATA_N})")

def _add_tasks(p, corner_option, corner, anywhere):
    """corner_option and --anywhere-tasks, the control tasks of each protocol (default
    control.TASKS); corner, anywhere: their help, before the default it names."""
    p.add_argument(corner_option, type=POSITIVE, default=TASKS["corner"],
                   help=f"{corner} (default {TASKS['corner']})")
    p.add_argument("--anywhere-tasks", type=POSITIVE, default=TASKS["anywhere"],
                   help=f"{anywhere} (default {TASKS['anywhere']})")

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
    """-> the parser; parser.commands holds each command's parser by name."""
    parser = _Parser(prog="python mse2c.py", description=mse2c.__doc__.split("\n")[0] + " With no "
                     "command: the main job (train E2C and ms-E2C(5), write results/main/).",
                     epilog=EXIT_STATUS)
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    t = sub.add_parser("train", help="train one model; write OUT/checkpoint.npz, metrics.json",
                       description="Train one model on the Planar data set and evaluate it. "
                       "Writes OUT/checkpoint.npz (model, Adam, generator, curves), "
                       "OUT/metrics.json (both evaluation protocols), OUT/figures.json (what "
                       "the figures draw of it) and OUT/command.txt.")
    _add_fields(t.add_argument_group("model (mse2c.Config)"), Config)
    o = t.add_argument_group("training (mse2c.TrainSettings)")
    o.add_argument("--steps", type=POSITIVE, default=20000, help="Adam steps (default 20000)")
    o.add_argument("--seed", type=INTEGER, default=0,
                   help="seed of the run's generator (default 0)")
    _add_fields(o, TrainSettings)
    o.add_argument("--reference", action="store_true",
                   help="the public code's optimiser: lr 1e-4, weight decay 1e-3, constant")
    t.add_argument("--data-seed", type=INTEGER, default=planar.DATA_SEED,
                   help="seed of the data set")
    t.add_argument("--side", type=int, choices=planar.SIDES, default=planar.IMAGE_SIZE,
                   help="the images' side: 40, or 20 (the lab-sized world, --x-dim 400)")
    _add_data_options(t, size=True)
    t.add_argument("--out", default="runs/train", help="output folder (default runs/train)")
    t.add_argument("--resume", action="store_true",
                   help="go on from OUT/checkpoint.npz if it exists; it must hold the training "
                   "these options ask for (a finished run is only re-evaluated)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--analysis", action="store_true",
                   help="also write OUT/analysis.json: control on both protocols, the "
                   "diagnosis, the curvature (what table1 reports of every model)")
    _add_tasks(t, "--control-tasks", "with --analysis: corner tasks",
               "with --analysis: tasks anywhere")

    e = sub.add_parser("evaluate", help="evaluate a checkpoint on its test split",
                       description="State loss, next state loss, j-step losses and the latent "
                       "map's quality of a checkpoint, on the test split of its data.")
    e.add_argument("checkpoint", help="a checkpoint.npz written by train")
    e.add_argument("--json", action="store_true", help="print every metric as JSON")
    e.add_argument("--check", metavar="METRICS", help="a metrics.json that must hold these numbers")
    _add_data_options(e)

    c = sub.add_parser("control", help="control with a checkpoint's latent model",
                       description="Receding-horizon iLQR in the latent space of a checkpoint on "
                       "two protocols of 40 steps (docs/control.md): the corner tasks and tasks "
                       "anywhere, with iLQR towards the goal, along the roadmap of the training "
                       "data's moves, and the same without whole moves and memory; beside the "
                       "oracle, the diagnosis of the one-step predictions and the curvature.")
    c.add_argument("checkpoint", help="a checkpoint.npz written by train")
    _add_tasks(c, "--tasks", "corner tasks", "tasks anywhere")
    c.add_argument("--seed", type=int, default=0, help="seed of the tasks (default 0)")
    c.add_argument("--figure", help="also draw, into this PNG, the tasks anywhere that the plain "
                   "roadmap planner fails, before and after")
    c.add_argument("--json", action="store_true", help="print the numbers as JSON")
    _add_data_options(c)

    r = sub.add_parser("table1", help="reproduce Table 1 and its experiments",
                       description="Train every row of the parts of Table 1 for each seed, in "
                       "parallel processes, and write OUT/table1.md and the figures. Resumable: "
                       "models whose whole record is in OUT are read, not trained. Options of "
                       "train, such as --lr 3e-4, are passed on to every model's train, but for "
                       "those table1 sets itself (--seed, --resume, --data-seed and what the "
                       "rows set: " + ", ".join(sorted(_row_options())) + ").")
    r.add_argument("--seeds", type=POSITIVE, default=3, help="seeds per method (default 3)")
    r.add_argument("--steps", type=POSITIVE, default=9000, help="steps per model (default 9000)")
    r.add_argument("--out", default="results/table1", help="output folder (default results/table1)")
    r.add_argument("--jobs", type=POSITIVE, default=os.cpu_count() or 1,
                   help="models trained at once, one BLAS thread each (default: the cores)")
    r.add_argument("--parts", nargs="+", choices=tuple(TABLE1_PARTS), default=list(DEFAULT_PARTS),
                   help="which parts to run (default the first five): table1, Table 1's six "
                   "rows; ablation, ms-E2C(7) with the Gershgorin term and with none; mean, E2C "
                   "and ms-E2C(3, 5, 7) decoding the rollout's means; consistency, ms-E2C(3, 7) "
                   "with lambda_1 = 40 / K; deconv, E2C and ms-E2C(5) with the deconv decoder, "
                   "one seed; and by name: recipe, E2C and ms-E2C(5, 7) with the public code's "
                   "recipe whole, one seed; length, the three with the samples decoded, the means "
                   "decoded (all seeds) and the recipe (one seed each), at five times --steps; "
                   "marginal, ms-E2C(3, 5, 7) decoding draws of Q^j, one seed")
    r.add_argument("--models", default=None, help="folder of the models' folders (default: OUT)")
    _add_tasks(r, "--control-tasks", "corner control tasks per model",
               "control tasks anywhere per model")
    _add_data_options(r, size=True)

    q = sub.add_parser("main", help="the main job (what `python mse2c.py` runs)",
                       description="Train E2C and ms-E2C(5), print the two metrics, write "
                       "metrics, curves, latent maps and predicted frames.")
    q.add_argument("--steps", type=POSITIVE, default=MAIN_STEPS,
                   help=f"ms-E2C(5)'s steps; E2C's are 1.6 times as many (default {MAIN_STEPS})")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", default="results/main", help="output folder (default results/main)")
    _add_data_options(q, size=True)

    w = sub.add_parser("spread", help="the main job's models over seeds and BLAS kernels",
                       description="Train the main job's two models at its settings for each "
                       "seed under each OpenBLAS kernel of --kernels (OPENBLAS_CORETYPE, "
                       "--threads BLAS threads a model), each with its record in OUT/<kernel>/, "
                       "and write OUT/spread.md and spread.json: every model's metrics and map "
                       "measures, the band of each, the rate of right maps with Wilson's 95 %% "
                       "interval, and OUT/wrong_maps.png. Resumable: a whole record of its "
                       "training, kernel and threads is kept.")
    w.add_argument("--seeds", type=_seed_list, default=list(range(10)),
                   help="seeds: N (0 to N-1), A-B (both in) or held-out (100-119, the seeds no "
                   "setting was chosen on) (default 10)")
    w.add_argument("--kernels", nargs="+", default=list(SPREAD_KERNELS),
                   help="OpenBLAS kernels (default: " + " ".join(SPREAD_KERNELS) + ")")
    w.add_argument("--model", choices=("main", "lab"), default="main",
                   help="main: the main job's two models; lab: the lab-sized E2C and ms-E2C(3) "
                   "(docs/teaching.md) (default main)")
    w.add_argument("--steps", type=POSITIVE, default=None,
                   help=f"steps per model (default the model's: main {MAIN_STEPS}, lab 4000)")
    w.add_argument("--out", default="results/spread", help="output folder (default results/spread)")
    w.add_argument("--jobs", type=POSITIVE, default=os.cpu_count() or 1,
                   help="models trained at once (default: the cores)")
    w.add_argument("--threads", type=POSITIVE, default=1,
                   help="BLAS threads a model (default 1, as the main job runs them on 2 cores)")
    _add_data_options(w, size=True)

    b = sub.add_parser("bench", help="time loss_and_grads for the mlp and deconv decoders")
    b.add_argument("--N", type=POSITIVE, default=128, help="windows per call (default 128)")
    b.add_argument("--K", type=POSITIVE, default=5, help="the model's horizon, ms-E2C(K) "
                   "(default 5)")
    b.add_argument("--repeats", type=POSITIVE, default=20, help="timed calls; the best is "
                   "given (default 20)")
    b.add_argument("--decode-chunk", type=POSITIVE, default=None,
                   help="images per decoder pass (default: 64 for deconv, all for mlp)")
    parser.commands = {"train": t, "evaluate": e, "control": c, "table1": r, "main": q,
                       "spread": w, "bench": b}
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
        {"train": lambda: command_train(args, argv), "evaluate": lambda: command_evaluate(args),
         "control": lambda: command_control(args), "table1": lambda: command_table1(args, argv),
         "main": lambda: command_main(args, argv), "spread": lambda: command_spread(args, argv),
         "bench": lambda: bench(args.N, args.K, args.repeats, decode_chunk=args.decode_chunk)
         }[args.command]()
    except (ValueError, RuntimeError, OSError) as error:
        parser.exit(1, f"mse2c: error: {error}\n")
