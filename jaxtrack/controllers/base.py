"""The one controller interface (docs/DESIGN.md, "Controllers").

A :class:`Controller` bundles parameters (a pytree, so gains can be ``vmap``-ed in a
gain search or set by an agent) with two pure functions::

    init(params, key) -> state
    apply(params, state, measurement, reference_sample) -> (u, state)

``u = (v, w)`` is the raw command; every controller's output then goes through the same
saturation and rate limits (:func:`jaxtrack.robot.actuate`) in the rollout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement

Array = jax.Array
InitFn = Callable[[Any, Array], Any]
ApplyFn = Callable[[Any, Any, Measurement, ReferenceSample], tuple[Array, Any]]


@struct.dataclass
class Controller:
    """Parameters plus the static ``init``/``apply`` pair of one control law."""

    params: Any
    init_fn: InitFn = struct.field(pytree_node=False)
    apply_fn: ApplyFn = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False)

    def init(self, key: Array) -> Any:
        """Per-robot controller state (``()`` for memoryless laws)."""
        return self.init_fn(self.params, key)

    def apply(
        self, state: Any, measurement: Measurement, reference: ReferenceSample
    ) -> tuple[Array, Any]:
        """The raw command ``(v, w)`` and the next controller state, for ONE robot (the
        shapes are checked at trace time: pose (3,), velocity (2,), command (2,))."""
        chex.assert_shape([measurement.pose, measurement.velocity], [(3,), (2,)])
        u, state = self.apply_fn(self.params, state, measurement, reference)
        chex.assert_shape(u, (2,))
        return u, state


def stateless_init(params: Any, key: Array) -> tuple:
    """``init`` of a memoryless control law."""
    del params, key
    return ()


#: Upper end of every gain's admissible range, as a multiple of its scale (the tuned
#: default, or the scale its docstring states where that default is 0). At 1000 x the
#: tuned gain the command saturates the actuators (v_max 0.26 m/s, w_max 1.82 rad/s) at
#: errors 1000 x smaller than those the tuned controller reacts to: fractions of a
#: millimetre, under the noise scenario's position noise, so a larger gain only turns
#: the law into a bang-bang controller of the noise. The tuning grids
#: (:data:`jaxtrack.tuning.GRIDS`) reach at most 8 x the defaults.
GAIN_CEILING_FACTOR = 1000.0


def _shown(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def gain_array(
    name: str,
    value: Any,
    size: int | None = None,
    positive: bool = False,
    *,
    controller: str | None = None,
    high: float | tuple[float, ...] = math.inf,
    unit: str = "",
) -> Array:
    """Validate a gain (scalar or vector) and return it as float32: the one validator of
    every controller constructor's gains.

    The admissible range: finite numbers, ``>= 0`` (``> 0`` with ``positive``), at most
    ``high`` (one bound, or one per component), ``size`` values (a scalar is broadcast;
    without ``size`` any shape, e.g. a batch of gains, each value checked).
    Anything else is refused with one sentence naming ``controller`` and the gain, e.g.
    ``"kanayama: kx must be a number >= 0 and at most 2000 (1/s), got 'abc'."``. Traced
    values are not checked (a gain search or an agent sets them inside a trace).
    """
    bound = "> 0" if positive else ">= 0"
    highs = np.broadcast_to(np.asarray(high, np.float64), (size,) if size else ())
    if np.all(highs == highs.flat[0]):
        shown_high = f"{float(highs.flat[0]):g}"
    else:
        shown_high = "(" + ", ".join(f"{h:g}" for h in highs) + ")"
    limit = "" if np.all(np.isinf(highs)) else f" and at most {shown_high}"
    what = "a number" if size is None else f"{size} numbers (or one for all)"
    allowed = f"{what} {bound}{limit}" + (f" ({unit})" if unit else "")
    prefix = f"{controller}: {name}" if controller else f"gain {name}"
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(value)):
        array = jnp.asarray(value, jnp.float32)
        if size is not None and array.ndim == 0:
            array = jnp.full((size,), array)
        if size is not None and array.shape != (size,):
            raise ValueError(f"{prefix} must be {allowed}, got shape {tuple(array.shape)}.")
        return array
    try:
        values = None if isinstance(value, str | bytes) else np.asarray(value, np.float64)
    except (TypeError, ValueError):
        values = None
    if value is None:  # np.asarray(None, float) would be NaN
        values = None
    if values is None or values.dtype == object:
        raise ValueError(f"{prefix} must be {allowed}, got {_shown(value)}.")
    if size is not None:
        if values.ndim == 0:
            values = np.full((size,), values)
        if values.shape != (size,):
            raise ValueError(f"{prefix} must be {allowed}, got shape {values.shape}.")
    bad = ~np.isfinite(values) | (values < 0) | (values > highs)
    if positive:
        bad |= values == 0
    if bad.any():
        shown = values if values.ndim == 0 else values[bad][0]
        raise ValueError(f"{prefix} must be {allowed}, got {float(shown):g}.")
    return jnp.asarray(values, jnp.float32)
