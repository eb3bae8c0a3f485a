"""The tracking environment (jaxtrack/env.py): protocol, reward (eq. 15-17), episode ends,
and the same trajectory as a trained-policy controller (docs/HYBRID.md)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack.controllers.policy import policy_controller
from jaxtrack.env import EnvConfig, IntervalRecord, TrackingEnv, interval_reward
from jaxtrack.plant_ranges import PlantRanges
from jaxtrack.rl import check_environment
from jaxtrack.rl.networks import Actor

#: Every component of every scenario on, short episodes: small, fixed shapes.
CONFIG = EnvConfig(
    episode_seconds=1.0, scenario_weights=(0.0, 0.0, 0.0, 0.0, 1.0), reference_pool=64
)


@pytest.fixture(scope="module")
def env():
    return TrackingEnv(CONFIG, "hybrid")


def numpy_reward(config, error, rate, command, previous, velocity, ts):
    """Eq. 15-17 written out in NumPy (float64), the documented interval form."""
    e2 = error[:, 0] ** 2 + error[:, 1] ** 2 + config.heading_weight * error[:, 2] ** 2
    du = np.diff(np.concatenate([previous[None], command]), axis=0) / ts
    v, w = np.abs(velocity[:, 0]), np.abs(velocity[:, 1])
    b1, b2 = config.safety_beta
    vs, ws = config.safe_velocity
    safety = np.exp(-b1 * (v - vs) ** 2) * np.exp(-b2 * (w - ws) ** 2)
    efficiency = -config.efficiency_gamma * np.sum(v**2 + w**2) * ts
    return (
        -config.error_weight * e2.mean()
        - config.rate_weight * (rate**2).sum(-1).mean()
        - config.integral_weight * e2.sum() * ts
        - config.command_weight * (command**2).sum(-1).mean()
        - config.smoothness_weight * (du**2).sum(-1).mean()
        + config.safety_weight * safety.mean()
        + config.efficiency_weight * efficiency
    )


def test_interval_reward_is_eq_15_to_17():
    rng = np.random.default_rng(0)
    n = 10
    record = {
        "error": rng.normal(0, 0.1, (n, 3)),
        "rate": rng.normal(0, 0.2, (n, 3)),
        "command": rng.normal(0, 0.2, (n, 2)),
        "velocity": rng.normal(0, 0.2, (n, 2)),
    }
    previous = rng.normal(0, 0.2, 2)
    # Every weight on and distinct, so a swapped or dropped term shows.
    config = EnvConfig(
        heading_weight=0.2,
        error_weight=3.0,
        rate_weight=0.7,
        integral_weight=5.0,
        command_weight=0.3,
        smoothness_weight=0.01,
        safety_weight=0.4,
        efficiency_weight=2.0,
        safety_beta=(50.0, 2.0),
        safe_velocity=(0.15, 0.5),
        efficiency_gamma=1.5,
    )
    reward, terms = interval_reward(
        config,
        IntervalRecord(**{k: jnp.asarray(v, jnp.float32) for k, v in record.items()}),
        jnp.asarray(previous, jnp.float32),
        0.01,
    )
    expected = numpy_reward(config, **record, previous=previous, ts=0.01)
    np.testing.assert_allclose(float(reward), expected, rtol=1e-5)
    assert float(terms["position"]) == pytest.approx(
        (record["error"][:, :2] ** 2).sum(-1).mean(), rel=1e-5
    )


@pytest.mark.slow
def test_step_reward_is_eq_15_to_17_on_its_transition(env):
    state = jax.jit(env.reset)(jax.random.key(3))
    action = jnp.linspace(-0.5, 0.5, env.action_size)
    (_, record), nxt = jax.jit(lambda s, a: (env.run_interval(s, a), env.step(s, a)))(state, action)
    record = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), record)
    expected = numpy_reward(
        CONFIG, **vars(record), previous=np.asarray(state.command, np.float64), ts=0.01
    )
    np.testing.assert_allclose(float(nxt.reward), expected, rtol=1e-4)
    # The record holds the TRUE error: before the first sample, against the start.
    ref0 = jt.references.sample(state.reference, jnp.float32(0.0))
    np.testing.assert_allclose(
        record.error[0], jt.tracking.tracking_error(state.robot.plant.pose, ref0), atol=1e-6
    )


@pytest.mark.slow
def test_protocol_and_time_limit(env):
    check_environment(env)
    assert env.observation_size == 13 and env.action_size == 13
    state = jax.jit(env.reset)(jax.random.key(0))
    assert state.obs.shape == (13,) and float(state.reward) == 0.0
    step = jax.jit(env.step)
    flags = []
    for _ in range(CONFIG.episode_decisions):
        state = step(state, jnp.zeros(13))
        flags.append((float(state.terminated), float(state.truncated)))
    # 1 s of 0.1 s decisions: truncated at the 10th step exactly, never terminated.
    assert flags == [(0.0, 0.0)] * 9 + [(0.0, 1.0)]


@pytest.mark.slow
def test_divergence_terminates_with_the_penalty():
    config = dataclasses.replace(CONFIG, max_position_error=0.15, divergence_penalty=7.0)
    env = TrackingEnv(config, "td3")
    state = env.reset(jax.random.key(1))
    step = jax.jit(env.step)
    # Full speed backwards leaves the reference (1 s of reversing against a forward
    # reference opens more than 0.15 m): terminated, not truncated, reward -7.
    for _ in range(config.episode_decisions):
        state = step(state, jnp.array([-1.0, 0.0]))
        if float(state.terminated):
            break
    assert float(state.terminated) == 1.0 and float(state.truncated) == 0.0
    assert float(state.reward) == -7.0
    assert float(state.info["position_error"]) > 0.15
    assert bool(jnp.all(jnp.isfinite(state.obs)))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"decision_interval": 0}, "decision_interval must be a positive integer"),
        ({"episode_seconds": -1.0}, "episode_seconds must be a finite number > 0"),
        ({"error_weight": float("nan")}, "error_weight must be a finite number >= 0"),
        ({"scenario_weights": (0.0,) * 5}, "scenario_weights must not all be zero"),
        ({"scenario_weights": (1.0, 1.0)}, "scenario_weights must be 5 finite numbers"),
        ({"episode_seconds": 0.01}, "shorter than one decision interval"),
        ({"divergence_penalty": -1.0}, "divergence_penalty must be None or a finite number"),
        ({"reference_pool": -1}, "reference_pool must be an integer >= 0"),
    ],
)
def test_bad_config_is_one_sentence(change, message):
    with pytest.raises(ValueError, match=message):
        EnvConfig(**change)


def test_config_round_trips_through_json():
    import json

    config = dataclasses.replace(CONFIG, divergence_penalty=3.0)
    assert EnvConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    default = EnvConfig()
    assert default.penalty == pytest.approx(
        default.error_weight * default.max_position_error**2 / 0.01
    )


@pytest.mark.slow
def test_episodes_draw_from_the_pool_or_afresh(env):
    """Each reset key picks a pool reference (different keys, different references);
    with ``reference_pool=0`` each reset draws ``training_reference`` itself."""
    picks = [env.episode_draws(jax.random.key(i))[0].params["size"] for i in range(8)]
    assert len({float(p) for p in picks}) > 4
    pool = {float(x) for x in np.asarray(env.reference_pool.params["size"])}
    assert {float(p) for p in picks} <= pool
    fresh = TrackingEnv(dataclasses.replace(CONFIG, reference_pool=0), "td3")
    key = jax.random.key(2)
    reference = fresh.episode_draws(key)[0]
    k_ref = jax.random.split(key, 4)[0]
    expected = jt.references.training_reference(k_ref, fresh.robot)
    jax.tree_util.tree_map(np.testing.assert_array_equal, reference.params, expected.params)


def test_unknown_structure():
    with pytest.raises(ValueError, match="unknown policy structure 'pid'"):
        TrackingEnv(CONFIG, "pid")


#: A history in the observation and randomised plants (lag, latency, mass, friction, noise).
HISTORY_CONFIG = dataclasses.replace(
    CONFIG,
    history=3,
    plant=PlantRanges(
        actuator_lag=(0.05, 0.15),
        latency_steps=(1, 3),
        mass_factor=(0.8, 1.5),
        friction_factor=(0.5, 2.0),
        noise_factor=(0.5, 1.5),
    ),
)


@pytest.mark.slow
@pytest.mark.parametrize("history", [False, True], ids=["eq13", "history-and-plants"])
def test_env_and_policy_controller_give_the_same_trajectory(env, history):
    """The env's decisions (actor on env.obs every step) and the policy controller
    (actor inside the rollout every decision_interval samples) drive the same robot; with a
    history in the observation (kept by the environment's step and by the controller's
    decisions, two code paths) and on a drawn plant too."""
    config = HISTORY_CONFIG if history else CONFIG
    env = TrackingEnv(config, "hybrid") if history else env
    actor = Actor(hidden_sizes=(16, 16), action_size=env.action_size)
    params = actor.init(jax.random.key(5), jnp.zeros((env.observation_size,)))
    # Scale the last layer up so that the actions are far from zero and vary.
    params = jax.tree_util.tree_map(lambda x: 3.0 * x, params)
    key = jax.random.key(11)
    state = env.reset(key)
    step = jax.jit(env.step)
    act = jax.jit(actor.apply)
    poses, actions = [], []
    for _ in range(CONFIG.episode_decisions):
        poses.append(np.asarray(state.robot.plant.pose))
        action = act(params, state.obs)
        actions.append(np.asarray(action))
        state = step(state, action)
    assert np.ptp(np.stack(actions)) > 0.5
    reference, offset, scenario, robot_key = env.episode_draws(key)
    controller = policy_controller(env.structure, actor.apply, params, config)
    rollout = jt.rollout.simulate(
        controller,
        reference,
        duration=CONFIG.episode_seconds,
        scenario=scenario,
        initial_offset=offset[None],
        robots=1,
        robot_keys=robot_key[None],
    )
    n = config.decision_interval
    np.testing.assert_allclose(np.asarray(rollout.pose[0, ::n]), np.stack(poses), atol=1e-5)
    if history:
        assert env.observation_size == 13 + 3 * (env.action_size + 4)
        rows = np.asarray(state.obs[13:]).reshape(3, -1)
        np.testing.assert_allclose(rows[:, : env.action_size], np.stack(actions)[::-1][:3])


@pytest.mark.slow
def test_short_training_raises_the_return():
    """6400 transitions of TD3 on the ``td3`` structure (direct (v, w)) beat its initial
    random actor by over 10 % on the same evaluation episodes (fixed seeds)."""
    config = dataclasses.replace(CONFIG, scenario_weights=(1.0, 0.0, 0.0, 0.0, 0.0))
    env = TrackingEnv(config, "td3")
    td3 = jt.rl.TD3Config(
        num_envs=16,
        total_steps=16 * 400,
        learning_starts=16 * 20,
        batch_size=64,
        buffer_size=16 * 400,
        hidden_sizes=(32, 32),
        steps_per_chunk=400,
        updates_per_step=2,
    )
    trainer = jt.rl.make_train(td3, env)
    key = jax.random.key(0)
    initial = trainer.init(key).actor_params
    final = trainer(key).actor_params
    eval_key = jax.random.key(123)
    before = jt.rl.mean_return(env, initial, eval_key, episodes=16, max_steps=20)
    after = jt.rl.mean_return(env, final, eval_key, episodes=16, max_steps=20)
    assert after > before + 0.1 * abs(before), (before, after)
