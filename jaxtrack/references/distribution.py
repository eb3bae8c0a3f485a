"""The training distribution of references (docs/TUNING.md, "Training references"):
:func:`training_reference` draws one reference of a mixture of five families, always
feasible for the robot (:func:`max_time_scale`) and never an evaluation curve (eq. 41-42).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxtrack.references.curves import (
    _circle_curve,
    _figure_eight_curve,
    _lemniscate_curve,
    _line_curve,
    _random_smooth_curve,
)
from jaxtrack.references.feasibility import FEASIBLE_MARGIN
from jaxtrack.references.sampling import Array, Reference, sample
from jaxtrack.robot import RobotParams

#: Families of :func:`training_reference`, in the order of its integer ``family`` leaf.
TRAINING_FAMILIES = ("circle", "figure_eight", "lemniscate", "line", "random_smooth")
#: Probability of each family (same order).
TRAINING_PROPORTIONS = (0.2, 0.2, 0.2, 0.1, 0.3)
#: Size (m), log-uniform: circle radius, figure-eight half-width, lemniscate ``a``, and
#: the random smooth curve's length scale (metres travelled per radian of its base wave).
TRAINING_SIZE = (0.5, 4.0)
#: Figure-eight height / half-width, uniform.
TRAINING_ASPECT = (0.25, 1.0)
#: Never the evaluation curves (:mod:`jaxtrack.evaluation`, eq. 41-42) at any speed: no
#: circle of radius in this band (m; eq. 41 has 2 m) and no figure-eight with an aspect
#: in this band (eq. 42 has 0.5). Draws in a band are moved past it.
EXCLUDED_CIRCLE_RADIUS = (1.8, 2.2)
EXCLUDED_FIGURE_EIGHT_ASPECT = (0.45, 0.55)
#: The time scale is ``min(1, u)`` times the largest one within :data:`FEASIBLE_MARGIN`
#: of every limit, ``u`` uniform in this range: a third of the draws run at that largest
#: time scale (as the evaluation's feasible variants do), the rest slower, down to 0.3 x.
TRAINING_SPEED_FRACTION = (0.3, 1.35)
#: Harmonics of the random smooth family (periodic derivatives, so one period bounds
#: every peak), and the largest slope of each cross-track wave relative to the drift.
TRAINING_HARMONICS = (1.0, 2.0, 3.0)
TRAINING_CROSS_AMPLITUDE = 0.5
#: Samples per period for the peak bound, and the relative slack on the sampled peaks
#: that covers the maxima between samples (measured in tests/test_references.py).
PEAK_SAMPLES = 1024
PEAK_SLACK = 1e-3


def _log_uniform(key: Array, low: float, high: float) -> Array:
    return jnp.exp(jax.random.uniform(key, (), minval=math.log(low), maxval=math.log(high)))


def _uniform_outside(key: Array, low: float, high: float, band: tuple[float, float]) -> Array:
    """Uniform in ``[low, high]`` without the open ``band`` (the band's length is cut out)."""
    gap = band[1] - band[0]
    value = jax.random.uniform(key, (), minval=low, maxval=high - gap)
    return jnp.where(value > band[0], value + gap, value)


def _log_uniform_outside(key: Array, low: float, high: float, band: tuple[float, float]) -> Array:
    log_band = (math.log(band[0]), math.log(band[1]))
    return jnp.exp(_uniform_outside(key, math.log(low), math.log(high), log_band))


def _training_curve(p: dict, s: Array) -> tuple[Array, Array]:
    """The drawn family's curve at base phase ``s + phase``, mirrored and rotated."""
    size, phi = p["size"], s + p["phase"]
    one = jnp.ones_like(size)
    families = (
        lambda: _circle_curve({"radius": size, "rate": one}, phi),
        lambda: _figure_eight_curve(
            {"width": size, "height": p["aspect"] * size, "rate": one}, phi
        ),
        lambda: _lemniscate_curve({"size": size, "rate": one}, phi),
        lambda: _line_curve(
            {"speed": size, "heading": 0 * size, "x0": 0 * size, "y0": 0 * size}, s
        ),
        lambda: _random_smooth_curve(
            {
                "speed": size,
                "ax": size * p["ax"],
                "ay": size * p["ay"],
                "freq": jnp.asarray(TRAINING_HARMONICS, jnp.float32),
                "phase_x": p["phase_x"],
                "phase_y": p["phase_y"],
                "heading": 0 * size,
            },
            phi,
        ),
    )
    x, y = jax.lax.switch(p["family"], families)
    y = p["mirror"] * y
    c, si = jnp.cos(p["rotation"]), jnp.sin(p["rotation"])
    return c * x - si * y, si * x + c * y


def _peaks(reference: Reference) -> Array:
    """Peak ``v, |w|, |dv|, |dw|`` over one base period ``2 pi`` (at the reference's
    time scale), from :data:`PEAK_SAMPLES` samples, raised by :data:`PEAK_SLACK`."""
    times = jnp.arange(PEAK_SAMPLES, dtype=jnp.float32) * (2 * math.pi / PEAK_SAMPLES)
    s = jax.vmap(sample, in_axes=(None, 0))(reference, times / reference.time_scale)
    peaks = jnp.stack(
        [jnp.max(s.v), jnp.max(jnp.abs(s.w)), jnp.max(jnp.abs(s.dv)), jnp.max(jnp.abs(s.dw))]
    )
    return peaks * (1 + PEAK_SLACK)


def max_time_scale(reference: Reference, robot: RobotParams | None = None) -> Array:
    """Largest time scale of a :func:`training_reference` draw within
    :data:`FEASIBLE_MARGIN` of every limit (jittable): speeds scale with the time scale,
    their rates with its square."""
    robot = RobotParams() if robot is None else robot
    peaks = _peaks(reference) / reference.time_scale ** jnp.array([1.0, 1.0, 2.0, 2.0])
    limits = jnp.stack(
        [
            jnp.asarray(x, jnp.float32)
            for x in (robot.v_max, robot.w_max, robot.a_max, robot.alpha_max)
        ]
    )
    factors = FEASIBLE_MARGIN * limits / jnp.maximum(peaks, 1e-30)
    factors = factors ** jnp.array([1.0, 1.0, 0.5, 0.5])
    return jnp.min(factors)


def training_reference(
    key: Array, robot: RobotParams | None = None, at_limit: bool = False
) -> Reference:
    """One random TRAINING reference (docs/TUNING.md, "Training references").

    Family from :data:`TRAINING_FAMILIES` with :data:`TRAINING_PROPORTIONS`; random size,
    figure-eight aspect, start phase, direction of travel (mirror), rotation and, for the
    random smooth family, wave amplitudes and phases; never an evaluation curve
    (:data:`EXCLUDED_CIRCLE_RADIUS`, :data:`EXCLUDED_FIGURE_EIGHT_ASPECT`). The time scale
    is drawn from :data:`TRAINING_SPEED_FRACTION` of the largest one that keeps every
    peak of ``v, |w|, |dv|, |dw|`` within :data:`FEASIBLE_MARGIN` of ``robot``'s limits,
    computed inside the trace, so the function is jittable and ``jax.vmap`` over keys
    gives one batched :class:`Reference` (all families share one pytree structure).
    ``at_limit=True`` draws the same curves at that largest time scale (the hardest
    speed of each curve, as the evaluation's feasible variants use).
    """
    k = jax.random.split(key, 12)
    family = jax.random.choice(
        k[0], len(TRAINING_FAMILIES), p=jnp.asarray(TRAINING_PROPORTIONS, jnp.float32)
    ).astype(jnp.int32)
    size = jnp.where(
        family == TRAINING_FAMILIES.index("circle"),
        _log_uniform_outside(k[1], *TRAINING_SIZE, EXCLUDED_CIRCLE_RADIUS),
        _log_uniform(k[1], *TRAINING_SIZE),
    )
    terms = len(TRAINING_HARMONICS)
    harmonics = jnp.asarray(TRAINING_HARMONICS, jnp.float32)
    params = {
        "family": family,
        "size": size,
        "aspect": _uniform_outside(k[2], *TRAINING_ASPECT, EXCLUDED_FIGURE_EIGHT_ASPECT),
        "phase": jax.random.uniform(k[3], (), maxval=2 * jnp.pi),
        "mirror": jnp.where(jax.random.bernoulli(k[4]), 1.0, -1.0).astype(jnp.float32),
        "rotation": jax.random.uniform(k[5], (), minval=-jnp.pi, maxval=jnp.pi),
        # Along-track waves: sum(|ax_n| n) = 1/2 keeps the along-track speed >= 1/2 of
        # the drift (the curve never stops); cross-track wave slopes up to 1/2 each.
        "ax": 0.5 * jax.random.dirichlet(k[6], jnp.ones(terms)) / harmonics,
        "ay": TRAINING_CROSS_AMPLITUDE * jax.random.uniform(k[7], (terms,)) / harmonics,
        "phase_x": jax.random.uniform(k[8], (terms,), maxval=2 * jnp.pi),
        "phase_y": jax.random.uniform(k[9], (terms,), maxval=2 * jnp.pi),
        "time_scale": jnp.float32(1.0),
    }
    reference = Reference(params, _training_curve, "training", None)
    fraction = jnp.minimum(
        1.0,
        jax.random.uniform(
            k[10], (), minval=TRAINING_SPEED_FRACTION[0], maxval=TRAINING_SPEED_FRACTION[1]
        ),
    )
    if at_limit:
        fraction = jnp.float32(1.0)
    return reference.replace(
        params={**params, "time_scale": fraction * max_time_scale(reference, robot)}
    )
