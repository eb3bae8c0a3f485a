"""Pendulum (gymnasium Pendulum-v1 dynamics, by hand) and the batched auto-reset wrapper."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from jaxtrack.rl import BatchedAutoReset, Pendulum, check_environment


def test_pendulum_step_by_hand() -> None:
    env = Pendulum()
    s = env.step(env.state_from(1.0, 0.5), jnp.array([0.5]))  # u = 1 N m
    cost = 1.0**2 + 0.1 * 0.5**2 + 0.001 * 1.0**2  # 1.026, from the old th, thdot
    thdot = 0.5 + (15.0 * math.sin(1.0) + 3.0 * 1.0) * 0.05  # 1.2811...
    th = 1.0 + thdot * 0.05
    assert float(s.reward) == pytest.approx(-1.026, rel=1e-6)
    assert float(s.reward) == pytest.approx(-cost, rel=1e-6)
    assert float(s.thdot) == pytest.approx(1.2811032, rel=1e-6)
    assert float(s.th) == pytest.approx(th, rel=1e-6)
    np.testing.assert_allclose(s.obs, [math.cos(th), math.sin(th), thdot], rtol=1e-6)
    assert float(s.terminated) == 0.0 and float(s.truncated) == 0.0


def test_pendulum_clips_torque_speed_and_normalises_angle() -> None:
    env = Pendulum()
    # action 3 -> torque clipped to 2; cost uses the clipped torque and the wrapped angle
    th0 = -1.5 * math.pi + 0.25  # wraps to pi/2 + 0.25
    s = env.step(env.state_from(th0, 7.9), jnp.array([3.0]))
    wrapped = th0 + 2 * math.pi
    expected_cost = wrapped**2 + 0.1 * 7.9**2 + 0.001 * 4.0
    assert float(s.reward) == pytest.approx(-expected_cost, rel=1e-5)
    assert float(s.thdot) == 8.0  # 7.9 + (15 sin(th0) + 6) 0.05 = 9.0 is clipped
    assert float(s.th) == pytest.approx(th0 + 8.0 * 0.05, rel=1e-6)


def test_pendulum_time_limit_is_a_truncation() -> None:
    env = Pendulum()
    s = env.reset(jax.random.key(0))
    step = jax.jit(env.step)
    for t in range(200):
        s = step(s, jnp.array([0.0]))
        assert float(s.terminated) == 0.0
        assert float(s.truncated) == float(t == 199)


def test_pendulum_reset_bounds() -> None:
    s = jax.vmap(Pendulum().reset)(jax.random.split(jax.random.key(0), 4096))
    assert float(jnp.max(jnp.abs(s.th))) <= math.pi and float(jnp.max(jnp.abs(s.th))) > 3.1
    assert float(jnp.max(jnp.abs(s.thdot))) <= 1.0 and float(jnp.max(jnp.abs(s.thdot))) > 0.99
    assert float(jnp.max(jnp.abs(s.reward))) == 0.0


@struct.dataclass
class _CountState:
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict
    n: jax.Array


class _Countdown:
    """Terminates after 2 steps (an absorbing goal), obs = [n + start]."""

    observation_size = 1
    action_size = 1

    def reset(self, key: jax.Array) -> _CountState:
        start = jax.random.uniform(key, (), minval=100.0, maxval=200.0)
        return _CountState(
            obs=jnp.array([start]),
            reward=jnp.float32(0),
            terminated=jnp.bool_(False),
            truncated=jnp.bool_(False),
            info={},
            n=jnp.int32(0),
        )

    def step(self, s: _CountState, a: jax.Array) -> _CountState:
        n = s.n + 1
        return _CountState(
            obs=s.obs + 1.0,
            reward=jnp.float32(1),
            terminated=n >= 2,
            truncated=jnp.bool_(False),
            info={},
            n=n,
        )


def test_auto_reset_keeps_final_obs_of_truncated_episode() -> None:
    env = Pendulum(max_episode_steps=3)
    batched = BatchedAutoReset(env, num_envs=4)
    bs = batched.reset(jax.random.key(0))
    raw = bs.env_state
    act = jnp.full((4, 1), 0.3)
    total = np.zeros(4, np.float32)
    for _ in range(3):
        raw = jax.vmap(env.step)(raw, act)
        total += np.asarray(raw.reward)
        bs, res = batched.step(bs, act)
        np.testing.assert_array_equal(res.next_obs, raw.obs)  # true successor obs
        np.testing.assert_array_equal(res.reward, raw.reward)
    assert np.all(res.truncated == 1.0) and np.all(res.terminated == 0.0)
    np.testing.assert_allclose(res.episode_return, total, rtol=1e-6)
    # the running state was reset: fresh episode, fresh start (not the final obs)
    assert np.all(np.asarray(bs.env_state.t) == 0)
    assert not np.allclose(bs.obs, res.next_obs)
    assert np.all(np.asarray(bs.episode_return) == 0.0)
    # the four environments restart from different states
    assert len({float(x) for x in bs.env_state.th}) == 4


def test_auto_reset_on_termination_and_episode_return() -> None:
    batched = BatchedAutoReset(_Countdown(), num_envs=3)
    bs = batched.reset(jax.random.key(1))
    start = np.asarray(bs.obs)
    bs, r1 = batched.step(bs, jnp.zeros((3, 1)))
    assert np.all(r1.done == 0.0)
    bs, r2 = batched.step(bs, jnp.zeros((3, 1)))
    assert np.all(r2.terminated == 1.0) and np.all(r2.truncated == 0.0)
    np.testing.assert_allclose(r2.next_obs, start + 2.0)
    np.testing.assert_allclose(r2.episode_return, 2.0)
    assert np.all(np.asarray(bs.env_state.n) == 0)
    assert not np.allclose(bs.obs, start)  # reset with new keys


def test_protocol_check() -> None:
    check_environment(Pendulum())
    with pytest.raises(TypeError, match="lacks reset, step"):
        check_environment(type("NoEnv", (), {"observation_size": 1, "action_size": 1})())
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        BatchedAutoReset(Pendulum(), 0)
