"""Tracking metrics of Tables 4-6 and the Lyapunov check (eq. 33-36), defined once.

Every metric is a running accumulator over one robot's samples: :func:`update` folds one
sample (the TRUE pose's errors, the applied command, the true body velocity) into an
:class:`Accumulator` and :func:`finalize` turns it into the numbers. The same pair serves
both paths (docs/EVALUATION.md, "Metrics"):

* streaming, inside the rollout's ``lax.scan`` (``jaxtrack.evaluate_metrics``, the sweep):
  nothing per time step is stored;
* recorded, :func:`summarize` on a :class:`~jaxtrack.records.Rollout`: the same
  accumulator scanned over the stored arrays.

:func:`aggregate` reports a mean with a 95 % confidence interval over robots (Student's
t), leaving out robots flagged as diverged (and counting them).

Integrals are left Riemann sums over the samples ``t_k = k Ts`` (the command is held
over each sample, so for the control effort this is exact). Sums are compensated
(Kahan), so a 6000-sample sum in float32 is as accurate as a pairwise one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.controllers.smc import SMCGains, sliding_surface
from jaxtrack.records import Rollout
from jaxtrack.references import ReferenceSample

Array = jax.Array

#: Position-error threshold for convergence and settling (m).
THRESHOLD = 0.05
#: Transient excluded from the steady-state RMSE (s).
TRANSIENT = 10.0
#: Sliding-surface slopes ``lambda`` of ``s = de + lambda e`` (eq. 25) in the Lyapunov
#: candidate of eq. 33 (1/s, rad/(m s)); the same for every controller, so the check is
#: comparable across them.
LYAPUNOV_LAMBDA = (2.0, 1.0)
#: Radius of the ultimate bound of eq. 36, ``|e| <= sqrt(2 delta / lambda_min(Q))``, on
#: ``e = (e1, e2, e3)`` in (m, m, rad); with ``P = I``, ``Q = I`` in eq. 33 this is
#: ``delta = 1.25e-3`` (docs/EVALUATION.md, "Lyapunov check").
LYAPUNOV_BOUND = 0.05

#: The columns of Tables 4 and 5, with units, in display order, and the Lyapunov check.
METRICS = {
    "rmse": "RMSE (m)",
    "iae": "IAE (m s)",
    "effort": "Control effort (m²/s + rad²/s)",
    "max_position_error": "Max position error (m)",
    "max_heading_error": "Max orientation error (rad)",
    "convergence_time": "Convergence time (s)",
    "settling_time": "Settling time (s)",
    "overshoot": "Overshoot (%)",
    "steady_rmse": "Steady-state RMSE (m)",
    "chattering": "Chattering (rad/s)",
    "lyapunov_decrease": "Lyapunov decrease fraction",
}


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """The constants of one run's metrics (static: hashable, compiled in)."""

    ts: float
    steps: int
    threshold: float = THRESHOLD
    transient: float = TRANSIENT
    bound: float = LYAPUNOV_BOUND
    lam: tuple[float, float] = LYAPUNOV_LAMBDA

    @property
    def steady_start(self) -> int:
        """First sample of the steady-state window (the last sample if the run is shorter
        than the transient)."""
        return min(int(round(self.transient / self.ts)), self.steps - 1)


@struct.dataclass
class MetricSample:
    """One robot at one sample: the true errors before the step, the applied command,
    the true body velocity and the reference's ``(v_d, w_d)``."""

    position_error: Array
    error: Array
    command: Array
    velocity: Array
    reference_velocity: Array


@struct.dataclass
class Accumulator:
    """Running sums (with Kahan compensations ``c_*``), maxima, first and last threshold
    crossings, the initial lateral error and its opposite-side excursion, the previous
    ``w`` and Lyapunov value, and the Lyapunov decrease counts, of one robot."""

    k: Array
    sq: Array
    c_sq: Array
    abs: Array
    c_abs: Array
    effort: Array
    c_effort: Array
    steady: Array
    c_steady: Array
    chatter: Array
    c_chatter: Array
    max_position: Array
    max_heading: Array
    first_below: Array
    last_above: Array
    e2_initial: Array
    excursion: Array
    prev_w: Array
    prev_value: Array
    prev_outside: Array
    outside: Array
    decreasing: Array


