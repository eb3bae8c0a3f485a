"""NNFZ / ANFIS (eq. 18-24): forward pass, gradients, offline (Jang's hybrid) learning, online
RLS and the adapting controller in closed loop (issue 3)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import jaxtrack as jt
from jaxtrack.controllers import anfis
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement

# ----------------------------------------------------------------------------- helpers


def random_premise(rng: np.random.Generator, rules: anfis.RuleBase, dtype=jnp.float64):
    shape = (anfis.N_CHANNELS, rules.n_in, rules.n_mfs)
    centres = rng.uniform(-1.2, 1.2, shape)
    widths = rng.uniform(0.2, 0.8, shape)
    premise = anfis.Premise(jnp.asarray(centres, dtype), jnp.asarray(np.log(widths), dtype))
    return premise, centres, widths


def numpy_anfis(centres, widths, consequents, x, inputs):
    """Straightforward eq. 18-21: loops over channels and rules, products of memberships."""
    out = []
    for c, channel_inputs in enumerate(inputs):
        xs = x[list(channel_inputs)]
        n_mfs = centres.shape[-1]
        strengths, linear = [], []
        for rule, mfs in enumerate(itertools.product(range(n_mfs), repeat=len(xs))):
            mu = [
                np.exp(-((xs[i] - centres[c, i, m]) ** 2) / (2 * widths[c, i, m] ** 2))
                for i, m in enumerate(mfs)
            ]
            strengths.append(np.prod(mu))
            p = consequents[c, :, rule]
            linear.append(p[0] + p[1] * x[0] + p[2] * x[1] + p[3] * x[2])
        strengths = np.array(strengths)
        out.append(np.sum(strengths / strengths.sum() * np.array(linear)))
    return np.array(out)


# ------------------------------------------------------------------ forward (eq. 18-21)


@pytest.mark.parametrize(("rules", "n_mfs"), [("channel", 5), ("full", 5), ("channel", 3)])
@pytest.mark.slow
def test_forward_matches_numpy(rules, n_mfs):
    rng = np.random.default_rng(0)
    structure = anfis.rule_base(rules, n_mfs)
    with jax.enable_x64(True):
        for _ in range(5):
            premise, centres, widths = random_premise(rng, structure)
            consequents = rng.normal(size=(2, 4, structure.n_rules))
            x = rng.uniform(-1.5, 1.5, 3)
            y, wbar = anfis.anfis_forward(
                premise, jnp.asarray(consequents), jnp.asarray(x), structure
            )
            expected = numpy_anfis(centres, widths, consequents, x, structure.inputs)
            np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(np.asarray(wbar).sum(axis=-1), 1.0, atol=1e-12)


def test_rule_counts():
    assert anfis.rule_base("channel").n_rules == 25
    assert anfis.rule_base("full").n_rules == 125
    assert anfis.rule_base("channel").inputs == ((0, 2), (1, 2))


_far = st.floats(-1001.5, 1001.5, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(x1=_far, x2=_far, x3=_far)
@example(x1=1001.0, x2=-1001.0, x3=1001.0)
@example(x1=0.0, x2=0.0, x3=0.0)
def test_normalized_firing_sums_to_one_far_outside(x1, x2, x3):
    """Inputs up to 1e3 beyond the membership range [-1, 1]: every w_j underflows to 0 in
    linear space, the log-space softmax still gives finite strengths that sum to 1."""
    premise = anfis.init_premise(anfis.rule_base())
    x = jnp.array([x1, x2, x3], jnp.float32)
    _, wbar = _forward_default(premise, x)
    wbar = np.asarray(wbar)
    assert np.all(np.isfinite(wbar))
    assert np.all(wbar >= 0)
    np.testing.assert_allclose(wbar.sum(axis=-1), 1.0, atol=1e-5)


@jax.jit
def _forward_default(premise, x):
    rules = anfis.rule_base()
    consequents = jnp.ones((2, 4, rules.n_rules), jnp.float32)
    return anfis.anfis_forward(premise, consequents, x, rules)


# ------------------------------------------------------------------------- gradients


@pytest.mark.slow
def test_gradients_match_central_differences():
    rng = np.random.default_rng(1)
    rules = anfis.rule_base()
    with jax.enable_x64(True):
        _, centres, widths = random_premise(rng, rules)
        consequents = rng.normal(size=(2, 4, rules.n_rules))
        x = jnp.asarray(rng.uniform(-1, 1, 3))
        target = jnp.asarray(rng.normal(size=2))

        def loss(c, w, p):
            premise = anfis.Premise(c, jnp.log(w))
            y, _ = anfis.anfis_forward(premise, p, x, rules)
            return 0.5 * jnp.sum((target - y) ** 2)

        args = [jnp.asarray(centres), jnp.asarray(widths), jnp.asarray(consequents)]
        grads = jax.grad(loss, argnums=(0, 1, 2))(*args)
        h = 1e-6
        for which, grad in enumerate(grads):
            flat = np.asarray(args[which]).ravel()
            numeric = np.zeros_like(flat)
            for k in range(flat.size):
                plus, minus = flat.copy(), flat.copy()
                plus[k] += h
                minus[k] -= h
                a_plus = [*args]
                a_minus = [*args]
                a_plus[which] = jnp.asarray(plus.reshape(args[which].shape))
                a_minus[which] = jnp.asarray(minus.reshape(args[which].shape))
                numeric[k] = (float(loss(*a_plus)) - float(loss(*a_minus))) / (2 * h)
            grad = np.asarray(grad).ravel()
            assert np.linalg.norm(grad - numeric) <= 1e-5 * np.linalg.norm(numeric)
            np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-9)


# ------------------------------------------------------------------ offline learning


@pytest.mark.slow
def test_least_squares_recovers_known_consequents():
    rng = np.random.default_rng(2)
    rules = anfis.rule_base()
    with jax.enable_x64(True):
        # a well-posed grid (identifiable consequents): jittered even centres
        shape = (2, rules.n_in, rules.n_mfs)
        centres = np.linspace(-1, 1, rules.n_mfs) + rng.uniform(-0.1, 0.1, shape)
        premise = anfis.Premise(jnp.asarray(centres), jnp.full(shape, np.log(0.35)))
        truth = jnp.asarray(rng.normal(size=(2, 4, rules.n_rules)))
        x = jnp.asarray(rng.uniform(-1.5, 1.5, (3000, 3)))
        y = jax.vmap(lambda xk: anfis.anfis_forward(premise, truth, xk, rules)[0])(x)
        found = anfis.least_squares_consequents(premise, x, y, rules, ridge=0.0)
        error = float(jnp.max(jnp.abs(found - truth)))
    print(f"\nmax |p_LS - p_true| = {error:.2e}")
    assert error < 1e-4


def _nonlinear_target(x):
    """Steps away from the initial MF centres, so placing the premises matters."""
    return jnp.stack(
        [jnp.tanh(6 * (x[:, 0] - 0.4)), jnp.tanh(6 * (x[:, 1] + 0.3)) * jnp.cos(x[:, 2])]
    )


@pytest.mark.slow
def test_jang_hybrid_learning_lowers_error_every_epoch():
    rules = anfis.rule_base(n_mfs=3)
    with jax.enable_x64(True):
        x = jax.random.uniform(jax.random.key(3), (2000, 3), jnp.float64, -1.0, 1.0)
        y = _nonlinear_target(x).T
        premise = anfis.init_premise(rules)
        premise = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), premise)
        result = anfis.jang_hybrid_learning(premise, x, y, rules, epochs=15, premise_steps=20)
        losses = np.asarray(result.losses)
    print("\nJang hybrid-learning loss per epoch:", np.array2string(losses, precision=6))
    steps = np.diff(losses)
    # never rises (up to float64 round-off), and falls while not yet converged
    assert np.all(steps <= 1e-12 * losses[:-1])
    not_converged = np.abs(steps) > 1e-4 * losses[:-1]
    assert np.all(steps[not_converged] < 0)
    # gradient descent on the premises matters: least squares alone stops at losses[0]
    assert losses[-1] < 0.6 * losses[0]


@pytest.mark.slow
def test_pretrained_nnfz_fits_teacher():
    """nnfz()'s offline pre-training fits the SMC teacher far better than zero consequents."""
    controller = jt.controllers.smc()
    x, y = anfis.teacher_data(
        jax.random.key(42),
        controller.params,
        jnp.asarray(anfis.INPUT_SCALES),
        jnp.asarray(anfis.OUTPUT_SCALES),
        samples=2048,
    )
    params = anfis.nnfz().params
    trained = anfis.batch_loss(params.premise, params.consequents, x, y, params.rules)
    untrained = anfis.batch_loss(params.premise, 0 * params.consequents, x, y, params.rules)
    print(
        f"\nteacher loss: pre-trained {float(trained):.5f}, zero consequents {float(untrained):.5f}"
    )
    assert float(trained) < 0.2 * float(untrained)
    # memoised and deterministic: same parameters on a second construction
    again = anfis.nnfz().params
    assert np.array_equal(np.asarray(again.consequents), np.asarray(params.consequents))


