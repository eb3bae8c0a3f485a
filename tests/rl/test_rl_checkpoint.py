"""Checkpoints: kill -9 and resume bit for bit, damaged latest -> previous, config guard."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import chex
import jax
import pytest
from conftest import tiny_config

from jaxtrack.rl import (
    Checkpointer,
    CorruptCheckpointError,
    Pendulum,
    TD3Config,
    Trainer,
    TrainState,
    make_train,
)

REPO = Path(__file__).resolve().parents[2]

CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    import jax
    from conftest import tiny_config
    from jaxtrack.rl import Pendulum, make_train

    def cb(state, row):
        if row["chunk"] == 5:  # checkpoints exist for chunks 2 and 4; chunk 5 is not saved
            print("READY", flush=True)
            time.sleep(600)

    make_train(tiny_config(), Pendulum()).train(
        jax.random.key(11), run_dir={run!r}, progress=False, callback=cb
    )
    """
)


def _assert_bitwise_equal(a: TrainState, b: TrainState) -> None:
    chex.assert_trees_all_equal(a, b, strict=True)  # same structure, shapes, dtypes, values


def _steps(run: Path, cfg: TD3Config) -> list[int]:
    ckpt = Checkpointer(run, cfg)
    try:
        return ckpt.steps()
    finally:
        ckpt.close()


def _chunks_in_csv(run: Path) -> list[int]:
    with open(run / "metrics.csv") as f:
        return [int(r["chunk"]) for r in csv.DictReader(f)]


@pytest.mark.slow
def test_sigkill_then_resume_is_bitwise_equal_to_uninterrupted(tmp_path: Path) -> None:
    run = tmp_path / "run"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=str(Path(__file__).parent), run=str(run)))
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
    )
    try:
        deadline = time.monotonic() + 240
        line = ""
        while "READY" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"child exited early: {proc.stderr.read()}")
        assert "READY" in line
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert _chunks_in_csv(run) == [1, 2, 3, 4, 5]  # chunk 5 ran but was not checkpointed

    cfg = tiny_config()
    trainer = make_train(cfg, Pendulum())
    resumed = trainer.train(jax.random.key(11), run_dir=run, resume=True, progress=False)
    straight = trainer(jax.random.key(11))
    assert int(resumed.chunk) == cfg.num_chunks == 8
    _assert_bitwise_equal(resumed, straight)
    assert _chunks_in_csv(run) == list(range(1, 9))  # the rerun chunk 5 is logged once
    # keeps only the last few checkpoints
    assert _steps(run, cfg) == [4, 6, 8]


def _largest_file(step_dir: Path) -> Path:
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.name != "manifest.json"]
    return max(files, key=lambda p: p.stat().st_size)


def _truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def _truncate_largest_file(step_dir: Path) -> Path:
    victim = _largest_file(step_dir)
    _truncate(victim)
    return victim


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


# the seven kinds of damage a user might do to the newest checkpoint (the last two are
# the config item and the step metadata orbax itself reads when it lists the steps)
DAMAGE: dict[str, Callable[[Path], object]] = {
    "truncate_a_file": _truncate_largest_file,
    "flip_a_byte": lambda d: _flip_a_byte(_largest_file(d)),
    "delete_manifest": lambda d: (d / "manifest.json").unlink(),
    "delete_state": lambda d: shutil.rmtree(d / "state"),
    "truncate_state_metadata": lambda d: _truncate(d / "state" / "_METADATA"),
    "delete_config": lambda d: shutil.rmtree(d / "config"),
    "truncate_checkpoint_metadata": lambda d: _truncate(d / "_CHECKPOINT_METADATA"),
}
STOP_AT = 6  # the damaged run was stopped after chunk 6, so step 6 is the newest


