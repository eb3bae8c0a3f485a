"""TD3 update rules (paper Algorithm 1, steps 10-15; docs/RL.md), as pure functions over pytrees.

:class:`TD3` is Optax-style: ``init(key) -> AgentState`` and
``update(state, batch, key) -> (state, UpdateInfo)``. The building blocks
(:func:`clipped_double_q_target`, :func:`critic_loss`, :func:`actor_loss`,
:func:`soft_update`, :func:`exploration_std`) are exposed for testing and reuse.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxtrack.rl.buffer import Transition
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams
from jaxtrack.rl.networks import Actor, Critic, apply_twin_critics, init_twin_critics


@struct.dataclass
class AgentState:
    """Networks, targets, optimiser states, update counters and the agent's hyper-parameters.

    ``hyperparams`` holds the searchable settings as leaves (docs/RL.md, "Many agents"):
    the updates read the learning rates, ``gamma``, ``tau`` and the target noise from it.
    """

    actor_params: Any
    critic_params: Any  # twin critics, stacked on a leading axis of size 2
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any  # Adam's state (the inner state of :data:`OPTIMIZER`)
    critic_opt_state: Any
    critic_updates: jax.Array  # int32: number of critic updates done so far
    actor_updates: jax.Array  # int32: number of (delayed) actor updates done so far
    hyperparams: TD3Hyperparams


@struct.dataclass
class UpdateInfo:
    """Diagnostics of one update; ``actor_loss`` is meaningful only where ``actor_updated``."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    q_mean: jax.Array
    actor_updated: jax.Array


OPTIMIZER = optax.inject_hyperparams(optax.adam, static_args=("b1", "b2", "eps", "eps_root"))(
    learning_rate=1e-3
)
"""Adam (Table 2) with its learning rate a hyper-parameter of the optimiser state.

Built once; the ``learning_rate`` given here is a placeholder: every update injects the
agent's own rate, a leaf of :class:`TD3Hyperparams` (see :func:`adam_update`). Adam's
``b1``, ``b2``, ``eps`` and ``eps_root`` stay static Python constants (optax's defaults)."""


def adam_update(
    grads: Any, opt_state: Any, params: Any, learning_rate: jax.Array
) -> tuple[Any, Any]:
    """One :data:`OPTIMIZER` update at ``learning_rate`` (a leaf or a constant).

    ``opt_state`` is Adam's own state, the checkpointed one (its tree is the one of
    ``optax.adam``, so checkpoints of earlier versions still load); it is wrapped in the
    ``inject_hyperparams`` state here with the agent's learning rate, which lives in
    :class:`TD3Hyperparams` alone. optax scales by ``-learning_rate`` as a float32 array,
    so a leaf gives the same bits as the constant.
    """
    wrapped = optax.InjectStatefulHyperparamsState(
        count=jnp.zeros((), jnp.int32),  # counts only schedules' steps; there are none
        hyperparams={"learning_rate": learning_rate},
        hyperparams_states={},
        inner_state=opt_state,
    )
    updates, new = OPTIMIZER.update(grads, wrapped, params)
    return updates, new.inner_state


