"""Every SPEC §9 metric against a hand-computed value on a synthetic signal."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import metrics as M

TS = 0.5
# e_p over 8 samples (t = 0, 0.5, ..., 3.5).
EP = jnp.array([0.4, 0.2, 0.04, 0.06, 0.03, 0.02, 0.01, 0.01])
COMMAND = jnp.array(
    [
        [0.1, 0.0],
        [0.2, 0.5],
        [0.2, -0.5],
        [0.1, 0.5],
        [0.0, 0.0],
        [0.1, 0.0],
        [0.1, 0.1],
        [0.1, 0.1],
    ]
)
E2 = jnp.array([0.3, 0.1, -0.06, -0.03, 0.02, 0.0, 0.0, 0.0])
ERROR = jnp.stack([jnp.zeros(8), E2, jnp.array([0.1, -0.7, 0.2, 0, 0, 0, 0, 0.05])], -1)


def test_hand_computed_metrics():
    m = {k: float(v) for k, v in M.robot_metrics(EP, ERROR, COMMAND, TS, transient=2.0).items()}
    squares = [0.16, 0.04, 0.0016, 0.0036, 0.0009, 0.0004, 0.0001, 0.0001]
    assert m["rmse"] == pytest.approx(math.sqrt(sum(squares) / 8), rel=1e-6)
    assert m["iae"] == pytest.approx(0.5 * 0.77, rel=1e-6)
    # sum of v^2 + w^2: 0.01 + 0.29 + 0.29 + 0.26 + 0 + 0.01 + 0.02 + 0.02 = 0.9
    assert m["effort"] == pytest.approx(0.5 * 0.9, rel=1e-6)
    assert m["max_position_error"] == pytest.approx(0.4)
    assert m["max_heading_error"] == pytest.approx(0.7)
    assert m["convergence_time"] == pytest.approx(1.0)  # first e_p < 0.05 at index 2
    assert m["settling_time"] == pytest.approx(2.0)  # last e_p >= 0.05 at index 3
    assert m["overshoot"] == pytest.approx(100 * 0.06 / 0.3, rel=1e-6)
    assert m["steady_rmse"] == pytest.approx(math.sqrt(sum(squares[4:]) / 4), rel=1e-6)
    # |dw|: 0.5 + 1.0 + 1.0 + 0.5 + 0 + 0.1 + 0 = 3.1
    assert m["chattering"] == pytest.approx(3.1, rel=1e-6)


def test_never_converging_run_has_nan_times_and_zero_settling_when_always_inside():
    high = jnp.full(8, 0.2)
    assert math.isnan(float(M.convergence_time(high, TS)))
    assert math.isnan(float(M.settling_time(high, TS)))
    assert float(M.settling_time(jnp.full(8, 0.01), TS)) == 0.0


def test_lyapunov_decrease_fraction_counts_only_outside_the_bound():
    value = jnp.array([5.0, 4.0, 4.5, 3.0, 3.5, 3.6])
    error = jnp.array(
        [[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0.01, 0, 0], [0.01, 0, 0], [0, 0, 0]]
    )
    # outside at steps 0, 1, 2: decreases at 0 and 2 (4.5 -> 3.0), increases at 1.
    assert float(M.lyapunov_decrease_fraction(value, error, bound=0.1)) == pytest.approx(2 / 3)


def test_confidence_interval_matches_student_t():
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    mean, half, n = M.mean_ci(values)
    # t_{0.975, 4} = 2.776445; s = sqrt(2.5)
    assert (mean, n) == (3.0, 5)
    assert half == pytest.approx(2.776445 * math.sqrt(2.5) / math.sqrt(5), rel=1e-4)
    mean, half, n = M.mean_ci(np.array([1.0, np.nan, 3.0]))
    assert (mean, n) == (2.0, 2) and half == pytest.approx(
        12.7062 * math.sqrt(2) / math.sqrt(2), rel=1e-4
    )


def test_aggregate_leaves_out_diverged_robots():
    per_robot = {
        "rmse": jnp.array([0.1, 0.3, jnp.nan]),
        "diverged": jnp.array([False, False, True]),
    }
    out = M.aggregate(per_robot)
    assert out["rmse"]["mean"] == pytest.approx(0.2) and out["rmse"]["n"] == 2
    assert out["diverged"] == {"count": 1, "robots": 3}