def init() -> Accumulator:
    """The accumulator before the first sample (one robot)."""
    zero, minus_one = jnp.float32(0.0), jnp.int32(-1)
    return Accumulator(
        k=jnp.int32(0),
        **{name: zero for name in ("sq", "c_sq", "abs", "c_abs", "effort", "c_effort")},
        **{name: zero for name in ("steady", "c_steady", "chatter", "c_chatter")},
        max_position=zero,
        max_heading=zero,
        first_below=minus_one,
        last_above=minus_one,
        e2_initial=zero,
        excursion=zero,
        prev_w=zero,
        prev_value=zero,
        prev_outside=jnp.bool_(False),
        outside=jnp.int32(0),
        decreasing=jnp.int32(0),
    )


def _kahan(total: Array, comp: Array, x: Array) -> tuple[Array, Array]:
    """Compensated ``total + x``: returns the new sum and compensation."""
    y = x - comp
    t = total + y
    return t, (t - total) - y


def lyapunov_candidate(
    error: Array, velocity: Array, reference_velocity: Array, lam: Any = LYAPUNOV_LAMBDA
) -> Array:
    """Eq. 33, ``V = (s^T P s + e^T Q e) / 2`` with ``P = I`` (2 x 2), ``Q = I`` (3 x 3),
    ``e`` the robot-frame error (eq. 6) and ``s = de + lambda e`` the sliding surface of
    eq. 25 (``de`` from eq. 7-8 at the body velocity ``(v, w)`` and the reference's
    ``(v_d, w_d)``). Broadcasts over leading axes of ``error`` (..., 3), ``velocity``
    (..., 2) and ``reference_velocity`` (..., 2)."""
    zero = jnp.zeros_like(error[..., 0])
    ref = ReferenceSample(
        x=zero,
        y=zero,
        theta=zero,
        v=reference_velocity[..., 0],
        w=reference_velocity[..., 1],
        dv=zero,
        dw=zero,
    )
    gains = SMCGains(lam=jnp.asarray(lam, jnp.float32), eta=None, phi=None)
    e = jnp.moveaxis(error, -1, 0)
    s1, s2 = sliding_surface(gains, e, velocity[..., 0], velocity[..., 1], ref)
    return 0.5 * (s1 * s1 + s2 * s2 + jnp.sum(error * error, axis=-1))


def lyapunov_value(sample: MetricSample, lam: tuple[float, float] = LYAPUNOV_LAMBDA) -> Array:
    """:func:`lyapunov_candidate` (eq. 33) of one sample."""
    return lyapunov_candidate(sample.error, sample.velocity, sample.reference_velocity, lam)


def update(acc: Accumulator, sample: MetricSample, config: MetricConfig) -> Accumulator:
    """Fold sample ``acc.k`` of one robot into ``acc`` (the one definition of every metric)."""
    k, ep, e2 = acc.k, sample.position_error, sample.error[1]
    v, w = sample.command[0], sample.command[1]
    first = k == 0
    sq, c_sq = _kahan(acc.sq, acc.c_sq, ep * ep)
    ab, c_ab = _kahan(acc.abs, acc.c_abs, ep)
    effort, c_effort = _kahan(acc.effort, acc.c_effort, v * v + w * w)
    in_steady = k >= config.steady_start
    steady, c_steady = _kahan(acc.steady, acc.c_steady, jnp.where(in_steady, ep * ep, 0.0))
    dw = jnp.where(first, 0.0, jnp.abs(w - acc.prev_w))
    chatter, c_chatter = _kahan(acc.chatter, acc.c_chatter, dw)
    e2_initial = jnp.where(first, e2, acc.e2_initial)
    side = -jnp.sign(e2_initial) * e2
    value = lyapunov_value(sample, config.lam)
    counted = acc.prev_outside & ~first
    return Accumulator(
        k=k + 1,
        sq=sq,
        c_sq=c_sq,
        abs=ab,
        c_abs=c_ab,
        effort=effort,
        c_effort=c_effort,
        steady=steady,
        c_steady=c_steady,
        chatter=chatter,
        c_chatter=c_chatter,
        max_position=jnp.maximum(acc.max_position, ep),
        max_heading=jnp.maximum(acc.max_heading, jnp.abs(sample.error[2])),
        first_below=jnp.where((acc.first_below < 0) & (ep < config.threshold), k, acc.first_below),
        last_above=jnp.where(ep >= config.threshold, k, acc.last_above),
        e2_initial=e2_initial,
        excursion=jnp.where(first, side, jnp.maximum(acc.excursion, side)),
        prev_w=w,
        prev_value=value,
        prev_outside=jnp.sqrt(jnp.sum(sample.error * sample.error)) > config.bound,
        outside=acc.outside + counted,
        decreasing=acc.decreasing + (counted & (value < acc.prev_value)),
    )


