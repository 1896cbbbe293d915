"""The Planar benchmark: the world, its data sets and its pictures.

Every result in the ms-E2C paper is measured on this system: a 40x40 black-and-white
image of a grid world with six white circular obstacles and a white disc for the agent
(paper, "Planar system"; docs/reference.md, "Planar"). The state is the agent's integer pixel
position, the action a 2-D displacement in [-3, 3]^2. This file holds the world
(`render`, `is_valid`, `valid_positions`, `step`), the data (`sample_trajectories`,
`load_dataset`), the oracle (`shortest_path`), the pictures (`position_colours`,
`plot_world`, `plot_trajectory`) and a latent map's score (`map_quality`).
It leaves out the model and training (mse2c.py) and control (control.py).

Symbols: N trajectories, K steps per trajectory, S = 40 image side, D = S*S = 1600
pixels, M = 1010 valid positions.

The world
---------
==================  ==========================================================  =============
name                value                                                       meaning
==================  ==========================================================  =============
IMAGE_SIZE          40                                                          S, image side
PIXELS              1600                                                        D = S*S
OBSTACLE_CENTRES    (20.5, 5.5) (20.5, 12.5) (20.5, 27.5) (20.5, 35.5)          (x, y) of the
                    (10.5, 20.5) (30.5, 20.5)                                   six obstacles
OBSTACLE_RADIUS     2.5                                                         obstacle discs
AGENT_RADIUS        1.5                                                         agent disc
ACTION_BOUND        3.0                                                         u in [-3, 3]^2
CACHE_VERSION       1                                                           data file format
==================  ==========================================================  =============

Coordinates. A position ``pos`` is an integer array (..., 2) holding (x, y): x is the
column (left to right), y is the row (top to bottom), so an image is indexed
``image[y, x]``. Pixel (row y, column x) covers [x, x+1) x [y, y+1) and has its centre at
(x + 0.5, y + 0.5). The agent at ``pos = (x, y)`` is centred on that pixel centre, and the
half-integer obstacle centres sit on pixel centres too: obstacle (20.5, 5.5) is centred
on pixel (row 5, column 20).

Drawing. A disc of radius r centred at c is drawn as the pixels whose centres lie within
distance r of c (distance <= r). An obstacle (r = 2.5) is 21 pixels, a 5x5 block without
its corners. The agent (r = 1.5) is the 3x3 block around its pixel: 9 pixels. Radius 1.5
was chosen because it makes the agent as large as the middle of the references' square
agents (2x2 to 4x4), which keeps the image signal comparable, while leaving 1010 free
positions (radius 2, a 13-pixel disc, would leave 788). At 40x40 a disc this small is
a near-square whatever its radius.

Validity. A position is valid when (a) every agent pixel lies inside the image (the agent
may reach the image border: x and y each run over 1..38) and (b) the agent does not touch
an obstacle. "Touch" is decided on pixels: the agent touches an obstacle when one of its
pixels is an obstacle pixel or one of that pixel's 8 neighbours (sharing a side or a
corner). So in every valid image the agent and each obstacle are separate 8-connected
white blobs with black between them, and a decoder can always tell them apart. Around
each obstacle this blocks a 9x9 block of agent centres without its 4 corners.

How this relates to the variants (docs/reference.md, "Planar"):

- Obstacles: the E2C / ms-E2C centres; PCC and PC3 move the second to (20.5, 13.5).
- Agent: the paper describes a white circle; the public implementations draw squares of
  2x2 to 4x4 pixels. Our disc of radius 1.5 rasterises to a 3x3 square.
- Collision: PCC forbids the agent's extent to touch an obstacle and has 1273 valid
  positions; the ms-E2C code only forbids the agent's centre within 0.5 of an obstacle
  centre, so its agent can overlap obstacles and its images can be ambiguous. Ours
  follows PCC, made exact on pixels and strict (corner contact counts): 1010 valid
  positions against PCC's 1273.
- Actions: all use u uniform in [-3, 3]^2; an invalid move leaves the agent in place
  (as in PCC). We round the action to the nearest integer move (``np.rint``, ties to
  even) and check only the destination; in this world that never lets the agent pass
  through or graze an obstacle: along every valid move the agent's centre stays at least
  4.9 from every obstacle centre, more than the 4.0 (= 2.5 + 1.5) at which the two
  discs would meet (tested).

Data. Images are flattened row-major: pixel (y, x) of the (S, S) image is entry y*S + x
of the D-vector, i.e. ``image.reshape(D)``.

Nothing runs at import; matplotlib is imported only inside the picture functions.
"""

