"""References: autodiff derivatives against closed forms, custom curves, feasibility."""

from functools import partial

import chex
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


def test_pose_at_is_the_pose_of_sample_bitwise():
    """The start pose every rollout begins from (``closed_loop.initial_pose``) needs only
    the position and heading: ``pose_at`` computes them as ``sample`` does."""
    times = jnp.linspace(0.0, 40.0, 17)
    for reference in (R.circle(), R.figure_eight(), R.rose(), R.feasible_variant(R.circle())):
        pose = jax.jit(jax.vmap(R.pose_at, in_axes=(None, 0)))(reference, times)
        full = jax.jit(jax.vmap(lambda r, t: R.sample(r, t).pose, in_axes=(None, 0)))(
            reference, times
        )
        np.testing.assert_array_equal(pose, full, err_msg=reference.name)
        assert np.ptp(np.asarray(pose[:, 2])) > 0.1  # the heading moves: not a vacuous check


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


@pytest.mark.slow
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


# --------------------------------------------------------------------------------------
# The training distribution
# --------------------------------------------------------------------------------------

DRAWS = 512
LIMITS = np.array([0.26, 1.82, 0.5, 2.0])  # v_max, w_max, a_max, alpha_max (RobotParams)
_draw = jax.jit(jax.vmap(R.training_reference))


def _dense_peaks(ref, samples=2048):
    """Peak v, |w|, |dv|, |dw|, min v and peak curvature |w|/v over one full period
    (every family's derivatives repeat after 2 pi / time_scale), sampled twice as densely
    as the library's own bound."""
    times = jnp.linspace(0.0, 2 * jnp.pi / ref.time_scale, samples)
    s = jax.vmap(R.sample, in_axes=(None, 0))(ref, times)
    return jnp.stack(
        [
            jnp.max(s.v),
            jnp.max(jnp.abs(s.w)),
            jnp.max(jnp.abs(s.dv)),
            jnp.max(jnp.abs(s.dw)),
            jnp.min(s.v),
            jnp.max(jnp.abs(s.w) / s.v),
        ]
    )


@pytest.fixture(scope="module")
def training_draws():
    refs = _draw(jax.random.split(jax.random.key(11), DRAWS))
    peaks = np.asarray(jax.jit(jax.vmap(_dense_peaks))(refs), np.float64)
    return refs, peaks, np.asarray(refs.params["family"])


def _one(refs, i):
    return jax.tree_util.tree_map(lambda x: x[i], refs)


@pytest.mark.slow
def test_training_reference_is_jittable_vmappable_and_deterministic(training_draws):
    refs, _, _ = training_draws
    key = jax.random.split(jax.random.key(11), DRAWS)[5]
    single = jax.jit(R.training_reference)
    one = single(key)
    jax.tree_util.tree_map(lambda x: chex.assert_shape(x, (DRAWS,) + x.shape[1:]), refs.params)
    chex.assert_trees_all_close(_one(refs, 5), one, rtol=1e-6)  # vmap = one call per key
    chex.assert_trees_all_equal(single(jax.random.split(jax.random.key(11), DRAWS)[5]), one)
    other = single(jax.random.key(12))
    assert float(other.params["size"]) != float(one.params["size"])


def test_training_family_proportions(training_draws):
    _, _, family = training_draws
    counts = np.bincount(family, minlength=len(R.TRAINING_FAMILIES))
    expected = DRAWS * np.asarray(R.TRAINING_PROPORTIONS)
    sigma = np.sqrt(expected * (1 - np.asarray(R.TRAINING_PROPORTIONS)))
    assert np.all(np.abs(counts - expected) < 4 * sigma), (counts, expected)
    mirrored = np.mean(np.asarray(training_draws[0].params["mirror"]) < 0)
    assert abs(mirrored - 0.5) < 4 * np.sqrt(0.25 / DRAWS)  # both directions of travel


