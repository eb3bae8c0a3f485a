"""A run directory on disk: its files, the checks before a run starts or resumes, loading
a run (or an exported model) as a controller, and exporting the small model.

A run directory holds::

    train_config.json   the resolved TrainConfig (what --resume and load_run check)
    config.json         the engine's TD3Config
    metrics.csv         one row per chunk (the engine's columns) plus the validation RMSE
    checkpoints/        the engine's orbax checkpoints (exact resume)
    best_actor.msgpack  the actor of the best validation so far, its chunk and RMSE
                        (model selection: what load_run, the comparison and export use)
    learning_curve.png  return and validation RMSE against environment steps
    summary.json        final metrics, timings and the paired comparison with baselines

A ``--seeds K`` group directory holds ``train_group.json`` and one run per agent in
``seed-<s>/``. An exported model (:func:`export_model`) holds ``train_config.json`` and
``actor.msgpack`` only.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization

from jaxtrack.controllers.base import Controller
from jaxtrack.learned.config import RUNTIME_FIELDS, TrainConfig, check_config
from jaxtrack.learned.policy import make_env, policy_from_params
from jaxtrack.paths import check_creatable, check_new_directory, write_atomic
from jaxtrack.rl import (
    Checkpointer,
    CorruptCheckpointError,
    Trainer,
    make_train,
    metrics_damage,
    quiet_orbax,
    verify_step,
)
from jaxtrack.robot import RobotParams

#: Marks a run directory: the resolved configuration.
RUN_FILE = "train_config.json"
#: Marks a group directory of ``--seeds K`` (K > 1) runs; each agent is a run in ``seed-<s>/``.
GROUP_FILE = "train_group.json"
#: The actor parameters of an exported model (:func:`export_model`), flax msgpack.
ACTOR_FILE = "actor.msgpack"
#: Model selection: the actor with the lowest validation RMSE so far, with its chunk and
#: RMSE, in one flax msgpack (one atomic write, so the three always belong together).
BEST_FILE = "best_actor.msgpack"
#: Which actor of a run :func:`load_run` returns: the best validated one (when the run has
#: :data:`BEST_FILE`) or the newest checkpoint's.
CHECKPOINTS = ("best", "last")
SUMMARY_FILE = "summary.json"
CURVE_FILE = "learning_curve.png"


@dataclasses.dataclass
class LoadedRun:
    """A run read back by :func:`load_run`."""

    run_dir: Path
    config: TrainConfig
    actor_params: Any
    step: int
    """Chunks completed at the checkpoint that was loaded."""


def stored_config(run: Path, marker: str = RUN_FILE) -> TrainConfig:
    """The TrainConfig in ``run/marker``; one sentence if it is unreadable or invalid."""
    path = run / marker
    try:
        stored = json.loads(path.read_text())
        return TrainConfig.from_dict(stored)
    except (OSError, json.JSONDecodeError, TypeError, KeyError, AttributeError) as e:
        raise ValueError(f"{path} is not a readable training configuration ({e}).") from None
    except ValueError as e:  # a value the engine's config refuses, in the file's words
        raise ValueError(f"{path}: {e}") from None


def config_diff(stored: TrainConfig, current: TrainConfig) -> list[str]:
    """``field: stored vs current`` for each trained setting that differs."""
    a, b = stored.to_dict(), current.to_dict()
    return [f"{k}: {a[k]!r} vs {b[k]!r}" for k in a if k not in RUNTIME_FIELDS and a[k] != b.get(k)]


def is_empty(path: Path) -> bool:
    """No such path, or an empty directory."""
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
        if is_empty(run):
            state = "missing" if not run.exists() else "empty"
            raise ValueError(f"--resume needs an existing run, but {run} is {state}.")
        if not (run / marker).is_file():
            what = "training run" if config.seeds == 1 else "--seeds group of runs"
            raise ValueError(f"--resume: {run} holds no {what} (no {marker}).")
        diff = config_diff(stored_config(run, marker), config)
        if diff:
            raise ValueError(
                f"{run} holds a run with a different configuration ({'; '.join(diff)}); "
                "resume it with the same options or choose another --out."
            )
        return run
    if is_empty(run):
        return run
    if not is_run:
        raise ValueError(
            f"{run} is not empty and holds no training run; choose a new or empty --out "
            "(--overwrite replaces only training runs)."
        )
    if not config.overwrite:
        if config.algorithm == "apg":  # an apg run does not resume (check_config)
            raise ValueError(
                f"{run} already holds a training run; choose another --out, or pass "
                "--overwrite to replace it (an apg run does not resume)."
            )
        raise ValueError(
            f"{run} already holds a training run; pass --resume to continue it or "
            "--overwrite to replace it."
        )
    return run


def state_template(trainer: Trainer, seed: int) -> Any:
    """The shapes of ``trainer``'s state (no arrays are made)."""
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
    manifest, and ``metrics.csv`` complete up to it (:func:`jaxtrack.rl.metrics_damage`).
    ``ValueError`` (one sentence) if there is no checkpoint, every one is damaged (nothing
    is moved then), or metrics.csv is damaged."""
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
    leaves = jax.tree_util.tree_leaves(state_template(trainer, seed))
    # zero-size leaves are not stored (jaxtrack.rl.checkpoint)
    wanted = {f"leaf_{i:05d}": tuple(x.shape) for i, x in enumerate(leaves) if math.prod(x.shape)}
    if stored != wanted:
        raise ValueError(
            f"checkpoint {step_dir} does not fit a {controller!r} run with this "
            "configuration (it was written by another structure, network or robot "
            "configuration); use the run directory it came from."
        )
    return steps[-1]


def write_best(run: Path, actor_params: Any, chunk: int, val_rmse: float) -> None:
    """Record ``actor_params`` as the run's selected model (:data:`BEST_FILE`)."""
    payload = {"actor": actor_params, "chunk": int(chunk), "val_rmse": float(val_rmse)}
    write_atomic(run / BEST_FILE, serialization.to_bytes(payload))


