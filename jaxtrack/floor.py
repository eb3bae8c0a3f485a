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
convex; :mod:`jaxtrack.floor_solver` solves it for all robots of a cell at once and
certifies it by the Frank-Wolfe duality gap ``g``, which bounds ``f(d) - f*`` from any
feasible ``d``. The floor ``sqrt(max(f(d) - g, 0)/N)`` is therefore a lower bound
whatever the solver's accuracy; ``gap_rel = g/f(d)`` says how close it is to the
relaxation's optimum.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack import floor_solver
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
#: Newton iterations of the barrier method per horizon (enough for a gap below 1 % on
#: the evaluation cells; docs/BOUNDS.md, "Numbers").
ITERATIONS = 120
#: The barrier method first runs on this many seconds of the horizon, the rest followed
#: by pursuit (:mod:`jaxtrack.floor_solver`); robots whose relative gap is above
#: :data:`GAP_TOLERANCE` run again on the whole horizon.
FIRST_HORIZON_S = 10.0
GAP_TOLERANCE = 1e-3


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


def certified_floor(
    reference: Reference,
    start_positions: Array,
    robot: RobotParams | None = None,
    duration: float = 60.0,
    scenario: str | dist.Scenario = "nominal",
    iterations: int = ITERATIONS,
    tolerance: float = GAP_TOLERANCE,
    first_horizon: float = FIRST_HORIZON_S,
) -> FloorResult:
    """The certified RMSE floor per robot for robots starting at rest at
    ``start_positions`` ``(robots, 2)`` (m) and tracking ``reference`` for ``duration``
    seconds on the dynamic plant under ``scenario`` (docs/BOUNDS.md).

    ``certified`` is False (with ``reason``) where the relaxation does not hold: a centre
    of mass off the axle couples speed and turning, and a torque demand at the limit
    would break the linearity the budget relies on.

    The solver (:func:`jaxtrack.floor_solver.solve`) runs ``iterations`` barrier-Newton
    steps on the first ``first_horizon`` seconds, and again on the whole horizon for the
    robots whose relative gap is above ``tolerance``."""
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    scenario = _scenario(scenario)
    duration = positive_seconds(duration, "duration")
    first_horizon = positive_seconds(first_horizon, "first_horizon")
    if not (isinstance(tolerance, int | float) and tolerance >= 0):
        raise ValueError(f"tolerance must be a relative gap of 0 or more, got {tolerance!r}.")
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
    f, gap = floor_solver.solve(
        starts, ref, budget, iterations, tolerance, int(round(first_horizon / robot.ts))
    )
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
