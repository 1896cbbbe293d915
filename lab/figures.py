"""lab.figures: the figures of the main job and of Table 1, as PNG files.

matplotlib is imported when a figure is drawn, not when the module is: a `train` process
never draws one. Each function saves its figure to `path` and returns it, closed (its axes
and artists can still be read).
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

def _draw_losses(ax, evals, label, suffix=""):
    """Next state loss (solid) and state loss (dashed, the same colour) at every evaluation."""
    line, = ax.plot(evals["step"], evals["next_state_loss" + suffix], lw=1, label=label)
    ax.plot(evals["step"], evals["state_loss" + suffix], lw=1, ls="--", color=line.get_color())

def _figure_latent_maps(maps, path, columns=4):
    """One panel per method: the latent means of every valid position, coloured by x."""
    rows = -(-len(maps) // columns)
    fig, axes = _pyplot().subplots(rows, min(columns, len(maps)), squeeze=False,
                                   figsize=(2.6 * min(columns, len(maps)), 2.8 * rows))
    for ax in axes.flat[len(maps):]:
        ax.axis("off")
    for ax, (name, (pos, mu, quality)) in zip(axes.flat, maps.items()):
        _draw_map(ax, pos, mu, s=4, linewidths=0)
        ax.set_title(f"{name}\nunfolded {quality['unfolded']:.2f}, R² {quality['affine_r2']:.2f}",
                     fontsize=8)
        ax.set(xticks=[], yticks=[])
        ax.set_xlabel("z1", fontsize=7)
        ax.set_ylabel("z2", fontsize=7)
    fig.suptitle("Latent means of every valid position, coloured by the agent's x", fontsize=9)
    return _saved(fig, path, 100)

def curve_record(curves, points=100):
    """What the curves figure draws of a run: each term's per-step values averaged over
    windows of len // points steps. curves: name -> one value per step -> name ->
    {"step": the window's last step, "value": its mean}, lists."""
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
    fig, axes = _pyplot().subplots(1, len(LOSS_TERMS) + 1, figsize=(16, 3))
    for label, (record, evals) in curves.items():
        for ax, name in zip(axes, LOSS_TERMS):
            ax.plot(record[name]["step"], record[name]["value"], label=label, lw=1)
        if evals:
            _draw_losses(axes[-1], evals, label)
    for ax, name in zip(axes, LOSS_TERMS + ("test: state (--), next state (-)",)):
        ax.set(title=name, xlabel="step")
        ax.set_yscale("log")
    axes[0].set_ylabel("nats per sample (training batches)")
    axes[-1].legend(fontsize=6)
    return _saved(fig, path, 90)

def _figure_length(evals, path):
    """How the test metrics go as training lengthens: next state loss (solid) and state loss
    (dashed) under this project's protocol and the public code's, and the map's affine R²,
    at every evaluation. evals: label -> a run's evals (TrainState.evals)."""
    fig, axes = _pyplot().subplots(1, 3, figsize=(15, 4.4))
    for label, e in evals.items():
        for ax, suffix in zip(axes, ("", "_public")):
            _draw_losses(ax, e, label, suffix)
        axes[2].plot(e["step"], e.get("affine_r2", [np.nan] * len(e["step"])), lw=1, label=label)
    axes[0].set(title="test: state (--), next state (-)", ylabel="nats per image")
    axes[1].set(title="the public code's protocol: state (--), next state (-)")
    axes[2].set(title="latent map: affine R²", ylim=(0.0, 1.0))
    for ax in axes[:2]:
        ax.set_ylim(top=min(30.0, ax.get_ylim()[1]))
    for ax in axes:
        ax.set_xlabel("step")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=8)
    return _saved(fig, path, 90, rect=(0, 0.12, 1, 1))

def _figure_jstep(table, path):
    """The j-step prediction loss, held and re-evaluated, one curve per method."""
    fig, axes = _pyplot().subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for name, entry in table.items():
        for ax, key in zip(axes, ("jstep_held", "jstep_reevaluated")):
            ax.plot(np.arange(1, len(entry[key]) + 1), entry[key], marker="o", ms=3, label=name)
    axes[0].set(title="A_t, B_t, o_t held at z_t (ms-E2C's rollout)", xlabel="steps ahead j",
                ylabel="test NLL of s_{t+j}, nats")
    axes[1].set(title="re-evaluated at each predicted mean (a controller's)",
                xlabel="steps ahead j")
    axes[1].legend(fontsize=7)
    return _saved(fig, path, 90)


CONTROL_PLANNERS = ("roadmap_plain", "roadmap")         # before and after, in the figure

def control_episodes(params, cfg, data, anywhere, tasks=3, seed=0):
    """What the control figure draws of a model: the tasks anywhere that the plain roadmap
    planner fails (the first `tasks` of those `anywhere` lists, or the first tasks if it
    fails none), run again with it and with the roadmap planner. anywhere: the "anywhere"
    part of a `control.analysis`, its tasks drawn from `seed`. -> {"shown": task indices,
    "goals": [[x, y]], planner: [{"path": agent positions, "latent": their encodings,
    "ends_in_goal"}]}, lists."""
    shown = (anywhere["roadmap_plain"]["failed"][:tasks]
             or list(range(min(tasks, len(anywhere["tasks"]["starts"])))))
    starts, goals = (np.array(anywhere["tasks"][k])[shown] for k in ("starts", "goals"))
    choices = planners(latent_roadmap(params, cfg, data.train.x))
    record = {"shown": [int(t) for t in shown], "goals": goals.tolist()}
    for planner in CONTROL_PLANNERS:
        settings, roadmap = choices[planner]
        record[planner] = []
        for task, start, goal in zip(shown, starts, goals):
            episode = control_episode(params, cfg, start, goal, episode_rng(seed, task),
                                      settings, roadmap)
            record[planner].append({"path": np.asarray(episode["path"]).tolist(),
                                    "latent": np.asarray(episode["latent"]).tolist(),
                                    "ends_in_goal": bool(episode["ends_in_goal"])})
    return record

