"""The :class:`Reference` pytree and :func:`sample`: a curve ``t -> (x_d, y_d)`` and its
heading, speeds and their rates by forward-mode autodiff (docs/DESIGN.md, "References").

``theta_d = atan2(dy, dx)``, ``v_d = |(dx, dy)|``, ``w_d = d theta_d/dt``
(which autodiff gives as ``(dx ddy - dy ddx)/v_d^2``), ``dv_d`` and ``dw_d``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
Curve = Callable[[dict, Array], tuple[Array, Array]]


@struct.dataclass
class Reference:
    """A reference curve. ``position(t) = curve(params, time_scale * t)``.

    ``base_period`` is the period at ``time_scale = 1`` (``None`` if not periodic).
    """

    params: dict[str, Any]
    curve: Curve = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False)
    base_period: float | None = struct.field(pytree_node=False, default=None)

    @property
    def time_scale(self) -> Array:
        return self.params["time_scale"]

    def position(self, t: Array) -> Array:
        """``(x_d(t), y_d(t))`` as one array of shape ``(2,)``."""
        x, y = self.curve(self.params, self.params["time_scale"] * t)
        return jnp.stack([x, y])

    def period(self) -> float | None:
        """Period in seconds at the current time scale (needs concrete params)."""
        if self.base_period is None:
            return None
        return self.base_period / float(self.params["time_scale"])

    def with_time_scale(self, time_scale: float) -> Reference:
        """The same curve traversed ``time_scale`` times as fast; the time scale must be a
        positive finite number (the constructors' rule; a traced value is not checked)."""
        _check_positive(time_scale=time_scale)
        return self.replace(params={**self.params, "time_scale": _f32(time_scale)})


@struct.dataclass
class ReferenceSample:
    """The reference at one instant: pose, the ``v_d, w_d`` of eq. 7-9 and their rates."""

    x: Array
    y: Array
    theta: Array
    v: Array
    w: Array
    dv: Array
    dw: Array

    @property
    def pose(self) -> Array:
        return jnp.stack([self.x, self.y, self.theta])


def _derivative(f: Callable[[Array], Array]) -> Callable[[Array], Array]:
    """``t -> df/dt`` by forward-mode autodiff."""
    return lambda t: jax.jvp(f, (t,), (jnp.ones_like(t),))[1]


def pose_at(reference: Reference, t: Array) -> Array:
    """``(x_d, y_d, theta_d)`` at time ``t``, as :func:`sample` computes them, without the
    speeds and rates (a fraction of what :func:`sample` has to trace)."""
    t = jnp.asarray(t, jnp.float32)
    xy = reference.position(t)
    velocity = _derivative(reference.position)(t)
    return jnp.stack([xy[0], xy[1], jnp.arctan2(velocity[1], velocity[0])])


def sample(reference: Reference, t: Array) -> ReferenceSample:
    """Evaluate the reference and its derivatives at time ``t`` (a scalar)."""
    t = jnp.asarray(t, jnp.float32)
    velocity = _derivative(reference.position)
    speed = lambda s: jnp.linalg.norm(velocity(s))  # noqa: E731
    heading = lambda s: jnp.arctan2(velocity(s)[1], velocity(s)[0])  # noqa: E731
    turn_rate = _derivative(heading)
    xy = reference.position(t)
    return ReferenceSample(
        x=xy[0],
        y=xy[1],
        theta=heading(t),
        v=speed(t),
        w=turn_rate(t),
        dv=_derivative(speed)(t),
        dw=_derivative(turn_rate)(t),
    )


def _f32(value: float | Array) -> Array:
    return jnp.asarray(value, jnp.float32)


def _check_positive(**values: float) -> None:
    """One sentence unless every concrete value is a positive finite number (arrays are
    checked element by element; traced values are left to the trace)."""
    for name, value in values.items():
        if isinstance(value, jax.core.Tracer):
            continue
        if isinstance(value, jax.Array | np.ndarray | np.generic):
            array = np.asarray(value, np.float64)
            bad = array[~(np.isfinite(array) & (array > 0))]
            value = float(bad.flat[0]) if bad.size else None
        if isinstance(value, float | int) and not (math.isfinite(value) and value > 0):
            raise ValueError(
                f"reference parameter {name} must be a positive finite number, got {value}."
            )
