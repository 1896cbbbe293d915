"""lab.figures: the figures of the main job and of Table 1 as PNG files, and what each draws
of a model (its record: docs/evaluation.md). Each figure is saved to `path` (if given) and
returned, closed (its axes and artists can still be read); matplotlib is imported when one
is drawn, not with the module: a `train` process never draws one.
"""

from __future__ import annotations

import base64
import math

import numpy as np

import mse2c
import planar
from control import control_episode, episode_rng, latent_roadmap, planners
from mse2c import LOSS_TERMS, decoder_forward, encode, latent_map, predict_means

def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend, imported when a figure is drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt

def _axes(rows, columns, figsize, titles=(), sharey=False, **labels):
    """A new figure of rows x columns panels, the first ones titled `titles`, every one set
    `labels` (Axes.set's keywords) -> (fig, axes (rows, columns))."""
    fig, axes = _pyplot().subplots(rows, columns, figsize=figsize, squeeze=False, sharey=sharey)
    for ax, title in zip(axes.flat, list(titles) + [""] * (axes.size - len(titles))):
        ax.set(title=title, **labels)
    return fig, axes

def _saved(fig, path, dpi, **layout):
    """fig laid out, saved to path (none: not saved) and closed -> fig."""
    fig.tight_layout(**layout)
    if path is not None:
        fig.savefig(path, dpi=dpi)
    _pyplot().close(fig)
    return fig

def _draw_map(ax, pos, mu, **style):
    """The latent means mu (P, 2) of the positions pos (P, 2), coloured by x, in true shape."""
    ax.scatter(mu[:, 0], mu[:, 1], c=planar.position_colours(pos), **style)
    ax.set_aspect("equal", adjustable="datalim")        # panels of one size, true shape

def _draw_frame(ax, image, title, fontsize=7):
    """A frame (D,) of pixel probabilities as a square image, 0 black to 1 white, titled."""
    side = math.isqrt(image.size)
    ax.imshow(image.reshape(side, side), cmap="gray", vmin=0, vmax=1)
    ax.set(xticks=[], yticks=[])
    ax.set_title(title, fontsize=fontsize)

LOSS_LINES = "state (--), next state (-)"               # as _draw_losses draws them

def _draw_losses(ax, evals, label, suffix=""):
    """Next state loss (solid) and state loss (dashed, the same colour) at every evaluation."""
    line, = ax.plot(evals["step"], evals["next_state_loss" + suffix], lw=1, label=label)
    ax.plot(evals["step"], evals["state_loss" + suffix], lw=1, ls="--", color=line.get_color())

