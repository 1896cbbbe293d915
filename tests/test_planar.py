"""Tests of planar.py: the world, the sampler, the data cache and the pictures.

The world is checked against a pixel-level reference built here from the constants
alone (sets of pixel coordinates and brute-force distances), not from planar's masks.
"""

import functools
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: must precede any pyplot import

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings, strategies as st  # noqa: E402
from scipy import stats  # noqa: E402

import planar  # noqa: E402

S = 40
E2C_CENTRES = ((20.5, 5.5), (20.5, 12.5), (20.5, 27.5), (20.5, 35.5), (10.5, 20.5), (30.5, 20.5))
VALID_COUNT = 1010


# ---------------------------------------------------------------------------
# Independent pixel-level reference
# ---------------------------------------------------------------------------

def disc_pixels(cx, cy, radius):
    """(P, 2) array of (row, col) of the pixels, on a grid wider than the image, whose
    centres (col + 0.5, row + 0.5) lie within `radius` of (cx, cy)."""
    grid = np.arange(-10, S + 10)
    rows, cols = np.meshgrid(grid, grid, indexing="ij")
    keep = (cols + 0.5 - cx) ** 2 + (rows + 0.5 - cy) ** 2 <= radius ** 2
    return np.stack([rows[keep], cols[keep]], axis=-1)


def read_only(array):
    array.flags.writeable = False
    return array


@functools.cache
def agent_pixels(x, y):
    """Cached (each test asks for the same few thousand): read-only."""
    return read_only(disc_pixels(x + 0.5, y + 0.5, planar.AGENT_RADIUS))


@functools.cache
def obstacle_pixels():
    """One (P, 2) (row, col) array per obstacle."""
    return tuple(read_only(disc_pixels(cx, cy, planar.OBSTACLE_RADIUS)) for cx, cy in E2C_CENTRES)


@functools.cache
def obstacle_mask():
    mask = np.zeros((S, S), bool)
    for pix in obstacle_pixels():
        mask[pix[:, 0], pix[:, 1]] = True
    return read_only(mask)


def reference_image(x, y):
    """(S, S) float64: the obstacles and the agent at (x, y), from the pixel sets above."""
    image = obstacle_mask().astype(np.float64)
    pix = agent_pixels(x, y)
    image[pix[:, 0], pix[:, 1]] = 1.0
    return image


def touches(agent, obstacle):
    """Whether a pixel of `agent` equals or is one of the 8 neighbours of a pixel of `obstacle`."""
    chebyshev = np.abs(agent[:, None, :] - obstacle[None, :, :]).max(axis=-1)
    return bool((chebyshev <= 1).any())


def inside(agent):
    return bool(((agent >= 0) & (agent < S)).all())


@functools.cache
def reference_valid():
    """(S, S) bool indexed [y, x]: validity decided pixel by pixel."""
    valid = np.zeros((S, S), bool)
    for y in range(S):
        for x in range(S):
            agent = agent_pixels(x, y)
            valid[y, x] = inside(agent) and not any(touches(agent, o) for o in obstacle_pixels())
    return valid


def reference_is_valid(x, y):
    return 0 <= x < S and 0 <= y < S and bool(reference_valid()[y, x])


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


# ---------------------------------------------------------------------------
# The world: constants and rendering
# ---------------------------------------------------------------------------

def test_world_constants_are_the_e2c_planar_world():
    assert planar.IMAGE_SIZE == S and planar.PIXELS == S * S
    assert planar.OBSTACLE_CENTRES == E2C_CENTRES
    assert planar.OBSTACLE_RADIUS == 2.5
    assert planar.ACTION_BOUND == 3.0


def test_render_is_binary_40x40_and_contains_every_obstacle():
    images = planar.render(planar.valid_positions())
    assert images.shape == (VALID_COUNT, S, S) and images.dtype == np.float64
    assert set(np.unique(images)) == {0.0, 1.0}
    for pix in obstacle_pixels():
        assert len(pix) == 21
        assert (images[:, pix[:, 0], pix[:, 1]] == 1.0).all()


