"""The run-directory layer around the pure loop: one driver for K >= 1 agents.

:func:`drive` runs the chunks of a :class:`Engine` (one :class:`~jaxtrack.rl.trainer.Trainer`,
K = 1, or a :class:`~jaxtrack.rl.many.ManyTrainer`) from Python, and around each chunk
writes what :class:`RunSpec` asks for: ``config.json``, a ``metrics.csv`` row and orbax
checkpoints per agent, the progress bar; it resumes a run exactly (docs/RL.md,
"Checkpoints and exact resume"). Without a run directory nothing is written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import jax
import numpy as np

from jaxtrack.paths import first_existing
from jaxtrack.rl.checkpoint import Checkpointer
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams
from jaxtrack.rl.loop import ChunkMetrics, TrainState
from jaxtrack.rl.metrics import METRIC_FIELDS, append_metrics, metrics_row, rewrite_metrics
from jaxtrack.rl.progress import progress_bar, show_rows


@dataclasses.dataclass(frozen=True)
class AgentValues:
    """What agents vary without compiling again (docs/RL.md, "Many agents").

    For one agent (``Trainer.train``): its :class:`TD3Hyperparams` (scalars) and, for a
    pytree environment, its environment. For K agents (``ManyTrainer.train``): the
    hyper-parameters with a leading agent axis (:func:`~jaxtrack.rl.hyperparams_batch`)
    and a list of K environments or their leaves stacked. None: the config's values and
    the trainer's environment.
    """

    hyperparams: TD3Hyperparams | None = None
    env: Any = None


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What :func:`drive` writes and calls around the chunks.

    ``run_dir`` None writes nothing. ``agent_dirs`` names each agent's subdirectory of
    ``run_dir`` (with an ``env.json`` of its environment's leaves for a pytree
    environment); None for one agent writing ``run_dir`` itself. ``extra_metrics(i,
    state, row)`` returns more columns (names in ``extra_fields``) for agent ``i``'s row;
    ``callback(state, rows)`` runs after every chunk and stops training if it returns True.
    """

    run_dir: str | os.PathLike | None = None
    resume: bool = False
    progress: bool = True
    agent_dirs: Sequence[str] | None = None
    extra_metrics: Callable[[int, Any, dict[str, float]], dict[str, float]] | None = None
    extra_fields: Sequence[str] = ()
    callback: Callable[[Any, list[dict[str, float]]], bool | None] | None = None


class Engine(Protocol):
    """What :func:`drive` needs of a trainer of ``num_agents`` agents."""

    config: TD3Config
    num_agents: int

    def run_chunk_donated(self, state: Any) -> tuple[Any, ChunkMetrics]:
        """One chunk of every agent; ``state``'s buffers are donated."""
        ...

    def split(self, state: Any) -> list[TrainState]:
        """Each agent's own :class:`TrainState` (what its checkpoints hold)."""
        ...

    def join(self, states: Sequence[TrainState]) -> Any:
        """Inverse of :meth:`split`, placed where :meth:`run_chunk_donated` expects it."""
        ...

    def agent_metrics(self, metrics: ChunkMetrics) -> list[ChunkMetrics]:
        """Each agent's metrics of one chunk (host arrays)."""
        ...


def check_run_dir(run_dir: Any) -> None:
    """One sentence unless ``run_dir`` is a path whose existing part is a directory (it
    is created if missing)."""
    if not isinstance(run_dir, str | os.PathLike):
        raise ValueError(f"run_dir must be a path to a directory, got {type(run_dir).__name__}.")
    run = Path(run_dir)
    existing = first_existing(run)
    if not existing.is_dir():
        where = "" if existing == run else f" (its parent {existing} is a file)"
        raise ValueError(f"run_dir {run} is a file, not a directory{where}.")


def check_resumed_env(given: Any, stored: Any, run_dir: Path) -> None:
    """Refuse to resume with environment parameters (``env_model`` leaves) other than stored."""
    pairs = zip(jax.tree_util.tree_leaves(given), jax.tree_util.tree_leaves(stored), strict=True)
    if any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in pairs):
        raise ValueError(
            f"{run_dir} was trained with other environment parameters than the environment "
            "given now; resume with the same environment or use a new run directory."
        )


