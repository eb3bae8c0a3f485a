"""Sliding-mode controller (eq. 25-30), corrected (docs/DESIGN.md, "SMC").

The paper's law, ``s = de + lambda e`` (eq. 25), ``u = u_eq + u_sw`` (eq. 26) with
``u_eq = [v_d cos e3 + lambda1 e1, w_d + lambda2 e2]`` (eq. 27) and
``u_sw = -[eta1 sat(s1/phi1), eta2 sat(s2/phi2)]`` (eq. 29-30), does not work as printed:

1. ``s`` contains ``de``, which by eq. 7-8 contains the very command being computed
   (an algebraic loop). The corrected law evaluates the error rates with the
   equivalent control: ``s = de(u_eq) + lambda e``, i.e. ``s1 = e2 w_eq`` and
   ``s2 = -e1 w_eq + v_d sin e3 + lambda2 e2``.
2. The sign. By eq. 7, ``ds1/dv = -1``, so ``v = v_eq + eta1 sat(s1/phi1)`` drives ``s1``
   towards zero (``s1 ds1 < 0``); by eq. 8-9, ``d^2 e2/dt^2`` contains
   ``-v_d cos(e3) w``, so for forward driving (``v_d cos e3 > 0``)
   ``w = w_eq + eta2 sat(s2/phi2)`` gives ``s2 ds2/dt < 0``. The printed minus sign does
   the opposite: ``e = 0`` is unstable and the robot settles driving backwards
   (``e3 = pi``), where ``cos e3 < 0`` flips the sign back.
3. ``eta = (10, 15)`` is 38x and 8x the actuator limits (0.26 m/s, 1.82 rad/s); the
   corrected law takes its gains in actuator units (m/s and rad/s).

``literal=True`` gives the printed law (minus sign, the error rates from the measured
velocities, which is what an implementation of the algebraic loop computes), kept to
show that it diverges (tests/test_controllers.py).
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
class SMCGains:
    lam: Array
    eta: Array
    phi: Array


def sat(x: Array) -> Array:
    """Eq. 30: ``x`` inside [-1, 1], ``sign(x)`` outside."""
    return jnp.clip(x, -1.0, 1.0)


def equivalent_control(gains: SMCGains, error: Array, ref: ReferenceSample) -> tuple[Array, Array]:
    """Eq. 27: ``u_eq = (v_d cos e3 + lambda1 e1, w_d + lambda2 e2)``, per channel (the
    :func:`~jaxtrack.tracking.feed_forward` plus ``lambda e``)."""
    ff = feed_forward(error, ref)
    return ff[0] + gains.lam[0] * error[0], ff[1] + gains.lam[1] * error[1]


def sliding_surface(
    gains: SMCGains, error: Array, v: Array, w: Array, ref: ReferenceSample
) -> tuple[Array, Array]:
    """Eq. 25, ``s = de + lambda e``, with ``de`` from eq. 7-8 at body velocity ``(v, w)``."""
    rates = error_rates(error, jnp.stack([v, w]), ref)
    return rates[0] + gains.lam[0] * error[0], rates[1] + gains.lam[1] * error[1]


def _switched(gains: SMCGains, v: Array, w: Array, s1: Array, s2: Array, sign: float) -> Array:
    """``u_eq + sign * [eta1 sat(s1/phi1), eta2 sat(s2/phi2)]``, channel by channel."""
    return jnp.stack(
        [
            v + sign * gains.eta[0] * sat(s1 / gains.phi[0]),
            w + sign * gains.eta[1] * sat(s2 / gains.phi[1]),
        ]
    )


def smc_command(gains: SMCGains, error: Array, ref: ReferenceSample) -> Array:
    """The corrected SMC law (see the module docstring)."""
    v_eq, w_eq = equivalent_control(gains, error, ref)
    return _switched(gains, v_eq, w_eq, *sliding_surface(gains, error, v_eq, w_eq, ref), 1.0)


def smc_literal_command(
    gains: SMCGains, error: Array, velocity: Array, ref: ReferenceSample
) -> Array:
    """Eq. 25-30 as printed, with the error rates from the measured ``velocity``."""
    s1, s2 = sliding_surface(gains, error, velocity[0], velocity[1], ref)
    return _switched(gains, *equivalent_control(gains, error, ref), s1, s2, -1.0)


def _apply_corrected(gains, state, measurement: Measurement, ref: ReferenceSample):
    return smc_command(gains, tracking_error(measurement.pose, ref), ref), state


def _apply_literal(gains, state, measurement: Measurement, ref: ReferenceSample):
    error = tracking_error(measurement.pose, ref)
    return smc_literal_command(gains, error, measurement.velocity, ref), state


#: Defaults from the vectorised gain search (docs/TUNING.md, ``python -m jaxtrack.tuning``).
DEFAULT_GAINS = {"lam": (2.0, 1.0), "eta": (0.0, 2.0), "phi": (0.2, 0.2)}
#: Table 2's values, for the paper-literal form.
PAPER_GAINS = {"lam": (5.0, 8.0), "eta": (10.0, 15.0), "phi": (0.1, 0.1)}
#: Upper ends of the admissible gains. ``lam`` and ``phi``: 1000 x the largest tuned or
#: Table 2 value (:data:`~jaxtrack.controllers.base.GAIN_CEILING_FACTOR`). ``eta`` is in
#: actuator units: at most 100 x the Waffle Pi's limits ``(v_max, w_max) = (0.26 m/s,
#: 1.82 rad/s)``, which keeps Table 2's ``eta = (10, 15)`` (38 x and 8 x) admissible; a
#: larger switching gain saturates the command whatever the sliding surface.
GAIN_CEILINGS = {
    "lam": GAIN_CEILING_FACTOR * 8.0,
    "eta": (26.0, 182.0),
    "phi": GAIN_CEILING_FACTOR * 0.2,
}
UNITS = {"lam": "1/s, rad/(m s)", "eta": "m/s, rad/s", "phi": "m/s"}


def smc_gain(name: str, value, positive: bool = False, controller: str = "smc"):
    """``lam``, ``eta`` or ``phi`` validated (two values in the admissible range)."""
    return gain_array(
        name,
        value,
        2,
        positive=positive,
        controller=controller,
        high=GAIN_CEILINGS[name],
        unit=UNITS[name],
    )


def smc(lam=None, eta=None, phi=None, literal: bool = False) -> Controller:
    """Sliding-mode controller. ``lam`` (1/s, rad/(m s)), ``eta`` (m/s, rad/s) and ``phi``
    (m/s) are pairs for the (v, w) channels. Defaults: the tuned gains for the corrected
    law, Table 2's for ``literal=True``.

    Admissible (:data:`GAIN_CEILINGS`): ``lam`` in ``[0, 8000]``, ``eta`` in
    ``[0, 26] m/s x [0, 182] rad/s`` (100 x the actuator limits), ``phi`` in
    ``(0, 200]`` (it divides ``s``); anything else is refused with one sentence naming
    the gain."""
    defaults = PAPER_GAINS if literal else DEFAULT_GAINS
    name = "smc_literal" if literal else "smc"
    gains = SMCGains(
        lam=smc_gain("lam", defaults["lam"] if lam is None else lam, controller=name),
        eta=smc_gain("eta", defaults["eta"] if eta is None else eta, controller=name),
        phi=smc_gain(
            "phi", defaults["phi"] if phi is None else phi, positive=True, controller=name
        ),
    )
    if literal:
        return Controller(gains, stateless_init, _apply_literal, "smc_literal")
    return Controller(gains, stateless_init, _apply_corrected, "smc")
