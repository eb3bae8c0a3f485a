"""Batching and auto-reset of one protocol environment (vmap outermost; docs/RL.md).

The environment is written for one instance; this wrapper is the only place it is batched
(docs/DESIGN.md, "Conventions"), and it keeps the true final observation of an episode that
ends (docs/RL.md, "Environment protocol").
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.checks import positive_int
from jaxtrack.rl.protocol import check_environment


@struct.dataclass
class BatchState:
    """State of ``num_envs`` environments plus per-environment reset keys and episode stats."""

    env_state: Any
    key: jax.Array  # [num_envs, 2] uint32 raw keys, one per environment
    episode_return: jax.Array  # [num_envs] undiscounted return of the running episode
    episode_length: jax.Array  # [num_envs] steps of the running episode

    @property
    def obs(self) -> jax.Array:
        """Current observations ``[num_envs, observation_size]`` (after any auto-reset)."""
        return self.env_state.obs


@struct.dataclass
class StepResult:
    """What one batched step produced, before auto-reset replaced finished episodes.

    ``next_obs`` is the true successor observation (the final one of an episode that just
    ended), which is what the critic target needs; ``terminated`` masks the bootstrap,
    ``truncated`` does not (docs/RL.md, "Environment protocol").
    """

    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    done: jax.Array  # terminated or truncated
    episode_return: jax.Array  # return of the episode that just ended (valid where done)
    episode_length: jax.Array


def as_raw_key(key: jax.Array) -> jax.Array:
    """A raw ``uint32[2]`` key from either a typed ``jax.random.key`` or a raw key."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


class BatchedAutoReset:
    """``vmap`` a single environment over ``num_envs`` copies and auto-reset ended episodes.

    ``reset(key) -> BatchState``; ``step(state, actions[num_envs, action_size]) ->
    (BatchState, StepResult)``. An environment whose episode ended (terminated or
    truncated) is reset with a fresh key split from its own key; the final observation is
    kept in ``StepResult.next_obs``.
    """

    def __init__(self, env: Any, num_envs: int) -> None:
        check_environment(env)
        self.env = env
        self.num_envs = positive_int(num_envs, "num_envs")
        self.observation_size = int(env.observation_size)
        self.action_size = int(env.action_size)

    def reset(self, key: jax.Array) -> BatchState:
        """Reset all environments with keys split from ``key``."""
        key_reset, key_env = jax.random.split(as_raw_key(key))
        env_state = jax.vmap(self.env.reset)(jax.random.split(key_reset, self.num_envs))
        return BatchState(
            env_state=env_state,
            key=jax.random.split(key_env, self.num_envs),
            episode_return=jnp.zeros((self.num_envs,), jnp.float32),
            episode_length=jnp.zeros((self.num_envs,), jnp.int32),
        )

    def step(self, state: BatchState, action: jax.Array) -> tuple[BatchState, StepResult]:
        """Step all environments; reset those whose episode ended."""
        nxt = jax.vmap(self.env.step)(state.env_state, action)
        terminated = jnp.asarray(nxt.terminated, jnp.float32)
        truncated = jnp.asarray(nxt.truncated, jnp.float32)
        reward = jnp.asarray(nxt.reward, jnp.float32)
        done = (terminated > 0) | (truncated > 0)
        keys = jax.vmap(jax.random.split)(state.key)  # [n, 2, 2]
        new_key, reset_key = keys[:, 0], keys[:, 1]
        # Resetting every environment on every step would cost a full reset per step
        # (more than the step itself for the tracking env); skip it when nothing ended.
        # Exact either way: where no episode ended, ``pick`` below keeps ``nxt``.
        fresh = jax.lax.cond(jnp.any(done), jax.vmap(self.env.reset), lambda _: nxt, reset_key)

        def pick(a: jax.Array, b: jax.Array) -> jax.Array:
            mask = done.reshape(done.shape + (1,) * (a.ndim - 1))
            return jnp.where(mask, a, b)

        env_state = jax.tree_util.tree_map(pick, fresh, nxt)
        ep_return = state.episode_return + reward
        ep_length = state.episode_length + 1
        result = StepResult(
            next_obs=nxt.obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            done=done.astype(jnp.float32),
            episode_return=ep_return,
            episode_length=ep_length,
        )
        new_state = BatchState(
            env_state=env_state,
            key=new_key,
            episode_return=jnp.where(done, 0.0, ep_return),
            episode_length=jnp.where(done, 0, ep_length),
        )
        return new_state, result