# ---------------------------------------------------------------------------- RLS


def _rls_run(thetas, psis, targets, forgetting, p0=1e6, p_max=1e12):
    n = psis.shape[1]
    update = jax.jit(anfis.rls_global_update)

    def body(carry, inputs):
        theta, p = carry
        psi, target = inputs
        return update(theta, p, psi, target, forgetting, p_max), theta

    init = (jnp.zeros(n, psis.dtype), p0 * jnp.eye(n, dtype=psis.dtype))
    (theta, _), history = jax.lax.scan(body, init, (psis, targets))
    return theta, history


def test_global_rls_converges_to_batch_least_squares():
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        psis = jnp.asarray(rng.normal(size=(600, 8)))
        truth = rng.normal(size=8)
        targets = psis @ truth + 0.1 * jnp.asarray(rng.normal(size=600))
        theta, _ = _rls_run(None, psis, targets, forgetting=1.0)
        batch = np.linalg.lstsq(np.asarray(psis), np.asarray(targets), rcond=None)[0]
        gap = float(np.max(np.abs(np.asarray(theta) - batch)))
    print(f"\n|theta_RLS - theta_LS|_max = {gap:.2e}")
    assert gap < 1e-5


def test_global_rls_with_forgetting_tracks_a_step():
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        psis = jnp.asarray(rng.normal(size=(800, 4)))
        before, after = np.array([1.0, -2.0, 0.5, 0.0]), np.array([-1.0, 1.0, 2.0, 3.0])
        truths = np.where(np.arange(800)[:, None] < 400, before, after)
        targets = jnp.sum(psis * truths, axis=1)
        forgetting_end, _ = _rls_run(None, psis, targets, forgetting=0.95)
        plain_end, _ = _rls_run(None, psis, targets, forgetting=1.0)
    tracked = float(np.max(np.abs(np.asarray(forgetting_end) - after)))
    stuck = float(np.max(np.abs(np.asarray(plain_end) - after)))
    print(f"\nafter the step: |error| with forgetting 0.95 {tracked:.2e}, without {stuck:.2f}")
    assert tracked < 1e-3
    assert stuck > 0.5