import dataclasses
import functools
import json
import os
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

IMAGE_SIZE = 40
PIXELS = IMAGE_SIZE * IMAGE_SIZE
OBSTACLE_CENTRES = ((20.5, 5.5), (20.5, 12.5), (20.5, 27.5), (20.5, 35.5),
                    (10.5, 20.5), (30.5, 20.5))
OBSTACLE_RADIUS = 2.5
AGENT_RADIUS = 1.5
ACTION_BOUND = 3.0
CACHE_VERSION = 1
DATA_N, DATA_T, DATA_SEED = 4000, 10, 0     # the data set every command and table uses


# ---------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------

def _as_positions(pos, name="pos"):
    """Return `pos` as an int64 array (..., 2), or raise ValueError naming `name`."""
    arr = np.asarray(pos)
    if arr.dtype.kind not in "iu" or arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name} must be an integer array of shape (..., 2) holding (x, y); "
                         f"got dtype {arr.dtype} and shape {arr.shape}")
    return arr.astype(np.int64, copy=False)


def _as_actions(u, shape, dtype=np.float64):
    """Return `u` as a float array of exactly `shape`, finite and inside the action box."""
    arr = np.asarray(u)
    expected = (f"u must be a finite real array of shape {shape} with entries in "
                f"[{-ACTION_BOUND}, {ACTION_BOUND}]")
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{expected}; got dtype {arr.dtype}")
    if arr.shape != tuple(shape):
        raise ValueError(f"{expected}; got shape {arr.shape}")
    arr = arr.astype(dtype, copy=False)
    if not np.isfinite(arr).all():
        bad = np.count_nonzero(~np.isfinite(arr))
        raise ValueError(f"{expected}; got {bad} non-finite entries")
    if arr.size and np.abs(arr).max() > ACTION_BOUND:
        raise ValueError(f"{expected}; got max |u| = {np.abs(arr).max()}")
    return arr


def _check_count(value, name, minimum):
    """Raise ValueError unless `value` is an integer >= `minimum`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")


def _float_dtype(dtype):
    """Return np.dtype(dtype), or raise ValueError unless it is a floating type."""
    dt = np.dtype(dtype)
    if not np.issubdtype(dt, np.floating):
        raise ValueError(f"dtype must be a floating dtype (e.g. float32, float64); got {dt}")
    return dt


# ---------------------------------------------------------------------------
# The world
# ---------------------------------------------------------------------------

@functools.cache
def _agent_footprint():
    """(2k+1, 2k+1) bool, indexed [dy + k, dx + k]: the agent's pixels around its centre."""
    k = int(np.floor(AGENT_RADIUS))
    d = np.arange(-k, k + 1)
    footprint = d[:, None] ** 2 + d[None, :] ** 2 <= AGENT_RADIUS ** 2
    footprint.flags.writeable = False
    return footprint


@functools.cache
def _agent_offsets():
    """(P, 2) int64: the agent's pixel offsets (dx, dy) from its centre pixel (P = 9)."""
    k = _agent_footprint().shape[0] // 2
    dy, dx = np.nonzero(_agent_footprint())
    offsets = np.stack([dx - k, dy - k], axis=-1).astype(np.int64)
    offsets.flags.writeable = False
    return offsets


@functools.cache
def obstacle_image():
    """(S, S) bool, indexed [y, x], read-only: the obstacle pixels, the part of every
    image that does not move."""
    centre = np.arange(IMAGE_SIZE) + 0.5                         # pixel centres along an axis
    cx, cy = np.asarray(OBSTACLE_CENTRES).T[:, :, None, None]    # (6, 1, 1) each
    d2 = (centre[None, None, :] - cx) ** 2 + (centre[None, :, None] - cy) ** 2  # (6, S, S)
    image = (d2 <= OBSTACLE_RADIUS ** 2).any(axis=0)
    image.flags.writeable = False
    return image


@functools.cache
def _valid_mask():
    """(S, S) bool, indexed [y, x]: True where the agent centred on pixel (y, x) is valid."""
    # A white pixel on `touched` would be an obstacle pixel or one of its 8 neighbours.
    touched = sliding_window_view(np.pad(obstacle_image(), 1), (3, 3)).any(axis=(-2, -1))
    # Outside the image counts as forbidden, so agents crossing the border are invalid.
    footprint = _agent_footprint()
    k = footprint.shape[0] // 2
    forbidden = np.pad(touched, k, constant_values=True)
    windows = sliding_window_view(forbidden, footprint.shape)   # (S, S, 2k+1, 2k+1)
    valid = ~windows[..., footprint].any(axis=-1)
    valid.flags.writeable = False
    return valid


