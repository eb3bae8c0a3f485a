"""The rollout: batching, determinism, divergence flags, scenario handling."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import disturbances as dist

DURATION, ROBOTS = 5.0, 4


@pytest.mark.slow
def test_vmapped_batch_equals_per_robot_runs(feasible_references):
    ref = feasible_references["figure_eight"]
    ctrl = jt.controllers.smc()
    key = jax.random.key(7)
    offsets = jt.rollout.random_offsets(key, ROBOTS)
    keys = jax.random.split(key, ROBOTS)
    batch = jt.simulate(
        ctrl,
        ref,
        duration=DURATION,
        scenario="combined",
        robots=ROBOTS,
        initial_offset=offsets,
        robot_keys=keys,
    )
    for i in range(ROBOTS):
        single = jt.simulate(
            ctrl,
            ref,
            duration=DURATION,
            scenario="combined",
            robots=1,
            initial_offset=offsets[i : i + 1],
            robot_keys=keys[i : i + 1],
        )
        np.testing.assert_allclose(single.pose[0], batch.pose[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(single.command[0], batch.command[i], rtol=1e-4, atol=1e-5)


def test_same_seed_gives_bitwise_identical_results(feasible_references):
    def run():
        return jt.simulate(
            jt.controllers.lqr(),
            feasible_references["circle"],
            duration=DURATION,
            scenario="combined",
            robots=ROBOTS,
            key=jax.random.key(11),
        )

    a, b = run(), run()
    for name in ("pose", "command", "error"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = jt.simulate(
        jt.controllers.lqr(),
        feasible_references["circle"],
        duration=DURATION,
        scenario="combined",
        robots=ROBOTS,
        key=jax.random.key(12),
    )
    assert not np.array_equal(a.pose, c.pose)


@pytest.mark.slow
def test_switched_off_component_equals_zero_magnitude_superset(feasible_references):
    """The sweep runs every scenario through the union's code; it must not change them."""
    ref, ctrl = feasible_references["circle"], jt.controllers.kanayama()
    template = dist.union_flags([dist.scenario(s) for s in dist.SCENARIOS])
    for name in ("nominal", "noise"):
        plain = jt.simulate(
            ctrl, ref, duration=DURATION, scenario=name, robots=ROBOTS, key=jax.random.key(2)
        )
        superset = jt.simulate(
            ctrl,
            ref,
            duration=DURATION,
            robots=ROBOTS,
            key=jax.random.key(2),
            scenario=dist.as_superset(dist.scenario(name), template),
        )
        # Same maths, differently fused code: equal to float32 rounding.
        np.testing.assert_allclose(plain.pose, superset.pose, rtol=1e-5, atol=2e-6)


@pytest.mark.slow
def test_disturbances_change_the_run_and_impulses_follow_the_schedule(feasible_references):
    ref, ctrl = feasible_references["circle"], jt.controllers.kanayama()
    base = jt.simulate(ctrl, ref, duration=DURATION, robots=ROBOTS, key=jax.random.key(2))
    for name in ("force", "params", "noise"):
        run = jt.simulate(
            ctrl, ref, duration=DURATION, scenario=name, robots=ROBOTS, key=jax.random.key(2)
        )
        assert not np.allclose(run.pose, base.pose), name
    d = dist.draw(dist.scenario("force"), jax.random.key(0), 60.0)
    gaps = np.diff(np.concatenate([[0.0], np.asarray(d.impulse_start)]))
    assert np.all((gaps >= 2.0) & (gaps <= 3.0)) and d.impulse_start[-1] > 60.0
    force, _ = dist.world_force(dist.scenario("force"), d, d.impulse_start[0] + 0.05)
    assert float(jnp.linalg.norm(force)) == pytest.approx(5.0, rel=1e-5)
    force, _ = dist.world_force(dist.scenario("force"), d, d.impulse_start[0] + 0.15)
    assert float(jnp.linalg.norm(force)) == 0.0


def test_the_active_impulse_found_by_index_is_the_sum_over_every_impulse():
    """``world_force`` against its definition: the sum over every scheduled impulse of the
    ones active at ``t`` (at most one, since impulses never overlap), at times before,
    inside, between and after the impulses of several draws."""
    scenario = dist.scenario("force")

    def by_sum(d, t):
        active = (t >= d.impulse_start) & (t < d.impulse_start + scenario.force_duration)
        magnitude = scenario.force_magnitude * active
        force = jnp.stack(
            [
                jnp.sum(magnitude * jnp.cos(d.impulse_direction)),
                jnp.sum(magnitude * jnp.sin(d.impulse_direction)),
            ]
        )
        return force, jnp.sum(active * d.impulse_offset)

    times = jnp.concatenate([jnp.arange(0.0, 65.0, 0.01, dtype=jnp.float32), jnp.zeros(1)])
    for seed in range(3):
        d = dist.draw(scenario, jax.random.key(seed), 60.0)
        ours = jax.jit(jax.vmap(lambda t, d=d: dist.world_force(scenario, d, t)))(times)
        reference = jax.jit(jax.vmap(lambda t, d=d: by_sum(d, t)))(times)
        chex.assert_trees_all_close(ours, reference, rtol=1e-6, atol=1e-6)
        pushed = np.asarray(jnp.linalg.norm(ours[0], axis=-1) > 0)
        assert 0.02 < pushed.mean() < 0.07  # 0.1 s in every 2-3 s
    with pytest.raises(ValueError, match="must not overlap"):
        dist.Scenario(force=True, force_duration=2.5)