def finalize(acc: Accumulator, config: MetricConfig) -> dict[str, Array]:
    """The metrics of one robot from its accumulator after ``config.steps`` samples:

    RMSE ``sqrt(mean e_p^2)``; IAE ``sum e_p Ts``; effort ``sum (v^2 + w^2) Ts``; the largest
    ``e_p`` and ``|e3|``; convergence time (first ``e_p < threshold``, NaN if never);
    settling time (after which ``e_p`` stays below ``threshold``; 0 if always, NaN if above
    at the last sample); overshoot (largest excursion of ``e2`` to the side opposite its
    initial sign, % of ``|e2(0)|``; NaN if ``e2(0) = 0``); steady-state RMSE (from
    ``config.steady_start``); chattering (total variation of the applied ``w``); and the
    fraction of samples outside the bound of eq. 36 after which eq. 33 decreases (NaN if
    never outside).
    """
    n, ts = config.steps, config.ts
    nan = jnp.float32(jnp.nan)
    settled = jnp.where(acc.last_above >= 0, (acc.last_above + 1) * ts, 0.0)
    initial = jnp.abs(acc.e2_initial)
    return {
        "rmse": jnp.sqrt(acc.sq / n),
        "iae": acc.abs * ts,
        "effort": acc.effort * ts,
        "max_position_error": acc.max_position,
        "max_heading_error": acc.max_heading,
        "convergence_time": jnp.where(acc.first_below >= 0, acc.first_below * ts, nan),
        "settling_time": jnp.where(acc.last_above == n - 1, nan, settled),
        "overshoot": jnp.where(initial == 0, nan, 100 * jnp.maximum(acc.excursion, 0.0) / initial),
        "steady_rmse": jnp.sqrt(acc.steady / (n - config.steady_start)),
        "chattering": acc.chatter,
        "lyapunov_decrease": jnp.where(
            acc.outside > 0, acc.decreasing / jnp.maximum(acc.outside, 1), nan
        ),
    }


def robot_metrics(
    position_error: Array,
    error: Array,
    command: Array,
    ts: float,
    threshold: float = THRESHOLD,
    transient: float = TRANSIENT,
    velocity: Array | None = None,
    reference_velocity: Array | None = None,
) -> dict[str, Array]:
    """Every metric of one robot's recorded run (arrays over time; ``velocity`` and
    ``reference_velocity`` ``(steps, 2)`` default to zero, which matters only for the
    Lyapunov check)."""
    steps = position_error.shape[0]
    zeros = jnp.zeros((steps, 2), jnp.float32)
    samples = MetricSample(
        position_error=position_error,
        error=error,
        command=command,
        velocity=zeros if velocity is None else velocity,
        reference_velocity=zeros if reference_velocity is None else reference_velocity,
    )
    config = MetricConfig(float(ts), steps, threshold, transient)
    acc, _ = jax.lax.scan(lambda a, s: (update(a, s, config), None), init(), samples)
    return finalize(acc, config)


