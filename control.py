"""control: planning in the latent space of a trained mse2c model.

What E2C is for. Receding-horizon iLQR (Li and Todorov, 2004) with the model's transition:
encode the goal image once; at every environment step encode the current image, plan
`horizon` actions against

    J = sum_{t=1..T} (z_t - r_t)^T Q (z_t - r_t) + sum_{t=0..T-1} a_t^T R a_t,

execute the first action, and plan again from the next image. The reference r_t is the
encoded goal at every t (plain iLQR, the protocol's planner), or, with a roadmap, the next
T nodes of the shortest route through the moves the data showed, then the goal (see
`Roadmap`). The linearisation is the model's own: A_t, B_t for the locally-linear and
global transitions (as E2C's controller uses them), the Jacobians of f for the non-linear
one. Actions are clamped to the box [-3, 3]^2 in iLQR's forward pass (projected iLQR), not
solved as a box QP.

    iLQR                  ControlSettings, planners, latent_step, ilqr_backward, ilqr
    the roadmap           Roadmap, latent_roadmap, moves_to, route
    the task protocols    control_tasks (the corner), anywhere_tasks, control_episode,
                          whole_move_plan, oracle_episode, episode_rng,
                          control_report
    a perfect model       exact_planar_model
    why a model fails     mean_step, diagnosis
    curvature             transition_jacobians, curvature
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

import planar
from mse2c import (TRANSITIONS, Config, _as_float, _as_int, _matvec, _outer, encode,
                   init_params, latent_map, mean_step, transition_backward, transition_forward)


@dataclass(frozen=True)
class ControlSettings:
    """iLQR and the task protocol: PCC's on Planar (docs/reference.md, "Control")."""

    horizon: int = 10                   # T, actions per plan
    iterations: int = 4                 # iLQR iterations per plan
    Q: float = 10.0                     # state cost weight, Q = 10 I
    R: float = 1.0                      # action cost weight, R = 1 I
    random_plans: int = 4               # initial plans drawn uniform in the box, besides
                                        # the previous plan shifted, zero, and the 4 extremes
    steps: int = 40                     # environment steps per task
    goal_radius: float = 2.0            # "in the goal": within this distance, in pixels
    whole_moves: bool = False           # execute the integer move (the world's rint(a))
                                        # that costs least, iLQR planning the rest after it
    remember_blocked: bool = False      # a move after which the image did not change is
                                        # blocked there: never planned again from that image

    def __post_init__(self):
        for name in ("horizon", "iterations", "steps"):
            object.__setattr__(self, name, _as_int(name, getattr(self, name)))
        if isinstance(self.random_plans, bool) or not isinstance(self.random_plans, int) \
                or self.random_plans < 0:
            raise ValueError(f"random_plans: expected a non-negative int, got {self.random_plans!r}")
        for name, zero_ok in (("Q", False), ("R", False), ("goal_radius", True)):
            object.__setattr__(self, name, _as_float(name, getattr(self, name), zero_ok))
        for name in ("whole_moves", "remember_blocked"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")


# ControlSettings() is the protocol's planner, PCC's. The roadmap planner tracks a route of
# observed moves, each one whole action. A larger R shortens them, and near a wall the
# shortened move can be blocked where the full one is not (with the exact model the agent
# stuck at a corner at R = 1). And it takes the world's two facts a controller sees: the
# world executes the integer move rint(a), so the first action is the whole move the model
# rates best, and a move after which the image did not change was blocked, so it is not
# planned again from that image.
ROADMAP_SETTINGS = ControlSettings(R=0.01, whole_moves=True, remember_blocked=True)


def planners(roadmap):
    """The planners every model is run with: name -> (settings, roadmap or None). "ilqr":
    plain iLQR, the protocol's; "roadmap": iLQR along the roadmap's routes; "roadmap_plain":
    the same, executing iLQR's first action as it is and remembering no blocked move."""
    plain = dataclasses.replace(ROADMAP_SETTINGS, whole_moves=False, remember_blocked=False)
    return {"ilqr": (ControlSettings(), None), "roadmap": (ROADMAP_SETTINGS, roadmap),
            "roadmap_plain": (plain, roadmap)}


def latent_step(params, cfg, z, a):
    """The transition's mean and its linearisation: z (P, Z), a (P, U) -> z' (P, Z),
    F_z (P, Z, Z), F_a (P, Z, U). locally_linear, global: z' = A_t z + B_t a + o_t with
    F_z = A_t, F_a = B_t, A_t, B_t, o_t at z; a transition of mse2c's section 5 (Non-linear
    E2C): z' = f(z, a) and its Jacobians (its `jacobians`)."""
    if TRANSITIONS[cfg.transition] is not None:
        return TRANSITIONS[cfg.transition].jacobians(params, cfg, z, a)
    A, B, _, _ = transition_forward(params, cfg, z)
    return mean_step(params, cfg, z, a), A, B


def _plan_cost(z, a, goal, settings):
    """J of each plan: z (P, T+1, Z) from z_0, a (P, T, U), goal (Z,) or the reference
    path r_1..r_T (T, Z) -> (P,)."""
    d = z[:, 1:] - goal
    return settings.Q * np.sum(d * d, axis=(1, 2)) + settings.R * np.sum(a * a, axis=(1, 2))


def _rollout(step, z0, a, bound, k=None, K=None, z_ref=None, alpha=1.0):
    """Run the plans a (P, T, U) from z0 (P, Z); with the gains k (P, T, U), K (P, T, U, Z)
    of a backward pass, a_t + alpha k_t + K_t (z_t - z_ref_t) instead. Actions are clamped
    to [-bound, bound]. -> z (P, T+1, Z), a (P, T, U), F_z (P, T, Z, Z), F_a (P, T, Z, U)."""
    z, actions, Fz, Fa = [z0], [], [], []
    for t in range(a.shape[1]):
        at = a[:, t] if k is None else a[:, t] + alpha * k[:, t] + _matvec(K[:, t], z[-1] - z_ref[:, t])
        at = np.clip(at, -bound, bound)
        nxt, fz, fa = step(z[-1], at)
        z.append(nxt)
        actions.append(at)
        Fz.append(fz)
        Fa.append(fa)
    return (np.stack(z, axis=1), np.stack(actions, axis=1), np.stack(Fz, axis=1),
            np.stack(Fa, axis=1))


def ilqr_backward(z, a, Fz, Fa, goal, settings):
    """iLQR's backward pass: the Riccati recursion of the quadratic model of J around the
    plans z (P, T+1, Z), a (P, T, U) with the linearisations F_z (P, T, Z, Z), F_a
    (P, T, Z, U) and the goal (Z,) or reference path (T, Z); Q_uu is damped by 1e-6 I. A
    plan whose quadratic model is not finite (its rollout ran away) gets zero gains at the
    steps where it is not, and gains that ignore what follows before them; a plan whose
    Q_uu is singular in floating point (`_gains`) gets zero gains at that step.
    -> the feed-forward gains k (P, T, U) and the feedback gains K (P, T, U, Z) (this K is
    a gain, not the horizon)."""
    P, T, U = a.shape
    Z = z.shape[-1]
    r = np.broadcast_to(goal, (T, Z))                                   # r_1..r_T
    eye_z, eye_u = np.eye(Z), np.eye(U)
    Vx = 2 * settings.Q * (z[:, T] - r[T - 1])                          # (P, Z)
    Vxx = np.broadcast_to(2 * settings.Q * eye_z, (P, Z, Z))
    k, K = np.zeros((P, T, U)), np.zeros((P, T, U, Z))
    for t in reversed(range(T)):
        fz, fa = Fz[:, t], Fa[:, t]
        fzT, faT = np.swapaxes(fz, 1, 2), np.swapaxes(fa, 1, 2)
        Qx, Qu = _matvec(fzT, Vx), 2 * settings.R * a[:, t] + _matvec(faT, Vx)
        Qxx, Qux = fzT @ Vxx @ fz, faT @ Vxx @ fz
        Quu = 2 * settings.R * eye_u + faT @ Vxx @ fa + 1e-6 * eye_u
        lost = ~(np.isfinite(Quu).all(axis=(1, 2)) & np.isfinite(Qu).all(axis=1)
                 & np.isfinite(Qux).all(axis=(1, 2)) & np.isfinite(Qxx).all(axis=(1, 2)))
        if lost.any():                       # a plan that ran away (it costs inf): no gains
            Qx, Qu, Qxx, Qux, Quu = (np.where(lost.reshape((-1,) + (1,) * (q.ndim - 1)), fill, q)
                                     for q, fill in ((Qx, 0.0), (Qu, 0.0), (Qxx, 0.0),
                                                     (Qux, 0.0), (Quu, eye_u)))
        k[:, t], K[:, t] = _gains(Quu, Qu, Qux)
        KT, QuxT = np.swapaxes(K[:, t], 1, 2), np.swapaxes(Qux, 1, 2)
        Vx = Qx + _matvec(KT, _matvec(Quu, k[:, t])) + _matvec(KT, Qu) + _matvec(QuxT, k[:, t])
        Vxx = Qxx + KT @ Quu @ K[:, t] + KT @ Qux + QuxT @ K[:, t]
        Vxx = 0.5 * (Vxx + np.swapaxes(Vxx, 1, 2))
        if t > 0:                                                       # the cost of z_t
            Vx = Vx + 2 * settings.Q * (z[:, t] - r[t - 1])
            Vxx = Vxx + 2 * settings.Q * eye_z
    return k, K


def _gains(Quu, Qu, Qux):
    """iLQR's gains -Q_uu^-1 Q_u (P, U) and -Q_uu^-1 Q_ux (P, U, Z), plan by plan; zero for a
    plan whose Q_uu is singular in floating point (its F_a so large that the damping is lost
    to round-off), as for a plan that ran away."""
    try:
        return -np.linalg.solve(Quu, Qu[..., None])[..., 0], -np.linalg.solve(Quu, Qux)
    except np.linalg.LinAlgError:
        pass
    k, K = np.zeros(Qu.shape), np.zeros(Qux.shape)
    for p in range(len(Quu)):
        try:
            k[p], K[p] = -np.linalg.solve(Quu[p], Qu[p]), -np.linalg.solve(Quu[p], Qux[p])
        except np.linalg.LinAlgError:
            pass
    return k, K


LINE_SEARCH = (1.0, 0.5, 0.25, 0.125)


def ilqr(step, z0, goal, plans, settings=None, bound=planar.ACTION_BOUND, hold_first=False):
    """iLQR from z0 (Z,) towards goal (Z,), or along a reference path (T, Z), from each
    initial plan (P, T, U) at once.

    step(z, a) -> (z', F_z, F_a) on batches (see `latent_step`). Each iteration: the
    backward pass (`ilqr_backward`), then forward passes with the step sizes LINE_SEARCH,
    all from the same plan, keeping, plan by plan, the one with the lowest J if it is lower
    than before. A plan that runs away costs inf. hold_first: every plan keeps its first
    action, and iLQR optimises the rest. -> the best plan a (T, U), its latent path z
    (T+1, Z), its J (inf if every plan ran away)."""
    settings = ControlSettings() if settings is None else settings
    T = plans.shape[1]
    z, a, Fz, Fa = _rollout(step, np.repeat(z0[None], len(plans), axis=0), plans, bound)
    cost = _finite(_plan_cost(z, a, goal, settings))
    P, S = len(plans), len(LINE_SEARCH)
    alpha = np.repeat(LINE_SEARCH, P)[:, None]                  # (S P, 1): step size by step size
    for _ in range(settings.iterations):
        k, K = ilqr_backward(z, a, Fz, Fa, goal, settings)
        if hold_first:
            k[:, 0], K[:, 0] = 0.0, 0.0
        tile = lambda x: np.tile(x, (S,) + (1,) * (x.ndim - 1))  # every step size at once
        trial = _rollout(step, tile(z[:, 0]), tile(a), bound, tile(k), tile(K), tile(z[:, :T]),
                         alpha)
        trial_cost = _finite(_plan_cost(trial[0], trial[1], goal, settings)).reshape(S, P)
        pick = np.argmin(trial_cost, axis=0)                    # per plan: the first best size
        better = trial_cost[pick, np.arange(P)] < cost
        chosen = pick * P + np.arange(P)
        for mine, theirs in zip((z, a, Fz, Fa), trial):
            mine[better] = theirs[chosen[better]]
        cost = np.where(better, trial_cost[pick, np.arange(P)], cost)
    best = int(np.argmin(cost))
    return a[best], z[best], float(cost[best])


def _finite(cost):
    """A plan whose rollout ran away (inf or nan) costs inf, so that it never wins."""
    return np.where(np.isfinite(cost), cost, np.inf)


def _initial_plans(previous, settings, rng, bound=planar.ACTION_BOUND):
    """The plans iLQR starts from: the previous plan shifted by a step, zero, the four
    extreme constant actions (+-bound, +-bound), and random ones in the box. -> (P, T, U)."""
    T, U = previous.shape
    shifted = np.concatenate([previous[1:], previous[-1:]])
    corners = [np.full((T, U), [sx, sy]) * bound for sx in (-1, 1) for sy in (-1, 1)]
    random = rng.uniform(-bound, bound, (settings.random_plans, T, U))
    return np.concatenate([shifted[None], np.zeros((1, T, U)), np.stack(corners), random])


# --- the roadmap ---------------------------------------------------------------
#
# A quadratic cost pulls the plan straight at the goal, and in a latent space that copies
# the world a straight line runs into the walls: the model has never seen a blocked move
# (the data hold valid moves only), so no cost it defines knows where the walls are. The
# data do know which moves exist. The roadmap places them in the latent space: one node per
# distinct training image at its encoded mean, one edge per transition the data showed
# (as in semi-parametric topological memory, Savinov et al. 2018). The route is then the
# fewest observed moves to the goal's node, and iLQR tracks its next T nodes with the
# learned transition. The route comes from the data, not from the model: what the model
# adds is the space the nodes sit in (where the agent and the goal are) and the actions
# that make each move.

@dataclass(frozen=True)
class Roadmap:
    """The moves of the training data in a latent space.

    nodes (M, Z): the encoded means of the M distinct training images.
    moves (M, M) bool: True where the data go from image i to image j in one step (i != j).
    """

    nodes: np.ndarray
    moves: np.ndarray


def latent_roadmap(params, cfg, x):
    """The roadmap of the training trajectories x (N, T+1, D) in the model's latent space:
    images are told apart by their bytes, so a position seen twice is one node."""
    N, T1, D = x.shape
    frames = np.ascontiguousarray(x.reshape(N * T1, D))
    keys = frames.view(np.dtype((np.void, D * frames.itemsize)))[:, 0]   # one per image
    _, first, index = np.unique(keys, return_index=True, return_inverse=True)
    index = index.reshape(N, T1)
    moves = np.zeros((len(first), len(first)), bool)
    moves[index[:, :-1].ravel(), index[:, 1:].ravel()] = True
    np.fill_diagonal(moves, False)                        # a move that stays leads nowhere
    return Roadmap(encode(params, cfg, frames[first])[0].astype(np.float64), moves)


def _nearest(roadmap, z):
    """The node nearest to z (Z,) in the latent space."""
    return int(np.argmin(np.sum((roadmap.nodes - z) ** 2, axis=1)))


def moves_to(roadmap, goal):
    """The fewest observed moves from every node to node `goal`, by breadth-first search
    backwards from it. -> (M,) float, inf where no route leads there."""
    hops = np.full(len(roadmap.nodes), np.inf)
    frontier = np.zeros(len(hops), bool)
    frontier[goal], hops[goal], n = True, 0.0, 0
    while frontier.any():
        n += 1
        frontier = roadmap.moves[:, frontier].any(axis=1) & np.isinf(hops)
        hops[frontier] = n
    return hops


def route(roadmap, hops, node, T):
    """Up to T nodes after `node` down the hop counts `hops` (from `moves_to`): fewer when
    the goal comes sooner, none when no route leads there. Of the successors one move
    nearer the goal, the nearest in the latent space: a move at the edge of the action box
    asks iLQR for a clamped action, and one that comes out short can be blocked by a wall.
    -> list of node indices."""
    path = []
    while len(path) < T and 0 < hops[node] < np.inf:
        successors = np.flatnonzero(roadmap.moves[node])
        nearer = successors[hops[successors] == hops[successors].min()]
        step = np.sum((roadmap.nodes[nearer] - roadmap.nodes[node]) ** 2, axis=1)
        node = int(nearer[np.argmin(step)])
        path.append(node)
    return path


def control_tasks(n, rng):
    """n tasks of the corner protocol: start uniform in [3, 7]^2, goal one of (37, 37),
    (37, 3), (3, 37). -> starts (n, 2), goals (n, 2), int positions (x, y)."""
    draws = rng.integers([3, 3, 0], [8, 8, 3], size=(n, 3))        # task by task: the first
    goals = np.array([(37, 37), (37, 3), (3, 37)])[draws[:, 2]]    # k tasks of any n agree
    return draws[:, :2], goals


MIN_MOVES = 8                   # tasks anywhere: start and goal at least this many moves apart


def anywhere_tasks(n, rng, min_moves=MIN_MOVES):
    """n tasks anywhere: start and goal uniform over the valid positions, drawn as a pair
    and drawn again until the oracle needs at least `min_moves` moves from one to the other
    (`planar.move_distances`, the moves of `planar.shortest_path`). -> starts (n, 2),
    goals (n, 2), int positions (x, y); the first k tasks of any n agree."""
    min_moves = _as_int("min_moves", min_moves)
    valid = planar.valid_positions()
    starts, goals, draws = [], [], 0
    while len(starts) < n:
        draws += 1
        if draws > 1000 * n:
            raise ValueError(f"min_moves: expected a distance that pairs of valid positions "
                             f"reach, got {min_moves} (no pair in {1000 * n} draws)")
        start, goal = rng.integers(len(valid), size=2)
        if planar.move_distances(valid[start])[goal] >= min_moves:
            starts.append(valid[start])
            goals.append(valid[goal])
    return np.array(starts, np.int64).reshape(n, 2), np.array(goals, np.int64).reshape(n, 2)


PROTOCOLS = {"corner": control_tasks, "anywhere": anywhere_tasks}
TASKS = {"corner": 10, "anywhere": 40}        # tasks per model in each protocol


def _score(path, goal, settings):
    """The protocol's numbers of one episode: path (steps+1, 2) positions from the start."""
    distance = np.linalg.norm(path[1:] - goal, axis=1)
    return {"score": float(np.mean(distance <= settings.goal_radius)),
            "final_distance": float(distance[-1]),
            "ends_in_goal": bool(distance[-1] <= settings.goal_radius)}


def _move(a):
    """The integer move the world makes of action a (U,): rint of the clamped action."""
    return tuple(int(m) for m in np.rint(np.clip(a, -planar.ACTION_BOUND, planar.ACTION_BOUND)))


WHOLE_MOVES = 10                # the whole moves whole_move_plan weighs, the likeliest first


def whole_move_plan(step, z0, reference, plan, blocked, settings, stay=False):
    """The plan (T, U) whose first action is a whole move: of the integer moves, none of the
    `blocked` ones and no move at all unless `stay`, the WHOLE_MOVES the model predicts to
    land nearest the first reference point, each followed by the rest of `plan` (T, U),
    the plan for now, and iLQR'd with the move held; the one of least J. The world executes rint(a),
    so a continuous first action can round to a move iLQR did not plan, to none when it is
    small, or to one seen blocked from here; and standing still in a world that does not
    move by itself is a step lost, or every step after it when planning comes to the same."""
    moves = np.array([m for m in planar.moves() if tuple(m) not in blocked
                      and (stay or m.any())], float).reshape(-1, 2)
    if len(moves) == 0:                                 # every move blocked: stand still
        return np.concatenate([np.zeros_like(plan[:1]), plan[1:]])
    first = np.broadcast_to(reference, (plan.shape[0], len(z0)))[0]
    landing = step(np.repeat(z0[None], len(moves), axis=0), moves)[0]
    moves = moves[np.argsort(np.sum((landing - first) ** 2, axis=1), kind="stable")[:WHOLE_MOVES]]
    plans = np.repeat(plan[None], len(moves), axis=0)
    plans[:, 0] = moves
    return ilqr(step, z0, reference, plans, settings, hold_first=True)[0]


def control_episode(params, cfg, start, goal, rng, settings=None, roadmap=None):
    """One task: receding-horizon iLQR from the image of `start` to the image of `goal`;
    with a `Roadmap`, along its route (the reference r_t: the route's next nodes, then the
    goal). With settings.whole_moves the first action is the integer move the model rates
    best (`whole_move_plan`). The controller sees images only: when its image did not change
    after a move, the move was blocked, and with settings.remember_blocked it never plans
    that move from that image again. -> the protocol's numbers, "blocked": the steps whose
    move was blocked, "repeated": those of them repeating a move already blocked from that
    image, "path" (steps+1, 2) the positions visited, "latent" (steps+1, Z) the encoded
    means on the way, "plan" (T+1, Z) the first planned latent path."""
    settings = ControlSettings() if settings is None else settings

    def image(p):                                      # what the controller sees, (1, D)
        return planar.render(p, cfg.dtype, planar.side_of(cfg.x_dim)).reshape(1, -1)

    def encoded(p):                                    # the mean of the image at p, (Z,)
        return encode(params, cfg, image(p))[0][0]

    def step(z, a):                                    # the model, in its own dtype
        return latent_step(params, cfg, z.astype(cfg.dtype), a.astype(cfg.dtype))

    z_goal, goal_image = encoded(goal).astype(np.float64), image(goal)
    if roadmap is not None:
        hops = moves_to(roadmap, _nearest(roadmap, z_goal))
    T = settings.horizon
    plan, pos, path, latent, first = np.zeros((T, cfg.u_dim)), start, [start], [], None
    seen_blocked, blocked, repeated = {}, 0, 0         # image bytes -> moves blocked from it
    for _ in range(settings.steps):
        now = image(pos)
        z = encode(params, cfg, now)[0][0].astype(np.float64)
        reference = z_goal
        if roadmap is not None:
            ahead = roadmap.nodes[route(roadmap, hops, _nearest(roadmap, z), T)]
            reference = np.concatenate([ahead, np.repeat(z_goal[None], T - len(ahead), axis=0)])
        here = seen_blocked.setdefault(now.tobytes(), set())
        avoid = here if settings.remember_blocked else set()
        with np.errstate(over="ignore", invalid="ignore"):
            if settings.whole_moves:                    # from the last plan, a step on
                plan = whole_move_plan(step, z, reference, np.concatenate([plan[1:], plan[-1:]]),
                                       avoid, settings, stay=np.array_equal(now, goal_image))
                planned = _rollout(step, z[None], plan[None], planar.ACTION_BOUND)[0][0]
            else:
                plan, planned, cost = ilqr(step, z, reference,
                                           _initial_plans(plan, settings, rng), settings)
                if not np.isfinite(cost):              # every plan ran away: stand still
                    plan = np.zeros_like(plan)
                if _move(plan[0]) in avoid:
                    plan = whole_move_plan(step, z, reference, plan, avoid, settings, stay=True)
        first = planned if first is None else first
        move = _move(plan[0])
        pos, _ = planar.step(pos, np.clip(plan[0], -planar.ACTION_BOUND, planar.ACTION_BOUND))
        if move != (0, 0) and np.array_equal(image(pos), now):     # it did not move
            blocked += 1
            repeated += move in here
            here.add(move)
        path.append(pos)
        latent.append(z)
    latent.append(encoded(pos))
    path = np.array(path)
    return {**_score(path, goal, settings), "blocked": blocked, "repeated": repeated,
            "path": path, "latent": np.array(latent), "plan": first}


def oracle_episode(start, goal, settings=None):
    """The ceiling: the fewest moves on the true grid into the goal's disc, then onto the
    goal (`planar.shortest_path` with the goal radius), one move per step, then standing
    there. -> the protocol's numbers and "path"."""
    settings = ControlSettings() if settings is None else settings
    route = planar.shortest_path(start, goal, radius=settings.goal_radius)
    path = np.concatenate([route, np.repeat(route[-1:], max(0, settings.steps + 1 - len(route)), axis=0)])
    path = path[:settings.steps + 1]
    return {**_score(path, goal, settings), "blocked": 0, "repeated": 0, "path": path}


def episode_rng(seed, task):
    """The generator of task `task`'s episode (its random initial plans): one per task, so
    that any task can be run again alone."""
    return np.random.default_rng([seed, task])


def control_report(params, cfg, n_tasks=None, seed=0, settings=None, keep=0, roadmap=None,
                   protocol="corner"):
    """A protocol for one model: n_tasks tasks (default TASKS[protocol]) of
    PROTOCOLS[protocol] drawn from `seed` (the same for every model), iLQR (with a
    `Roadmap`, along its routes) against the oracle on each. Settings default to
    ControlSettings(), with a roadmap to ROADMAP_SETTINGS. -> {"model": {"score",
    "final_distance", "ends_in_goal", "blocked", "repeated"}: means over the tasks, and
    "failed": the tasks not ended in the goal; "oracle": the means; "episodes": the first
    `keep` episodes with their paths; "tasks"}."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {sorted(PROTOCOLS)}, got {protocol!r}")
    n_tasks = TASKS[protocol] if n_tasks is None else _as_int("n_tasks", n_tasks)
    if settings is None:
        settings = ControlSettings() if roadmap is None else ROADMAP_SETTINGS
    starts, goals = PROTOCOLS[protocol](n_tasks, np.random.default_rng(seed))
    model = [control_episode(params, cfg, s, g, episode_rng(seed, i), settings, roadmap)
             for i, (s, g) in enumerate(zip(starts, goals))]
    oracle = [oracle_episode(s, g, settings) for s, g in zip(starts, goals)]
    def mean(episodes):
        return {key: float(np.mean([e[key] for e in episodes]))
                for key in ("score", "final_distance", "ends_in_goal", "blocked", "repeated")}

    return {"model": {**mean(model), "failed": [i for i, e in enumerate(model)
                                                if not e["ends_in_goal"]]},
            "oracle": mean(oracle), "episodes": model[:keep],
            "tasks": {"starts": starts.tolist(), "goals": goals.tolist()}}


def analysis(params, cfg, data, tasks=None, seed=0):
    """Every planner of `planners` on each protocol's tasks drawn from `seed` (the same for
    every model; tasks: protocol -> count, default TASKS), the diagnosis and the curvature.
    -> {protocol: {"tasks", "oracle", planner -> its numbers}, "diagnosis": `diagnosis` with
    data's coverage, "curvature": `curvature` drawn from `seed`}."""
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
    result["curvature"] = curvature(params, cfg, np.random.default_rng(seed))
    return result


def settings_key():
    """What decides `analysis`'s results besides the model, its data and the task counts: each
    planner's ControlSettings and this module's constants, as data (a cache's key)."""
    return json.loads(json.dumps({
        "planners": {name: dataclasses.asdict(settings) for name, (settings, _) in planners(None).items()},
        "line_search": LINE_SEARCH, "whole_moves": WHOLE_MOVES, "min_moves": MIN_MOVES, "task_seed": 0}))


def exact_planar_model():
    """A Global E2C whose parameters are written down to be exact on Planar: what a perfect model gives a planner.

    The encoder reads the agent's centroid off the image (a linear map once the obstacles
    are subtracted; the ReLU passes it, as x, y > 0): mu = 0.15 (x, y), variance e^-8. The
    transition z' = z + 0.15 a is then true for every unblocked move of an integer action.
    -> params, cfg (float64)."""
    cfg = Config(K=1, transition="global", encoder_hidden=(2,), dtype="float64")
    params = init_params(cfg, np.random.default_rng(0))    # the decoder stays random
    ys, xs = np.divmod(np.arange(planar.PIXELS), planar.IMAGE_SIZE)
    W = np.stack([xs, ys], axis=1) / 9.0                   # the agent's 9 pixels -> (x, y)
    params["enc.0.W"] = W
    params["enc.0.b"] = -(planar.obstacle_image().reshape(-1) @ W)
    params["enc.1.W"] = np.array([[cfg.B_init, 0, 0, 0], [0, cfg.B_init, 0, 0]])
    params["enc.1.b"] = np.array([0.0, 0.0, -8.0, -8.0])
    return params, cfg


# --- why a model fails a controller ------------------------------------------------
#
# A planner that trusts the model chooses the move the model predicts to land nearest where
# it wants to go. These measures ask, for every valid position and every move from it, what
# that choice would be, without running a controller: in the passages between the rooms
# (planar.in_passage), where every task between two rooms must go, and in the rooms.

def diagnosis(params, cfg, data=None):
    """The model's one-step predictions of every move, by region ("passages", "rooms").

    For every valid position p and integer move m != 0 with p + m valid (the moves the
    world makes), mu_p the encoded mean and d_p the mean latent distance from mu_p to its
    valid 4-neighbours (a grid step there):
      "prediction_error": the mean of |f(mu_p, m) - mu_(p+m)| / d_p, in grid steps;
      "wrong_move": the share of (p, m) for which the integer move predicted to land nearest
        mu_(p+m) is not m, so that a planner aiming at p + m through the model moves wrong;
      "blocked_choice": the share for which that move is blocked from p: the agent stays;
      "grid_step": the median d_p over the region, relative to the median over all positions
        (below 1 where the map is compressed);
    and with a planar.Dataset, "coverage": the training transitions from the region's
    positions, per position, relative to the mean over all positions.
    -> {"passages": {...}, "rooms": {...}}."""
    pos, mu = latent_map(params, cfg)                  # in valid_positions()' order
    mu = mu.astype(np.float64)
    moves, target = planar.moves(), planar.move_graph()                # (49, 2), (M, 49)
    column = {tuple(m): i for i, m in enumerate(moves)}
    near = target[:, [column[d] for d in ((1, 0), (-1, 0), (0, 1), (0, -1))]]  # (M, 4)
    gap = np.linalg.norm(mu[np.maximum(near, 0)] - mu[:, None], axis=2)
    grid_step = np.nanmean(np.where(near >= 0, gap, np.nan), axis=1)                 # d_p
    p64 = {k: v.astype(np.float64) for k, v in params.items()}
    cfg64 = dataclasses.replace(cfg, dtype="float64")
    predicted = mean_step(p64, cfg64, np.repeat(mu, len(moves), axis=0),
                          np.tile(moves.astype(np.float64), (len(pos), 1)))
    predicted = predicted.reshape(len(pos), len(moves), -1)                         # (M, 49, Z)
    source, move = np.nonzero((target >= 0) & np.any(moves != 0, axis=1))           # valid moves
    landing = mu[target[source, move]]                                               # (V, Z)
    error = np.linalg.norm(predicted[source, move] - landing, axis=1) / grid_step[source]
    choice = np.argmin(np.sum((predicted[source] - landing[:, None]) ** 2, axis=2), axis=1)
    wrong = choice != move
    blocked = target[source, choice] < 0
    passage = planar.in_passage(pos)
    if data is not None:
        starts = planar.position_index(data.train.pos[:, :-1].reshape(-1, 2))
        counts = np.bincount(starts, minlength=len(pos)).astype(np.float64)
    result = {}
    for name, region in (("passages", passage), ("rooms", ~passage)):
        mine = region[source]
        result[name] = {"prediction_error": float(np.mean(error[mine])),
                        "wrong_move": float(np.mean(wrong[mine])),
                        "blocked_choice": float(np.mean(blocked[mine])),
                        "grid_step": float(np.median(grid_step[region]) / np.median(grid_step))}
        if data is not None:
            result[name]["coverage"] = float(counts[region].mean() / counts.mean())
    return result


# --- curvature ---------------------------------------------------------------------

def transition_jacobians(params, cfg, z, a):
    """The exact Jacobians of the one-step mean f(z, a) (for locally_linear, of
    A(z) z + B(z) a + o(z), through the network that makes A, B, o): z (P, Z), a (P, U) ->
    f (P, Z), J_z (P, Z, Z), J_a (P, Z, U)."""
    if cfg.transition != "locally_linear":
        return latent_step(params, cfg, z, a)          # linear in z (global) or f's
    A, B, _, cache = transition_forward(params, cfg, z)
    f = mean_step(params, cfg, z, a)
    rows = []
    for i in range(cfg.z_dim):
        unit = np.zeros_like(f)
        unit[:, i] = 1.0
        through = transition_backward(_outer(unit, z), _outer(unit, a), unit, cache, cfg, {})
        rows.append(A[:, i] + through)                 # d f_i / dz: A's row, and A, B, o's
    return f, np.stack(rows, axis=1), B                # dependence on z


def curvature(params, cfg, rng, relative_step=0.05, samples=4):
    """How far the one-step mean map is from linear, on the encoded valid Planar states.

    "taylor_error": PCC's local curvature made scale-free, E ||f(z + dz, a + da) - f(z, a)
    - J_z dz - J_a da||^2 / E ||J_z dz + J_a da||^2, with dz ~ N(0, (s relative_step)^2 I),
    s the RMS spread of the encoded states, da ~ N(0, (3 relative_step)^2 I), a uniform in
    the action box: 0 for a linear map. "A_spread": the RMS distance of A_t from its mean
    over the states, relative to the mean's norm: 0 when the dynamics are the same
    everywhere. -> {"taylor_error": float, "A_spread": float}."""
    pos, mu = latent_map(params, cfg)
    z = np.repeat(mu.astype(np.float64), samples, axis=0)
    a = rng.uniform(-planar.ACTION_BOUND, planar.ACTION_BOUND, (len(z), cfg.u_dim))
    p64 = {k: v.astype(np.float64) for k, v in params.items()}
    cfg64 = dataclasses.replace(cfg, dtype="float64")
    spread = np.sqrt(np.mean(np.sum((mu - mu.mean(axis=0)) ** 2, axis=1)))
    dz = rng.standard_normal(z.shape) * spread * relative_step
    da = rng.standard_normal(a.shape) * planar.ACTION_BOUND * relative_step
    f, Jz, Ja = transition_jacobians(p64, cfg64, z, a)
    f_moved = transition_jacobians(p64, cfg64, z + dz, a + da)[0]
    linear = _matvec(Jz, dz) + _matvec(Ja, da)
    error = np.sum((f_moved - f - linear) ** 2, axis=1)
    result = {"taylor_error": float(np.mean(error) / np.mean(np.sum(linear ** 2, axis=1)))}
    if TRANSITIONS[cfg.transition] is not None:
        result["A_spread"] = None
    else:
        A = transition_forward(p64, cfg64, mu.astype(np.float64))[0]
        mean_A = A.mean(axis=0)
        result["A_spread"] = float(np.sqrt(np.mean(np.sum((A - mean_A) ** 2, axis=(1, 2))))
                                   / np.linalg.norm(mean_A))
    return result
