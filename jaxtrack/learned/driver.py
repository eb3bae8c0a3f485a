"""The training driver: ``train(config)`` behind ``train.py``.

:func:`prepare` checks everything (options, the run directory, a resumable checkpoint)
before anything is written; :func:`run_plan` trains with the TD3 engine of
:mod:`jaxtrack.rl`, validates every few chunks (:mod:`jaxtrack.learned.validation`), compares
the trained policy with the tuned baselines (:func:`jaxtrack.final_comparison.compare_all`) and
writes the run directory (:mod:`jaxtrack.learned.store`). ``--seeds K`` trains K agents in one
program (:func:`jaxtrack.rl.make_train_many`), each into its own run ``seed-<s>/``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import final_comparison
from jaxtrack.evaluation import strict_json
from jaxtrack.learned.config import TrainConfig, check_config
from jaxtrack.learned.policy import make_env, policy_from_params
from jaxtrack.learned.store import (
    CURVE_FILE,
    GROUP_FILE,
    RUN_FILE,
    SUMMARY_FILE,
    check_checkpoint_shapes,
    check_resumable,
    check_run_dir,
    is_empty,
    no_checkpoint,
    read_best,
    read_metrics,
    state_template,
    write_best,
    write_json_atomic,
)
from jaxtrack.learned.validation import VALIDATION_FIELDS, make_validator
from jaxtrack.plotting import plot_learning_curve
from jaxtrack.rl import ManyTrainer, Trainer, make_train, make_train_many


@dataclasses.dataclass
class RunResult:
    """What :func:`train` returns."""

    run_dir: Path
    """The run directory."""
    config: TrainConfig
    """The resolved configuration."""
    actor_params: Any
    """Parameters of the selected actor: the best validation's (docs/HYBRID.md, "Model
    selection"), or the last chunk's where no validation ran."""
    summary: dict
    """The content of summary.json."""

    @property
    def summary_path(self) -> Path:
        return self.run_dir / SUMMARY_FILE


@dataclasses.dataclass
class Plan:
    """A validated run, ready to start (:func:`prepare`); nothing has been written yet.

    ``trainer`` is a :class:`~jaxtrack.rl.Trainer`, or for ``--seeds K`` (K > 1) a
    :class:`~jaxtrack.rl.many.ManyTrainer` of K agents."""

    config: TrainConfig
    run_dir: Path
    trainer: Trainer | ManyTrainer
    validate: Callable[[Any], dict[str, float]]

    @property
    def single(self) -> Trainer:
        """The one-agent trainer (each agent's, for a group)."""
        return self.trainer.trainer if isinstance(self.trainer, ManyTrainer) else self.trainer


def prepare(config: TrainConfig) -> Plan:
    """Every check of :func:`train` before anything is written or deleted.

    Raises ``ValueError`` (one sentence) for a bad option, an occupied ``--out`` without
    ``--resume``/``--overwrite``, a ``--resume`` with nothing to resume (no checkpoint,
    or every one damaged) or with a damaged ``metrics.csv`` (:func:`check_resumable`,
    before any JAX work), a checkpoint that does not fit the run's structure, or
    ``--seeds`` that the devices do not divide.
    """
    td3 = check_config(config)
    run = check_run_dir(config)
    if config.resume:  # checks of files only, before the JAX setup below
        for agent in config.agent_configs():
            if config.seeds == 1 or (agent.run_dir / "checkpoints").is_dir():
                check_resumable(agent.run_dir)
    env = make_env(config)
    if config.seeds == 1:
        trainer: Trainer | ManyTrainer = make_train(td3, env)
        if config.resume:
            check_checkpoint_shapes(run, trainer, config.seed, config.controller)
    else:
        devices = jax.local_device_count()
        if config.batching == "vmap" and config.seeds % devices:
            raise ValueError(
                f"--seeds {config.seeds} cannot be split evenly over the {devices} local "
                f"devices (the agents are sharded over them); use a multiple of {devices} "
                "or --batching loop."
            )
        trainer = make_train_many(td3, env, config.seeds, batching=config.batching)
        if config.resume:  # agents without a checkpoint yet start afresh with the others
            agents = [a for a in config.agent_configs() if (a.run_dir / "checkpoints").is_dir()]
            if not agents:
                raise ValueError(no_checkpoint(run) + ".")
            for a in agents:
                check_checkpoint_shapes(a.run_dir, trainer.trainer, a.seed, a.controller)
    return Plan(config, run, trainer, make_validator(config))


