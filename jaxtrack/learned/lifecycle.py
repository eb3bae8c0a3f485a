"""What every training run does around its trainer: the :class:`Plan` that
:func:`~jaxtrack.learned.driver.prepare` checks, the run directory's start, the validation of
the zero action, and after training the final comparison with the baselines, the learning
curve and ``summary.json`` (:func:`finish`), for TD3 (:mod:`jaxtrack.learned.driver`) and
analytic-gradient runs (:mod:`jaxtrack.learned.apg_driver`) alike.
"""

from __future__ import annotations

import dataclasses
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
from jaxtrack.learned.config import TrainConfig
from jaxtrack.learned.policy import policy_from_params
from jaxtrack.learned.store import (
    CURVE_FILE,
    GROUP_FILE,
    RUN_FILE,
    SUMMARY_FILE,
    is_empty,
    read_metrics,
    write_json_atomic,
)
from jaxtrack.plotting import plot_learning_curve
from jaxtrack.rl import ManyTrainer, Trainer
from jaxtrack.rl.apg import APG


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
    :class:`~jaxtrack.rl.many.ManyTrainer` of K agents, or for ``--algorithm apg`` an
    :class:`~jaxtrack.rl.apg.APG`."""

    config: TrainConfig
    run_dir: Path
    trainer: Trainer | ManyTrainer | APG
    validate: Callable[[Any], dict[str, float]]

    @property
    def single(self) -> Trainer:
        """The one-agent trainer (each agent's, for a group)."""
        return self.trainer.trainer if isinstance(self.trainer, ManyTrainer) else self.trainer


def status(message: str) -> None:
    """What the run is doing while nothing else shows (stderr)."""
    print(message, file=sys.stderr, flush=True)


def start_run_dir(config: TrainConfig) -> None:
    """``--overwrite``'s replacement of the old run (only now, after every check), the
    directories and, unless resuming, ``train_config.json`` (and a group's file)."""
    run = config.run_dir
    if config.overwrite and not is_empty(run):
        trash = run.with_name(f".{run.name}.replaced-{os.getpid()}")
        os.replace(run, trash)
        shutil.rmtree(trash)
    run.mkdir(parents=True, exist_ok=True)
    if not config.resume:
        if config.seeds > 1:
            write_json_atomic(run / GROUP_FILE, config.to_dict())
        for agent in config.agent_configs():
            agent.run_dir.mkdir(exist_ok=True)
            write_json_atomic(agent.run_dir / RUN_FILE, agent.to_dict())


def validate_zero_action(plan: Plan, actor_shapes: Any, next_step: str) -> dict[str, float]:
    """The validation of the structure's zero action (its fixed-gain controller, the start
    the agent must beat: all-zero actor parameters of ``actor_shapes``), with what happens
    ``next_step`` in the status line after it."""
    config = plan.config
    zero_actor = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), actor_shapes)
    t0 = time.perf_counter()
    status(
        f"validating the zero action ({config.controller}'s fixed gains, the start the agent "
        f"must beat) on {config.validation_references} references x "
        f"{config.validation_duration:g} s (this compiles the validation rollout)..."
    )
    zero_action = plan.validate(zero_actor)
    status(
        f"zero action: validation RMSE {1000 * zero_action['val_rmse']:.2f} mm "
        f"({time.perf_counter() - t0:.0f} s); training {next_step}"
    )
    return zero_action


def finish(
    config: TrainConfig,
    actors: list[Any],
    selected: list[tuple[int, float] | None],
    zero_action: dict[str, float],
    engine: dict[str, Any],
    timings: dict[str, float],
    log: Callable[[str], None],
) -> RunResult | list[RunResult]:
    """After training: the final comparison of each agent's selected actor (``actors``;
    ``selected``: its validation's ``(chunk, val_rmse)``, None where none ran) with the
    baselines, its learning curve and ``summary.json`` (with the trainer's ``engine``
    counts and the ``timings``); the tables printed by ``log``."""
    agents = config.agent_configs()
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
            f"{agent.controller}, seed {agent.seed}, {agent.num_envs} envs, {agent.algorithm}",
            zero_action,
            selected_chunk=None if record is None else record[0],
        )
        summary: dict[str, Any] = {
            "schema": "jaxtrack.train/1",
            "run_dir": str(agent_run),
            "controller": agent.controller,
            "algorithm": agent.algorithm,
            "seed": agent.seed,
            **engine,
            "final": rows[-1] if rows else {},
            # validation of the zero action: the curve's dashed line
            "zero_action_validation": zero_action,
            # model selection: the validated actor that load_run, export and the final
            # comparison use (None: no validation ran, the last chunk's actor is used)
            "selected": None if record is None else {"chunk": record[0], "val_rmse": record[1]},
            # the whole group's times for --seeds (the agents share one program)
            "timings": {**timings, **chunk_timings(rows)},
        }
        if config.seeds > 1:
            summary["group"] = {
                "run_dir": str(config.run_dir),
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