@partial(jax.jit, static_argnames=("config",))
def _batch_metrics(samples: MetricSample, config: MetricConfig) -> dict[str, Array]:
    """``samples`` time-major ``(steps, robots, ...)``: one scan over time of the
    vmapped update, as in the rollout."""
    robots = samples.position_error.shape[1]
    acc0 = jax.vmap(lambda _: init())(jnp.arange(robots))
    step = jax.vmap(update, in_axes=(0, 0, None))
    acc, _ = jax.lax.scan(lambda a, s: (step(a, s, config), None), acc0, samples)
    return jax.vmap(finalize, in_axes=(0, None))(acc, config)


def summarize(rollout: Rollout, threshold: float = THRESHOLD, transient: float = TRANSIENT) -> dict:
    """Per-robot metrics of a recorded rollout: ``{name: array (robots,)}`` plus
    ``diverged``; the same accumulators as the streaming path, scanned over the stored
    arrays."""
    if not isinstance(rollout, Rollout):
        raise ValueError(
            "summarize needs a Rollout from jt.simulate(..., record=True), got "
            f"{type(rollout).__name__}."
        )
    time_major = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    samples = MetricSample(
        position_error=time_major(rollout.position_error),
        error=time_major(rollout.error),
        command=time_major(rollout.command),
        velocity=time_major(rollout.velocity),
        reference_velocity=time_major(rollout.reference_velocity),
    )
    config = MetricConfig(float(rollout.ts), int(rollout.time.shape[0]), threshold, transient)
    out = _batch_metrics(samples, config)
    out["diverged"] = rollout.diverged
    return out


def select(per_robot: Mapping[str, Array], names: Any) -> dict[str, Array]:
    """The metrics ``names`` of a per-robot summary (plus ``diverged``); one sentence for
    a name that does not exist."""
    names = [names] if isinstance(names, str) else list(names)
    for name in names:
        if name not in METRICS:
            raise ValueError(f"unknown metric {name!r}; choose from {', '.join(METRICS)}.")
    return {**{name: per_robot[name] for name in names}, "diverged": per_robot["diverged"]}


@functools.lru_cache(maxsize=1024)
def student_t_quantile(p: float, dof: int) -> float:
    """Quantile of Student's t (bisection on the CDF via the regularised incomplete
    beta function); ``dof`` >= 1. Cached: a sweep asks for the same few quantiles for
    every metric of every cell, and each costs 80 evaluations of the CDF."""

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
    ``diverged`` (count).

    ``per_robot`` is the output of :func:`summarize` (or :func:`select` of it): refused
    with one sentence if it is not a mapping, lacks ``diverged`` or holds no metric."""
    if not isinstance(per_robot, Mapping):
        raise ValueError(
            "aggregate needs the per-robot dict of metrics.summarize(rollout), got "
            f"{type(per_robot).__name__}."
        )
    missing = [
        *(["'diverged'"] if "diverged" not in per_robot else []),
        *(["a metric such as 'rmse'"] if not set(per_robot) - {"diverged"} else []),
    ]
    if missing:
        raise ValueError(
            f"aggregate needs the per-robot dict of metrics.summarize(rollout); it is missing "
            f"{' and '.join(missing)} (got keys {sorted(per_robot)})."
        )
    keep = ~np.asarray(per_robot["diverged"], bool)
    for name, values in per_robot.items():
        if np.shape(values)[:1] != keep.shape:
            raise ValueError(
                f"aggregate needs one value per robot in every entry; {name!r} has shape "
                f"{np.shape(values)}, but 'diverged' has {keep.shape}."
            )
    out: dict[str, dict] = {}
    for name, values in per_robot.items():
        if name == "diverged":
            continue
        mean, half, n = mean_ci(np.asarray(values)[keep], level)
        out[name] = {"mean": mean, "ci95": half, "n": n}
    out["diverged"] = {"count": int((~keep).sum()), "robots": int(keep.size)}
    return out