def _agent_inside(pos):
    """(...,) bool: every agent pixel of `pos` (int64 (..., 2)) lies inside the image."""
    lo = -_agent_offsets().min(axis=0)                  # (2,) smallest allowed (x, y)
    hi = IMAGE_SIZE - 1 - _agent_offsets().max(axis=0)  # (2,) largest allowed (x, y)
    return ((pos >= lo) & (pos <= hi)).all(axis=-1)


def is_valid(pos):
    """Whether each position is a valid agent state.

    Parameters
    ----------
    pos : int array (..., 2)
        Positions (x, y); any integers, including ones outside the image.

    Returns
    -------
    valid : bool array (...,)
        True where the agent lies fully inside the image and touches no obstacle
        (see the module docstring for the exact rule).
    """
    pos = _as_positions(pos)
    inside = (pos >= 0).all(axis=-1) & (pos < IMAGE_SIZE).all(axis=-1)
    safe = np.where(inside[..., None], pos, 0)   # any in-image index; masked out below
    return inside & _valid_mask()[safe[..., 1], safe[..., 0]]


def valid_positions():
    """Every valid position: the "all possible environment states" of the paper's Fig 2.

    Returns
    -------
    pos : int64 array (M, 2)
        The M = 1010 valid positions (x, y), in row-major order of the image: by y
        (top to bottom), then by x (left to right). A fresh copy on every call.
    """
    y, x = np.nonzero(_valid_mask())
    return np.stack([x, y], axis=-1).astype(np.int64)


def in_passage(pos):
    """Whether each valid position lies in a passage: within 5 pixels of the lines x = 20.5
    or y = 20.5 through the obstacles' centres, along which the walls between the four rooms
    run. That is the crossing at the centre, the gaps at the left and right edges and the
    strips beside the walls, 281 of the 1010 valid positions; the rest is the four rooms.

    Parameters
    ----------
    pos : int array (..., 2)
        Valid positions (x, y).

    Returns
    -------
    passage : bool array (...,)
    """
    pos = _as_positions(pos)
    if not is_valid(pos).all():
        raise ValueError("pos must hold valid positions (see is_valid)")
    lines = np.array([OBSTACLE_CENTRES[0][0], OBSTACLE_CENTRES[4][1]])  # x of the vertical
    return (np.abs(pos + 0.5 - lines) <= 5).any(axis=-1)     # wall, y of the horizontal one;
                                                             # position p's centre is p + 0.5


SIDES = (IMAGE_SIZE, IMAGE_SIZE // 2, IMAGE_SIZE // 4)    # the world's sides: 40, 20 and 10


def side_of(x_dim):
    """The side S of the images of D = S^2 pixels the world renders at (SIDES), or None."""
    return next((side for side in SIDES if side * side == x_dim), None)


def render(pos, dtype=np.float64, side=IMAGE_SIZE):
    """Draw the image of the world with the agent at each position, at IMAGE_SIZE x IMAGE_SIZE
    or, for a smaller side of SIDES, that image averaged over side-filling square blocks (20:
    2 x 2 blocks, pixels in 0, 1/4, ..., 1): the same world, positions, moves and valid grid.

    Parameters
    ----------
    pos : int array (..., 2)
        Positions (x, y). The agent must lie fully inside the image (x, y in 1..38); it
        may touch or overlap an obstacle (the image is then the union of the two).
    dtype : floating dtype
        Dtype of the images.
    side : int in SIDES
        The images' side S.

    Returns
    -------
    image : array (..., S, S)
        At S = IMAGE_SIZE, 1.0 on obstacle and agent pixels, 0.0 elsewhere, indexed [..., y, x];
        at a smaller S, each pixel the mean of its block.
    """
    pos = _as_positions(pos)
    dtype = _float_dtype(dtype)
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES}, got {side!r}")
    inside = _agent_inside(pos)
    if not inside.all():
        lo, hi = -_agent_offsets().min(), IMAGE_SIZE - 1 - _agent_offsets().max()
        raise ValueError(f"pos must keep the agent inside the image (x, y in {lo}..{hi}); got "
                         f"{np.count_nonzero(~inside)} positions outside, "
                         f"e.g. {tuple(pos[~inside][0].tolist())}")
    flat = pos.reshape(-1, 2)                                                   # (N, 2)
    images = np.empty((len(flat), PIXELS), dtype)
    # Cast once: broadcasting a bool row into a float array converts it per element, ~10x slower.
    images[:] = obstacle_image().reshape(PIXELS).astype(dtype)
    offsets = _agent_offsets()                                                  # (P, 2)
    rows = flat[:, None, 1] + offsets[:, 1]                                    # (N, P)
    cols = flat[:, None, 0] + offsets[:, 0]                                    # (N, P)
    np.put_along_axis(images, rows * IMAGE_SIZE + cols, 1.0, axis=1)
    if side != IMAGE_SIZE:                                      # the mean of each block
        block = IMAGE_SIZE // side
        images = images.reshape(-1, side, block, side, block).mean(axis=(2, 4), dtype=dtype)
    return images.reshape(*pos.shape[:-1], side, side)