@pytest.fixture(scope="module")
def every_chunk() -> tuple[Trainer, TrainState]:
    """A trainer that checkpoints every chunk, and its uninterrupted 8-chunk result."""
    trainer = make_train(tiny_config(checkpoint_every=1), Pendulum())
    return trainer, trainer(jax.random.key(5))


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_resume_after_damaged_latest_checkpoint_equals_uninterrupted(
    every_chunk: tuple[Trainer, TrainState], damage: str, tmp_path: Path
) -> None:
    trainer, straight = every_chunk
    run = tmp_path / "run"
    stopped = trainer.train(
        jax.random.key(5), run_dir=run, progress=False, callback=lambda s, r: r["chunk"] == STOP_AT
    )
    assert int(stopped.chunk) == STOP_AT
    assert _steps(run, trainer.config) == [4, 5, 6]
    DAMAGE[damage](run / "checkpoints" / str(STOP_AT))

    # one call: the damaged step is set aside, step 5 restored, chunks 6-8 run and saved
    with pytest.warns(RuntimeWarning) as record:
        resumed = trainer.train(jax.random.key(5), run_dir=run, resume=True, progress=False)
    messages = [str(w.message) for w in record if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1, messages
    assert f"checkpoints/{STOP_AT} is truncated or corrupt (" in messages[0]
    assert f"the previous checkpoint (step {STOP_AT - 1}) is used" in messages[0]
    _assert_bitwise_equal(resumed, straight)
    assert int(resumed.chunk) == 8
    aside = list((run / "corrupt_checkpoints").iterdir())
    assert [p.name.split("-")[0] for p in aside] == [str(STOP_AT)]
    assert str(aside[0]) in messages[0]
    assert _steps(run, trainer.config) == [6, 7, 8]  # step 6 written anew
    assert _chunks_in_csv(run) == list(range(1, 9))
    # and the new newest checkpoint holds the final state
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        ckpt = Checkpointer(run, trainer.config)
        step, leaves = ckpt.restore_latest(straight)
        ckpt.close()
    assert step == 8
    _assert_bitwise_equal(leaves, jax.device_get(straight))


@pytest.mark.slow
def test_missing_manifest_and_all_corrupt_through_train(tmp_path: Path) -> None:
    cfg = tiny_config(total_steps=400, checkpoint_every=2, keep_checkpoints=2)
    trainer = make_train(cfg, Pendulum())
    run = tmp_path / "run"
    trainer.train(jax.random.key(0), run_dir=run, progress=False)
    assert _steps(run, cfg) == [2, 4]
    (run / "checkpoints" / "4" / "manifest.json").unlink()
    _truncate_largest_file(run / "checkpoints" / "2")
    with pytest.warns(RuntimeWarning) as record:
        with pytest.raises(
            CorruptCheckpointError,
            match=r"^no valid checkpoint is left in .*/checkpoints: every step was truncated "
            r"or corrupt \(see the warnings\); start a new run\.$",
        ):
            trainer.train(jax.random.key(0), run_dir=run, resume=True, progress=False)
    messages = [str(w.message) for w in record if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 2
    assert "checkpoints/4 is truncated or corrupt (its manifest is missing" in messages[0]
    assert "the previous checkpoint (step 2) is used" in messages[0]
    assert "instead of" in messages[1] and "no earlier checkpoint is left" in messages[1]


def test_checkpoint_from_another_config_is_rejected(tmp_path: Path) -> None:
    run = tmp_path / "run"
    make_train(tiny_config(total_steps=400), Pendulum()).train(
        jax.random.key(0), run_dir=run, progress=False
    )
    other = tiny_config(total_steps=400, batch_size=16)
    with pytest.raises(
        ValueError,
        match=r"was written by a different configuration \(batch_size: 32 vs 16\); resume",
    ):
        make_train(other, Pendulum()).train(
            jax.random.key(0), run_dir=run, resume=True, progress=False
        )


def test_half_written_step_is_ignored_and_cleaned(tmp_path: Path) -> None:
    # a kill while orbax writes leaves only its temporary directory; steps are renamed into
    # place when complete, so the finished ones are untouched. Checkpointer removes such
    # leftovers before it returns (synchronously: orbax's own clean-up runs in a thread).
    cfg = tiny_config(total_steps=400)
    run = tmp_path / "run"
    trainer = make_train(cfg, Pendulum())
    trainer.train(jax.random.key(0), run_dir=run, progress=False)
    partial = run / "checkpoints" / "6.orbax-checkpoint-tmp-1700000000"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "junk").write_bytes(b"\0" * 100)
    ckpt = Checkpointer(run, cfg)
    assert not partial.exists()
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["2", "4"]
    assert ckpt.steps() == [2, 4]
    step, _ = ckpt.restore_latest(trainer.init(jax.random.key(0)))
    assert step == 4
    ckpt.close()


def test_saving_a_step_that_is_not_newer_is_refused(tmp_path: Path) -> None:
    cfg = tiny_config()
    state = make_train(cfg, Pendulum()).init(jax.random.key(0))
    ckpt = Checkpointer(tmp_path / "run", cfg)
    ckpt.save(3, state)
    for step in (3, 2):
        with pytest.raises(
            ValueError,
            match=rf"^checkpoint step {step} was not written because .*/checkpoints already "
            r"holds step 3; steps must increase\.$",
        ):
            ckpt.save(step, state)
    assert ckpt.steps() == [3]
    ckpt.close()


def test_config_written_before_a_setting_existed_reads_it_as_its_default() -> None:
    from jaxtrack.rl.checkpoint import _config_diff

    current = tiny_config(total_steps=400).to_dict()
    older = {k: v for k, v in current.items() if k != "actor_action_penalty"}
    assert _config_diff(older, current) == []
    changed = {**current, "actor_action_penalty": 0.5}
    assert _config_diff(older, changed) == ["actor_action_penalty: 0.0 vs 0.5"]
