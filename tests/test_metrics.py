"""Every metric against a hand-computed value on a synthetic signal and a closed-form
NumPy reference on random signals; the Lyapunov check (eq. 33-36) on constructed runs."""

import math

import jax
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
    def times(ep):
        m = M.robot_metrics(ep, ERROR, COMMAND, TS)
        return float(m["convergence_time"]), float(m["settling_time"])

    assert all(math.isnan(x) for x in times(jnp.full(8, 0.2)))
    assert times(jnp.full(8, 0.01)) == (0.0, 0.0)


def _lyapunov_fraction(e1, bound=0.1, rates=None):
    """At rest on a resting reference, eq. 25 gives ``s = lambda e`` and eq. 33
    ``V = ((lambda1^2 + 1) e1^2 + ...) / 2``: V falls exactly when ``|e1|`` does."""
    e1 = jnp.asarray(e1, jnp.float32)
    error = jnp.stack([e1, jnp.zeros_like(e1), jnp.zeros_like(e1)], -1)
    steps = e1.shape[0]
    config = M.MetricConfig(TS, steps, bound=bound)
    zeros = jnp.zeros((steps, 2))
    samples = M.MetricSample(jnp.abs(e1), error, zeros, zeros if rates is None else rates, zeros)
    acc = M.init()
    for k in range(steps):
        acc = M.update(acc, jax.tree_util.tree_map(lambda x, k=k: x[k], samples), config)
    return float(M.finalize(acc, config)["lyapunov_decrease"])


def test_lyapunov_decrease_fraction_counts_only_outside_the_bound():
    # outside (|e| > 0.1) at samples 0, 1, 2 of 0..4: V falls after 0 and 2, rises after 1.
    assert _lyapunov_fraction([1.0, 0.9, 0.95, 0.01, 0.02, 0.0]) == pytest.approx(2 / 3)
    assert math.isnan(_lyapunov_fraction([0.05, 0.01, 0.02]))


def test_lyapunov_fraction_is_one_for_exponential_convergence_and_not_otherwise():
    """A constructed run converging exponentially, e(t) = e0 exp(-a t) with the body
    velocity that produces it on a resting reference (v = a e1, w = a e3, eq. 7 and 9):
    s = ((lambda1 - a) e1, -a e1 e3) (eq. 25) and V (eq. 33) fall at every sample. The same
    error oscillating does not."""
    t = jnp.arange(400) * 0.01
    a = 0.8
    decay = jnp.exp(-a * t)
    e1, e3 = 0.3 * decay, 0.2 * decay
    error = jnp.stack([e1, jnp.zeros_like(t), e3], -1)
    velocity = jnp.stack([a * e1, a * e3], -1)
    m = M.robot_metrics(
        jnp.abs(e1),
        error,
        jnp.zeros((400, 2)),
        0.01,
        velocity=velocity,
        reference_velocity=jnp.zeros((400, 2)),
    )
    assert float(m["lyapunov_decrease"]) == 1.0
    wobble = 0.3 + 0.1 * jnp.sin(2.0 * t)
    osc = jnp.stack([wobble, jnp.zeros_like(t), jnp.zeros_like(t)], -1)
    m = M.robot_metrics(wobble, osc, jnp.zeros((400, 2)), 0.01)
    assert float(m["lyapunov_decrease"]) < 0.8


def numpy_metrics(ep, error, command, velocity, ref_velocity, ts, threshold, transient, bound):
    """Closed-form NumPy reference of every metric (the definitions of docs/EVALUATION.md),
    independent of the accumulators, in float64."""
    ep, error, command = (np.asarray(x, np.float64) for x in (ep, error, command))
    n = ep.size
    below, above = ep < threshold, ep >= threshold
    start = min(round(transient / ts), n - 1)
    e2_0 = error[0, 1]
    excursion = max(np.max(-np.sign(e2_0) * error[:, 1]), 0.0)
    lam = M.LYAPUNOV_LAMBDA
    v, w = np.asarray(velocity, np.float64).T
    vd, wd = np.asarray(ref_velocity, np.float64).T
    e1, e2, e3 = error.T
    s1 = e2 * w - v + vd * np.cos(e3) + lam[0] * e1
    s2 = -e1 * w + vd * np.sin(e3) + lam[1] * e2
    value = 0.5 * (s1**2 + s2**2 + np.sum(error**2, -1))
    outside = np.linalg.norm(error[:-1], axis=-1) > bound
    decreasing = np.diff(value) < 0
    last_above = np.nonzero(above)[0]
    return {
        "rmse": np.sqrt(np.mean(ep**2)),
        "iae": ep.sum() * ts,
        "effort": np.sum(command**2) * ts,
        "max_position_error": ep.max(),
        "max_heading_error": np.abs(error[:, 2]).max(),
        "convergence_time": np.argmax(below) * ts if below.any() else np.nan,
        "settling_time": np.nan if above[-1] else ((last_above[-1] + 1) * ts if above.any() else 0),
        "overshoot": 100 * excursion / abs(e2_0),
        "steady_rmse": np.sqrt(np.mean(ep[start:] ** 2)),
        "chattering": np.abs(np.diff(command[:, 1])).sum(),
        "lyapunov_decrease": (outside & decreasing).sum() / outside.sum(),
    }


def test_accumulators_equal_a_closed_form_numpy_reference_on_random_signals():
    rng = np.random.default_rng(3)
    steps = 500
    for _ in range(3):
        ep = np.abs(0.08 * np.cumsum(rng.normal(size=steps)) / np.sqrt(steps) + 0.05)
        error = rng.normal(scale=[0.05, 0.05, 0.2], size=(steps, 3)).astype(np.float32)
        command = rng.normal(scale=[0.1, 0.5], size=(steps, 2)).astype(np.float32)
        velocity = rng.normal(scale=[0.1, 0.5], size=(steps, 2)).astype(np.float32)
        ref_velocity = rng.normal(scale=[0.2, 0.3], size=(steps, 2)).astype(np.float32)
        ep = ep.astype(np.float32)
        got = M.robot_metrics(
            ep,
            error,
            command,
            0.01,
            0.05,
            2.0,
            velocity=velocity,
            reference_velocity=ref_velocity,
        )
        want = numpy_metrics(
            ep, error, command, velocity, ref_velocity, 0.01, 0.05, 2.0, M.LYAPUNOV_BOUND
        )
        for name in M.METRICS:
            np.testing.assert_allclose(float(got[name]), want[name], rtol=2e-5, err_msg=name)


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


def test_summarize_and_select_refuse_bad_input_in_one_sentence():
    with pytest.raises(ValueError, match="summarize needs a Rollout"):
        M.summarize(None)
    with pytest.raises(ValueError, match="unknown metric 'rsme'; choose from rmse"):
        M.select({"rmse": 1.0, "diverged": False}, ["rsme"])
