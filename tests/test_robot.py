"""The plant against closed forms: unicycle arcs, free decay, actuator limits."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtrack import robot as rb

ROBOT = rb.RobotParams()


def _drive(state, u, steps, step_fn):
    def body(s, _):
        return step_fn(s, u), None

    return jax.lax.scan(body, state, None, length=steps)[0]


def test_constant_command_traces_circle_of_radius_v_over_w():
    v, w = 0.2, 0.5
    robot = ROBOT.unlimited()
    for integrator in ("exact", "rk4"):
        final = jax.jit(
            lambda s, u, integrator=integrator: _drive(
                s, u, 1000, lambda q, c: rb.kinematic_step(robot, q, c, integrator)
            )
        )(rb.plant_init(jnp.zeros(3)), jnp.array([v, w]))
        # Closed form: centre (0, v/w), angle w t.
        t = 10.0
        expected = np.array([v / w * math.sin(w * t), v / w * (1 - math.cos(w * t))])
        chex.assert_trees_all_close(final.pose[:2], expected, atol=1e-4)
        assert abs(float(rb.wrap_angle(final.pose[2] - w * t))) < 1e-4


def test_straight_line_with_zero_turn_rate_matches_closed_form():
    final = jax.jit(
        lambda s: _drive(
            s, jnp.array([0.25, 0.0]), 400, lambda q, c: rb.kinematic_step(ROBOT, q, c)
        )
    )(rb.plant_init(jnp.array([1.0, 2.0, 0.3])))
    expected = np.array([1 + math.cos(0.3), 2 + math.sin(0.3), 0.3])
    chex.assert_trees_all_close(final.pose, expected, atol=5e-5)  # float32 sums of 400 steps


def test_zero_torque_dynamic_plant_decays_as_the_analytic_exponential():
    robot = ROBOT
    v0, w0 = 0.2, 1.0
    state = rb.plant_init(jnp.zeros(3), jnp.array([v0, w0]))
    load = rb.nominal_load(robot)
    steps = 300
    final = jax.jit(
        lambda s: _drive(
            s,
            jnp.zeros(2),
            steps,
            lambda q, tau: rb.plant_step_torque(robot, q, (tau[0], tau[1]), load),
        )
    )(state)
    t = steps * robot.ts
    decayed = np.array(
        [v0 * math.exp(-robot.b_v / robot.mass * t), w0 * math.exp(-robot.b_w / robot.inertia * t)]
    )
    chex.assert_trees_all_close(final.velocity, decayed, rtol=1e-5)
    # The heading integrates the decaying rate: theta = w0 I/b_w (1 - exp(-b_w t / I)).
    theta = w0 * robot.inertia / robot.b_w * (1 - math.exp(-robot.b_w / robot.inertia * t))
    chex.assert_trees_all_close(rb.wrap_angle(final.pose[2] - theta), 0.0, atol=1e-5)


def test_velocity_loop_tracks_a_step_command_with_nominal_parameters():
    robot = ROBOT
    load = rb.nominal_load(robot)
    final = jax.jit(
        lambda s: _drive(
            s, jnp.array([0.2, 1.0]), 200, lambda q, u: rb.dynamic_step(robot, q, u, load)
        )
    )(rb.plant_init(jnp.zeros(3)))
    chex.assert_trees_all_close(final.velocity, np.array([0.2, 1.0]), atol=1e-4)


_actuate = jax.jit(
    lambda u_prev, u: rb.actuate(ROBOT, rb.ActuatorState.create(u_prev, jnp.zeros((0, 2))), u)
)

finite = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite), st.tuples(st.floats(-0.25, 0.25), st.floats(-1.8, 1.8)))
def test_saturation_and_rate_limits_hold_for_any_command(u, u_prev):
    """Eq. 11-12 for any raw command, from any admissible previous command."""
    u_prev = jnp.array(u_prev, jnp.float32)
    applied, state = _actuate(u_prev, jnp.array(u, jnp.float32))
    applied = np.asarray(applied)
    tol = 1e-6
    assert abs(applied[0]) <= ROBOT.v_max + tol and abs(applied[1]) <= ROBOT.w_max + tol
    assert abs(applied[0] - float(u_prev[0])) <= ROBOT.a_max * ROBOT.ts + tol
    assert abs(applied[1] - float(u_prev[1])) <= ROBOT.alpha_max * ROBOT.ts + tol
    chex.assert_trees_all_equal(state.u_prev, applied)


def test_latency_delays_the_command_by_n_samples():
    robot = ROBOT.unlimited().replace(latency_steps=3)
    state = rb.actuator_init(robot)
    seen = []
    for k in range(6):
        u, state = rb.actuate(robot, state, jnp.array([0.1 * (k + 1), 0.0]))
        seen.append(float(u[0]))
    chex.assert_trees_all_close(np.array(seen), np.array([0, 0, 0, 0.1, 0.2, 0.3]), atol=1e-7)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_equals_atan2_form_in_minus_pi_pi(angle):
    wrapped = float(rb.wrap_angle(jnp.float32(angle)))
    reference = math.atan2(math.sin(float(jnp.float32(angle))), math.cos(float(jnp.float32(angle))))
    assert -math.pi < wrapped <= math.pi + 1e-6
    assert abs(math.remainder(wrapped - reference, 2 * math.pi)) < 1e-4


def test_wrap_angle_is_exact_for_small_angles_and_maps_minus_pi_to_pi():
    small = jnp.array([1e-7, -3e-6, 0.5, -2.0], jnp.float32)
    chex.assert_trees_all_equal(rb.wrap_angle(small), small)
    assert float(rb.wrap_angle(jnp.float32(-jnp.pi))) == pytest.approx(math.pi)


def test_small_angle_cos_sin_matches_numpy():
    angles = np.linspace(-0.3, 0.3, 1001, dtype=np.float32)
    c, s = rb.cos_sin_small(jnp.asarray(angles))
    exact = angles.astype(np.float64)
    chex.assert_trees_all_close((c, s), (np.cos(exact), np.sin(exact)), atol=1e-7)


def test_actuator_lag_is_a_first_order_step_response_on_both_plants():
    """``velocity_lag = tau``: a unit step command from rest reaches the dynamic plant's
    velocity loop as ``1 - exp(-(k+1) Ts/tau)`` (exact discretisation); the body velocity
    follows that closed form to 1.5 % after ``2 tau``; the kinematic plant's velocity is
    the closed form itself."""
    tau, steps = 0.1, 100
    robot = ROBOT.replace(velocity_lag=tau)
    u = jnp.array([0.1, 0.5])
    load = rb.nominal_load(robot)

    def run(step_fn):
        def body(s, _):
            new = step_fn(s, u)
            return new, (new.last_command, new.velocity)

        return jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps)[1])(
            rb.plant_init(jnp.zeros(3))
        )

    t = (np.arange(steps) + 1) * robot.ts
    closed = (1 - np.exp(-t / tau))[:, None] * np.asarray(u)
    setpoint, velocity = run(lambda s, c: rb.dynamic_step(robot, s, c, load))
    np.testing.assert_allclose(setpoint, closed, rtol=1e-5, atol=1e-7)
    relative = np.abs(np.asarray(velocity) - closed) / np.asarray(u)
    assert np.all(relative[t >= 2 * tau] <= 0.015)
    assert np.all(relative <= 0.1)  # the PI loop leads its setpoint by up to 8 % at first
    _, kinematic = run(lambda s, c: rb.kinematic_step(robot, s, c))
    np.testing.assert_allclose(kinematic, closed, rtol=1e-5, atol=1e-7)
