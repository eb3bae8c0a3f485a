"""The certified RMSE floor (jaxtrack/floor.py, docs/BOUNDS.md): the plant's distance
budget against linear programs and random commands, the certificate against an
independent scipy solve, and the floor against every controller."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog, minimize

import jaxtrack as jt
from jaxtrack import disturbances as dist
from jaxtrack import floor, floor_solver
from jaxtrack.evaluation import cell_key
from jaxtrack.robot import RobotParams, actuate, actuator_init, dynamic_step, plant_init
from jaxtrack.rollout import initial_pose, random_offsets

ROBOT = RobotParams()
LP_HORIZON = 120


def _applied_displacement(robot, commands, mass_scale=1.0):
    """x-displacement per sample of the dynamic plant (heading 0) for APPLIED commands."""
    load = jt.robot.nominal_load(robot).replace(mass=jnp.float32(robot.mass * mass_scale))

    def body(state, u):
        new = dynamic_step(robot, state, jnp.stack([u, 0.0]), load)
        return new, new.x - state.x

    return jax.lax.scan(body, plant_init(jnp.zeros(3)), commands)[1]


def _admissible_polytope(robot, horizon):
    """``|u_j| <= v_max`` and ``|u_j - u_{j-1}| <= a_max Ts`` with ``u_{-1} = 0``."""
    diff = np.eye(horizon) - np.eye(horizon, k=-1)
    a_ub = np.vstack([diff, -diff])
    b_ub = np.full(2 * horizon, robot.a_max * robot.ts)
    return a_ub, b_ub, [(-robot.v_max, robot.v_max)] * horizon


def _displacement_map(mass_scale=1.0):
    """The plant below the torque limit is linear in the applied command."""
    jac = jax.jacfwd(lambda u: _applied_displacement(ROBOT, u, mass_scale))(jnp.zeros(LP_HORIZON))
    return np.asarray(jac, np.float64)


@pytest.fixture(scope="module")
def displacement_map():
    return _displacement_map()


def test_straight_run_arc_length_is_the_plants_displacement():
    commands = floor.fastest_command(ROBOT, 200)
    arc = floor.floor_profile(ROBOT, 200)
    np.testing.assert_allclose(arc, _applied_displacement(ROBOT, commands), rtol=1e-5, atol=1e-9)
    # the velocity loop overshoots the saturated command: more than the kinematic ramp
    assert float(jnp.sum(arc)) > float(jnp.sum(commands)) * ROBOT.ts + 1e-3


@pytest.mark.parametrize("scenario", ["nominal", "heavy"])
@pytest.mark.slow
def test_lp_no_command_sequence_covers_more_than_the_budget(displacement_map, scenario):
    """The ramp maximises the cumulative displacement along a line at every time, also
    for the heavy stress cell's 1.3 x mass under the nominal loop."""
    budget = floor.distance_budget(ROBOT, LP_HORIZON + 1, scenario)
    if scenario != "nominal":
        displacement_map = _displacement_map(dist.scenario(scenario).mass_factor)
    cumulative = np.cumsum(displacement_map, axis=0)
    a_ub, b_ub, bounds = _admissible_polytope(ROBOT, LP_HORIZON)
    for k in range(0, LP_HORIZON, 7):
        lp = linprog(-cumulative[k], A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
        assert lp.status == 0
        assert -lp.fun <= budget[k + 1] * (1 + 1e-6) + 1e-9
        assert -lp.fun >= budget[k + 1] * (1 - 1e-5)  # and the ramp attains it


def test_lp_the_ramp_profile_is_not_a_per_sample_bound(displacement_map):
    """After the overshoot, a later ramp moves farther in one sample than the settled
    profile: only the cumulative budget is valid (docs/BOUNDS.md)."""
    profile = np.asarray(floor.floor_profile(ROBOT, LP_HORIZON), np.float64)
    a_ub, b_ub, bounds = _admissible_polytope(ROBOT, LP_HORIZON)
    k = LP_HORIZON - 1
    lp = linprog(-displacement_map[k], A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert -lp.fun > profile[k] * 1.01


@pytest.mark.slow
def test_lp_the_velocity_loop_never_reaches_the_torque_limit():
    """Linearity (and so the LP) needs unclipped torques for EVERY admissible command:
    the largest force and moment the loop asks for, each maximised by an LP."""
    horizon = 150

    def efforts(v_cmd, w_cmd):
        load = jt.robot.nominal_load(ROBOT)

        def body(state, u):
            tau, _ = jt.robot.velocity_loop(ROBOT, state, u)
            return dynamic_step(ROBOT, state, u, load), jnp.stack(tau)

        torques = jax.lax.scan(body, plant_init(jnp.zeros(3)), jnp.stack([v_cmd, w_cmd], -1))[1]
        return torques[-1]  # (right, left) at the last sample

    zero = jnp.zeros(horizon)
    jv = np.asarray(jax.jacfwd(efforts, 0)(zero, zero), np.float64)
    jw = np.asarray(jax.jacfwd(efforts, 1)(zero, zero), np.float64)
    worst = 0.0
    for jac, limit, rate in ((jv, ROBOT.v_max, ROBOT.a_max), (jw, ROBOT.w_max, ROBOT.alpha_max)):
        a_ub, b_ub, _ = _admissible_polytope(ROBOT.replace(a_max=rate), horizon)
        lp = linprog(-jac[0], A_ub=a_ub, b_ub=b_ub, bounds=[(-limit, limit)] * horizon)
        worst += -lp.fun
    assert worst < 0.5 * ROBOT.torque_max


@pytest.mark.parametrize("scenario", ["nominal", "params", "force", "latency-5", "lag", "heavy"])
@pytest.mark.slow
def test_random_admissible_commands_stay_within_the_budget(scenario):
    """Property: random raw commands (turning, reversing, saturating) through actuate and
    the dynamic plant never cover more distance than the budget by any sample; for the
    stress cells, through their true plant (docs/BOUNDS.md, "Stress cells")."""
    steps, robots = 500, 48
    sc = dist.scenario(scenario)
    budget = floor.distance_budget(ROBOT, steps + 1, sc)
    robot = dist.true_robot(sc, ROBOT)
    keys = jax.random.split(jax.random.key(3), robots)

    def run(key):
        k_cmd, k_hold, k_dist = jax.random.split(key, 3)
        levels = jax.random.uniform(k_cmd, (steps // 25 + 1, 2), minval=-1.5, maxval=1.5)
        raw = jnp.repeat(levels, 25, axis=0)[:steps] * jnp.array([ROBOT.v_max, ROBOT.w_max])
        flip = jax.random.bernoulli(k_hold, 0.5)
        raw = jnp.where(flip, jnp.abs(raw), raw)  # half the robots never ask to reverse
        draw = dist.draw(sc, k_dist, steps * ROBOT.ts)

        def body(carry, x):
            state, act = carry
            k, u_raw = x
            u, act = actuate(robot, act, u_raw)
            load = dist.body_load(sc, draw, ROBOT, k * ROBOT.ts, state.theta)
            new = dynamic_step(robot, state, u, load)
            return (new, act), jnp.hypot(new.x - state.x, new.y - state.y)

        init = (plant_init(jnp.zeros(3)), actuator_init(robot))
        return jax.lax.scan(body, init, (jnp.arange(steps, dtype=jnp.float32), raw))[1]

    covered = np.cumsum(np.asarray(jax.jit(jax.vmap(run))(keys), np.float64), axis=1)
    assert np.all(covered <= budget[1:] * (1 + 1e-6) + 1e-7)


@pytest.mark.slow
def test_budget_orders_the_scenarios():
    steps = 800
    nominal = floor.distance_budget(ROBOT, steps)
    np.testing.assert_array_equal(floor.distance_budget(ROBOT, steps, "noise"), nominal)
    assert np.all(floor.distance_budget(ROBOT, steps, "params") >= nominal)
    force = floor.distance_budget(ROBOT, steps, "force")
    assert force[-1] > nominal[-1] + 0.01 and np.all(force[:190] == nominal[:190])
    # Stress cells: latency and lag keep the nominal budget (docs/BOUNDS.md).
    for name in ("latency-5", "lag"):
        np.testing.assert_array_equal(floor.distance_budget(ROBOT, steps, name), nominal)
    assert all(floor.is_certified_for(name, duration=8.0) for name in dist.ALL_SCENARIOS)


def test_the_lagged_plant_covers_less_than_the_nominal_budget():
    """The fastest command ramp through the 0.1 s actuator lag stays within (and well
    below, early on) the nominal budget the lag cell's floor uses."""
    steps = 600
    budget = floor.distance_budget(ROBOT, steps + 1)
    lagged = dist.true_robot(dist.scenario("lag"), ROBOT)
    load = jt.robot.nominal_load(ROBOT)

    def body(state, u):
        new = dynamic_step(lagged, state, jnp.stack([u, 0.0]), load)
        return new, new.x - state.x

    commands = floor.fastest_command(ROBOT, steps)
    moved = jax.jit(lambda c: jax.lax.scan(body, plant_init(jnp.zeros(3)), c)[1])(commands)
    covered = np.cumsum(np.asarray(moved, np.float64))
    assert np.all(covered <= budget[1:] * (1 + 1e-6) + 1e-7)
    assert covered[99] < budget[100] - 0.02


def _scipy_relaxation(x0, ref, budget, v_scale):
    """The same convex problem in one dimension, solved independently: a start ``x0`` on
    the reference's line, variables ``p_1..p_n`` and ``a_j >= |p_{j+1} - p_j|`` (in units
    of ``v_scale``) with ``sum_{j<k} a_j <= C_k``, a quadratic program for SLSQP. Returns
    the objective at scipy's point, which is checked to be feasible."""
    n = ref.shape[0] - 1
    diff = np.eye(n) - np.eye(n, k=-1)
    a = np.vstack(
        [
            np.hstack([-diff, v_scale * np.eye(n)]),
            np.hstack([diff, v_scale * np.eye(n)]),
            np.hstack([np.zeros((n, n)), -v_scale * np.tril(np.ones((n, n)))]),
        ]
    )
    e0 = np.zeros(n)
    e0[0] = x0
    b = np.concatenate([e0, -e0, budget[1:]])
    res = minimize(
        lambda z: (x0 - ref[0]) ** 2 + np.sum((z[:n] - ref[1:]) ** 2),
        np.concatenate([np.full(n, x0), np.zeros(n)]),
        jac=lambda z: np.concatenate([2 * (z[:n] - ref[1:]), np.zeros(n)]),
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda z: a @ z + b, "jac": lambda z: a}],
        options={"maxiter": 500, "ftol": 1e-16},
    )
    assert np.all(a @ res.x + b >= -1e-12)
    return res.fun


@pytest.mark.slow
def test_certificate_bounds_an_independent_scipy_optimum():
    """Starts behind, on, just ahead of (passed after 0.25 s) and ahead of a line
    reference: the certified lower bound is below
    scipy's (feasible) optimum and the relaxed trajectory reaches it."""
    reference = jt.references.line(speed=0.2)
    x0 = np.array([-0.25, 0.0, 0.05, 0.2])
    steps = 40
    result = floor.certified_floor(
        reference, np.stack([x0, np.zeros(4)], -1), duration=steps * ROBOT.ts, iterations=80
    )
    budget = floor.distance_budget(ROBOT, steps)
    ref = np.asarray(jax.vmap(reference.position)(jnp.arange(steps) * ROBOT.ts), np.float64)
    for i in range(4):
        optimum = _scipy_relaxation(x0[i], ref[:, 0], budget, ROBOT.v_max * ROBOT.ts)
        lower = steps * float(result.rmse_floor[i]) ** 2
        relaxed = steps * float(result.relaxed_rmse[i]) ** 2
        assert lower <= optimum + 1e-12
        assert relaxed == pytest.approx(optimum, rel=1e-6)
        # the certificate is a valid bound from ANY increments, not only near the optimum
        with jax.enable_x64(True):
            p0 = jnp.asarray([x0[i], 0.0], jnp.float64)
            for d in (jnp.zeros((steps - 1, 2)), jnp.full((steps - 1, 2), 1e-3)):
                d = jnp.asarray(d, jnp.float64)
                r, c = jnp.asarray(ref), jnp.asarray(budget)
                bound = floor_solver.objective(p0, d, r) - floor_solver.duality_gap(p0, d, r, c)
                assert float(bound) <= optimum + 1e-12


@pytest.fixture(scope="module")
def test_cell(feasible_references):
    """An evaluation-like cell: the evaluation's offsets, 8 robots, 15 s."""
    reference = feasible_references["circle"]
    k_offset, _ = jax.random.split(cell_key(0, "circle", "feasible"))
    offsets = random_offsets(k_offset, 8)
    starts = jax.vmap(lambda o: initial_pose(reference, o)[:2])(offsets)
    return reference, offsets, np.asarray(starts)


@pytest.mark.parametrize("scenario", ["nominal", "force", "latency-5", "lag", "heavy"])
@pytest.mark.slow
def test_floor_is_below_every_controller_on_every_robot(test_cell, scenario):
    reference, offsets, starts = test_cell
    result = floor.certified_floor(reference, starts, duration=15.0, scenario=scenario)
    assert result.certified
    assert np.all(result.gap_rel <= 0.01)
    controllers = {
        "kanayama": jt.controllers.kanayama(),
        "smc": jt.controllers.smc(),
        "lqr": jt.controllers.lqr(),
        "pd": jt.controllers.pd(),
        "nnfz": jt.controllers.nnfz(),
    }
    if scenario != "nominal":
        controllers = {"kanayama": controllers["kanayama"]}
    for name, controller in controllers.items():
        rollout = jt.simulate(
            controller,
            reference,
            duration=15.0,
            scenario=scenario,
            initial_offset=offsets,
            robots=8,
        )
        rmse = np.asarray(jt.metrics.summarize(rollout)["rmse"])
        assert np.all(result.rmse_floor <= rmse), name


@pytest.mark.slow
def test_a_short_first_horizon_for_all_robots_at_once_equals_the_per_robot_whole_horizon_solver(
    test_cell,
):
    """The batched solver with the barrier method on the first 5 s only (the rest
    pursued, then certified over the whole 15 s) against each robot alone on the whole
    horizon: both are certified bounds on the same optimum, so each floor lies below the
    other's relaxed value, and they agree to the gap tolerance. With ``tolerance=inf`` no
    robot is solved again, so the short horizon's pursuit tail carries the certificate."""
    reference, _, starts = test_cell
    short = floor.certified_floor(
        reference, starts, duration=15.0, first_horizon=5.0, tolerance=np.inf
    )
    adaptive = floor.certified_floor(reference, starts, duration=15.0, first_horizon=5.0)
    for i in range(3):
        whole = floor.certified_floor(
            reference, starts[i : i + 1], duration=15.0, first_horizon=15.0
        )
        for batched in (short, adaptive):
            assert batched.rmse_floor[i] <= whole.relaxed_rmse[0] * (1 + 1e-12)
            assert whole.rmse_floor[0] <= batched.relaxed_rmse[i] * (1 + 1e-12)
        assert adaptive.rmse_floor[i] == pytest.approx(whole.rmse_floor[0], rel=floor.GAP_TOLERANCE)
    accepted = short.gap_rel <= floor.GAP_TOLERANCE  # not solved again
    assert accepted.any()
    np.testing.assert_array_equal(adaptive.rmse_floor[accepted], short.rmse_floor[accepted])


@pytest.mark.slow
def test_the_pursuit_after_the_short_horizon_stays_within_the_budget():
    """The increments the certificate is evaluated on: the barrier method's on the first
    samples, the pursuit's after them. Feasible means ``sum_{j<k} |d_j| <= C_k`` at every
    sample, however far behind the pursuit starts."""
    reference = jt.references.line(speed=0.2)
    steps, horizon = 300, 50
    budget = floor.distance_budget(ROBOT, steps)
    ref = np.asarray(jax.vmap(reference.position)(jnp.arange(steps) * ROBOT.ts), np.float64)
    with jax.enable_x64(True):
        for start in ([-0.5, 0.3], [1.0, -0.2], [-0.05, 0.0]):
            p0 = jnp.asarray([start], jnp.float64)
            d = floor_solver.relaxed_increments(
                p0, jnp.asarray(ref), jnp.asarray(budget), 40, horizon
            )[0]
            assert d.shape == (steps - 1, 2)
            covered = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.asarray(d), axis=1))])
            assert np.all(covered <= budget * (1 + 1e-12))
        # a start 5 cm behind is caught up with: the tail ends on the reference
        end = np.asarray(floor_solver.positions(p0[0], d))[-1]
        np.testing.assert_allclose(end, ref[-1], atol=1e-9)


