"""Checkpoints: kill -9 and resume bit for bit, corrupt latest -> previous, config guard."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import tiny_config

from jaxtrack.rl import Checkpointer, CorruptCheckpointError, Pendulum, TrainState, make_train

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
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for i, (x, y) in enumerate(zip(la, lb, strict=True)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, f"leaf {i}"
        assert x.tobytes() == y.tobytes(), f"leaf {i} differs"


def _chunks_in_csv(run: Path) -> list[int]:
    with open(run / "metrics.csv") as f:
        return [int(r["chunk"]) for r in csv.DictReader(f)]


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
    assert Checkpointer(run, cfg).steps() == [4, 6, 8]


def _truncate_largest_file(step_dir: Path) -> Path:
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.name != "manifest.json"]
    victim = max(files, key=lambda p: p.stat().st_size)
    with open(victim, "r+b") as f:
        f.truncate(victim.stat().st_size // 2)
    return victim


def test_truncated_latest_checkpoint_falls_back_to_previous(tmp_path: Path) -> None:
    cfg = tiny_config()
    trainer = make_train(cfg, Pendulum())
    run = tmp_path / "run"
    trainer.train(jax.random.key(5), run_dir=run, progress=False)
    ckpt = Checkpointer(run, cfg)
    assert ckpt.steps() == [4, 6, 8]
    _truncate_largest_file(ckpt.step_dir(8))
    template = trainer.init(jax.random.key(5))
    with pytest.warns(RuntimeWarning, match=r"checkpoints/8 is truncated or corrupt .*step 6"):
        step, leaves = ckpt.restore_latest(template)
    assert step == 6
    s = trainer.init(jax.random.key(5))
    for _ in range(6):
        s, _ = trainer.run_chunk(s)
    _assert_bitwise_equal(jax.tree_util.tree_map(np.asarray, leaves), s)
    assert ckpt.steps() == [4, 6]  # the damaged step was moved aside
    assert len(list((run / "corrupt_checkpoints").iterdir())) == 1
    ckpt.close()
    # resuming from step 6 reproduces the uninterrupted result
    resumed = trainer.train(jax.random.key(5), run_dir=run, resume=True, progress=False)
    _assert_bitwise_equal(resumed, trainer(jax.random.key(5)))


def test_missing_manifest_and_all_corrupt(tmp_path: Path) -> None:
    cfg = tiny_config(total_steps=400, checkpoint_every=2, keep_checkpoints=2)
    trainer = make_train(cfg, Pendulum())
    run = tmp_path / "run"
    trainer.train(jax.random.key(0), run_dir=run, progress=False)
    ckpt = Checkpointer(run, cfg)
    assert ckpt.steps() == [2, 4]
    (ckpt.step_dir(4) / "manifest.json").unlink()
    _truncate_largest_file(ckpt.step_dir(2))
    template = trainer.init(jax.random.key(0))
    with pytest.warns(RuntimeWarning) as record:
        with pytest.raises(CorruptCheckpointError, match="no valid checkpoint is left"):
            ckpt.restore_latest(template)
    messages = [str(w.message) for w in record]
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
    # place when complete, so the finished ones are untouched
    cfg = tiny_config(total_steps=400)
    run = tmp_path / "run"
    trainer = make_train(cfg, Pendulum())
    trainer.train(jax.random.key(0), run_dir=run, progress=False)
    partial = run / "checkpoints" / "6.orbax-checkpoint-tmp-1700000000"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "junk").write_bytes(b"\0" * 100)
    ckpt = Checkpointer(run, cfg)
    assert ckpt.steps() == [2, 4]
    assert not partial.exists()
    step, _ = ckpt.restore_latest(trainer.init(jax.random.key(0)))
    assert step == 4
