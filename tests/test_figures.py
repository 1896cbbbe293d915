"""The figures (lab/figures.py): what each draws, read back from its matplotlib objects, and
a PNG of the figure's size that is not blank."""

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

import control
import mse2c
import planar
from helpers import small_config
from lab import figures

matplotlib = pytest.importorskip("matplotlib")
from matplotlib.collections import PathCollection  # noqa: E402
from matplotlib.image import AxesImage, imread  # noqa: E402


def assert_drawn(fig, path):
    """The PNG at path is the figure, in its proportions and at least 300 pixels wide,
    with ink on at least 1 % of it."""
    pixels = imread(path)[..., :3]
    width, height = fig.get_size_inches()
    assert pixels.shape[1] >= 300
    assert pixels.shape[1] / pixels.shape[0] == pytest.approx(width / height, rel=0.01)
    assert np.mean(np.any(pixels < 0.9, axis=-1)) > 0.01


def grid(n=10):
    x, y = np.meshgrid(np.arange(n), np.arange(n))
    return np.column_stack([x.ravel(), y.ravel()])


def test_latent_maps_draw_each_methods_means_in_a_panel_of_its_own(tmp_path):
    pos = grid()
    maps = {f"method {i}": (pos, pos @ np.array([[1.0, 0.2 * i], [0.0, 1.0]]) + i,
                            {"unfolded": 1.0 - 0.1 * i, "affine_r2": 0.5 + 0.1 * i})
            for i in range(5)}
    fig = figures._figure_latent_maps(maps, tmp_path / "maps.png", columns=4)
    assert len(fig.axes) == 8                                   # 2 rows of 4
    shown = [ax for ax in fig.axes if ax.axison]
    assert len(shown) == 5
    for ax, (name, (p, mu, quality)) in zip(shown, maps.items()):
        assert ax.get_title() == (f"{name}\nunfolded {quality['unfolded']:.2f}, "
                                  f"R² {quality['affine_r2']:.2f}")
        (points,) = [c for c in ax.collections if isinstance(c, PathCollection)]
        np.testing.assert_array_equal(points.get_offsets(), mu)
        np.testing.assert_allclose(points.get_facecolors()[:, :3],
                                   planar.position_colours(p)[:, :3], atol=1e-6)
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("z1", "z2")
    assert fig._suptitle.get_text().startswith("Latent means of every valid position")
    assert_drawn(fig, tmp_path / "maps.png")


def test_curves_draw_each_term_smoothed_and_the_test_losses(tmp_path):
    names = mse2c.LOSS_TERMS                 # the loss's terms, as mse2c names them
    assert names == ("reconstruction", "prediction", "kl_prior", "consistency", "stability")
    rng = np.random.default_rng(0)
    runs = {label: ({name: list(1 + rng.random(250)) for name in names},
                    {"step": [50, 100, 150], "state_loss": [9.0, 8.0, 7.0],
                     "next_state_loss": [12.0, 10.0, 9.0]})
            for label in ("E2C", "ms-E2C(5)")}
    curves = {label: (figures.curve_record(every_step), evals)
              for label, (every_step, evals) in runs.items()}
    fig = figures._figure_curves(curves, tmp_path / "curves.png")
    assert [ax.get_title() for ax in fig.axes] == list(names) + ["test: state (--), next state (-)"]
    assert all(ax.get_yscale() == "log" for ax in fig.axes)
    for ax, name in zip(fig.axes, names):
        assert [line.get_label() for line in ax.get_lines()] == list(curves)
        for line, (train_curves, _) in zip(ax.get_lines(), runs.values()):
            expected = np.reshape(train_curves[name], (125, 2)).mean(axis=1)   # width 250 // 100
            np.testing.assert_allclose(line.get_ydata(), expected)
            np.testing.assert_array_equal(line.get_xdata(), np.arange(125) * 2 + 2)
    tests = fig.axes[-1].get_lines()
    assert len(tests) == 4
    for (solid, dashed), (_, evals) in zip(zip(tests[::2], tests[1::2]), curves.values()):
        assert list(solid.get_ydata()) == evals["next_state_loss"] and solid.get_linestyle() == "-"
        assert list(dashed.get_ydata()) == evals["state_loss"] and dashed.get_linestyle() == "--"
        assert solid.get_color() == dashed.get_color()
    assert fig.axes[0].get_ylabel() == "nats per sample (training batches)"
    assert_drawn(fig, tmp_path / "curves.png")


