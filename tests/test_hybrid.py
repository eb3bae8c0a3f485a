"""The hybrid command (eq. 31-32), hybrid-fixed and the four policy structures
(jaxtrack/controllers/hybrid.py, structures.py; docs/HYBRID.md)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack.controllers import fusion_weights, nnfz, pd, smc
from jaxtrack.controllers.hybrid import DEFAULT_GAINS, DEFAULT_PHI, hybrid_fixed
from jaxtrack.controllers.registry import structure
from jaxtrack.controllers.structures import (
    RESIDUAL_FRACTION,
    hybrid_structure,
    lqr_rl_structure,
    squash,
    td3_pd_structure,
    td3_structure,
)


def test_fusion_weights_sum_to_one():
    logits = jax.random.normal(jax.random.key(0), (64, 3)) * 5
    weights = jax.vmap(fusion_weights)(logits)
    np.testing.assert_allclose(np.asarray(weights.sum(-1)), 1.0, atol=1e-6)
    assert bool(jnp.all(weights >= 0))


@pytest.fixture(scope="module")
def circle():
    return jt.references.feasible_variant(jt.references.circle())


def _rollout(controller, reference):
    return jt.rollout.simulate(
        controller, reference, duration=3.0, scenario="noise", robots=2, key=jax.random.key(4)
    )


@pytest.mark.parametrize("which", ["td3", "nnfz", "smc"])
@pytest.mark.slow
def test_one_fusion_weight_reproduces_that_controller(circle, which):
    """Logits (60, 0, 0) etc.: softmax weight 1 to float32, the others ~1e-26."""
    logits = [0.0, 0.0, 0.0]
    logits[["td3", "nnfz", "smc"].index(which)] = 60.0
    hybrid = hybrid_fixed(logits=logits)
    g = DEFAULT_GAINS
    teacher = smc(lam=g["lam"], eta=g["eta"], phi=DEFAULT_PHI)
    baseline = {
        "td3": pd(kp=g["kp"], kd=g["kd"]),
        "nnfz": nnfz(teacher=teacher),
        "smc": teacher,
    }[which]
    a, b = _rollout(hybrid, circle), _rollout(baseline, circle)
    np.testing.assert_allclose(np.asarray(a.command), np.asarray(b.command), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.pose), np.asarray(b.pose), atol=1e-6)


def test_hybrid_fixed_is_registered_and_validates():
    assert jt.controllers.REGISTRY["hybrid-fixed"] is hybrid_fixed
    assert hybrid_fixed().name == "hybrid-fixed"
    with pytest.raises(ValueError, match="hybrid-fixed: kp must be 3 numbers"):
        hybrid_fixed(kp=(1.0, -2.0, 1.0))
    with pytest.raises(
        ValueError, match=r"^hybrid-fixed: logits must be 3 finite numbers, got \(0"
    ):
        hybrid_fixed(logits=(0.0, 1.0))
    with pytest.raises(
        ValueError, match=r"^hybrid-fixed: logits must be 3 finite .*got \[0.0, inf"
    ):
        hybrid_fixed(logits=(0.0, float("inf"), 0.0))


def test_zero_action_is_hybrid_fixed_exactly():
    fixed = hybrid_fixed()
    gains = hybrid_structure(fixed).decode(jnp.zeros(13))
    for name, value in DEFAULT_GAINS.items():
        np.testing.assert_array_equal(np.asarray(getattr(gains, name)), np.float32(value))
    np.testing.assert_array_equal(
        np.asarray(td3_structure().decode(jnp.zeros(2))), np.zeros(2, np.float32)
    )
    np.testing.assert_array_equal(
        np.asarray(lqr_rl_structure().decode(jnp.zeros(2))), np.zeros(2, np.float32)
    )


@pytest.mark.slow
def test_gain_ranges_are_the_documented_ones():
    s = hybrid_structure()
    lo, hi = s.decode(-jnp.ones(13)), s.decode(jnp.ones(13))
    g = {k: np.asarray(v, np.float64) for k, v in DEFAULT_GAINS.items()}

    def expected(c, kind, size):
        if kind == "factor":
            return np.where(c > 0, c / size, 0.0), np.where(c > 0, c * size, size)
        return np.maximum(c - size, 0.0), c + size

    for name, (kind, size) in jt.controllers.structures.HYBRID_RANGES.items():
        low, high = expected(g[name], kind, np.asarray(size))
        if name == "logits":
            low = g[name] - size
        np.testing.assert_allclose(np.asarray(getattr(lo, name)), low, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(getattr(hi, name)), high, rtol=1e-6)
    # Monotone in each action, and half an action in log space is the geometric mean.
    ranges = s.params.ranges
    a = jnp.linspace(-1, 1, 41)
    values = jax.vmap(lambda x: squash(ranges, jnp.full(13, x)))(a)
    assert bool(jnp.all(jnp.diff(values, axis=0) >= 0))
    half = squash(ranges, jnp.full(13, 0.5))
    kp2 = g["kp"][1]
    np.testing.assert_allclose(float(half[1]), kp2 * 2.0, rtol=1e-5)  # sqrt(4) x centre


def test_td3_and_lqr_rl_actions_scale_to_the_limits():
    robot = jt.robot.RobotParams()
    np.testing.assert_allclose(
        np.asarray(td3_structure().decode(jnp.array([1.0, -0.5]))),
        [robot.v_max, -0.5 * robot.w_max],
        rtol=1e-6,
    )
    residual = lqr_rl_structure().decode(jnp.array([-1.0, 1.0]))
    np.testing.assert_allclose(
        np.asarray(residual),
        [-RESIDUAL_FRACTION * robot.v_max, RESIDUAL_FRACTION * robot.w_max],
        rtol=1e-6,
    )
    with pytest.raises(ValueError, match="unknown policy structure"):
        structure("mpc")


def test_td3_pd_sets_the_pd_gains_in_the_hybrid_ranges():
    """Zero action: the registry's pd gains exactly; +-1: kp x4 and /4 (log space), kd from
    0 up to 0.5 (linear, never below 0); the command is the PD law of those gains."""
    s = td3_pd_structure()
    centre = pd().params
    zero = s.decode(jnp.zeros(6))
    np.testing.assert_array_equal(np.asarray(zero.kp), np.asarray(centre.kp))
    np.testing.assert_array_equal(np.asarray(zero.kd), np.asarray(centre.kd))
    high, low = s.decode(jnp.ones(6)), s.decode(-jnp.ones(6))
    np.testing.assert_allclose(np.asarray(high.kp), 4 * np.asarray(centre.kp), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(low.kp), np.asarray(centre.kp) / 4, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(high.kd), np.asarray(centre.kd) + 0.5, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(low.kd), np.zeros(3, np.float32))
    gains = s.decode(jnp.array([0.5, -0.3, 0.2, 0.9, 0.1, 0.4]))
    measurement = jt.tracking.Measurement(
        pose=jnp.array([0.1, -0.2, 0.3]), velocity=jnp.array([0.1, 0.2])
    )
    ref = jt.references.sample(jt.references.circle(), jnp.float32(1.0))
    u, _ = s.command(gains, (), measurement, ref)
    expected, _ = pd(kp=gains.kp, kd=gains.kd).apply((), measurement, ref)
    np.testing.assert_allclose(np.asarray(u), np.asarray(expected), rtol=1e-6)
    with pytest.raises(ValueError, match="fixed must be a pd"):
        td3_pd_structure(fixed=hybrid_fixed())
