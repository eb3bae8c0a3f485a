"""The pure TD3 loop (Algorithm 1; docs/RL.md): the state, one chunk, a whole run.

:class:`Loop` knows no devices and writes no files. ``init(key)`` builds a
:class:`TrainState`; ``run_chunk(state)`` is one ``lax.scan`` over ``steps_per_chunk``
agent steps (each acting in ``num_envs`` environments, storing the transitions and doing
``updates_per_step`` TD3 updates); ``run(key)`` is the whole schedule of
``config.num_chunks`` chunks in one more ``lax.scan`` (PureJaxRL's ``train``), so
``jax.jit(jax.vmap(loop.run))(keys)`` trains one agent per key.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.rl.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, as_leaves
from jaxtrack.rl.protocol import check_environment
from jaxtrack.rl.td3 import TD3, AgentState, exploration_std
from jaxtrack.rl.wrappers import BatchedAutoReset, BatchState, as_raw_key


@struct.dataclass
class TrainState:
    """Everything a run needs to continue exactly: networks, optimisers, buffer, keys, counters.

    ``env_model`` is the environment itself when it is a pytree (its leaves, e.g. reward
    weights, are then per-agent parameters; docs/RL.md, "Environment protocol"), else None.
    """

    agent: AgentState
    buffer: BufferState
    env: BatchState
    key: jax.Array  # raw uint32[2]
    env_steps: jax.Array  # int32: transitions collected
    chunk: jax.Array  # int32: chunks completed
    env_model: Any = None

    @property
    def actor_params(self) -> Any:
        """Parameters of the (online) actor."""
        return self.agent.actor_params


@struct.dataclass
class ChunkMetrics:
    """Aggregates over one chunk (NaN where nothing happened, e.g. no episode ended)."""

    env_steps: jax.Array
    updates: jax.Array
    mean_episode_return: jax.Array
    episodes: jax.Array
    critic_loss: jax.Array
    actor_loss: jax.Array
    mean_q: jax.Array


def _safe_mean(total: jax.Array, count: jax.Array) -> jax.Array:
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


def is_pytree(env: Any) -> bool:
    """True if ``env`` is a registered pytree (e.g. a ``flax.struct.PyTreeNode``)."""
    return not jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(env))


class Loop:
    """The pure functions of one TD3 agent's training on a protocol environment."""

    def __init__(self, config: TD3Config, env: Any) -> None:
        if not isinstance(config, TD3Config):
            raise TypeError(f"config must be a TD3Config, got {type(config).__name__}.")
        check_environment(env)
        self.config = config
        self.env = env
        self.batched = BatchedAutoReset(env, config.num_envs)
        self.env_is_pytree = is_pytree(env)
        self.td3 = TD3(config, env.observation_size, env.action_size)

    def batched_env(self, env_model: Any) -> BatchedAutoReset:
        """The batched environment of a state: its own ``env_model`` if it carries one."""
        return (
            self.batched
            if env_model is None
            else BatchedAutoReset(env_model, self.batched.num_envs)
        )

    def init(
        self,
        key: jax.Array,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
    ) -> TrainState:
        """A fresh state; ``hyperparams`` and (for a pytree environment) ``env_model``
        default to the config's values and the loop's environment."""
        key = as_raw_key(key)
        if self.env_is_pytree:
            env_model = as_leaves(self.env if env_model is None else env_model)
        elif env_model is not None:
            raise ValueError(
                f"env_model was given, but {type(self.env).__name__} is not a pytree, so it "
                'has no parameters to vary (docs/RL.md, "Environment protocol").'
            )
        k_agent, k_env, k_loop = jax.random.split(key, 3)
        obs_size, act_size = self.env.observation_size, self.env.action_size
        example = Transition(
            obs=jnp.zeros((obs_size,), jnp.float32),
            action=jnp.zeros((act_size,), jnp.float32),
            reward=jnp.zeros((), jnp.float32),
            next_obs=jnp.zeros((obs_size,), jnp.float32),
            terminated=jnp.zeros((), jnp.float32),
        )
        return TrainState(
            agent=self.td3.init(k_agent, None if hyperparams is None else as_leaves(hyperparams)),
            buffer=buffer_init(example, self.config.buffer_size),
            env=self.batched_env(env_model).reset(k_env),
            key=k_loop,
            env_steps=jnp.zeros((), jnp.int32),
            chunk=jnp.zeros((), jnp.int32),
            env_model=env_model,
        )

    def agent_step(
        self, train_state: TrainState, _: Any
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        """One agent step in every environment, its transitions stored, its updates done."""
        cfg = self.config
        key, k_rand, k_noise, k_upd = jax.random.split(train_state.key, 4)
        obs = train_state.env.obs
        shape = (cfg.num_envs, self.env.action_size)
        # Algorithm 1, step 7: a = pi(s) + eps, after a warm-up of uniform random actions.
        std = exploration_std(train_state.env_steps, cfg, train_state.agent.hyperparams)
        noisy = self.td3.act(train_state.agent.actor_params, obs) + std * jax.random.normal(
            k_noise, shape
        )
        random = jax.random.uniform(k_rand, shape, jnp.float32, -1.0, 1.0)
        action = jnp.where(
            train_state.env_steps < cfg.learning_starts, random, jnp.clip(noisy, -1, 1)
        )
        # Steps 8-9: execute, store (s, a, r, s', terminated); s' is the true final obs.
        env_state, res = self.batched_env(train_state.env_model).step(train_state.env, action)
        buffer = buffer_add(
            train_state.buffer,
            Transition(
                obs=obs,
                action=action,
                reward=res.reward,
                next_obs=res.next_obs,
                terminated=res.terminated,
            ),
        )
        env_steps = train_state.env_steps + cfg.num_envs
        can_learn = (env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)

        def learn(agent: AgentState) -> tuple[AgentState, jax.Array]:
            def one(agent: AgentState, k: jax.Array) -> tuple[AgentState, jax.Array]:
                k_batch, k_target = jax.random.split(k)
                batch = buffer_sample(buffer, k_batch, cfg.batch_size)
                agent, info = self.td3.update(agent, batch, k_target)
                stats = jnp.stack(
                    [
                        info.critic_loss,
                        jnp.where(info.actor_updated, info.actor_loss, 0.0),
                        info.actor_updated.astype(jnp.float32),
                        info.q_mean,
                    ]
                )
                return agent, stats

            agent, stats = jax.lax.scan(one, agent, jax.random.split(k_upd, cfg.updates_per_step))
            # sums over the updates: critic loss, actor loss, actor updates, mean Q, updates
            totals = jnp.sum(stats, axis=0)
            return agent, jnp.concatenate([totals, jnp.array([cfg.updates_per_step], jnp.float32)])

        def no_learning(agent: AgentState) -> tuple[AgentState, jax.Array]:
            return agent, jnp.zeros((5,), jnp.float32)

        agent, learn_stats = jax.lax.cond(can_learn, learn, no_learning, train_state.agent)
        done = res.done
        step_stats = {
            "return_sum": jnp.sum(done * res.episode_return),
            "episodes": jnp.sum(done),
            "critic_loss_sum": learn_stats[0],
            "actor_loss_sum": learn_stats[1],
            "actor_updates": learn_stats[2],
            "q_sum": learn_stats[3],
            "updates": learn_stats[4],
        }
        train_state = train_state.replace(
            agent=agent, buffer=buffer, env=env_state, key=key, env_steps=env_steps
        )
        return train_state, step_stats

    def run_chunk(self, train_state: TrainState) -> tuple[TrainState, ChunkMetrics]:
        """``steps_per_chunk`` agent steps (one ``lax.scan``) and their aggregates."""
        train_state, stats = jax.lax.scan(
            self.agent_step, train_state, None, length=self.config.steps_per_chunk
        )
        s = jax.tree_util.tree_map(jnp.sum, stats)
        metrics = ChunkMetrics(
            env_steps=train_state.env_steps,
            updates=train_state.agent.critic_updates,
            mean_episode_return=_safe_mean(s["return_sum"], s["episodes"]),
            episodes=s["episodes"],
            critic_loss=_safe_mean(s["critic_loss_sum"], s["updates"]),
            actor_loss=_safe_mean(s["actor_loss_sum"], s["actor_updates"]),
            mean_q=_safe_mean(s["q_sum"], s["updates"]),
        )
        return train_state.replace(chunk=train_state.chunk + 1), metrics

    def run(
        self,
        key: jax.Array,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
    ) -> tuple[TrainState, ChunkMetrics]:
        """The whole run from ``init(key, ...)``: the final state and every chunk's metrics
        (leading axis ``num_chunks``). Pure, so it can be jitted and vmapped over keys."""

        def chunk(train_state: TrainState, _: Any) -> tuple[TrainState, ChunkMetrics]:
            return self.run_chunk(train_state)

        start = self.init(key, hyperparams, env_model)
        return jax.lax.scan(chunk, start, None, length=self.config.num_chunks)
