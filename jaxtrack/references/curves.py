"""The built-in reference curves (docs/DESIGN.md, "References"): :func:`circle` (eq. 41),
:func:`figure_eight` (eq. 42), :func:`line`, :func:`lemniscate`, :func:`rose` (never used
in training or tuning), :func:`random_smooth` and :func:`custom` for any jittable
``t -> (x, y)``; :data:`REFERENCES` names the constructors with the paper's defaults and
says which the evaluation uses.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.references.sampling import Array, Reference, _check_positive, _f32


def _circle_curve(p: dict, s: Array) -> tuple[Array, Array]:
    return p["radius"] * jnp.cos(p["rate"] * s), p["radius"] * jnp.sin(p["rate"] * s)


def circle(radius: float = 2.0, rate: float = 0.2, time_scale: float = 1.0) -> Reference:
    """Eq. 41: ``x = R cos(rate k t)``, ``y = R sin(rate k t)``, heading ``rate k t + pi/2``.

    At ``time_scale = 1`` it needs ``v_d = R rate = 0.4 m/s``, 1.54 x the Waffle Pi's
    ``v_max``; ``check_feasibility`` gives the largest feasible time scale (0.585).
    """
    _check_positive(radius=radius, rate=rate, time_scale=time_scale)
    params = {"radius": _f32(radius), "rate": _f32(rate), "time_scale": _f32(time_scale)}
    return Reference(params, _circle_curve, "circle", 2 * math.pi / float(rate))


def _figure_eight_curve(p: dict, s: Array) -> tuple[Array, Array]:
    return p["width"] * jnp.sin(p["rate"] * s), p["height"] * jnp.sin(2 * p["rate"] * s)


def figure_eight(
    width: float = 2.0, height: float = 1.0, rate: float = 0.2, time_scale: float = 1.0
) -> Reference:
    """Eq. 42: ``x = 2 sin(0.2 k t)``, ``y = sin(0.4 k t)``, heading ``atan2(dy, dx)``.

    At ``time_scale = 1`` the speed peaks at 0.566 m/s (2.18 x ``v_max``) and never drops
    below 0.265 m/s; the largest feasible time scale is 0.414.
    """
    _check_positive(width=width, height=height, rate=rate, time_scale=time_scale)
    params = {
        "width": _f32(width),
        "height": _f32(height),
        "rate": _f32(rate),
        "time_scale": _f32(time_scale),
    }
    return Reference(params, _figure_eight_curve, "figure_eight", 2 * math.pi / float(rate))


def _line_curve(p: dict, s: Array) -> tuple[Array, Array]:
    return (
        p["x0"] + p["speed"] * jnp.cos(p["heading"]) * s,
        p["y0"] + p["speed"] * jnp.sin(p["heading"]) * s,
    )


def line(
    speed: float = 0.2,
    heading: float = 0.0,
    start: tuple[float, float] = (0.0, 0.0),
    time_scale: float = 1.0,
) -> Reference:
    """A straight line at constant ``speed`` (m/s) and ``heading`` (rad)."""
    _check_positive(speed=speed, time_scale=time_scale)
    params = {
        "speed": _f32(speed),
        "heading": _f32(heading),
        "x0": _f32(start[0]),
        "y0": _f32(start[1]),
        "time_scale": _f32(time_scale),
    }
    return Reference(params, _line_curve, "line", None)


def _lemniscate_curve(p: dict, s: Array) -> tuple[Array, Array]:
    phase = p["rate"] * s
    denominator = 1 + jnp.sin(phase) ** 2
    return (
        p["size"] * jnp.cos(phase) / denominator,
        p["size"] * jnp.sin(phase) * jnp.cos(phase) / denominator,
    )


def lemniscate(size: float = 2.0, rate: float = 0.1, time_scale: float = 1.0) -> Reference:
    """Lemniscate of Bernoulli ``x = a cos p/(1 + sin^2 p)``, ``y = a sin p cos p/(1 + sin^2 p)``,
    ``p = rate k t``."""
    _check_positive(size=size, rate=rate, time_scale=time_scale)
    params = {"size": _f32(size), "rate": _f32(rate), "time_scale": _f32(time_scale)}
    return Reference(params, _lemniscate_curve, "lemniscate", 2 * math.pi / float(rate))


#: Petals of :func:`rose` (odd: the curve closes after half a turn of its phase).
ROSE_PETALS = 5


def _rose_curve(p: dict, s: Array) -> tuple[Array, Array]:
    phase = p["rate"] * s
    radius = p["size"] * jnp.cos(ROSE_PETALS * phase)
    return radius * jnp.cos(phase), radius * jnp.sin(phase)


def rose(size: float = 1.0, rate: float = 0.2, time_scale: float = 1.0) -> Reference:
    """Five-petal rose ``r = a cos(5 p)``, ``x = r cos p``, ``y = r sin p``,
    ``p = rate k t`` (``a = size``, period ``pi/(rate k)``): the evaluation's reference
    family that no controller was trained or tuned on (docs/EVALUATION.md, "Stress cells").

    Five loops through the centre per period, each ending in a sharp tip. The speed
    ``a rate k sqrt(1 + 24 sin^2 5p)`` swings 5:1, from ``a rate k`` at the tips to five
    times that at the centre, while the curvature peaks (``26/a``) at the tips: the robot
    turns hardest where it is slowest. At ``time_scale = 1`` (the base rate 0.2 of eq.
    41-42) it needs 1.0 m/s, 3.85 x ``v_max``; the feasible variant (k = 0.234) runs at
    0.047-0.234 m/s with turn rates up to 1.22 rad/s.
    """
    _check_positive(size=size, rate=rate, time_scale=time_scale)
    params = {"size": _f32(size), "rate": _f32(rate), "time_scale": _f32(time_scale)}
    return Reference(params, _rose_curve, "rose", math.pi / float(rate))


#: Number of Fourier terms in the random smooth family.
RANDOM_TERMS = 3


def _random_smooth_curve(p: dict, s: Array) -> tuple[Array, Array]:
    waves_x = jnp.sum(p["ax"] * jnp.sin(p["freq"] * s + p["phase_x"]))
    waves_y = jnp.sum(p["ay"] * jnp.sin(p["freq"] * s + p["phase_y"]))
    along = p["speed"] * s + waves_x
    c, si = jnp.cos(p["heading"]), jnp.sin(p["heading"])
    return c * along - si * waves_y, si * along + c * waves_y


def random_smooth(
    key: Array, speed: float = 0.15, max_freq: float = 0.3, time_scale: float = 1.0
) -> Reference:
    """A random smooth curve for training: forward motion at ``speed`` along a random
    heading plus ``RANDOM_TERMS`` random sinusoids (frequencies up to ``max_freq`` rad/s).

    The along-track wiggle's rate is bounded by ``speed/2``, so the speed along the base
    direction never drops below ``speed/2``: the curve never stops and ``theta_d`` is
    always defined. Jittable and vmappable in ``key``.
    """
    k = jax.random.split(key, 6)
    freq = jax.random.uniform(k[0], (RANDOM_TERMS,), minval=0.3 * max_freq, maxval=max_freq)
    weights_x = jax.random.dirichlet(k[1], jnp.ones(RANDOM_TERMS))
    weights_y = jax.random.uniform(k[2], (RANDOM_TERMS,), minval=0.0, maxval=1.0)
    params = {
        "speed": _f32(speed),
        "ax": 0.5 * speed * weights_x / freq,
        "ay": 1.5 * speed * weights_y / (RANDOM_TERMS * freq),
        "freq": freq,
        "phase_x": jax.random.uniform(k[3], (RANDOM_TERMS,), maxval=2 * jnp.pi),
        "phase_y": jax.random.uniform(k[4], (RANDOM_TERMS,), maxval=2 * jnp.pi),
        "heading": jax.random.uniform(k[5], (), minval=-jnp.pi, maxval=jnp.pi),
        "time_scale": jnp.broadcast_to(_f32(time_scale), ()),
    }
    return Reference(params, _random_smooth_curve, "random_smooth", None)


def _check_curve(fn: Callable[[Array], tuple[Array, Array]]) -> None:
    """One sentence unless ``fn`` maps a traced float32 scalar to two scalars ``(x, y)``."""
    try:
        out = jax.eval_shape(fn, jax.ShapeDtypeStruct((), jnp.float32))
    except Exception as error:  # any failure while tracing: report it in one line
        first = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise ValueError(
            "custom reference curve must be a jittable t -> (x, y); on a traced scalar t it "
            f"raised {type(error).__name__}: {first.rstrip('.')}."
        ) from None
    shapes = [tuple(leaf.shape) for leaf in jax.tree.leaves(out)]
    if shapes not in ([(), ()], [(2,)]):
        raise ValueError(
            "custom reference curve must return (x, y), two scalars for a scalar t; it "
            f"returned arrays of shapes {shapes}."
        )


#: Times (s, at the reference's time scale) at which :func:`custom` evaluates a curve
#: to refuse one that is not finite: a few dozen points over the first minute (or one
#: period), cheap next to any simulation.
FINITE_CHECK_SAMPLES = 25
FINITE_CHECK_SPAN = 60.0


def _check_finite(fn: Callable[[Array], tuple[Array, Array]], span: float) -> None:
    """One sentence if ``fn`` gives a NaN or infinite position at one of
    :data:`FINITE_CHECK_SAMPLES` phases in ``[0, span]`` (checked on concrete values)."""
    phases = jnp.linspace(0.0, span, FINITE_CHECK_SAMPLES, dtype=jnp.float32)
    xy = np.stack([np.asarray(v, np.float64) for v in jax.tree.leaves(jax.vmap(fn)(phases))])
    xy = xy.reshape(-1, FINITE_CHECK_SAMPLES)  # (2, samples) for a pair or a (2,) array
    bad = ~np.all(np.isfinite(xy), axis=0)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"custom reference curve must be finite; at t = {float(phases[i]):g} s it "
            f"returned (x, y) = ({xy[0, i]:g}, {xy[1, i]:g})."
        )


def custom(
    fn: Callable[[Array], tuple[Array, Array]],
    name: str = "custom",
    period: float | None = None,
    time_scale: float = 1.0,
) -> Reference:
    """Wrap any jittable ``t -> (x, y)``; heading, speeds, rates and the feasibility check
    come for free. ``period`` (s, at ``time_scale = 1``) is optional.

    Refused with one sentence: a curve that is not a jittable map of a scalar ``t`` to
    two scalars, and one whose position is NaN or infinite at any of
    :data:`FINITE_CHECK_SAMPLES` times over ``[0, period]`` (or the first
    :data:`FINITE_CHECK_SPAN` s) of the curve's own time."""
    if not callable(fn):
        raise ValueError(f"custom reference needs a callable t -> (x, y), got {type(fn).__name__}.")
    _check_curve(fn)
    _check_positive(time_scale=time_scale)
    span = period if isinstance(period, int | float) and 0 < period < math.inf else None
    _check_finite(fn, float(span or FINITE_CHECK_SPAN))
    return Reference({"time_scale": _f32(time_scale)}, lambda p, s: fn(s), name, period)


@dataclass(frozen=True)
class NamedReference:
    """A reference by name: its constructor with the paper's defaults, and where it is
    used: ``"paper"`` (eq. 41-42: the evaluation's cells and the paper's tables),
    ``"stress"`` (evaluated, never trained or tuned on; docs/EVALUATION.md, "Stress cells")
    or ``None`` (a curve of the library, e.g. a training family)."""

    build: Callable[[], Reference]
    role: str | None


#: The one registry of named references; every list of reference names is a view of it.
REFERENCES: dict[str, NamedReference] = {
    "circle": NamedReference(circle, "paper"),
    "figure_eight": NamedReference(figure_eight, "paper"),
    "rose": NamedReference(rose, "stress"),
    "line": NamedReference(line, None),
    "lemniscate": NamedReference(lemniscate, None),
}


def named_references(*roles: str) -> dict[str, Callable[[], Reference]]:
    """``{name: constructor}`` of the registered references with one of ``roles`` (in
    registry order)."""
    return {name: r.build for name, r in REFERENCES.items() if r.role in roles}