def test_agent_is_the_same_nine_pixel_disc_at_every_valid_position():
    pos = planar.valid_positions()
    images = planar.render(pos)
    agent_only = images - obstacle_mask()
    assert (agent_only.reshape(len(pos), -1).sum(axis=1) == 9).all()
    for (x, y), image in zip(pos.tolist(), images):
        np.testing.assert_array_equal(image, reference_image(x, y))


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_render_of_a_batch_equals_per_position_renders(data):
    shape = data.draw(st.tuples(st.integers(1, 4), st.integers(1, 3)))
    index = data.draw(st.lists(st.integers(0, VALID_COUNT - 1), min_size=shape[0] * shape[1],
                               max_size=shape[0] * shape[1]))
    pos = planar.valid_positions()[index].reshape(*shape, 2)
    batch = planar.render(pos, dtype=np.float32)
    assert batch.shape == (*shape, S, S) and batch.dtype == np.float32
    for i in np.ndindex(shape):
        np.testing.assert_array_equal(batch[i], planar.render(pos[i]))


def test_render_draws_overlaps_but_rejects_agents_outside_the_image():
    # Touching positions are drawable (the image is the union); (20, 5) is an obstacle centre.
    assert planar.render(np.array([20, 5])).sum() == obstacle_mask().sum()
    for bad in ([0, 5], [5, 39], [-3, 10]):
        with pytest.raises(ValueError, match="pos must keep the agent inside"):
            planar.render(np.array(bad))
    with pytest.raises(ValueError, match="integer array"):
        planar.render(np.array([5.0, 5.0]))


# ---------------------------------------------------------------------------
# Validity
# ---------------------------------------------------------------------------

def test_the_1010_valid_positions_are_the_reference_ones_in_row_major_order():
    pos = planar.valid_positions()
    assert pos.shape == (VALID_COUNT, 2) and pos.dtype == np.int64
    flat = pos[:, 1] * S + pos[:, 0]
    assert (np.diff(flat) > 0).all()      # strictly increasing: row-major and no repeats
    # The reference decides validity pixel by pixel; argwhere lists (y, x) row-major.
    np.testing.assert_array_equal(pos, np.argwhere(reference_valid())[:, ::-1])


def test_validity_equals_an_independent_pixel_level_touch_test():
    ys, xs = np.mgrid[-2:S + 2, -2:S + 2]
    pos = np.stack([xs, ys], axis=-1)
    expected = np.vectorize(reference_is_valid)(xs, ys)
    np.testing.assert_array_equal(planar.is_valid(pos), expected)
    assert expected.sum() == VALID_COUNT


def test_no_valid_agent_shares_or_neighbours_an_obstacle_pixel():
    for x, y in planar.valid_positions():
        agent = np.zeros((S, S), bool)
        pix = agent_pixels(x, y)
        agent[pix[:, 0], pix[:, 1]] = True
        grown = agent.copy()  # agent pixels and their 8 neighbours
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                grown[max(dy, 0):S + min(dy, 0), max(dx, 0):S + min(dx, 0)] |= \
                    agent[max(-dy, 0):S + min(-dy, 0), max(-dx, 0):S + min(-dx, 0)]
        assert not (grown & obstacle_mask()).any(), (x, y)


@pytest.mark.parametrize("j", range(6))
def test_every_obstacle_blocks_the_positions_that_touch_it(j):
    obstacle = obstacle_pixels()[j]
    touching = [(x, y) for y in range(S) for x in range(S)
                if inside(agent_pixels(x, y)) and touches(agent_pixels(x, y), obstacle)]
    # 9x9 block of centres without its corners, less what the image border cuts off.
    assert 50 <= len(touching) <= 77
    assert not planar.is_valid(np.array(touching)).any()


def test_corner_contact_counts_as_touching():
    # Agent at (24, 15) reaches pixel (row 14, col 23), diagonal to obstacle 2's pixel
    # (row 13, col 22) and sharing no side with any obstacle pixel.
    obstacle = obstacle_pixels()[1]
    agent = agent_pixels(24, 15)
    sides = np.abs(agent[:, None] - obstacle[None]).sum(axis=-1)
    assert sides.min() == 2 and touches(agent, obstacle)
    assert not planar.is_valid(np.array([24, 15]))
    assert planar.is_valid(np.array([24, 16]))  # one row further: black in between


