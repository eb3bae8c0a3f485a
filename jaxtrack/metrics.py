"""Tracking metrics of Tables 4-6 (SPEC §9), defined once.

Every metric is a per-robot function of recorded arrays over time, all on the TRUE
pose; :func:`summarize` applies them to a :class:`~jaxtrack.rollout.Rollout` and
:func:`aggregate` reports a mean with a 95 % confidence interval over robots (Student's
t), leaving out robots flagged as diverged (and counting them).

Integrals are left Riemann sums over the samples ``t_k = k Ts`` (the command is held
over each sample, so for the control effort this is exact).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

#: Position-error threshold for convergence and settling (m).
THRESHOLD = 0.05
#: Transient excluded from the steady-state RMSE (s).
TRANSIENT = 10.0

#: The columns of Tables 4 and 5, with units, in display order.
METRICS = {
    "rmse": "RMSE (m)",
    "iae": "IAE (m s)",
    "effort": "Control effort",
    "max_position_error": "Max position error (m)",
    "max_heading_error": "Max orientation error (rad)",
    "convergence_time": "Convergence time (s)",
    "settling_time": "Settling time (s)",
    "overshoot": "Overshoot (%)",
    "steady_rmse": "Steady-state RMSE (m)",
    "chattering": "Chattering (rad/s)",
}


def rmse(position_error: Array) -> Array:
    """``sqrt(mean e_p^2)`` (m)."""
    return jnp.sqrt(jnp.mean(position_error**2))


def iae(position_error: Array, ts: float) -> Array:
    """``int e_p dt`` (m s)."""
    return jnp.sum(position_error) * ts


def control_effort(command: Array, ts: float) -> Array:
    """``int (v^2 + w^2) dt`` of the applied command."""
    return jnp.sum(command[:, 0] ** 2 + command[:, 1] ** 2) * ts


def convergence_time(position_error: Array, ts: float, threshold: float = THRESHOLD) -> Array:
    """First time ``e_p < threshold`` (s); NaN if it never gets there."""
    below = position_error < threshold
    return jnp.where(jnp.any(below), jnp.argmax(below) * ts, jnp.nan)


def settling_time(position_error: Array, ts: float, threshold: float = THRESHOLD) -> Array:
    """Time after which ``e_p`` stays below ``threshold`` to the end (s); 0 if it always
    is, NaN if it is above at the last sample."""
    above = position_error >= threshold
    n = position_error.shape[0]
    last_above = n - 1 - jnp.argmax(above[::-1])
    settled = jnp.where(jnp.any(above), (last_above + 1) * ts, 0.0)
    return jnp.where(above[-1], jnp.nan, settled)


def overshoot(lateral_error: Array) -> Array:
    """Largest excursion of ``e2`` to the side opposite its initial sign, in % of
    ``|e2(0)|`` (0 if it never crosses; NaN if ``e2(0) = 0``)."""
    initial = lateral_error[0]
    excursion = jnp.maximum(jnp.max(-jnp.sign(initial) * lateral_error), 0.0)
    return jnp.where(initial == 0, jnp.nan, 100 * excursion / jnp.abs(initial))


def steady_rmse(position_error: Array, ts: float, transient: float = TRANSIENT) -> Array:
    """RMSE after the first ``transient`` seconds (the whole run if it is shorter)."""
    n = position_error.shape[0]
    start = min(int(round(transient / ts)), n - 1)
    return jnp.sqrt(jnp.mean(position_error[start:] ** 2))


def chattering(command: Array) -> Array:
    """Total variation of the applied ``w`` (rad/s)."""
    return jnp.sum(jnp.abs(jnp.diff(command[:, 1])))


def lyapunov_decrease_fraction(value: Array, error: Array, bound: float) -> Array:
    """Fraction of samples outside the ball ``|e| > bound`` (the ultimate bound of
    eq. 36) where the Lyapunov values ``value`` (e.g. eq. 33 along a run) decrease to
    the next sample; NaN if never outside."""
    outside = jnp.linalg.norm(error[:-1], axis=-1) > bound
    decreasing = jnp.diff(value) < 0
    count = jnp.sum(outside)
    return jnp.where(count > 0, jnp.sum(outside & decreasing) / jnp.maximum(count, 1), jnp.nan)


def robot_metrics(
    position_error: Array,
    error: Array,
    command: Array,
    ts: float,
    threshold: float = THRESHOLD,
    transient: float = TRANSIENT,
) -> dict[str, Array]:
    """Every SPEC §9 metric for one robot's recorded run."""
    return {
        "rmse": rmse(position_error),
        "iae": iae(position_error, ts),
        "effort": control_effort(command, ts),
        "max_position_error": jnp.max(position_error),
        "max_heading_error": jnp.max(jnp.abs(error[:, 2])),
        "convergence_time": convergence_time(position_error, ts, threshold),
        "settling_time": settling_time(position_error, ts, threshold),
        "overshoot": overshoot(error[:, 1]),
        "steady_rmse": steady_rmse(position_error, ts, transient),
        "chattering": chattering(command),
    }


@partial(jax.jit, static_argnames=("ts", "threshold", "transient"))
def _batch_metrics(position_error, error, command, *, ts, threshold, transient):
    return jax.vmap(lambda p, e, u: robot_metrics(p, e, u, ts, threshold, transient))(
        position_error, error, command
    )


def summarize(rollout, threshold: float = THRESHOLD, transient: float = TRANSIENT) -> dict:
    """Per-robot metrics of a rollout: ``{name: array (robots,)}`` plus ``diverged``."""
    out = _batch_metrics(
        rollout.position_error,
        rollout.error,
        rollout.command,
        ts=rollout.ts,
        threshold=threshold,
        transient=transient,
    )
    out["diverged"] = rollout.diverged
    return out


def student_t_quantile(p: float, dof: int) -> float:
    """Quantile of Student's t (bisection on the CDF via the regularised incomplete
    beta function); ``dof`` >= 1."""

    def cdf(t: float) -> float:
        x = dof / (dof + t * t)
        tail = 0.5 * float(jax.scipy.special.betainc(dof / 2, 0.5, jnp.float32(x)))
        return 1 - tail if t > 0 else tail

    lo, hi = -1e3, 1e3
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def mean_ci(values: np.ndarray, level: float = 0.95) -> tuple[float, float, int]:
    """Mean, half-width of the ``level`` confidence interval, and the count, over the
    finite entries of ``values`` (NaN entries, e.g. runs that never converge, are left
    out and the count says how many remained)."""
    finite = np.asarray(values, np.float64)
    finite = finite[np.isfinite(finite)]
    n = finite.size
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(finite.mean())
    if n == 1:
        return mean, math.nan, 1
    t = student_t_quantile(0.5 + level / 2, n - 1)
    return mean, t * float(finite.std(ddof=1)) / math.sqrt(n), n


def aggregate(per_robot: Mapping[str, Array], level: float = 0.95) -> dict[str, dict]:
    """``{name: {"mean", "ci95", "n"}}`` over the robots that did not diverge, plus
    ``diverged`` (count)."""
    keep = ~np.asarray(per_robot["diverged"])
    out: dict[str, dict] = {}
    for name, values in per_robot.items():
        if name == "diverged":
            continue
        mean, half, n = mean_ci(np.asarray(values)[keep], level)
        out[name] = {"mean": mean, "ci95": half, "n": n}
    out["diverged"] = {"count": int((~keep).sum()), "robots": int(keep.size)}
    return out
