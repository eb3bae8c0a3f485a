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


def gain_array(name: str, value: Any, size: int | None = None, positive: bool = False) -> Array:
    """Validate a gain (scalar or vector) and return it as float32.

    Raises ``ValueError`` with one sentence for NaN, infinite, negative (or, with
    ``positive``, zero) values or a wrong length.
    """
    array = jnp.asarray(value, jnp.float32)
    if size is not None:
        if array.ndim == 0:
            array = jnp.full((size,), array)
        if array.shape != (size,):
            raise ValueError(
                f"gain {name} must have {size} values, got shape {tuple(array.shape)}."
            )
    if not isinstance(array, jax.core.Tracer):
        values = [float(x) for x in jnp.ravel(array)]
        bound = "> 0" if positive else ">= 0"
        for x in values:
            if not math.isfinite(x) or x < 0 or (positive and x == 0):
                raise ValueError(f"gain {name} must be finite and {bound}, got {x}.")
    return array
