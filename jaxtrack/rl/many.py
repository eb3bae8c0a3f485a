"""Many independent TD3 agents in one jitted program (docs/RL.md, "Many agents").

``make_train_many(config, env, num_agents)`` returns a :class:`ManyTrainer`: the chunk of
:class:`~jaxtrack.rl.train.Trainer` under ``vmap`` over a batch of
:class:`~jaxtrack.rl.train.TrainState` s, one per agent, which differ in their seeds, their
hyper-parameter leaves (:class:`~jaxtrack.rl.hyperparams.TD3Hyperparams`) and, for a pytree
environment, its leaves (e.g. reward weights). The step and update counters and the replay
buffer's fill count are the same for every agent (one schedule), so they are kept once,
unbatched: the warm-up and ``policy_delay`` branches then stay real branches instead of
both being computed for every agent. The agent axis is sharded over devices.
``batching="loop"`` instead runs the single chunk for each agent in turn (``lax.map``), in
the same one program, bitwise each agent's single run.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtrack.checks import positive_int
from jaxtrack.rl.checkpoint import Checkpointer
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, check_batch, hyperparams_batch
from jaxtrack.rl.td3 import AgentState
from jaxtrack.rl.train import (
    METRIC_FIELDS,
    Trainer,
    TrainState,
    _append_metrics,
    _rewrite_metrics,
    check_resumed_env,
    metrics_row,
    progress_bar,
)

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
        template = jax.eval_shape(self.trainer._init, jax.random.key(0))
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
        batched_init = jax.vmap(self.trainer._init, in_axes=(0, 0, 0), out_axes=self.axes)
        self._init = jax.jit(batched_init, out_shardings=self.shardings)
        batched_chunk = (
            jax.vmap(self.trainer._run_chunk, in_axes=(self.axes,), out_axes=(self.axes, 0))
            if batching == "vmap"
            else self._chunk_loop
        )
        self.run_chunk = jax.jit(
            batched_chunk, in_shardings=(self.shardings,), out_shardings=(self.shardings, per_agent)
        )
        self._run_chunk_donating = jax.jit(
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
        out, metrics = jax.lax.map(self.trainer._run_chunk, full)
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

    # -- the Python driver ------------------------------------------------------------
    def train(
        self,
        keys: jax.Array,
        hyperparams: TD3Hyperparams | None = None,
        envs: Any = None,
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

        With ``run_dir``, agent ``i`` writes ``<run_dir>/<agent_dirs[i]>/`` (default
        ``agent-<i>``) as one :meth:`Trainer.train` run does (``config.json`` with its own
        values, ``env.json`` for a pytree environment, ``metrics.csv``, checkpoints of its
        own state), so each can also be loaded or resumed alone. ``resume=True`` restores
        the newest checkpoint that all agents hold (later ones, left by a kill between two
        agents' saves, are deleted: the run writes them again, bit for bit).
        ``extra_metrics(i, agent, row)`` runs for each agent before its row is written,
        with agent ``i``'s networks and optimiser states (not its buffer), and returns more
        columns (names in ``extra_fields``), as in :meth:`Trainer.train`.
        """
        cfg = self.config
        fields = METRIC_FIELDS + tuple(extra_fields)
        names = [f"agent-{i}" for i in range(self.num_agents)] if agent_dirs is None else agent_dirs
        if len(names) != self.num_agents or len(set(names)) != self.num_agents:
            raise ValueError(
                f"agent_dirs must hold {self.num_agents} distinct names, got {list(names)!r}."
            )
        hp = hyperparams_batch(cfg, self.num_agents) if hyperparams is None else hyperparams
        state = self.init(keys, hp, envs)
        start_chunk = 0
        wall_offset = 0.0
        ckpts: list[Checkpointer] = []
        paths: list[Path] = []
        try:
            if run_dir is not None:
                start_chunk, state, wall_offset, paths = self._open_run(
                    Path(run_dir), names, state, hp, resume, ckpts, fields
                )
            per_agent = cfg.steps_per_chunk * cfg.num_envs
            bar = progress_bar(
                cfg, self.num_agents, start_chunk, progress, run_dir if resume else None
            )
            t0 = time.perf_counter()
            try:
                for chunk in range(start_chunk, cfg.num_chunks):
                    t_chunk = time.perf_counter()
                    state, m = self._run_chunk_donating(state)
                    m = jax.device_get(m)
                    now = time.perf_counter()
                    rows = [
                        metrics_row(
                            cfg,
                            chunk + 1,
                            jax.tree_util.tree_map(lambda x, i=i: x[i], m),
                            wall_offset + now - t0,
                            now - t_chunk,
                        )
                        for i in range(self.num_agents)
                    ]
                    if extra_metrics is not None:
                        for i, row in enumerate(rows):
                            agent = jax.tree_util.tree_map(
                                lambda ax, x, i=i: x if ax is None else x[i],
                                self.axes.agent,
                                state.agent,
                                is_leaf=_is_none,
                            )
                            row.update(extra_metrics(i, agent, row))
                    for path, row in zip(paths, rows, strict=False):  # no paths: no run_dir
                        _append_metrics(path / "metrics.csv", row, fields)
                    last = chunk + 1 == cfg.num_chunks
                    if ckpts and ((chunk + 1) % cfg.checkpoint_every == 0 or last):
                        for i, ckpt in enumerate(ckpts):
                            ckpt.save(chunk + 1, self.agent_state(state, i))
                    if chunk == start_chunk:
                        bar.set_description("training", refresh=False)
                    bar.update(per_agent * self.num_agents)
                    returns = np.array([r["mean_episode_return"] for r in rows])
                    if not np.all(np.isnan(returns)):
                        bar.set_postfix(best_ret=f"{np.nanmax(returns):.1f}")
            finally:
                bar.close()
        finally:
            for ckpt in ckpts:
                ckpt.close()
        return state

    def _open_run(
        self,
        run: Path,
        names: Sequence[str],
        state: TrainState,
        hp: TD3Hyperparams,
        resume: bool,
        ckpts: list[Checkpointer],
        fields: Sequence[str],
    ) -> tuple[int, TrainState, float, list[Path]]:
        """Prepare the agents' directories; opens their checkpointers into ``ckpts``
        (the caller closes them, also when this raises)."""
        paths = [run / name for name in names]
        for path in paths:
            if ((path / "checkpoints").exists() or (path / "metrics.csv").exists()) and not resume:
                raise FileExistsError(
                    f"{path} already holds a training run; pass resume=True to continue it "
                    "or choose a new run directory."
                )
        configs = [hp.agent_config(self.config, i) for i in range(self.num_agents)]
        for path, config in zip(paths, configs, strict=True):
            path.mkdir(parents=True, exist_ok=True)
            ckpts.append(Checkpointer(path, config))
        fresh = [self.agent_state(state, i) for i in range(self.num_agents)]
        start_chunk = 0
        if resume:
            restored = [c.restore_latest(f) for c, f in zip(ckpts, fresh, strict=True)]
            steps = [0 if r is None else r[0] for r in restored]
            start_chunk = min(steps)
            states = []
            for i, (ckpt, r) in enumerate(zip(ckpts, restored, strict=True)):
                if r is not None and r[0] > start_chunk:
                    ckpt.discard_after(start_chunk)
                    r = ckpt.restore_latest(fresh[i], at_most=start_chunk) if start_chunk else None
                if r is not None and r[0] != start_chunk:
                    raise ValueError(
                        f"{paths[i]} has no checkpoint at chunk {start_chunk}, the newest that "
                        "every agent holds; resume the agents separately or start a new run."
                    )
                if r is None:
                    states.append(fresh[i])
                else:
                    check_resumed_env(fresh[i].env_model, r[1].env_model, paths[i])
                    states.append(r[1])
            if start_chunk:
                state = jax.device_put(self.stack(states), self.shardings)
        wall = [_rewrite_metrics(path / "metrics.csv", start_chunk, fields) for path in paths]
        for i, (path, config) in enumerate(zip(paths, configs, strict=True)):
            (path / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
            env_model = fresh[i].env_model
            if env_model is not None:
                leaves = jax.tree_util.tree_leaves_with_path(env_model)
                values = {jax.tree_util.keystr(k): np.asarray(v).tolist() for k, v in leaves}
                (path / "env.json").write_text(json.dumps(values, indent=2) + "\n")
        return start_chunk, state, max(wall), paths

    def __call__(
        self, keys: jax.Array, hyperparams: TD3Hyperparams | None = None, envs: Any = None
    ) -> TrainState:
        """``train(keys, hyperparams, envs)`` without a run directory."""
        return self.train(keys, hyperparams, envs, progress=False)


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
