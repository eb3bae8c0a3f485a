"""The TD3 layer's own PD law ``u_TD3`` (gains of eq. 14; docs/DESIGN.md, "Controllers").

``v = v_d cos e3 + Kp1 e1 + Kd1 de1``,
``w = w_d + Kp2 e2 + Kp3 e3 + Kd2 de2 + Kd3 de3``, with the error rates of eq. 7-9 at
the measured body velocities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import GAIN_CEILING_FACTOR, Controller, gain_array, stateless_init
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


#: Scales of the PD gains: the largest tuned ``Kp`` (``Kp2 = 32`` of ``hybrid-fixed``,
#: docs/HYBRID.md) and, for the derivative gains whose default is 0, 1 (the error rate,
#: of the order of the reference speed, fed through once).
GAIN_SCALES = {"kp": 32.0, "kd": 1.0}
#: Upper ends of the admissible gains: 1000 x the scales
#: (:data:`~jaxtrack.controllers.base.GAIN_CEILING_FACTOR`).
GAIN_CEILINGS = {name: GAIN_CEILING_FACTOR * value for name, value in GAIN_SCALES.items()}


def pd_gain(name: str, value, controller: str = "pd"):
    """``kp`` or ``kd`` validated (three values in ``[0, GAIN_CEILINGS[name]]``)."""
    return gain_array(name, value, 3, controller=controller, high=GAIN_CEILINGS[name])


def pd(kp=(1.0, 2.0, 2.0), kd=(0.0, 0.0, 0.0)) -> Controller:
    """PD controller; ``kp = (Kp1, Kp2, Kp3)``, ``kd = (Kd1, Kd2, Kd3)``.

    Admissible: each ``Kp`` in ``[0, 32000]`` and each ``Kd`` in ``[0, 1000]``, 1000 x
    :data:`GAIN_SCALES` (beyond, the command saturates on sub-millimetre errors;
    :data:`~jaxtrack.controllers.base.GAIN_CEILING_FACTOR`); anything else is refused
    with one sentence naming the gain."""
    gains = PDGains(kp=pd_gain("kp", kp), kd=pd_gain("kd", kd))
    return Controller(gains, stateless_init, _apply, "pd")