@pytest.mark.slow
def test_every_training_draw_is_within_the_feasible_margin(training_draws):
    refs, peaks, _ = training_draws
    ratios = peaks[:, :4] / LIMITS
    assert ratios.max() <= R.FEASIBLE_MARGIN + 1e-5, ratios.max(axis=0)
    assert peaks[:, 4].min() > 0.0  # never stops: theta_d is defined everywhere
    for i in range(8):
        report = jt.check_feasibility(_one(refs, i))
        assert report.feasible
        worst = max(report.ratio_v, report.ratio_w, report.ratio_dv, report.ratio_dw)
        assert worst <= R.FEASIBLE_MARGIN + 1e-5, report.describe()


@pytest.mark.slow
def test_at_limit_draws_the_same_curves_at_their_largest_feasible_time_scale(training_draws):
    refs, peaks, _ = training_draws
    keys = jax.random.split(jax.random.key(11), DRAWS)[:64]
    limit = jax.jit(jax.vmap(partial(R.training_reference, at_limit=True)))(keys)
    for name, value in limit.params.items():
        if name != "time_scale":
            chex.assert_trees_all_equal(value, refs.params[name][:64])
    assert np.all(np.asarray(limit.time_scale) >= np.asarray(refs.time_scale[:64]))
    worst = (np.asarray(jax.jit(jax.vmap(_dense_peaks))(limit))[:, :4] / LIMITS).max(axis=1)
    assert np.all(worst <= R.FEASIBLE_MARGIN + 1e-5)
    assert np.all(worst >= R.FEASIBLE_MARGIN * (1 - 2 * R.PEAK_SLACK))


@pytest.mark.slow
def test_rate_limits_bind_for_a_sluggish_robot():
    """With 40-50 x lower acceleration limits the rates, which scale with the time scale
    squared, bind for the curved families; every draw still stays within the margin."""
    robot = jt.RobotParams(a_max=0.01, alpha_max=0.05)
    keys = jax.random.split(jax.random.key(5), 64)
    refs = jax.jit(jax.vmap(R.training_reference, in_axes=(0, None)))(keys, robot)
    peaks = np.asarray(jax.jit(jax.vmap(_dense_peaks))(refs), np.float64)
    limits = np.array([robot.v_max, robot.w_max, robot.a_max, robot.alpha_max])
    ratios = peaks[:, :4] / limits
    assert ratios.max() <= R.FEASIBLE_MARGIN + 1e-5, ratios.max(axis=0)
    binding = np.argmax(ratios, axis=1)
    assert np.mean(binding >= 2) > 0.3  # dv or dw sets the time scale


def test_training_speeds_and_turn_rates_cover_the_evaluation(training_draws, feasible_references):
    _, peaks, _ = training_draws
    evaluation = {name: jt.check_feasibility(ref) for name, ref in feasible_references.items()}
    fastest = max(e.peak_v for e in evaluation.values())  # 0.234 m/s
    # Draws at the largest feasible time scale reach the evaluation's peak speed (to the
    # peak bound's slack); the rest spread down to 0.3 x of it.
    assert peaks[:, 0].max() >= fastest * (1 - 2 * R.PEAK_SLACK)
    assert np.mean(peaks[:, 0] >= fastest * (1 - 2 * R.PEAK_SLACK)) > 0.25
    assert peaks[:, 0].min() < 0.35 * fastest
    # Turn rates and curvatures beyond the feasible figure-eight's (0.262 rad/s, 0.5 1/m).
    assert np.mean(peaks[:, 1] > evaluation["figure_eight"].peak_w) > 0.3
    curvature = peaks[:, 5]
    for low, high in ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 2.0)):
        assert np.mean((curvature >= low) & (curvature < high)) > 0.05, (low, high)


