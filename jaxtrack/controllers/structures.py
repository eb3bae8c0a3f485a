"""The four learned policy structures on one TD3 engine (docs/HYBRID.md, "Policy structures").

A :class:`Structure` turns an agent action in ``[-1, 1]^action_size`` into a per-robot
command law. Every decision interval the action is ``decode``-d once (gains, or a command
offset); between decisions the decoded value is held and ``command`` runs every control
sample with the structure's own controller state (the NNFZ of the hybrid adapts there).

* ``hybrid`` (13 actions): the 10 gains of eq. 14 and the 3 fusion logits of eq. 32,
  each squashed into a documented range around the ``hybrid-fixed`` centre
  (:data:`HYBRID_RANGES`), then :func:`jaxtrack.controllers.hybrid.hybrid_command`. The
  ZERO action is exactly ``hybrid-fixed``.
* ``td3`` (2 actions): the agent outputs ``(v, w) = a * (v_max, w_max)`` directly (the
  paper's "TD3" baseline).
* ``td3-pd`` (6 actions): the agent sets the gains ``Kp, Kd`` of the hybrid's TD3 layer
  ``u_TD3`` (eq. 14, the PD law with the reference's feed-forward), squashed as the
  hybrid's are around the ``pd`` registry gains; the zero action is that ``pd``.
* ``lqr-rl`` (2 actions): the scheduled LQR (``lqr()``, tuned) plus a bounded learned
  residual ``a * RESIDUAL_FRACTION * (v_max, w_max)`` (the paper's "LQR+RL"); the zero
  action is the tuned LQR.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.controllers import hybrid as hy
from jaxtrack.controllers.anfis import nnfz_init
from jaxtrack.controllers.lqr import LQRParams, lqr, lqr_command
from jaxtrack.controllers.pd import PDGains, pd, pd_command
from jaxtrack.references import ReferenceSample
from jaxtrack.robot import RobotParams
from jaxtrack.tracking import Measurement, error_rates, tracking_error

Array = jax.Array


@struct.dataclass
class Structure:
    """A policy structure: ``params`` (a pytree) and three static pure functions,

    * ``decode(params, action) -> decoded`` (once per decision interval),
    * ``init(params, key) -> state`` (per robot),
    * ``command(params, decoded, state, measurement, reference) -> (u, state)`` (per sample).
    """

    params: Any
    decode_fn: Callable[[Any, Array], Any] = struct.field(pytree_node=False)
    init_fn: Callable[[Any, Array], Any] = struct.field(pytree_node=False)
    command_fn: Callable[..., tuple[Array, Any]] = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False)

    def decode(self, action: Array) -> Any:
        """The decoded action (gains or a command) for ``action`` in [-1, 1]."""
        return self.decode_fn(self.params, jnp.asarray(action, jnp.float32))

    def init(self, key: Array) -> Any:
        """Per-robot controller state of the structure's control law."""
        return self.init_fn(self.params, key)

    def command(
        self, decoded: Any, state: Any, measurement: Measurement, reference: ReferenceSample
    ) -> tuple[Array, Any]:
        """The raw command ``(v, w)`` for a held ``decoded`` action."""
        return self.command_fn(self.params, decoded, state, measurement, reference)


# --------------------------------------------------------------------------------------
# Gain ranges: piecewise log-space (or linear) maps with the centre at a = 0
# --------------------------------------------------------------------------------------


@struct.dataclass
class GainRanges:
    """Per-gain ``low <= centre <= high``; gains where ``log`` is set (all with
    ``low > 0``) are mapped in log space, the others linearly (see :func:`squash`)."""

    low: Array
    centre: Array
    high: Array
    log: Array