def step(pos, u):
    """Apply actions: move to ``pos + rint(u)`` when that position is valid, else stay.

    Parameters
    ----------
    pos : int array (..., 2)
        Valid positions (x, y).
    u : float array (..., 2), same shape as `pos`
        Actions, finite, in [-3, 3]^2. Rounded with ``np.rint`` (ties to even).

    Returns
    -------
    new_pos : int64 array (..., 2)
        The positions after the move.
    blocked : bool array (...,)
        True where the destination was invalid and the agent stayed.

    Raises
    ------
    ValueError
        If `pos` is not integer, not of shape (..., 2) or not valid, or if `u` has the
        wrong shape, a non-finite entry or an entry outside [-3, 3].
    """
    pos = _as_positions(pos)
    invalid = ~is_valid(pos)
    if invalid.any():
        raise ValueError(f"pos must hold valid positions (see is_valid); got "
                         f"{np.count_nonzero(invalid)} invalid, "
                         f"e.g. {tuple(pos[invalid][0].tolist())}")
    u = _as_actions(u, pos.shape)
    target = pos + np.rint(u).astype(np.int64)
    blocked = ~is_valid(target)
    return np.where(blocked[..., None], pos, target), blocked


# ---------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------

def sample_trajectories(n, K, rng, dtype=np.float32, max_tries=1000):
    """Sample random sub-trajectories of K valid, unblocked moves.

    Start states are uniform over `valid_positions()`. Each action is uniform in
    [-3, 3]^2 conditioned on its rounded move landing on a valid position: it is drawn,
    and redrawn only for the trajectories whose move was invalid (rejection sampling,
    vectorised over the batch). The zero move is always valid, so every position accepts
    a draw with probability >= 1/36 (>= 0.27 in this world).

    Parameters
    ----------
    n : int >= 1
        Number of trajectories N.
    K : int >= 0
        Number of actions per trajectory.
    rng : numpy.random.Generator
        The only source of randomness; the same state gives the same data.
    dtype : floating dtype
        Dtype of `x` and `u`. Images are exactly 0/1 in any float dtype; float32 halves
        the memory (N=20000, K=7 is 1 GB). Moves are computed from `u` after the cast,
        so ``rint(u)`` is exactly the move in any dtype.
    max_tries : int >= 1
        Draws allowed per action before giving up.

    Returns
    -------
    x : array (N, K+1, D) of `dtype`
        Images ``render(pos)``, flattened row-major.
    u : array (N, K, 2) of `dtype`
        Actions; ``pos[:, k+1] == pos[:, k] + rint(u[:, k])``.
    pos : int64 array (N, K+1, 2)
        Positions (x, y), all valid.

    Raises
    ------
    RuntimeError
        If some trajectory found no valid move within `max_tries` draws.
    """
    _check_count(n, "n", 1)
    _check_count(K, "K", 0)
    _check_count(max_tries, "max_tries", 1)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    dtype = _float_dtype(dtype)
    starts = valid_positions()
    pos = np.empty((n, K + 1, 2), np.int64)
    u = np.empty((n, K, 2), dtype)
    pos[:, 0] = starts[rng.integers(len(starts), size=n)]
    for k in range(K):
        todo = np.arange(n)                    # trajectories still needing an accepted action
        for _ in range(max_tries):
            u[todo, k] = rng.uniform(-ACTION_BOUND, ACTION_BOUND, size=(len(todo), 2))
            pos[todo, k + 1] = pos[todo, k] + np.rint(u[todo, k]).astype(np.int64)
            todo = todo[~is_valid(pos[todo, k + 1])]
            if len(todo) == 0:
                break
        else:
            raise RuntimeError(f"sample_trajectories: {len(todo)} of {n} trajectories found no "
                               f"valid move at step {k} in {max_tries} tries (e.g. from position "
                               f"{tuple(pos[todo[0], k].tolist())}); raise max_tries")
    x = render(pos, dtype).reshape(n, K + 1, PIXELS)
    return x, u, pos


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectories:
    """One split of a data set; see `sample_trajectories` for the arrays."""

    x: np.ndarray    # (N, K+1, D) images
    u: np.ndarray    # (N, K, 2) actions
    pos: np.ndarray  # (N, K+1, 2) positions (x, y)


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """A train/test pair of `Trajectories`."""

    train: Trajectories
    test: Trajectories


