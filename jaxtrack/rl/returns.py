"""The mean return of a trained actor's deterministic policy pi(s) (:func:`mean_return`)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxtrack.checks import positive_int
from jaxtrack.rl.loop import is_pytree
from jaxtrack.rl.networks import actor_from_params
from jaxtrack.rl.protocol import check_environment
from jaxtrack.rl.wrappers import as_raw_key


def mean_return(
    env: Any, params: Any, key: jax.Array, episodes: int = 16, max_steps: int = 1000
) -> float:
    """Mean undiscounted return of the deterministic policy pi(s) over ``episodes`` episodes.

    Episode ``i`` starts from ``env.reset(jax.random.split(key, episodes)[i])`` and runs
    until it terminates or is truncated, for at most ``max_steps`` steps. ``params`` are
    actor parameters (``state.actor_params``); the network shape is read from them. A
    pytree ``env`` may hold arrays (e.g. one agent's ``state.env_model``).
    """
    check_environment(env)
    episodes = positive_int(episodes, "episodes")
    max_steps = positive_int(max_steps, "max_steps")
    actor = actor_from_params(params, env.action_size)
    key = as_raw_key(key)
    if is_pytree(env):
        return float(_evaluate_pytree_env(env, actor, episodes, max_steps, params, key, type(env)))
    return float(_evaluate(env, actor, episodes, max_steps, params, key))


def _evaluate_impl(
    env: Any, actor: Any, episodes: int, max_steps: int, params: Any, key: jax.Array
) -> jax.Array:
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))

    def cond(c: tuple) -> jax.Array:
        t, _, _, alive = c
        return (t < max_steps) & jnp.any(alive)

    def body(c: tuple) -> tuple:
        t, s, ret, alive = c
        s = jax.vmap(env.step)(s, actor.apply(params, s.obs))
        ret = ret + jnp.where(alive, jnp.asarray(s.reward, jnp.float32), 0.0)
        ended = (jnp.asarray(s.terminated) > 0) | (jnp.asarray(s.truncated) > 0)
        return t + 1, s, ret, alive & ~ended

    init = (
        jnp.zeros((), jnp.int32),
        states,
        jnp.zeros((episodes,), jnp.float32),
        jnp.ones((episodes,), bool),
    )
    _, _, ret, _ = jax.lax.while_loop(cond, body, init)
    return jnp.mean(ret)


def _evaluate_pytree_impl(
    env: Any,
    actor: Any,
    episodes: int,
    max_steps: int,
    params: Any,
    key: jax.Array,
    env_type: type,
) -> jax.Array:
    """:func:`_evaluate_impl` for a pytree environment, an argument rather than a constant
    (e.g. an agent's ``state.env_model``). ``env_type`` (static) keys the compiled program
    by the environment's class: JAX's tree structures of a dataclass pytree and of a
    subclass with the same fields compare EQUAL (with different hashes), so without it a
    jit-cache lookup that lands in the same bucket runs the other class's ``step``."""
    del env_type
    return _evaluate_impl(env, actor, episodes, max_steps, params, key)


_evaluate = jax.jit(_evaluate_impl, static_argnums=(0, 1, 2, 3))
_evaluate_pytree_env = jax.jit(_evaluate_pytree_impl, static_argnums=(1, 2, 3, 6))
