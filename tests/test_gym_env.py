"""The Gymnasium adapters (jaxtrack.gym_env): Gymnasium's env checker, transitions equal
to the jaxtrack environment's for the same seed and actions, the vector environment's
NEXT_STEP and SAME_STEP autoresets, the registered id and rendering. The td3 structure (2
actions, the cheapest to compile) on short episodes."""

from __future__ import annotations

import dataclasses

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from jaxtrack import gym_env
from jaxtrack.env import EnvConfig, TrackingEnv

CONFIG = EnvConfig(reference_pool=8, episode_seconds=1.0)  # 10 decisions per episode
STRUCTURE = "td3"
NUM_ENVS = 3


@pytest.fixture(scope="module")
def env():
    return gymnasium.make(
        gym_env.ENV_ID, structure=STRUCTURE, config=CONFIG, render_mode="rgb_array"
    )


@pytest.fixture(scope="module")
def reference_env():
    env = TrackingEnv(CONFIG, STRUCTURE)
    return env, jax.jit(env.reset), jax.jit(env.step)


def _actions(steps, size, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, size)).astype(np.float32)


@pytest.mark.slow
def test_gymnasium_env_checker_passes(env):
    check_env(env.unwrapped)
    assert env.observation_space.shape == (13,) and env.action_space.shape == (2,)


@pytest.mark.slow
def test_transitions_equal_the_jaxtrack_environment(env, reference_env):
    _, reset, step = reference_env
    obs, _ = env.reset(seed=3)
    state = reset(jax.random.key(3))
    np.testing.assert_array_equal(obs, np.asarray(state.obs))
    for action in _actions(CONFIG.episode_decisions, 2):
        obs, reward, terminated, truncated, info = env.step(action)
        state = step(state, action)
        np.testing.assert_array_equal(obs, np.asarray(state.obs))
        assert reward == float(state.reward)
        assert terminated == bool(state.terminated) and truncated == bool(state.truncated)
        assert info["position_error"] == np.asarray(state.info["position_error"])
    assert truncated and not terminated  # the time limit, as a truncation


