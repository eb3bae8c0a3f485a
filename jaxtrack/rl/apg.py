"""Analytic policy gradients: the actor trained by backpropagation through the simulator
(truncated backpropagation through time over short windows of many environments; docs/RL.md,
"Analytic policy gradients").

The loss of one window is minus the mean reward of ``horizon`` steps of every environment
under the deterministic policy ``a_t = pi(o_t)``, differentiated through the environment's
own ``step`` (which must be differentiable in the action: for the tracking environment the
plant, the controllers and the references are JAX); ``update`` takes one clipped Adam step on
it and carries the environments on, with the gradient cut at the window's start. Episodes
that end inside a window restart there (:class:`~jaxtrack.rl.wrappers.BatchedAutoReset`); the
fresh state does not depend on the actor, so no gradient crosses an episode's end.

Like TD3, it sees only the environment protocol (:mod:`jaxtrack.rl.protocol`) and uses the
same :class:`~jaxtrack.rl.networks.Actor`, so a policy of either trainer runs, validates and
exports the same way. The pure pair is ``init(key) -> APGState`` and
``update(state) -> (APGState, APGMetrics)`` (as Optax's ``init``/``update``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxtrack.checks import positive_int
from jaxtrack.rl.networks import Actor
from jaxtrack.rl.wrappers import BatchedAutoReset, BatchState


@dataclasses.dataclass(frozen=True)
class APGConfig:
    """Hyper-parameters of the analytic-gradient trainer (docs/RL.md, "Analytic policy
    gradients"). The actor (its hidden sizes and initial output scale) and the number of
    robots are the run's, shared with TD3 (train.py's options of those names)."""

    iterations: int = 300
    """Gradient steps of the run; each runs every environment for ``horizon`` steps."""
    horizon: int = 10
    """Environment steps (decisions) per window: the gradient's reach back in time."""
    learning_rate: float = 1e-4
    """Adam learning rate of the actor."""
    max_grad_norm: float = 1.0
    """The gradient is clipped to this global norm before Adam."""
    max_seconds: float | None = None
    """Stop at the first update after this many seconds of the training loop (its
    compilation and validations included), even before ``iterations``; None: no limit.
    A run with a limit depends on the machine's speed (for comparisons at equal wall time)."""

    def __post_init__(self) -> None:
        positive_int(self.iterations, "apg.iterations")
        positive_int(self.horizon, "apg.horizon")
        names = ("learning_rate", "max_grad_norm", "max_seconds")
        for name in names if self.max_seconds is not None else names[:2]:
            value = getattr(self, name)
            real = isinstance(value, int | float) and not isinstance(value, bool)
            if not (real and math.isfinite(value) and value > 0):
                raise ValueError(f"apg.{name} must be a positive number, got {value!r}.")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (``train_config.json``'s ``apg``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> APGConfig:
        """Inverse of :meth:`to_dict`."""
        return cls(**d)


@struct.dataclass
class APGState:
    """The actor, its optimiser state, the environments (with their reset keys) and the
    updates done."""

    actor_params: Any
    opt_state: Any
    envs: BatchState
    iteration: jax.Array


@struct.dataclass
class APGMetrics:
    """One window: its loss (minus the mean reward per environment step), the gradient's
    global norm before clipping, and the episodes that ended in it (count, summed return)."""

    loss: jax.Array
    grad_norm: jax.Array
    episodes: jax.Array
    episode_return_sum: jax.Array


class APG:
    """The trainer for ``env`` (one environment of the protocol, batched ``num_envs`` times)."""

    def __init__(
        self,
        config: APGConfig,
        env: Any,
        num_envs: int,
        hidden_sizes: Sequence[int],
        actor_output_scale: float,
    ) -> None:
        self.config = config
        self.envs = BatchedAutoReset(env, num_envs)
        self.actor = Actor(
            hidden_sizes=tuple(hidden_sizes),
            action_size=self.envs.action_size,
            output_scale=actor_output_scale,
        )
        self.optimizer = optax.chain(
            optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
        )

    def init(self, key: jax.Array) -> APGState:
        """The actor as TD3 initialises it (near the zero action for a small output scale)
        and ``num_envs`` fresh episodes."""
        k_actor, k_env = jax.random.split(key)
        obs = jnp.zeros((self.envs.observation_size,), jnp.float32)
        params = self.actor.init(k_actor, obs)
        return APGState(
            actor_params=params,
            opt_state=self.optimizer.init(params),
            envs=self.envs.reset(k_env),
            iteration=jnp.int32(0),
        )

    def window_loss(self, actor_params: Any, envs: BatchState) -> tuple[jax.Array, Any]:
        """Minus the mean reward of every environment over ``horizon`` steps from ``envs``
        under ``pi(o) = actor(o)``; also the environments after the window and the
        episodes that ended in it."""

        def body(carry: tuple[BatchState, jax.Array, jax.Array], _: Any):
            envs, episodes, returns = carry
            action = self.actor.apply(actor_params, envs.obs)
            envs, result = self.envs.step(envs, action)
            done = result.done
            episodes = episodes + jnp.sum(done)
            returns = returns + jnp.sum(jnp.where(done > 0, result.episode_return, 0.0))
            return (envs, episodes, returns), result.reward

        zero = jnp.zeros((), jnp.float32)
        (envs, episodes, returns), rewards = jax.lax.scan(
            body, (envs, zero, zero), None, length=self.config.horizon
        )
        return -jnp.mean(rewards), (envs, episodes, returns)

    def update(self, state: APGState) -> tuple[APGState, APGMetrics]:
        """One window and one clipped Adam step; the environments go on from where the
        window left them (the gradient reaches back to the window's start only). A gradient
        with a non-finite entry is not applied (actor and optimiser state kept; its norm,
        NaN or inf, is in the metrics): a masked branch that is infinite, a diverged robot's
        state inside ``jnp.where``, gives ``0 * inf`` in the backward pass."""
        grad_fn = jax.value_and_grad(self.window_loss, has_aux=True)
        (loss, (envs, episodes, returns)), grads = grad_fn(state.actor_params, state.envs)
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.actor_params)
        norm = optax.tree.norm(grads)
        finite = jnp.isfinite(norm)
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        new = APGState(
            actor_params=jax.tree_util.tree_map(
                keep, optax.apply_updates(state.actor_params, updates), state.actor_params
            ),
            opt_state=jax.tree_util.tree_map(keep, opt_state, state.opt_state),
            envs=envs,
            iteration=state.iteration + 1,
        )
        return new, APGMetrics(loss, norm, episodes, returns)

    @property
    def env_steps_per_update(self) -> int:
        """Environment steps (transitions) of one :meth:`update`."""
        return self.envs.num_envs * self.config.horizon