def test_border_positions_are_valid_exactly_when_the_agent_stays_inside():
    # The agent (extent +-1) may reach the border: x, y in 1..38; 0 and 39 are invalid.
    for x, y in [(1, 1), (38, 1), (1, 38), (38, 38), (1, 20), (38, 20)]:
        assert planar.is_valid(np.array([x, y])), (x, y)
    for x, y in [(0, 1), (1, 0), (39, 20), (20, 39), (0, 0), (-1, 5), (40, 5), (5, 100)]:
        assert not planar.is_valid(np.array([x, y])), (x, y)


def test_no_valid_move_passes_through_or_grazes_an_obstacle():
    pos = planar.valid_positions()
    moves = np.stack(np.meshgrid(np.arange(-3, 4), np.arange(-3, 4)), axis=-1).reshape(-1, 2)
    target = pos[:, None] + moves[None]                                   # (M, 49, 2)
    ok = np.vectorize(reference_is_valid)(target[..., 0], target[..., 1])
    a, b = pos[:, None] + 0.5, target + 0.5                               # centres
    closest = np.inf
    for c in np.asarray(E2C_CENTRES):
        ab = b - a
        t = np.clip(((c - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
        distance = np.linalg.norm(a + t[..., None] * ab - c, axis=-1)
        closest = min(closest, distance[ok].min())
    assert closest >= 4.9 > planar.OBSTACLE_RADIUS + planar.AGENT_RADIUS


# ---------------------------------------------------------------------------
# step
# ---------------------------------------------------------------------------

coordinates = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, VALID_COUNT - 1), coordinates, coordinates)
def test_step_moves_by_the_rounded_action_when_free_and_stays_when_blocked(i, ux, uy):
    pos = planar.valid_positions()[i]
    target = pos + np.rint([ux, uy]).astype(int)
    new, blocked = planar.step(pos, np.array([ux, uy]))
    if reference_is_valid(*target):
        assert not blocked and tuple(new) == tuple(target)
    else:
        assert blocked and tuple(new) == tuple(pos)


def test_step_is_blocked_by_obstacles_and_the_border():
    pos = np.array([[15, 12], [15, 12], [1, 1], [1, 1]])
    u = np.array([[1.0, 0.0], [-2.6, 0.4], [-1.0, 0.0], [0.0, 2.0]])
    new, blocked = planar.step(pos, u)
    # (16, 12) touches obstacle 2; (12, 12) and (1, 3) are free; (0, 1) leaves the image.
    np.testing.assert_array_equal(blocked, [True, False, True, False])
    np.testing.assert_array_equal(new, [[15, 12], [12, 12], [1, 1], [1, 3]])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, VALID_COUNT - 1), coordinates, coordinates),
                min_size=1, max_size=20))
def test_step_of_a_batch_equals_per_position_steps(rows):
    pos = planar.valid_positions()[[r[0] for r in rows]]
    u = np.array([r[1:] for r in rows])
    new, blocked = planar.step(pos, u)
    for p, a, n, b in zip(pos, u, new, blocked):
        n1, b1 = planar.step(p, a)
        assert tuple(n1) == tuple(n) and b1 == b


@pytest.mark.parametrize("u, what", [
    ([3.01, 0.0], "max |u|"), ([0.0, -3.5], "max |u|"), ([np.nan, 0.0], "non-finite"),
    ([np.inf, 0.0], "non-finite"), ([1.0], "got shape"), ([[1.0, 0.0]], "got shape"),
    (["a", "b"], "got dtype"), ([True, False], "got dtype"),
])
def test_step_rejects_bad_actions(u, what):
    with pytest.raises(ValueError, match=r"u must be .*shape \(2,\).*\[-3\.0, 3\.0\]") as err:
        planar.step(np.array([10, 10]), np.array(u))
    assert what in str(err.value)


def test_step_accepts_the_edges_of_the_action_box():
    new, blocked = planar.step(np.array([10, 10]), np.array([3.0, -3.0]))
    assert tuple(new) == (13, 7) and not blocked


@pytest.mark.parametrize("pos, what", [
    ([10.0, 10.0], "integer array"), ([10, 10, 10], "integer array"), ([20, 5], "valid positions"),
    ([0, 10], "valid positions"),
])
def test_step_rejects_bad_positions(pos, what):
    with pytest.raises(ValueError, match=what):
        planar.step(np.array(pos), np.zeros(np.shape(pos)))


