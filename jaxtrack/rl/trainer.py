"""One TD3 agent (docs/RL.md): :func:`make_train` and its :class:`Trainer`.

``make_train(config, env)`` returns a :class:`Trainer` (PureJaxRL style). Called on a key
it is the pure ``train(key) -> TrainState`` of :meth:`jaxtrack.rl.loop.Loop.run`, which
writes nothing, so ``jax.jit(jax.vmap(make_train(config, env)))(keys)`` trains one agent
per key. :meth:`Trainer.train` is the same run driven chunk by chunk from Python by the
run-directory layer (:func:`jaxtrack.rl.rundir.drive`: progress bar, ``metrics.csv``,
orbax checkpoints, exact resume). There the ``num_envs`` environments are data-parallel
over the local devices (docs/RL.md, "Several devices").
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams
from jaxtrack.rl.loop import ChunkMetrics, Loop, TrainState
from jaxtrack.rl.rundir import AgentValues, RunSpec, check_run_dir, drive
from jaxtrack.seeds import MAX_SEED, is_int_seed, seed_key

ENV_AXIS = "envs"
"""Name of the mesh axis over which the ``num_envs`` environments are split."""


def env_devices(num_envs: int, devices: Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices over which ``num_envs`` environments are split (docs/RL.md, "Several
    devices").

    Default: all local devices if their count divides ``num_envs``, else the first local
    device alone (e.g. the default ``num_envs=1``). Devices given explicitly must divide
    ``num_envs``; otherwise ``ValueError``.
    """
    if devices is None:
        local = jax.local_devices()
        return local if num_envs % len(local) == 0 else local[:1]
    devices = list(devices)
    if not devices:
        raise ValueError("devices must name at least one device.")
    if num_envs % len(devices):
        raise ValueError(
            f"{num_envs} environments cannot be split evenly over {len(devices)} devices; "
            f"use a num_envs that is a multiple of {len(devices)} or pass devices= with a "
            "count that divides it."
        )
    return devices


