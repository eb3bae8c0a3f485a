"""Many independent TD3 agents in one jitted program (docs/RL.md, "Many agents").

``make_train_many(config, env, num_agents)`` returns a :class:`ManyTrainer`: the chunk of
the pure loop (:meth:`jaxtrack.rl.loop.Loop.run_chunk`) under ``vmap`` over a batch of
:class:`~jaxtrack.rl.loop.TrainState` s, one per agent, which differ in their seeds, their
hyper-parameter leaves (:class:`~jaxtrack.rl.hyperparams.TD3Hyperparams`) and, for a pytree
environment, its leaves (e.g. reward weights). The step and update counters and the replay
buffer's fill count are the same for every agent (one schedule), so they are kept once,
unbatched: the warm-up and ``policy_delay`` branches then stay real branches instead of
both being computed for every agent. The agent axis is sharded over devices.
``batching="loop"`` instead runs the single chunk for each agent in turn (``lax.map``), in
the same one program, bitwise each agent's single run. :meth:`ManyTrainer.train` drives
the chunks through the same run-directory layer as one agent (:func:`jaxtrack.rl.rundir.drive`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtrack.checks import positive_int
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, check_batch, hyperparams_batch
from jaxtrack.rl.loop import ChunkMetrics, TrainState
from jaxtrack.rl.rundir import AgentValues, RunSpec, check_run_dir, drive
from jaxtrack.rl.td3 import AgentState
from jaxtrack.rl.trainer import Trainer

AXIS = "agents"
BATCHING = ("vmap", "loop")
"""How the agents share the program: vectorised, or one after another (docs/RL.md)."""


def agent_axes(state: TrainState) -> TrainState:
    """The ``vmap`` axes of a batch: 0 for per-agent leaves, None for the shared counters."""
    axes = jax.tree_util.tree_map(lambda _: 0, state)
    return axes.replace(
        agent=axes.agent.replace(critic_updates=None, actor_updates=None),
        buffer=axes.buffer.replace(position=None, size=None),
        env_steps=None,
        chunk=None,
    )


def _is_none(x: Any) -> bool:
    return x is None


class ManyTrainer:
    """``num_agents`` TD3 agents trained together; build it with :func:`make_train_many`."""

    def __init__(
        self,
        config: TD3Config,
        env: Any,
        num_agents: int,
        devices: Sequence[jax.Device] | None = None,
        batching: str = "vmap",
    ) -> None:
        num_agents = positive_int(num_agents, "num_agents")
        if batching not in BATCHING:
            raise ValueError(f"batching must be one of {', '.join(BATCHING)}, got {batching!r}.")
        self.trainer = Trainer(config, env)
        self.config = config
        self.env = env
        self.num_agents = num_agents
        self.batching = batching
        if devices is None:
            devices = jax.local_devices()[:1] if batching == "loop" else jax.local_devices()
        self.devices = list(devices)
        if not self.devices:
            raise ValueError("devices must name at least one device.")
        if batching == "loop" and len(self.devices) > 1:
            raise ValueError(
                f"batching='loop' runs the agents one after another on one device, got "
                f"{len(self.devices)} devices; pass one device or use batching='vmap'."
            )
        if num_agents % len(self.devices):
            raise ValueError(
                f"{num_agents} agents cannot be split evenly over {len(self.devices)} "
                f"devices; use a multiple of {len(self.devices)} agents or pass devices= "
                "with a count that divides them."
            )
        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        self.loop = self.trainer.loop
        template = jax.eval_shape(self.loop.init, jax.random.key(0))
        self.axes = agent_axes(template)
        self.shardings = jax.tree_util.tree_map(
            lambda ax: NamedSharding(
                self.mesh, PartitionSpec() if ax is None else PartitionSpec(AXIS)
            ),
            self.axes,
            is_leaf=_is_none,
        )
        if template.env_model is None:  # a plain environment: nothing to place
            self.shardings = self.shardings.replace(env_model=None)
        per_agent = NamedSharding(self.mesh, PartitionSpec(AXIS))
        batched_init = jax.vmap(self.loop.init, in_axes=(0, 0, 0), out_axes=self.axes)
        self._init = jax.jit(batched_init, out_shardings=self.shardings)
        batched_chunk = (
            jax.vmap(self.loop.run_chunk, in_axes=(self.axes,), out_axes=(self.axes, 0))
            if batching == "vmap"
            else self._chunk_loop
        )
        self.run_chunk = jax.jit(
            batched_chunk, in_shardings=(self.shardings,), out_shardings=(self.shardings, per_agent)
        )
        self.run_chunk_donated = jax.jit(
            batched_chunk,
            in_shardings=(self.shardings,),
            out_shardings=(self.shardings, per_agent),
            donate_argnums=0,
        )

    def _chunk_loop(self, state: TrainState) -> tuple[TrainState, Any]:
        """``batching='loop'``: the single chunk for each agent in turn (``lax.map``)."""
        k = self.num_agents
        full = jax.tree_util.tree_map(
            lambda ax, x: (
                x if ax is not None or x is None else jnp.broadcast_to(x, (k, *jnp.shape(x)))
            ),
            self.axes,
            state,
            is_leaf=_is_none,
        )
        out, metrics = jax.lax.map(self.loop.run_chunk, full)
        out = jax.tree_util.tree_map(
            lambda ax, x: x if ax is not None or x is None else x[0],
            self.axes,
            out,
            is_leaf=_is_none,
        )
        return out, metrics

    # -- building a batch -------------------------------------------------------------
    def _env_batch(self, envs: Any) -> Any:
        """The environments' leaves stacked on a leading agent axis (or None)."""
        k = self.num_agents
        if not self.trainer.env_is_pytree:
            if envs is not None:
                raise ValueError(
                    f"envs were given, but {type(self.env).__name__} is not a pytree, so it "
                    'has no parameters to vary (docs/RL.md, "Environment protocol").'
                )
            return None
        if envs is None:
            envs = [self.env] * k
        if isinstance(envs, (list, tuple)):
            if len(envs) != k:
                raise ValueError(
                    f"envs must hold one environment per agent ({k}), got {len(envs)}."
                )
            structures = {jax.tree_util.tree_structure(e) for e in envs}
            if len(structures) != 1 or jax.tree_util.tree_structure(self.env) not in structures:
                raise ValueError(
                    "every environment in envs must differ from env only in its leaves "
                    "(its static fields must be equal)."
                )
            return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *envs)
        for leaf in jax.tree_util.tree_leaves(envs):
            if jnp.shape(leaf)[:1] != (k,):
                raise ValueError(
                    f"a batched envs pytree needs a leading axis of {k} agents on every leaf, "
                    f"got shape {jnp.shape(leaf)}."
                )
        return envs

    def _keys(self, keys: jax.Array) -> jax.Array:
        keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
        if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
            keys = jax.random.key_data(keys)
        if keys.shape != (self.num_agents, 2):
            raise ValueError(
                f"keys must hold one PRNG key per agent ({self.num_agents}), e.g. "
                f"jax.random.split(key, {self.num_agents}); got shape {keys.shape}."
            )
        return keys

    def init(
        self, keys: jax.Array, hyperparams: TD3Hyperparams | None = None, envs: Any = None
    ) -> TrainState:
        """A batch of fresh states: agent ``i`` is ``Trainer.init(keys[i])`` with its values.

        ``hyperparams`` defaults to the config's for every agent (see
        :func:`~jaxtrack.rl.hyperparams.hyperparams_batch`); ``envs`` is a list of one
        environment per agent (pytree environments only) or their leaves stacked.
        """
        hp = hyperparams_batch(self.config, self.num_agents) if hyperparams is None else hyperparams
        check_batch(hp, self.config, self.num_agents)
        env_batch = self._env_batch(envs)
        return self._init(self._keys(keys), hp, env_batch)

    def agent_state(self, state: TrainState, index: int) -> TrainState:
        """Agent ``index`` of a batch, a :class:`TrainState` like one ``Trainer`` run's."""
        return jax.tree_util.tree_map(
            lambda ax, x: x if ax is None else x[index], self.axes, state, is_leaf=_is_none
        )

    def stack(self, states: Sequence[TrainState]) -> TrainState:
        """Inverse of :meth:`agent_state` (shared counters taken from the first agent)."""
        return jax.tree_util.tree_map(
            lambda ax, *xs: (
                xs[0]  # a plain environment's env_model is None
                if xs[0] is None
                else jnp.asarray(xs[0])
                if ax is None
                else jnp.stack([jnp.asarray(x) for x in xs])
            ),
            self.axes,
            *states,
            is_leaf=_is_none,
        )

    # -- the Engine of jaxtrack.rl.rundir.drive (K agents) ----------------------------
    def split(self, state: TrainState) -> list[TrainState]:
        """Each agent's state (:meth:`agent_state`)."""
        return [self.agent_state(state, i) for i in range(self.num_agents)]

    def join(self, states: Sequence[TrainState]) -> TrainState:
        """The agents' states stacked (:meth:`stack`) and placed on ``self.shardings``."""
        return jax.device_put(self.stack(states), self.shardings)

    def agent_metrics(self, metrics: ChunkMetrics) -> list[ChunkMetrics]:
        """Each agent's metrics of one chunk."""
        return [
            jax.tree_util.tree_map(lambda x, i=i: x[i], metrics) for i in range(self.num_agents)
        ]

    def agent_part(self, agent: AgentState, index: int) -> AgentState:
        """Agent ``index``'s networks and optimiser states of a batch (not its buffer)."""
        return jax.tree_util.tree_map(
            lambda ax, x: x if ax is None else x[index], self.axes.agent, agent, is_leaf=_is_none
        )

    def train(
        self,
        keys: jax.Array,
        values: AgentValues | None = None,
        *,
        run_dir: str | os.PathLike | None = None,
        resume: bool = False,
        progress: bool = True,
        agent_dirs: Sequence[str] | None = None,
        extra_metrics: Callable[[int, AgentState, dict[str, float]], dict[str, float]]
        | None = None,
        extra_fields: Sequence[str] = (),
    ) -> TrainState:
        """Run all chunks for every agent and return the final batch of states.

        ``values`` (:class:`AgentValues`): the agents' hyper-parameters and environments,
        as ``init``'s ``hyperparams`` and ``envs``. With ``run_dir``, agent ``i`` writes
        ``<run_dir>/<agent_dirs[i]>/`` (default ``agent-<i>``) as one :meth:`Trainer.train`
        run does (``config.json`` with its own values, ``env.json`` for a pytree
        environment, ``metrics.csv``, checkpoints of its own state), so each can also be
        loaded or resumed alone. ``resume=True`` restores the newest checkpoint that all
        agents hold (later ones, left by a kill between two agents' saves, are deleted: the
        run writes them again, bit for bit). ``extra_metrics(i, agent, row)`` runs for each
        agent before its row is written, with agent ``i``'s networks and optimiser states
        (not its buffer), and returns more columns (names in ``extra_fields``), as in
        :meth:`Trainer.train`.
        """
        values = AgentValues() if values is None else values
        cfg = self.config
        names = [f"agent-{i}" for i in range(self.num_agents)] if agent_dirs is None else agent_dirs
        if len(names) != self.num_agents or len(set(names)) != self.num_agents:
            raise ValueError(
                f"agent_dirs must hold {self.num_agents} distinct names, got {list(names)!r}."
            )
        if run_dir is not None:  # before any compilation
            check_run_dir(run_dir)
        hp = values.hyperparams
        hp = hyperparams_batch(cfg, self.num_agents) if hp is None else hp
        state = self.init(keys, hp, values.env)
        spec = RunSpec(
            run_dir=run_dir,
            resume=resume,
            progress=progress,
            agent_dirs=names,
            extra_metrics=None
            if extra_metrics is None
            else lambda i, s, row: extra_metrics(i, self.agent_part(s.agent, i), row),
            extra_fields=extra_fields,
        )
        configs = [hp.agent_config(cfg, i) for i in range(self.num_agents)]
        return drive(self, state, configs, spec)

    def __call__(
        self, keys: jax.Array, hyperparams: TD3Hyperparams | None = None, envs: Any = None
    ) -> TrainState:
        """``train(keys, hyperparams, envs)`` without a run directory."""
        return self.train(keys, AgentValues(hyperparams, envs), progress=False)


def make_train_many(
    config: TD3Config,
    env: Any,
    num_agents: int,
    devices: Sequence[jax.Device] | None = None,
    batching: str = "vmap",
) -> ManyTrainer:
    """``make_train_many(config, env, K)(keys, hyperparams, envs)``: K agents in one program.

    ``devices`` (default: all local devices) shard the agent axis; their count must divide
    ``num_agents``. ``batching="vmap"`` vectorises the agents (one wide program, the fast
    choice where the hardware has parallelism to spare; equal to the single runs up to
    summation order); ``"loop"`` runs the single chunk for each agent in turn inside the
    same program (``lax.map``, one device; bitwise the single runs).
    """
    return ManyTrainer(config, env, num_agents, devices, batching)
