"""The TD3 training loop (Algorithm 1; docs/RL.md): jitted chunks, a thin Python driver.

``make_train(config, env)`` returns a :class:`Trainer` (PureJaxRL style): ``init(key)``,
the jitted ``run_chunk(state)`` (one ``lax.scan`` over ``steps_per_chunk`` agent steps,
each acting in ``num_envs`` environments, storing the transitions and doing
``updates_per_step`` TD3 updates of Algorithm 1) and ``train(key)``, which runs the whole
schedule of ``config.num_chunks`` chunks with a progress bar, ``metrics.csv`` rows and
orbax checkpoints, and resumes a run exactly. The environment axis is data-parallel over
the local devices (docs/RL.md, "Several devices").
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from jaxtrack.checks import positive_int
from jaxtrack.paths import first_existing
from jaxtrack.rl.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from jaxtrack.rl.checkpoint import Checkpointer
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, as_leaves
from jaxtrack.rl.networks import actor_from_params
from jaxtrack.rl.protocol import check_environment
from jaxtrack.rl.td3 import TD3, AgentState, exploration_std
from jaxtrack.rl.wrappers import BatchedAutoReset, BatchState, as_raw_key
from jaxtrack.seeds import MAX_SEED, is_int_seed, seed_key

METRIC_FIELDS = (
    "chunk",
    "env_steps",
    "updates",
    "wall_s",
    "env_steps_per_s",
    "mean_episode_return",
    "critic_loss",
    "actor_loss",
    "mean_q",
)

ENV_AXIS = "envs"
"""Name of the mesh axis over which the ``num_envs`` environments are split."""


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


class Trainer:
    """TD3 on a protocol environment; build it with :func:`make_train`.

    The ``num_envs`` environments (acting and stepping) are split over ``devices``
    (default: see :func:`env_devices`); the networks, optimisers and replay buffer are
    replicated, so every device does the same updates (docs/RL.md, "Several devices").
    ``self.shardings`` is where :meth:`init` puts each leaf of the state, and where
    ``run_chunk`` expects and leaves it.
    """

    def __init__(
        self, config: TD3Config, env: Any, devices: Sequence[jax.Device] | None = None
    ) -> None:
        if not isinstance(config, TD3Config):
            raise TypeError(f"config must be a TD3Config, got {type(config).__name__}.")
        check_environment(env)
        self.config = config
        self.env = env
        self.batched = BatchedAutoReset(env, config.num_envs)
        self.env_is_pytree = is_pytree(env)
        self.td3 = TD3(config, env.observation_size, env.action_size)
        self.devices = env_devices(config.num_envs, devices)
        self.mesh = Mesh(np.array(self.devices), (ENV_AXIS,))
        self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self.shardings = state_shardings(jax.eval_shape(self._init, jax.random.key(0)), self.mesh)
        out = (self.shardings, self._replicated)
        self._init_jit = jax.jit(self._init, out_shardings=self.shardings)
        self.run_chunk = jax.jit(self._run_chunk, in_shardings=(self.shardings,), out_shardings=out)
        self._run_chunk_donating = jax.jit(
            self._run_chunk, in_shardings=(self.shardings,), out_shardings=out, donate_argnums=0
        )

    def init(
        self,
        key: jax.Array,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
    ) -> TrainState:
        """A fresh state, placed on ``self.shardings`` (jitted; see :meth:`_init`).

        ``key``: a JAX key (typed or raw) or an integer seed from 0 to 2^32 - 1 (the rule
        of ``simulate`` and ``evaluate.py --seed``, :func:`jaxtrack.seeds.seed_key`)."""
        if is_int_seed(key):
            key = seed_key(key, "key")
        elif not isinstance(key, jax.Array | np.ndarray):
            raise ValueError(
                f"key must be an integer seed from 0 to {MAX_SEED} or a key from "
                f"jax.random.key, got {type(key).__name__}."
            )
        # arguments that live elsewhere (e.g. one agent's env_model from a ManyTrainer)
        # are copied to this trainer's devices first
        args = jax.device_put((key, hyperparams, env_model), self._replicated)
        return self._init_jit(*args)

    def place(self, state: TrainState) -> TrainState:
        """``state`` (e.g. restored host arrays) put where ``run_chunk`` expects it."""
        return jax.device_put(state, self.shardings)

    # -- pure parts -------------------------------------------------------------------
    def _batched_env(self, env_model: Any) -> BatchedAutoReset:
        """The batched environment of a state: its own ``env_model`` if it carries one."""
        return (
            self.batched
            if env_model is None
            else BatchedAutoReset(env_model, self.batched.num_envs)
        )

    def _init(
        self,
        key: jax.Array,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
    ) -> TrainState:
        """A fresh state; ``hyperparams`` and (for a pytree environment) ``env_model``
        default to the config's values and the trainer's environment."""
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
            env=self._batched_env(env_model).reset(k_env),
            key=k_loop,
            env_steps=jnp.zeros((), jnp.int32),
            chunk=jnp.zeros((), jnp.int32),
            env_model=env_model,
        )

    def _agent_step(self, ts: TrainState, _: Any) -> tuple[TrainState, dict[str, jax.Array]]:
        cfg = self.config
        key, k_rand, k_noise, k_upd = jax.random.split(ts.key, 4)
        obs = ts.env.obs
        shape = (cfg.num_envs, self.env.action_size)
        # Algorithm 1, step 7: a = pi(s) + eps, after a warm-up of uniform random actions.
        std = exploration_std(ts.env_steps, cfg, ts.agent.hyperparams)
        noisy = self.td3.act(ts.agent.actor_params, obs) + std * jax.random.normal(k_noise, shape)
        random = jax.random.uniform(k_rand, shape, jnp.float32, -1.0, 1.0)
        action = jnp.where(ts.env_steps < cfg.learning_starts, random, jnp.clip(noisy, -1, 1))
        # Steps 8-9: execute, store (s, a, r, s', terminated); s' is the true final obs.
        env_state, res = self._batched_env(ts.env_model).step(ts.env, action)
        buffer = buffer_add(
            ts.buffer,
            Transition(
                obs=obs,
                action=action,
                reward=res.reward,
                next_obs=res.next_obs,
                terminated=res.terminated,
            ),
        )
        env_steps = ts.env_steps + cfg.num_envs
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

        agent, learn_stats = jax.lax.cond(can_learn, learn, no_learning, ts.agent)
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
        ts = ts.replace(agent=agent, buffer=buffer, env=env_state, key=key, env_steps=env_steps)
        return ts, step_stats

    def _run_chunk(self, ts: TrainState) -> tuple[TrainState, ChunkMetrics]:
        ts, stats = jax.lax.scan(self._agent_step, ts, None, length=self.config.steps_per_chunk)
        s = jax.tree_util.tree_map(jnp.sum, stats)
        metrics = ChunkMetrics(
            env_steps=ts.env_steps,
            updates=ts.agent.critic_updates,
            mean_episode_return=_safe_mean(s["return_sum"], s["episodes"]),
            episodes=s["episodes"],
            critic_loss=_safe_mean(s["critic_loss_sum"], s["updates"]),
            actor_loss=_safe_mean(s["actor_loss_sum"], s["actor_updates"]),
            mean_q=_safe_mean(s["q_sum"], s["updates"]),
        )
        return ts.replace(chunk=ts.chunk + 1), metrics

    # -- the Python driver ------------------------------------------------------------
    def train(
        self,
        key: jax.Array,
        *,
        run_dir: str | os.PathLike | None = None,
        resume: bool = False,
        progress: bool = True,
        callback: Callable[[TrainState, dict[str, float]], bool | None] | None = None,
        hyperparams: TD3Hyperparams | None = None,
        env_model: Any = None,
        extra_metrics: Callable[[TrainState, dict[str, float]], dict[str, float]] | None = None,
        extra_fields: Sequence[str] = (),
    ) -> TrainState:
        """Run all ``config.num_chunks`` chunks and return the final :class:`TrainState`.

        ``key`` as for :meth:`init` (a JAX key or an integer seed from 0 to 2^32 - 1).

        ``hyperparams`` and ``env_model`` (a pytree environment) replace the config's values
        and the trainer's environment without compiling again (docs/RL.md, "Many agents").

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
        cfg = self.config
        if hyperparams is not None:  # validated; checkpoints record the values used
            cfg = hyperparams.agent_config(cfg)
        fields = METRIC_FIELDS + tuple(extra_fields)
        if run_dir is not None:  # before any compilation
            check_run_dir(run_dir)
        state = self.init(key, hyperparams, env_model)
        start_chunk = 0
        wall_offset = 0.0
        ckpt: Checkpointer | None = None
        metrics_path: Path | None = None
        if run_dir is not None:
            run = Path(run_dir)
            metrics_path = run / "metrics.csv"
            has_run = (run / "checkpoints").exists() or metrics_path.exists()
            if has_run and not resume:
                raise FileExistsError(
                    f"{run} already holds a training run; pass resume=True to continue it "
                    "or choose a new run directory."
                )
            run.mkdir(parents=True, exist_ok=True)
            ckpt = Checkpointer(run, cfg)
            restored = ckpt.restore_latest(state) if resume else None
            if restored is not None:
                start_chunk, leaves = restored
                check_resumed_env(state.env_model, leaves.env_model, run)
                state = self.place(leaves)  # the same shardings as a fresh state
                if int(state.chunk) != start_chunk:
                    raise ValueError(
                        f"checkpoint step {start_chunk} holds chunk {int(state.chunk)}."
                    )
            wall_offset = _rewrite_metrics(metrics_path, start_chunk, fields)
            (run / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")

        bar = progress_bar(cfg, 1, start_chunk, progress, run_dir if resume else None)
        t0 = time.perf_counter()
        shown_return = "n/a"  # the newest chunk in which an episode ended
        try:
            for chunk in range(start_chunk, cfg.num_chunks):
                t_chunk = time.perf_counter()
                state, m = self._run_chunk_donating(state)
                m = jax.device_get(m)
                now = time.perf_counter()
                row = metrics_row(cfg, chunk + 1, m, wall_offset + now - t0, now - t_chunk)
                extra = extra_metrics(state, row) if extra_metrics is not None else {}
                row.update(extra)
                if metrics_path is not None:
                    _append_metrics(metrics_path, row, fields)
                last = chunk + 1 == cfg.num_chunks
                if ckpt is not None and ((chunk + 1) % cfg.checkpoint_every == 0 or last):
                    ckpt.save(chunk + 1, state)
                if chunk == start_chunk:
                    bar.set_description("training", refresh=False)
                bar.update(cfg.steps_per_chunk * cfg.num_envs)
                ret = row["mean_episode_return"]
                shown_return = shown_return if math.isnan(ret) else f"{ret:.1f}"
                bar.set_postfix(
                    steps_per_s=f"{row['env_steps_per_s']:.0f}",
                    ret=shown_return,
                    **{k: f"{v:.4g}" for k, v in extra.items()},
                )
                if callback is not None and callback(state, row):
                    break
        finally:
            bar.close()
            if ckpt is not None:
                ckpt.close()
        return state

    def __call__(self, key: jax.Array) -> TrainState:
        """``train(key)`` without a run directory (PureJaxRL's ``train``)."""
        return self.train(key, progress=False)


def progress_bar(
    cfg: TD3Config,
    agents: int,
    start_chunk: int,
    progress: bool,
    resumed: str | os.PathLike | None = None,
) -> tqdm:
    """The training progress bar over all agents' environment steps.

    It reads "compiling" until the first chunk is back (that call compiles the chunk
    program, a minute or more for the tracking environment), "training" after. With
    ``resumed`` (the run directory of a ``resume=True`` call), it first says on stderr,
    bar or no bar, where the run continues, or that no checkpoint was found and it starts
    afresh."""
    per_chunk = cfg.steps_per_chunk * cfg.num_envs * agents
    bar = tqdm(
        total=cfg.num_chunks * per_chunk,
        initial=start_chunk * per_chunk,
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
        desc="compiling",
    )
    if resumed is not None:  # on stderr with or without the bar
        if start_chunk:
            bar.write(
                f"resumed {resumed} at chunk {start_chunk} of {cfg.num_chunks} "
                f"({start_chunk * per_chunk} environment steps done)",
                file=sys.stderr,
            )
        else:
            bar.write(f"no checkpoint in {resumed} yet: starting it afresh", file=sys.stderr)
    return bar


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


def metrics_row(
    config: TD3Config, chunk: int, m: ChunkMetrics, wall_s: float, chunk_s: float
) -> dict[str, float]:
    """One ``metrics.csv`` row (:data:`METRIC_FIELDS`) from a chunk's (host) metrics."""
    return {
        "chunk": chunk,
        "env_steps": int(m.env_steps),
        "updates": int(m.updates),
        "wall_s": wall_s,
        "env_steps_per_s": config.steps_per_chunk * config.num_envs / chunk_s,
        "mean_episode_return": float(m.mean_episode_return),
        "critic_loss": float(m.critic_loss),
        "actor_loss": float(m.actor_loss),
        "mean_q": float(m.mean_q),
    }


class DamagedMetricsError(ValueError):
    """``metrics.csv`` lacks complete rows of chunks that the resumed checkpoint holds."""


def metrics_damage(path: Path, keep_chunks: int) -> str | None:
    """Why ``metrics.csv`` cannot be kept up to chunk ``keep_chunks`` (one sentence), or
    ``None``. Its complete rows must be chunks 1, 2, ... up to ``keep_chunks`` at least;
    a row is cut short when it has fewer fields than the header or is the last line
    without its newline (a kill mid-write). Damage after ``keep_chunks`` is no damage:
    a resume drops those rows and writes them again."""
    if not path.exists() or keep_chunks == 0:
        return None
    text = path.read_text(errors="replace")
    lines = list(csv.reader(text.splitlines()))
    if not lines:
        return None
    header, body = lines[0], lines[1:]
    complete = 0  # chunks 1 .. complete have complete rows, in order
    problem = ""
    for n, row in enumerate(body):
        cut = len(row) != len(header) or (n == len(body) - 1 and not text.endswith("\n"))
        try:
            chunk = int(dict(zip(header, row, strict=False)).get("chunk", ""))
        except ValueError:
            chunk = -1
        if cut or chunk != complete + 1:
            what = "is cut short" if cut else f"holds chunk {chunk} instead of {complete + 1}"
            problem = f"row {n + 1} {what}"
            break
        complete = chunk
        if complete >= keep_chunks:
            return None
    if not problem:
        problem = "it ends early"
    return (
        f"{path} is damaged ({problem}): it has complete rows for chunks 1-{complete} only "
        f"but the checkpoint resumes after chunk {keep_chunks}, and the rows of chunks "
        f"{complete + 1}-{keep_chunks} cannot be rebuilt from a checkpoint; nothing was "
        "changed: put back an intact metrics.csv, or train the run again into a new --out"
    )


def _rewrite_metrics(path: Path, keep_chunks: int, fields: Sequence[str] = METRIC_FIELDS) -> float:
    """Keep the rows of the first ``keep_chunks`` chunks; return the last kept wall time.

    Raises :class:`DamagedMetricsError` (and changes nothing) if those rows are not all
    there and complete (:func:`metrics_damage`)."""
    damage = metrics_damage(path, keep_chunks)
    if damage is not None:
        raise DamagedMetricsError(damage + ".")
    rows: list[dict[str, str]] = []
    if path.exists():
        with open(path, newline="") as f:
            # the first keep_chunks rows are chunks 1 .. keep_chunks (checked above)
            rows = list(csv.DictReader(f))[:keep_chunks]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)
    return float(rows[-1]["wall_s"]) if rows else 0.0


