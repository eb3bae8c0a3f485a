"""Feasibility of a reference for the robot (docs/DESIGN.md, "References"): the peaks of
``v_d, |w_d|, |dv_d|, |dw_d|`` against the actuator limits (:func:`check_feasibility`) and
the time-scaled variant within :data:`FEASIBLE_MARGIN` of them (:func:`feasible_variant`).
The paper's references (eq. 41-42) are not feasible for the Waffle Pi.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.references.sampling import Array, Reference, ReferenceSample, sample
from jaxtrack.robot import RobotParams, validate_robot

#: Fraction of each actuator limit that the ``feasible`` variant may use
#: (docs/DESIGN.md, "References").
FEASIBLE_MARGIN = 0.9


@struct.dataclass
class Feasibility:
    """Peak demands of a reference against the robot's limits.

    ``max_time_scale`` is the largest time scale at which every peak stays within
    ``margin`` of its limit: speeds scale with ``k``, accelerations with ``k^2``.
    """

    peak_v: float
    peak_w: float
    peak_dv: float
    peak_dw: float
    min_v: float
    ratio_v: float
    ratio_w: float
    ratio_dv: float
    ratio_dw: float
    feasible: bool
    max_time_scale: float
    margin: float

    def describe(self) -> str:
        """One line for logs and warnings."""
        return (
            f"peak v {self.peak_v:.3f} m/s ({self.ratio_v:.2f} x v_max), "
            f"|w| {self.peak_w:.3f} rad/s ({self.ratio_w:.2f} x), "
            f"|dv| {self.peak_dv:.3f} m/s^2 ({self.ratio_dv:.2f} x), "
            f"|dw| {self.peak_dw:.3f} rad/s^2 ({self.ratio_dw:.2f} x); "
            f"largest time scale within {self.margin:.0%} of the limits: "
            f"{self.max_time_scale:.3f}"
        )


_sample_times = jax.jit(jax.vmap(sample, in_axes=(None, 0)))

#: The sampled quantities in the order :func:`check_feasibility` reports the first
#: one that is not finite.
_SAMPLED = ("x", "y", "theta", "v", "w", "dv", "dw")


def _check_sampled_finite(s: ReferenceSample, times: Array) -> None:
    """One sentence naming the first quantity and time at which the samples are NaN or
    infinite."""
    values = np.stack([np.asarray(getattr(s, name)) for name in _SAMPLED])
    finite = np.isfinite(values)
    if finite.all():
        return
    i = int(np.argmax(~finite.all(axis=0)))
    j = int(np.argmax(~finite[:, i]))
    stopped = _SAMPLED[j] != "x" and _SAMPLED[j] != "y" and np.isfinite(values[:2, i]).all()
    hint = " (its heading and rates are undefined where its speed is 0)" if stopped else ""
    raise ValueError(
        f"check_feasibility: the reference is not finite; its {_SAMPLED[j]} is "
        f"{values[j, i]} at t = {float(times[i]):g} s{hint}."
    )


def check_feasibility(
    reference: Reference,
    robot: RobotParams | None = None,
    duration: float | None = None,
    samples: int = 20001,
    margin: float = FEASIBLE_MARGIN,
) -> Feasibility:
    """Peak ``v_d, |w_d|, |dv_d|, |dw_d|`` over one period (or ``duration`` seconds,
    default 120 s for aperiodic curves) against the robot's limits, and the largest time
    scale within ``margin`` of every limit.

    Refused with one sentence: ``reference`` not a :class:`Reference` (a name such as
    ``"circle"`` is for evaluate.py), ``robot`` not a valid :class:`RobotParams`
    (:func:`~jaxtrack.robot.validate_robot`), and a reference whose position, heading,
    speeds or their rates are NaN or infinite at a sampled time."""
    if not isinstance(reference, Reference):
        shown = (
            f"the string {reference!r}" if isinstance(reference, str) else type(reference).__name__
        )
        raise ValueError(
            "check_feasibility needs a Reference such as jt.references.circle() (names such "
            f"as 'circle' are for evaluate.py --references), got {shown}."
        )
    robot = RobotParams() if robot is None else robot
    if not isinstance(robot, RobotParams):
        raise ValueError(
            f"check_feasibility needs robot to be a RobotParams, got {type(robot).__name__}."
        )
    validate_robot(robot)
    if duration is None:
        duration = reference.period() or 120.0
    if not (duration > 0 and samples >= 2):
        raise ValueError("check_feasibility needs a positive duration and at least 2 samples.")
    times = jnp.linspace(0.0, duration, samples, dtype=jnp.float32)
    s = _sample_times(reference, times)
    _check_sampled_finite(s, times)
    peak_v, peak_w = float(jnp.max(s.v)), float(jnp.max(jnp.abs(s.w)))
    peak_dv, peak_dw = float(jnp.max(jnp.abs(s.dv))), float(jnp.max(jnp.abs(s.dw)))
    ratios = np.array(
        [
            peak_v / robot.v_max,
            peak_w / robot.w_max,
            peak_dv / robot.a_max,
            peak_dw / robot.alpha_max,
        ]
    )
    with np.errstate(divide="ignore"):
        factor = min(
            margin / ratios[0],
            margin / ratios[1],
            math.sqrt(margin / ratios[2]) if ratios[2] > 0 else math.inf,
            math.sqrt(margin / ratios[3]) if ratios[3] > 0 else math.inf,
        )
    return Feasibility(
        peak_v=peak_v,
        peak_w=peak_w,
        peak_dv=peak_dv,
        peak_dw=peak_dw,
        min_v=float(jnp.min(s.v)),
        ratio_v=float(ratios[0]),
        ratio_w=float(ratios[1]),
        ratio_dv=float(ratios[2]),
        ratio_dw=float(ratios[3]),
        feasible=bool(np.all(ratios <= 1.0)),
        max_time_scale=float(reference.time_scale) * factor,
        margin=margin,
    )


def feasible_variant(
    reference: Reference, robot: RobotParams | None = None, margin: float = FEASIBLE_MARGIN
) -> Reference:
    """The reference time-scaled so every peak is within ``margin`` of the limits."""
    report = check_feasibility(reference, robot, margin=margin)
    return reference.with_time_scale(report.max_time_scale)