def soft_update(target: Any, online: Any, tau: float | jax.Array) -> Any:
    """Polyak averaging theta' <- tau theta + (1 - tau) theta' (Algorithm 1, step 15)."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def exploration_std(
    env_steps: jax.Array, config: TD3Config, hyperparams: TD3Hyperparams | None = None
) -> jax.Array:
    """Exploration noise std at ``env_steps``: linear from start to end (Algorithm 1, step 7).

    The anneal spans the first ``exploration_anneal_fraction * total_steps`` environment
    steps and stays at ``exploration_noise_end`` afterwards. The noise settings come from
    ``hyperparams`` (leaves) if given, else from ``config``.
    """
    hp = TD3Hyperparams.from_config(config) if hyperparams is None else hyperparams
    horizon = hp.exploration_anneal_fraction * config.total_steps
    # times the reciprocal, not a division: XLA rewrites a division by a constant into
    # this product, so a leaf horizon gives the bits a constant one gave (tests/rl)
    ratio = jnp.asarray(env_steps, jnp.float32) * (1.0 / jnp.maximum(horizon, 1e-12))
    frac = jnp.where(horizon > 0, jnp.clip(ratio, 0.0, 1.0), 1.0)
    start, end = hp.exploration_noise_start, hp.exploration_noise_end
    return jnp.asarray(start + frac * (end - start), jnp.float32)


def clipped_double_q_target(
    reward: jax.Array,
    terminated: jax.Array,
    next_q1: jax.Array,
    next_q2: jax.Array,
    gamma: float,
) -> jax.Array:
    """y = r + gamma (1 - terminated) min(Q1', Q2') (Algorithm 1, step 11).

    A truncated (time-limit) transition is *not* terminated, so it bootstraps (docs/RL.md,
    "Environment protocol").
    """
    return reward + gamma * (1.0 - terminated) * jnp.minimum(next_q1, next_q2)


def smoothed_target_action(
    target_action: jax.Array, key: jax.Array, noise: float, noise_clip: float
) -> jax.Array:
    """pi'(s') + clip(N(0, noise), -c, c), clipped to [-1, 1] (target policy smoothing)."""
    eps = jnp.clip(noise * jax.random.normal(key, target_action.shape), -noise_clip, noise_clip)
    return jnp.clip(target_action + eps, -1.0, 1.0)


def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """sum_i (1/N) sum_b (y_b - Q_i(s_b, a_b))^2 for ``q`` of shape [2, N] (step 12)."""
    return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=-1))


def actor_loss(
    q1: jax.Array, action: jax.Array | None = None, action_penalty: float = 0.0
) -> jax.Array:
    """-J = -(1/N) sum_b Q1(s_b, pi(s_b)) (Algorithm 1, step 14), to be minimised, plus
    ``action_penalty * (1/N) sum_b |pi(s_b)|^2`` when a penalty is set (a pull toward the
    zero action, docs/RL.md, "Departures from Algorithm 1"; 0 is Algorithm 1)."""
    loss = -jnp.mean(q1)
    if action_penalty:
        loss = loss + action_penalty * jnp.mean(jnp.sum(action**2, axis=-1))
    return loss


class TD3:
    """The TD3 learner of Algorithm 1 for fixed sizes and a :class:`TD3Config`."""

    def __init__(self, config: TD3Config, observation_size: int, action_size: int) -> None:
        self.config = config
        self.observation_size = observation_size
        self.action_size = action_size
        self.actor = Actor(
            hidden_sizes=config.hidden_sizes,
            action_size=action_size,
            output_scale=config.actor_output_scale,
        )
        self.critic = Critic(hidden_sizes=config.hidden_sizes)

    def init(self, key: jax.Array, hyperparams: TD3Hyperparams | None = None) -> AgentState:
        """Random online networks, targets equal to them (Algorithm 1, steps 1-2).

        ``hyperparams`` defaults to the config's values.
        """
        hp = TD3Hyperparams.from_config(self.config) if hyperparams is None else hyperparams
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((self.observation_size,), jnp.float32)
        act = jnp.zeros((self.action_size,), jnp.float32)
        actor_params = self.actor.init(k_actor, obs)
        critic_params = init_twin_critics(self.critic, k_critic, obs, act)
        return AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=actor_params,
            target_critic_params=critic_params,
            actor_opt_state=OPTIMIZER.init(actor_params).inner_state,
            critic_opt_state=OPTIMIZER.init(critic_params).inner_state,
            critic_updates=jnp.zeros((), jnp.int32),
            actor_updates=jnp.zeros((), jnp.int32),
            hyperparams=hp,
        )

    def act(self, actor_params: Any, obs: jax.Array) -> jax.Array:
        """Deterministic action pi(s)."""
        return self.actor.apply(actor_params, obs)

    def target(self, state: AgentState, batch: Transition, key: jax.Array) -> jax.Array:
        """The clipped double-Q target y for a batch, with target policy smoothing."""
        hp = state.hyperparams
        next_a = smoothed_target_action(
            self.actor.apply(state.target_actor_params, batch.next_obs),
            key,
            hp.target_noise,
            hp.target_noise_clip,
        )
        q = apply_twin_critics(self.critic, state.target_critic_params, batch.next_obs, next_a)
        return clipped_double_q_target(batch.reward, batch.terminated, q[0], q[1], hp.gamma)

    def update(
        self, state: AgentState, batch: Transition, key: jax.Array
    ) -> tuple[AgentState, UpdateInfo]:
        """One critic update; every ``policy_delay``-th also updates actor and targets."""
        cfg = self.config
        hp = state.hyperparams
        y = jax.lax.stop_gradient(self.target(state, batch, key))

        def c_loss(params: Any) -> tuple[jax.Array, jax.Array]:
            q = apply_twin_critics(self.critic, params, batch.obs, batch.action)
            return critic_loss(q, y), jnp.mean(q)

        (closs, q_mean), grads = jax.value_and_grad(c_loss, has_aux=True)(state.critic_params)
        updates, critic_opt_state = adam_update(
            grads, state.critic_opt_state, state.critic_params, hp.critic_lr
        )
        critic_params = optax.apply_updates(state.critic_params, updates)
        critic_updates = state.critic_updates + 1
        state = state.replace(
            critic_params=critic_params,
            critic_opt_state=critic_opt_state,
            critic_updates=critic_updates,
        )

        def delayed(s: AgentState) -> tuple[AgentState, jax.Array]:
            def a_loss(params: Any) -> jax.Array:
                a = self.actor.apply(params, batch.obs)
                q1 = self.critic.apply(
                    jax.tree_util.tree_map(lambda p: p[0], s.critic_params), batch.obs, a
                )
                return actor_loss(q1, a, self.config.actor_action_penalty)

            aloss, agrads = jax.value_and_grad(a_loss)(s.actor_params)
            aupd, actor_opt_state = adam_update(
                agrads, s.actor_opt_state, s.actor_params, hp.actor_lr
            )
            actor_params = optax.apply_updates(s.actor_params, aupd)
            s = s.replace(
                actor_params=actor_params,
                actor_opt_state=actor_opt_state,
                target_actor_params=soft_update(s.target_actor_params, actor_params, hp.tau),
                target_critic_params=soft_update(s.target_critic_params, s.critic_params, hp.tau),
                actor_updates=s.actor_updates + 1,
            )
            return s, aloss

        def skip(s: AgentState) -> tuple[AgentState, jax.Array]:
            return s, jnp.zeros((), jnp.float32)

        do_actor = critic_updates % cfg.policy_delay == 0
        state, aloss = jax.lax.cond(do_actor, delayed, skip, state)
        return state, UpdateInfo(
            critic_loss=closs, actor_loss=aloss, q_mean=q_mean, actor_updated=do_actor
        )
