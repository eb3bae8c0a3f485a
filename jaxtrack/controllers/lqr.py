"""Scheduled discrete LQR on the linearised tracking-error dynamics (docs/DESIGN.md, "LQR").

Linearising eq. 7-9 about ``e = 0`` with ``u = (v_d + dv, w_d + dw)`` gives
``de/dt = A e + B du`` with ``A = [[0, w_d, 0], [-w_d, 0, v_d], [0, 0, 0]]`` and
``B = [[-1, 0], [0, 0], [0, -1]]``. Both are discretised with a zero-order hold at ``Ts``
(a truncated series of the augmented matrix exponential, exact to float32 since
``|A Ts| < 0.02``), the discrete algebraic Riccati equation is solved by the
structure-preserving doubling algorithm, and ``du = -K e``. The command is
``[v_d cos e3, w_d] - K e`` (the nonlinear feed-forward of
:func:`jaxtrack.tracking.feed_forward`, as Kanayama's law).

Gain scheduling: ``K`` follows the current ``(v_d, w_d)``. By default (``schedule="table"``)
the Riccati equation is solved once, at construction, on a grid of operating points
(``v_d`` in [v_floor, 0.6] m/s, ``w_d`` in [-2, 2] rad/s, covering the paper's references)
and ``K`` is interpolated bilinearly at every sample (points outside are clamped to the
grid); the interpolation error is below 1e-3 relative (tests/test_controllers.py).
``schedule="exact"`` solves the Riccati equation at every sample instead, about 2x slower
per robot-step (``benchmarks/bench_lqr_schedule.py``).

For ``v_d -> 0`` the pair (A, B) loses stabilisability (``e2`` is uncontrollable at
rest); the schedule uses ``max(v_d, v_floor)``.
"""

from __future__ import annotations

from functools import lru_cache, partial

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import Controller, gain_array, stateless_init
from jaxtrack.references import ReferenceSample
from jaxtrack.robot import RobotParams
from jaxtrack.tracking import Measurement, feed_forward, tracking_error

Array = jax.Array

#: Riccati doubling iterations: convergence is quadratic, 2^30 effective steps.
DOUBLING_ITERATIONS = 30
#: Terms of the matrix-exponential series used for the zero-order hold.
EXPM_TERMS = 8


#: Operating-point grid of the gain table.
TABLE_V = (0.6, 56)
TABLE_W = (2.0, 81)


@struct.dataclass
class LQRParams:
    q: Array
    r: Array
    table: Array
    ts: float = struct.field(pytree_node=False)
    v_floor: float = struct.field(pytree_node=False, default=0.05)
    schedule: str = struct.field(pytree_node=False, default="table")


def error_dynamics(v_d: Array, w_d: Array) -> tuple[Array, Array]:
    """Continuous-time ``(A, B)`` of the linearised eq. 7-9."""
    zero = jnp.zeros_like(v_d)
    a = jnp.stack(
        [jnp.stack([zero, w_d, zero]), jnp.stack([-w_d, zero, v_d]), jnp.stack([zero, zero, zero])]
    )
    b = jnp.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]], dtype=a.dtype)
    return a, b


def zero_order_hold(a: Array, b: Array, ts: float) -> tuple[Array, Array]:
    """``Ad = exp(A Ts)``, ``Bd = int_0^Ts exp(A s) ds B`` via the augmented exponential."""
    n, m = b.shape
    augmented = jnp.zeros((n + m, n + m), a.dtype).at[:n, :n].set(a).at[:n, n:].set(b) * ts
    term, total = jnp.eye(n + m, dtype=a.dtype), jnp.eye(n + m, dtype=a.dtype)
    for k in range(1, EXPM_TERMS):
        term = term @ augmented / k
        total = total + term
    return total[:n, :n], total[:n, n:]


def solve_dare(ad: Array, bd: Array, q: Array, r: Array) -> Array:
    """Stabilising solution ``X`` of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q`` by the
    structure-preserving doubling algorithm (fixed iteration count, jittable)."""
    n = ad.shape[0]
    eye = jnp.eye(n, dtype=ad.dtype)
    g = bd @ jnp.linalg.solve(r, bd.T)

    def body(carry, _):
        a_k, g_k, h_k = carry
        w = eye + g_k @ h_k
        w_inv_a = jnp.linalg.solve(w, a_k)
        w_inv_g = jnp.linalg.solve(w, g_k)
        return (a_k @ w_inv_a, g_k + a_k @ w_inv_g @ a_k.T, h_k + a_k.T @ h_k @ w_inv_a), None

    (_, _, x), _ = jax.lax.scan(body, (ad, g, q), None, length=DOUBLING_ITERATIONS)
    return (x + x.T) / 2


def lqr_gain(v_d: Array, w_d: Array, q: Array, r: Array, ts: float) -> Array:
    """Discrete LQR gain ``K`` (2 x 3) at the operating point ``(v_d, w_d)``."""
    ad, bd = zero_order_hold(*error_dynamics(v_d, w_d), ts)
    x = solve_dare(ad, bd, q, r)
    return jnp.linalg.solve(r + bd.T @ x @ bd, bd.T @ x @ ad)