def _cache_key(n, K, seed, test_fraction, dtype):
    """The JSON string that identifies a data set: everything its content depends on."""
    world = {"image_size": IMAGE_SIZE, "obstacle_centres": OBSTACLE_CENTRES,
             "obstacle_radius": OBSTACLE_RADIUS, "agent_radius": AGENT_RADIUS,
             "action_bound": ACTION_BOUND, "touch": "8-neighbour"}
    return json.dumps({"version": CACHE_VERSION, "n": int(n), "K": int(K), "seed": int(seed),
                       "test_fraction": float(test_fraction), "dtype": dtype.name, "world": world},
                      sort_keys=True)


def _read_cache(path, key, n, K, dtype):
    """Return (u, pos) from `path` if it holds the data set `key`, else None (with a warning)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            stored, u, pos = str(f["key"]), f["u"], f["pos"]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
        warnings.warn(f"ignoring unreadable data cache {path}: {err}", stacklevel=3)
        return None
    if stored != key:
        warnings.warn(f"ignoring data cache {path}: it holds {stored}, not {key}", stacklevel=3)
        return None
    # The key can be right and the arrays still damaged; these checks are cheap.
    consistent = (u.shape == (n, K, 2) and u.dtype == dtype and pos.shape == (n, K + 1, 2)
                  and pos.dtype.kind == "i" and is_valid(pos).all()
                  and np.array_equal(np.diff(pos, axis=1), np.rint(u)))
    if not consistent:
        warnings.warn(f"ignoring data cache {path}: its arrays do not match its key", stacklevel=3)
        return None
    return u, pos


def write_atomically(path, write, mode="wb"):
    """Write the file at path so that no reader ever sees half of it: write(f) fills a
    temporary file beside it, which then replaces path at once (os.replace). The one file
    writer of the project: the data cache, checkpoints (mse2c.save), every record (lab)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _write_cache(path, key, u, pos):
    """Write (key, u, pos) to `path` atomically (`write_atomically`)."""
    write_atomically(path, lambda f: np.savez(f, key=np.array(key), u=u, pos=pos))


DATA_DIR = Path(__file__).resolve().parent / "data"   # the cache, beside this file


