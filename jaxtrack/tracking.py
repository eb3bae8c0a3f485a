"""Tracking errors (eq. 5-9), the feed-forward and the TD3 observation (eq. 13), per robot.

The world-frame error ``e = q_d - q`` (eq. 5) is rotated into the robot frame (eq. 6)
with ``e3`` wrapped; its rates follow eq. 7-9 with the robot's measured body velocities
(docs/DESIGN.md, "Tracking error and observation"). Controllers see the measured pose;
metrics always use the true pose. :func:`feed_forward` is the nominal command that every
error-feedback law here adds its correction to.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.references import ReferenceSample
from jaxtrack.robot import RobotParams, wrap_angle

Array = jax.Array


@struct.dataclass
class Measurement:
    """What a controller sees: the (possibly noisy) pose and the body velocities."""

    pose: Array
    velocity: Array


def tracking_error(pose: Array, ref: ReferenceSample) -> Array:
    """Eq. 5-6: ``(e1, e2, e3)`` in the robot frame; ``e3 = wrap(theta_d - theta)``."""
    ex, ey = ref.x - pose[0], ref.y - pose[1]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * ex + s * ey, -s * ex + c * ey, wrap_angle(ref.theta - pose[2])])


def error_rates(error: Array, velocity: Array, ref: ReferenceSample) -> Array:
    """Eq. 7-9: ``de1 = e2 w - v + v_d cos e3``, ``de2 = -e1 w + v_d sin e3``,
    ``de3 = w_d - w`` for body velocity ``(v, w)``."""
    e1, e2, e3 = error[0], error[1], error[2]
    v, w = velocity[0], velocity[1]
    return jnp.stack([e2 * w - v + ref.v * jnp.cos(e3), -e1 * w + ref.v * jnp.sin(e3), ref.w - w])


def feed_forward(error: Array, ref: ReferenceSample) -> Array:
    """The feed-forward ``(v_d cos e3, w_d)``, shape (2,); at ``e = 0`` it is the
    reference's own ``(v_d, w_d)``, which keeps ``de = 0`` (eq. 7-9). Kanayama's law, the
    PD law (gains of eq. 14), the SMC's equivalent control (eq. 27), the LQR and the NNFZ
    (eq. 21, a correction) add their feedback to it. The shape check runs at trace time."""
    chex.assert_shape(error, (3,))
    return jnp.stack([ref.v * jnp.cos(error[2]), ref.w])


@struct.dataclass
class ObservationScales:
    """Fixed scales that bring each eq. 13 entry to order one (documented in
    docs/DESIGN.md): errors by (0.3 m, 0.3 m, 0.5 rad), their rates by (0.3 m/s, 0.3 m/s,
    1 rad/s), integrals by ``integral_clip`` after clipping at +-``integral_clip`` (m s,
    rad s), and the reference terms by the robot's limits."""

    error: tuple[float, float, float] = (0.3, 0.3, 0.5)
    rate: tuple[float, float, float] = (0.3, 0.3, 1.0)
    integral_clip: float = 1.0


def clip_integral(integral: Array, scales: ObservationScales) -> Array:
    """Anti-wind-up: the error integral is kept within +-``integral_clip``."""
    return jnp.clip(integral, -scales.integral_clip, scales.integral_clip)


def observation(
    error: Array,
    rates: Array,
    integral: Array,
    ref: ReferenceSample,
    robot: RobotParams,
    scales: ObservationScales | None = None,
) -> Array:
    """Eq. 13, scaled: ``[e, de, int e, v_d, w_d, dv_d, dw_d]`` (13 values)."""
    scales = ObservationScales() if scales is None else scales
    reference_terms = jnp.stack(
        [ref.v / robot.v_max, ref.w / robot.w_max, ref.dv / robot.a_max, ref.dw / robot.alpha_max]
    )
    return jnp.concatenate(
        [
            error / jnp.asarray(scales.error),
            rates / jnp.asarray(scales.rate),
            clip_integral(integral, scales) / scales.integral_clip,
            reference_terms,
        ]
    )