# ---------------------------------------------------------------------------
# sample_trajectories
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_sample_trajectories_shapes_and_dtypes(dtype):
    x, u, pos = planar.sample_trajectories(50, 7, np.random.default_rng(0), dtype=dtype)
    assert x.shape == (50, 8, S * S) and x.dtype == dtype
    assert u.shape == (50, 7, 2) and u.dtype == dtype
    assert pos.shape == (50, 8, 2) and pos.dtype == np.int64


def test_sampled_moves_follow_the_rounded_actions_and_stay_valid():
    x, u, pos = planar.sample_trajectories(3000, 7, np.random.default_rng(1))
    assert (np.abs(u) <= 3.0).all()
    np.testing.assert_array_equal(np.diff(pos, axis=1), np.rint(u).astype(int))
    valid = reference_valid()
    assert valid[pos[..., 1], pos[..., 0]].all()
    new, blocked = planar.step(pos[:, :-1], u)
    assert not blocked.any()
    np.testing.assert_array_equal(new, pos[:, 1:])


def test_sampled_images_are_the_reference_images_of_their_positions_flattened_row_major():
    """Against images built here from pixel sets, not against planar.render, which the
    sampler calls."""
    x, _, pos = planar.sample_trajectories(200, 5, np.random.default_rng(2), dtype=np.float64)
    expected = np.array([[reference_image(px, py).reshape(S * S) for px, py in trajectory]
                         for trajectory in pos.tolist()])
    np.testing.assert_array_equal(x, expected)
    # Row-major: the agent's centre pixel (y, x) is entry y*S + x.
    assert (x[np.arange(200), 0, pos[:, 0, 1] * S + pos[:, 0, 0]] == 1.0).all()


def test_same_generator_state_gives_same_data_and_other_seeds_differ():
    before = np.random.get_state()[1].copy()
    a = planar.sample_trajectories(100, 4, np.random.default_rng(7))
    b = planar.sample_trajectories(100, 4, np.random.default_rng(7))
    c = planar.sample_trajectories(100, 4, np.random.default_rng(8))
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p, q)
    assert not np.array_equal(a[1], c[1]) and not np.array_equal(a[2], c[2])
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # global RNG untouched


def test_start_states_are_uniform_over_the_valid_positions():
    # Chi-square goodness of fit over the M cells, ~30 expected per cell. Threshold:
    # p > 1e-4. A plausible biased sampler (uniform column, then uniform valid row in
    # it) drawn the same way must fail that threshold, so the check has power.
    n, threshold = 30_000, 1e-4
    valid = planar.valid_positions()
    index = {tuple(p): i for i, p in enumerate(valid.tolist())}
    _, _, pos = planar.sample_trajectories(n, 0, np.random.default_rng(3))
    counts = np.bincount([index[tuple(p)] for p in pos[:, 0].tolist()], minlength=len(valid))
    assert counts.min() >= 1                          # every valid position is reached
    assert stats.chisquare(counts).pvalue > threshold

    rng = np.random.default_rng(3)
    columns = np.unique(valid[:, 0])
    column = rng.choice(columns, size=n)
    biased = np.empty(n, int)
    for c in columns:
        rows = np.flatnonzero(valid[:, 0] == c)
        biased[column == c] = rng.choice(rows, size=np.count_nonzero(column == c))
    assert stats.chisquare(np.bincount(biased, minlength=len(valid))).pvalue < threshold


def test_actions_are_uniform_over_the_moves_that_stay_valid():
    # From (1, y), 4 <= y <= 35, exactly the moves with dx >= 0 are valid, so an accepted
    # u_x is uniform on [-0.5, 3] and u_y on [-3, 3]. Clipping or reflecting invalid
    # actions instead of redrawing them would pile mass near -0.5 and fail. KS p > 1e-4.
    for y in range(4, 36):
        for dy in range(-3, 4):
            ok = [reference_is_valid(1 + dx, y + dy) for dx in range(-3, 4)]
            assert ok == [False] * 3 + [True] * 4
    _, u, pos = planar.sample_trajectories(20_000, 1, np.random.default_rng(4))
    wall = (pos[:, 0, 0] == 1) & (pos[:, 0, 1] >= 4) & (pos[:, 0, 1] <= 35)
    assert wall.sum() > 500
    assert stats.kstest(u[wall, 0, 0], stats.uniform(-0.5, 3.5).cdf).pvalue > 1e-4
    assert stats.kstest(u[wall, 0, 1], stats.uniform(-3.0, 6.0).cdf).pvalue > 1e-4


