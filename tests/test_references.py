"""References: autodiff derivatives against closed forms, custom curves, feasibility."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import references as R

TIMES = np.linspace(0.0, 60.0, 241)
_sample = jax.jit(jax.vmap(R.sample, in_axes=(None, 0)))


def _closed_form(xd, yd, xdd, ydd, xddd, yddd):
    v = np.hypot(xd, yd)
    cross = xd * ydd - yd * xdd
    dot = xd * xdd + yd * ydd
    return {
        "theta": np.arctan2(yd, xd),
        "v": v,
        "w": cross / v**2,
        "dv": dot / v,
        "dw": (xd * yddd - yd * xddd) / v**2 - 2 * cross * dot / v**4,
    }


def _compare(ref, expected):
    s = _sample(ref, jnp.asarray(TIMES, jnp.float32))
    for name, values in expected.items():
        got = np.asarray(getattr(s, name), np.float64)
        if name == "theta":
            got = np.angle(np.exp(1j * (got - values)))
            values = np.zeros_like(values)
        np.testing.assert_allclose(got, values, atol=2e-5, rtol=1e-4, err_msg=name)


@pytest.mark.parametrize("k", [1.0, 0.585])
def test_circle_derivatives_match_closed_form(k):
    radius, rate = 2.0, 0.2
    a = rate * k
    ph = a * TIMES
    expected = _closed_form(
        -radius * a * np.sin(ph),
        radius * a * np.cos(ph),
        -radius * a**2 * np.cos(ph),
        -radius * a**2 * np.sin(ph),
        radius * a**3 * np.sin(ph),
        -radius * a**3 * np.cos(ph),
    )
    np.testing.assert_allclose(expected["v"], radius * a)
    np.testing.assert_allclose(expected["w"], a)
    _compare(R.circle(radius, rate, time_scale=k), expected)


@pytest.mark.parametrize("k", [1.0, 0.414])
def test_figure_eight_derivatives_match_closed_form(k):
    a = 0.2 * k
    ph = a * TIMES
    expected = _closed_form(
        2 * a * np.cos(ph),
        2 * a * np.cos(2 * ph),
        -2 * a**2 * np.sin(ph),
        -4 * a**2 * np.sin(2 * ph),
        -2 * a**3 * np.cos(ph),
        -8 * a**3 * np.cos(2 * ph),
    )
    _compare(R.figure_eight(time_scale=k), expected)


def test_custom_reference_equals_the_builtin_it_reimplements():
    mine = R.custom(lambda t: (2 * jnp.sin(0.2 * t), jnp.sin(0.4 * t)), time_scale=0.5)
    builtin = R.figure_eight(time_scale=0.5)
    a, b = (
        _sample(mine, jnp.asarray(TIMES, jnp.float32)),
        _sample(builtin, jnp.asarray(TIMES, jnp.float32)),
    )
    for name in ("x", "y", "theta", "v", "w", "dv", "dw"):
        np.testing.assert_allclose(
            getattr(a, name), getattr(b, name), rtol=1e-6, atol=1e-7, err_msg=name
        )


def test_feasibility_of_the_paper_references():
    robot = jt.RobotParams()
    circle = jt.check_feasibility(R.circle(), robot)
    assert circle.peak_v == pytest.approx(0.400, abs=5e-4)
    assert circle.max_time_scale == pytest.approx(0.585, abs=5e-4)
    assert not circle.feasible
    eight = jt.check_feasibility(R.figure_eight(), robot)
    assert eight.peak_v == pytest.approx(0.566, abs=5e-4)
    assert eight.min_v == pytest.approx(0.265, abs=5e-4)
    assert eight.max_time_scale == pytest.approx(0.414, abs=5e-4)
    # The feasible variants use at most 90 % of every limit.
    for base in (R.circle(), R.figure_eight()):
        scaled = jt.check_feasibility(R.feasible_variant(base, robot), robot)
        assert scaled.feasible
        assert max(
            scaled.ratio_v, scaled.ratio_w, scaled.ratio_dv, scaled.ratio_dw
        ) == pytest.approx(0.9, abs=1e-3)


def test_random_smooth_family_is_vmappable_and_never_stops():
    refs = jax.vmap(R.random_smooth)(jax.random.split(jax.random.key(3), 8))
    s = jax.jit(jax.vmap(jax.vmap(R.sample, in_axes=(None, 0)), in_axes=(0, None)))(
        refs, jnp.linspace(0, 120, 601)
    )
    assert s.v.shape == (8, 601)
    assert float(jnp.min(s.v)) >= 0.5 * 0.12 - 1e-6
    assert bool(jnp.all(jnp.isfinite(s.w)))


@pytest.mark.parametrize("bad", [dict(radius=0.0), dict(rate=float("nan")), dict(time_scale=-1.0)])
def test_bad_reference_parameters_fail_with_one_sentence(bad):
    with pytest.raises(ValueError, match="must be a positive finite number"):
        R.circle(**bad)
