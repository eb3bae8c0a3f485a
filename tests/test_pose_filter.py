"""The pose filter (jaxtrack.pose_filter): exact on a noise-free constant-velocity run,
the steady-state noise reduction of a constant-gain filter (closed form), the heading wrap,
and the wrapper around a controller in the closed loop."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack.pose_filter import (
    filter_init,
    filter_update,
    pose_filter,
    with_pose_filter,
)
from jaxtrack.robot import RobotParams, kinematic_step, plant_init
from jaxtrack.tracking import Measurement

SAMPLES = 2000
SIGMA = np.array([0.05, 0.05, 0.1], np.float32)  # the noise scenario's (m, m, rad)


def constant_velocity_run(runs: int, start_heading: float = 0.3, speed=(0.05, 0.25)):
    """True poses (runs, SAMPLES, 3) of the kinematic plant under held commands (v, w),
    one per run (speeds spread over ``speed``), from the plant's own step, and the
    velocities it reports."""
    robot = RobotParams()
    commands = jnp.stack(
        [jnp.linspace(*speed, runs), jnp.linspace(-1.0, 1.0, runs)], axis=-1
    ).astype(jnp.float32)

    def run(u):
        def body(state, _):
            state = kinematic_step(robot, state, u)
            return state, (state.pose, state.velocity)

        start = plant_init(jnp.array([1.0, -2.0, start_heading], jnp.float32), u)
        return jax.lax.scan(body, start, None, length=SAMPLES)[1]

    return jax.jit(jax.vmap(run))(commands)


def filtered(params, poses, velocities):
    """The filter's estimates (runs, SAMPLES, 3) over measured poses and velocities."""

    def run(poses, velocities):
        def body(state, inputs):
            estimate, state = filter_update(params, state, Measurement(*inputs))
            return state, estimate

        return jax.lax.scan(body, filter_init(), (poses, velocities))[1]

    return jax.jit(jax.vmap(run))(poses, velocities)


@pytest.fixture(scope="module")
def truth():
    return constant_velocity_run(16)


def test_a_noise_free_constant_velocity_run_is_unchanged(truth):
    poses, velocities = truth
    estimates = filtered(pose_filter(), poses, velocities)
    chex.assert_trees_all_close(estimates, poses, atol=1e-6, rtol=0)


def test_the_noise_passes_with_the_variance_of_a_constant_gain_filter(truth):
    """With an exact prediction the estimate error obeys e_k = (1 - K) e_(k-1) + K n_k, whose
    stationary variance is K / (2 - K) sigma^2."""
    poses, velocities = truth
    noise = SIGMA * jax.random.normal(jax.random.key(0), poses.shape)
    gain = 0.05
    estimates = filtered(pose_filter(gain, gain), poses + noise, velocities)
    error = np.array(estimates - poses)[:, 200:]  # past the start-up transient
    error[..., 2] = np.angle(np.exp(1j * error[..., 2]))
    ratio = error.std(axis=(0, 1)) / SIGMA
    expected = np.sqrt(gain / (2 - gain))
    # The heading estimate's error also drifts the predicted position (v Ts per radian).
    np.testing.assert_allclose(ratio, expected, rtol=0.1)


def test_the_start_averages_the_measurements_until_the_gain_reaches_its_steady_value():
    """K_k = max(K, 1/(k+1)): with a steady gain too small to matter, the estimate after k
    samples is the mean of the first k + 1 measurements carried along by the (here exact)
    prediction, so its error is the mean of their noise. Turning in place, the position
    prediction does not depend on the heading estimate."""
    poses, velocities = constant_velocity_run(4, speed=(0.0, 0.0))
    noise = SIGMA * jax.random.normal(jax.random.key(2), poses.shape)
    measured = (poses + noise).at[..., 2].set(jt.robot.wrap_angle(poses[..., 2] + noise[..., 2]))
    estimates = filtered(pose_filter(1e-4, 1e-4), measured, velocities)
    k = np.arange(1, 301)[:, None]
    running_mean = np.cumsum(np.asarray(noise)[:, :300], axis=1) / k
    error = np.array(estimates - poses)[:, :300]
    error[..., 2] = np.angle(np.exp(1j * error[..., 2]))
    np.testing.assert_allclose(error, running_mean, atol=2e-5)


def test_a_gain_of_one_passes_the_measurement_through(truth):
    poses, velocities = truth
    noisy = poses + SIGMA * jax.random.normal(jax.random.key(1), poses.shape)
    noisy = noisy.at[..., 2].set(jt.robot.wrap_angle(noisy[..., 2]))  # as measured
    estimates = filtered(pose_filter(1.0, 1.0), noisy, velocities)
    difference = (
        (estimates - noisy).at[..., 2].set(jt.robot.wrap_angle(estimates[..., 2] - noisy[..., 2]))
    )
    assert float(jnp.max(jnp.abs(difference))) < 1e-5


def test_the_heading_is_filtered_across_the_wrap():
    """Headings on both sides of +-pi average to a heading near pi, not to 0."""
    poses, velocities = constant_velocity_run(2, start_heading=np.pi - 0.002)
    flips = jnp.where(jnp.arange(SAMPLES) % 2 == 0, 0.01, -0.01)  # measured +-0.01 rad
    measured = poses.at[..., 2].set(jt.robot.wrap_angle(poses[..., 2] + flips))
    estimates = filtered(pose_filter(0.1, 0.1), measured, velocities)
    heading_error = jt.robot.wrap_angle(estimates[..., 2] - poses[..., 2])
    assert float(jnp.max(jnp.abs(heading_error[:, 100:]))) < 0.003


@pytest.mark.parametrize("gain", [0.0, -0.1, 1.5, float("nan"), "high"])
def test_bad_gains_are_refused_in_one_sentence(gain):
    with pytest.raises(ValueError, match=r"^pose filter: position_gain must be a number > 0 "):
        pose_filter(gain)


def test_two_wrappings_of_one_law_share_their_functions():
    a, b = with_pose_filter(jt.controllers.kanayama()), with_pose_filter(jt.controllers.kanayama())
    assert a.name == "kanayama+filter"
    assert (a.init_fn, a.apply_fn) == (b.init_fn, b.apply_fn)
    with pytest.raises(ValueError, match="needs a Controller"):
        with_pose_filter("kanayama")


def test_in_the_closed_loop_the_filter_leaves_a_noise_free_kinematic_run_alone_and_cuts_noise():
    reference = jt.references.feasible_variant(jt.references.circle())
    raw, smoothed = jt.controllers.kanayama(), with_pose_filter(jt.controllers.kanayama())

    def run(controller, scenario):
        return jt.simulate(controller, reference, 20.0, "kinematic", scenario, robots=4, key=0)

    clean_raw, clean_filtered = run(raw, "nominal"), run(smoothed, "nominal")
    chex.assert_trees_all_close(clean_filtered.pose, clean_raw.pose, atol=1e-5, rtol=0)
    noisy_raw, noisy_filtered = run(raw, "noise"), run(smoothed, "noise")
    steady = lambda r: float(jt.metrics.summarize(r)["steady_rmse"].mean())  # noqa: E731
    assert steady(noisy_filtered) < 0.8 * steady(noisy_raw)
