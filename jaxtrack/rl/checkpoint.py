"""Orbax checkpoints of the whole training state, atomic, verified, keeping the last few.

Resume restores everything, and a damaged checkpoint is detected with a clear message
(docs/RL.md, "Checkpoints and exact resume"; docs/DESIGN.md, "Bad input and NaN
handling"). Layout under ``<run_dir>/checkpoints/``::

    <step>/state/...        orbax StandardSave of the flattened TrainState leaves
    <step>/config/...       orbax JsonSave of the TD3Config
    <step>/manifest.json    sha256 and size of every file above, written last, atomically

Orbax writes a step into a temporary directory and renames it when complete, so a crash
while writing never leaves a half-written step nor touches the previous ones; such a
leftover temporary directory is deleted when a :class:`Checkpointer` is created (before it
returns, not in orbax's background thread). The manifest adds a check against later
damage (a truncated, altered or deleted file): a step whose manifest is missing or does
not match is moved to ``<run_dir>/corrupt_checkpoints/`` with a warning, the manager
forgets it, and the previous step is used, so the resumed run saves that step again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import shutil
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxtrack.rl.config import TD3Config

MANIFEST = "manifest.json"


@contextlib.contextmanager
def quiet_orbax() -> Iterator[None]:
    """Silence orbax's own log lines (absl WARNING/ERROR) while reading checkpoints whose
    failures this module reports itself, in one sentence or a warning."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


class CorruptCheckpointError(RuntimeError):
    """A checkpoint step failed verification or could not be read."""


def _file_digests(step_dir: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for path in sorted(step_dir.rglob("*")):
        if path.is_file() and path.name != MANIFEST:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda f=f: f.read(1 << 20), b""):
                    h.update(block)
            out[str(path.relative_to(step_dir))] = [path.stat().st_size, h.hexdigest()]
    return out


def _remove_unfinished_steps(directory: Path) -> None:
    """Delete the temporary directories of saves that never finished (a kill mid-write)."""
    if directory.is_dir():
        for path in directory.iterdir():
            if ocp.path.step.TMP_DIR_SUFFIX in path.name and path.is_dir():
                shutil.rmtree(path)


