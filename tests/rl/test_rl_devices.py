"""Training on 1 and 2 devices: the environment axis split over a mesh (docs/RL.md,
"Several devices").

Each run is a subprocess with ``--xla_force_host_platform_device_count`` set, since the
device count is fixed when JAX starts.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
EXACT_FLAGS = "--xla_cpu_max_isa=SSE4_2 --xla_disable_hlo_passes=algsimp"
"""XLA CPU flags under which 1 and 2 devices compile to the same arithmetic."""
RTOL = 1e-4
"""Tolerance of the 1 vs 2 device comparison with XLA's default flags (see the test)."""

SCRIPT = """
import sys
import jax, numpy as np
from jaxtrack.rl import Pendulum, TD3Config, make_train
from jaxtrack.rl import METRIC_FIELDS

out, devices, run = sys.argv[1], int(sys.argv[2]), sys.argv[3]
assert jax.device_count() == devices
# 12 chunks x 50 agent steps x 4 envs; learning from env step 100: 576 updates
cfg = TD3Config(num_envs=4, total_steps=2400, batch_size=32, buffer_size=2400,
                learning_starts=100, hidden_sizes=(32, 32), steps_per_chunk=50,
                checkpoint_every=4)
trainer = make_train(cfg, Pendulum(max_episode_steps=50))  # episodes end in every chunk
assert len(trainer.devices) == devices
fresh = trainer.init(jax.random.key(0))

def placed(state):
    # every leaf where trainer.shardings says; the envs split in num_envs / devices each
    for x, s in zip(jax.tree_util.tree_leaves(state),
                    jax.tree_util.tree_leaves(trainer.shardings), strict=True):
        assert x.sharding.is_equivalent_to(s, x.ndim), (x.sharding, s)
    shards = {sh.data.shape for sh in state.env.obs.addressable_shards}
    assert shards == {(4 // devices, 3)}, f"env obs not split: shards {shards}"
    buffer = state.buffer.data.obs.sharding
    assert len(buffer.device_set) == devices and buffer.is_fully_replicated, buffer

placed(fresh)
if devices == 2:  # 3 environments: one device by default, refused on devices given
    small = TD3Config(num_envs=3, total_steps=300, batch_size=8, buffer_size=300,
                      learning_starts=10, steps_per_chunk=10)
    assert len(make_train(small, Pendulum()).devices) == 1
    try:
        make_train(small, Pendulum(), devices=jax.devices())
    except ValueError as e:
        print("REFUSED:", e)
rows = []
final = trainer.train(jax.random.key(0), progress=False, callback=lambda s, r: rows.append(r))
placed(final)
# stopped after chunk 6 (checkpoint at 4), resumed: the restored state is placed as a
# fresh one and the run ends bitwise as the uninterrupted one
trainer.train(jax.random.key(0), run_dir=run, progress=False,
              callback=lambda s, r: r["chunk"] == 6)
resumed = trainer.train(jax.random.key(0), run_dir=run, resume=True, progress=False)
placed(resumed)
leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(final)]
for a, b in zip(leaves, jax.tree_util.tree_leaves(resumed), strict=True):
    assert np.array_equal(a, np.asarray(b), equal_nan=True)
fields = [f for f in METRIC_FIELDS if f not in ("wall_s", "env_steps_per_s")]
np.savez(out, fields=np.array(fields), rows=np.array([[r[f] for f in fields] for r in rows]),
         **{f"state_{i:03d}": x for i, x in enumerate(leaves)},
         **{f"actor_{i}": np.asarray(x)
            for i, x in enumerate(jax.tree_util.tree_leaves(final.actor_params))})
"""


def _train(tmp_path: Path, devices: int, flags: str = "") -> dict[str, np.ndarray]:
    """The script's run on ``devices`` forced CPU devices, with extra XLA ``flags``."""
    out = tmp_path / f"devices{devices}.npz"
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} {flags}".strip(),
        "JAX_COMPILATION_CACHE_DIR": str(REPO / ".jax_cache"),  # as tests/conftest.py
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(out), str(devices), str(tmp_path / f"run{devices}")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    if devices == 2:
        assert (
            "REFUSED: 3 environments cannot be split evenly over 2 devices; use a num_envs "
            "that is a multiple of 2 or pass devices= with a count that divides it."
        ) in proc.stdout
    return dict(np.load(out))


