"""jaxtrack.inspection and jaxtrack.inspection_plots: the recorded gains, weights, rule
activations and Lyapunov values against independent NumPy computations."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest

from jaxtrack import inspection as ins
from jaxtrack import learned
from jaxtrack import metrics as M
from jaxtrack.controllers import hybrid_fixed, kanayama
from jaxtrack.controllers.policy import HeldState, decision_observation
from jaxtrack.learned import notebook_run
from jaxtrack.references import feasible_variant, figure_eight, sample
from jaxtrack.rl.networks import Actor
from jaxtrack.rollout import simulate
from jaxtrack.tracking import Measurement, clip_integral

matplotlib.use("Agg")

ROBOTS, DURATION = 3, 0.6  # 60 samples, 6 decisions


@pytest.fixture(scope="module")
def setup():
    """A hybrid policy with random actor weights (its actions vary with the state) and
    its trace on the figure-eight under the force scenario."""
    base = learned.TrainConfig()
    config = dataclasses.replace(base, td3=dataclasses.replace(base.td3, hidden_sizes=(16, 16)))
    actor = Actor(hidden_sizes=(16, 16), action_size=13)
    params = actor.init(jax.random.key(3), jnp.zeros((13,)))
    policy = learned.policy_from_params(config, params)
    ref = feasible_variant(figure_eight())
    scen = ins.scenarios()["force"]
    tr = ins.trace(policy, ref, scen, DURATION, ROBOTS, key=jax.random.key(0))
    return config, actor, params, policy, ref, scen, tr


@pytest.mark.slow
def test_trace_is_simulate_rollout(setup):
    _, _, _, policy, ref, scen, tr = setup
    run = simulate(policy, ref, DURATION, "dynamic", scen, None, ROBOTS, jax.random.key(0))
    chex.assert_trees_all_close(tr.rollout.pose, run.pose, atol=1e-6)
    chex.assert_trees_all_close(tr.rollout.command, run.command, atol=1e-6)


@pytest.mark.slow
def test_gains_are_the_decoded_actions_of_the_recorded_states(setup):
    """At every decision sample the recorded gains equal decode(actor(eq. 13 obs)), the
    observation rebuilt from the recorded errors (the force scenario has no noise, so
    measured = true pose); between decisions they are held."""
    config, actor, params, policy, ref, _, tr = setup
    env = learned.make_env(config)
    robot, scales, ts = env.robot, env.config.scales(), env.robot.ts
    interval = env.config.decision_interval
    error, pose, velocity = (
        np.asarray(x) for x in (tr.rollout.error, tr.rollout.pose, tr.rollout.velocity)
    )
    gains = np.asarray(tr.gains)
    for r in range(ROBOTS):
        integral = jnp.zeros(3)
        for k in range(error.shape[1]):
            if k % interval == 0:
                rs = sample(ref, jnp.float32(k * ts))
                m = Measurement(pose=jnp.asarray(pose[r, k]), velocity=jnp.asarray(velocity[r, k]))
                held = HeldState(decoded=None, inner=None, integral=integral)  # no history
                obs = decision_observation(held, m, rs, robot, scales)
                expected = ins.flat_gains(env.structure.decode(actor.apply(params, obs)))
                np.testing.assert_allclose(gains[r, k], np.asarray(expected), rtol=2e-5, atol=2e-5)
            else:
                np.testing.assert_array_equal(gains[r, k], gains[r, k - 1])
            integral = clip_integral(integral + ts * jnp.asarray(error[r, k]), scales)
    assert np.ptp(gains[:, :, :10], axis=(0, 1)).max() > 1e-3  # the actions do vary


def test_fusion_weights_are_the_softmax_of_the_logits(setup):
    tr = setup[-1]
    logits = np.asarray(tr.gains, np.float64)[..., 10:]
    expected = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(tr.weights), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.weights).sum(-1), 1.0, atol=1e-6)


def test_rule_activations_are_eq_18_20_in_numpy(setup):
    """At sample 0 the premises are the pre-trained ones: the product of Gaussians on the
    grid, normalised, in NumPy; at every sample the activations sum to one."""
    tr = setup[-1]
    firing = np.asarray(tr.firing, np.float64)
    np.testing.assert_allclose(firing.sum(-1), 1.0, atol=1e-5)
    assert firing.min() >= 0
    c = np.asarray(tr.premise_before.centres, np.float64)
    w = np.asarray(tr.premise_before.widths, np.float64)
    scales = np.array([0.3, 0.3, 0.5])
    for r in range(ROBOTS):
        x = np.asarray(tr.rollout.error[r, 0], np.float64) / scales  # no noise: measured = true
        for ch, inputs in enumerate(tr.rules.inputs):
            mu = [
                np.exp(-((x[i] - c[ch, n]) ** 2) / (2 * w[ch, n] ** 2))
                for n, i in enumerate(inputs)
            ]
            grid = np.multiply.outer(mu[0], mu[1]).reshape(-1)
            np.testing.assert_allclose(firing[r, 0, ch], grid / grid.sum(), rtol=1e-4, atol=1e-6)


def test_lyapunov_value_matches_numpy(setup):
    tr = setup[-1]
    e = np.asarray(tr.rollout.error, np.float64)
    v, w = np.asarray(tr.rollout.velocity, np.float64).transpose(2, 0, 1)
    vd, wd = np.asarray(tr.rollout.reference_velocity, np.float64).transpose(2, 0, 1)
    e1, e2, e3 = e.transpose(2, 0, 1)
    lam1, lam2 = M.LYAPUNOV_LAMBDA
    s1 = e2 * w - v + vd * np.cos(e3) + lam1 * e1  # eq. 7 and 25
    s2 = -e1 * w + vd * np.sin(e3) + lam2 * e2  # eq. 8 and 25
    expected = 0.5 * (s1**2 + s2**2 + e1**2 + e2**2 + e3**2)
    np.testing.assert_allclose(np.asarray(tr.lyapunov), expected, rtol=1e-4, atol=1e-7)


def test_force_and_adaptation_are_recorded(setup):
    tr = setup[-1]
    force = np.asarray(tr.force)
    assert set(np.unique(force)) <= {0.0, 5.0}  # 5 N impulses (section 5.4)
    # the NNFZ adapted: each robot's consequents moved from the pre-trained ones
    moved = np.abs(np.asarray(tr.consequents_after) - np.asarray(tr.consequents_before)[None])
    assert tr.consequents_after.shape == (ROBOTS, *tr.consequents_before.shape)
    assert moved.reshape(ROBOTS, -1).max(axis=1).min() > 0


@pytest.mark.slow
def test_hybrid_fixed_holds_its_gains():
    ref = feasible_variant(figure_eight())
    fixed = hybrid_fixed()
    tr = ins.trace(fixed, ref, "nominal", 0.1, 2, key=jax.random.key(1))
    expected = np.asarray(ins.flat_gains(fixed.params.gains))
    np.testing.assert_array_equal(np.asarray(tr.gains), np.broadcast_to(expected, tr.gains.shape))
    summary = ins.weight_summary(tr)
    assert summary["max_step_change"] == 0.0 and max(summary["std_in_time"].values()) == 0.0
    assert all(v == 0.0 for v in ins.gain_spread(tr, expected).values())


def test_binned_and_ring_offsets():
    x = np.arange(12.0)
    centres, means, stds = ins.binned(x, 2 * x, bins=3)
    np.testing.assert_allclose(centres, [1.5, 5.5, 9.5])
    np.testing.assert_allclose(means[:, 0], [3.0, 11.0, 19.0])
    np.testing.assert_allclose(stds[:, 0], 2 * np.std([0.0, 1, 2, 3]))
    off = np.asarray(ins.ring_offsets(jax.random.key(0), 64, 0.4, 0.1))
    np.testing.assert_allclose(np.hypot(off[:, 0], off[:, 1]), 0.4, rtol=1e-5)
    assert np.abs(off[:, 2]).max() <= 0.1


def test_bad_input_is_one_sentence(tmp_path):
    ref = feasible_variant(figure_eight())
    with pytest.raises(ValueError, match=r"^trace needs a trained hybrid policy .* 'kanayama'\.$"):
        ins.trace(kanayama(), ref)
    with pytest.raises(ValueError, match=r"^robots must be a positive integer, got 0\.$"):
        ins.trace(hybrid_fixed(), ref, robots=0)
    with pytest.raises(ValueError, match=r"^duration must be a number of seconds"):
        ins.trace(hybrid_fixed(), ref, duration=-1.0)
    with pytest.raises(ValueError, match=r"^bins must be a positive integer, got 0\.$"):
        ins.binned(np.arange(5.0), np.arange(5.0), bins=0)
    with pytest.raises(ValueError, match=r"^baselines must be registry controllers"):
        ins.best_baseline(["nope"], ref)
    with pytest.raises(
        ValueError, match=r"is not a training run \(it has no train_config\.json\)\.$"
    ):
        notebook_run.run_to_inspect(tmp_path)


@pytest.mark.slow
def test_every_figure_is_labelled(setup):
    """Each figure draws something, and every axes with data has both axis labels."""
    from jaxtrack import inspection_plots as iplots

    *_, ref, scen, tr = setup
    import matplotlib.pyplot as plt

    base = simulate(hybrid_fixed(), ref, DURATION, "dynamic", scen, None, ROBOTS, jax.random.key(0))
    figures = [
        iplots.trajectory_figure(tr, base, "hybrid-fixed"),
        iplots.gains_over_time(tr),
        iplots.gains_vs_state(tr, bins=4),
        iplots.gains_by_group({"a": tr, "b": tr}, "groups"),
        iplots.membership_figure(tr),
        iplots.consequent_figure(tr),
        iplots.firing_figure(tr),
        iplots.lyapunov_figure(tr),
    ]
    for fig in figures:
        drawn = [ax for ax in fig.axes if ax.lines or ax.images or ax.patches]
        assert drawn
        for ax in drawn:
            assert ax.get_ylabel(), (fig, ax.get_title())
        assert any(ax.get_xlabel() for ax in drawn), fig
        plt.close(fig)


def test_the_users_own_run_comes_before_the_shipped_one(tmp_path, monkeypatch):
    from jaxtrack.learned import RUN_FILE

    for where in ("models/hybrid-seed0", "runs/hybrid-seed0"):
        (tmp_path / where).mkdir(parents=True)
        (tmp_path / where / RUN_FILE).write_text("{}")
    monkeypatch.chdir(tmp_path)
    assert notebook_run.run_to_inspect() == tmp_path / "runs" / "hybrid-seed0"
    (tmp_path / "runs" / "hybrid-seed0" / RUN_FILE).unlink()
    assert notebook_run.run_to_inspect() == tmp_path / "models" / "hybrid-seed0"