def _figure_latent_maps(maps, path, columns=4):
    """One panel per method: the latent means of every valid position, coloured by x.
    maps: name -> (pos, mu, the map's `planar.map_quality`)."""
    columns = min(columns, len(maps))
    rows = -(-len(maps) // columns)
    fig, axes = _axes(rows, columns, (2.6 * columns, 2.8 * rows), xticks=[], yticks=[])
    for ax in axes.flat[len(maps):]:
        ax.axis("off")
    for ax, (name, (pos, mu, quality)) in zip(axes.flat, maps.items()):
        _draw_map(ax, pos, mu, s=4, linewidths=0)
        ax.set_title(f"{name}\nunfolded {quality['unfolded']:.2f}, R² {quality['affine_r2']:.2f}",
                     fontsize=8)
        ax.set_xlabel("z1", fontsize=7)
        ax.set_ylabel("z2", fontsize=7)
    fig.suptitle("Latent means of every valid position, coloured by the agent's x", fontsize=9)
    return _saved(fig, path, 100)

def curve_record(curves, points=100):
    """What the curves figure draws of a run: each term's values (curves: name -> one a step)
    averaged over windows of len // points steps -> name -> {"step": each window's last,
    "value": its mean}, lists."""
    record = {}
    for name in LOSS_TERMS:
        values = np.asarray(curves.get(name, []), dtype=np.float64)
        width = max(1, len(values) // points)
        smooth = values[:len(values) // width * width].reshape(-1, width).mean(axis=1)
        record[name] = {"step": (np.arange(len(smooth)) * width + width).tolist(),
                        "value": smooth.tolist()}
    return record

def _figure_curves(curves, path):
    """Training curves (each term, smoothed) and the test losses measured during training.
    curves: label -> (`curve_record` of the run, its evals)."""
    fig, (axes,) = _axes(1, len(LOSS_TERMS) + 1, (16, 3), LOSS_TERMS + (f"test: {LOSS_LINES}",),
                         xlabel="step", yscale="log")
    for label, (record, evals) in curves.items():
        for ax, name in zip(axes, LOSS_TERMS):
            ax.plot(record[name]["step"], record[name]["value"], label=label, lw=1)
        if evals:
            _draw_losses(axes[-1], evals, label)
    axes[0].set_ylabel("nats per sample (training batches)")
    axes[-1].legend(fontsize=6)
    return _saved(fig, path, 90)

def _figure_length(evals, path):
    """Both test losses under this project's protocol and the public code's, and the map's
    affine R², at every evaluation. evals: label -> a run's TrainState.evals."""
    titles = (f"test: {LOSS_LINES}", f"the public code's protocol: {LOSS_LINES}",
              "latent map: affine R²")
    fig, (axes,) = _axes(1, 3, (15, 4.4), titles, xlabel="step")
    for label, e in evals.items():
        for ax, suffix in zip(axes, ("", "_public")):
            _draw_losses(ax, e, label, suffix)
        axes[2].plot(e["step"], e.get("affine_r2", [np.nan] * len(e["step"])), lw=1, label=label)
    axes[0].set_ylabel("nats per image")
    axes[2].set_ylim(0.0, 1.0)
    for ax in axes[:2]:
        ax.set_ylim(top=min(30.0, ax.get_ylim()[1]))
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=8)
    return _saved(fig, path, 90, rect=(0, 0.12, 1, 1))

def _figure_jstep(table, path):
    """The j-step prediction loss, held and re-evaluated, one curve per method."""
    titles = ("A_t, B_t, o_t held at z_t (ms-E2C's rollout)",
              "re-evaluated at each predicted mean (a controller's)")
    fig, (axes,) = _axes(1, 2, (10, 3.6), titles, sharey=True, xlabel="steps ahead j")
    for name, entry in table.items():
        for ax, key in zip(axes, ("jstep_held", "jstep_reevaluated")):
            ax.plot(np.arange(1, len(entry[key]) + 1), entry[key], marker="o", ms=3, label=name)
    axes[0].set_ylabel("test NLL of s_{t+j}, nats")
    axes[1].legend(fontsize=7)
    return _saved(fig, path, 90)

# The planners the control figure draws, before and after, and what the second changes.
CONTROL_PLANNERS = {"roadmap_plain": "before:\niLQR's action as it is",
                    "roadmap": "after:\nwhole moves, no blocked move twice"}

def control_episodes(params, cfg, data, anywhere, tasks=3, seed=0):
    """What the control figure draws of a model: the first `tasks` tasks anywhere (of
    `anywhere`, a `control.analysis`'s, drawn from `seed`) that the plain roadmap planner
    fails, or the first tasks if it fails none, run again with each of CONTROL_PLANNERS.
    -> {"shown": task indices, "goals": [[x, y]], planner: [{"path": agent positions,
    "latent": their encodings, "ends_in_goal"}]}, lists."""
    shown = (anywhere["roadmap_plain"]["failed"][:tasks]
             or list(range(min(tasks, len(anywhere["tasks"]["starts"])))))
    starts, goals = (np.array(anywhere["tasks"][k])[shown] for k in ("starts", "goals"))
    choices = planners(latent_roadmap(params, cfg, data.train.x))
    record = {"shown": [int(t) for t in shown], "goals": goals.tolist()}
    for planner in CONTROL_PLANNERS:
        record[planner] = []
        for task, start, goal in zip(shown, starts, goals):
            run = control_episode(params, cfg, start, goal, episode_rng(seed, task),
                                  *choices[planner])
            record[planner].append({"path": np.asarray(run["path"]).tolist(),
                                    "latent": np.asarray(run["latent"]).tolist(),
                                    "ends_in_goal": bool(run["ends_in_goal"])})
    return record

def _figure_control(episodes, maps, path, methods=("E2C", "ms-E2C(5)")):
    """The paths of `control_episodes` before and after, on the world and on the latent map,
    of `methods` (those of them in episodes; if none is, its first two). episodes: name ->
    `control_episodes`; maps: name -> (pos, mu) of `latent_map`."""
    methods = [m for m in methods if m in episodes] or list(episodes)[:2]
    fig, axes = _axes(2, 2 * len(methods), (4.2 * 2 * len(methods), 8.2))
    for m, name in enumerate(methods):
        pos, mu = (np.asarray(a) for a in maps[name])
        shown = ", ".join(map(str, episodes[name]["shown"]))
        for p, (planner, when) in enumerate(CONTROL_PLANNERS.items()):
            world, latent = axes[:, 2 * m + p]
            planar.plot_world(world)
            _draw_map(latent, pos, mu, s=3, alpha=0.4)
            runs = episodes[name][planner]
            for k, (goal, run) in enumerate(zip(episodes[name]["goals"], runs)):
                track, goal_z = np.add(run["path"], 0.5), mu[(pos == goal).all(axis=1)][0]
                world.plot(track[:, 0], track[:, 1], "-o", ms=2, color=f"C{k}", lw=1.5)
                world.plot(goal[0] + 0.5, goal[1] + 0.5, "*", ms=14, color=f"C{k}", mec="k")
                latent.plot(*np.transpose(run["latent"]), "-o", ms=2, color=f"C{k}")
                latent.plot(*goal_z, "*", ms=14, color=f"C{k}", mec="k")
            ended = sum(run["ends_in_goal"] for run in runs)
            world.set(xlabel="x (pixels)", ylabel="y (pixels)")
            world.set_title(f"{name}, roadmap + iLQR, {when}\n(tasks anywhere {shown}: {ended} "
                            f"of {len(runs)} end in the goal)", fontsize=8)
            latent.set(xlabel="$z_1$", ylabel="$z_2$")
            latent.set_title("the same paths on the latent map (the encoded images)", fontsize=8)
    return _saved(fig, path, 80)

def predicted_frames(params, cfg, data, index=0, horizon=10):
    """What the predictions figure draws of a model: its reconstruction of s_0 of test
    trajectory `index` and its predicted frames j = 1..horizon (the held mean rollout,
    decoded), pixel probabilities rounded to 1/255; frames that are not finite (a rollout
    that runs away) black, and counted. -> {"index", "shape", "frames": base64 of
    (J + 1, D) uint8, "not_finite": frames}."""
    x, u = data.x[index:index + 1], data.u[index:index + 1, :horizon]
    with np.errstate(over="ignore", invalid="ignore"):
        mu = encode(params, cfg, x[0, :1])[0]
        z = np.concatenate([mu[:, None], predict_means(params, cfg, mu, u)], axis=1)[0]
        logits, _ = decoder_forward(params, cfg, z)
        p = 0.5 + 0.5 * np.tanh(0.5 * logits.astype(np.float64))              # sigmoid
    finite = np.all(np.isfinite(p), axis=1)
    pixels = np.round(255 * np.where(finite[:, None], p, 0.0)).astype(np.uint8)
    return {"index": index, "shape": list(pixels.shape),
            "frames": base64.b64encode(pixels.tobytes()).decode(),
            "not_finite": int(np.sum(~finite))}

def _frames(record):
    """The probabilities of a `predicted_frames` record: (J + 1, D) floats."""
    pixels = np.frombuffer(base64.b64decode(record["frames"]), dtype=np.uint8)
    return pixels.reshape(record["shape"]) / 255.0

def _figure_predictions(frames, data, path):
    """A test trajectory's true frames above each model's reconstruction of s_0 and its
    predicted frames. frames: name -> `predicted_frames` record (one trajectory for all)."""
    first = next(iter(frames.values()))
    index, J = first["index"], first["shape"][0] - 1
    rows = [("true", data.x[index, :J + 1])] + [(name, _frames(r)) for name, r in frames.items()]
    fig, axes = _axes(len(rows), J + 1, (1.1 * (J + 1), 1.25 * len(rows)))
    for r, (name, images) in enumerate(rows):
        for j, image in enumerate(images):
            _draw_frame(axes[r, j], image, f"t+{j}" if r == 0 else "")
        axes[r, 0].set_ylabel(name, fontsize=7)
    return _saved(fig, path, 80)

def model_figure(params, cfg, data, path=None, index=0, title=None):
    """One model at a glance (docs/teaching.md): its latent map, titled with its two
    measures, beside test trajectory `index`'s true and predicted frames, 6 ahead. params,
    cfg: a model of Planar's world at Z = 2; data: a split (data.test). -> the figure."""
    mse2c._check_params(params, cfg)                 # one-line errors before any drawing
    mse2c._check_split("data", data, cfg)
    pos, mu = latent_map(params, cfg)
    quality = planar.map_quality(pos, mu)
    frames = _frames(predicted_frames(params, cfg, data, index, horizon=min(6, data.u.shape[1])))
    fig, n = _pyplot().figure(figsize=(10, 3.6)), len(frames)
    ax = fig.add_subplot(1, 2, 1)
    _draw_map(ax, pos, mu, s=5, linewidths=0)
    ax.set(xlabel="$z_1$", ylabel="$z_2$", title=(title or "latent map") + f": unfolded "
           f"{quality['unfolded']:.3f}, affine R² {quality['affine_r2']:.3f}")
    for j in range(n):                               # true above predicted, right half
        for r, (what, image) in enumerate((("true", data.x[index, j]), ("predicted", frames[j]))):
            _draw_frame(fig.add_subplot(4, 2 * n, (2 * r + 1) * n + j + 1), image,
                        f"{what} t+{j}", fontsize=6)
    return _saved(fig, path, 90)
