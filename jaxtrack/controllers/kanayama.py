"""Kanayama's tracking law (Kanayama et al. 1990), the classic baseline (docs/DESIGN.md,
"Controllers").

``v = v_d cos e3 + kx e1``, ``w = w_d + v_d (ky e2 + ktheta sin e3)`` on the robot-frame
errors of eq. 6. With ``V = (e1^2 + e2^2)/2 + (1 - cos e3)/ky``,
``dV/dt = -kx e1^2 - v_d ktheta sin^2(e3)/ky <= 0`` along eq. 7-9 (limits lifted).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import GAIN_CEILING_FACTOR, Controller, gain_array, stateless_init
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement, feed_forward, tracking_error

Array = jax.Array


@struct.dataclass
class KanayamaGains:
    kx: Array
    ky: Array
    ktheta: Array


def kanayama_command(gains: KanayamaGains, error: Array, ref: ReferenceSample) -> Array:
    """Kanayama's law for robot-frame error ``error``: :func:`~jaxtrack.tracking.feed_forward`
    plus ``(kx e1, v_d (ky e2 + ktheta sin e3))``."""
    e1, e2, e3 = error[0], error[1], error[2]
    ff = feed_forward(error, ref)
    v = ff[0] + gains.kx * e1
    w = ff[1] + ref.v * (gains.ky * e2 + gains.ktheta * jnp.sin(e3))
    return jnp.stack([v, w])


def lyapunov(gains: KanayamaGains, error: Array) -> Array:
    """Kanayama's Lyapunov function ``(e1^2 + e2^2)/2 + (1 - cos e3)/ky``."""
    return (error[0] ** 2 + error[1] ** 2) / 2 + (1 - jnp.cos(error[2])) / gains.ky


def _apply(
    gains: KanayamaGains, state: tuple, measurement: Measurement, ref: ReferenceSample
) -> tuple[Array, tuple]:
    return kanayama_command(gains, tracking_error(measurement.pose, ref), ref), state


#: Defaults from the vectorised gain search (docs/TUNING.md, ``python -m jaxtrack.tuning``).
DEFAULT_GAINS = {"kx": 2.0, "ky": 32.0, "ktheta": 8.0}
#: Upper ends of the admissible gains: :data:`~jaxtrack.controllers.base.GAIN_CEILING_FACTOR`
#: (1000) x the tuned defaults.
GAIN_CEILINGS = {name: GAIN_CEILING_FACTOR * value for name, value in DEFAULT_GAINS.items()}


def kanayama(
    kx: float = DEFAULT_GAINS["kx"],
    ky: float = DEFAULT_GAINS["ky"],
    ktheta: float = DEFAULT_GAINS["ktheta"],
) -> Controller:
    """Kanayama's controller; ``kx`` (1/s), ``ky`` (1/m^2), ``ktheta`` (1/m).

    Admissible: ``0 <= kx <= 2000``, ``0 < ky <= 32000`` (``ky`` divides the Lyapunov
    function), ``0 <= ktheta <= 8000``: up to 1000 x the tuned gains, beyond which the
    command saturates on sub-millimetre errors (:data:`GAIN_CEILINGS`,
    :data:`~jaxtrack.controllers.base.GAIN_CEILING_FACTOR`). Anything else (NaN, a
    string, a negative value) is refused with one sentence naming the gain."""
    check = lambda name, value, **kw: gain_array(  # noqa: E731
        name, value, controller="kanayama", high=GAIN_CEILINGS[name], **kw
    )
    gains = KanayamaGains(
        kx=check("kx", kx, unit="1/s"),
        ky=check("ky", ky, positive=True, unit="1/m^2"),
        ktheta=check("ktheta", ktheta, unit="1/m"),
    )
    return Controller(gains, stateless_init, _apply, "kanayama")