def test_sampler_raises_a_clear_error_when_it_runs_out_of_tries():
    with pytest.raises(RuntimeError, match=r"found no valid move at step 0 in 1 tries"):
        planar.sample_trajectories(5000, 1, np.random.default_rng(5), max_tries=1)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(rng=np.random.RandomState(0)), ValueError, "rng: expected a numpy.random.Generator"),
    (dict(rng=0), ValueError, "rng: expected a numpy.random.Generator"),
    (dict(dtype=np.int64), ValueError, "floating dtype"),
    (dict(n=0), ValueError, "n must be an integer >= 1"),
    (dict(K=-1), ValueError, "K must be an integer >= 0"),
    (dict(n=2.0), ValueError, "n must be an integer"),
])
def test_sample_trajectories_rejects_bad_arguments(kwargs, error, match):
    args = dict(n=4, K=2, rng=np.random.default_rng(0)) | kwargs
    with pytest.raises(error, match=match):
        planar.sample_trajectories(**args)


# ---------------------------------------------------------------------------
# The data set cache
# ---------------------------------------------------------------------------

def cache_files(directory):
    return sorted(Path(directory).iterdir())


@pytest.fixture
def sampler_calls(monkeypatch):
    """Count calls to planar.sample_trajectories (made by load_dataset)."""
    calls = []
    real = planar.sample_trajectories

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(planar, "sample_trajectories", counting)
    return calls


def assert_same_dataset(a, b):
    for split in ("train", "test"):
        for name in ("x", "u", "pos"):
            p, q = getattr(getattr(a, split), name), getattr(getattr(b, split), name)
            assert p.dtype == q.dtype
            np.testing.assert_array_equal(p, q)


def test_load_dataset_splits_75_25_the_sampled_trajectories(tmp_path):
    data = planar.load_dataset(40, 3, 11, cache_dir=tmp_path)
    x, u, pos = planar.sample_trajectories(40, 3, np.random.default_rng(11))
    assert len(data.train.x) == 30 and len(data.test.x) == 10
    np.testing.assert_array_equal(np.concatenate([data.train.x, data.test.x]), x)
    np.testing.assert_array_equal(np.concatenate([data.train.u, data.test.u]), u)
    np.testing.assert_array_equal(np.concatenate([data.train.pos, data.test.pos]), pos)


def test_second_load_reads_the_cache_instead_of_sampling(tmp_path, monkeypatch):
    first = planar.load_dataset(40, 3, 11, cache_dir=tmp_path)
    (path,) = cache_files(tmp_path)
    assert path.suffix == ".npz"
    mtime = path.stat().st_mtime_ns

    def refuse(*args, **kwargs):
        raise AssertionError("sampled although a valid cache exists")

    monkeypatch.setattr(planar, "sample_trajectories", refuse)
    second = planar.load_dataset(40, 3, 11, cache_dir=tmp_path)
    assert_same_dataset(first, second)
    assert path.stat().st_mtime_ns == mtime


@pytest.mark.parametrize("change", [dict(n=41), dict(K=4), dict(seed=12),
                                    dict(test_fraction=0.5), dict(dtype=np.float64)])
def test_a_different_key_resamples_into_its_own_file(tmp_path, sampler_calls, change):
    args = dict(n=40, K=3, seed=11, cache_dir=tmp_path)
    planar.load_dataset(**args)
    (original,) = cache_files(tmp_path)
    mtime = original.stat().st_mtime_ns
    planar.load_dataset(**(args | change))
    assert len(sampler_calls) == 2
    assert len(cache_files(tmp_path)) == 2 and original.stat().st_mtime_ns == mtime


