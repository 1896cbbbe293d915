"""lab.cli: the command line, `python mse2c.py [command]`.

    python mse2c.py              the main job: E2C and ms-E2C(5) on Planar (`main`)
    python mse2c.py train ...    one model: checkpoint, metrics, command
    python mse2c.py evaluate CHECKPOINT
    python mse2c.py control CHECKPOINT
    python mse2c.py table1 ...   Table 1, the stability ablation, control, figures
    python mse2c.py bench        the speed of loss_and_grads

Every folder a command writes holds the command that made it. Exit status: 0 done; 2 the
command is wrong (found before any work); 1 the work failed (see `main`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from pathlib import Path

import numpy as np

import mse2c
import planar
from control import TASKS, curvature
from lab.bench import bench, machine
from lab.figures import _figure_control, control_episodes
from lab.runs import (DEFAULT_PARTS, MAIN_STEPS, PLANNER_NAMES, SPREAD_KERNELS, TABLE1_PARTS, _analysis,
                      _control_analysis, _figures_record, _model_metrics, _remove_record,
                      _write_json, checkpoint_training, command_main, command_spread,
                      command_table1, differences, load_planar, locked, table1_rows,
                      training_of)
from mse2c import (A_FORMS, DECODER_INPUTS, DECODERS, DTYPES, LAMBDA_CONSISTENCY, LAMBDA_CONSISTENCY_K1,
                   NORMS, SCHEDULES, STABILITIES, TRANSITION_INITS, TRANSITIONS, WEIGHT_INITS,
                   Config, TrainSettings, latent_map, load, train)


def command_train(args, argv):
    """Train one model into args.out, which it holds (`locked`) while it runs:
    checkpoint.npz, then its record (figures.json, with --analysis analysis.json, then
    metrics.json, which names the model and the Training it stands for) and command.txt.
    A fresh run removes the folder's old checkpoint and record before it trains, so a run
    stopped on the way leaves no record of another model. With --resume, an existing
    checkpoint must hold the training asked for: one of another training is refused."""
    out = Path(args.out)
    path = out / "checkpoint.npz"
    asked = training_of(vars(args))
    with locked(out):
        if args.resume and path.exists():
            ckpt = load(path)
            held = checkpoint_training(ckpt)
            if held != asked:
                why = ("does not name its seed and data set (written by mse2c.save, not by "
                       "train)" if held is None else
                       f"is of another training ({differences(held.record(), asked.record())})")
                raise ValueError(f"{path} {why}: resume it with the options it was trained "
                                 "with, or train it afresh without --resume")
            state, info = ckpt.state, dict(ckpt.info)
            if not args.quiet:
                print(f"resuming {path} at step {state.step} of {ckpt.steps}", flush=True)
        else:
            _remove_record(out)
            state = None
            info = {"seed": args.seed, "data_n": args.data_n, "data_seed": args.data_seed,
                    "cores": os.cpu_count()}
        data = load_planar(args.data_n, args.data_seed, args.data_dir)
        if state is None or (state.step < asked.steps and state.diverged is None):
            train(asked.cfg, data, asked.steps, None if state else np.random.default_rng(args.seed),
                  asked.settings, state=state, eval_data=data.test, verbose=not args.quiet,
                  checkpoint=path, info=info)    # saved at the end, its "seconds" with it
        ckpt = load(path)
        latent = latent_map(ckpt.state.params, ckpt.cfg)
        figures = _figures_record(ckpt, data, latent)
        metrics = {**_model_metrics(ckpt, data, latent), "seconds": ckpt.info.get("seconds"),
                   "model": figures["model"], "training": asked.record(), "machine": machine()}
        _write_json(out / "figures.json", figures, compact=True)
        if args.analysis:
            _analysis(out, ckpt, data, {"corner": args.control_tasks, "anywhere": args.anywhere_tasks})
        _write_json(out / "metrics.json", metrics)      # last: the record is whole
        (out / "command.txt").write_text(shlex.join(["python", "mse2c.py"] + list(argv)) + "\n")
    if not args.quiet:
        print(_metrics_line(metrics))
    return metrics


def _metrics_line(metrics):
    s, n = metrics["state_loss"], metrics["next_state_loss"]
    line = (f"state loss {s['mean']:.2f} ± {s['std']:.2f}   next state loss "
            f"{n['mean']:.2f} ± {n['std']:.2f}")
    if "state_loss_public" in metrics:
        line += (f"   (public code's protocol: {metrics['state_loss_public']['mean']:.2f} / "
                 f"{metrics['next_state_loss_public']['mean']:.2f})")
    if "unfolded" in metrics:
        line += f"   map: unfolded {metrics['unfolded']:.3f}, affine R² {metrics['affine_r2']:.3f}"
    if metrics.get("diverged"):
        line += f"   DIVERGED at {metrics['diverged']}"
    return line


def _checkpoint_data(ckpt, path, data_dir):
    """The data set a checkpoint was trained on; for one that does not name it (written by
    mse2c.save, not by train), the default one, said on stderr."""
    if not {"data_n", "data_seed"} <= set(ckpt.info):
        print(f"{path} does not name its data set: using the default one (--data-n "
              f"{planar.DATA_N}, data seed {planar.DATA_SEED})", file=sys.stderr, flush=True)
    return load_planar(ckpt.info.get("data_n", planar.DATA_N),
                       ckpt.info.get("data_seed", planar.DATA_SEED), data_dir)


def command_evaluate(args):
    """Evaluate a checkpoint on the test split of the data it was trained on."""
    ckpt = load(args.checkpoint)
    data = _checkpoint_data(ckpt, args.checkpoint, args.data_dir)
    metrics = _model_metrics(ckpt, data)
    print(json.dumps(metrics, indent=1) if args.json else _metrics_line(metrics))
    return metrics


def command_control(args):
    """Both control protocols on a checkpoint with every planner (iLQR, and iLQR along the
    roadmap of its training data, with and without whole moves and the memory of blocked
    ones), beside the oracle on the same tasks; the diagnosis and the curvature."""
    ckpt = load(args.checkpoint)
    params, cfg = ckpt.state.params, ckpt.cfg
    data = _checkpoint_data(ckpt, args.checkpoint, args.data_dir)
    tasks = {"corner": args.tasks, "anywhere": args.anywhere_tasks}
    report = {**_control_analysis(params, cfg, data, tasks, seed=args.seed),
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


def _positive_int(text):
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _add_data_options(p, size=False):
    p.add_argument("--data-dir", default="data",
                   help="folder of the Planar data cache (default: data)")
    if size:
        p.add_argument("--data-n", type=_positive_int, default=planar.DATA_N,
                       help=f"trajectories in the data set, 75%% for training (default {planar.DATA_N})")


# The options of train that table1 sets for each model itself, so that none is passed on:
# those its rows set, and the seed, steps, folder and data set of every model.
def _row_options(parts=tuple(TABLE1_PARTS)):
    """The train options the rows of these parts of Table 1 set, each for its models."""
    return {"--" + key.replace("_", "-") for _, overrides in table1_rows(parts) for key in overrides}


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
    m = t.add_argument_group("model")
    model_defaults = Config()
    m.add_argument("--K", type=_positive_int, default=5, help="prediction horizon; 1 is E2C (default 5)")
    m.add_argument("--transition", choices=TRANSITIONS, default="locally_linear",
                   help="locally_linear (E2C), global (Global E2C) or nonlinear (Non-linear E2C)")
    m.add_argument("--A-form", choices=A_FORMS, default="full",
                   help="locally_linear only: full Z x Z A_t, or rank1 (A = I + v r^T)")
    m.add_argument("--decoder", choices=DECODERS, default="mlp",
                   help="mlp (2-200-200-1600, the public code's) or deconv (the paper's)")
    m.add_argument("--decoder-input", choices=DECODER_INPUTS, default=model_defaults.decoder_input,
                   help="what the K predictions decode: sample, the samples z^ of (4) (the "
                   "paper's, the default), mean, the rollout's means (the public code's), or "
                   "marginal, draws of Q^j itself (the other reading of (4))")
    m.add_argument("--stability", choices=STABILITIES, default=model_defaults.stability,
                   help="discrete (spectral radius < 1, the default), gershgorin (the paper's "
                   "formula: every eigenvalue in Re < 0) or none")
    m.add_argument("--lambda-consistency", type=float, default=None,
                   help=f"lambda_1, the consistency KL's weight (default "
                        f"{LAMBDA_CONSISTENCY:g}, or {LAMBDA_CONSISTENCY_K1:g} at K = 1)")
    m.add_argument("--lambda-stability", type=float, default=model_defaults.lambda_stability,
                   help=f"lambda_2, the stability term's weight (default {model_defaults.lambda_stability})")
    m.add_argument("--gersh-eps", type=float, default=model_defaults.gersh_eps,
                   help=f"the margin eps of the stability term (default {model_defaults.gersh_eps})")
    m.add_argument("--norm", choices=NORMS, default=model_defaults.norm,
                   help="none (the default), or batch: a BatchNorm before every hidden ReLU "
                   "(the public code's; mlp networks)")
    m.add_argument("--weight-init", choices=WEIGHT_INITS, default=model_defaults.weight_init,
                   help="he (the default), or orthogonal dense weights with PyTorch's default "
                   "biases (the public code's)")
    m.add_argument("--transition-init", choices=TRANSITION_INITS, default=model_defaults.transition_init,
                   help="identity: start at z' = z + B_init a; small: A, B, o near 0 (E2C's)")
    m.add_argument("--B-init", type=float, default=model_defaults.B_init,
                   help=f"latent move per unit action at the start (default {model_defaults.B_init})")
    m.add_argument("--sigma-w", type=float, default=model_defaults.sigma_w,
                   help=f"transition noise, Sigma_W = sigma_w^2 I (default {model_defaults.sigma_w})")
    m.add_argument("--dtype", choices=DTYPES, default="float32")
    o = t.add_argument_group("training")
    o.add_argument("--steps", type=_positive_int, default=20000, help="Adam steps (default 20000)")
    o.add_argument("--seed", type=int, default=0, help="seed of the run's generator (default 0)")
    defaults = TrainSettings()
    o.add_argument("--lr", type=float, default=defaults.lr, help=f"peak learning rate (default {defaults.lr})")
    o.add_argument("--batch", type=_positive_int, default=defaults.batch, help="windows per step")
    o.add_argument("--schedule", choices=SCHEDULES, default=defaults.schedule,
                   help="learning-rate schedule (default cosine)")
    o.add_argument("--lr-final", type=float, default=defaults.lr_final, help="end of the cosine")
    o.add_argument("--warmup", type=int, default=defaults.warmup, help="steps of linear warm-up")
    o.add_argument("--weight-decay", type=float, default=defaults.weight_decay,
                   help="L2 added to the gradient, as PyTorch's Adam (reference: 1e-3)")
    o.add_argument("--clip-norm", type=float, default=defaults.clip_norm,
                   help="clip the global gradient norm to this (0: off)")
    o.add_argument("--freeze-transition", type=int, default=defaults.freeze_transition,
                   help="first steps in which the transition keeps its starting point "
                   f"(default {defaults.freeze_transition}; 0: off)")
    o.add_argument("--consistency-boost", type=float, default=defaults.consistency_boost,
                   help="lambda_1 times this through the freeze, back to lambda_1 over a "
                   f"quarter of its length (default {defaults.consistency_boost}: off)")
    o.add_argument("--reference", action="store_true",
                   help="the public code's optimiser: lr 1e-4, weight decay 1e-3, constant")
    t.add_argument("--data-seed", type=int, default=planar.DATA_SEED, help="seed of the data set")
    _add_data_options(t, size=True)
    t.add_argument("--out", default="runs/train", help="output folder (default runs/train)")
    t.add_argument("--resume", action="store_true",
                   help="go on from OUT/checkpoint.npz if it exists; it must hold the training "
                   "these options ask for (a finished run is only re-evaluated)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--analysis", action="store_true",
                   help="also write OUT/analysis.json: control on both protocols, the "
                   "diagnosis, the curvature (what table1 reports of every model)")
    t.add_argument("--control-tasks", type=_positive_int, default=TASKS["corner"],
                   help=f"with --analysis: corner tasks (default {TASKS['corner']})")
    t.add_argument("--anywhere-tasks", type=_positive_int, default=TASKS["anywhere"],
                   help=f"with --analysis: tasks anywhere (default {TASKS['anywhere']})")

    e = sub.add_parser("evaluate", help="evaluate a checkpoint on its test split",
                       description="State loss, next state loss, j-step losses and the "
                       "latent map's quality of a checkpoint, on the test split of the data "
                       "it was trained on.")
    e.add_argument("checkpoint", help="a checkpoint.npz written by train")
    e.add_argument("--json", action="store_true", help="print every metric as JSON")
    _add_data_options(e)

    c = sub.add_parser("control", help="control with a checkpoint's latent model",
                       description="Receding-horizon iLQR in the latent space of a checkpoint "
                       "on two protocols of 40 steps: the corner tasks (start in [3, 7]^2, goal "
                       "(37, 37), (37, 3) or (3, 37)) and tasks anywhere (start and goal "
                       "anywhere, at least 8 moves apart). Three planners: iLQR towards the "
                       "goal; iLQR along the roadmap of the training data's moves (the data the "
                       "model was trained on, from the cache), executing whole moves and "
                       "remembering blocked ones; the same without those two. Beside them the "
                       "oracle on the same tasks, the diagnosis of the model's one-step "
                       "predictions in the passages and the rooms, and its curvature.")
    c.add_argument("checkpoint", help="a checkpoint.npz written by train")
    c.add_argument("--tasks", type=_positive_int, default=TASKS["corner"],
                   help=f"corner tasks (default {TASKS['corner']})")
    c.add_argument("--anywhere-tasks", type=_positive_int, default=TASKS["anywhere"],
                   help=f"tasks anywhere (default {TASKS['anywhere']})")
    c.add_argument("--seed", type=int, default=0, help="seed of the tasks (default 0)")
    c.add_argument("--figure", help="also draw, into this PNG, the tasks anywhere that the plain "
                   "roadmap planner fails, before and after")
    c.add_argument("--json", action="store_true", help="print the numbers as JSON")
    _add_data_options(c)

    r = sub.add_parser("table1", help="reproduce Table 1 and the stability ablation",
                       description="Train every row of the paper's Table 1 (and ms-E2C(7) "
                       "with the paper's Gershgorin term and with none) for each seed, in parallel "
                       "processes, and write OUT/table1.md and the figures. Resumable: "
                       "models already trained in OUT are loaded, not retrained. Options of "
                       "train, such as --lr 3e-4, are passed on to every model's train, but for "
                       "those table1 sets itself (--seed, --resume, --data-seed and what the "
                       "rows of the parts run set; of them all: " + ", ".join(sorted(_row_options()))
                       + ").")
    r.add_argument("--seeds", type=_positive_int, default=3, help="seeds per method (default 3)")
    r.add_argument("--steps", type=_positive_int, default=9000, help="steps per model (default 9000)")
    r.add_argument("--out", default="results/table1", help="output folder (default results/table1)")
    r.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1,
                   help="models trained at once, one BLAS thread each (default: the cores)")
    r.add_argument("--parts", nargs="+", choices=tuple(TABLE1_PARTS), default=list(DEFAULT_PARTS),
                   help="which parts to run (default the first five): table1, Table 1's six "
                   "rows; ablation, ms-E2C(7) with the Gershgorin term and with none; mean, E2C "
                   "and ms-E2C(3, 5, 7) decoding the rollout's means; consistency, ms-E2C(3, 7) "
                   "with lambda_1 = 40 / K; deconv, E2C and ms-E2C(5) with the deconv decoder, "
                   "one seed; and by name, one seed each: recipe, E2C and ms-E2C(5, 7) with the "
                   "public code's recipe whole at --steps; length, the three with the samples "
                   "decoded, the means decoded and the recipe, at five times --steps; "
                   "marginal, ms-E2C(3, 5, 7) "
                   "decoding draws of Q^j")
    r.add_argument("--models", default=None,
                   help="folder of the models' folders (default: OUT)")
    r.add_argument("--control-tasks", type=_positive_int, default=TASKS["corner"],
                   help=f"corner control tasks per model (default {TASKS['corner']})")
    r.add_argument("--anywhere-tasks", type=_positive_int, default=TASKS["anywhere"],
                   help=f"control tasks anywhere per model (default {TASKS['anywhere']})")
    _add_data_options(r, size=True)

    q = sub.add_parser("main", help="the main job (what `python mse2c.py` runs)",
                       description="Train E2C, then ms-E2C(5), print the two metrics, "
                       "write metrics, curves, latent maps and predicted frames.")
    q.add_argument("--steps", type=_positive_int, default=MAIN_STEPS,
                   help=f"steps per model (default {MAIN_STEPS})")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", default="results/main", help="output folder (default results/main)")
    _add_data_options(q, size=True)

    w = sub.add_parser("spread", help="the main job's models over seeds and BLAS kernels",
                       description="Train the main job's two models at its settings for "
                       "seeds 0 .. SEEDS-1 under each OpenBLAS kernel of --kernels "
                       "(OPENBLAS_CORETYPE, --threads BLAS threads a model), each with its record in "
                       "OUT/<kernel>/, and write OUT/spread.md and spread.json: every model's "
                       "metrics and map measures, and the band (min to max) of each. "
                       "Resumable: a whole record of its training, kernel and threads is kept.")
    w.add_argument("--seeds", type=_positive_int, default=10, help="seeds per kernel (default 10)")
    w.add_argument("--kernels", nargs="+", default=list(SPREAD_KERNELS),
                   help="OpenBLAS kernels (default: " + " ".join(SPREAD_KERNELS) + ")")
    w.add_argument("--steps", type=_positive_int, default=MAIN_STEPS,
                   help=f"steps per model (default {MAIN_STEPS}, the main job's)")
    w.add_argument("--out", default="results/spread", help="output folder (default results/spread)")
    w.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1,
                   help="models trained at once (default: the cores)")
    w.add_argument("--threads", type=_positive_int, default=1,
                   help="BLAS threads a model (default 1, as the main job runs them on 2 cores)")
    _add_data_options(w, size=True)

    b = sub.add_parser("bench", help="time loss_and_grads for the mlp and deconv decoders")
    b.add_argument("--N", type=_positive_int, default=128)
    b.add_argument("--K", type=_positive_int, default=5)
    b.add_argument("--repeats", type=_positive_int, default=20)
    b.add_argument("--decode-chunk", type=_positive_int, default=None,
                   help="images per decoder pass (default: 64 for deconv, all for mlp)")
    parser.commands = {"train": t, "evaluate": e, "control": c, "table1": r, "main": q,
                       "spread": w, "bench": b}
    return parser


def _passed_on(train_parser, rest, parts=DEFAULT_PARTS):
    """The options table1 passes on to every `train` (rest, those it does not know itself),
    checked before any work as `train` parses them: exit 2 on one that train does not know
    either, or one that table1 sets for each model itself (a row of `parts` among them).
    -> (rest, the options given: their argparse names -> values, for `training_of`)."""
    dests = vars(train_parser.parse_args([]))
    unset = object()
    given, unknown = train_parser.parse_known_args(
        rest, namespace=argparse.Namespace(**{dest: unset for dest in dests}))
    if unknown:
        train_parser.error(f"unrecognized arguments: {' '.join(unknown)} (neither table1's "
                           "options nor train's)")
    options = {dest: value for dest, value in vars(given).items() if value is not unset}
    settings = {f.name for f in dataclasses.fields(TrainSettings)}
    set_by_rows = _row_options(parts)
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
        {**args.train_options, **row} for _, row in table1_rows(args.parts)]
    for options in asked:
        try:
            training_of(options)
        except ValueError as error:
            parser.error(str(error))


def main(argv=None):
    """The command line: `python mse2c.py [command] [options]`, argv without the program
    (default sys.argv[1:]; none: the main job). Every error is one line on stderr,
    "mse2c: error: ...", and a non-zero exit (EXIT_STATUS, which --help prints):
    2 when the command is wrong, found before any work: an unknown command or option, a
    value its option does not take (argparse), or one the model's settings refuse
    (Config, TrainSettings: `train --lr -1`, `table1 --sigma-w 0`); 1 when the work
    failed: a checkpoint that cannot be read, a `table1` model whose training failed,
    data that do not fit the model, a file that cannot be written."""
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
        if args.command == "train":
            command_train(args, argv)
        elif args.command == "evaluate":
            command_evaluate(args)
        elif args.command == "control":
            command_control(args)
        elif args.command == "table1":
            command_table1(args, argv)
        elif args.command == "main":
            command_main(args, argv)
        elif args.command == "spread":
            command_spread(args, argv)
        else:
            bench(args.N, args.K, args.repeats, decode_chunk=args.decode_chunk)
    except (ValueError, RuntimeError, OSError) as error:
        parser.exit(1, f"mse2c: error: {error}\n")