def table_axes(v_floor: float) -> tuple[Array, Array]:
    """The ``(v_d, w_d)`` grid of the gain table."""
    return (
        jnp.linspace(v_floor, TABLE_V[0], TABLE_V[1]),
        jnp.linspace(-TABLE_W[0], TABLE_W[0], TABLE_W[1]),
    )


@partial(jax.jit, static_argnames=("ts", "v_floor"))
def gain_table(q: Array, r: Array, ts: float, v_floor: float) -> Array:
    """``K`` on the operating-point grid, shape ``(len(v), len(w), 2, 3)``."""
    vs, ws = table_axes(v_floor)
    solve = lambda v, w: lqr_gain(v, w, jnp.diag(q), jnp.diag(r), ts)  # noqa: E731
    return jax.vmap(lambda v: jax.vmap(lambda w: solve(v, w))(ws))(vs)


@lru_cache(maxsize=64)
def _cached_table(q: tuple[float, ...], r: tuple[float, ...], ts: float, v_floor: float) -> Array:
    return gain_table(jnp.asarray(q), jnp.asarray(r), ts=ts, v_floor=v_floor)


def table_for(q: Array, r: Array, ts: float, v_floor: float) -> Array:
    """:func:`gain_table`, solved once per process for each concrete set of weights (a
    table costs a few tenths of a second on a CPU; the sweep and the gain search build the
    same controller many times); traced weights (a ``vmap`` over gains) are solved in place."""
    if any(isinstance(x, jax.core.Tracer) for x in (q, r)):
        return gain_table(q, r, ts=ts, v_floor=v_floor)
    as_key = lambda x: tuple(float(v) for v in jnp.ravel(x))  # noqa: E731
    return _cached_table(as_key(q), as_key(r), ts, v_floor)


def interpolate_gain(params: LQRParams, v_d: Array, w_d: Array) -> Array:
    """Bilinear interpolation of the gain table at ``(v_d, w_d)`` (clamped to the grid)."""
    vs, ws = table_axes(params.v_floor)

    def locate(axis, x):
        x = jnp.clip(x, axis[0], axis[-1])
        i = jnp.clip(jnp.searchsorted(axis, x) - 1, 0, axis.shape[0] - 2)
        return i, (x - axis[i]) / (axis[i + 1] - axis[i])

    i, a = locate(vs, v_d)
    j, b = locate(ws, w_d)
    t = params.table
    return (
        (1 - a) * (1 - b) * t[i, j]
        + a * (1 - b) * t[i + 1, j]
        + (1 - a) * b * t[i, j + 1]
        + a * b * t[i + 1, j + 1]
    )


def lqr_command(params: LQRParams, error: Array, ref: ReferenceSample) -> Array:
    """Scheduled LQR command at the current reference speeds."""
    v_sched = jnp.maximum(ref.v, params.v_floor)
    if params.schedule == "exact":
        gain = lqr_gain(v_sched, ref.w, jnp.diag(params.q), jnp.diag(params.r), params.ts)
    else:
        gain = interpolate_gain(params, v_sched, ref.w)
    return feed_forward(error, ref) - gain @ error


def _apply(params: LQRParams, state, measurement: Measurement, ref: ReferenceSample):
    return lqr_command(params, tracking_error(measurement.pose, ref), ref), state


#: Defaults from the vectorised gain search (docs/TUNING.md, ``python -m jaxtrack.tuning``).
DEFAULT_WEIGHTS = {"q": (4.0, 4.0, 2**-11), "r": (1.0, 2**-5)}
#: Upper end of the admissible weights. Only their ratios matter, and the float32
#: Riccati solve keeps about 7 significant digits, so a weight above 1e6 (a ratio of
#: 1e6 to the unit ``r1``) is beyond what it resolves.
WEIGHT_CEILING = 1e6


def lqr(
    q=DEFAULT_WEIGHTS["q"],
    r=DEFAULT_WEIGHTS["r"],
    robot: RobotParams | None = None,
    v_floor: float = 0.05,
    schedule: str = "table",
) -> Controller:
    """Scheduled discrete LQR with diagonal weights ``q`` (on e1, e2, e3) and ``r``
    (on dv, dw), discretised at the robot's ``Ts``; ``schedule`` is ``"table"``
    (interpolated, default) or ``"exact"`` (Riccati solve every sample).

    Admissible weights: positive and at most :data:`WEIGHT_CEILING` (1e6); anything else
    is refused with one sentence naming the weight."""
    robot = RobotParams() if robot is None else robot
    if schedule not in ("table", "exact"):
        raise ValueError(f"unknown LQR schedule {schedule!r}; use 'table' or 'exact'.")
    q, r = (
        gain_array(name, value, size, positive=True, controller="lqr", high=WEIGHT_CEILING)
        for name, value, size in (("q", q, 3), ("r", r, 2))
    )
    ts, v_floor = float(robot.ts), float(v_floor)
    table = table_for(q, r, ts, v_floor) if schedule == "table" else jnp.zeros(())
    params = LQRParams(q=q, r=r, table=table, ts=ts, v_floor=v_floor, schedule=schedule)
    return Controller(params, stateless_init, _apply, "lqr")