def _append_metrics(
    path: Path, row: dict[str, float], fields: Sequence[str] = METRIC_FIELDS
) -> None:
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=fields, restval="").writerow(row)


def is_pytree(env: Any) -> bool:
    """True if ``env`` is a registered pytree (e.g. a ``flax.struct.PyTreeNode``)."""
    return not jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(env))


def make_train(config: TD3Config, env: Any, devices: Sequence[jax.Device] | None = None) -> Trainer:
    """PureJaxRL-style entry point: ``make_train(config, env)(key) -> TrainState``.

    ``devices`` split the environments (default: all local devices if their count divides
    ``num_envs``, else one; docs/RL.md, "Several devices").
    """
    return Trainer(config, env, devices)


def evaluate(
    env: Any, params: Any, key: jax.Array, episodes: int = 16, max_steps: int = 1000
) -> float:
    """Mean undiscounted return of the deterministic policy pi(s) over ``episodes`` episodes.

    Episode ``i`` starts from ``env.reset(jax.random.split(key, episodes)[i])`` and runs
    until it terminates or is truncated, for at most ``max_steps`` steps. ``params`` are
    actor parameters (``state.actor_params``); the network shape is read from them. A
    pytree ``env`` may hold arrays (e.g. one agent's ``state.env_model``).
    """
    check_environment(env)
    episodes = positive_int(episodes, "episodes")
    max_steps = positive_int(max_steps, "max_steps")
    actor = actor_from_params(params, env.action_size)
    key = as_raw_key(key)
    if is_pytree(env):
        return float(_evaluate_pytree_env(env, actor, episodes, max_steps, params, key, type(env)))
    return float(_evaluate(env, actor, episodes, max_steps, params, key))