def state_shardings(template: TrainState, mesh: Mesh) -> TrainState:
    """Where each leaf of a :class:`TrainState` lives: the batched environments' leaves
    (``state.env``, leading axis ``num_envs``) split over ``mesh``'s ``"envs"`` axis,
    everything else (networks, optimisers, buffer, keys, counters) replicated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(ENV_AXIS))
    out = jax.tree_util.tree_map(lambda _: replicated, template)
    return out.replace(env=jax.tree_util.tree_map(lambda _: split, template.env))


def as_key(key: Any) -> Any:
    """``key`` unless it is an integer seed (then its key, :func:`jaxtrack.seeds.seed_key`)
    or neither a key nor an array (then one sentence)."""
    if is_int_seed(key):
        return seed_key(key, "key")
    if not isinstance(key, jax.Array | np.ndarray):
        raise ValueError(
            f"key must be an integer seed from 0 to {MAX_SEED} or a key from "
            f"jax.random.key, got {type(key).__name__}."
        )
    return key


class Trainer:
    """TD3 on a protocol environment; build it with :func:`make_train`.

    In :meth:`train`, the ``num_envs`` environments (acting and stepping) are split over
    ``devices`` (default: see :func:`env_devices`); the networks, optimisers and replay
    buffer are replicated, so every device does the same updates (docs/RL.md, "Several
    devices"). ``self.shardings`` is where :meth:`init` puts each leaf of the state, and
    where ``run_chunk`` expects and leaves it. ``self.loop`` holds the pure functions.
    """

    num_agents = 1

    def __init__(
        self, config: TD3Config, env: Any, devices: Sequence[jax.Device] | None = None
    ) -> None:
        self.loop = Loop(config, env)
        self.config = config
        self.env = env
        self.batched = self.loop.batched
        self.env_is_pytree = self.loop.env_is_pytree
        self.td3 = self.loop.td3
        self._init = self.loop.init
        self._run_chunk = self.loop.run_chunk
        self.devices = env_devices(config.num_envs, devices)
        self.mesh = Mesh(np.array(self.devices), (ENV_AXIS,))
        self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self.shardings = state_shardings(jax.eval_shape(self._init, jax.random.key(0)), self.mesh)
        out = (self.shardings, self._replicated)
        self._init_jit = jax.jit(self._init, out_shardings=self.shardings)
        self.run_chunk = jax.jit(self._run_chunk, in_shardings=(self.shardings,), out_shardings=out)
        self.run_chunk_donated = jax.jit(
            self._run_chunk, in_shardings=(self.shardings,), out_shardings=out, donate_argnums=0
        )
        self._run = jax.jit(lambda key: self.loop.run(key)[0])

    def init(
        self,
        key: jax.Array | int,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
    ) -> TrainState:
        """A fresh state, placed on ``self.shardings`` (jitted :meth:`Loop.init`).

        ``key``: a JAX key (typed or raw) or an integer seed from 0 to 2^32 - 1 (the rule
        of ``simulate`` and ``evaluate.py --seed``, :func:`jaxtrack.seeds.seed_key`)."""
        key = as_key(key)
        # arguments that live elsewhere (e.g. one agent's env_model from a ManyTrainer)
        # are copied to this trainer's devices first
        args = jax.device_put((key, hyperparams, env_model), self._replicated)
        return self._init_jit(*args)

    def place(self, state: TrainState) -> TrainState:
        """``state`` (e.g. restored host arrays) put where ``run_chunk`` expects it."""
        return jax.device_put(state, self.shardings)

    # -- the Engine of jaxtrack.rl.rundir.drive (one agent) ---------------------------
    def split(self, state: TrainState) -> list[TrainState]:
        """``[state]``: one agent."""
        return [state]

    def join(self, states: Sequence[TrainState]) -> TrainState:
        """The one agent's state, placed."""
        return self.place(states[0])

    def agent_metrics(self, metrics: ChunkMetrics) -> list[ChunkMetrics]:
        """``[metrics]``: one agent."""
        return [metrics]

    def train(
        self,
        key: jax.Array | int,
        *,
        run_dir: str | os.PathLike | None = None,
        resume: bool = False,
        progress: bool = True,
        callback: Callable[[TrainState, dict[str, float]], bool | None] | None = None,
        extra_metrics: Callable[[TrainState, dict[str, float]], dict[str, float]] | None = None,
        extra_fields: Sequence[str] = (),
        values: AgentValues | None = None,
    ) -> TrainState:
        """Run all ``config.num_chunks`` chunks and return the final :class:`TrainState`.

        ``key`` as for :meth:`init` (a JAX key or an integer seed from 0 to 2^32 - 1).

        ``values`` (:class:`AgentValues`: hyper-parameters and, for a pytree environment,
        the environment) replace the config's values and the trainer's environment
        without compiling again (docs/RL.md, "Many agents").

        With ``run_dir``: writes ``config.json``, a ``metrics.csv`` row per chunk and a
        checkpoint every ``checkpoint_every`` chunks (and after the last). ``resume=True``
        restores the newest valid checkpoint there (all of the state, so the run continues
        bit for bit) or starts afresh if there is none; without it an existing run in
        ``run_dir`` is an error, and so is a ``run_dir`` that is a file (refused before
        anything is compiled). ``callback(state, row)`` runs after every chunk; if it
        returns True, training stops early (``state`` is valid only during the call: its
        buffers are donated to the next chunk). ``extra_metrics(state, row)`` runs before
        the row is written and returns more columns for it (names in ``extra_fields``,
        appended to ``metrics.csv``'s columns; a chunk may leave them out, e.g. a validation
        every few chunks) and for the progress bar.
        """
        values = AgentValues() if values is None else values
        cfg = self.config
        if values.hyperparams is not None:  # validated; checkpoints record the values used
            cfg = values.hyperparams.agent_config(cfg)
        if run_dir is not None:  # before any compilation
            check_run_dir(run_dir)
        state = self.init(key, values.hyperparams, values.env)
        spec = RunSpec(
            run_dir=run_dir,
            resume=resume,
            progress=progress,
            extra_metrics=None
            if extra_metrics is None
            else lambda i, s, row: extra_metrics(s, row),
            extra_fields=extra_fields,
            callback=None if callback is None else lambda s, rows: callback(s, rows[0]),
        )
        return drive(self, state, [cfg], spec)

    def __call__(self, key: jax.Array | int) -> TrainState:
        """PureJaxRL's ``train(key)``: the whole run as one pure, jitted program
        (:meth:`Loop.run`; no files, no progress), so it can be vmapped over keys."""
        return self._run(as_key(key))


def make_train(config: TD3Config, env: Any, devices: Sequence[jax.Device] | None = None) -> Trainer:
    """PureJaxRL-style entry point: ``make_train(config, env)(key) -> TrainState``.

    ``devices`` split the environments in :meth:`Trainer.train` (default: all local
    devices if their count divides ``num_envs``, else one; docs/RL.md, "Several devices").
    """
    return Trainer(config, env, devices)
