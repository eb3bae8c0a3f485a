"""The run a notebook inspects: the user's own, else the shipped model, else a small one
trained now (``notebooks/learned_gains.ipynb``; :mod:`jaxtrack.inspection` reads it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxtrack.env import EnvConfig
from jaxtrack.learned.config import TrainConfig
from jaxtrack.learned.driver import train
from jaxtrack.learned.store import RUN_FILE, load_run

#: Where the notebook looks for a trained hybrid, in order: the user's own run, which the
#: README's main command (``python train.py --num-envs 512``) writes, then the shipped one.
DEFAULT_RUNS = ("runs/hybrid-seed0", "models/hybrid-seed0")


def small_train_config(out: Any, tiny: bool = False) -> TrainConfig:
    """A small ``hybrid`` :class:`jaxtrack.learned.TrainConfig` writing to ``out``: about
    a minute on 2 CPU cores (``tiny``: a few seconds of training, for the test suite). Its
    policy is barely trained; it shows the machinery, not the trained agent."""
    envs, chunks, chunk = (4, 2, 10) if tiny else (32, 30, 50)
    base = TrainConfig()
    return TrainConfig(
        controller="hybrid",
        out=Path(out),
        validate_every=chunks,
        validation_references=2,
        validation_duration=2.0,
        final_evaluation=False,
        progress=False,
        td3=dataclasses.replace(
            base.td3,
            num_envs=envs,
            total_steps=envs * chunk * chunks,
            hidden_sizes=(32, 32) if tiny else (64, 64),
            learning_starts=envs * chunk,
            batch_size=16 if tiny else 128,
            buffer_size=envs * chunk * chunks,
            steps_per_chunk=chunk,
            checkpoint_every=chunks,
        ),
        env=EnvConfig(episode_seconds=2.0 if tiny else 10.0),
    )


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def run_to_inspect(run_dir: Any = None, tiny: bool = False, log: Any = print) -> Path:
    """The run directory to inspect: ``run_dir`` if given (it must hold a run), else the
    first of :data:`DEFAULT_RUNS` (relative to the working directory, then to the
    repository) that holds a run, else a small run trained now into
    ``runs/notebook-small`` of the repository (:func:`small_train_config`; reused while
    it loads, ``runs/notebook-tiny`` with ``tiny``)."""
    if run_dir is not None:
        if not (Path(run_dir) / RUN_FILE).is_file():
            raise ValueError(f"{run_dir} is not a training run (it has no {RUN_FILE}).")
        return Path(run_dir)
    for root in (Path.cwd(), _repo_root()):
        for candidate in DEFAULT_RUNS:
            if (root / candidate / RUN_FILE).is_file():
                return root / candidate
    out = _repo_root() / "runs" / ("notebook-tiny" if tiny else "notebook-small")
    where = " or ".join(DEFAULT_RUNS)
    if (out / RUN_FILE).is_file():
        try:
            load_run(out, controller="hybrid")
            log(f"No trained hybrid in {where}; using the small run in {out} (barely trained).")
            return out
        except ValueError:
            pass  # written by an older version: train it again
    log(
        f"No trained hybrid in {where}: training a small one in {out} "
        "(barely trained; run the README's training command for the real agent)."
    )
    config = dataclasses.replace(small_train_config(out, tiny), overwrite=out.exists())
    train(config, log=lambda _: None)
    return out
