"""Actor and twin critics (Table 2, docs/RL.md: 256-256 ReLU MLPs, tanh actor, Xavier init)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

_kernel_init = nn.initializers.xavier_uniform()
_bias_init = nn.initializers.zeros


class Actor(nn.Module):
    """Deterministic policy pi(s) in [-1, 1]^action_size (Algorithm 1).

    ``output_scale`` multiplies the Xavier-initialised weights of the output layer: 1 is
    Table 2's initialisation; a small value starts the policy near the zero action, which
    is a tuned controller in the structures of docs/HYBRID.md ("Policy structures")."""

    hidden_sizes: Sequence[int]
    action_size: int
    output_scale: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width, kernel_init=_kernel_init, bias_init=_bias_init)(x))
        scale = self.output_scale

        def output_init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32):
            return scale * _kernel_init(key, shape, dtype)

        x = nn.Dense(self.action_size, kernel_init=output_init, bias_init=_bias_init)(x)
        return jnp.tanh(x)


class Critic(nn.Module):
    """Action value Q(s, a), a scalar per (s, a)."""

    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width, kernel_init=_kernel_init, bias_init=_bias_init)(x))
        return nn.Dense(1, kernel_init=_kernel_init, bias_init=_bias_init)(x)[..., 0]


def init_twin_critics(critic: Critic, key: jax.Array, obs: jax.Array, action: jax.Array) -> Any:
    """Parameters of Q1 and Q2, independently initialised and stacked on a leading axis 2."""
    return jax.vmap(critic.init, in_axes=(0, None, None))(jax.random.split(key, 2), obs, action)


def apply_twin_critics(critic: Critic, params: Any, obs: jax.Array, action: jax.Array) -> jax.Array:
    """``[2, ...]``: Q1(s, a) and Q2(s, a) for stacked twin parameters."""
    return jax.vmap(critic.apply, in_axes=(0, None, None))(params, obs, action)


def actor_from_params(params: Any, action_size: int) -> Actor:
    """Rebuild the :class:`Actor` module whose parameters are ``params`` (for evaluation)."""
    layers = params["params"]
    n = len(layers)
    hidden = tuple(int(layers[f"Dense_{i}"]["kernel"].shape[1]) for i in range(n - 1))
    out = int(layers[f"Dense_{n - 1}"]["kernel"].shape[1])
    if out != action_size:
        raise ValueError(
            f"the actor parameters output {out} actions but the environment takes {action_size}."
        )
    return Actor(hidden_sizes=hidden, action_size=action_size)
