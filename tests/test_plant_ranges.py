"""Plant randomisation (jaxtrack.plant_ranges) and the history length: a drawn plant is
the stress cell's plant when its range has one value, the draws cover their ranges, the
ranges travel with a run, and bad ranges and lengths are one sentence each."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import disturbances as dist
from jaxtrack import references as refs
from jaxtrack import robot as rb
from jaxtrack.controllers import REGISTRY
from jaxtrack.env import TrackingEnv
from jaxtrack.env_config import EnvConfig
from jaxtrack.plant_ranges import PlantRanges, lag_blend

ROBOTS, DURATION = 4, 3.0
WIDE = PlantRanges(
    actuator_lag=(0.0, 0.15),
    latency_steps=(0, 1, 3, 4, 6),
    mass_factor=(0.8, 1.5),
    inertia_factor=(0.7, 1.4),
    friction_factor=(0.5, 2.0),
    noise_factor=(0.5, 1.5),
)


def _final_pose(robots, scenario, robot=None):
    final = jt.simulate(
        REGISTRY["kanayama"](),
        refs.named_references("paper")["circle"](),
        duration=DURATION,
        scenario=scenario,
        robots=robots,
        key=3,
        record=False,
        robot=robot,
    )
    return np.asarray(final.plant.pose)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cell", "ranges"),
    [
        ("lag", PlantRanges(actuator_lag=(0.1, 0.1))),
        ("latency-5", PlantRanges(latency_steps=(5,))),
        ("heavy", PlantRanges(mass_factor=(1.3, 1.3), inertia_factor=(1.3, 1.3))),
    ],
)
def test_a_one_value_range_is_the_stress_cell(cell, ranges):
    """The per-robot (dynamic) lag, delay index and mass scales reproduce the static
    stress cells, which are built another way (the robot's own lag and delay line)."""
    drawn = _final_pose(ROBOTS, dist.Scenario(name="drawn", plant_ranges=ranges))
    np.testing.assert_allclose(drawn, _final_pose(ROBOTS, cell), atol=2e-6)


def test_drawn_friction_is_the_robot_with_that_friction():
    """A friction factor scales the TRUE plant's b_v and b_w only: equal to a robot whose
    true friction is that much higher and whose velocity loop keeps the nominal one (the
    loop's friction feed-forward is b_v v, so a robot with b_v doubled everywhere is a
    different run)."""
    load = rb.nominal_load(rb.RobotParams())
    robot = rb.RobotParams()
    state = rb.plant_init(jnp.zeros(3), jnp.asarray([0.2, 0.5]))
    tau = (jnp.float32(0.01), jnp.float32(-0.02))
    dv, dw = rb.body_accelerations(robot, state.v, state.w, tau, load.replace(friction=2.0))
    twice = robot.replace(b_v=2 * robot.b_v, b_w=2 * robot.b_w)
    dv2, dw2 = rb.body_accelerations(twice, state.v, state.w, tau, load)
    np.testing.assert_allclose([dv, dw], [dv2, dw2], rtol=1e-6)
    plain = rb.body_accelerations(robot, state.v, state.w, tau, load)
    assert abs(float(dv) - float(plain[0])) > 1e-3  # the factor acts


@pytest.mark.slow
def test_drawn_latencies_differ_per_robot_in_one_rollout():
    """Each robot gets its own delay: a robot that drew latency d runs as a robot whose
    own line is d samples long."""
    ranges = PlantRanges(latency_steps=(0, 4))
    final = jt.simulate(
        REGISTRY["kanayama"](),
        refs.named_references("paper")["circle"](),
        duration=DURATION,
        scenario=dist.Scenario(name="drawn", plant_ranges=ranges),
        robots=8,
        key=3,
        record=False,
    )
    latency = np.asarray(final.disturbance.plant.latency)
    assert set(latency) == {0, 4}
    for d in (0, 4):
        own_line = _final_pose(8, "nominal", rb.RobotParams(latency_steps=d))
        np.testing.assert_allclose(
            np.asarray(final.plant.pose)[latency == d], own_line[latency == d], atol=2e-6
        )


@pytest.mark.slow
def test_the_environment_draws_cover_the_documented_ranges():
    """2048 training episodes: every draw inside its range, reaching near both ends, every
    latency choice drawn and no other; the other draws (offsets, scenarios) are those of
    the nominal-plant environment (the plant has its own key)."""
    env = TrackingEnv(EnvConfig(plant=WIDE, reference_pool=8), "td3")
    keys = jax.random.split(jax.random.key(1), 2048)
    states = jax.jit(jax.vmap(env.reset))(keys)
    plant = states.robot.disturbance.plant
    for name in ("actuator_lag", "mass_factor", "inertia_factor", "friction_factor"):
        low, high = getattr(WIDE, name)
        values = np.asarray(getattr(plant, name))
        assert values.min() >= low and values.max() <= high, name
        assert values.min() < low + 0.01 * (high - low), name
        assert values.max() > high - 0.01 * (high - low), name
    assert set(np.asarray(plant.latency)) == set(WIDE.latency_steps)
    assert states.robot.actuator.delay_line.shape == (2048, WIDE.max_latency, 2)
    nominal = TrackingEnv(EnvConfig(reference_pool=8), "td3")
    plain = jax.jit(jax.vmap(nominal.reset))(keys)
    np.testing.assert_array_equal(plain.robot.plant.x, states.robot.plant.x)
    np.testing.assert_array_equal(plain.scenario.noise_position, states.scenario.noise_position)
    assert plain.robot.disturbance.plant is None


def test_the_ranges_are_recorded_in_and_restored_from_a_run_config():
    config = EnvConfig(plant=WIDE)
    stored = config.to_dict()
    assert stored["plant"]["latency_steps"] == [0, 1, 3, 4, 6]
    assert EnvConfig.from_dict(stored) == config
    # a run written before plant randomisation trained on the nominal plant
    old = {k: v for k, v in EnvConfig().to_dict().items() if k != "plant"}
    assert EnvConfig.from_dict(old).plant.is_identity


def test_the_identity_ranges_leave_the_environment_untouched():
    env = TrackingEnv(EnvConfig(plant=PlantRanges(), reference_pool=8))
    assert env.scenarios.plant_ranges is None


def test_lag_blend_is_the_exact_discretisation():
    ts = 0.01
    np.testing.assert_allclose(
        lag_blend(jnp.asarray([0.0, 0.1, 0.05]), ts),
        [1.0, 1 - np.exp(-0.1), 1 - np.exp(-0.2)],
        rtol=1e-6,
    )


@pytest.mark.parametrize(
    ("kwargs", "sentence"),
    [
        ({"actuator_lag": (0.2, 0.1)}, "plant range actuator_lag has low 0.2 > high 0.1."),
        ({"actuator_lag": (-0.1, 0.1)}, "plant range actuator_lag must be >= 0, got low -0.1."),
        ({"mass_factor": (0.0, 1.0)}, "plant range mass_factor must be positive, got low 0."),
        ({"noise_factor": (1.0,)}, "plant range noise_factor must be two finite numbers"),
        ({"latency_steps": ()}, "plant range latency_steps must be one or more integers"),
        ({"latency_steps": (-1,)}, "plant range latency_steps must be one or more integers"),
        ({"latency_steps": (1.5,)}, "plant range latency_steps must be one or more integers"),
    ],
)
def test_a_bad_range_is_one_sentence(kwargs, sentence):
    with pytest.raises(ValueError, match="^" + sentence.replace("(", r"\(").replace(")", r"\)")):
        PlantRanges(**kwargs)


@pytest.mark.parametrize("history", [0, 301, 2.5, -1])
def test_a_bad_history_length_is_one_sentence(history):
    with pytest.raises(ValueError) as info:
        EnvConfig(history=history)
    assert str(info.value) == (
        "history must be None (eq. 13 alone) or a number of decisions from 1 to the "
        f"episode's 300, got {history!r}."
    )