def test_jstep_draws_a_curve_per_method_held_and_reevaluated(tmp_path):
    table = {"E2C": {"jstep_held": [5.0, 7.0, 9.0], "jstep_reevaluated": [5.0, 6.0, 6.5]},
             "ms-E2C(5)": {"jstep_held": [4.0, 4.5, 5.0], "jstep_reevaluated": [4.0, 4.2, 4.4]}}
    fig = figures._figure_jstep(table, tmp_path / "jstep.png")
    assert len(fig.axes) == 2
    for ax, key in zip(fig.axes, ("jstep_held", "jstep_reevaluated")):
        assert [line.get_label() for line in ax.get_lines()] == list(table)
        for line, entry in zip(ax.get_lines(), table.values()):
            assert list(line.get_xdata()) == [1, 2, 3] and list(line.get_ydata()) == entry[key]
        assert ax.get_xlabel() == "steps ahead j"
    assert fig.axes[0].get_ylabel() == "test NLL of s_{t+j}, nats"
    assert [t.get_text() for t in fig.axes[1].get_legend().get_texts()] == list(table)
    assert_drawn(fig, tmp_path / "jstep.png")


def test_predictions_draw_the_true_frames_above_each_models_decoded_rollout(tmp_path):
    """Row 0: the test trajectory's frames s_0..s_J; row m: model m's decoded reconstruction
    of s_0, then its held mean rollout decoded, as probabilities."""
    cfg = small_config(K=1, dtype="float64")
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    data = SimpleNamespace(x=(rng.random((3, 6, 16)) < 0.3).astype(float),
                           u=rng.uniform(-1, 1, (3, 5, 2)))
    record = figures.predicted_frames(params, cfg, data, index=1, horizon=4)
    fig = figures._figure_predictions({"small": record}, data, tmp_path / "p.png")
    axes = np.reshape(fig.axes, (2, 5))
    for j in range(5):
        (true,) = axes[0, j].get_images()
        np.testing.assert_array_equal(true.get_array(), data.x[1, j].reshape(4, 4))
        assert axes[0, j].get_title() == f"t+{j}"
    mu = mse2c.encode(params, cfg, data.x[1, :1])[0]
    z = mu
    for j in range(5):
        if j:
            A, B, o, _ = mse2c.transition_forward(params, cfg, mu)      # held at z_0
            z = np.einsum("nij,nj->ni", A, z) + B[0] @ data.u[1, j - 1] + o
        logits = mse2c.decoder_forward(params, cfg, z)[0][0]
        (image,) = axes[1, j].get_images()
        np.testing.assert_allclose(image.get_array(), (1 / (1 + np.exp(-logits))).reshape(4, 4),
                                   atol=0.5 / 255 + 1e-12)             # rounded to 1/255
    assert axes[1, 0].get_ylabel() == "small" and axes[0, 0].get_ylabel() == "true"
    assert all(isinstance(a, AxesImage) for ax in fig.axes for a in ax.get_images())
    assert_drawn(fig, tmp_path / "p.png")


