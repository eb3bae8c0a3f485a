"""Edges of the Python API a new user hits: a custom curve of the wrong shape, the
plotting helpers' inputs, and plotting leaving a notebook's backend alone."""

import subprocess
import sys
from types import SimpleNamespace

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import plotting


@pytest.mark.parametrize(
    "curve, message",
    [
        (lambda t: jnp.sin(t), "it returned arrays of shapes [()]."),
        (lambda t: (t, t, t), "it returned arrays of shapes [(), (), ()]."),
        (lambda t: (jnp.ones(3) * t, t), "it returned arrays of shapes [(3,), ()]."),
        (lambda t: float(t), "raised ConcretizationTypeError"),
        (lambda t: "north", "raised TypeError"),
    ],
    ids=["scalar", "triple", "vector-x", "not-jittable", "string"],
)
def test_custom_curve_of_the_wrong_kind_is_one_sentence(curve, message):
    with pytest.raises(ValueError, match="^custom reference curve must ") as info:
        jt.references.custom(curve)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_custom_curve_accepts_a_pair_or_a_stacked_pair():
    """(x, y) as two scalars or as one (2,) array give the same reference."""
    pair = jt.references.custom(lambda t: (0.1 * t, 0.5 * jnp.sin(0.2 * t)))
    stacked = jt.references.custom(lambda t: jnp.stack([0.1 * t, 0.5 * jnp.sin(0.2 * t)]))
    t = jnp.float32(3.0)
    expected = np.array([0.3, 0.5 * np.sin(0.6)], np.float32)
    np.testing.assert_allclose(pair.position(t), expected, rtol=1e-6)
    np.testing.assert_allclose(stacked.position(t), expected, rtol=1e-6)


def fake_rollout(robots=4, steps=10, pose_dim=3):
    """The two fields trajectory_figure reads, with known values."""
    t = np.linspace(0.0, 1.0, steps)
    reference = np.stack([t, t**2, 0 * t], -1)[None].repeat(robots, 0)
    pose = reference + np.arange(robots)[:, None, None] * 0.1
    return SimpleNamespace(pose=pose[..., :pose_dim], reference=reference)


def test_trajectory_figure_draws_the_reference_and_the_first_robots():
    rollout = fake_rollout()
    ax = plotting.trajectory_figure(rollout, robots=2)
    reference, *paths = ax.get_lines()
    np.testing.assert_array_equal(reference.get_xydata(), rollout.reference[0, :, :2])
    assert len(paths) == 2
    for line, pose in zip(paths, rollout.pose, strict=False):
        np.testing.assert_array_equal(line.get_xydata(), pose[:, :2])
    plt.close(ax.figure)


@pytest.mark.parametrize(
    "rollout, robots, message",
    [
        (fake_rollout(), 0, "robots must be a positive integer, got 0."),
        (fake_rollout(), 2.5, "robots must be a positive integer, got 2.5."),
        (fake_rollout(pose_dim=2), 8, "pose and reference are (robots, steps, 3) arrays"),
        (SimpleNamespace(pose=np.zeros((10, 3))), 8, "(robots, steps, 3) arrays"),
        ({"pose": np.zeros((1, 10, 3))}, 8, "needs a Rollout"),
    ],
    ids=["zero-robots", "fractional-robots", "2d-pose", "unbatched", "a-dict"],
)
def test_trajectory_figure_rejects_bad_input_in_one_sentence(rollout, robots, message):
    with pytest.raises(ValueError) as info:
        plotting.trajectory_figure(rollout, robots=robots)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_importing_plotting_keeps_the_backend_and_use_file_backend_switches_it():
    """A notebook's inline backend survives ``import jaxtrack.plotting``; the CLIs'
    ``use_file_backend`` selects Agg. (A fresh process: the backend is global.)"""
    code = (
        "import matplotlib; matplotlib.use('svg'); import jaxtrack.plotting as p; "
        "print(matplotlib.get_backend()); p.use_file_backend(); print(matplotlib.get_backend())"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert [name.lower() for name in proc.stdout.split()] == ["svg", "agg"]
