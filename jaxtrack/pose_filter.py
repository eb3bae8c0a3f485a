"""A pose filter any controller can look through (docs/DESIGN.md, "Pose filter").

The controllers see the measured pose, which the ``noise`` scenario corrupts with white
noise (5 cm, 0.1 rad per sample), and the measured body velocities, which it leaves alone
(wheel odometry). The filter fuses the two, as a complementary filter whose gain settles at a
constant (steady-state Kalman) value:

    predicted_k = arc(estimate_(k-1), v_k, w_k, Ts)        (eq. 1-3, exact for held (v, w))
    estimate_k  = predicted_k + K_k (measured_k - predicted_k)
    K_k = max(K, 1 / (k + 1)),  K = diag(Kp, Kp, Ktheta)

with the heading innovation wrapped to (-pi, pi]. ``(v_k, w_k)`` is the velocity the
measurement carries, the body velocity over the last sample, so on the kinematic plant the
prediction is the true pose and a noise-free run is unchanged; with ``K = 1`` the filter
is the identity. The gain starts at 1 (the first estimate is the first measurement) and
falls as ``1 / (k + 1)``, the Kalman gain of a constant observed in white noise from a
diffuse prior (the estimate is the mean of the measurements carried forward by the
odometry), until it reaches the steady-state gain ``K``. From there the noise passes with
variance ``K / (2 - K)`` of the raw one when the prediction is exact; what a smaller ``K``
costs is the lag behind a prediction error (the dynamic plant's velocity changes within a
sample). The gains are chosen by the vectorised search (docs/TUNING.md, "The pose filter").

``with_pose_filter(controller, pose_filter())`` wraps any :class:`Controller` (a baseline,
the hybrid or a trained run): the whole controller, every sub-controller and a policy's
observation included, sees the estimate instead of the measurement.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import Controller, gain_array
from jaxtrack.references import ReferenceSample
from jaxtrack.robot import RobotParams, integrate_pose_exact, wrap_angle
from jaxtrack.tracking import Measurement

Array = jax.Array

#: The name suffix of a filtered controller (``"kanayama+filter"``).
SUFFIX = "+filter"
#: The filter gains of :func:`pose_filter`'s defaults, from ``python -m jaxtrack.tuning
#: search --controllers kanayama+filter smc+filter lqr+filter --scenarios noise
#: --metric steady_rmse`` (docs/TUNING.md, "The pose filter").
POSITION_GAIN = 0.002
HEADING_GAIN = 0.0002


@struct.dataclass
class PoseFilter:
    """The filter's gains (each in (0, 1]; 1 passes the measurement through) and the
    sample time it predicts over."""

    position_gain: Array
    heading_gain: Array
    ts: float = struct.field(pytree_node=False, default=0.01)


@struct.dataclass
class PoseFilterState:
    """The last estimate (3,) and the number of measurements it fused."""

    estimate: Array
    count: Array


def pose_filter(
    position_gain: Any = POSITION_GAIN,
    heading_gain: Any = HEADING_GAIN,
    robot: RobotParams | None = None,
) -> PoseFilter:
    """The filter with gains ``Kp``, ``Ktheta`` in (0, 1] for ``robot``'s sample time
    (Table 1's robot by default); bad gains are refused in one sentence."""
    robot = RobotParams() if robot is None else robot
    gains = {
        name: gain_array(name, value, positive=True, controller="pose filter", high=1.0)
        for name, value in (("position_gain", position_gain), ("heading_gain", heading_gain))
    }
    return PoseFilter(**gains, ts=float(robot.ts))


def filter_init() -> PoseFilterState:
    """No estimate yet: the first update returns its measurement."""
    return PoseFilterState(estimate=jnp.zeros((3,), jnp.float32), count=jnp.int32(0))


def filter_update(
    params: PoseFilter, state: PoseFilterState, measurement: Measurement
) -> tuple[Array, PoseFilterState]:
    """One sample (module docstring): the estimate (3,) and the next state."""
    v, w = measurement.velocity[0], measurement.velocity[1]
    predicted = integrate_pose_exact(state.estimate, v, w, params.ts)
    innovation = measurement.pose - predicted
    innovation = innovation.at[2].set(wrap_angle(innovation[2]))
    steady = jnp.stack([params.position_gain, params.position_gain, params.heading_gain])
    gain = jnp.maximum(steady, 1.0 / (state.count.astype(jnp.float32) + 1.0))
    estimate = predicted + gain * innovation
    estimate = estimate.at[2].set(wrap_angle(estimate[2]))
    estimate = jnp.where(state.count == 0, measurement.pose, estimate)
    return estimate, PoseFilterState(estimate=estimate, count=state.count + 1)


@struct.dataclass
class FilteredParams:
    """A filtered controller's parameters: the filter's and the wrapped controller's."""

    filter: PoseFilter
    inner: Any


@functools.cache
def _filtered_fns(init_fn: Any, apply_fn: Any) -> tuple[Any, Any]:
    """``init``/``apply`` of the filtered controller around ``init_fn``/``apply_fn``, one
    pair per wrapped pair (so two wrappings of one law are the same compiled program)."""

    def init(params: FilteredParams, key: Array) -> tuple[PoseFilterState, Any]:
        return filter_init(), init_fn(params.inner, key)

    def apply(
        params: FilteredParams, state: Any, measurement: Measurement, ref: ReferenceSample
    ) -> tuple[Array, Any]:
        filter_state, inner_state = state
        estimate, filter_state = filter_update(params.filter, filter_state, measurement)
        u, inner_state = apply_fn(
            params.inner, inner_state, measurement.replace(pose=estimate), ref
        )
        return u, (filter_state, inner_state)

    return init, apply


def with_pose_filter(controller: Controller, params: PoseFilter | None = None) -> Controller:
    """``controller`` looking through the pose filter ``params`` (:func:`pose_filter`'s
    defaults if ``None``), named ``controller.name + "+filter"``."""
    if not isinstance(controller, Controller):
        raise ValueError(f"with_pose_filter needs a Controller, got {type(controller).__name__}.")
    params = pose_filter() if params is None else params
    init, apply = _filtered_fns(controller.init_fn, controller.apply_fn)
    return Controller(
        FilteredParams(filter=params, inner=controller.params),
        init,
        apply,
        controller.name + SUFFIX,
    )


#: ``evaluate.py --pose-filter``: every controller raw, through the filter, or both ways.
PIPELINES = ("off", "on", "both")


def base_name(name: str) -> str:
    """The controller a (possibly filtered) name wraps: ``"smc+filter"`` -> ``"smc"``."""
    return name.removesuffix(SUFFIX)


def pipeline_names(names: list[str], mode: str) -> list[str]:
    """The names ``evaluate.py --pose-filter mode`` evaluates: ``names`` (off), each with
    :data:`SUFFIX` (on), or each raw followed by its filtered twin (both). A name that is
    already filtered (``smc+filter``) stays as it is."""
    if mode not in PIPELINES:
        raise ValueError(f"--pose-filter must be one of {', '.join(PIPELINES)}, got {mode!r}.")
    if mode == "off":
        return list(names)
    chosen = []
    for name in names:
        twins = [base_name(name)] * (mode == "both") + [base_name(name) + SUFFIX]
        chosen += [n for n in twins if n not in chosen]
    return chosen
