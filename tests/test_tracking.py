"""The feed-forward ``(v_d cos e3, w_d)`` in one place (jaxtrack.tracking.feed_forward):
every controller's command is bitwise the formula it had before, on random inputs."""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.controllers import anfis, kanayama, lqr, pd, smc
from jaxtrack.controllers.lqr import interpolate_gain, lqr_gain
from jaxtrack.controllers.smc import smc_command
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement, error_rates, feed_forward, tracking_error

N = 64


@pytest.fixture(scope="module")
def inputs():
    """Random measurements and reference samples over wide ranges (e3 wraps, v_d < 0)."""
    rng = np.random.default_rng(11)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    pose = np.c_[rng.normal(0, 0.4, N), rng.normal(0, 0.4, N), rng.uniform(-4, 4, N)]
    velocity = np.c_[rng.uniform(-0.3, 0.3, N), rng.uniform(-2, 2, N)]
    ref = [rng.normal(0, 0.4, N), rng.normal(0, 0.4, N), rng.uniform(-4, 4, N)]
    ref += [rng.uniform(-0.1, 0.5, N), rng.uniform(-2, 2, N), rng.normal(0, 1, N)]
    ref += [rng.normal(0, 1, N)]
    return Measurement(pose=f32(pose), velocity=f32(velocity)), ReferenceSample(*map(f32, ref))


def old_feed_forward(error, ref):
    """The formula as the five controllers wrote it before it moved to tracking.py."""
    return jnp.stack([ref.v * jnp.cos(error[2]), ref.w])


def old_kanayama(g, m, ref):
    e = tracking_error(m.pose, ref)
    v = ref.v * jnp.cos(e[2]) + g.kx * e[0]
    w = ref.w + ref.v * (g.ky * e[1] + g.ktheta * jnp.sin(e[2]))
    return jnp.stack([v, w])


def old_pd(g, m, ref):
    e = tracking_error(m.pose, ref)
    r = error_rates(e, m.velocity, ref)
    v = ref.v * jnp.cos(e[2]) + g.kp[0] * e[0] + g.kd[0] * r[0]
    w = ref.w + jnp.dot(g.kp[1:], e[1:]) + jnp.dot(g.kd[1:], r[1:])
    return jnp.stack([v, w])


def _old_smc(g, e, ref, velocity, sign):
    v_eq = ref.v * jnp.cos(e[2]) + g.lam[0] * e[0]
    w_eq = ref.w + g.lam[1] * e[1]
    rates = error_rates(e, jnp.stack([v_eq, w_eq]) if velocity is None else velocity, ref)
    s1, s2 = rates[0] + g.lam[0] * e[0], rates[1] + g.lam[1] * e[1]
    sat = lambda x: jnp.clip(x, -1.0, 1.0)  # noqa: E731
    return jnp.stack(
        [v_eq + sign * g.eta[0] * sat(s1 / g.phi[0]), w_eq + sign * g.eta[1] * sat(s2 / g.phi[1])]
    )


def old_smc(g, m, ref):
    return _old_smc(g, tracking_error(m.pose, ref), ref, None, 1.0)


def old_smc_literal(g, m, ref):
    return _old_smc(g, tracking_error(m.pose, ref), ref, m.velocity, -1.0)


def old_lqr(p, m, ref):
    e = tracking_error(m.pose, ref)
    v = jnp.maximum(ref.v, p.v_floor)
    if p.schedule == "exact":
        gain = lqr_gain(v, ref.w, jnp.diag(p.q), jnp.diag(p.r), p.ts)
    else:
        gain = interpolate_gain(p, v, ref.w)
    return jnp.stack([ref.v * jnp.cos(e[2]), ref.w]) - gain @ e


def old_nnfz_frozen(p, m, ref):
    e = tracking_error(m.pose, ref)
    y, _ = anfis.anfis_forward(p.premise, p.consequents, e / p.input_scales, p.rules)
    return jnp.stack([ref.v * jnp.cos(e[2]), ref.w]) + p.output_scales * y


def old_nnfz_adapting(p, m, ref):
    """Two steps from the initial state; the first step's update changes the second."""
    state = anfis.nnfz_init(p, jax.random.key(0))
    commands = []
    for _ in range(2):
        e = tracking_error(m.pose, ref)
        ff = jnp.stack([ref.v * jnp.cos(e[2]), ref.w])
        target = (smc_command(p.teacher, e, ref) - ff) / p.output_scales
        y, state = anfis.adapt_step(p, state, e / p.input_scales, target)
        commands.append(ff + p.output_scales * y)
    return jnp.stack(commands)