@pytest.mark.slow
def test_local_rls_single_rule_equals_global_rls():
    """With one rule of weight 1 the fuzzily weighted local form is exact RLS."""
    rng = np.random.default_rng(6)
    with jax.enable_x64(True):
        theta, p = jnp.zeros(4), 10.0 * jnp.eye(4)
        consequents = tuple(jnp.zeros(1) for _ in range(4))
        packed = anfis.pack_symmetric(10.0 * jnp.eye(4)[:, :, None])
        for _ in range(30):
            phi = jnp.asarray(np.r_[1.0, rng.normal(size=3)])
            target = jnp.asarray(rng.normal())
            theta, p = anfis.rls_global_update(theta, p, phi, target, 0.97, 1e9)
            consequents, packed = anfis.rls_local_update(
                consequents, packed, jnp.ones(1), phi, target, 0.97, 1e9
            )
        np.testing.assert_allclose(np.concatenate(consequents), theta, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(anfis.unpack_symmetric(packed)[:, :, 0], p, rtol=1e-9)


def test_local_rls_matches_matrix_algebra_with_the_trace_bound_active():
    """Many rules with random weights, the trace bound binding for some and slack for
    others: the packed,
    one-pass local update equals the textbook 4 x 4 matrix algebra written in NumPy
    (gain, update, divide by lambda, then scale to the trace bound)."""
    rng = np.random.default_rng(8)
    rules, forgetting, p_max = 12, 0.9, 3.0
    a = rng.normal(size=(rules, 4, 4))
    p = np.einsum("rij,rkj->rik", a, a) + 0.5 * np.eye(4)  # SPD, traces around 4-30
    p[: rules // 2] *= 0.1  # half the rules well inside the bound: the 1/lambda branch
    theta = rng.normal(size=(rules, 4))
    wbar = rng.dirichlet(np.ones(rules))
    phi = np.r_[1.0, rng.normal(size=3)]
    target = rng.normal()
    expected_theta, expected_p = [], []
    for j in range(rules):
        p_phi = p[j] @ phi
        gain = wbar[j] * p_phi / (forgetting + wbar[j] * phi @ p_phi)
        expected_theta.append(theta[j] + gain * (target - theta[j] @ phi))
        q = (p[j] - np.outer(gain, p_phi)) / forgetting
        expected_p.append(q * min(1.0, 4 * p_max / np.trace(q)))
    with jax.enable_x64(True):
        consequents, packed = anfis.rls_local_update(
            tuple(jnp.asarray(theta[:, i]) for i in range(4)),
            anfis.pack_symmetric(jnp.asarray(np.moveaxis(p, 0, -1))),
            jnp.asarray(wbar),
            jnp.asarray(phi),
            jnp.asarray(target),
            forgetting,
            p_max,
        )
        got_p = np.moveaxis(np.asarray(anfis.unpack_symmetric(packed)), -1, 0)
    np.testing.assert_allclose(np.stack(consequents, -1), expected_theta, rtol=1e-10)
    np.testing.assert_allclose(got_p, expected_p, rtol=1e-10, atol=1e-12)
    traces = np.trace(got_p, axis1=1, axis2=2)
    assert np.sum(np.isclose(traces, 4 * p_max)) >= 3, traces  # the bound binds for several
    assert np.sum(traces < 0.9 * 4 * p_max) >= 3, traces  # and is slack for several


@pytest.mark.slow
def test_learning_rate_schedule_eq24_and_premise_step():
    k = jnp.array([0, 1, 4, 100, 10_000])
    np.testing.assert_allclose(
        anfis.learning_rate(k, 0.01, 0.1), 0.01 / (1 + 0.1 * np.sqrt(np.asarray(k))), rtol=1e-6
    )
    controller = anfis.nnfz()
    params = controller.params
    x = jnp.array([0.4, -0.3, 0.2])
    target = jnp.array([0.1, -0.2])
    for step in (0, 100):
        state = controller.init(jax.random.key(0)).replace(k=jnp.int32(step))

        def loss(premise, state=state):
            y, _ = anfis.anfis_forward(premise, state.consequents, x, params.rules, None)
            return 0.5 * jnp.sum((target - y) ** 2)

        grad = jax.grad(loss)(state.premise)
        _, new = anfis.adapt_step(params, state, x, target)
        eta = 0.01 / (1 + 0.1 * np.sqrt(step))
        np.testing.assert_allclose(
            new.premise.centres, state.premise.centres - eta * grad.centres, rtol=1e-6, atol=1e-9
        )
        assert int(new.k) == step + 1


# ------------------------------------------------------------------ controller, closed loop


def _reference_sample(v=0.2, w=0.1):
    zero = jnp.float32(0.0)
    return ReferenceSample(
        x=zero, y=zero, theta=zero, v=jnp.float32(v), w=jnp.float32(w), dv=zero, dw=zero
    )


def test_frozen_controller_is_feed_forward_plus_pretrained_correction():
    controller = anfis.nnfz(options=anfis.NNFZOptions(adapt=False))
    params = controller.params
    state = controller.init(jax.random.key(0))
    assert state == ()
    pose = jnp.array([-0.05, 0.03, 0.1])
    ref = _reference_sample()
    u, state2 = controller.apply(state, Measurement(pose=pose, velocity=jnp.zeros(2)), ref)
    error = jt.tracking.tracking_error(pose, ref)
    y, _ = anfis.anfis_forward(
        params.premise, params.consequents, error / params.input_scales, params.rules
    )
    expected = jnp.stack([ref.v * jnp.cos(error[2]), ref.w]) + params.output_scales * y
    np.testing.assert_allclose(u, expected, rtol=1e-6)
    assert state2 == ()


def test_adapting_command_uses_pre_update_parameters():
    adaptive, frozen = anfis.nnfz(), anfis.nnfz(options=anfis.NNFZOptions(adapt=False))
    measurement = Measurement(pose=jnp.array([0.1, -0.1, 0.2]), velocity=jnp.zeros(2))
    ref = _reference_sample()
    u_adapt, state = adaptive.apply(adaptive.init(jax.random.key(0)), measurement, ref)
    u_frozen, _ = frozen.apply((), measurement, ref)
    np.testing.assert_allclose(u_adapt, u_frozen, rtol=1e-6)  # same parameters at k = 0
    changed = np.abs(
        np.asarray(state.consequents[0]) - np.asarray(adaptive.params.consequents[:, 0])
    )
    assert changed.max() > 0  # ... and the update has happened


CLOSED_LOOP_SECONDS = 30.0
CLOSED_LOOP_ROBOTS = 8


@pytest.fixture(scope="module")
def closed_loop():
    """Adapting and frozen NNFZ from random offsets on both feasible references."""
    out = {}
    for name, make in (
        ("circle", jt.references.circle),
        ("figure_eight", jt.references.figure_eight),
    ):
        reference = jt.references.feasible_variant(make())
        for label, controller in (
            ("adapt", anfis.nnfz()),
            ("frozen", anfis.nnfz(options=anfis.NNFZOptions(adapt=False))),
            ("untrained", anfis.nnfz(pretraining=anfis.PretrainOptions(pretrain=False))),
            (
                "untrained_frozen",
                anfis.nnfz(
                    options=anfis.NNFZOptions(adapt=False),
                    pretraining=anfis.PretrainOptions(pretrain=False),
                ),
            ),
        ):
            rollout = jt.simulate(
                controller,
                reference,
                duration=CLOSED_LOOP_SECONDS,
                robots=CLOSED_LOOP_ROBOTS,
                key=jax.random.key(7),
            )
            teacher = np.abs(np.asarray(anfis.replay_teacher_error(controller, reference, rollout)))
            out[name, label] = (rollout, teacher)
    return out


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
@pytest.mark.slow
def test_online_adaptation_lowers_teacher_error(closed_loop, name):
    _, teacher = closed_loop[name, "adapt"]
    _, frozen = closed_loop[name, "frozen"]
    third = teacher.shape[1] // 3
    first, last = teacher[:, :third].mean(axis=(0, 1)), teacher[:, -third:].mean(axis=(0, 1))
    frozen_last = frozen[:, -third:].mean(axis=(0, 1))
    print(
        f"\n{name}: mean |u_SMC - u_NNFZ| (v m/s, w rad/s) first third {first}, "
        f"last third {last}; frozen NNFZ last third {frozen_last}"
    )
    assert np.all(last < first)


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
def test_online_adaptation_learns_the_teacher_from_scratch(closed_loop, name):
    """Not just the transient dying out: started WITHOUT offline pre-training, the
    adapting ANFIS ends close to its teacher while the same ANFIS frozen stays far off.
    (With pre-training, the offline fit of the tuned SMC is already so close that the
    frozen and adapting controllers end at the same teacher error.)"""
    _, learned = closed_loop[name, "untrained"]
    _, frozen = closed_loop[name, "untrained_frozen"]
    third = learned.shape[1] // 3
    learned_last = learned[:, -third:].mean(axis=(0, 1))
    frozen_last = frozen[:, -third:].mean(axis=(0, 1))
    print(
        f"\n{name}, no pre-training: teacher error last third adapting {learned_last}, "
        f"frozen {frozen_last}"
    )
    assert np.all(learned_last < 0.01 * frozen_last)


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
def test_nnfz_converges_from_random_offsets(closed_loop, name):
    rollout, _ = closed_loop[name, "adapt"]
    assert not np.any(np.asarray(rollout.diverged))
    summary = jt.metrics.summarize(rollout)
    steady = np.asarray(summary["steady_rmse"])
    final = np.asarray(rollout.position_error[:, -500:]).max(axis=1)
    print(
        f"\n{name}: RMSE {float(np.mean(summary['rmse'])):.4f} m, steady-state RMSE "
        f"{float(np.mean(steady)):.4f} m, worst final-5-s error {float(final.max()):.4f} m"
    )
    assert np.all(final < 0.02)
    assert np.all(steady < 0.02)


@pytest.mark.slow
def test_each_robot_adapts_its_own_parameters():
    reference = jt.references.feasible_variant(jt.references.circle())
    final = jt.simulate(anfis.nnfz(), reference, duration=2.0, robots=3, record=False)
    consequents = np.asarray(final.controller.consequents[0])  # (robots, 2, R)
    assert consequents.shape[0] == 3
    assert not np.allclose(consequents[0], consequents[1])
    assert np.all(np.asarray(final.controller.k) == 200)


@pytest.mark.slow
def test_global_rls_form_runs_in_closed_loop():
    reference = jt.references.feasible_variant(jt.references.figure_eight())
    rollout = jt.simulate(
        anfis.nnfz(options=anfis.NNFZOptions(rls="global")), reference, duration=5.0, robots=2
    )
    assert not np.any(np.asarray(rollout.diverged))
    assert np.all(np.isfinite(np.asarray(rollout.command)))


@pytest.mark.slow
def test_full_125_rule_grid_option_runs():
    controller = anfis.nnfz(rules="full", pretraining=anfis.PretrainOptions(epochs=2, samples=2000))
    assert controller.params.consequents.shape == (2, 4, 125)
    reference = jt.references.feasible_variant(jt.references.circle())
    final = jt.simulate(controller, reference, duration=2.0, robots=2, record=False)
    assert not np.any(np.asarray(final.diverged))
    assert np.asarray(final.controller.covariance[0]).shape == (2, 2, 125)


# ------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"n_mfs": 1},
            r"n_mfs \(membership functions per input\) must be an integer >= 2, got 1\.",
        ),
        ({"n_mfs": 2.5}, r"n_mfs .* must be an integer >= 2, got 2\.5\."),
        ({"rules": "diagonal"}, r"rule_base must be 'channel', 'full' or two tuples"),
        ({"rules": ((0, 3), (1, 2))}, r"input indices in 0\.\.2 of the same length"),
        ({"rules": ((0,), (1, 2))}, r"of the same length, got"),
        ({"rules": ((0, 0), (1, 2))}, r"distinct input indices"),
        ({"width": 0.0}, r"width must be a positive finite number, got 0\.0\."),
        ({"width": -0.2}, r"width must be a positive finite number, got -0\.2\."),
        (
            {"options": anfis.NNFZOptions(forgetting=0.0)},
            r"forgetting must be in \(0, 1\], got 0\.0\.",
        ),
        (
            {"options": anfis.NNFZOptions(forgetting=1.01)},
            r"forgetting must be in \(0, 1\], got 1\.01\.",
        ),
        (
            {"options": anfis.NNFZOptions(eta0=-0.01)},
            r"eta0 must be a finite learning rate >= 0, got -0\.01\.",
        ),
        (
            {"options": anfis.NNFZOptions(beta=-1.0)},
            r"beta must be a finite decay factor >= 0, got -1\.0\.",
        ),
        (
            {"options": anfis.NNFZOptions(rls="diagonal")},
            r"rls must be 'local' or 'global', got 'diagonal'\.",
        ),
        ({"teacher": jt.controllers.kanayama()}, r"teacher must be the corrected SMC"),
    ],
)
def test_bad_input_one_clear_sentence(kwargs, message):
    with pytest.raises(ValueError, match=message):
        anfis.nnfz(pretraining=anfis.PretrainOptions(pretrain=False), **kwargs)