def _figure_control(episodes, maps, path, methods=("E2C", "ms-E2C(5)")):
    """For a few methods (seed 0): the paths of `control_episodes` before (plain roadmap
    planner) and after (roadmap planner), on the world and on the latent map.
    episodes: name -> `control_episodes`; maps: name -> (pos, mu) of `latent_map`;
    methods: those drawn, of those in episodes; if none is, the first two there."""
    methods = [m for m in methods if m in episodes] or list(episodes)[:2]
    fig, axes = _pyplot().subplots(2, 2 * len(methods), figsize=(4.2 * 2 * len(methods), 8.2),
                                   squeeze=False)
    for m, name in enumerate(methods):
        pos, mu = (np.asarray(a) for a in maps[name])
        shown = episodes[name]["shown"]
        for p, planner in enumerate(CONTROL_PLANNERS):
            world, latent = axes[0, 2 * m + p], axes[1, 2 * m + p]
            planar.plot_world(world)
            _draw_map(latent, pos, mu, s=3, alpha=0.4)
            ended = 0
            for k, (goal, run) in enumerate(zip(episodes[name]["goals"], episodes[name][planner])):
                ended += run["ends_in_goal"]
                colour = f"C{k}"
                track, encoded = np.asarray(run["path"]), np.asarray(run["latent"])
                world.plot(track[:, 0] + 0.5, track[:, 1] + 0.5, "-o", ms=2, color=colour, lw=1.5)
                world.plot(goal[0] + 0.5, goal[1] + 0.5, "*", ms=14, color=colour, mec="k")
                latent.plot(encoded[:, 0], encoded[:, 1], "-o", ms=2, color=colour)
                goal_z = mu[np.flatnonzero((pos == goal).all(axis=1))[0]]
                latent.plot(goal_z[0], goal_z[1], "*", ms=14, color=colour, mec="k")
            title = "before:\niLQR's action as it is" if planner == "roadmap_plain" else \
                "after:\nwhole moves, no blocked move twice"
            world.set_title(f"{name}, roadmap + iLQR, {title}\n(tasks anywhere "
                            f"{', '.join(map(str, shown))}: {ended} of {len(shown)} end in the "
                            "goal)", fontsize=8)
            world.set(xlabel="x (pixels)", ylabel="y (pixels)")
            latent.set_title("the same paths on the latent map (the encoded images)", fontsize=8)
            latent.set(xlabel="$z_1$", ylabel="$z_2$")
    return _saved(fig, path, 80)

def predicted_frames(params, cfg, data, index=0, horizon=10):
    """What the predictions figure draws of a model: its reconstruction of s_0 of test
    trajectory `index` and its predicted frames j = 1..horizon (the held mean rollout,
    decoded), as pixel probabilities rounded to 1/255. A model whose rollout runs away
    (one that diverged) predicts frames that are not finite: drawn black, and counted.
    -> {"index", "shape", "frames": base64 of (J + 1, D) uint8, "not_finite": frames}."""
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
    fig, axes = _pyplot().subplots(1 + len(frames), J + 1, squeeze=False,
                                   figsize=(1.1 * (J + 1), 1.25 * (1 + len(frames))))
    rows = [("true", data.x[index, :J + 1])] + [(name, _frames(r)) for name, r in frames.items()]
    side = math.isqrt(data.x.shape[-1])
    for r, (name, frames) in enumerate(rows):
        for j in range(J + 1):
            ax = axes[r, j]
            ax.imshow(frames[j].reshape(side, side), cmap="gray", vmin=0, vmax=1)
            ax.set(xticks=[], yticks=[])
            if r == 0:
                ax.set_title(f"t+{j}", fontsize=7)
        axes[r, 0].set_ylabel(name, fontsize=7)
    return _saved(fig, path, 80)

def model_figure(params, cfg, data, path=None, index=0, title=None):
    """One model at a glance: its latent map (the paper's Fig 2: every valid position's mean,
    coloured by the agent's x, with the map's two measures) beside a test trajectory's true
    frames and its predicted ones (the held mean rollout from s_0, decoded). params, cfg: any
    model of Planar's world at Z = 2; data: a split (data.test). Saved to path if given.
    -> the figure (closed)."""
    mse2c._check_params(params, cfg)                 # one-line errors before any drawing
    mse2c._check_split("data", data, cfg)
    pos, mu = latent_map(params, cfg)
    quality = planar.map_quality(pos, mu)
    frames = _frames(predicted_frames(params, cfg, data, index, horizon=min(6, data.u.shape[1])))
    side = math.isqrt(cfg.x_dim)
    fig = _pyplot().figure(figsize=(10, 3.6))
    ax = fig.add_subplot(1, 2, 1)
    _draw_map(ax, pos, mu, s=5, linewidths=0)
    ax.set(xlabel="$z_1$", ylabel="$z_2$", title=(title or "latent map") + f": unfolded "
           f"{quality['unfolded']:.3f}, affine R² {quality['affine_r2']:.3f}")
    for j in range(len(frames)):
        for r, image in enumerate((data.x[index, j], frames[j])):
            cell = fig.add_subplot(4, 2 * len(frames), (2 * r + 1) * len(frames) + j + 1)
            cell.imshow(image.reshape(side, side), cmap="gray", vmin=0, vmax=1)
            cell.set(xticks=[], yticks=[])
            cell.set_title(("true" if r == 0 else "predicted") + f" t+{j}", fontsize=6)
    return _saved(fig, path, 90)
