"""Plant randomisation: the ranges over which each training episode draws its true plant
(docs/HYBRID.md, "Plant randomisation").

A :class:`PlantRanges` (frozen, hashable: a static field of
:class:`jaxtrack.disturbances.Scenario`) gives, per episode and robot, uniform draws of the
actuator lag's time constant (s), the true mass and yaw inertia factors, the viscous wheel
friction factor and the measurement-noise factor, and a uniform choice of the extra
command latency (samples) among ``latency_steps``. :func:`draw_plant` samples one robot's
:class:`PlantDraw`; the closed loop applies it (``jaxtrack.closed_loop.advance``). The
controllers and the low-level loop keep the nominal values, as under the stress cells.

The identity ranges (the defaults) are the nominal plant: a scenario carries no ranges
then, and nothing in its rollout changes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.checks import is_int

Array = jax.Array

#: The largest extra latency a range may draw (samples): the delay line is this long.
MAX_LATENCY_STEPS = 50
#: The uniform ranges ``(low, high)`` of :class:`PlantRanges`; the factors must be positive,
#: the others >= 0.
UNIFORM_FIELDS = (
    "actuator_lag",
    "mass_factor",
    "inertia_factor",
    "friction_factor",
    "noise_factor",
)
FACTOR_FIELDS = ("mass_factor", "inertia_factor", "friction_factor")


@dataclasses.dataclass(frozen=True)
class PlantRanges:
    """Ranges of the true plant's per-episode draws (module docstring)."""

    actuator_lag: tuple[float, float] = (0.0, 0.0)
    """Time constant of the first-order actuator lag (s), uniform in [low, high]."""
    latency_steps: tuple[int, ...] = (0,)
    """Extra command latency (control samples), a uniform choice among these values."""
    mass_factor: tuple[float, float] = (1.0, 1.0)
    """True mass over nominal, uniform in [low, high] (times the ``params`` spread)."""
    inertia_factor: tuple[float, float] = (1.0, 1.0)
    """True yaw inertia over nominal, uniform in [low, high]."""
    friction_factor: tuple[float, float] = (1.0, 1.0)
    """True viscous wheel friction (``b_v``, ``b_w``) over nominal, uniform in [low, high]."""
    noise_factor: tuple[float, float] = (1.0, 1.0)
    """Measurement noise over the scenario's (0 under noise-free scenarios), uniform."""

    def __post_init__(self) -> None:
        for name in UNIFORM_FIELDS:
            value = getattr(self, name)
            pair = tuple(value) if isinstance(value, tuple | list) else (value,)
            if len(pair) != 2 or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in pair
            ):
                raise ValueError(
                    f"plant range {name} must be two finite numbers (low, high), got {value!r}."
                )
            low, high = float(pair[0]), float(pair[1])
            if low > high:
                raise ValueError(f"plant range {name} has low {low:g} > high {high:g}.")
            if name in FACTOR_FIELDS and low <= 0:
                raise ValueError(f"plant range {name} must be positive, got low {low:g}.")
            if name not in FACTOR_FIELDS and low < 0:
                raise ValueError(f"plant range {name} must be >= 0, got low {low:g}.")
            object.__setattr__(self, name, (low, high))
        choices = self.latency_steps
        choices = tuple(choices) if isinstance(choices, tuple | list) else (choices,)
        if not choices or not all(is_int(c) and 0 <= c <= MAX_LATENCY_STEPS for c in choices):
            raise ValueError(
                f"plant range latency_steps must be one or more integers from 0 to "
                f"{MAX_LATENCY_STEPS}, got {self.latency_steps!r}."
            )
        object.__setattr__(self, "latency_steps", tuple(int(c) for c in choices))

    @property
    def is_identity(self) -> bool:
        """Every draw is the nominal plant."""
        return self == PlantRanges()

    @property
    def max_latency(self) -> int:
        """The longest extra latency a robot can draw (samples)."""
        return max(self.latency_steps)

    def to_dict(self) -> dict[str, list]:
        """JSON-serialisable ranges."""
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlantRanges:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: tuple(v) if isinstance(v, list | tuple) else v for k, v in d.items()})


@struct.dataclass
class PlantDraw:
    """One robot's true plant for an episode: actuator lag time constant (s, 0: none) and
    its blend at the sample time (:func:`lag_blend`, computed once per episode), extra
    latency (samples), mass, inertia, friction and noise factors."""

    actuator_lag: Array
    lag_blend: Array
    latency: Array
    mass_factor: Array
    inertia_factor: Array
    friction_factor: Array
    noise_factor: Array


def draw_plant(ranges: PlantRanges, key: Array, ts: float) -> PlantDraw:
    """Sample one robot's :class:`PlantDraw` from ``ranges`` (``ts``: the sample time)."""
    keys = jax.random.split(key, 6)

    def uniform(k: Array, pair: tuple[float, float]) -> Array:
        return jax.random.uniform(k, (), jnp.float32, minval=pair[0], maxval=pair[1])

    choices = jnp.asarray(ranges.latency_steps, jnp.int32)
    lag = uniform(keys[0], ranges.actuator_lag)
    return PlantDraw(
        actuator_lag=lag,
        lag_blend=lag_blend(lag, ts),
        latency=choices[jax.random.randint(keys[1], (), 0, len(ranges.latency_steps))],
        mass_factor=uniform(keys[2], ranges.mass_factor),
        inertia_factor=uniform(keys[3], ranges.inertia_factor),
        friction_factor=uniform(keys[4], ranges.friction_factor),
        noise_factor=uniform(keys[5], ranges.noise_factor),
    )


def lag_blend(lag: Array, ts: float) -> Array:
    """The exact discrete blend ``1 - exp(-Ts/tau)`` of a first-order lag of time constant
    ``lag`` (s); 1 (no lag) where ``lag`` is 0."""
    has_lag = lag > 0
    return jnp.where(has_lag, -jnp.expm1(-ts / jnp.where(has_lag, lag, 1.0)), 1.0)