def read_best(run: Path, template: Any = None) -> dict[str, Any] | None:
    """The selected model's record, ``{"actor", "chunk", "val_rmse"}`` (``actor`` restored
    into ``template``'s structure when given), or ``None`` if the run has none; a damaged
    file is refused in one sentence."""
    path = run / BEST_FILE
    if not path.is_file():
        return None
    try:
        data = path.read_bytes()
        if template is None:
            record = serialization.msgpack_restore(data)
        else:
            target = {"actor": template, "chunk": 0, "val_rmse": 0.0}
            record = serialization.from_bytes(target, data)
        return {"actor": record["actor"], "chunk": int(record["chunk"]),
                "val_rmse": float(record["val_rmse"])}  # fmt: skip
    except Exception as e:  # msgpack or structure errors of a damaged or foreign file
        raise ValueError(
            f"{path} is not a readable selected model of this run ({e}); delete it to use "
            "the newest checkpoint."
        ) from None


def load_run(
    run_dir: str | os.PathLike, *, controller: str | None = None, checkpoint: str = "best"
) -> LoadedRun:
    """Config and actor parameters of a run: with ``checkpoint="best"`` the actor of its
    best validation (:data:`BEST_FILE`, the selected model) if it has one, else (and with
    ``"last"``) that of its newest valid checkpoint.

    ``controller``, if given, must be the run's structure. Raises ``ValueError`` (one
    sentence) if ``run_dir`` is not a run or its checkpoint is missing, corrupt or
    written by another structure or configuration. A corrupt newest step is set aside
    by the engine (with a warning) and the previous one used (docs/RL.md).
    """
    run = Path(run_dir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, got {checkpoint!r}.")
    if run.exists() and not run.is_dir():
        raise ValueError(f"{run} is a file, not a run directory.")
    if not run.is_dir():
        raise ValueError(f"{run} is not a run directory (it does not exist).")
    if (run / GROUP_FILE).is_file():
        group = stored_config(run, GROUP_FILE)
        raise ValueError(
            f"{run} holds {group.seeds} runs trained together (train.py --seeds); name one "
            f"of them, e.g. {run / f'seed-{group.seed}'}."
        )
    if not (run / RUN_FILE).is_file():
        raise ValueError(f"{run} is not a training run (it has no {RUN_FILE}).")
    config = stored_config(run)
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
    trainer = make_train(config.td3, make_env(config))
    if model:
        return _load_model(run, config, trainer, actor)
    if checkpoint == "best":  # the selected model is its own file, whatever the checkpoints
        template = state_template(trainer, config.seed).agent.actor_params
        best = read_best(run, template)
        if best is not None:
            _check_fits(run / BEST_FILE, config, best["actor"], template)
            actor = jax.tree_util.tree_map(jnp.asarray, best["actor"])
            return LoadedRun(run, config, actor, best["chunk"])
    if config.algorithm == "apg":  # no checkpoints: the selected actor is the run's only one
        missing = "it has none yet (no validation finished)" if checkpoint == "best" else ""
        raise ValueError(
            f"{run} is an apg run, whose only actor is its selected one ({BEST_FILE}); "
            + (missing or "load it as the best, not the last checkpoint")
            + "."
        )
    check_checkpoint_shapes(run, trainer, config.seed, config.controller)
    ckpt = Checkpointer(run, trainer.config)
    try:
        restored = ckpt.restore_latest(state_template(trainer, config.seed))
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
    try:
        serialization.msgpack_restore(data)
    except Exception as e:  # msgpack's errors of a damaged or foreign file
        raise ValueError(f"{run / ACTOR_FILE} is not a readable actor of this run ({e}).") from None


def _check_fits(path: Path, config: TrainConfig, params: Any, template: Any) -> None:
    """Refuse (one sentence) actor parameters read from ``path`` whose shapes are not those
    of ``config``'s actor (``template``): another structure or network wrote them."""
    shapes = jax.tree_util.tree_map(lambda x: (tuple(x.shape), str(x.dtype)), params)
    wanted = jax.tree_util.tree_map(lambda x: (tuple(x.shape), str(x.dtype)), template)
    if shapes != wanted:
        raise ValueError(
            f"{path} does not fit a {config.controller!r} run with this configuration "
            "(another structure or network); export it again from its run."
        )


def _load_model(run: Path, config: TrainConfig, trainer: Trainer, data: bytes) -> LoadedRun:
    """An exported model: the actor parameters of :data:`ACTOR_FILE` (its bytes ``data``),
    checked against the shapes of the run's configuration."""
    template = state_template(trainer, config.seed).agent.actor_params
    try:
        params = serialization.from_bytes(template, data)
    except Exception as e:  # msgpack or structure errors of a damaged or foreign file
        raise ValueError(f"{run / ACTOR_FILE} is not a readable actor of this run ({e}).") from None
    _check_fits(run / ACTOR_FILE, config, params, template)
    step = json.loads((run / RUN_FILE).read_text()).get("exported_from_chunk", 0)
    return LoadedRun(run, config, jax.tree_util.tree_map(jnp.asarray, params), int(step))


def export_model(run_dir: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write the small, loadable form of a run into ``out``: its ``train_config.json``
    (with the chunk it came from) and the actor parameters (:data:`ACTOR_FILE`: the selected
    model, the best validation's, where the run has one), not the
    replay buffer, critics or optimiser states. :func:`load_run`, ``evaluate.py`` and the
    notebook take the result like the run itself. ``out`` must be new or empty."""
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


def load_controller(run_dir: str | os.PathLike, robot: RobotParams | None = None) -> Controller:
    """The trained policy of a run (or exported model) as a
    :class:`~jaxtrack.controllers.base.Controller`; with ``robot``, refused unless the run
    was trained for that robot. ``run_dir`` must be a path (``str`` or ``os.PathLike``);
    anything else is refused with one sentence."""
    if not isinstance(run_dir, str | os.PathLike):
        raise TypeError(
            "run_dir must be a path to a run directory of train.py (a str or os.PathLike, "
            f"e.g. 'runs/hybrid'), got {type(run_dir).__name__}."
        )
    loaded = load_run(run_dir)
    if robot is not None:
        check_robot(loaded, robot)
    return policy_from_params(loaded.config, loaded.actor_params)


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write JSON atomically (:func:`jaxtrack.paths.write_atomic`)."""
    write_atomic(path, json.dumps(payload, indent=2, default=_json_default) + "\n")


def _json_default(x: Any) -> Any:
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def read_metrics(run: Path) -> list[dict[str, float]]:
    """metrics.csv as floats (blank cells as NaN)."""
    path = run / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [
            {k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
            for r in csv.DictReader(f)
        ]
