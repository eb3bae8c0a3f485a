"""The training driver: ``train(config)`` behind ``train.py``.

:func:`prepare` checks everything (options, the run directory, a resumable checkpoint)
before anything is written; :func:`run_plan` trains with the TD3 engine of
:mod:`jaxtrack.rl` (with ``--algorithm apg``: :mod:`jaxtrack.learned.apg_driver`),
validates every few chunks (:mod:`jaxtrack.learned.validation`), compares the trained
policy with the tuned baselines and writes the run directory
(:mod:`jaxtrack.learned.lifecycle`, :mod:`jaxtrack.learned.store`). ``--seeds K`` trains K
agents in one program (:func:`jaxtrack.rl.make_train_many`), each into its own run
``seed-<s>/``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from jaxtrack.learned.apg_driver import make_apg, run_apg
from jaxtrack.learned.config import TrainConfig, check_config
from jaxtrack.learned.lifecycle import (
    Plan,
    RunResult,
    finish,
    start_run_dir,
    validate_zero_action,
)
from jaxtrack.learned.policy import make_env
from jaxtrack.learned.store import (
    check_checkpoint_shapes,
    check_resumable,
    check_run_dir,
    no_checkpoint,
    read_best,
    state_template,
    write_best,
)
from jaxtrack.learned.validation import VALIDATION_FIELDS, make_validator
from jaxtrack.rl import ManyTrainer, Trainer, make_train, make_train_many

__all__ = ["Plan", "RunResult", "prepare", "run_plan", "train"]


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
    if config.algorithm == "apg":  # one seed, no resume (check_config)
        return Plan(config, run, make_apg(config), make_validator(config))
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
    if plan.config.algorithm == "apg":
        return run_apg(plan, log=log)
    config, run = plan.config, plan.run_dir
    agents = config.agent_configs()
    start_run_dir(config)

    timings = {"validation_s": 0.0, "validations": 0}
    last_chunk = plan.single.config.num_chunks
    zero_action = validate_zero_action(
        plan,
        state_template(plan.single, 0).agent.actor_params,
        ("1 agent" if config.seeds == 1 else f"{config.seeds} agents")
        + ", the first chunk compiles the training program",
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

    engine = {
        "env_steps": int(state.env_steps),
        "updates": int(state.agent.critic_updates),
        "chunks": int(state.chunk),
        # chunks restored from a checkpoint by --resume (0 for a fresh run)
        "start_chunk": first_chunk[0] - 1 if first_chunk else int(state.chunk),
    }
    return finish(
        config,
        actors,
        [None if r is None else (r["chunk"], r["val_rmse"]) for r in selected],
        zero_action,
        engine,
        {"train_call_s": train_wall, **timings},
        log,
    )
