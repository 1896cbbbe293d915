"""Control in the latent space: iLQR, the oracle, the protocol, the curvature measure."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

import mse2c
import control
import planar
from helpers import generic_problem, small_config


def linear_step(A, B, o):
    """A known linear latent system, as `latent_step` returns it, batched."""
    def step(z, a):
        P = len(z)
        return z @ A.T + a @ B.T + o, np.broadcast_to(A, (P,) + A.shape), \
            np.broadcast_to(B, (P,) + B.shape)
    return step


def lqr_plan(A, B, o, z0, goal, T, Q, R):
    """The exact minimiser of J over unbounded actions: z_t is affine in the stacked
    actions, so J is a quadratic in them; solve its normal equations. goal: (Z,) or a
    reference path (T, Z)."""
    Z, U = B.shape
    r = np.broadcast_to(goal, (T, Z))
    G = np.zeros((T, Z, T * U))        # z_t = c_t + G_t a
    c = np.zeros((T, Z))
    z, Gt = z0, np.zeros((Z, T * U))
    for t in range(T):
        Gt = A @ Gt
        Gt[:, t * U:(t + 1) * U] += B
        z = A @ z + o
        G[t], c[t] = Gt, z
    H = Q * sum(G[t].T @ G[t] for t in range(T)) + R * np.eye(T * U)
    g = Q * sum(G[t].T @ (c[t] - r[t]) for t in range(T))
    return np.linalg.solve(H, -g).reshape(T, U)


@pytest.mark.parametrize("reference", [False, True])
def test_ilqr_solves_a_linear_latent_system_to_the_lqr_optimum(reference):
    """Towards one goal, and along a reference path r_1..r_T (what the roadmap asks)."""
    rng = np.random.default_rng(0)
    A = np.array([[0.98, 0.1], [-0.05, 1.01]])
    B = np.array([[0.3, -0.1], [0.05, 0.25]])
    o = np.array([0.02, -0.01])
    z0, goal = np.array([0.5, -0.3]), np.array([-0.4, 0.6])
    if reference:
        goal = goal + np.cumsum(rng.uniform(-0.2, 0.2, (8, 2)), axis=0)
    settings = control.ControlSettings(horizon=8, iterations=2)
    plans = rng.uniform(-1, 1, (3, 8, 2))
    plan, path, cost = control.ilqr(linear_step(A, B, o), z0, goal, plans, settings, bound=1e9)
    expected = lqr_plan(A, B, o, z0, goal, 8, settings.Q, settings.R)
    np.testing.assert_allclose(plan, expected, rtol=1e-8, atol=1e-10)
    z = z0
    for t in range(8):                          # the path is the plan's rollout
        z = A @ z + B @ plan[t] + o
        np.testing.assert_allclose(path[t + 1], z, rtol=1e-10)
    assert cost == pytest.approx(settings.Q * np.sum((path[1:] - goal) ** 2)
                                 + settings.R * np.sum(plan ** 2), rel=1e-10)


def test_ilqr_keeps_every_action_inside_the_box():
    """A goal far away asks for large actions: every planned action is clamped to
    [-bound, bound], and the plan is still better than doing nothing."""
    A, B, o = np.eye(2), 0.1 * np.eye(2), np.zeros(2)
    settings = control.ControlSettings(horizon=6)
    plans = np.zeros((2, 6, 2))
    plan, path, cost = control.ilqr(linear_step(A, B, o), np.zeros(2), np.array([50.0, -50.0]),
                                  plans, settings, bound=3.0)
    assert np.abs(plan).max() <= 3.0
    assert np.allclose(plan, [3.0, -3.0])        # the bound is active on every step
    idle = settings.Q * 6 * (50 ** 2 + 50 ** 2)
    assert cost < idle


def test_initial_plans_hold_the_shifted_plan_zero_the_corners_and_random_ones():
    previous = np.arange(20, dtype=float).reshape(10, 2) / 10
    plans = control._initial_plans(previous, control.ControlSettings(), np.random.default_rng(0))
    assert plans.shape == (1 + 1 + 4 + 4, 10, 2)
    np.testing.assert_array_equal(plans[0, :9], previous[1:])
    assert not plans[1].any()
    assert {tuple(p[0]) for p in plans[2:6]} == {(-3, -3), (-3, 3), (3, -3), (3, 3)}
    assert np.abs(plans).max() <= 3.0


def transition_by_hand(params, cfg, z):
    """A_t, B_t, o_t at z (P, Z), written out from the parameters: the trunk's layers, each
    x W + b then a ReLU, and the linear heads (A = I + v r^T for rank1); the global
    transition's free matrices."""
    P, Z, U = len(z), cfg.z_dim, cfg.u_dim
    if cfg.transition == "global":
        return [np.broadcast_to(params[f"trans.{m}"], (P,) + params[f"trans.{m}"].shape)
                for m in "ABo"]
    h = z
    for i in range(len(cfg.transition_hidden)):
        h = np.maximum(h @ params[f"trans.{i}.W"] + params[f"trans.{i}.b"], 0.0)
    head = {name: h @ params[f"trans.{name}.W"] + params[f"trans.{name}.b"]
            for name in ("A", "v", "r", "B", "o") if f"trans.{name}.W" in params}
    if cfg.A_form == "full":
        A = head["A"].reshape(P, Z, Z)
    else:
        A = np.eye(Z) + head["v"][:, :, None] * head["r"][:, None, :]
    return A, head["B"].reshape(P, Z, U), head["o"]


