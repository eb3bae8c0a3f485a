"""``train.py --algorithm apg``: a run of the analytic-gradient trainer (:mod:`jaxtrack.rl.apg`).

The run directory is a TD3 run's without ``checkpoints/``: ``train_config.json``,
``metrics.csv`` (one row per update, the validation every ``--validate-every`` updates),
``best_actor.msgpack`` (the selected model: the best validation's actor, written
atomically whenever it improves, so an interrupted run keeps it), ``learning_curve.png``
and ``summary.json`` with the same final comparison as a TD3 run. ``load_run``,
``evaluate.py`` and the exports read it like a TD3 run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
from tqdm import tqdm

from jaxtrack.learned.config import TrainConfig
from jaxtrack.learned.lifecycle import Plan, RunResult, finish, start_run_dir, validate_zero_action
from jaxtrack.learned.policy import make_env
from jaxtrack.learned.store import read_best, write_best
from jaxtrack.learned.validation import VALIDATION_FIELDS
from jaxtrack.rl.apg import APG
from jaxtrack.rl.metrics import METRIC_FIELDS, append_metrics, rewrite_metrics

#: ``metrics.csv``'s columns of an apg run: a TD3 run's counters and mean return (``chunk``
#: is the update), the window's loss and gradient norm, then the validation's.
APG_FIELDS = (
    *METRIC_FIELDS[: METRIC_FIELDS.index("critic_loss")],
    "apg_loss",
    "grad_norm",
    *VALIDATION_FIELDS,
)


def make_apg(config: TrainConfig) -> APG:
    """The trainer of ``config``: its environment, ``--num-envs`` robots and TD3's actor."""
    td3 = config.td3
    return APG(config.apg, make_env(config), td3.num_envs, td3.hidden_sizes, td3.actor_output_scale)


def run_apg(plan: Plan, *, log: Callable[[str], None] = print) -> RunResult:
    """Train ``plan`` (``--algorithm apg``; checked by ``prepare``) and write its run."""
    config, apg = plan.config, plan.trainer
    run = config.run_dir
    start_run_dir(config)
    key = jax.random.key(config.seed)
    shapes = jax.eval_shape(apg.init, key).actor_params
    zero_action = validate_zero_action(
        plan, shapes, "with analytic gradients, the first update compiles the training program"
    )
    update = jax.jit(apg.update, donate_argnums=0)
    state = apg.init(key)
    total, limit = config.apg.iterations, config.apg.max_seconds
    best: tuple[int, float] | None = None
    timings = {"validation_s": 0.0, "validations": 0}
    path = run / "metrics.csv"
    rewrite_metrics(path, 0, APG_FIELDS)  # a fresh metrics.csv: its header
    bar = tqdm(total=total, unit="update", disable=not config.progress, desc="compiling")
    started = time.perf_counter()
    for it in range(1, total + 1):
        t0 = time.perf_counter()
        state, metrics = update(state)
        metrics = jax.device_get(metrics)  # waits for the update
        update_s = time.perf_counter() - t0
        episodes = float(metrics.episodes)
        row = {
            "chunk": it,
            "env_steps": it * apg.env_steps_per_update,
            "updates": it,
            "env_steps_per_s": apg.env_steps_per_update / update_s,
            "mean_episode_return": float(metrics.episode_return_sum) / episodes
            if episodes
            else math.nan,
            "apg_loss": float(metrics.loss),
            "grad_norm": float(metrics.grad_norm),
        }
        out_of_time = limit is not None and time.perf_counter() - started >= limit
        if it % config.validate_every == 0 or it == total or out_of_time:
            t0 = time.perf_counter()
            scores = plan.validate(jax.tree_util.tree_map(jnp.copy, state.actor_params))
            row.update(scores)
            if scores["val_rmse"] < (math.inf if best is None else best[1]):  # as TD3's
                best = (it, scores["val_rmse"])
                write_best(run, jax.device_get(state.actor_params), it, scores["val_rmse"])
            timings["validation_s"] += time.perf_counter() - t0
            timings["validations"] += 1
        row["wall_s"] = time.perf_counter() - started
        append_metrics(path, row, APG_FIELDS)
        bar.set_description("training")
        bar.update(1)
        if out_of_time:
            break
    bar.close()
    train_wall = time.perf_counter() - started
    selected = jax.tree_util.tree_map(jnp.asarray, state.actor_params)
    if best is not None:  # the selected model, as load_run reads it
        selected = jax.tree_util.tree_map(jnp.asarray, read_best(run, selected)["actor"])
    engine = {
        "env_steps": int(state.iteration) * apg.env_steps_per_update,
        "updates": int(state.iteration),
        "chunks": int(state.iteration),
        "start_chunk": 0,
    }
    timing = {"train_call_s": train_wall, **timings}
    return finish(config, [selected], [best], zero_action, engine, timing, log)