def squash(ranges: GainRanges, action: Array) -> Array:
    """``a`` in [-1, 1] to a gain in ``[low, high]``, ``a = 0`` exactly at ``centre``.

    Log-space where ``ranges.log``: ``g = c (high/c)^a`` for ``a >= 0`` and ``c (c/low)^a``
    for ``a < 0``; linear elsewhere: ``g = c + a (high - c)`` or ``c + a (c - low)``.
    ``c * exp(0)`` and ``c + 0`` are exactly ``c``, so the zero action is bitwise the
    centre."""
    a = jnp.clip(action, -1.0, 1.0)
    c, lo, hi = ranges.centre, ranges.low, ranges.high
    positive = ranges.log
    safe = lambda x: jnp.where(positive, x, 1.0)  # noqa: E731
    log_up, log_down = jnp.log(safe(hi) / safe(c)), jnp.log(safe(c) / safe(lo))
    geometric = c * jnp.exp(a * jnp.where(a >= 0, log_up, log_down))
    linear = c + a * jnp.where(a >= 0, hi - c, c - lo)
    return jnp.where(positive, geometric, linear)


#: Gain ranges of the ``hybrid`` structure, in the order of eq. 14 plus the logits:
#: ``(kind, low, high)`` per gain, ``kind`` ``"factor"`` (log space, ``[c/f, c f]``)
#: or ``"span"`` (linear, ``[max(c - s, 0), c + s]``; logits ``[c - s, c + s]``).
HYBRID_RANGES = {
    "kp": ("factor", 4.0),
    "kd": ("span", 0.5),
    "lam": ("factor", 4.0),
    "eta": ("span", (0.1, 1.0)),
    "logits": ("span", 4.0),
}
GAIN_FIELDS = ("kp", "kd", "lam", "eta", "logits")
GAIN_SIZES = {"kp": 3, "kd": 3, "lam": 2, "eta": 2, "logits": 3}


def hybrid_ranges(centre: Any, fields: tuple[str, ...] = GAIN_FIELDS) -> GainRanges:
    """:data:`HYBRID_RANGES` of ``fields`` around ``centre`` (gains with those fields). A
    ``"factor"`` gain with a zero centre falls back to the linear span ``[0, f]``; a linear
    gain never goes below 0 (the logits may)."""
    lows, highs, logs = [], [], []
    for name in fields:
        kind, size = HYBRID_RANGES[name]
        c = np.asarray(getattr(centre, name), np.float64)
        s = np.broadcast_to(np.asarray(size, np.float64), c.shape)
        if kind == "factor":
            lo = np.where(c > 0, c / s, 0.0)
            hi = np.where(c > 0, c * s, s)
        else:
            lo = c - s if name == "logits" else np.maximum(c - s, 0.0)
            hi = c + s
        lows.append(lo)
        highs.append(hi)
        logs.append((lo > 0) if kind == "factor" else np.zeros(c.shape, bool))
    f32 = lambda xs: jnp.asarray(np.concatenate(xs), jnp.float32)  # noqa: E731
    # The centre is kept as the float32 gains themselves, so decode(0) == centre bitwise.
    centre_f32 = jnp.concatenate([jnp.ravel(getattr(centre, n)) for n in fields])
    return GainRanges(
        low=f32(lows),
        centre=centre_f32.astype(jnp.float32),
        high=f32(highs),
        log=jnp.asarray(np.concatenate(logs)),
    )


def split_gains(flat: Array) -> hy.HybridGains:
    """A flat (13,) vector in :data:`GAIN_FIELDS` order as :class:`HybridGains`."""
    out, i = {}, 0
    for name in GAIN_FIELDS:
        out[name] = flat[i : i + GAIN_SIZES[name]]
        i += GAIN_SIZES[name]
    return hy.HybridGains(**out)


@struct.dataclass
class HybridStructureParams:
    ranges: GainRanges
    layers: hy.HybridLayers


def _hybrid_decode(params: HybridStructureParams, action: Array) -> hy.HybridGains:
    return split_gains(squash(params.ranges, action))


def _hybrid_init(params: HybridStructureParams, key: Array) -> Any:
    return nnfz_init(params.layers.nnfz, key)


def _hybrid_command(params: HybridStructureParams, decoded, state, measurement, ref):
    return hy.hybrid_command(decoded, state, measurement, ref, params.layers)