def centred(fn, x, h):
    """Centred differences of fn(x)'s first output along each column of x (P, n), step h:
    -> (P, Z, n), to compare with a Jacobian."""
    columns = []
    for i in range(x.shape[1]):
        e = np.zeros(x.shape[1])
        e[i] = h
        columns.append((fn(x + e)[0] - fn(x - e)[0]) / (2 * h))
    return np.stack(columns, axis=2)


@pytest.mark.parametrize("transition, A_form", [("locally_linear", "full"),
                                                ("locally_linear", "rank1"), ("global", "full")])
def test_latent_step_is_the_mean_and_the_linearisation_e2cs_controller_uses(transition, A_form):
    """z' = A_t z + B_t a + o_t with F_z = A_t, F_a = B_t at z (E2C's controller: A_t is
    not dz'/dz, which also holds A_t's own dependence on z), against the transition written
    out from its parameters; F_a is also dz'/da, by centred differences."""
    cfg = small_config(K=1, transition=transition, A_form=A_form, u_dim=3)
    params, _, _, _ = generic_problem(cfg)
    rng = np.random.default_rng(1)
    z, a = rng.standard_normal((5, 2)), rng.standard_normal((5, 3))
    f, Fz, Fa = control.latent_step(params, cfg, z, a)
    A, B, o = transition_by_hand(params, cfg, z)
    np.testing.assert_allclose(Fz, A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Fa, B, rtol=1e-12, atol=1e-14)
    expected = np.array([A[n] @ z[n] + B[n] @ a[n] + o[n] for n in range(len(z))])
    np.testing.assert_allclose(f, expected, rtol=1e-12, atol=1e-14)
    numeric = centred(lambda a_: control.latent_step(params, cfg, z, a_), a, 1e-5)
    np.testing.assert_allclose(Fa, numeric, rtol=1e-7, atol=1e-9)
    if transition == "global":                     # linear in z too: F_z is dz'/dz
        numeric = centred(lambda z_: control.latent_step(params, cfg, z_, a), z, 1e-5)
        np.testing.assert_allclose(Fz, numeric, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("transition_init", mse2c.TRANSITION_INITS)
@pytest.mark.parametrize("u_dim", [1, 2, 3])
def test_latent_step_gives_the_nonlinear_transitions_jacobians(u_dim, transition_init):
    """f's Jacobians by its backward pass, against centred differences; U != Z exercises
    the skip B_init I (Z, U) in both directions."""
    cfg = small_config(K=1, transition="nonlinear", u_dim=u_dim,
                       transition_init=transition_init)
    params, _, _, _ = generic_problem(cfg)
    rng = np.random.default_rng(1)
    z, a = rng.standard_normal((4, 2)), rng.standard_normal((4, u_dim))
    f, Fz, Fa = control.latent_step(params, cfg, z, a)
    assert Fz.shape == (4, 2, 2) and Fa.shape == (4, 2, u_dim)
    np.testing.assert_allclose(Fz, centred(lambda z_: control.latent_step(params, cfg, z_, a),
                                           z, 1e-6), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(Fa, centred(lambda a_: control.latent_step(params, cfg, z, a_),
                                           a, 1e-6), rtol=1e-6, atol=1e-8)


def test_transition_jacobians_are_exact_for_the_locally_linear_map():
    """The Jacobian of A(z) z + B(z) a + o(z) includes how A, B, o change with z."""
    cfg = small_config(K=1)
    params, _, _, _ = generic_problem(cfg)
    rng = np.random.default_rng(2)
    z, a = rng.standard_normal((3, 2)), rng.standard_normal((3, 2))
    f, Jz, Ja = control.transition_jacobians(params, cfg, z, a)
    numeric = centred(lambda z_: control.transition_jacobians(params, cfg, z_, a), z, 1e-6)
    np.testing.assert_allclose(Jz, numeric, rtol=1e-6, atol=1e-8)
    assert not np.allclose(Jz, mse2c.transition_forward(params, cfg, z)[0])


def test_oracle_reaches_every_reachable_goal_with_valid_moves():
    """From a start in the top-left room, every 11th valid position (92, in all four
    quarters) is reachable, and each path is made of moves within the action box whose
    destinations are valid."""
    start = np.array([5, 5])
    goals = planar.valid_positions()[::11]
    lengths = []
    for goal in goals:
        path = planar.shortest_path(start, goal)
        assert path is not None and np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
        moves = np.diff(path, axis=0)
        assert np.abs(moves).max(initial=0) <= 3 and planar.is_valid(path).all()
        new, blocked = planar.step(path[:-1], moves.astype(float)) if len(moves) else (path[1:], [])
        assert np.array_equal(new, path[1:]) and not np.any(blocked)
        lengths.append(len(path) - 1)
    assert max(lengths) <= 20


def move_distances(start):
    """The fewest moves from start to every position, computed another way than by
    breadth-first search: relax d(p) = min over moves m of d(p - m) + 1 over the whole
    grid until nothing changes (Bellman-Ford on the move graph). -> (40, 40), [x, y]."""
    valid = planar.valid_positions()
    d = np.full((40, 40), np.inf)
    d[start[0], start[1]] = 0
    r = np.arange(-3, 4)
    moves = np.stack(np.meshgrid(r, r), -1).reshape(-1, 2)
    while True:
        before = d.copy()
        for m in moves:
            src = valid - m
            inside = planar.is_valid(src)
            d[valid[inside, 0], valid[inside, 1]] = np.minimum(
                d[valid[inside, 0], valid[inside, 1]], before[src[inside, 0], src[inside, 1]] + 1)
        if np.array_equal(before, d):
            return d


def test_oracle_path_is_the_fewest_moves():
    start = np.array([5, 5])
    d = move_distances(start)
    for goal in planar.valid_positions()[::37]:
        assert len(planar.shortest_path(start, goal)) - 1 == d[goal[0], goal[1]]
    # along a free row of the top-left room, 9 pixels take ceil(9 / 3) = 3 moves
    assert len(planar.shortest_path(np.array([2, 5]), np.array([11, 5]))) - 1 == 3


def test_shortest_path_rejects_invalid_positions():
    with pytest.raises(ValueError, match=r"goal must be one valid position"):
        planar.shortest_path(np.array([5, 5]), np.array([20, 5]))
    with pytest.raises(ValueError, match=r"start must be one valid position"):
        planar.shortest_path(np.array([0, 0]), np.array([5, 5]))


def test_protocol_tasks_and_the_oracle_score():
    """The oracle enters the goal's disc in the fewest moves m (against the Bellman-Ford
    distances), then stays in it: its score is exactly (steps + 1 - m) / steps."""
    starts, goals = control.control_tasks(50, np.random.default_rng(0))
    assert starts.min() >= 3 and starts.max() <= 7
    assert {tuple(g) for g in goals} == {(37, 37), (37, 3), (3, 37)}
    first, _ = control.control_tasks(3, np.random.default_rng(0))
    np.testing.assert_array_equal(first, starts[:3])        # the first tasks of any n agree
    settings = control.ControlSettings()
    valid = planar.valid_positions()
    for s, g in zip(starts[:6], goals[:6]):
        episode = control.oracle_episode(s, g, settings)
        d = move_distances(s)
        disc = valid[np.linalg.norm(valid - g, axis=1) <= settings.goal_radius]
        m = d[disc[:, 0], disc[:, 1]].min()
        assert episode["ends_in_goal"] and episode["final_distance"] == 0.0
        assert episode["score"] == pytest.approx((settings.steps + 1 - m) / settings.steps)
        assert np.abs(np.diff(episode["path"], axis=0)).max() <= 3


def test_bad_control_settings_raise_value_error_naming_the_field():
    with pytest.raises(ValueError, match="horizon: expected a positive int"):
        control.ControlSettings(horizon=0)
    with pytest.raises(ValueError, match="Q: expected a positive finite number"):
        control.ControlSettings(Q=-1.0)
    with pytest.raises(ValueError, match="random_plans: expected a non-negative int"):
        control.ControlSettings(random_plans=-1)
    with pytest.raises(ValueError, match="radius must be in"):
        planar.shortest_path(np.array([5, 5]), np.array([9, 9]), radius=5.0)


def test_ilqr_line_search_keeps_the_best_step_size_from_the_same_plan():
    """On a curved system, one iteration tries every step size of LINE_SEARCH from the same
    plan with the same gains: its result is the cheapest of those rollouts."""
    def curved(z, a):
        P = len(z)
        A = np.broadcast_to(np.eye(2), (P, 2, 2))
        B = np.broadcast_to(0.5 * np.eye(2), (P, 2, 2))
        return z + 0.5 * a + 0.3 * np.sin(3 * z), A, B        # a crude linearisation

    settings = control.ControlSettings(horizon=5, iterations=1)
    plans = np.random.default_rng(0).uniform(-1, 1, (1, 5, 2))
    z0, goal = np.zeros(2), np.array([2.0, -1.0])
    z, a, Fz, Fa = control._rollout(curved, z0[None], plans, 3.0)
    k, K = control.ilqr_backward(z, a, Fz, Fa, goal, settings)
    costs = [control._plan_cost(z, a, goal, settings)[0]]
    for alpha in control.LINE_SEARCH:
        trial = control._rollout(curved, z[:, 0], a, 3.0, k, K, z[:, :5], alpha)
        costs.append(control._plan_cost(trial[0], trial[1], goal, settings)[0])
    assert len(set(np.round(costs, 9))) == len(costs)          # the step sizes differ
    plan, path, cost = control.ilqr(curved, z0, goal, plans, settings, bound=3.0)
    assert cost == pytest.approx(min(costs), rel=1e-12)


def test_a_plan_that_runs_away_never_wins():
    """One initial plan sends the rollout to inf: iLQR returns a finite plan."""
    def explosive(z, a):
        P = len(z)
        out = z + a
        out[np.abs(a).max(axis=1) > 2.5] = np.inf             # large actions blow it up
        return out, np.broadcast_to(np.eye(2), (P, 2, 2)), np.broadcast_to(np.eye(2), (P, 2, 2))

    settings = control.ControlSettings(horizon=3, iterations=2)
    plans = np.stack([np.full((3, 2), 3.0), np.zeros((3, 2))])
    with np.errstate(invalid="ignore"):
        plan, path, cost = control.ilqr(explosive, np.zeros(2), np.array([1.0, 1.0]), plans,
                                      settings, bound=3.0)
    assert np.isfinite(cost) and np.all(np.isfinite(path))
    all_bad = np.stack([np.full((3, 2), 3.0)])
    with np.errstate(invalid="ignore"):
        cost = control.ilqr(explosive, np.zeros(2), np.array([9.0, 9.0]), all_bad, settings,
                          bound=3.0)[2]
    assert cost == np.inf


@pytest.mark.slow
def test_control_with_a_true_latent_space_reaches_an_open_goal_within_the_bounds():
    """The exact model (`exact_planar_model`), a Global E2C whose parameters are written
    down to be true on Planar: mu = 0.15 (x, y) and z' = z + 0.15 a. iLQR must take it to
    the goal and keep it there, every move in the box."""
    params, cfg = control.exact_planar_model()
    pos, mu = mse2c.latent_map(params, cfg)
    np.testing.assert_allclose(mu, 0.15 * pos, atol=1e-9)
    episode = control.control_episode(params, cfg, np.array([5, 5]), np.array([12, 10]),
                                    np.random.default_rng(0))
    assert np.abs(np.diff(episode["path"], axis=0)).max() <= 3
    assert episode["ends_in_goal"] and episode["score"] >= 0.9


def test_curvature_is_zero_for_a_global_model_and_positive_for_a_curved_one():
    rng = np.random.default_rng(0)
    flat = mse2c.Config(K=1, transition="global")
    params = mse2c.init_params(flat, rng)
    params["trans.A"] = np.array([[0.9, 0.2], [-0.1, 1.0]], np.float32)
    result = control.curvature(params, flat, np.random.default_rng(1))
    assert result["taylor_error"] < 1e-20 and result["A_spread"] == 0.0
    curved = mse2c.Config(K=1)
    params = {k: v * (3.0 if k.startswith("trans.") and k.endswith(".W") else 1.0)
              for k, v in mse2c.init_params(curved, rng).items()}
    result = control.curvature(params, curved, np.random.default_rng(1))
    assert result["taylor_error"] > 1e-6 and result["A_spread"] > 1e-3
    nonlinear = mse2c.Config(K=1, transition="nonlinear")
    result = control.curvature(mse2c.init_params(nonlinear, rng), nonlinear, np.random.default_rng(1))
    assert result["taylor_error"] > 1e-6 and result["A_spread"] is None


def quadratic_model():
    """A locally-linear model whose one-step mean is a known quadratic on Planar's states:
    the exact model's encoder, mu = 0.15 (x, y); a trunk h = z + 100 that no ReLU cuts on
    the states (nor near them); heads A_t = [[z_1, 0], [0, 1]], B_t = 0.15 I, o_t = 0. So
    f(z, a) = (z_1^2, z_2) + 0.15 a, and f(z + dz, a + da) - f - J dz - J da = (dz_1^2, 0)."""
    exact, _ = control.exact_planar_model()
    cfg = mse2c.Config(K=1, encoder_hidden=(2,), transition_hidden=(2,), dtype="float64")
    params = mse2c.init_params(cfg, np.random.default_rng(0))
    params.update({name: exact[name] for name in ("enc.0.W", "enc.0.b", "enc.1.W", "enc.1.b")})
    params["trans.0.W"], params["trans.0.b"] = np.eye(2), np.full(2, 100.0)
    params["trans.A.W"] = np.array([[1.0, 0, 0, 0], [0, 0, 0, 0]])
    params["trans.A.b"] = np.array([-100.0, 0, 0, 1])
    params["trans.B.W"], params["trans.B.b"] = np.zeros((2, 4)), 0.15 * np.eye(2).ravel()
    params["trans.o.W"], params["trans.o.b"] = np.zeros((2, 2)), np.zeros(2)
    return params, cfg


def test_the_quadratic_model_is_what_it_says():
    params, cfg = quadratic_model()
    pos, mu = mse2c.latent_map(params, cfg)
    np.testing.assert_allclose(mu, 0.15 * pos, atol=1e-9)
    z, a = mu[:5], np.full((5, 2), 2.0)
    f, _, _ = control.latent_step(params, cfg, z, a)
    np.testing.assert_allclose(f, np.column_stack([z[:, 0] ** 2, z[:, 1]]) + 0.3, rtol=1e-12)


def test_taylor_error_is_second_order_halving_the_step_quarters_it():
    """On a map that is exactly quadratic the remainder is exactly second order: halving
    relative_step (the same draws, scaled) divides the ratio by 4, to 1e-9."""
    params, cfg = quadratic_model()
    errors = [control.curvature(params, cfg, np.random.default_rng(3), relative_step=s)
              ["taylor_error"] for s in (0.08, 0.04, 0.02)]
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=1e-9)
    assert errors[1] / errors[2] == pytest.approx(4.0, rel=1e-9)


def test_taylor_error_is_the_remainders_power_over_the_linear_terms():
    """Its value on the quadratic model, worked out: with dz ~ N(0, (s r)^2 I), s the RMS
    spread of the states, and da ~ N(0, (3 r)^2 I), the remainder (dz_1^2, 0) has mean
    power 3 (s r)^4 and J dz + J da = (2 z_1 dz_1 + 0.15 da_1, dz_2 + 0.15 da_2) has
    (s r)^2 (4 E z_1^2 + 1) + 2 (0.15 * 3 r)^2. Within 15 %: the 4 samples per state
    are random (the fourth moment's estimate, about 5 % standard error)."""
    params, cfg = quadratic_model()
    _, mu = mse2c.latent_map(params, cfg)
    s2 = np.mean(np.sum((mu - mu.mean(axis=0)) ** 2, axis=1))
    r = 0.05
    expected = 3 * (s2 * r * r) ** 2 / (s2 * r * r * (4 * np.mean(mu[:, 0] ** 2) + 1)
                                        + 2 * (0.15 * 3 * r) ** 2)
    result = control.curvature(params, cfg, np.random.default_rng(0), relative_step=r)
    assert result["taylor_error"] == pytest.approx(expected, rel=0.15)


def test_a_spread_of_a_transition_whose_spread_is_known():
    """A_t = [[z_1, 0], [0, 1]] over the states z = 0.15 (x, y): the RMS distance from its
    mean is the spread of z_1, the mean's norm sqrt(mean(z_1)^2 + 1)."""
    params, cfg = quadratic_model()
    z1 = 0.15 * planar.valid_positions()[:, 0]
    result = control.curvature(params, cfg, np.random.default_rng(0))
    assert result["A_spread"] == pytest.approx(np.std(z1) / np.hypot(np.mean(z1), 1.0), rel=1e-9)


def scaled_latent_space(params, cfg, c):
    """The same model in a latent space scaled by c: the encoder's means times c, and the
    transition f'(z, a) = c f(z / c, a): the trunk's first weights over c, B and o's heads
    times c; A's unchanged."""
    scaled = {k: v.copy() for k, v in params.items()}
    last, Z = len(cfg.encoder_hidden), cfg.z_dim
    scaled[f"enc.{last}.W"][:, :Z] *= c
    scaled[f"enc.{last}.b"][:Z] *= c
    scaled["trans.0.W"] /= c
    for head in ("B", "o"):
        scaled[f"trans.{head}.W"] *= c
        scaled[f"trans.{head}.b"] *= c
    return scaled


def test_curvature_is_unchanged_by_the_scale_of_the_latent_space():
    """Both numbers are relative (dz is a share of the states' spread, A_spread over the
    mean's norm): a curved model and its latent space scaled by 3.7 give the same."""
    cfg = mse2c.Config(K=1, dtype="float64")
    params = {k: v * (3.0 if k.startswith("trans.") and k.endswith(".W") else 1.0)
              for k, v in mse2c.init_params(cfg, np.random.default_rng(0)).items()}
    scaled = scaled_latent_space(params, cfg, 3.7)
    _, mu = mse2c.latent_map(params, cfg)
    np.testing.assert_allclose(mse2c.latent_map(scaled, cfg)[1], 3.7 * mu, rtol=1e-12)
    z, a = mu[:7], np.ones((7, 2))
    np.testing.assert_allclose(control.latent_step(scaled, cfg, 3.7 * z, a)[0],
                               3.7 * control.latent_step(params, cfg, z, a)[0], rtol=1e-10)
    before = control.curvature(params, cfg, np.random.default_rng(1))
    after = control.curvature(scaled, cfg, np.random.default_rng(1))
    assert before["taylor_error"] > 1e-6
    assert after["taylor_error"] == pytest.approx(before["taylor_error"], rel=1e-8)
    assert after["A_spread"] == pytest.approx(before["A_spread"], rel=1e-8)


# --- the roadmap ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def walks():
    """Random walks as many as the training split's, of its kind: x (3000, 11, D), u, pos;
    they visit every valid position."""
    return planar.sample_trajectories(3000, 10, np.random.default_rng(0))


def test_roadmap_has_a_node_per_distinct_image_and_an_edge_per_observed_move(walks):
    """With the exact model a node's latent mean is 0.15 times its position, so the
    roadmap can be read back as positions: one node per distinct position visited, one
    edge per move the walks made (staying put is none)."""
    x, _, pos = walks
    roadmap = control.latent_roadmap(*control.exact_planar_model(), x)
    where = np.round(roadmap.nodes / 0.15).astype(int)
    np.testing.assert_allclose(roadmap.nodes, 0.15 * where, atol=1e-9)
    distinct = np.unique(pos.reshape(-1, 2), axis=0)
    assert len(roadmap.nodes) == len(distinct) == 1010
    np.testing.assert_array_equal(np.unique(where, axis=0), distinct)
    observed = {(tuple(p), tuple(q)) for p, q in zip(pos[:, :-1].reshape(-1, 2),
                                                     pos[:, 1:].reshape(-1, 2))
                if tuple(p) != tuple(q)}
    i, j = np.nonzero(roadmap.moves)
    assert {(tuple(where[a]), tuple(where[b])) for a, b in zip(i, j)} == observed


def test_moves_to_counts_the_fewest_observed_moves_and_route_follows_them(walks):
    """Hop counts against Bellman-Ford relaxation over the edge list; a route goes down
    them one observed move at a time and ends on the goal."""
    roadmap = control.latent_roadmap(*control.exact_planar_model(), walks[0])
    goal = 0
    hops = control.moves_to(roadmap, goal)
    d = np.full(len(hops), np.inf)
    d[goal] = 0
    i, j = np.nonzero(roadmap.moves)
    while True:
        before = d.copy()
        np.minimum.at(d, i, before[j] + 1)
        if np.array_equal(before, d):
            break
    np.testing.assert_array_equal(hops, d)
    start = int(np.argmax(np.where(np.isfinite(hops), hops, -1)))      # the farthest node
    path = control.route(roadmap, hops, start, 100)
    assert len(path) == hops[start] > 5 and path[-1] == goal
    steps = [start] + path
    assert all(roadmap.moves[a, b] for a, b in zip(steps, steps[1:]))
    for a, b in zip(steps, steps[1:]):          # of the equal next moves, the shortest
        equal = np.flatnonzero(roadmap.moves[a] & (hops == hops[b]))
        lengths = np.linalg.norm(roadmap.nodes[equal] - roadmap.nodes[a], axis=1)
        assert np.linalg.norm(roadmap.nodes[b] - roadmap.nodes[a]) == lengths.min()
    assert control.route(roadmap, hops, start, 3) == path[:3]
    assert control.route(roadmap, hops, goal, 3) == []


@pytest.mark.slow
def test_the_roadmap_takes_the_exact_model_round_the_wall_where_ilqr_stops(walks):
    """From the top-left room to (37, 3) the straight line meets the wall x = 16..24; with
    a perfect model iLQR stops there, the roadmap's route goes through the centre."""
    params, cfg = control.exact_planar_model()
    roadmap = control.latent_roadmap(params, cfg, walks[0])
    start, goal = np.array([7, 6]), np.array([37, 3])
    plain = control.control_episode(params, cfg, start, goal, np.random.default_rng(0))
    assert plain["final_distance"] > 10 and plain["score"] == 0.0
    routed = control.control_episode(params, cfg, start, goal, np.random.default_rng(0),
                                   control.ROADMAP_SETTINGS, roadmap)
    assert routed["ends_in_goal"] and np.abs(np.diff(routed["path"], axis=0)).max() <= 3
    assert routed["score"] >= 0.9 * control.oracle_episode(start, goal)["score"]


# --- tasks anywhere, whole moves, blocked moves -------------------------------------------

def test_tasks_anywhere_are_valid_pairs_at_least_min_moves_apart_and_reproducible():
    starts, goals = control.anywhere_tasks(16, np.random.default_rng(0))
    assert starts.shape == goals.shape == (16, 2) and starts.dtype == np.int64
    assert planar.is_valid(starts).all() and planar.is_valid(goals).all()
    moves = [len(planar.shortest_path(s, g)) - 1 for s, g in zip(starts, goals)]
    assert min(moves) == control.MIN_MOVES                  # the bound is reached, not passed
    assert len({tuple(s) for s in starts}) == 16            # anywhere: not a few corners
    assert planar.in_passage(starts).any() and (~planar.in_passage(goals)).any()
    first = control.anywhere_tasks(4, np.random.default_rng(0))
    for mine, theirs in zip(first, (starts, goals)):
        np.testing.assert_array_equal(mine, theirs[:4])     # the first tasks of any n agree
    far = control.anywhere_tasks(3, np.random.default_rng(1), min_moves=12)
    assert min(len(planar.shortest_path(s, g)) - 1 for s, g in zip(*far)) >= 12
    with pytest.raises(ValueError, match="protocol: expected one of"):
        control.control_report(*control.exact_planar_model(), protocol="centre")


def test_passages_are_where_the_rooms_meet():
    """281 positions in the bands along the walls; every shortest path from one room to
    another runs through them, and none within a room needs them."""
    pos = planar.valid_positions()
    passage = planar.in_passage(pos)
    assert passage.sum() == 281
    assert planar.in_passage(np.array([[20, 20], [3, 20], [36, 20], [15, 5], [25, 33]])).all()
    assert not planar.in_passage(np.array([[8, 8], [14, 5], [26, 33], [33, 9]])).any()
    rooms = {(0, 0): [8, 8], (1, 0): [32, 8], (0, 1): [8, 32], (1, 1): [32, 32]}
    for a, start in rooms.items():
        for b, goal in rooms.items():
            path = planar.shortest_path(np.array(start), np.array(goal))
            assert planar.in_passage(path).any() == (a != b), (a, b)


def reflected_exact_model():
    """The exact model with its transition turned round: z' = z - 0.15 a, every move
    predicted as its opposite."""
    params, cfg = control.exact_planar_model()
    params = dict(params)
    params["trans.B"] = -params["trans.B"]
    return params, cfg


def test_diagnosis_of_the_exact_model_and_of_one_whose_every_prediction_is_known():
    """Exact: every move predicted exactly. Turned round (z' = z - 0.15 a): the error of
    move m is 2 |m| grid steps, the move predicted nearest any landing p + m is -m (always
    wrong), and it is blocked where p - m is not valid; counted here position by position."""
    params, cfg = control.exact_planar_model()
    walks = planar.sample_trajectories(200, 10, np.random.default_rng(0))
    data = SimpleNamespace(train=SimpleNamespace(pos=walks[2]))
    exact = control.diagnosis(params, cfg, data)
    for region in exact.values():
        assert region["prediction_error"] < 1e-12 and region["wrong_move"] == 0.0
        assert region["blocked_choice"] == 0.0 and region["grid_step"] == pytest.approx(1.0)
    pos = planar.valid_positions()
    counts = {tuple(p): 0 for p in pos}
    for p in walks[2][:, :-1].reshape(-1, 2):
        counts[tuple(p)] += 1
    passage = planar.in_passage(pos)
    mean = np.mean(list(counts.values()))
    for name, region in (("passages", passage), ("rooms", ~passage)):
        assert exact[name]["coverage"] == pytest.approx(
            np.mean([counts[tuple(p)] for p in pos[region]]) / mean)

    turned = control.diagnosis(*reflected_exact_model())
    assert "coverage" not in turned["rooms"]
    valid = {tuple(p) for p in pos}
    for name, region in (("passages", passage), ("rooms", ~passage)):
        errors, blocked = [], []
        for x, y in pos[region]:
            for dx in range(-3, 4):
                for dy in range(-3, 4):
                    if (dx, dy) != (0, 0) and (x + dx, y + dy) in valid:
                        errors.append(2 * np.hypot(dx, dy))
                        blocked.append((x - dx, y - dy) not in valid)
        assert turned[name]["prediction_error"] == pytest.approx(np.mean(errors), rel=1e-9)
        assert turned[name]["wrong_move"] == 1.0
        assert turned[name]["blocked_choice"] == pytest.approx(np.mean(blocked))
        assert 0 < turned[name]["blocked_choice"] < 1


def exact_step():
    params, cfg = control.exact_planar_model()
    return lambda z, a: control.latent_step(params, cfg, z, a)


def test_whole_move_plan_takes_the_move_the_model_rates_best_and_never_a_blocked_one():
    """With the exact model and the reference one move (2, -1) away, then held there, the
    best whole move is (2, -1); with it blocked, one of its neighbours, and none blocked."""
    settings = control.ROADMAP_SETTINGS
    z0 = 0.15 * np.array([10.0, 10.0])
    reference = np.repeat((z0 + 0.15 * np.array([2.0, -1.0]))[None], settings.horizon, axis=0)
    plan = np.full((settings.horizon, 2), 0.2)                 # rounds to no move at all
    best = control.whole_move_plan(exact_step(), z0, reference, plan, set(), settings)
    assert tuple(best[0]) == (2.0, -1.0)
    np.testing.assert_allclose(best[1:], 0.0, atol=0.05)       # and then it stays
    blocked = {(2, -1), (2, 0)}
    other = control.whole_move_plan(exact_step(), z0, reference, plan, blocked, settings)
    move = tuple(int(m) for m in other[0])
    assert move not in blocked and np.array_equal(other[0], np.round(other[0]))
    assert abs(move[0] - 2) + abs(move[1] + 1) == 1            # a neighbour of (2, -1)
    here = np.repeat(z0[None], settings.horizon, axis=0)       # already where it should be:
    kept = control.whole_move_plan(exact_step(), z0, here, plan, set(), settings, stay=True)
    assert tuple(kept[0]) == (0.0, 0.0)                        # it stays at the goal image,
    moved = control.whole_move_plan(exact_step(), z0, here, plan, set(), settings)
    assert tuple(moved[0]) != (0.0, 0.0)                       # nowhere else


def test_a_controller_that_remembers_blocked_moves_never_repeats_one(monkeypatch):
    """Plain iLQR with the exact model from (14, 8) to (26, 8): the straight move right runs
    into the wall. Without the memory it is tried again and again; with it, never twice
    from the same image. Both count what the world blocked: the moves the world itself
    reports blocked (planar.step's second output), recorded here as the episode runs."""
    params, cfg = control.exact_planar_model()
    start, goal = np.array([14, 8]), np.array([26, 8])
    settings = control.ControlSettings(steps=12, iterations=2)
    world, moves = planar.step, []

    def watched(pos, u):                               # every move the episode makes
        new, blocked = world(pos, u)
        moves.append((tuple(np.asarray(pos)), tuple(np.rint(u).astype(int)), bool(blocked)))
        return new, blocked

    monkeypatch.setattr(planar, "step", watched)
    forgetful = control.control_episode(params, cfg, start, goal, np.random.default_rng(0),
                                        settings)
    assert len(moves) == settings.steps
    blocked = [(pos, move) for pos, move, was in moves if was]
    assert forgetful["blocked"] == len(blocked) >= 8
    assert forgetful["repeated"] == len(blocked) - len(set(blocked))
    moves.clear()
    careful = control.control_episode(params, cfg, start, goal, np.random.default_rng(0),
                                      dataclasses.replace(settings, remember_blocked=True))
    blocked = [(pos, move) for pos, move, was in moves if was]
    assert careful["blocked"] == len(blocked) >= 1
    assert len(set(blocked)) == len(blocked) and careful["repeated"] == 0


def test_a_task_runs_the_same_alone_as_in_the_report():
    """Each task's episode has a generator of its own (`episode_rng`): run alone, it is the
    report's episode."""
    params, cfg = control.exact_planar_model()
    settings = control.ControlSettings(steps=5, iterations=1)
    report = control.control_report(params, cfg, 3, seed=4, settings=settings, keep=3,
                                    protocol="anywhere")
    starts, goals = (np.array(report["tasks"][k]) for k in ("starts", "goals"))
    alone = control.control_episode(params, cfg, starts[2], goals[2], control.episode_rng(4, 2),
                                    settings)
    np.testing.assert_array_equal(alone["path"], report["episodes"][2]["path"])
    np.testing.assert_array_equal(alone["plan"], report["episodes"][2]["plan"])
    far = [i for i, e in enumerate(report["episodes"])          # measured from the paths
           if np.hypot(*(e["path"][-1] - goals[i])) > settings.goal_radius]
    assert report["model"]["failed"] == far


def test_ilqr_gives_a_plan_whose_model_is_not_finite_no_gains_and_the_others_theirs():
    """A plan whose linearisation holds inf (a model run away) gets zero gains where its
    quadratic model is not finite and finite ones elsewhere, not a singular Q_uu that stops
    the solver; the finite plans get the gains they get without it."""
    A, B = np.eye(2), 0.5 * np.eye(2)
    z, a, Fz, Fa = control._rollout(linear_step(A, B, np.zeros(2)), np.zeros((2, 2)),
                                    np.random.default_rng(0).uniform(-1, 1, (2, 4, 2)), 3.0)
    Fa = Fa.copy()
    Fa[1, 2] = np.inf
    settings = control.ControlSettings(horizon=4)
    with np.errstate(invalid="ignore"):
        k, K = control.ilqr_backward(z, a, Fz, Fa, np.ones(2), settings)
    assert np.all(k[1, 2] == 0) and np.all(K[1, 2] == 0)
    assert np.isfinite(k).all() and np.isfinite(K).all()
    k0, K0 = control.ilqr_backward(z[:1], a[:1], Fz[:1], Fa[:1], np.ones(2), settings)
    np.testing.assert_array_equal(k[0], k0[0])
    np.testing.assert_array_equal(K[0], K0[0])


def test_ilqr_gives_a_plan_whose_q_uu_is_singular_in_floating_point_no_gains_and_the_others_theirs():
    """A finite linearisation so large (a collapsed model's B_t) that Q_uu's damping is lost
    to round-off makes Q_uu exactly singular: that plan gets zero gains at that step, the
    others the gains they get alone."""
    A, B = np.eye(2), 0.5 * np.eye(2)
    z, a, Fz, Fa = control._rollout(linear_step(A, B, np.zeros(2)), np.zeros((2, 2)),
                                    np.random.default_rng(1).uniform(-1, 1, (2, 4, 2)), 3.0)
    Fa = Fa.copy()
    Fa[1, 3] = 1e12 * np.ones((2, 2))                       # rank one: Q_uu = c [[1, 1], [1, 1]]
    settings = control.ControlSettings(horizon=4)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(2 * settings.R * np.eye(2) + Fa[1, 3].T @ (2 * settings.Q * Fa[1, 3]),
                        np.ones(2))
    k, K = control.ilqr_backward(z, a, Fz, Fa, np.ones(2), settings)
    assert np.all(k[1, 3] == 0) and np.all(K[1, 3] == 0)
    assert np.isfinite(k).all() and np.isfinite(K).all()
    k0, K0 = control.ilqr_backward(z[:1], a[:1], Fz[:1], Fa[:1], np.ones(2), settings)
    np.testing.assert_array_equal(k[0], k0[0])
    np.testing.assert_array_equal(K[0], K0[0])


def test_whole_move_plan_stands_still_when_every_move_is_blocked_and_tasks_need_a_reachable_distance():
    settings = control.ROADMAP_SETTINGS
    z0 = 0.15 * np.array([10.0, 10.0])
    every = {(dx, dy) for dx in range(-3, 4) for dy in range(-3, 4)}
    plan = np.full((settings.horizon, 2), 1.0)
    stuck = control.whole_move_plan(exact_step(), z0, z0 + 0.3, plan, every, settings)
    assert tuple(stuck[0]) == (0.0, 0.0) and np.array_equal(stuck[1:], plan[1:])
    with pytest.raises(ValueError, match="min_moves: expected a distance that pairs of valid"):
        control.anywhere_tasks(1, np.random.default_rng(0), min_moves=100)
    with pytest.raises(ValueError, match="min_moves: expected a positive int"):
        control.anywhere_tasks(1, np.random.default_rng(0), min_moves=0)