def load_dataset(n=DATA_N, K=DATA_T, seed=DATA_SEED, cache_dir=None, test_fraction=0.25,
                 dtype=np.float32, side=IMAGE_SIZE):
    """The Planar data set for (n, K, seed), sampled once and then read from a cache.

    The n trajectories are ``sample_trajectories(n, K, np.random.default_rng(seed),
    dtype)``; the first ``n - round(n * test_fraction)`` are the train split, the rest
    the test split (trajectories are independent, so no shuffle is needed).

    The cache is the file
    ``<cache_dir>/planar_n{n}_K{K}_seed{seed}_test{test_fraction}_{dtype}_v{CACHE_VERSION}.npz``;
    `cache_dir` defaults to ``data`` beside this file (DATA_DIR, None), wherever the
    caller runs, so a notebook in another folder reads the same cache. It stores `u`,
    `pos` and a key naming everything the content depends on (format version, n, K,
    seed, test_fraction, dtype, the world's constants). On load the stored key is
    compared with the expected one and the arrays are checked against it; on any
    mismatch the file is ignored with a warning, resampled and overwritten. Images are
    not stored: they are ``render(pos)``, exact and fast, and would be ~1000 times larger.
    The file is written to a temporary file and moved into place with os.replace, so a
    reader never sees a half-written cache.

    Parameters
    ----------
    n : int >= 2
        Total number of trajectories.
    K : int >= 0
        Actions per trajectory.
    seed : int >= 0
        Seed of the generator that samples the data.
    cache_dir : str, os.PathLike or None
        Directory of the cache files (created if missing); None: DATA_DIR.
    test_fraction : float in (0, 1)
        Share of the trajectories in the test split; both splits must be non-empty.
    dtype : floating dtype
        Dtype of `x` and `u`.
    side : int in SIDES
        The images' side (`render`): 20 gives the same trajectories at 20 x 20 (D = 400).

    Returns
    -------
    data : Dataset
        ``data.train`` and ``data.test``, each with ``x`` (N, K+1, D), ``u`` (N, K, 2)
        and ``pos`` (N, K+1, 2).
    """
    _check_count(n, "n", 2)
    _check_count(K, "K", 0)
    _check_count(seed, "seed", 0)
    dtype = _float_dtype(dtype)
    if isinstance(test_fraction, bool) or not isinstance(test_fraction, (float, int, np.floating)):
        raise ValueError(f"test_fraction must be a float in (0, 1); got {test_fraction!r}")
    n_test = round(n * test_fraction) if 0 < test_fraction < 1 else 0
    if not 0 < n_test < n:
        raise ValueError(f"test_fraction must be in (0, 1) and leave both splits non-empty "
                         f"for n={n}; got {test_fraction!r}")
    key = _cache_key(n, K, seed, test_fraction, dtype)
    path = Path(DATA_DIR if cache_dir is None else cache_dir) / (f"planar_n{n}_K{K}_seed{seed}_test{float(test_fraction)!r}_"
                              f"{dtype.name}_v{CACHE_VERSION}.npz")
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES}, got {side!r}")
    cached = _read_cache(path, key, n, K, dtype)
    if cached is None:
        x, u, pos = sample_trajectories(n, K, np.random.default_rng(seed), dtype)
        _write_cache(path, key, u, pos)
    else:
        u, pos = cached
    if cached is not None or side != IMAGE_SIZE:
        x = render(pos, dtype, side).reshape(n, K + 1, side * side)
    n_train = n - n_test
    return Dataset(train=Trajectories(x[:n_train], u[:n_train], pos[:n_train]),
                   test=Trajectories(x[n_train:], u[n_train:], pos[n_train:]))


# ---------------------------------------------------------------------------
# Shortest paths: the oracle that knows the world
# ---------------------------------------------------------------------------

@functools.cache
def moves():
    """(49, 2) int64, read-only: every integer move an action in [-3, 3]^2 can round to, by
    dx, then dy."""
    r = np.arange(-int(ACTION_BOUND), int(ACTION_BOUND) + 1)
    out = np.stack(np.meshgrid(r, r, indexing="ij"), axis=-1).reshape(-1, 2)
    out.flags.writeable = False
    return out


@functools.cache
def _index_grid():
    """(S, S) int64, read-only: [x, y] -> the index of (x, y) in valid_positions(), or -1."""
    pos = valid_positions()
    grid = -np.ones((IMAGE_SIZE, IMAGE_SIZE), np.int64)
    grid[pos[:, 0], pos[:, 1]] = np.arange(len(pos))
    grid.flags.writeable = False
    return grid


def position_index(pos):
    """Each position's index in `valid_positions()`, -1 where it is not valid (outside the
    image too). pos: int array (..., 2) -> int64 array (...,)."""
    pos = _as_positions(pos)
    valid = is_valid(pos)
    safe = np.where(valid[..., None], pos, 0)
    return np.where(valid, _index_grid()[safe[..., 0], safe[..., 1]], -1)


@functools.cache
def move_graph():
    """(M, 49) int64, read-only: for each valid position (valid_positions' order), the
    index of the position each of `moves()` leads to, -1 where that is not valid."""
    graph = position_index(valid_positions()[:, None] + moves()[None])
    graph.flags.writeable = False
    return graph


def move_distances(start):
    """The fewest moves from `start` to every valid position, by breadth-first search over
    the moves `shortest_path` takes. -> (M,) int64 in the order of `valid_positions()`."""
    start = _as_positions(start, "start")
    if start.shape != (2,) or not is_valid(start):
        raise ValueError(f"start must be one valid position (x, y); got {start.tolist()}")
    graph = move_graph()
    first = position_index(start)[None]
    hops = np.full(len(graph), -1, np.int64)
    hops[first], frontier, n = 0, first, 0
    while len(frontier):
        n += 1
        reached = graph[frontier].ravel()
        frontier = np.unique(reached[(reached >= 0) & (hops[reached] < 0)])
        hops[frontier] = n
    return hops