def train(
    config: TrainConfig, *, log: Callable[[str], None] = print
) -> RunResult | list[RunResult]:
    """Train ``config.controller``, write the run directory, compare with the baselines.

    Everything is checked first (:func:`prepare`); ``--overwrite`` deletes the old run
    only after that. ``log`` prints the comparison table and where the run is. With
    ``seeds > 1`` it returns one :class:`RunResult` per agent.
    """
    return run_plan(prepare(config), log=log)


def run_plan(plan: Plan, *, log: Callable[[str], None] = print) -> RunResult | list[RunResult]:
    """Run a :class:`Plan` (see :func:`train`)."""
    config, run = plan.config, plan.run_dir
    agents = config.agent_configs()
    if config.overwrite and not is_empty(run):
        trash = run.with_name(f".{run.name}.replaced-{os.getpid()}")
        os.replace(run, trash)
        shutil.rmtree(trash)
    run.mkdir(parents=True, exist_ok=True)
    if not config.resume:
        if config.seeds > 1:
            write_json_atomic(run / GROUP_FILE, config.to_dict())
        for agent in agents:
            agent.run_dir.mkdir(exist_ok=True)
            write_json_atomic(agent.run_dir / RUN_FILE, agent.to_dict())

    timings = {"validation_s": 0.0, "validations": 0}
    last_chunk = plan.single.config.num_chunks
    # the structure's zero action (its fixed-gain controller), the start the agent must beat
    shapes = state_template(plan.single, 0).agent.actor_params
    zero_actor = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    def status(message: str) -> None:  # what it is doing while nothing else shows; stderr
        print(message, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    status(
        f"validating the zero action ({config.controller}'s fixed gains, the start the agent "
        f"must beat) on {config.validation_references} references x "
        f"{config.validation_duration:g} s (this compiles the validation rollout)..."
    )
    zero_action = plan.validate(zero_actor)
    status(
        f"zero action: validation RMSE {1000 * zero_action['val_rmse']:.2f} mm "
        f"({time.perf_counter() - t0:.0f} s); training "
        + ("1 agent" if config.seeds == 1 else f"{config.seeds} agents")
        + ", the first chunk compiles the training program"
    )

    first_chunk: list[int] = []
    # model selection: each agent's best validation RMSE so far (a resumed run's from its
    # file), whose actor is the run's selected model (store.BEST_FILE)
    best_rmse = {}
    for agent in agents:
        record = read_best(agent.run_dir) if config.resume else None
        best_rmse[agent.run_dir] = math.inf if record is None else record["val_rmse"]

    def extra(agent_dir: Path, actor_params: Any, row: dict[str, float]) -> dict[str, float]:
        chunk = int(row["chunk"])
        if not first_chunk:
            first_chunk.append(chunk)
        if chunk % config.validate_every and chunk != last_chunk:
            return {}
        t0 = time.perf_counter()
        actor = jax.tree_util.tree_map(jnp.copy, actor_params)
        out = plan.validate(actor)
        if out["val_rmse"] < best_rmse[agent_dir]:
            best_rmse[agent_dir] = out["val_rmse"]
            write_best(agent_dir, jax.device_get(actor), chunk, out["val_rmse"])
        timings["validation_s"] += time.perf_counter() - t0
        timings["validations"] += 1
        return out

    started = time.perf_counter()
    if isinstance(plan.trainer, ManyTrainer):
        state = plan.trainer.train(
            jnp.stack([jax.random.key_data(jax.random.key(a.seed)) for a in agents]),
            run_dir=run,
            resume=config.resume,
            progress=config.progress,
            agent_dirs=[a.run_dir.name for a in agents],
            extra_metrics=lambda i, agent, row: extra(agents[i].run_dir, agent.actor_params, row),
            extra_fields=VALIDATION_FIELDS,
        )
        actors = [
            jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i]), state.actor_params)
            for i in range(config.seeds)
        ]
    else:
        state = plan.trainer.train(
            jax.random.key(config.seed),
            run_dir=run,
            resume=config.resume,
            progress=config.progress,
            extra_metrics=lambda st, row: extra(agents[0].run_dir, st.actor_params, row),
            extra_fields=VALIDATION_FIELDS,
        )
        actors = [jax.tree_util.tree_map(jnp.asarray, state.actor_params)]
    train_wall = time.perf_counter() - started
    last_actors = actors
    template = state_template(plan.single, 0).agent.actor_params
    selected = [read_best(a.run_dir, template) for a in agents]  # None: never validated
    actors = [
        actor if record is None else jax.tree_util.tree_map(jnp.asarray, record["actor"])
        for actor, record in zip(last_actors, selected, strict=True)
    ]

    names = [f"{a.controller}-seed{a.seed}" if config.seeds > 1 else a.controller for a in agents]
    comparisons: dict[str, list[dict]] = {}
    final_s = 0.0
    if config.final_evaluation:
        t0 = time.perf_counter()
        scenarios = final_comparison.comparison_scenarios(not config.env.plant.is_identity)
        cells = len(final_comparison.COMPARISON_REFERENCES) * len(scenarios)
        status(
            f"final comparison: {len(names)} trained + {len(config.baselines)} baseline "
            f"controllers x {cells} cells x {config.eval_robots} robots x "
            f"{config.eval_duration:g} s (this compiles and simulates every controller; "
            "minutes at the default size)..."
        )
        comparisons = final_comparison.compare_all(
            {n: policy_from_params(config, p) for n, p in zip(names, actors, strict=True)},
            config.baselines,
            config.eval_robots,
            config.eval_duration,
            config.eval_seed,
            config.env.robot_params(),
            scenarios,
        )
        final_s = time.perf_counter() - t0
        status(f"final comparison done in {final_s:.0f} s")
    results = []
    for agent, name, actor_params, record in zip(agents, names, actors, selected, strict=True):
        agent_run = agent.run_dir
        rows = read_metrics(agent_run)
        plot_learning_curve(
            rows,
            agent_run / CURVE_FILE,
            f"{agent.controller}, seed {agent.seed}, {agent.num_envs} envs",
            zero_action,
            selected_chunk=None if record is None else record["chunk"],
        )
        summary: dict[str, Any] = {
            "schema": "jaxtrack.train/1",
            "run_dir": str(agent_run),
            "controller": agent.controller,
            "seed": agent.seed,
            "env_steps": int(state.env_steps),
            "updates": int(state.agent.critic_updates),
            "chunks": int(state.chunk),
            # chunks restored from a checkpoint by --resume (0 for a fresh run)
            "start_chunk": first_chunk[0] - 1 if first_chunk else int(state.chunk),
            "final": rows[-1] if rows else {},
            # validation of the zero action: the curve's dashed line
            "zero_action_validation": zero_action,
            # model selection: the validated actor that load_run, export and the final
            # comparison use (None: no validation ran, the last chunk's actor is used)
            "selected": None
            if record is None
            else {"chunk": record["chunk"], "val_rmse": record["val_rmse"]},
            # the whole group's times for --seeds (the agents share one program)
            "timings": {"train_call_s": train_wall, **timings, **chunk_timings(rows)},
        }
        if config.seeds > 1:
            summary["group"] = {
                "run_dir": str(run),
                "seeds": config.seeds,
                "batching": config.batching,
            }
        if config.final_evaluation:
            summary["timings"]["final_evaluation_s"] = final_s
            summary["comparison"] = comparisons[name]
            log(
                f"\n{name} against the best of the tuned baselines "
                f"({', '.join(config.baselines)}) in each cell: feasible references, "
                f"{config.eval_robots} robots x {config.eval_duration:g} s per cell, the same "
                f"robots for every controller (seed {config.eval_seed}). A ratio below 1 means "
                f"{name} tracks with a lower RMSE than the baseline:\n"
            )
            log(final_comparison.run_table(comparisons[name], name))
            summary["verdict"] = final_comparison.run_verdict(comparisons[name], name)
            log("\n" + summary["verdict"])
        write_json_atomic(agent_run / SUMMARY_FILE, strict_json(summary))
        log(
            f"\nrun: {agent_run}\nsummary: {agent_run / SUMMARY_FILE}\n"
            f"learning curve: {agent_run / CURVE_FILE}"
        )
        results.append(RunResult(agent_run, agent, actor_params, summary))
    return results[0] if config.seeds == 1 else results


def chunk_timings(rows: list[dict[str, float]]) -> dict[str, float]:
    """From metrics.csv: the first chunk's wall time (it includes the compilation), the
    median of the others, and environment steps and updates per second of the chunks
    after the first (validation excluded)."""
    if not rows:
        return {}
    walls = np.diff([0.0, *[r["wall_s"] for r in rows]])
    out = {"first_chunk_s": float(walls[0])}
    if len(rows) > 1:
        rates = np.array([r["env_steps_per_s"] for r in rows[1:]])
        steps = rows[-1]["env_steps"] - rows[0]["env_steps"]
        updates = rows[-1]["updates"] - rows[0]["updates"]
        chunk_s = float(np.sum(steps / len(rates) / rates))
        out.update(
            median_chunk_s=float(np.median(walls[1:])),
            env_steps_per_s=steps / chunk_s,
            updates_per_s=updates / chunk_s,
        )
    return out
