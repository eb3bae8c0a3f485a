"""Reference trajectories: pure curves ``t -> (x_d, y_d)`` with autodiff derivatives.

docs/DESIGN.md, "References". A :class:`Reference` is a pytree: its ``params`` (sizes,
rates, the time scale ``k``) are arrays, so a batch of references of one family can be
``vmap``-ed, and its curve function is static. Heading, speeds and their rates come from
``jax.jvp`` of the curve, never from hand derivations:

``theta_d = atan2(dy, dx)``, ``v_d = |(dx, dy)|``, ``w_d = d theta_d/dt``
(which autodiff gives as ``(dx ddy - dy ddx)/v_d^2``), ``dv_d`` and ``dw_d``.

Built in: :func:`circle` (eq. 41), :func:`figure_eight` (eq. 42), :func:`line`,
:func:`lemniscate`, :func:`random_smooth`, :func:`rose` (never used in training or tuning)
and :func:`custom` for any jittable ``t -> (x, y)``. :func:`training_reference` draws one
reference of the training distribution (a mixture of the five families, always
feasible; docs/TUNING.md). :func:`check_feasibility` compares the peaks with the robot's
limits; the paper's references are not feasible for the Waffle Pi (docs/DESIGN.md,
"References").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.robot import RobotParams, validate_robot

Array = jax.Array
Curve = Callable[[dict, Array], tuple[Array, Array]]

#: Fraction of each actuator limit that the ``feasible`` variant may use
#: (docs/DESIGN.md, "References").
FEASIBLE_MARGIN = 0.9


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


# --------------------------------------------------------------------------------------
# Built-in curves
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# The training distribution (docs/TUNING.md, "Training references")
# --------------------------------------------------------------------------------------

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


#: Built-in references by name (constructors with the paper's defaults).
BUILTIN = {
    "circle": circle,
    "figure_eight": figure_eight,
    "line": line,
    "lemniscate": lemniscate,
    "rose": rose,
}


# --------------------------------------------------------------------------------------
# Feasibility (docs/DESIGN.md, "References")
# --------------------------------------------------------------------------------------


@struct.dataclass
class Feasibility:
    """Peak demands of a reference against the robot's limits.

    ``max_time_scale`` is the largest time scale at which every peak stays within
    ``margin`` of its limit: speeds scale with ``k``, accelerations with ``k^2``.
    """

    peak_v: float
    peak_w: float
    peak_dv: float
    peak_dw: float
    min_v: float
    ratio_v: float
    ratio_w: float
    ratio_dv: float
    ratio_dw: float
    feasible: bool
    max_time_scale: float
    margin: float

    def describe(self) -> str:
        """One line for logs and warnings."""
        return (
            f"peak v {self.peak_v:.3f} m/s ({self.ratio_v:.2f} x v_max), "
            f"|w| {self.peak_w:.3f} rad/s ({self.ratio_w:.2f} x), "
            f"|dv| {self.peak_dv:.3f} m/s^2 ({self.ratio_dv:.2f} x), "
            f"|dw| {self.peak_dw:.3f} rad/s^2 ({self.ratio_dw:.2f} x); "
            f"largest time scale within {self.margin:.0%} of the limits: "
            f"{self.max_time_scale:.3f}"
        )


_sample_times = jax.jit(jax.vmap(sample, in_axes=(None, 0)))

#: The sampled quantities in the order :func:`check_feasibility` reports the first
#: one that is not finite.
_SAMPLED = ("x", "y", "theta", "v", "w", "dv", "dw")


def _check_sampled_finite(s: ReferenceSample, times: Array) -> None:
    """One sentence naming the first quantity and time at which the samples are NaN or
    infinite."""
    values = np.stack([np.asarray(getattr(s, name)) for name in _SAMPLED])
    finite = np.isfinite(values)
    if finite.all():
        return
    i = int(np.argmax(~finite.all(axis=0)))
    j = int(np.argmax(~finite[:, i]))
    stopped = _SAMPLED[j] != "x" and _SAMPLED[j] != "y" and np.isfinite(values[:2, i]).all()
    hint = " (its heading and rates are undefined where its speed is 0)" if stopped else ""
    raise ValueError(
        f"check_feasibility: the reference is not finite; its {_SAMPLED[j]} is "
        f"{values[j, i]} at t = {float(times[i]):g} s{hint}."
    )


def check_feasibility(
    reference: Reference,
    robot: RobotParams | None = None,
    duration: float | None = None,
    samples: int = 20001,
    margin: float = FEASIBLE_MARGIN,
) -> Feasibility:
    """Peak ``v_d, |w_d|, |dv_d|, |dw_d|`` over one period (or ``duration`` seconds,
    default 120 s for aperiodic curves) against the robot's limits, and the largest time
    scale within ``margin`` of every limit.

    Refused with one sentence: ``reference`` not a :class:`Reference` (a name such as
    ``"circle"`` is for evaluate.py), ``robot`` not a valid :class:`RobotParams`
    (:func:`~jaxtrack.robot.validate_robot`), and a reference whose position, heading,
    speeds or their rates are NaN or infinite at a sampled time."""
    if not isinstance(reference, Reference):
        shown = (
            f"the string {reference!r}" if isinstance(reference, str) else type(reference).__name__
        )
        raise ValueError(
            "check_feasibility needs a Reference such as jt.references.circle() (names such "
            f"as 'circle' are for evaluate.py --references), got {shown}."
        )
    robot = RobotParams() if robot is None else robot
    if not isinstance(robot, RobotParams):
        raise ValueError(
            f"check_feasibility needs robot to be a RobotParams, got {type(robot).__name__}."
        )
    validate_robot(robot)
    if duration is None:
        duration = reference.period() or 120.0
    if not (duration > 0 and samples >= 2):
        raise ValueError("check_feasibility needs a positive duration and at least 2 samples.")
    times = jnp.linspace(0.0, duration, samples, dtype=jnp.float32)
    s = _sample_times(reference, times)
    _check_sampled_finite(s, times)
    peak_v, peak_w = float(jnp.max(s.v)), float(jnp.max(jnp.abs(s.w)))
    peak_dv, peak_dw = float(jnp.max(jnp.abs(s.dv))), float(jnp.max(jnp.abs(s.dw)))
    ratios = np.array(
        [
            peak_v / robot.v_max,
            peak_w / robot.w_max,
            peak_dv / robot.a_max,
            peak_dw / robot.alpha_max,
        ]
    )
    with np.errstate(divide="ignore"):
        factor = min(
            margin / ratios[0],
            margin / ratios[1],
            math.sqrt(margin / ratios[2]) if ratios[2] > 0 else math.inf,
            math.sqrt(margin / ratios[3]) if ratios[3] > 0 else math.inf,
        )
    return Feasibility(
        peak_v=peak_v,
        peak_w=peak_w,
        peak_dv=peak_dv,
        peak_dw=peak_dw,
        min_v=float(jnp.min(s.v)),
        ratio_v=float(ratios[0]),
        ratio_w=float(ratios[1]),
        ratio_dv=float(ratios[2]),
        ratio_dw=float(ratios[3]),
        feasible=bool(np.all(ratios <= 1.0)),
        max_time_scale=float(reference.time_scale) * factor,
        margin=margin,
    )


def feasible_variant(
    reference: Reference, robot: RobotParams | None = None, margin: float = FEASIBLE_MARGIN
) -> Reference:
    """The reference time-scaled so every peak is within ``margin`` of the limits."""
    report = check_feasibility(reference, robot, margin=margin)
    return reference.with_time_scale(report.max_time_scale)