def new_adapting(c, m, ref):
    state, commands = c.init(jax.random.key(0)), []
    for _ in range(2):
        u, state = c.apply(state, m, ref)
        commands.append(u)
    return jnp.stack(commands)


def new_stateless(c, m, ref):
    return c.apply(c.init(jax.random.key(0)), m, ref)[0]


CASES = {
    "kanayama": (lambda: kanayama(kx=3.0, ky=50.0, ktheta=7.0), old_kanayama, new_stateless),
    "pd": (lambda: pd(kp=(1.3, 2.1, 1.7), kd=(0.2, 0.3, 0.1)), old_pd, new_stateless),
    "smc": (smc, old_smc, new_stateless),
    "smc_literal": (lambda: smc(literal=True), old_smc_literal, new_stateless),
    "lqr": (lqr, old_lqr, new_stateless),
    "lqr_exact": (lambda: lqr(schedule="exact"), old_lqr, new_stateless),
    "nnfz_frozen": (
        lambda: anfis.nnfz(options=anfis.NNFZOptions(adapt=False)),
        old_nnfz_frozen,
        new_stateless,
    ),
    "nnfz": (anfis.nnfz, old_nnfz_adapting, new_adapting),
}


def test_feed_forward_is_v_cos_e3_and_w():
    ref = ReferenceSample(*map(jnp.float32, (0.0, 0.0, 0.0, 0.2, -0.5, 0.0, 0.0)))
    np.testing.assert_allclose(
        feed_forward(jnp.array([0.7, -0.4, np.pi / 3]), ref), [0.1, -0.5], rtol=1e-6
    )
    np.testing.assert_array_equal(feed_forward(jnp.zeros(3), ref), np.float32([0.2, -0.5]))


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.slow
def test_commands_are_bitwise_the_formula_before_the_refactor(inputs, case):
    """Jitted and vmapped over 64 random (measurement, reference) pairs, and eagerly on
    one: the controller's command equals its former inlined formula bit for bit."""
    build, old, new = CASES[case]
    controller = build()
    measurement, ref = inputs
    got = jax.jit(jax.vmap(lambda m, r: new(controller, m, r)))(measurement, ref)
    want = jax.jit(jax.vmap(lambda m, r: old(controller.params, m, r)))(measurement, ref)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    one = lambda tree: jax.tree_util.tree_map(lambda a: a[3], tree)  # noqa: E731
    np.testing.assert_array_equal(
        np.asarray(new(controller, one(measurement), one(ref))),
        np.asarray(old(controller.params, one(measurement), one(ref))),
    )
    assert np.all(np.isfinite(np.asarray(got)))


@pytest.mark.parametrize(
    "module, build, exact",
    [
        ("kanayama", kanayama, True),
        ("pd", pd, True),
        ("lqr", lqr, True),
        ("anfis.controller", lambda: anfis.nnfz(options=anfis.NNFZOptions(adapt=False)), True),
        ("smc", smc, False),
    ],
    ids=["kanayama", "pd", "lqr", "nnfz", "smc"],
)
def test_every_controller_takes_its_feed_forward_from_tracking(
    inputs, monkeypatch, module, build, exact
):
    """One path: shifting the feed-forward a module uses shifts its command (exactly for
    laws that only add feedback to it; the SMC's sliding surface also sees it)."""
    controller = build()
    measurement, ref = inputs
    run = jax.vmap(lambda m, r: new_stateless(controller, m, r))
    before = np.asarray(run(measurement, ref))
    shift = jnp.array([0.125, -0.25], jnp.float32)
    module = importlib.import_module(f"jaxtrack.controllers.{module}")
    monkeypatch.setattr(module, "feed_forward", lambda e, r: feed_forward(e, r) + shift)
    after = np.asarray(run(measurement, ref))
    if exact:
        np.testing.assert_allclose(after - before, np.broadcast_to(shift, before.shape), atol=1e-5)
    else:
        assert np.all(np.any(after != before, axis=-1))


def test_shapes_at_the_controller_seam_are_checked(inputs):
    """One robot per call: a batched measurement, a wrong error or a controller that
    returns a wrong command shape fail at the seam, naming the shapes."""
    measurement, ref = inputs
    controller = kanayama()
    with pytest.raises(AssertionError, match=r"\(64, 3\)"):
        controller.apply((), measurement, ref)
    one = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
    with pytest.raises(AssertionError, match=r"\(2,\)"):
        feed_forward(jnp.zeros(2), one(ref))
    wrong = controller.replace(apply_fn=lambda p, s, m, r: (jnp.zeros(3), s))
    with pytest.raises(AssertionError, match=r"\(3,\)"):
        jax.jit(lambda m, r: wrong.apply((), m, r))(one(measurement), one(ref))