def test_control_draws_the_failed_tasks_before_and_after_on_the_world_and_the_latent_map(
        tmp_path, monkeypatch):
    """The tasks the analysis lists as failed by the plain roadmap planner, run again with
    it and with the roadmap planner: with the exact model the encoded path is 0.15 times the
    world path, and the title counts the drawn paths that end within 2 pixels of the goal.
    Episodes of 12 steps (the protocol's 40 are tested in test_control.py)."""
    real = control.control_episode
    monkeypatch.setattr(figures, "control_episode", lambda *args: real(
        *args[:5], dataclasses.replace(args[5], steps=12), *args[6:]))
    params, cfg = control.exact_planar_model()
    walks = planar.sample_trajectories(300, 10, np.random.default_rng(0))[0]
    starts, goals = control.anywhere_tasks(3, np.random.default_rng(0))
    anywhere = {"tasks": {"starts": starts.tolist(), "goals": goals.tolist()},
                "roadmap_plain": {"failed": [2]}}
    episodes = figures.control_episodes(params, cfg, SimpleNamespace(
        train=SimpleNamespace(x=walks)), anywhere)
    assert json.loads(json.dumps(episodes)) == episodes                   # a record: JSON
    fig = figures._figure_control({"exact": episodes}, {"exact": mse2c.latent_map(params, cfg)},
                                  tmp_path / "c.png", methods=("exact", "absent"))
    axes = np.reshape(fig.axes, (2, 2))
    for p, when in enumerate(("before", "after")):
        world, latent = axes[0, p], axes[1, p]
        title = world.get_title()
        assert title.startswith(f"exact, roadmap + iLQR, {when}:\n")
        path_line, goal_star = world.get_lines()
        path = np.column_stack([path_line.get_xdata(), path_line.get_ydata()]) - 0.5
        assert path.shape == (13, 2) and np.array_equal(path[0], starts[2])
        assert np.abs(np.diff(path, axis=0)).max() <= 3
        np.testing.assert_array_equal(np.column_stack([goal_star.get_xdata(),
                                                       goal_star.get_ydata()])[0] - 0.5, goals[2])
        ended = int(np.linalg.norm(path[-1] - goals[2]) <= 2.0)
        assert title.endswith(f"(tasks anywhere 2: {ended} of 1 end in the goal)")
        encoded, goal_z = latent.get_lines()
        np.testing.assert_allclose(np.column_stack([encoded.get_xdata(), encoded.get_ydata()]),
                                   0.15 * path, atol=1e-9)
        np.testing.assert_allclose([goal_z.get_xdata()[0], goal_z.get_ydata()[0]], 0.15 * goals[2],
                                   atol=1e-9)
        (states,) = [c for c in latent.collections if isinstance(c, PathCollection)]
        np.testing.assert_allclose(states.get_offsets(), 0.15 * planar.valid_positions(), atol=1e-9)
    assert_drawn(fig, tmp_path / "c.png")
    assert math.isclose(fig.get_size_inches()[0], 4.2 * 2)
    # none of the default methods (E2C, ms-E2C(5)) among them, as in `table1 --parts mean`
    fig = figures._figure_control({"exact": episodes}, {"exact": mse2c.latent_map(params, cfg)},
                                  tmp_path / "d.png")
    assert [ax.get_title().split(",")[0] for ax in fig.axes[:2]] == ["exact", "exact"]


def test_a_models_figure_draws_its_map_beside_the_true_and_predicted_frames(tmp_path):
    """model_figure: the latent map of every valid position (its means, coloured by x, the
    map's two measures in the title), then test trajectory `index`'s true frames s_0..s_6
    above the model's reconstruction and predicted frames (`predicted_frames`, 6 ahead)."""
    params, cfg = control.exact_planar_model()
    data = planar.Trajectories(*planar.sample_trajectories(3, 8, np.random.default_rng(0)))
    fig = figures.model_figure(params, cfg, data, tmp_path / "model.png", index=1, title="exact")
    pos, mu = mse2c.latent_map(params, cfg)
    quality = planar.map_quality(pos, mu)
    ax, cells = fig.axes[0], fig.axes[1:]
    assert ax.get_title() == (f"exact: unfolded {quality['unfolded']:.3f}, affine R² "
                              f"{quality['affine_r2']:.3f}")
    (points,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    np.testing.assert_array_equal(points.get_offsets(), mu)
    np.testing.assert_allclose(points.get_facecolors()[:, :3], planar.position_colours(pos)[:, :3],
                               atol=1e-6)
    predicted = figures._frames(figures.predicted_frames(params, cfg, data, 1, horizon=6))
    assert len(cells) == 2 * 7 and len(predicted) == 7
    true = {c.get_title(): c.get_images()[0].get_array() for c in cells}
    for j in range(7):
        np.testing.assert_array_equal(true[f"true t+{j}"], data.x[1, j].reshape(40, 40))
        np.testing.assert_array_equal(true[f"predicted t+{j}"], predicted[j].reshape(40, 40))
    assert_drawn(fig, tmp_path / "model.png")
    untitled = figures.model_figure(params, cfg, data)               # no path: nothing written
    assert untitled.axes[0].get_title().startswith("latent map: unfolded ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.png"]