def _evaluate_impl(
    env: Any, actor: Any, episodes: int, max_steps: int, params: Any, key: jax.Array
) -> jax.Array:
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))

    def cond(c: tuple) -> jax.Array:
        t, _, _, alive = c
        return (t < max_steps) & jnp.any(alive)

    def body(c: tuple) -> tuple:
        t, s, ret, alive = c
        s = jax.vmap(env.step)(s, actor.apply(params, s.obs))
        ret = ret + jnp.where(alive, jnp.asarray(s.reward, jnp.float32), 0.0)
        ended = (jnp.asarray(s.terminated) > 0) | (jnp.asarray(s.truncated) > 0)
        return t + 1, s, ret, alive & ~ended

    init = (
        jnp.zeros((), jnp.int32),
        states,
        jnp.zeros((episodes,), jnp.float32),
        jnp.ones((episodes,), bool),
    )
    _, _, ret, _ = jax.lax.while_loop(cond, body, init)
    return jnp.mean(ret)


def _evaluate_pytree_impl(
    env: Any,
    actor: Any,
    episodes: int,
    max_steps: int,
    params: Any,
    key: jax.Array,
    env_type: type,
) -> jax.Array:
    """:func:`_evaluate_impl` for a pytree environment, an argument rather than a constant
    (e.g. an agent's ``state.env_model``). ``env_type`` (static) keys the compiled program
    by the environment's class: JAX's tree structures of a dataclass pytree and of a
    subclass with the same fields compare EQUAL (with different hashes), so without it a
    jit-cache lookup that lands in the same bucket runs the other class's ``step``."""
    del env_type
    return _evaluate_impl(env, actor, episodes, max_steps, params, key)


_evaluate = jax.jit(_evaluate_impl, static_argnums=(0, 1, 2, 3))
_evaluate_pytree_env = jax.jit(_evaluate_pytree_impl, static_argnums=(1, 2, 3, 6))