def test_a_file_whose_stored_key_differs_is_not_trusted(tmp_path, sampler_calls):
    planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    (path,) = cache_files(tmp_path)
    # Put seed 1's file where seed 2's cache belongs: the name matches, the key inside does not.
    forged = path.with_name(path.name.replace("seed1", "seed2"))
    path.rename(forged)
    with pytest.warns(UserWarning, match="ignoring data cache .* it holds"):
        data = planar.load_dataset(40, 3, 2, cache_dir=tmp_path)
    assert len(sampler_calls) == 2
    assert_same_dataset(data, planar.load_dataset(40, 3, 2, cache_dir=tmp_path / "fresh"))
    planar.load_dataset(40, 3, 2, cache_dir=tmp_path)   # now repaired: read without sampling
    assert len(sampler_calls) == 3


def test_a_file_whose_arrays_were_tampered_with_is_not_trusted(tmp_path, sampler_calls):
    expected = planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    (path,) = cache_files(tmp_path)
    with np.load(path) as f:
        key, u, pos = f["key"], f["u"], f["pos"]
    pos = pos.copy()
    pos[0, 0] += 1                                      # breaks pos[0, 1] - pos[0, 0] == rint(u)
    np.savez(path, key=key, u=u, pos=pos)
    with pytest.warns(UserWarning, match="do not match its key"):
        data = planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    assert len(sampler_calls) == 2
    assert_same_dataset(data, expected)


def test_an_unreadable_file_is_resampled(tmp_path, sampler_calls):
    expected = planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    (path,) = cache_files(tmp_path)
    path.write_bytes(b"not a zip file")
    with pytest.warns(UserWarning, match="unreadable"):
        data = planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    assert len(sampler_calls) == 2
    assert_same_dataset(data, expected)