@pytest.mark.slow
def test_the_vector_env_steps_each_robot_and_autoresets_next_step(reference_env):
    _, reset, step = reference_env
    envs = gymnasium.make_vec(
        gym_env.ENV_ID,
        num_envs=NUM_ENVS,
        vectorization_mode="vector_entry_point",
        structure=STRUCTURE,
        config=CONFIG,
    )
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, _ = envs.reset(seed=5)
    keys = jax.random.split(jax.random.key(5), NUM_ENVS + 1)[:-1]
    states = [reset(k) for k in keys]
    np.testing.assert_allclose(obs, np.stack([s.obs for s in states]), rtol=1e-6, atol=1e-6)
    actions = _actions(CONFIG.episode_decisions, 2 * NUM_ENVS, seed=1).reshape(-1, NUM_ENVS, 2)
    for batch in actions:
        obs, reward, terminated, truncated, _ = envs.step(batch)
        states = [step(s, a) for s, a in zip(states, batch, strict=True)]
        np.testing.assert_allclose(obs, np.stack([s.obs for s in states]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(reward, [s.reward for s in states], rtol=1e-5, atol=1e-5)
    assert truncated.all() and not terminated.any()
    last = obs
    obs, reward, terminated, truncated, _ = envs.step(actions[0])  # the autoreset step
    assert np.all(reward == 0) and not terminated.any() and not truncated.any()
    assert np.all(np.isfinite(obs)) and not np.allclose(obs, last)
    envs.close()


def _side_by_side(config, seed: int) -> bool:
    """Step a next-step and a same-step vector env on the same seed and actions until every
    robot's first episode has ended, checking each call against the other mode; whether some
    call ended the episodes of some robots but not all."""

    def make(mode):
        return gymnasium.make_vec(
            gym_env.ENV_ID,
            num_envs=NUM_ENVS,
            vectorization_mode="vector_entry_point",
            structure=STRUCTURE,
            config=config,
            autoreset_mode=mode,
        )

    nxt, same = make("next_step"), make(gymnasium.vector.AutoresetMode.SAME_STEP)
    assert same.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    np.testing.assert_array_equal(nxt.reset(seed=seed)[0], same.reset(seed=seed)[0])
    actions = _actions(config.episode_decisions + 1, 2 * NUM_ENVS, seed=seed)
    aligned = np.ones(NUM_ENVS, bool)  # robots still in their first episode in both envs
    pending = np.zeros(NUM_ENVS, bool)  # robots the same-step env reset in the last call
    mixed, fresh = False, np.zeros(nxt.observation_space.shape, np.float32)
    for batch in actions.reshape(-1, NUM_ENVS, 2):
        if not (aligned.any() or pending.any()):
            break
        obs_n, reward_n, term_n, trunc_n, info_n = nxt.step(batch)
        obs_s, reward_s, term_s, trunc_s, info = same.step(batch)
        # the next-step env's autoreset is the episode the same-step env began a call earlier
        np.testing.assert_array_equal(obs_n[pending], fresh[pending])
        assert np.all(reward_n[pending] == 0)
        a = aligned
        np.testing.assert_array_equal(reward_s[a], reward_n[a])
        np.testing.assert_array_equal(term_s[a], term_n[a])
        np.testing.assert_array_equal(trunc_s[a], trunc_n[a])
        ended = (term_n | trunc_n) & a
        np.testing.assert_array_equal(info["_final_obs"][a], ended[a])
        np.testing.assert_array_equal(info["_final_info"][a], ended[a])
        np.testing.assert_array_equal(info["final_obs"][ended], obs_n[ended])
        for key, value in info["final_info"].items():
            np.testing.assert_array_equal(value[ended], info_n[key][ended])
        np.testing.assert_array_equal(obs_s[a & ~ended], obs_n[a & ~ended])
        assert not ended.any() or not np.allclose(obs_s[ended], obs_n[ended])
        mixed |= 0 < ended.sum() < NUM_ENVS
        aligned, pending, fresh = aligned & ~ended, ended, obs_s
    assert not aligned.any() and not pending.any()
    nxt.close()
    same.close()
    with pytest.raises(ValueError, match="autoreset_mode must be 'next_step' or 'same_step'"):
        make("disabled")
    return mixed


@pytest.mark.slow
def test_same_step_autoreset_returns_the_next_step_envs_transitions_one_call_earlier():
    """The two modes side by side (:func:`_side_by_side`): every robot's first episode is the
    same call by call; in the call where it ends, the same-step env returns the ended
    episode's last observation and info in ``final_obs`` and ``final_info`` (masked by
    ``_final_obs``, ``_final_info``) and, as its observation, the fresh episode that the
    next-step env starts one call later. First at the time limit (all robots at once), then
    with a tight ``max_position_error``, where some robots end before the others."""
    assert not _side_by_side(CONFIG, seed=7)  # every episode ends in the same call
    tight = dataclasses.replace(CONFIG, max_position_error=0.2)
    assert _side_by_side(tight, seed=3)


def test_render_draws_the_reference_and_the_robot(env):
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    image = env.render()
    assert image.shape == (gym_env.RENDER_SIZE, gym_env.RENDER_SIZE, 3)
    assert image.dtype == np.uint8
    colours = {tuple(c) for c in image.reshape(-1, 3)}
    assert {(160, 160, 160), (220, 30, 30), (255, 255, 255)} <= colours


def test_a_named_reference_and_bad_arguments():
    named = gym_env.make_tracking_env(STRUCTURE, "circle", CONFIG)
    assert isinstance(named, gym_env.FixedReferenceEnv)
    with pytest.raises(ValueError, match="reference must be None, 'circle', 'figure_eight'"):
        gym_env.make_tracking_env(STRUCTURE, "square", CONFIG)
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
        gym_env.TrackingGymEnv(STRUCTURE, config=CONFIG, render_mode="human")


@pytest.mark.slow
def test_plant_ranges_and_a_history_are_make_keywords():
    """``config`` as a dict of EnvConfig fields, the plant ranges and the history among
    them (as JSON would give them: lists): the spaces follow the history."""
    config = {
        "reference_pool": 8,
        "episode_seconds": 1.0,
        "history": 2,
        "plant": {"actuator_lag": [0.0, 0.15], "latency_steps": 3},
    }
    env = gymnasium.make(gym_env.ENV_ID, structure=STRUCTURE, config=config)
    inner = env.unwrapped.env
    assert inner.config.plant.actuator_lag == (0.0, 0.15)
    assert inner.config.plant.latency_steps == (3,)
    assert env.observation_space.shape == (13 + 2 * (2 + 4),)
    env.close()
