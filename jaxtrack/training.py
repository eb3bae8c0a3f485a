"""Training runs of the learned controllers: ``train(config)`` behind ``train.py``.

One run trains one policy structure (``hybrid``, ``td3`` or ``lqr-rl``, docs/HYBRID.md)
with the TD3 engine of :mod:`jaxtrack.rl` on the tracking environment of
:mod:`jaxtrack.env` and writes, into its run directory (docs/RL.md for the engine's
files)::

    train_config.json   the resolved TrainConfig (what --resume and load_run check)
    config.json         the engine's TD3Config
    metrics.csv         one row per chunk (the engine's columns) plus the validation
                        RMSE on fixed TRAINING references every few chunks
    checkpoints/        the engine's orbax checkpoints (exact resume)
    learning_curve.png  return and validation RMSE against environment steps
    summary.json        final metrics, timings and the paired comparison with baselines

The validation references are draws of :func:`jaxtrack.references.training_reference`
from a fixed key, never the evaluation circle or figure-eight. The final comparison
runs the trained policy and the tuned baselines on the evaluation cells of
``evaluate.py`` (feasible circle and figure-eight, nominal and noise) with the same
paired draws (:func:`jaxtrack.evaluation.cell_key`) and reports per-robot RMSE ratios.

``train.py --seeds K`` trains K agents (seeds ``seed .. seed+K-1``) in one program
(:func:`jaxtrack.rl.many.make_train_many`): the group directory holds
``train_group.json`` (the group's TrainConfig) and one complete run directory per agent,
``seed-<s>/``, with the files above, so each agent is loaded, evaluated or resumed like a
single run (docs/HYBRID.md, "Several seeds in one program").

A finished (or interrupted) run is a controller: :func:`load_run` returns its config and
actor parameters from the newest valid checkpoint and :func:`policy` the
:class:`~jaxtrack.controllers.base.Controller`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import comparison
from jaxtrack.env import EnvConfig, TrackingEnv
from jaxtrack.evaluation import strict_json
from jaxtrack.paths import check_creatable, check_new_directory
from jaxtrack.rl import CorruptCheckpointError, TD3Config, Trainer, make_train
from jaxtrack.rl.checkpoint import Checkpointer, quiet_orbax
from jaxtrack.rl.many import ManyTrainer, make_train_many
from jaxtrack.robot import RobotParams
from jaxtrack.seeds import MAX_SEED, check_seed

#: Files of a run directory written by :func:`train` (``train_config.json`` marks a run).
RUN_FILE = "train_config.json"
#: Marks a group directory of ``--seeds K`` (K > 1) runs; each agent is a run in ``seed-<s>/``.
GROUP_FILE = "train_group.json"
#: The actor parameters of an exported model (:func:`export_model`), flax msgpack.
ACTOR_FILE = "actor.msgpack"
SUMMARY_FILE = "summary.json"
CURVE_FILE = "learning_curve.png"
#: Columns added to the engine's metrics.csv: mean and per-scenario validation RMSE (m).
VALIDATION_FIELDS = ("val_rmse", "val_rmse_nominal", "val_rmse_noise")
#: Scenarios of the validation rollouts (each on every validation reference).
VALIDATION_SCENARIOS = ("nominal", "noise")
#: Root of the validation draws: fixed, independent of the training seed, so runs of
#: different seeds are validated on the same references and offsets.
VALIDATION_KEY_TAG = "jaxtrack.training/validation"
#: Cells of the final comparison: (reference, scenario), feasible variant (evaluate.py).
COMPARISON_REFERENCES = ("circle", "figure_eight")
COMPARISON_SCENARIOS = ("nominal", "noise")
#: Keys an exported model adds to its train_config.json (:func:`export_model`).
EXPORT_FIELDS = ("exported_from", "exported_from_chunk")
#: Fields of TrainConfig that say how to run and evaluate, not what is trained: they
#: may differ between a run and its --resume.
RUNTIME_FIELDS = (
    "out",
    "resume",
    "overwrite",
    "progress",
    "final_evaluation",
    "eval_robots",
    "eval_duration",
    "eval_seed",
    "baselines",
)


#: TD3 defaults for this project's 2-core CPU: a run of
#: ``python train.py --num-envs 512`` finishes in at most 10 minutes wall, compilation
#: and the final comparison included. ``num_envs`` and ``total_steps`` are placeholders:
#: TrainConfig's own fields replace them. The last three settings keep the agent at its
#: tuned zero action unless the critic values a change; without them the trained hybrid
#: was 11-14 % worse than hybrid-fixed (docs/HYBRID.md, "Training results").
DEFAULT_TD3 = TD3Config(
    num_envs=1,
    total_steps=10**12,
    batch_size=256,
    buffer_size=250_000,
    learning_starts=10_240,
    hidden_sizes=(64, 64),
    updates_per_step=8,
    steps_per_chunk=20,
    checkpoint_every=20,
    keep_checkpoints=2,
    gamma=0.95,
    actor_output_scale=0.01,
    actor_action_penalty=5.0,
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs (``train.py``'s options).

    Validate with :func:`check_config` (``train`` does): construction never raises, so
    that the command line reports bad values as one ``error:`` sentence.
    """

    controller: str = "hybrid"
    """Policy structure to train: hybrid, td3 or lqr-rl (docs/HYBRID.md)."""
    seed: int = 0
    """Root seed of the run (networks, exploration, episode draws)."""
    seeds: int = 1
    """Agents trained together in one program, with seeds seed .. seed+seeds-1; each
    writes its own run into <out>/seed-<s>/ (docs/HYBRID.md, "Several seeds in one
    program")."""
    batching: str = "vmap"
    """How --seeds agents share the program: vmap (vectorised) or loop (one after another,
    bitwise each seed's single run; docs/RL.md, "Many agents")."""
    num_envs: int = 512
    """Robots (environments) simulated in parallel, each an independent episode."""
    total_steps: int = 2_048_000
    """Environment steps (decision intervals, transitions) of the run, rounded up to
    whole chunks of num_envs x td3.steps_per_chunk."""
    out: Path | None = None
    """Run directory (default: runs/<controller>-seed<seed>)."""
    resume: bool = False
    """Continue the run in --out from its newest valid checkpoint."""
    overwrite: bool = False
    """Replace the run in --out (only a training run, and only after validation)."""
    validate_every: int = 10
    """Validation RMSE every this many chunks (and after the last chunk)."""
    validation_references: int = 16
    """Fixed training-distribution references of the validation (one robot each)."""
    validation_duration: float = 20.0
    """Length of each validation rollout (s)."""
    eval_robots: int = 256
    """Robots per cell of the final comparison with the baselines."""
    eval_duration: float = 60.0
    """Episode length of the final comparison (s), as evaluate.py."""
    eval_seed: int = 0
    """Seed of the final comparison's paired draws (evaluate.py's --seed)."""
    baselines: tuple[str, ...] = ("kanayama", "smc", "lqr", "nnfz", "hybrid-fixed")
    """Registry controllers to compare with in the final comparison."""
    final_evaluation: bool = True
    """Run the final comparison with the baselines after training."""
    progress: bool = True
    """Show a progress bar."""
    td3: TD3Config = DEFAULT_TD3
    """TD3 hyper-parameters (docs/RL.md); num_envs and total_steps come from above."""
    env: EnvConfig = EnvConfig()
    """The tracking environment: decision interval, episode, reward weights,
    randomisation (docs/HYBRID.md)."""

    @property
    def run_dir(self) -> Path:
        """``out``, or ``runs/<controller>-seed<seed>`` (``-seeds<first>-<last>`` for a
        group of ``--seeds``)."""
        if self.out is not None:
            return self.out
        if self.seeds == 1:
            return Path("runs") / f"{self.controller}-seed{self.seed}"
        return Path("runs") / f"{self.controller}-seeds{self.seed}-{self.seed + self.seeds - 1}"

    def agent_configs(self) -> list[TrainConfig]:
        """The single run of each agent: its own seed, ``--out <run_dir>/seed-<s>``
        (just ``[self]`` without ``--seeds``)."""
        if self.seeds == 1:
            return [self]
        return [
            dataclasses.replace(
                self, seed=s, seeds=1, out=self.run_dir / f"seed-{s}", overwrite=False
            )
            for s in range(self.seed, self.seed + self.seeds)
        ]

    def td3_config(self) -> TD3Config:
        """The engine's config: ``td3`` with this config's ``num_envs`` and ``total_steps``."""
        return dataclasses.replace(self.td3, num_envs=self.num_envs, total_steps=self.total_steps)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (``train_config.json``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["out"] = None if self.out is None else str(self.out)
        d["baselines"] = list(self.baselines)
        d["td3"] = self.td3.to_dict()
        d["env"] = self.env.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`."""
        d = {k: v for k, v in d.items() if k not in EXPORT_FIELDS}
        d["out"] = None if d.get("out") is None else Path(d["out"])
        d["baselines"] = tuple(d["baselines"])
        d["td3"] = TD3Config.from_dict(d["td3"])
        d["env"] = EnvConfig.from_dict(d["env"])
        return cls(**d)


@dataclasses.dataclass
class RunResult:
    """What :func:`train` returns."""

    run_dir: Path
    """The run directory."""
    config: TrainConfig
    """The resolved configuration."""
    actor_params: Any
    """Parameters of the trained actor."""
    summary: dict
    """The content of summary.json."""

    @property
    def summary_path(self) -> Path:
        return self.run_dir / SUMMARY_FILE


@dataclasses.dataclass
class LoadedRun:
    """A run read back by :func:`load_run`."""

    run_dir: Path
    config: TrainConfig
    actor_params: Any
    step: int
    """Chunks completed at the checkpoint that was loaded."""


# --------------------------------------------------------------------------------------
# Validation of the configuration and of the run directory
# --------------------------------------------------------------------------------------


def structures() -> tuple[str, ...]:
    """Names of the policy structures (docs/HYBRID.md)."""
    from jaxtrack.controllers.structures import STRUCTURES

    return tuple(STRUCTURES)


def _positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")


def check_config(config: TrainConfig) -> TD3Config:
    """Raise ``ValueError`` (one sentence) for a bad config; return the engine's config."""
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}.")
    names = structures()
    if config.controller not in names:
        raise ValueError(
            f"unknown controller {config.controller!r}; choose from {', '.join(names)}."
        )
    _positive_int("--num-envs", config.num_envs)
    _positive_int("--seeds", config.seeds)
    check_seed(config.seed, "--seed")
    if config.seed + config.seeds - 1 > MAX_SEED:
        raise ValueError(
            f"--seed {config.seed} with --seeds {config.seeds} reaches seed "
            f"{config.seed + config.seeds - 1}; the last seed must be at most {MAX_SEED}."
        )
    check_seed(config.eval_seed, "--eval-seed")
    from jaxtrack.rl.many import BATCHING

    if config.batching not in BATCHING:
        raise ValueError(
            f"--batching must be one of {', '.join(BATCHING)}, got {config.batching!r}."
        )
    _positive_int("--total-steps", config.total_steps)
    _positive_int("--validate-every", config.validate_every)
    _positive_int("--validation-references", config.validation_references)
    _positive_int("--eval-robots", config.eval_robots)
    for name in ("validation_duration", "eval_duration"):
        value = getattr(config, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} must be a positive number of seconds, got {value!r}.")
    if config.resume and config.overwrite:
        raise ValueError("--resume and --overwrite exclude each other; choose one.")
    from jaxtrack.controllers import REGISTRY

    for name in config.baselines if config.final_evaluation else ():
        if name not in REGISTRY:
            raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(REGISTRY)}.")
    return config.td3_config()


def _stored_config(run: Path, marker: str = RUN_FILE) -> TrainConfig:
    path = run / marker
    try:
        return TrainConfig.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path} is not a readable training configuration ({e}).") from None


def _config_diff(stored: TrainConfig, current: TrainConfig) -> list[str]:
    a, b = stored.to_dict(), current.to_dict()
    return [f"{k}: {a[k]!r} vs {b[k]!r}" for k in a if k not in RUNTIME_FIELDS and a[k] != b.get(k)]


def _is_empty(path: Path) -> bool:
    return not path.exists() or (path.is_dir() and not any(path.iterdir()))


def check_run_dir(config: TrainConfig) -> Path:
    """Check ``config.run_dir`` against resume/overwrite before any work (one sentence).

    * a new or empty directory: a fresh run (``--resume`` is refused there);
    * a run (it has train_config.json): continued with ``--resume`` (same configuration
      only), replaced with ``--overwrite``, refused otherwise;
    * anything else (a file, a directory of other files): refused, even with
      ``--overwrite``, so that nothing a user wrote is deleted;
    * a directory that cannot be created or written
      (:func:`jaxtrack.paths.check_creatable`): refused.
    """
    run = config.run_dir
    if run.exists() and not run.is_dir():
        raise ValueError(f"--out {run} is a file, not a run directory; choose a directory.")
    check_creatable(run)
    marker = RUN_FILE if config.seeds == 1 else GROUP_FILE
    is_run = (run / RUN_FILE).is_file() or (run / GROUP_FILE).is_file()
    if config.resume:
        if _is_empty(run):
            state = "missing" if not run.exists() else "empty"
            raise ValueError(f"--resume needs an existing run, but {run} is {state}.")
        if not (run / marker).is_file():
            what = "training run" if config.seeds == 1 else "--seeds group of runs"
            raise ValueError(f"--resume: {run} holds no {what} (no {marker}).")
        diff = _config_diff(_stored_config(run, marker), config)
        if diff:
            raise ValueError(
                f"{run} holds a run with a different configuration ({'; '.join(diff)}); "
                "resume it with the same options or choose another --out."
            )
        return run
    if _is_empty(run):
        return run
    if not is_run:
        raise ValueError(
            f"{run} is not empty and holds no training run; choose a new or empty --out "
            "(--overwrite replaces only training runs)."
        )
    if not config.overwrite:
        raise ValueError(
            f"{run} already holds a training run; pass --resume to continue it or "
            "--overwrite to replace it."
        )
    return run


# --------------------------------------------------------------------------------------
# The environment and the policy controller of a structure
# --------------------------------------------------------------------------------------


def make_env(config: TrainConfig) -> TrackingEnv:
    """The tracking environment of ``config.controller`` (jaxtrack.env)."""
    return TrackingEnv(config.env, config.controller)


def policy_builder(config: TrainConfig) -> Callable[[Any], Any]:
    """``build(actor_params) -> Controller`` for ``config.controller``. Every controller
    it builds shares the same static parts (environment settings, actor module), so the
    rollouts of successive parameters reuse one compilation."""
    from jaxtrack.controllers.policy import policy_controller
    from jaxtrack.rl.networks import Actor

    env = make_env(config)
    actor = Actor(hidden_sizes=config.td3.hidden_sizes, action_size=env.action_size)

    def build(actor_params: Any) -> Any:
        return policy_controller(env.structure, actor.apply, actor_params, env.config)

    return build


def policy_from_params(config: TrainConfig, actor_params: Any) -> Any:
    """The :class:`Controller` that runs ``actor_params`` as ``config.controller``."""
    return policy_builder(config)(actor_params)


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------


def _template(trainer: Trainer, seed: int) -> Any:
    return jax.eval_shape(trainer.init, jax.random.key_data(jax.random.key(seed)))


def no_checkpoint(run: Path) -> str:
    """Why ``run`` holds no checkpoint step, and what to do (one sentence, no period)."""
    aside = run / "corrupt_checkpoints"
    quarantined = sorted(p.name for p in aside.iterdir()) if aside.is_dir() else []
    if quarantined:
        return (
            f"{run} holds no checkpoint: every one was found corrupt and quarantined as "
            f"{', '.join(str(aside / q) for q in quarantined)}; start it again with train.py "
            "--overwrite or train into another --out"
        )
    return (
        f"{run} holds no checkpoint (the run stopped before its first one); start it again "
        "with train.py --overwrite"
    )


def check_resumable(run: Path) -> int:
    """Before any JAX or orbax work: the newest checkpoint step whose files match their
    manifest, and ``metrics.csv`` complete up to it (:func:`jaxtrack.rl.train.metrics_damage`).
    ``ValueError`` (one sentence) if there is no checkpoint, every one is damaged (nothing
    is moved then), or metrics.csv is damaged."""
    from jaxtrack.rl import metrics_damage, verify_step

    directory = run / "checkpoints"
    names = [p.name for p in directory.iterdir()] if directory.is_dir() else []
    steps = sorted(int(n) for n in names if n.isdigit() and (directory / n).is_dir())
    if not steps:
        raise ValueError(no_checkpoint(run) + ".")
    problems = []
    for step in reversed(steps):
        try:
            verify_step(directory / str(step))
        except CorruptCheckpointError as e:
            problems.append(f"step {step}: {e}")
            continue
        damage = metrics_damage(run / "metrics.csv", step)
        if damage is not None:
            raise ValueError(damage + ".")
        return step
    raise ValueError(
        f"every checkpoint in {directory} is truncated or corrupt ({'; '.join(problems)}); "
        "nothing was moved: start the run again with train.py --overwrite or train into "
        "another --out."
    )


def check_checkpoint_shapes(run: Path, trainer: Trainer, seed: int, controller: str) -> int:
    """The newest checkpoint step; ``ValueError`` if there is none or its arrays do not fit
    ``trainer`` (a checkpoint of another structure, network or robot configuration).

    Reads only the step's metadata, so a mismatch leaves the checkpoint where it is (the
    engine's restore would set it aside as corrupt)."""
    import orbax.checkpoint as ocp

    ckpt = Checkpointer(run, trainer.config)
    try:
        steps = ckpt.steps()
    finally:
        ckpt.close()
    if not steps:
        raise ValueError(no_checkpoint(run) + ".")
    step_dir = ckpt.step_dir(steps[-1])
    try:
        # the handler's metadata: the step's _CHECKPOINT_METADATA is the manager's, one
        # level up, where a StandardCheckpointer would warn that it misses it
        handler = ocp.StandardCheckpointHandler()
        with quiet_orbax():
            meta = handler.metadata(step_dir / "state")
        handler.close()
        stored = {k: tuple(v.shape) for k, v in dict(meta).items()}
    except Exception:  # unreadable: the engine's restore sets it aside and says so
        return steps[-1]
    leaves = jax.tree_util.tree_leaves(_template(trainer, seed))
    # zero-size leaves are not stored (jaxtrack.rl.checkpoint)
    wanted = {f"leaf_{i:05d}": tuple(x.shape) for i, x in enumerate(leaves) if math.prod(x.shape)}
    if stored != wanted:
        raise ValueError(
            f"checkpoint {step_dir} does not fit a {controller!r} run with this "
            "configuration (it was written by another structure, network or robot "
            "configuration); use the run directory it came from."
        )
    return steps[-1]


def load_run(run_dir: str | os.PathLike, *, controller: str | None = None) -> LoadedRun:
    """Config and actor parameters of a run, from its newest valid checkpoint.

    ``controller``, if given, must be the run's structure. Raises ``ValueError`` (one
    sentence) if ``run_dir`` is not a run or its checkpoint is missing, corrupt or
    written by another structure or configuration. A corrupt newest step is set aside
    by the engine (with a warning) and the previous one used (docs/RL.md).
    """
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise ValueError(f"{run} is a file, not a run directory.")
    if not run.is_dir():
        raise ValueError(f"{run} is not a run directory (it does not exist).")
    if (run / GROUP_FILE).is_file():
        group = _stored_config(run, GROUP_FILE)
        raise ValueError(
            f"{run} holds {group.seeds} runs trained together (train.py --seeds); name one "
            f"of them, e.g. {run / f'seed-{group.seed}'}."
        )
    if not (run / RUN_FILE).is_file():
        raise ValueError(f"{run} is not a training run (it has no {RUN_FILE}).")
    config = _stored_config(run)
    if controller is not None and controller != config.controller:
        raise ValueError(f"{run} holds a {config.controller!r} run, not a {controller!r} one.")
    try:
        check_config(dataclasses.replace(config, resume=False, overwrite=False))
    except ValueError as e:  # in the file's words: the user passed no such flag
        field = re.sub(r"--([\w.-]+)", lambda m: m[1].replace("-", "_"), str(e), count=1)
        raise ValueError(f"{run / RUN_FILE}: {field}") from None
    model = not (run / "checkpoints").exists() and (
        (run / ACTOR_FILE).exists() or "exported_from" in json.loads((run / RUN_FILE).read_text())
    )
    actor = b""
    if model:  # file checks before the JAX setup below
        try:
            actor = (run / ACTOR_FILE).read_bytes()
        except FileNotFoundError:
            raise ValueError(
                f"{run} is an exported model without its {ACTOR_FILE}; export it again "
                f"(python -m jaxtrack.export RUN {run})."
            ) from None
        except OSError as e:
            raise ValueError(f"{run / ACTOR_FILE} cannot be read ({e.strerror or e}).") from None
        _check_msgpack(run, actor)
    trainer = make_train(config.td3_config(), make_env(config))
    if model:
        return _load_model(run, config, trainer, actor)
    check_checkpoint_shapes(run, trainer, config.seed, config.controller)
    ckpt = Checkpointer(run, trainer.config)
    try:
        restored = ckpt.restore_latest(_template(trainer, config.seed))
    except CorruptCheckpointError as e:
        raise ValueError(f"{run}: {e}") from None
    finally:
        ckpt.close()
    if restored is None:
        raise ValueError(f"{run} holds no valid checkpoint.")
    step, state = restored
    return LoadedRun(run, config, jax.tree_util.tree_map(jnp.asarray, state.actor_params), step)


def _check_msgpack(run: Path, data: bytes) -> None:
    """Refuse an actor file that is not msgpack at all (truncated, foreign), before JAX."""
    from flax import serialization

    try:
        serialization.msgpack_restore(data)
    except Exception as e:  # msgpack's errors of a damaged or foreign file
        raise ValueError(f"{run / ACTOR_FILE} is not a readable actor of this run ({e}).") from None


def _load_model(run: Path, config: TrainConfig, trainer: Trainer, data: bytes) -> LoadedRun:
    """An exported model: the actor parameters of :data:`ACTOR_FILE` (its bytes ``data``),
    checked against the shapes of the run's configuration."""
    from flax import serialization

    template = _template(trainer, config.seed).agent.actor_params
    try:
        params = serialization.from_bytes(template, data)
    except Exception as e:  # msgpack or structure errors of a damaged or foreign file
        raise ValueError(f"{run / ACTOR_FILE} is not a readable actor of this run ({e}).") from None
    shapes = jax.tree_util.tree_map(lambda x: (tuple(x.shape), str(x.dtype)), params)
    wanted = jax.tree_util.tree_map(lambda x: (tuple(x.shape), str(x.dtype)), template)
    if shapes != wanted:
        raise ValueError(
            f"{run / ACTOR_FILE} does not fit a {config.controller!r} run with this "
            "configuration (another structure or network); export it again from its run."
        )
    step = json.loads((run / RUN_FILE).read_text()).get("exported_from_chunk", 0)
    return LoadedRun(run, config, jax.tree_util.tree_map(jnp.asarray, params), int(step))


def export_model(run_dir: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write the small, loadable form of a run into ``out``: its ``train_config.json``
    (with the chunk it came from) and the actor parameters (:data:`ACTOR_FILE`), not the
    replay buffer, critics or optimiser states. :func:`load_run`, ``evaluate.py`` and the
    notebook take the result like the run itself. ``out`` must be new or empty."""
    from flax import serialization

    target = Path(out)
    check_new_directory(target)  # before the load: only file-system checks
    loaded = load_run(run_dir)
    target.mkdir(parents=True, exist_ok=True)
    payload = {**loaded.config.to_dict(), "out": None, "exported_from_chunk": loaded.step}
    payload["exported_from"] = str(Path(run_dir))
    (target / ACTOR_FILE).write_bytes(serialization.to_bytes(loaded.actor_params))
    write_json_atomic(target / RUN_FILE, payload)
    return target


def check_robot(loaded: LoadedRun, robot: RobotParams) -> None:
    """Refuse (one sentence) a run trained for another robot than ``robot``."""
    trained_for = loaded.config.env.robot_params()
    if trained_for != robot:
        diff = [
            f"{f.name} {getattr(trained_for, f.name)!r} vs {getattr(robot, f.name)!r}"
            for f in dataclasses.fields(robot)
            if getattr(trained_for, f.name) != getattr(robot, f.name)
        ]
        raise ValueError(
            f"{loaded.run_dir} was trained for another robot configuration ({'; '.join(diff)}) "
            "than the one simulated here; evaluate it on its own robot."
        )


def policy(run_dir: str | os.PathLike, robot: RobotParams | None = None) -> Any:
    """The trained policy of a run as a :class:`~jaxtrack.controllers.base.Controller`;
    with ``robot``, refused unless the run was trained for that robot."""
    loaded = load_run(run_dir)
    if robot is not None:
        check_robot(loaded, robot)
    controller = policy_from_params(loaded.config, loaded.actor_params)
    return controller


# --------------------------------------------------------------------------------------
# Validation RMSE and the final comparison
# --------------------------------------------------------------------------------------


def validation_set(count: int, robot: Any = None) -> tuple[Any, jax.Array, jax.Array]:
    """``count`` fixed training references (batched), offsets and robot keys."""
    from jaxtrack.references import training_reference
    from jaxtrack.rollout import random_offsets

    root = jax.random.fold_in(jax.random.key(0), zlib.crc32(VALIDATION_KEY_TAG.encode()))
    k_ref, k_off, k_rob = jax.random.split(root, 3)
    refs = jax.vmap(lambda k: training_reference(k, robot))(jax.random.split(k_ref, count))
    return refs, random_offsets(k_off, count), jax.random.split(k_rob, count)


def make_validator(config: TrainConfig) -> Callable[[Any], dict[str, float]]:
    """``validate(actor_params) -> {val_rmse, val_rmse_<scenario>}`` (m), mean over the
    fixed validation references, on the dynamic plant."""
    from jaxtrack import disturbances as dist
    from jaxtrack import metrics
    from jaxtrack.rollout import simulate

    build = policy_builder(config)
    refs, offsets, keys = validation_set(config.validation_references, config.env.robot_params())
    chosen = [dist.scenario(s) for s in VALIDATION_SCENARIOS]
    template = dist.union_flags(chosen)
    n = config.validation_references

    def validate(actor_params: Any) -> dict[str, float]:
        controller = build(actor_params)
        out: dict[str, float] = {}
        for sc in chosen:
            rollout = simulate(
                controller,
                refs,
                duration=config.validation_duration,
                plant="dynamic",
                scenario=dist.as_superset(sc, template),
                initial_offset=offsets,
                robots=n,
                robot=config.env.robot_params(),
                batched_reference=True,
                robot_keys=keys,
            )
            per_robot = metrics.summarize(rollout)
            rmse = np.asarray(per_robot["rmse"], np.float64)
            # a diverged robot counts as a failure, never as a good score
            rmse = np.where(np.asarray(per_robot["diverged"]), np.inf, rmse)
            out[f"val_rmse_{sc.name}"] = float(np.mean(rmse))
        out["val_rmse"] = float(np.mean([out[f"val_rmse_{s}"] for s in VALIDATION_SCENARIOS]))
        return out

    return validate


def compare(
    trained: Any,
    baselines: Sequence[str],
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    name: str = "trained",
) -> list[dict]:
    """Per cell: RMSE of ``trained`` and of each baseline, and the paired per-robot ratio
    RMSE(trained) / RMSE(baseline) (mean and 95 % CI over robots), on the feasible
    circle and figure-eight, nominal and noise, with evaluate.py's draws."""
    return compare_all({name: trained}, baselines, robots, duration, seed)[name]


def compare_all(
    trained: dict[str, Any],
    baselines: Sequence[str],
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    robot: RobotParams | None = None,
) -> dict[str, list[dict]]:
    """:func:`compare` for several trained controllers (name -> controller) in one sweep:
    the baselines are simulated once, on the same draws as every trained one, on ``robot``
    (default Table 1's)."""
    from jaxtrack.controllers import REGISTRY
    from jaxtrack.evaluation import sweep

    clash = sorted(set(trained) & set(baselines))
    if clash:
        raise ValueError(f"trained controllers may not be named like a baseline: {clash}.")
    controllers = {**trained, **{b: REGISTRY[b]() for b in baselines}}
    result = sweep(
        controllers,
        references=COMPARISON_REFERENCES,
        variants=("feasible",),
        scenarios=COMPARISON_SCENARIOS,
        robots=robots,
        duration=duration,
        seed=seed,
        robot=robot,
    )

    cells = {(c.controller, c.reference, c.scenario): c for c in result.cells}
    out: dict[str, list[dict]] = {}
    for name in trained:
        rows = out.setdefault(name, [])
        for reference in COMPARISON_REFERENCES:
            for scenario in COMPARISON_SCENARIOS:
                ours = comparison.per_robot(cells[(name, reference, scenario)])
                row: dict[str, Any] = {
                    "reference": reference,
                    "scenario": scenario,
                    "rmse": {name: comparison.summary(ours)},
                    "ratio": {},
                }
                theirs = {
                    b: comparison.per_robot(cells[(b, reference, scenario)]) for b in baselines
                }
                row["ratio_of_means"] = {}
                for b in baselines:
                    row["rmse"][b] = comparison.summary(theirs[b])
                    row["ratio"][b] = comparison.paired_ratio(ours, theirs[b])
                    row["ratio_of_means"][b] = comparison.ratio_of_means(ours, theirs[b])
                # the lowest mean RMSE: the statistic of the verdict's ratio of means
                row["best_baseline"] = comparison.best_baseline(theirs, baselines)
                rows.append(row)
    return out


def comparison_verdict(rows: list[dict], name: str) -> str:
    """One sentence: ``name`` against the best baseline of each cell of :func:`compare`'s
    rows, by the ratio of mean RMSE and its 95 % CI (:func:`jaxtrack.comparison.verdict`)."""

    cells = [
        (
            f"{r['reference']}/{r['scenario']}",
            r["best_baseline"],
            r["ratio_of_means"][r["best_baseline"]],
        )
        for r in rows
        if r.get("best_baseline") is not None
    ]
    return comparison.verdict(name, cells)


def comparison_table(rows: list[dict], name: str) -> str:
    """The comparison as Markdown, one row per cell: the RMSE (mm) of ``name`` and of the
    best baseline of the cell (lowest mean RMSE), their ratio of mean RMSE with its 95 % CI
    (the verdict's statistic) and, beside it, the mean per-robot ratio. Every baseline's
    numbers are in ``summary.json``."""

    if not rows:
        return ""
    head = [
        "cell",
        f"{name} RMSE (mm)",
        "best baseline RMSE (mm)",
        "ratio of mean RMSE [95 % CI]",
        "mean per-robot ratio [95 % CI]",
        "verdict",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]

    def mm(e: dict) -> str:
        return "n/a" if not math.isfinite(e["mean"]) else f"{1000 * e['mean']:.2f}"

    for r in rows:
        best = r.get("best_baseline")
        cells = [f"{r['reference']} / {r['scenario']}", mm(r["rmse"][name])]
        if best is None:
            cells += ["n/a"] * 4
        else:
            entry = r["ratio_of_means"][best]
            cells += [
                f"{mm(r['rmse'][best])} ({best})",
                comparison.interval_text(entry),
                comparison.ratio_text(r["ratio"][best]),
                comparison.SHORT_VERDICTS[comparison.verdict_of(entry)],
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: 0o666 less the process's umask (read
    from /proc on Linux; elsewhere by setting it, strictly, and putting it back at once)."""
    try:
        with open("/proc/self/status") as status:
            line = next(x for x in status if x.startswith("Umask:"))
        umask = int(line.split()[1], 8)
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0o777)
        os.umask(umask)
    return 0o666 & ~umask


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write JSON via a temporary file and a rename (a crash never leaves half a file),
    with the mode of any other file the run writes (tempfile's own is 0600)."""
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        json.dump(payload, f, indent=2, default=_json_default)
        f.write("\n")
        os.fchmod(f.fileno(), new_file_mode())
    os.replace(f.name, path)


def _json_default(x: Any) -> Any:
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def read_metrics(run: Path) -> list[dict[str, float]]:
    """metrics.csv as floats (blank cells as NaN)."""
    import csv

    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [
            {k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def plot_learning_curve(
    rows: list[dict[str, float]],
    path: Path,
    title: str,
    zero_action: dict[str, float] | None = None,
) -> Path:
    """Mean episode return and validation RMSE against environment steps (PNG), with the
    validation RMSE of the zero action (``zero_action``, the structure's fixed-gain
    controller) as a dashed line. Drawn on a bare :class:`matplotlib.figure.Figure`, so it
    neither needs nor changes a backend (a notebook that trains keeps its inline figures)."""
    from matplotlib.figure import Figure

    steps = np.array([r["env_steps"] for r in rows])
    ret = np.array([r["mean_episode_return"] for r in rows])
    val = np.array([r.get("val_rmse", math.nan) for r in rows])
    fig = Figure(figsize=(7, 6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ok = np.isfinite(ret)
    ax1.plot(steps[ok], ret[ok], "-", lw=1.2)
    ax1.set_ylabel("mean episode return (reward units)")
    ax1.grid(alpha=0.3)
    ax1.set_title(title)
    for field, label in (("val_rmse_nominal", "nominal"), ("val_rmse_noise", "noise")):
        v = np.array([r.get(field, math.nan) for r in rows])
        ok = np.isfinite(v)
        if ok.any():
            ax2.plot(steps[ok], 1000 * v[ok], "o-", ms=3, label=label)
    ok = np.isfinite(val)
    if ok.any():
        ax2.plot(steps[ok], 1000 * val[ok], "k.-", lw=1.5, label="mean")
    if zero_action is not None:
        ax2.axhline(1000 * zero_action["val_rmse"], color="0.3", ls="--", label="zero action, mean")
    if ok.any() or zero_action is not None:
        ax2.legend(loc="best", ncols=2, fontsize=8, framealpha=0.9)
    ax2.set_ylabel("validation RMSE (mm)")
    ax2.set_xlabel("environment steps (decision intervals)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------------------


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
    if config.overwrite and not _is_empty(run):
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
    shapes = _template(plan.single, 0).agent.actor_params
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

    def extra(actor_params: Any, row: dict[str, float]) -> dict[str, float]:
        chunk = int(row["chunk"])
        if not first_chunk:
            first_chunk.append(chunk)
        if chunk % config.validate_every and chunk != last_chunk:
            return {}
        t0 = time.perf_counter()
        out = plan.validate(jax.tree_util.tree_map(jnp.copy, actor_params))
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
            extra_metrics=lambda i, agent, row: extra(agent.actor_params, row),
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
            extra_metrics=lambda st, row: extra(st.actor_params, row),
            extra_fields=VALIDATION_FIELDS,
        )
        actors = [jax.tree_util.tree_map(jnp.asarray, state.actor_params)]
    train_wall = time.perf_counter() - started

    names = [f"{a.controller}-seed{a.seed}" if config.seeds > 1 else a.controller for a in agents]
    comparisons: dict[str, list[dict]] = {}
    final_s = 0.0
    if config.final_evaluation:
        t0 = time.perf_counter()
        cells = len(COMPARISON_REFERENCES) * len(COMPARISON_SCENARIOS)
        status(
            f"final comparison: {len(names)} trained + {len(config.baselines)} baseline "
            f"controllers x {cells} cells x {config.eval_robots} robots x "
            f"{config.eval_duration:g} s (this compiles and simulates every controller; "
            "minutes at the default size)..."
        )
        comparisons = compare_all(
            {n: policy_from_params(config, p) for n, p in zip(names, actors, strict=True)},
            config.baselines,
            config.eval_robots,
            config.eval_duration,
            config.eval_seed,
            config.env.robot_params(),
        )
        final_s = time.perf_counter() - t0
        status(f"final comparison done in {final_s:.0f} s")
    results = []
    for agent, name, actor_params in zip(agents, names, actors, strict=True):
        agent_run = agent.run_dir
        rows = read_metrics(agent_run)
        plot_learning_curve(
            rows,
            agent_run / CURVE_FILE,
            f"{agent.controller}, seed {agent.seed}, {agent.num_envs} envs",
            zero_action,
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
            log(comparison_table(comparisons[name], name))
            summary["verdict"] = comparison_verdict(comparisons[name], name)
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