def test_a_failed_write_leaves_neither_a_cache_nor_a_temporary_file(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", fail)
    with pytest.raises(OSError, match="disk full"):
        planar.load_dataset(40, 3, 1, cache_dir=tmp_path)
    assert cache_files(tmp_path) == []


def test_the_default_cache_dir_is_data_beside_planar_wherever_the_caller_runs(tmp_path, monkeypatch):
    """planar.DATA_DIR (data/ beside planar.py), read when called: a notebook in another
    folder reads the same cache."""
    assert planar.DATA_DIR == Path(planar.__file__).resolve().parent / "data"
    monkeypatch.setattr(planar, "DATA_DIR", tmp_path / "beside")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    planar.load_dataset(8, 2, 0)
    (path,) = cache_files(tmp_path / "beside")
    assert path.name.startswith("planar_n8_K2_seed0_") and path.suffix == ".npz"
    assert os.listdir(tmp_path / "elsewhere") == []


def test_a_cached_dataset_comes_back_in_the_requested_dtype(tmp_path):
    data = planar.load_dataset(40, 3, 1, cache_dir=tmp_path, dtype=np.float64)
    again = planar.load_dataset(40, 3, 1, cache_dir=tmp_path, dtype=np.float64)
    assert again.train.x.dtype == np.float64 and again.test.u.dtype == np.float64
    assert_same_dataset(data, again)


@pytest.mark.parametrize("test_fraction", [0.0, 1.0, -0.1, 0.001, "0.25", True])
def test_load_dataset_rejects_test_fractions_that_empty_a_split(tmp_path, test_fraction):
    with pytest.raises(ValueError, match="test_fraction"):
        planar.load_dataset(40, 3, 1, cache_dir=tmp_path, test_fraction=test_fraction)


# ---------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------

def test_position_colours_run_from_blue_on_the_left_to_red_on_the_right():
    pos = planar.valid_positions()
    rgba = planar.position_colours(pos)
    assert rgba.shape == (VALID_COUNT, 4)
    left, right = rgba[pos[:, 0] == pos[:, 0].min()], rgba[pos[:, 0] == pos[:, 0].max()]
    assert (left[:, 2] > left[:, 0] + 0.3).all() and (right[:, 0] > right[:, 2] + 0.3).all()
    middle = (pos[:, 0].min() + pos[:, 0].max()) / 2
    np.testing.assert_array_equal(rgba[:, 0] > rgba[:, 2], pos[:, 0] > middle)  # blue | red halves
    assert len(np.unique(rgba, axis=0)) == len(np.unique(pos[:, 0]))           # one colour per x
    same_x = planar.position_colours(np.array([[10, 1], [10, 38]]))
    np.testing.assert_array_equal(same_x[0], same_x[1])
    assert planar.position_colours(np.zeros((3, 5, 2), int)).shape == (3, 5, 4)


def test_plot_world_draws_the_obstacles_and_every_valid_position_in_its_colour():
    fig = planar.plot_world()
    (ax,) = fig.axes
    (image,) = ax.images
    np.testing.assert_array_equal(np.asarray(image.get_array()), obstacle_mask())
    (points,) = ax.collections
    pos = planar.valid_positions()
    np.testing.assert_allclose(points.get_offsets(), pos + 0.5)
    np.testing.assert_allclose(points.get_facecolors(), planar.position_colours(pos))


def test_plot_world_draws_into_a_given_axes():
    fig, axes = plt.subplots(1, 2)
    assert planar.plot_world(ax=axes[1]) is fig
    assert len(axes[1].collections) == 1 and len(axes[0].collections) == 0


def test_plot_trajectory_draws_each_frame_and_each_action_as_an_arrow():
    _, u, pos = planar.sample_trajectories(1, 4, np.random.default_rng(9), dtype=np.float64)
    fig = planar.plot_trajectory(pos[0], u[0])
    assert len(fig.axes) == 5
    for k, ax in enumerate(fig.axes):
        shown = np.asarray(ax.images[0].get_array())
        np.testing.assert_array_equal(shown, reference_image(*pos[0, k].tolist()))
        assert len(ax.patches) == (1 if k < 4 else 0)
        if k < 4:
            vertices = ax.patches[0].get_path().vertices
            tip = pos[0, k] + 0.5 + u[0, k]               # the arrow ends where u points
            assert np.linalg.norm(vertices - tip, axis=-1).min() < 1e-9


def test_plot_trajectory_shows_given_images_in_given_axes():
    _, u, pos = planar.sample_trajectories(1, 2, np.random.default_rng(9))
    fig, axes = plt.subplots(2, 3)
    frames = np.zeros((3, S * S))
    assert planar.plot_trajectory(pos[0], u[0], x=frames, axes=axes[1]) is fig
    assert all(len(ax.images) == 0 for ax in axes[0])
    assert all(np.asarray(ax.images[0].get_array()).max() == 0 for ax in axes[1])
    with pytest.raises(ValueError, match="axes must hold K\\+1 = 3"):
        planar.plot_trajectory(pos[0], u[0], axes=axes[0, :2])
    with pytest.raises(ValueError, match=r"x must have shape \(3, 1600\) or \(3, 40, 40\)"):
        planar.plot_trajectory(pos[0], u[0], x=np.zeros((2, S * S)))


def test_move_distances_are_the_lengths_of_the_shortest_paths():
    valid = planar.valid_positions()
    rng = np.random.default_rng(3)
    for start in valid[rng.integers(len(valid), size=3)]:
        hops = planar.move_distances(start)
        assert hops.shape == (len(valid),) and hops.min() == 0 and hops.max() > 8
        assert np.array_equal(valid[hops == 0], start[None])
        for goal in rng.integers(len(valid), size=4):
            assert hops[goal] == len(planar.shortest_path(start, valid[goal])) - 1
    with pytest.raises(ValueError, match="start must be one valid position"):
        planar.move_distances(np.array([20, 5]))


def test_position_index_and_move_graph_follow_valid_positions():
    valid = planar.valid_positions()
    np.testing.assert_array_equal(planar.position_index(valid), np.arange(len(valid)))
    assert (planar.position_index(np.array([[20, 5], [-1, 3], [40, 40]])) == -1).all()
    graph, moves = planar.move_graph(), planar.moves()
    assert graph.shape == (len(valid), 49) and moves.shape == (49, 2)
    i, j = np.nonzero(graph >= 0)
    np.testing.assert_array_equal(valid[graph[i, j]], valid[i] + moves[j])
    assert not planar.is_valid(valid[:, None] + moves[None])[graph < 0].any()
    assert not graph.flags.writeable and not moves.flags.writeable