def shortest_path(start, goal, radius=0.0):
    """The fewest moves from `start` to `goal`, by breadth-first search over valid positions;
    with a radius, the fewest moves into the disc of that radius around the goal, then one
    more onto the goal (every valid position within 3 pixels per axis is one move away).

    A move is any integer (dx, dy) with |dx|, |dy| <= 3 whose destination is valid: exactly
    what `step` executes for an action that rounds to it. This is the oracle of the control
    protocol: it knows the positions and the obstacles, and its path is a ceiling on what a
    controller can do.

    Parameters
    ----------
    start, goal : int array (2,)
        Valid positions (x, y).
    radius : float >= 0
        Reach any position within this distance of the goal first (at most 3).

    Returns
    -------
    path : int64 array (L+1, 2) or None
        The positions from start to goal, both included; None if the goal cannot be reached.
    """
    start, goal = _as_positions(start, "start"), _as_positions(goal, "goal")
    for name, p in (("start", start), ("goal", goal)):
        if p.shape != (2,) or not is_valid(p):
            raise ValueError(f"{name} must be one valid position (x, y); got {p.tolist()}")
    if not 0 <= radius <= ACTION_BOUND:
        raise ValueError(f"radius must be in [0, {ACTION_BOUND}]; got {radius!r}")
    parent = -np.ones((IMAGE_SIZE, IMAGE_SIZE, 2), np.int64)      # [x, y] -> previous (x, y)
    parent[start[0], start[1]] = start
    frontier, reached = start[None], None

    def inside(points):
        return np.linalg.norm(points - goal, axis=1) <= radius

    if inside(frontier).any():
        reached = start
    while len(frontier) and reached is None:
        nxt = (frontier[:, None] + moves()[None]).reshape(-1, 2)           # (F * 49, 2)
        origin = np.repeat(frontier, len(moves()), axis=0)
        ok = is_valid(nxt)
        nxt, origin = nxt[ok], origin[ok]
        new = parent[nxt[:, 0], nxt[:, 1], 0] < 0
        nxt, origin = nxt[new], origin[new]
        nxt, first = np.unique(nxt, axis=0, return_index=True)
        parent[nxt[:, 0], nxt[:, 1]] = origin[first]
        frontier = nxt
        if len(nxt) and inside(nxt).any():
            hits = nxt[inside(nxt)]                              # the nearest to the goal
            reached = hits[np.argmin(np.linalg.norm(hits - goal, axis=1))]
    if reached is None:
        return None
    path = [reached]
    while not np.array_equal(path[-1], start):
        path.append(parent[path[-1][0], path[-1][1]])
    path = path[::-1] + ([] if np.array_equal(reached, goal) else [goal])
    return np.array(path, dtype=np.int64)


# ---------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------

def position_colours(pos, cmap="coolwarm"):
    """Colour positions by their x coordinate, blue (left) to red (right).

    The latent maps reuse this colouring: colour each encoded position with it.

    Parameters
    ----------
    pos : int array (..., 2)
        Positions (x, y).
    cmap : str
        A matplotlib colormap name; the smallest valid x maps to its low end, the
        largest to its high end.

    Returns
    -------
    rgba : float array (..., 4)
    """
    import matplotlib

    pos = _as_positions(pos)
    x = valid_positions()[:, 0]
    return matplotlib.colormaps[cmap]((pos[..., 0] - x.min()) / (x.max() - x.min()))