def test_too_few_pretraining_samples():
    with pytest.raises(
        ValueError, match=r"samples must be at least 4 x the 500 consequents .* got 512"
    ):
        anfis.nnfz(rules="full", pretraining=anfis.PretrainOptions(samples=512))


def test_bad_premise_arrays():
    rules = anfis.rule_base()
    with pytest.raises(ValueError, match=r"widths must be positive and finite, got minimum -0\.1"):
        anfis.init_premise(rules, widths=np.full((2, 2, 5), -0.1))
    with pytest.raises(
        ValueError, match=r"centres must have shape .* = \(2, 2, 5\) .* got \(2, 2, 4\)"
    ):
        anfis.init_premise(rules, centres=np.zeros((2, 2, 4)))


@pytest.mark.parametrize("rules", ["channel", "full"])
@pytest.mark.slow
def test_closed_form_premise_gradient_equals_autodiff(rules):
    rng = np.random.default_rng(7)
    rb = anfis.rule_base(rules)
    with jax.enable_x64(True):
        _, centres, widths = random_premise(rng, rb)
        premise = anfis.Premise(jnp.asarray(centres), jnp.log(jnp.asarray(widths)))
        consequents = tuple(jnp.asarray(rng.normal(size=(2, rb.n_rules))) for _ in range(4))
        x = jnp.asarray(rng.uniform(-1.5, 1.5, 3))
        target = jnp.asarray(rng.normal(size=2))

        def loss(p):
            y, _ = anfis.anfis_forward(p, consequents, x, rb, coefficient_axis=None)
            return 0.5 * jnp.sum((target - y) ** 2)

        expected = jax.grad(loss)(premise)
        y, wbar, got = anfis.premise_gradient(premise, consequents, x, target, rb)
        y_ref, wbar_ref = anfis.anfis_forward(premise, consequents, x, rb, coefficient_axis=None)
        np.testing.assert_allclose(y, y_ref, rtol=1e-12)
        np.testing.assert_allclose(wbar, wbar_ref, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.centres, expected.centres, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.log_widths, expected.log_widths, rtol=1e-9, atol=1e-12)