def _config_diff(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    # a setting added after the checkpoint was written takes its default there
    stored = {**TD3Config().to_dict(), **stored}
    keys = sorted(set(stored) | set(current))
    return [
        f"{k}: {stored.get(k, '<missing>')!r} vs {current.get(k, '<missing>')!r}"
        for k in keys
        if stored.get(k) != current.get(k)
    ]


def verify_step(step_dir: Path) -> None:
    """Check one step's files against its manifest (sizes and sha256; no orbax, no JAX):
    ``CorruptCheckpointError`` saying what is wrong."""
    path = step_dir / MANIFEST
    if not path.is_file():
        raise CorruptCheckpointError("its manifest is missing, so it was never completed")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CorruptCheckpointError(f"its manifest is unreadable ({e})") from e
    actual = _file_digests(step_dir)
    expected = manifest.get("files", {})
    for name, (size, digest) in expected.items():
        if name not in actual:
            raise CorruptCheckpointError(f"file {name} is missing")
        if actual[name][0] != size:
            raise CorruptCheckpointError(
                f"file {name} has {actual[name][0]} bytes instead of {size} (truncated?)"
            )
        if actual[name][1] != digest:
            raise CorruptCheckpointError(f"file {name} does not match its checksum")


class Checkpointer:
    """Save and restore :class:`~jaxtrack.rl.loop.TrainState` pytrees for one config."""

    def __init__(self, run_dir: str | os.PathLike, config: TD3Config) -> None:
        self.run_dir = Path(run_dir)
        self.directory = self.run_dir / "checkpoints"
        self.config = config
        _remove_unfinished_steps(self.directory)
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocp.checkpoint_managers.LatestN(n=config.keep_checkpoints),
            enable_async_checkpointing=False,
            create=True,
            # orbax would remove them in a background thread that races whatever comes
            # next; _remove_unfinished_steps above has already done it, synchronously
            cleanup_tmp_directories=False,
        )
        self.manager = ocp.CheckpointManager(
            self.directory.absolute(), options=options, item_names=("state", "config")
        )

    def steps(self) -> list[int]:
        """Finalised checkpoint steps, oldest first."""
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def step_dir(self, step: int) -> Path:
        """Directory of one step."""
        return self.directory / str(step)

    def save(self, step: int, state: Any) -> None:
        """Write ``state`` as checkpoint ``step`` (blocking), then its manifest.

        Raises ``ValueError`` if ``step`` is not newer than the newest step on disk.
        """
        leaves = jax.tree_util.tree_leaves(state)
        # orbax cannot store zero-size arrays (e.g. a zero-latency delay line): they are
        # left out and rebuilt from the template's shape on restore
        items = {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves) if np.size(x)}
        saved = self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(items),
                config=ocp.args.JsonSave(self.config.to_dict()),
            ),
        )
        self.manager.wait_until_finished()
        if not saved:
            raise ValueError(
                f"checkpoint step {step} was not written because {self.directory} already "
                f"holds step {self.manager.latest_step()}; steps must increase."
            )
        step_dir = self.step_dir(step)
        manifest = {"step": step, "num_leaves": len(leaves), "files": _file_digests(step_dir)}
        tmp = step_dir / (MANIFEST + ".tmp")
        with open(tmp, "w") as f:
            json.dump(manifest, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, step_dir / MANIFEST)

    def _verify(self, step: int) -> None:
        verify_step(self.step_dir(step))

    def _set_aside(self, step: int, reason: str, fallback: str) -> None:
        stamp = int(time.time())
        aside = self.run_dir / "corrupt_checkpoints" / f"{step}-{stamp}"
        n = 1
        while aside.exists():  # the same step damaged twice within a second
            aside = aside.with_name(f"{step}-{stamp}-{n}")
            n += 1
        aside.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.step_dir(step)), str(aside))
        # the manager caches its list of steps: without this it would still count the
        # moved step as saved and skip saving that step again
        self.manager.reload()
        warnings.warn(
            f"checkpoint {self.step_dir(step)} is truncated or corrupt ({reason}); it was "
            f"moved to {aside} and {fallback}.",
            RuntimeWarning,
            stacklevel=3,
        )

    def discard_after(self, step: int) -> None:
        """Delete every checkpoint newer than ``step`` (e.g. to line up a batch of agents)."""
        for s in self.steps():
            if s > step:
                self.manager.delete(s)
        self.manager.reload()

    def restore_latest(self, template: Any, at_most: int | None = None) -> tuple[int, Any] | None:
        """The newest valid checkpoint as ``(step, state)``, or ``None`` if there is none.

        ``template`` is a pytree (arrays or ``jax.ShapeDtypeStruct``) with the structure of
        the saved state; ``at_most`` ignores steps newer than it. Raises ``ValueError`` if
        the checkpoint was written by another configuration, and ``CorruptCheckpointError``
        if steps exist but none is valid.
        """
        steps = [s for s in self.steps() if at_most is None or s <= at_most]
        if not steps:
            return None
        leaves, treedef = jax.tree_util.tree_flatten(template)
        abstract = {
            f"leaf_{i:05d}": np.zeros(x.shape, x.dtype)
            for i, x in enumerate(leaves)
            if math.prod(x.shape)
        }
        for k, step in enumerate(reversed(steps)):
            remaining = len(steps) - k - 1
            fallback = (
                f"the previous checkpoint (step {steps[remaining - 1]}) is used"
                if remaining
                else "no earlier checkpoint is left"
            )
            try:
                self._verify(step)
                with quiet_orbax():
                    stored = self.manager.restore(
                        step, args=ocp.args.Composite(config=ocp.args.JsonRestore())
                    )["config"]
            except Exception as e:  # any read failure means corruption
                self._set_aside(step, str(e), fallback)
                continue
            diff = _config_diff(stored, self.config.to_dict())
            if diff:
                raise ValueError(
                    f"checkpoint {self.step_dir(step)} was written by a different "
                    f"configuration ({'; '.join(diff)}); resume with the same TD3Config "
                    "or use a new run directory."
                )
            try:
                with quiet_orbax():
                    restored = self.manager.restore(
                        step,
                        args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)),
                    )["state"]
                out = []
                for i, ref in enumerate(leaves):
                    if not math.prod(ref.shape):
                        out.append(np.zeros(ref.shape, ref.dtype))
                        continue
                    arr = np.asarray(restored[f"leaf_{i:05d}"])
                    if arr.shape != tuple(ref.shape) or arr.dtype != ref.dtype:
                        raise CorruptCheckpointError(
                            f"leaf {i} has shape {arr.shape} {arr.dtype}, expected "
                            f"{tuple(ref.shape)} {ref.dtype}"
                        )
                    out.append(arr)
            except Exception as e:
                self._set_aside(step, str(e), fallback)
                continue
            return step, jax.tree_util.tree_unflatten(treedef, out)
        raise CorruptCheckpointError(
            f"no valid checkpoint is left in {self.directory}: every step was truncated or "
            "corrupt (see the warnings); start a new run."
        )

    def close(self) -> None:
        """Release the orbax manager."""
        self.manager.close()