def test_nan_state_is_flagged_and_left_out_of_the_averages(feasible_references):
    ref = feasible_references["circle"]
    good = jt.controllers.kanayama()
    params = jax.tree_util.tree_map(lambda x: jnp.full((ROBOTS,), x), good.params)
    bad = good.replace(params=params.replace(kx=params.kx.at[1].set(jnp.nan)))
    run = jt.simulate(
        bad, ref, duration=DURATION, robots=ROBOTS, key=jax.random.key(2), batched_controller=True
    )
    np.testing.assert_array_equal(run.diverged, [False, True, False, False])
    healthy = jt.simulate(good, ref, duration=DURATION, robots=ROBOTS, key=jax.random.key(2))
    keep = np.array([0, 2, 3])
    np.testing.assert_allclose(run.pose[keep], healthy.pose[keep], rtol=1e-5, atol=1e-6)
    summary = jt.metrics.aggregate(jt.metrics.summarize(run))
    assert summary["diverged"]["count"] == 1 and summary["rmse"]["n"] == 3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(robots=0), "robots must be a positive integer"),
        (dict(robots=2.0), "robots must be a positive integer"),
        (dict(duration=-1.0), "duration must be a positive number"),
        (dict(duration="60"), "duration must be a positive number"),
        (dict(plant="wheeled"), "unknown plant"),
        (dict(scenario="storm"), "unknown scenario 'storm'"),
        (dict(scenario=3), "scenario must be a name"),
        (dict(scenario="force", plant="kinematic"), "needs plant='dynamic'"),
        (dict(initial_offset=(0.1, float("nan"), 0.0)), "initial_offset must be finite; it"),
        (dict(initial_offset=(0.1, 0.2)), r"initial_offset must be \(dx, dy, dtheta\) or"),
        (dict(initial_offset="left"), r"initial_offset must be \(dx, dy, dtheta\) or"),
        (dict(key="seed"), "key must be an integer seed or a key from jax.random.key"),
        (
            dict(key=2**70),
            r"^key must be an integer from 0 to 4294967295, got 1180591620717411303424\.$",
        ),
        (dict(key=-1), r"^key must be an integer from 0 to 4294967295, got -1\.$"),
        (dict(controller=None), "controller must be a jaxtrack Controller"),
        (dict(reference="circle"), "reference must be a Reference .* got the string 'circle'"),
    ],
)
def test_bad_simulate_arguments_fail_with_one_sentence(kwargs, message):
    args = {"controller": jt.controllers.smc(), "reference": jt.references.circle(), **kwargs}
    with pytest.raises(ValueError, match=message):
        jt.simulate(**args)


def test_numpy_counts_and_durations_and_integer_seeds_are_accepted(feasible_references):
    ref, ctrl = feasible_references["circle"], jt.controllers.smc()
    plain = jt.simulate(ctrl, ref, duration=1.0, robots=2, key=jax.random.key(3), record=False)
    numpy = jt.simulate(
        ctrl, ref, duration=np.float32(1.0), robots=np.int64(2), key=np.int64(3), record=False
    )
    seed = jt.simulate(ctrl, ref, duration=1, robots=2, key=3, record=False)
    for other in (numpy, seed):
        np.testing.assert_array_equal(other.plant.pose, plain.plant.pose)


def test_control_step_returns_the_applied_command_and_the_true_error_before_the_step(
    feasible_references,
):
    """The simulation core's contract: one sample of control_step from init_robot, under
    noise, gives the TRUE pose's error (eq. 5-6) before the step and the limited command."""
    from jaxtrack.references import sample
    from jaxtrack.tracking import tracking_error

    ref, ctrl, robot = (
        feasible_references["figure_eight"],
        jt.controllers.kanayama(),
        jt.RobotParams(),
    )
    scenario = jt.rollout.resolve_scenario("noise", "kinematic")
    assert scenario.noise_position.dtype == jnp.float32
    state = jt.rollout.init_robot(
        ctrl, ref, scenario, robot, jnp.array([0.2, -0.1, 0.3]), jax.random.key(1), 1.0
    )
    sample0 = sample(ref, jnp.float32(0.0))
    new, u, error = jt.rollout.control_step(ctrl, scenario, robot, "kinematic", state, sample0)
    np.testing.assert_allclose(error, tracking_error(state.plant.pose, sample0), rtol=1e-6)
    assert int(new.step) == 1 and u.shape == (2,)
    # From rest, the rate limit caps the first command at a_max Ts and alpha_max Ts.
    assert abs(float(u[0])) <= robot.a_max * robot.ts + 1e-7
    assert abs(float(u[1])) <= robot.alpha_max * robot.ts + 1e-7
    rollout = jt.simulate(
        ctrl,
        ref,
        duration=0.02,
        plant="kinematic",
        scenario="noise",
        robots=1,
        initial_offset=jnp.array([[0.2, -0.1, 0.3]]),
        robot_keys=jax.random.key(1)[None],
    )
    np.testing.assert_allclose(rollout.command[0, 0], u, rtol=1e-6)
    np.testing.assert_allclose(rollout.pose[0, 1], new.plant.pose, rtol=1e-6)


def test_observation_is_eq13_scaled_with_clipped_integrals():
    from jaxtrack.references import ReferenceSample
    from jaxtrack.tracking import ObservationScales, observation

    robot = jt.RobotParams()
    ref = ReferenceSample(*(jnp.float32(x) for x in (0.0, 0.0, 0.0, 0.13, -0.91, 0.25, 1.0)))
    obs = observation(
        jnp.array([0.03, -0.06, 0.1]),
        jnp.array([0.3, 0.0, -0.5]),
        jnp.array([0.5, -3.0, 0.2]),
        ref,
        robot,
        ObservationScales(),
    )
    np.testing.assert_allclose(
        obs,
        [0.1, -0.2, 0.2, 1.0, 0.0, -0.5, 0.5, -1.0, 0.2, 0.5, -0.5, 0.5, 0.5],
        rtol=1e-6,
        atol=1e-7,
    )