def test_training_never_draws_the_evaluation_curves(training_draws):
    refs, _, family = training_draws
    radius = np.asarray(refs.params["size"])[family == R.TRAINING_FAMILIES.index("circle")]
    aspect = np.asarray(refs.params["aspect"])[family == R.TRAINING_FAMILIES.index("figure_eight")]
    for values, (low, high) in (
        (radius, R.EXCLUDED_CIRCLE_RADIUS),
        (aspect, R.EXCLUDED_FIGURE_EIGHT_ASPECT),
    ):
        assert not np.any((values > low) & (values < high))
        assert np.any(values < low) and np.any(values > high)  # the band is a real gap


@pytest.mark.parametrize("name", ["circle", "figure_eight", "lemniscate", "line"])
@pytest.mark.slow
def test_training_families_are_the_named_curves(training_draws, name):
    """A draw equals the named constructor with the drawn size and time scale, started
    at the drawn phase: same speed, and turn rate up to the mirror's sign."""
    refs, _, family = training_draws
    i = int(np.flatnonzero(family == R.TRAINING_FAMILIES.index(name))[0])
    p = {k: float(v[i]) for k, v in refs.params.items() if v.ndim == 1}
    k, size = p["time_scale"], p["size"]
    named = {
        "circle": lambda: R.circle(size, 1.0, time_scale=k),
        "figure_eight": lambda: R.figure_eight(size, p["aspect"] * size, 1.0, time_scale=k),
        "lemniscate": lambda: R.lemniscate(size, 1.0, time_scale=k),
        "line": lambda: R.line(size, time_scale=k),
    }[name]()
    shift = 0.0 if name == "line" else p["phase"] / k
    times = jnp.asarray(TIMES, jnp.float32)
    drawn, expected = _sample(_one(refs, i), times), _sample(named, times + shift)
    np.testing.assert_allclose(drawn.v, expected.v, rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(drawn.w, p["mirror"] * expected.w, rtol=2e-4, atol=1e-5)


@pytest.mark.slow
def test_a_batch_of_training_references_runs_in_simulate(training_draws):
    refs, _, _ = training_draws
    batch = jax.tree_util.tree_map(lambda x: x[:4], refs)
    rollout = jt.simulate(
        jt.controllers.kanayama(),
        batch,
        duration=0.5,
        plant="kinematic",
        robots=4,
        batched_reference=True,
    )
    chex.assert_shape(rollout.reference, (4, 50, 3))
    first = np.asarray(jax.vmap(R.sample, in_axes=(0, None))(batch, 0.0).pose).T
    np.testing.assert_allclose(rollout.reference[:, 0], first, rtol=1e-6, atol=1e-6)


def test_rose_is_feasible_unseen_and_unlike_every_training_family(training_draws):
    """The stress cells' unseen family (docs/EVALUATION.md, "Stress cells"): not a
    training family, feasible in its evaluation variant, its speed from the closed form
    ``a rate k sqrt(1 + 24 sin^2 5p)``, and a slowest-to-fastest speed ratio (1/5) below
    that of every training draw."""
    _, peaks, _ = training_draws
    assert "rose" not in R.TRAINING_FAMILIES and "rose" in jt.evaluation.REFERENCES
    rose = jt.evaluation.reference_variant("rose", "feasible", jt.RobotParams())
    report = jt.check_feasibility(rose)
    assert report.feasible and max(report.ratio_v, report.ratio_w) <= R.FEASIBLE_MARGIN + 1e-5
    k = float(rose.time_scale)
    phase = 0.2 * k * TIMES
    speed = 0.2 * k * np.sqrt(1 + 24 * np.sin(5 * phase) ** 2)
    s = _sample(rose, jnp.asarray(TIMES, jnp.float32))
    np.testing.assert_allclose(s.v, speed, rtol=1e-4, atol=1e-6)
    assert report.min_v / report.peak_v == pytest.approx(0.2, rel=1e-3)
    assert np.min(peaks[:, 4] / peaks[:, 0]) > 0.25