def _rows(result: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {str(f): result["rows"][:, i] for i, f in enumerate(result["fields"])}


def _report(label: str, one: dict[str, np.ndarray], two: dict[str, np.ndarray]) -> None:
    """Print the measured gaps (shown with ``pytest -s``; docs/RL.md, "Several devices")."""
    gaps = {
        f: float(np.max(np.abs(b - a) / np.abs(a)))
        for (f, a), b in zip(_rows(one).items(), _rows(two).values(), strict=True)
    }
    actor = max(
        float(np.max(np.abs(two[k] - one[k])) / np.max(np.abs(one[k])))
        for k in one
        if k.startswith("actor_")
    )
    differ = sum(not np.array_equal(one[k], two[k]) for k in one if k.startswith("state_"))
    rows = ", ".join(f"{f} {g:.2g}" for f, g in gaps.items())
    print(
        f"\n{label}: 1 vs 2 devices, largest relative gap per row field: {rows}; final "
        f"actor: {actor:.2g} of its leaf's scale; TrainState leaves not bitwise: {differ}"
    )


@pytest.mark.slow
def test_one_and_two_devices_give_the_same_learning_curves_to_rounding(tmp_path: Path) -> None:
    """The same seed on 1 and 2 devices: metrics rows and final actor within ``RTOL``.

    On 2 devices each one steps and acts in 2 of the 4 environments; the replay buffer,
    networks and optimisers are replicated and every device does the same updates. So
    the runs may differ only by float32 rounding, for two reasons: the metrics' sums over
    the environments (episode returns) are added in another order (per device, then
    across devices), and XLA's CPU compiler emits a different program for a module
    partitioned over several devices (where multiply-adds are contracted to FMA,
    algebraic simplification), which may round the environment step or the updates
    differently. The first touches only the metrics; the second would feed back into
    training, where the updates amplify it.

    Measured here (``python -m pytest -q tests/rl/test_rl_devices.py``): the final
    ``TrainState`` is bitwise equal, the critic loss, actor loss and mean Q rows too,
    and the mean episode return differs in the last bit in some chunks (at most 9.6e-8
    relative). A one-ulp change of one initial actor weight grows over these 12 chunks
    (576 updates) to 4e-6 of the leaf's scale and 1.4e-6 relative in the rows, so
    ``RTOL`` = 1e-4 leaves room for compilation rounding in the training state itself
    on another CPU or XLA version, and still fails on a real difference (another seed
    moves every row field by 0.3 or more relative in some chunk, and the actor by more
    than 0.3 of each leaf's scale).
    """
    one, two = _train(tmp_path, 1), _train(tmp_path, 2)
    _report("default XLA flags", one, two)
    r1, r2 = _rows(one), _rows(two)
    assert np.all(np.isfinite(r1["mean_episode_return"]))  # episodes end in every chunk
    assert r1["updates"][-1] == 576 and np.isfinite(r1["critic_loss"][-1])
    for field, want in r1.items():
        np.testing.assert_allclose(r2[field], want, rtol=RTOL, err_msg=field)
    actor = sorted(k for k in one if k.startswith("actor_"))
    assert actor
    for key in actor:
        scale = np.max(np.abs(one[key]))
        np.testing.assert_allclose(two[key], one[key], rtol=0, atol=RTOL * scale, err_msg=key)


@pytest.mark.slow
def test_with_exact_flags_two_devices_train_bitwise_as_one(tmp_path: Path) -> None:
    """Under ``EXACT_FLAGS`` (the SSE4.2 instruction set, so no FMA, and no algebraic
    simplifier) 1 and 2 devices compile to the same arithmetic: the final ``TrainState``
    (networks, optimisers, buffer, environments, keys, counters) and the loss and Q rows
    are bitwise equal. What is left is the order of the sum of episode returns over the
    environments, which the flags do not change (last bit, at most 9.6e-8 relative here;
    asserted within 1e-6)."""
    one, two = _train(tmp_path, 1, EXACT_FLAGS), _train(tmp_path, 2, EXACT_FLAGS)
    _report(EXACT_FLAGS, one, two)
    state = sorted(k for k in one if k.startswith("state_"))
    assert state and sorted(two) == sorted(one)
    for key in state:
        np.testing.assert_array_equal(two[key], one[key], err_msg=key)
    r1, r2 = _rows(one), _rows(two)
    for field, want in r1.items():
        if field == "mean_episode_return":
            np.testing.assert_allclose(r2[field], want, rtol=1e-6, err_msg=field)
        else:
            np.testing.assert_array_equal(r2[field], want, err_msg=field)