def map_quality(pos, mu):
    """How well a 2-D latent map (mse2c.latent_map) shows the world: two numbers in [0, 1],
    1 at best. pos (M, 2) int valid positions, mu (M, 2) -> {"unfolded": float, "affine_r2": float}.
    "unfolded": of the grid's unit triangles (p, p + (1, 0), p + (0, 1)) with all corners
    valid, the share keeping the majority's orientation in latent space (a fold or a tear
    flips those on one side of it). "affine_r2": the share of the positions' variance that
    the best affine map from mu explains; 1 on an affine image of the grid, the only map on
    which a linear latent model can carry the true dynamics, translations."""
    pos, mu = np.asarray(pos), np.asarray(mu, dtype=np.float64)
    if mu.ndim != 2 or mu.shape != (len(pos), 2):
        raise ValueError(f"mu: expected shape ({len(pos)}, 2), a 2-D latent per position, "
                         f"got {mu.shape}")
    index = -np.ones((pos[:, 0].max() + 2, pos[:, 1].max() + 2), dtype=np.int64)
    index[pos[:, 0], pos[:, 1]] = np.arange(len(pos))
    right, down = index[pos[:, 0] + 1, pos[:, 1]], index[pos[:, 0], pos[:, 1] + 1]
    corner = (right >= 0) & (down >= 0)
    e1, e2 = mu[right[corner]] - mu[corner], mu[down[corner]] - mu[corner]
    orientation = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    unfolded = max(np.mean(orientation > 0), np.mean(orientation < 0))
    design = np.column_stack([mu, np.ones(len(mu))])
    fit, *_ = np.linalg.lstsq(design, pos.astype(np.float64), rcond=None)
    residual = pos - design @ fit
    r2 = 1.0 - np.sum(residual ** 2) / np.sum((pos - pos.mean(axis=0)) ** 2)
    return {"unfolded": float(unfolded), "affine_r2": float(r2)}


def plot_world(ax=None):
    """Draw the obstacles and every valid position coloured by `position_colours`.

    Parameters
    ----------
    ax : matplotlib Axes, optional
        Where to draw; a new figure is made if None.

    Returns
    -------
    fig : matplotlib Figure
        The figure holding `ax`: one image (the obstacles) and one scatter collection
        with the M valid positions at their pixel centres.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(obstacle_image(), cmap="gray", vmin=0, vmax=1,
              extent=(0, IMAGE_SIZE, IMAGE_SIZE, 0))
    pos = valid_positions()
    ax.scatter(pos[:, 0] + 0.5, pos[:, 1] + 0.5, c=position_colours(pos), s=6, marker="s",
               linewidths=0)
    ax.set(title=f"{len(pos)} valid positions, coloured by x", xlabel="x (column)",
           ylabel="y (row)", xlim=(0, IMAGE_SIZE), ylim=(IMAGE_SIZE, 0), aspect="equal")
    return ax.figure


def plot_trajectory(pos, u, x=None, axes=None):
    """Draw a trajectory as a strip of frames, each action as an arrow from the agent.

    Parameters
    ----------
    pos : int array (K+1, 2)
        The positions (x, y); the arrows start at their pixel centres.
    u : float array (K, 2)
        The actions; frame k carries the arrow of u[k], the last frame none.
    x : array (K+1, D) or (K+1, S, S), optional
        Images to show instead of ``render(pos)``, e.g. a model's reconstructions.
    axes : sequence of K+1 matplotlib Axes, optional
        Where to draw; a new 1 x (K+1) figure is made if None.

    Returns
    -------
    fig : matplotlib Figure
        The figure holding the K+1 frames.
    """
    import matplotlib.pyplot as plt

    pos = _as_positions(pos)
    if pos.ndim != 2:
        raise ValueError(f"pos must have shape (K+1, 2); got shape {pos.shape}")
    K = len(pos) - 1
    u = _as_actions(u, (K, 2))
    if x is None:
        images = render(pos)
    else:
        images = np.asarray(x)
        if images.shape not in ((K + 1, PIXELS), (K + 1, IMAGE_SIZE, IMAGE_SIZE)):
            raise ValueError(f"x must have shape ({K + 1}, {PIXELS}) or ({K + 1}, {IMAGE_SIZE}, "
                             f"{IMAGE_SIZE}) to match pos; got shape {images.shape}")
        images = images.reshape(K + 1, IMAGE_SIZE, IMAGE_SIZE)
    if axes is None:
        _, axes = plt.subplots(1, K + 1, figsize=(1.6 * (K + 1), 2.0), squeeze=False)
    axes = np.ravel(axes)
    if len(axes) != K + 1:
        raise ValueError(f"axes must hold K+1 = {K + 1} Axes; got {len(axes)}")
    for k, ax in enumerate(axes):
        ax.imshow(images[k], cmap="gray", vmin=0, vmax=1, extent=(0, IMAGE_SIZE, IMAGE_SIZE, 0))
        ax.set(title=f"t = {k}", xticks=[], yticks=[])
        if k < K:
            ax.arrow(pos[k, 0] + 0.5, pos[k, 1] + 0.5, u[k, 0], u[k, 1], color="tab:orange",
                     width=0.3, head_width=1.5, length_includes_head=True)
    return axes[0].figure