@pytest.mark.slow
def test_robots_split_into_padded_calls_get_the_floor_of_one_call():
    """solve() in calls of at most ``chunk`` robots (5 robots: calls of 2, 2 and 1, the
    last padded) gives each robot what one call of all 5 gives, to float64 rounding."""
    reference = jt.references.line(speed=0.2)
    steps = 40
    budget = floor.distance_budget(ROBOT, steps)
    ref = np.asarray(jax.vmap(reference.position)(jnp.arange(steps) * ROBOT.ts), np.float64)
    starts = np.stack([np.linspace(-0.3, 0.2, 5), np.linspace(0.1, -0.1, 5)], -1)
    one = floor_solver.solve(starts, ref, budget, 40, floor.GAP_TOLERANCE, steps)
    split = floor_solver.solve(starts, ref, budget, 40, floor.GAP_TOLERANCE, steps, chunk=2)
    for a, b in zip(one, split, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-15)
    assert np.all(one[0] > 0)


@pytest.mark.slow
def test_off_axle_centre_of_mass_is_not_certified():
    robot = ROBOT.replace(com_offset=0.02)
    result = floor.certified_floor(jt.references.line(), np.zeros((1, 2)), robot, duration=0.5)
    assert not result.certified and "centre of mass" in result.reason


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start_positions": np.zeros((3,))}, "shape \\(robots, 2\\)"),
        ({"start_positions": np.full((2, 2), np.nan)}, "finite"),
        ({"duration": -1.0}, "positive number of seconds"),
        ({"duration": 0.005}, "at least 2 samples"),
        ({"scenario": "windy"}, "unknown scenario"),
        ({"iterations": 0}, "positive integer"),
        ({"first_horizon": 0.0}, "positive number of seconds"),
        ({"tolerance": -1.0}, "relative gap of 0 or more"),
    ],
)
def test_bad_input_one_sentence(kwargs, message):
    args = {"start_positions": np.zeros((2, 2)), "duration": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        floor.certified_floor(jt.references.line(), **args)
