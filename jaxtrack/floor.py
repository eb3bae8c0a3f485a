"""A certified lower bound on the RMSE any controller can reach (docs/BOUNDS.md).

The relaxation: the robot as a point that may move in any direction, starting at rest at
the robot's true start position, whose distance covered by sample ``k`` is at most the
plant's budget ``C_k``. The RMSE is sampled as ``jaxtrack.metrics`` samples it over a
rollout: the position at ``t_k = k Ts``, ``k = 0..N-1``, is the state before the
``k``-th control step, so ``p_k = p_0 + sum_{j<k} d_j`` with increments ``d_j``.

The budget comes from the PLANT, not from the nominal limits (docs/BOUNDS.md, "The
distance budget"): ``C_k`` is the arc length the dynamic plant (eq. 4 with its velocity
loop) covers in ``k`` samples from rest under the fastest admissible command, the ramp to
``v_max`` at ``a_max`` (eq. 11-12) with ``w = 0``. A linear program over command sequences
(``tests/test_floor.py``) confirms that no admissible sequence moves farther along a line
by any time; turning only shortens the displacement, and reversing is checked by a
property test on random commands, not proved (docs/BOUNDS.md).

The problem ``min f(d) = sum_k |p_k - r_k|^2`` subject to ``sum_{j<k} |d_j| <= C_k`` is
convex; it is solved per robot by a log-barrier Newton method whose Newton systems are
block-tridiagonal (variables: positions and cumulative distance per sample), and
certified by the Frank-Wolfe duality gap ``g = <grad f, d> + sum_k dC_k max_{i>=k}
|grad_i f|``, which bounds ``f(d) - f*`` from any ``d``. The floor
``sqrt(max(f(d) - g, 0)/N)`` is therefore a lower bound whatever the solver's accuracy;
``gap_rel = g/f(d)`` says how close it is to the relaxation's optimum.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.references import Reference
from jaxtrack.robot import (
    BodyLoad,
    RobotParams,
    body_accelerations,
    plant_init,
    rk4,
    validate_robot,
    velocity_loop,
)

Array = jax.Array

#: Mass scales on which the ``params`` budget is maximised (the whole U[0.8, 1.2] range
#: in steps of 0.05; docs/BOUNDS.md, "Scenarios").
MASS_GRID_POINTS = 9
#: Newton iterations of the barrier method (enough for a gap below 1 % on the
#: evaluation cells; docs/BOUNDS.md, "Numbers").
ITERATIONS = 120


@struct.dataclass
class FloorResult:
    """Per robot: the certified floor (m), the RMSE of the relaxed trajectory found (m,
    an upper bound on the relaxation's optimum) and the relative duality gap ``g/f``.
    ``certified`` is False where the bound does not hold for the cell."""

    rmse_floor: Array
    relaxed_rmse: Array
    gap_rel: Array
    certified: bool = struct.field(pytree_node=False)
    reason: str = struct.field(pytree_node=False, default="")


# --------------------------------------------------------------------------------------
# The plant's distance budget
# --------------------------------------------------------------------------------------


def fastest_command(robot: RobotParams, steps: int) -> Array:
    """The fastest admissible speed command from rest: ``min(a_max Ts (k+1), v_max)``
    (eq. 11-12 as :func:`jaxtrack.robot.actuate` applies them)."""
    k = jnp.arange(1, steps + 1, dtype=jnp.float32)
    return jnp.minimum(robot.a_max * robot.ts * k, robot.v_max)


@jax.jit
def straight_run(
    robot: RobotParams, commands: Array, force: Array, mass_scale: Array
) -> tuple[Array, Array]:
    """The dynamic plant from rest driven straight (``w = 0``) by the applied speed
    ``commands`` under an external longitudinal ``force`` (N, per sample), with true mass
    ``mass_scale`` times nominal. Returns per sample the RK4 arc length
    ``Ts/6 (|v_1| + 2|v_2| + 2|v_3| + |v_4|)`` over the four stage speeds (which bounds
    the plant's displacement in that sample whatever it turns) and the largest wheel
    torque the velocity loop asks for."""
    load0 = BodyLoad(
        mass=jnp.float32(robot.mass) * mass_scale,
        inertia=jnp.float32(robot.inertia),
        force=jnp.float32(0.0),
        moment=jnp.float32(0.0),
    )

    def body(state, inputs):
        u, f = inputs
        command = jnp.stack([u, jnp.float32(0.0)])
        tau, integral = velocity_loop(robot, state, command)
        load = load0.replace(force=f)

        def rates(y):
            return (body_accelerations(robot, y[0], 0.0, tau, load)[0], jnp.abs(y[0]))

        v, arc = rk4(rates, (state.v, jnp.float32(0.0)), robot.ts)
        new = state.replace(v=v).update(loop_integral=integral, last_command=command)
        return new, (arc, jnp.maximum(jnp.abs(tau[0]), jnp.abs(tau[1])))

    state = plant_init(jnp.zeros(3, jnp.float32))
    return jax.lax.scan(body, state, (commands, force))[1]


def floor_profile(robot: RobotParams, steps: int, mass_scale: float = 1.0) -> Array:
    """``D_k``: the distance the dynamic plant covers in sample ``k`` (``steps`` samples)
    from rest under :func:`fastest_command`, true mass ``mass_scale`` x nominal. Its
    cumulative sum is the budget ``C``; ``D_k`` itself is NOT a per-sample bound (a
    later ramp overshoots above the settled speed; docs/BOUNDS.md)."""
    _check_steps(steps)
    zero = jnp.zeros(steps, jnp.float32)
    return straight_run(robot, fastest_command(robot, steps), zero, jnp.float32(mass_scale))[0]


def _mass_scales(scenario: dist.Scenario) -> np.ndarray:
    """The true mass scales the budget is maximised over: the scenario's ``mass_factor``
    (1.3 for ``heavy``), times the ``params`` range when that is on."""
    factor = float(scenario.mass_factor)
    if not scenario.params:
        return np.full(1, factor)
    spread = float(scenario.param_spread)
    return factor * np.linspace(1.0 - spread, 1.0 + spread, MASS_GRID_POINTS)


def impulse_allowance(
    robot: RobotParams, steps: int, scenario: dist.Scenario, mass_scale: float = 1.0
) -> np.ndarray:
    """Extra cumulative distance the ``force`` scenario's impulses can add by each sample.

    The plant is linear below the torque limit, so the speed is the command's response
    plus the impulses' responses and ``|v| <= |v_cmd| + sum |v_impulse|``. One impulse is
    a force of at most ``force_magnitude`` held over at most ``ceil(duration/Ts) + 1``
    samples; its arc length is at most ``force_magnitude`` times the sum of the arc
    lengths of the unit one-sample responses it is made of. Impulse ``i`` starts no
    earlier than ``i`` times the shortest interval (docs/BOUNDS.md, "Scenarios")."""
    if not scenario.force:
        return np.zeros(steps)
    unit = jnp.zeros(steps, jnp.float32).at[0].set(1.0)
    arc = straight_run(robot, jnp.zeros(steps, jnp.float32), unit, jnp.float32(mass_scale))[0]
    cumulative = np.concatenate([[0.0], np.cumsum(np.asarray(arc, np.float64))])[:steps]
    window = int(math.ceil(float(scenario.force_duration) / robot.ts)) + 1
    one = np.zeros(steps)
    for j in range(min(window, steps)):
        one[j:] += cumulative[: steps - j]
    one *= abs(float(scenario.force_magnitude))
    total = np.zeros(steps)
    interval = float(scenario.force_interval[0])
    i = 1
    while True:
        start = max(int(math.floor(i * interval / robot.ts)) - 1, 0)
        if start >= steps:
            break
        total[start:] += one[: steps - start]
        i += 1
    return total


def distance_budget(
    robot: RobotParams, steps: int, scenario: str | dist.Scenario = "nominal"
) -> np.ndarray:
    """``C_k`` (m, float64, shape ``(steps,)``): the most distance the plant can cover by
    sample ``k`` (``C_0 = 0``) under ``scenario``. ``noise`` changes what the controller
    sees, not what the robot can do, so it has the nominal budget; ``params`` takes the
    largest over the mass range (``heavy``: at 1.3 x the mass); ``force`` adds
    :func:`impulse_allowance`. A command latency and an actuator lag keep the nominal
    budget: the delayed or lagged command is itself an admissible command sequence for the
    nominal plant (docs/BOUNDS.md, "Stress cells")."""
    scenario = _scenario(scenario)
    _check_steps(steps)
    budget = np.zeros(steps)
    for scale in _mass_scales(scenario):
        profile = np.asarray(floor_profile(robot, steps - 1, float(scale)), np.float64)
        candidate = np.concatenate([[0.0], np.cumsum(profile)])
        candidate += impulse_allowance(robot, steps, scenario, float(scale))
        budget = np.maximum(budget, candidate)
    return budget


def torque_demand(robot: RobotParams, steps: int, scenario: str | dist.Scenario) -> float:
    """The largest wheel torque (N m) along the budget's worst-case runs (fastest ramp;
    one impulse under ``force``), for the linearity check of :func:`certified_floor`."""
    scenario = _scenario(scenario)
    peak = 0.0
    for scale in _mass_scales(scenario):
        force = jnp.zeros(steps, jnp.float32)
        if scenario.force:
            window = int(math.ceil(float(scenario.force_duration) / robot.ts)) + 1
            force = force.at[:window].set(abs(float(scenario.force_magnitude)))
        _, tau = straight_run(robot, fastest_command(robot, steps), force, jnp.float32(scale))
        peak = max(peak, float(jnp.max(tau)))
    return peak


# --------------------------------------------------------------------------------------
# The convex problem and its certificate
# --------------------------------------------------------------------------------------


def positions(p0: Array, d: Array) -> Array:
    """``p_k = p_0 + sum_{j<k} d_j`` for ``k = 0..N-1`` (``d`` has ``N-1`` rows)."""
    return p0 + jnp.concatenate([jnp.zeros((1, 2), d.dtype), jnp.cumsum(d, 0)])


def objective(p0: Array, d: Array, r: Array) -> Array:
    """``f(d) = sum_k |p_k - r_k|^2``."""
    return jnp.sum((positions(p0, d) - r) ** 2)


def objective_grad(p0: Array, d: Array, r: Array) -> Array:
    """``df/dd_j = 2 sum_{k>j} (p_k - r_k)``."""
    e = positions(p0, d) - r
    return 2 * jnp.cumsum(e[::-1], 0)[::-1][1:]


def duality_gap(p0: Array, d: Array, r: Array, budget: Array) -> Array:
    """Frank-Wolfe gap ``max_{s in K} <grad f(d), d - s> >= f(d) - f*`` over
    ``K = {s : sum_{j<k} |s_j| <= C_k}``. The linear minimum over ``K`` spends each
    budget increment ``C_{k+1} - C_k`` on the later sample with the largest gradient:
    ``min_K <G, s> = -sum_k (C_{k+1} - C_k) max_{i>=k} |G_i|``."""
    g = objective_grad(p0, d, r)
    norm = jnp.linalg.norm(g, axis=-1)
    suffix_max = jax.lax.cummax(norm[::-1])[::-1]
    return jnp.sum(g * d) + jnp.sum(jnp.diff(budget) * suffix_max)


def _pursuit(p0: Array, r: Array, limits: Array) -> Array:
    """Increments of a point that steps towards the next reference sample, at most
    ``limits`` per sample: a strictly feasible start."""

    def body(p, x):
        target, limit = x
        step = target - p
        norm = jnp.linalg.norm(step)
        step = step * jnp.minimum(1.0, limit / jnp.maximum(norm, 1e-30))
        return p + step, step

    return jax.lax.scan(body, p0, (r[1:], limits))[1]


_CONE = (-1.0, -1.0, 1.0)


def _barrier(x: Array, x0: Array, r: Array, budget: Array, t: Array) -> Array:
    """``t f + barrier``; nodes ``x_k = (p_k, S_k)`` for ``k = 1..N-1`` with ``S`` the
    cumulative distance: ``-log(dS^2 - |dp|^2)`` per sample, ``-log(C_k - S_k)`` per node;
    ``inf`` outside the domain."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    q = jnp.sum(cone * u * u, -1)
    slack = budget[1:] - x[:, 2]
    inside = jnp.all(q > 0) & jnp.all(u[:, 2] > 0) & jnp.all(slack > 0)
    value = (
        t * jnp.sum((x[:, :2] - r[1:]) ** 2)
        - jnp.sum(jnp.log(jnp.where(q > 0, q, 1.0)))
        - jnp.sum(jnp.log(jnp.where(slack > 0, slack, 1.0)))
    )
    return jnp.where(inside, value, jnp.inf)


def _inv3(m: Array) -> Array:
    """Inverse of a 3 x 3 matrix by cofactors (cheaper than a batched LU in a scan)."""
    c = jnp.stack([jnp.cross(m[1], m[2]), jnp.cross(m[2], m[0]), jnp.cross(m[0], m[1])], 1)
    return c / jnp.sum(m[0] * c[:, 0])


def _newton_direction(x: Array, x0: Array, r: Array, budget: Array, t: Array):
    """Newton step of :func:`_barrier`: a block-tridiagonal (3 x 3 blocks) solve."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    q = jnp.sum(cone * u * u, -1)
    ju = cone * u
    grad_edge = -2 * ju / q[:, None]
    hess_edge = -2 * jnp.diag(cone)[None] / q[:, None, None] + 4 * (
        ju[:, :, None] * ju[:, None, :]
    ) / (q[:, None, None] ** 2)
    slack = budget[1:] - x[:, 2]
    zero3 = jnp.zeros((1, 3), x.dtype)
    zero33 = jnp.zeros((1, 3, 3), x.dtype)
    g = jnp.concatenate([2 * t * (x[:, :2] - r[1:]), 1.0 / slack[:, None]], 1)
    g = g + grad_edge - jnp.concatenate([grad_edge[1:], zero3])
    diag = hess_edge + jnp.concatenate([hess_edge[1:], zero33])
    diag = diag.at[:, 0, 0].add(2 * t).at[:, 1, 1].add(2 * t).at[:, 2, 2].add(1.0 / slack**2)
    coupling_prev = jnp.concatenate([zero33, -hess_edge[1:]])  # block (k-1, k)
    coupling_next = jnp.concatenate([-hess_edge[1:], zero33])  # block (k, k+1)

    def mat(a, b):  # 3 x 3 times 3 x 3 as fused multiply-adds, not a batched dot
        return jnp.sum(a[:, :, None] * b[None], axis=1)

    def vec(a, b):  # 3 x 3 times 3
        return jnp.sum(a * b[None], axis=1)

    def forward(carry, inputs):
        w_prev, z_prev = carry
        h, b_prev, b_next, gk = inputs
        s_inv = _inv3(h - mat(b_prev, w_prev))
        w, z = mat(s_inv, b_next), vec(s_inv, -gk - vec(b_prev, z_prev))
        return (w, z), (w, z)

    init = (jnp.zeros((3, 3), x.dtype), jnp.zeros(3, x.dtype))
    _, (w, z) = jax.lax.scan(forward, init, (diag, coupling_prev, coupling_next, g))

    def backward(dx_next, inputs):
        wk, zk = inputs
        dx = zk - vec(wk, dx_next)
        return dx, dx

    _, dx = jax.lax.scan(backward, jnp.zeros(3, x.dtype), (w, z), reverse=True)
    return dx, g


def _max_step(x: Array, dx: Array, x0: Array, budget: Array) -> Array:
    """The largest step ``alpha <= 1`` along ``dx`` that stays strictly inside the
    domain (99 % of the way to the nearest boundary)."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    du = jnp.diff(jnp.concatenate([jnp.zeros_like(x0)[None], dx]), axis=0)
    big = jnp.asarray(1e30, x.dtype)
    slack, rise = budget[1:] - x[:, 2], dx[:, 2]
    node = jnp.min(jnp.where(rise > 0, slack / jnp.where(rise > 0, rise, 1.0), big))
    # q(alpha) = q0 + 2 b alpha + c alpha^2 must stay positive: its smallest positive root
    q0 = jnp.sum(cone * u * u, -1)
    b = jnp.sum(cone * u * du, -1)
    c = jnp.sum(cone * du * du, -1)
    disc = b * b - c * q0
    root_disc = jnp.sqrt(jnp.maximum(disc, 0.0))
    safe_c = jnp.where(c == 0, 1.0, c)
    roots = jnp.stack([(-b - root_disc) / safe_c, (-b + root_disc) / safe_c])
    roots = jnp.where((roots > 0) & (disc >= 0) & (c != 0), roots, big)
    linear = jnp.where((c == 0) & (b < 0), -q0 / (2 * jnp.where(b < 0, b, -1.0)), big)
    edge = jnp.minimum(jnp.min(roots), jnp.min(linear))
    return jnp.minimum(1.0, 0.99 * jnp.minimum(node, edge))


@partial(jax.jit, static_argnames=("iterations",))
def _solve(p0: Array, r: Array, budget: Array, iterations: int) -> tuple[Array, Array]:
    """Barrier-method minimiser of ``f`` over the budget set, for one robot; returns
    ``(f(d), gap)``. Each Newton step starts at the largest step inside the domain and
    backtracks (Armijo); ``t`` grows 6x whenever the Newton decrement falls below 1."""
    limits = jnp.diff(budget)
    d0 = _pursuit(p0, r, 0.98 * limits)
    x = jnp.concatenate([positions(p0, d0)[1:], jnp.cumsum(0.99 * limits)[:, None]], 1)
    x0 = jnp.concatenate([p0, jnp.zeros(1, p0.dtype)])

    def newton(carry, _):
        x, t = carry
        dx, g = _newton_direction(x, x0, r, budget, t)
        decrement = jnp.sum(g * dx)
        current = _barrier(x, x0, r, budget, t)

        def shorter(state):
            alpha, _ = state
            return alpha / 2, _barrier(x + alpha / 2 * dx, x0, r, budget, t)

        def too_long(state):
            alpha, value = state
            return (value > current + 0.25 * alpha * decrement) & (alpha > 1e-12)

        alpha = _max_step(x, dx, x0, budget)
        alpha, value = jax.lax.while_loop(
            too_long, shorter, (alpha, _barrier(x + alpha * dx, x0, r, budget, t))
        )
        alpha = jnp.where(value <= current, alpha, 0.0)
        t = jnp.where(-decrement < 1.0, jnp.minimum(6.0 * t, 1e12), t)
        return (x + alpha * dx, t), None

    (x, _), _ = jax.lax.scan(newton, (x, jnp.asarray(1.0, p0.dtype)), None, length=iterations)
    d = jnp.diff(jnp.concatenate([p0[None], x[:, :2]]), axis=0)
    return objective(p0, d, r), duality_gap(p0, d, r, budget)


def certified_floor(
    reference: Reference,
    start_positions: Array,
    robot: RobotParams | None = None,
    duration: float = 60.0,
    scenario: str | dist.Scenario = "nominal",
    iterations: int = ITERATIONS,
) -> FloorResult:
    """The certified RMSE floor per robot for robots starting at rest at
    ``start_positions`` ``(robots, 2)`` (m) and tracking ``reference`` for ``duration``
    seconds on the dynamic plant under ``scenario`` (docs/BOUNDS.md).

    ``certified`` is False (with ``reason``) where the relaxation does not hold: a centre
    of mass off the axle couples speed and turning, and a torque demand at the limit
    would break the linearity the budget relies on."""
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    scenario = _scenario(scenario)
    duration = positive_seconds(duration, "duration")
    steps = int(round(duration / robot.ts))
    _check_steps(steps)
    iterations = positive_int(iterations, "iterations")
    starts = np.asarray(start_positions, np.float64)
    if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape[0] < 1:
        raise ValueError(
            f"start_positions must have shape (robots, 2), got shape {tuple(starts.shape)}."
        )
    if not np.all(np.isfinite(starts)):
        raise ValueError("start_positions must be finite.")
    reason = uncertified_reason(robot, steps, scenario)
    budget = distance_budget(robot, steps, scenario)
    time = jnp.arange(steps, dtype=jnp.float32) * robot.ts
    ref = np.asarray(jax.vmap(reference.position)(time), np.float64)
    with jax.enable_x64(True):
        f, gap = jax.vmap(_solve, in_axes=(0, None, None, None))(
            jnp.asarray(starts), jnp.asarray(ref), jnp.asarray(budget), iterations
        )
        f, gap = np.asarray(f), np.asarray(gap)
    return FloorResult(
        rmse_floor=np.sqrt(np.maximum(f - gap, 0.0) / steps),
        relaxed_rmse=np.sqrt(f / steps),
        gap_rel=gap / np.maximum(f, 1e-300),
        certified=not reason,
        reason=reason,
    )


def uncertified_reason(robot: RobotParams, steps: int, scenario: str | dist.Scenario) -> str:
    """Why the relaxation does not hold for ``robot`` under ``scenario`` over ``steps``
    samples, or ``""`` where it holds: a centre of mass off the axle couples speed and
    turning, and a torque demand near the limit would break the linearity the budget
    relies on (docs/BOUNDS.md, "The distance budget")."""
    scenario = _scenario(scenario)
    reasons = []
    if float(robot.com_offset) != 0.0:
        reasons.append("a centre of mass off the axle couples speed and turning")
    if torque_demand(robot, steps, scenario) >= 0.5 * float(robot.torque_max):
        reasons.append("the wheel torque demand comes near its limit")
    return "; ".join(reasons)


def is_certified_for(
    scenario: str | dist.Scenario, robot: RobotParams | None = None, duration: float = 60.0
) -> bool:
    """Whether :func:`certified_floor` is a certified bound for a cell of ``scenario``
    (any name of :data:`jaxtrack.disturbances.ALL_SCENARIOS`, the stress cells included)
    for ``duration`` seconds, without solving it: a report shows the floor only where
    this is True. Every named scenario is certified for the default robot
    (docs/BOUNDS.md, "Scenarios" and "Stress cells")."""
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    steps = int(round(duration / robot.ts))
    _check_steps(steps)
    return not uncertified_reason(robot, steps, scenario)


def _scenario(scenario: str | dist.Scenario) -> dist.Scenario:
    if isinstance(scenario, str):
        return dist.scenario(scenario)
    if not isinstance(scenario, dist.Scenario):
        raise ValueError(f"scenario must be a name or a Scenario, got {type(scenario).__name__}.")
    return scenario


def _check_steps(steps: int) -> None:
    if steps < 2:
        raise ValueError(f"the horizon must span at least 2 samples, got {steps}.")
