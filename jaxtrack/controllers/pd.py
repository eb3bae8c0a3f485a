"""The TD3 layer's own PD law ``u_TD3`` (gains of eq. 14; docs/DESIGN.md, "Controllers").

``v = v_d cos e3 + Kp1 e1 + Kd1 de1``,
``w = w_d + Kp2 e2 + Kp3 e3 + Kd2 de2 + Kd3 de3``, with the error rates of eq. 7-9 at
the measured body velocities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import Controller, gain_array, stateless_init
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement, error_rates, feed_forward, tracking_error

Array = jax.Array


@struct.dataclass
class PDGains:
    kp: Array
    kd: Array


def pd_command(gains: PDGains, error: Array, rates: Array, ref: ReferenceSample) -> Array:
    """The PD law for robot-frame error ``error`` and its rates ``rates``: the
    :func:`~jaxtrack.tracking.feed_forward` plus the proportional and derivative terms."""
    ff = feed_forward(error, ref)
    v = ff[0] + gains.kp[0] * error[0] + gains.kd[0] * rates[0]
    w = ff[1] + jnp.dot(gains.kp[1:], error[1:]) + jnp.dot(gains.kd[1:], rates[1:])
    return jnp.stack([v, w])


def _apply(gains: PDGains, state, measurement: Measurement, ref: ReferenceSample):
    error = tracking_error(measurement.pose, ref)
    return pd_command(gains, error, error_rates(error, measurement.velocity, ref), ref), state


def pd(kp=(1.0, 2.0, 2.0), kd=(0.0, 0.0, 0.0)) -> Controller:
    """PD controller; ``kp = (Kp1, Kp2, Kp3)``, ``kd = (Kd1, Kd2, Kd3)``."""
    gains = PDGains(kp=gain_array("kp", kp, 3), kd=gain_array("kd", kd, 3))
    return Controller(gains, stateless_init, _apply, "pd")