def drive(engine: Engine, state: Any, configs: Sequence[TD3Config], spec: RunSpec) -> Any:
    """Run the chunks left of ``engine.config.num_chunks`` from the fresh ``state`` and
    return the final state; ``configs`` are the agents' own configs (their values),
    recorded in their ``config.json`` and checkpoints."""
    cfg = engine.config
    fields = METRIC_FIELDS + tuple(spec.extra_fields)
    start_chunk, wall_offset = 0, 0.0
    ckpts: list[Checkpointer] = []
    paths: list[Path] = []
    try:
        if spec.run_dir is not None:
            run = Path(spec.run_dir)
            paths = [run] if spec.agent_dirs is None else [run / n for n in spec.agent_dirs]
            start_chunk, state, wall_offset = _open_run(engine, paths, configs, state, spec, ckpts)
        resumed = spec.run_dir if spec.resume else None
        bar = progress_bar(cfg, engine.num_agents, start_chunk, spec.progress, resumed)
        t0 = time.perf_counter()
        shown_return = "n/a"  # the newest chunk in which an episode ended
        try:
            for chunk in range(start_chunk, cfg.num_chunks):
                t_chunk = time.perf_counter()
                state, m = engine.run_chunk_donated(state)
                m = jax.device_get(m)  # waits for the chunk: the dispatch returns at once
                now = time.perf_counter()
                wall, chunk_s = wall_offset + now - t0, now - t_chunk
                rows = [
                    metrics_row(cfg, chunk + 1, mi, wall, chunk_s) for mi in engine.agent_metrics(m)
                ]
                extras = [
                    {} if spec.extra_metrics is None else spec.extra_metrics(i, state, row)
                    for i, row in enumerate(rows)
                ]
                for path, row, extra in zip(paths or [None] * len(rows), rows, extras, strict=True):
                    row.update(extra)
                    if path is not None:
                        append_metrics(path / "metrics.csv", row, fields)
                last = chunk + 1 == cfg.num_chunks
                if ckpts and ((chunk + 1) % cfg.checkpoint_every == 0 or last):
                    for ckpt, agent in zip(ckpts, engine.split(state), strict=True):
                        ckpt.save(chunk + 1, agent)
                if chunk == start_chunk:
                    bar.set_description("training", refresh=False)
                bar.update(cfg.steps_per_chunk * cfg.num_envs * engine.num_agents)
                shown_return = show_rows(bar, rows, extras, shown_return)
                if spec.callback is not None and spec.callback(state, rows):
                    break
        finally:
            bar.close()
    finally:
        for ckpt in ckpts:
            ckpt.close()
    return state


def _open_run(
    engine: Engine,
    paths: list[Path],
    configs: Sequence[TD3Config],
    state: Any,
    spec: RunSpec,
    ckpts: list[Checkpointer],
) -> tuple[int, Any, float]:
    """Prepare the agents' directories: ``(start_chunk, state, wall_offset)``. Opens their
    checkpointers into ``ckpts`` (the caller closes them, also when this raises).

    ``resume`` restores the newest checkpoint that all agents hold (later ones, left by a
    kill between two agents' saves, are deleted: the run writes them again, bit for bit)."""
    for path in paths:
        if ((path / "checkpoints").exists() or (path / "metrics.csv").exists()) and not spec.resume:
            raise FileExistsError(
                f"{path} already holds a training run; pass resume=True to continue it "
                "or choose a new run directory."
            )
    for path, config in zip(paths, configs, strict=True):
        path.mkdir(parents=True, exist_ok=True)
        ckpts.append(Checkpointer(path, config))
    fresh = engine.split(state)
    start_chunk = 0
    if spec.resume:
        restored = [c.restore_latest(f) for c, f in zip(ckpts, fresh, strict=True)]
        start_chunk = min(0 if r is None else r[0] for r in restored)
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
                continue
            check_resumed_env(fresh[i].env_model, r[1].env_model, paths[i])
            if int(r[1].chunk) != start_chunk:
                raise ValueError(f"checkpoint step {start_chunk} holds chunk {int(r[1].chunk)}.")
            states.append(r[1])
        if start_chunk:
            state = engine.join(states)
    fields = METRIC_FIELDS + tuple(spec.extra_fields)
    wall = [rewrite_metrics(path / "metrics.csv", start_chunk, fields) for path in paths]
    for path, config, agent in zip(paths, configs, fresh, strict=True):
        (path / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        if spec.agent_dirs is not None and agent.env_model is not None:
            leaves = jax.tree_util.tree_leaves_with_path(agent.env_model)
            values = {jax.tree_util.keystr(k): np.asarray(v).tolist() for k, v in leaves}
            (path / "env.json").write_text(json.dumps(values, indent=2) + "\n")
    return start_chunk, state, max(wall)