def hybrid_structure(fixed: Any = None) -> Structure:
    """The ``hybrid`` structure centred on ``fixed`` (a ``hybrid_fixed()`` controller,
    default the tuned one): ``decode(0)`` gives its gains exactly."""
    fixed = hy.hybrid_fixed() if fixed is None else fixed
    if not isinstance(fixed.params, hy.HybridParams):
        raise ValueError(f"fixed must be a hybrid_fixed() controller, got {fixed.name!r}.")
    params = HybridStructureParams(
        ranges=hybrid_ranges(fixed.params.gains), layers=fixed.params.layers
    )
    return Structure(params, _hybrid_decode, _hybrid_init, _hybrid_command, 13, "hybrid")


# --------------------------------------------------------------------------------------
# td3: the agent's (v, w) directly
# --------------------------------------------------------------------------------------


def _stateless(params: Any, key: Array) -> tuple:
    del params, key
    return ()


def _td3_decode(limits: Array, action: Array) -> Array:
    return jnp.clip(action, -1.0, 1.0) * limits


def _held_command(params: Any, decoded: Array, state, measurement, ref):
    del params, measurement, ref
    return decoded, state


def td3_structure(robot: RobotParams | None = None) -> Structure:
    """The ``td3`` structure: ``(v, w) = a * (v_max, w_max)``."""
    robot = RobotParams() if robot is None else robot
    limits = jnp.asarray([robot.v_max, robot.w_max], jnp.float32)
    return Structure(limits, _td3_decode, _stateless, _held_command, 2, "td3")


# --------------------------------------------------------------------------------------
# td3-pd: the agent's gains of the TD3 layer's PD law
# --------------------------------------------------------------------------------------

#: The gains the ``td3-pd`` agent sets, in action order (3 each).
PD_FIELDS = ("kp", "kd")


@struct.dataclass
class PDStructureParams:
    ranges: GainRanges


def _pd_decode(params: PDStructureParams, action: Array) -> PDGains:
    flat = squash(params.ranges, action)
    return PDGains(kp=flat[:3], kd=flat[3:])


def _pd_command(params: PDStructureParams, decoded: PDGains, state, measurement, ref):
    del params
    error = tracking_error(measurement.pose, ref)
    return pd_command(decoded, error, error_rates(error, measurement.velocity, ref), ref), state


def td3_pd_structure(robot: RobotParams | None = None, fixed: Any = None) -> Structure:
    """The ``td3-pd`` structure centred on ``fixed`` (a ``pd()`` controller, default the
    registry's gains): ``decode(0)`` gives its gains exactly. ``robot`` is unused (the PD
    law takes no limits), for the registry's one signature."""
    del robot
    fixed = pd() if fixed is None else fixed
    if not isinstance(fixed.params, PDGains):
        raise ValueError(f"fixed must be a pd() controller, got {fixed.name!r}.")
    params = PDStructureParams(ranges=hybrid_ranges(fixed.params, PD_FIELDS))
    return Structure(params, _pd_decode, _stateless, _pd_command, 6, "td3-pd")


# --------------------------------------------------------------------------------------
# lqr-rl: scheduled LQR plus a bounded residual
# --------------------------------------------------------------------------------------

#: Residual bound of ``lqr-rl`` as a fraction of ``(v_max, w_max)``.
RESIDUAL_FRACTION = 0.25


@struct.dataclass
class LQRRLParams:
    lqr: LQRParams
    bound: Array


def _lqr_rl_decode(params: LQRRLParams, action: Array) -> Array:
    return jnp.clip(action, -1.0, 1.0) * params.bound


def _lqr_rl_command(params: LQRRLParams, decoded: Array, state, measurement, ref):
    error = tracking_error(measurement.pose, ref)
    return lqr_command(params.lqr, error, ref) + decoded, state


def lqr_rl_structure(robot: RobotParams | None = None) -> Structure:
    """The ``lqr-rl`` structure: ``lqr()`` (tuned weights) plus
    ``a * RESIDUAL_FRACTION * (v_max, w_max)``."""
    robot = RobotParams() if robot is None else robot
    bound = RESIDUAL_FRACTION * jnp.asarray([robot.v_max, robot.w_max], jnp.float32)
    params = LQRRLParams(lqr=lqr(robot=robot).params, bound=bound)
    return Structure(params, _lqr_rl_decode, _stateless, _lqr_rl_command, 2, "lqr-rl")
