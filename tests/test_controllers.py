"""Controllers against their theory: Lyapunov decrease, convergence, Riccati oracle."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxtrack as jt
from jaxtrack.controllers.fusion import fuse, fusion_weights
from jaxtrack.controllers.kanayama import lyapunov
from jaxtrack.controllers.lqr import lqr_gain
from jaxtrack.controllers.pd import PDGains, pd_command
from jaxtrack.references import sample

ROBOTS, DURATION = 16, 40.0


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
@pytest.mark.slow
def test_kanayama_lyapunov_function_never_increases(feasible_references, name):
    """Noise-free kinematic rollouts with the limits lifted; eq. 6 errors of the true
    pose. Sampled-data control adds O(Ts^2) per step, hence the small tolerance."""
    controller = jt.controllers.kanayama()
    robot = jt.RobotParams().unlimited().replace(ts=0.001)
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    offsets = np.stack([0.25 * np.cos(angles), 0.25 * np.sin(angles), 0.3 * np.cos(3 * angles)], -1)
    rollout = jt.simulate(
        controller,
        feasible_references[name],
        duration=10.0,
        plant="kinematic",
        robots=8,
        initial_offset=offsets,
        robot=robot,
    )
    v = jax.vmap(jax.vmap(lambda e: lyapunov(controller.params, e)))(rollout.error)
    increase = np.asarray(jnp.diff(v, axis=1))
    print(
        f"{name}: V0 min {float(v[:, 0].min()):.4f}, max step increase {increase.max():.2e}, "
        f"V(10 s) max {float(v[:, -1].max()):.2e}"
    )
    assert increase.max() < 1e-7, increase.max()
    assert float(v[:, -1].max()) < 0.05 * float(v[:, 0].min())


@pytest.fixture(scope="module")
def smc_runs(feasible_references):
    out = {}
    for literal in (False, True):
        for name, ref in feasible_references.items():
            out[literal, name] = jt.simulate(
                jt.controllers.smc(literal=literal),
                ref,
                duration=DURATION,
                robots=ROBOTS,
                key=jax.random.key(1),
            )
    return out


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
@pytest.mark.slow
def test_corrected_smc_converges_from_random_offsets(smc_runs, name):
    run = smc_runs[False, name]
    chex.assert_shape([run.pose, run.error], (ROBOTS, round(DURATION / run.ts), 3))
    chex.assert_tree_all_finite(run)
    final = np.asarray(run.position_error[:, -1])
    heading = np.abs(np.asarray(run.error[:, -1, 2]))
    print(f"corrected SMC on {name}: final position error max {final.max():.4f} m")
    assert final.max() < 0.01 and heading.max() < 0.05


@pytest.mark.parametrize("name", ["circle", "figure_eight"])
def test_paper_literal_smc_diverges_or_drives_backwards(smc_runs, name):
    run = smc_runs[True, name]
    final = np.asarray(run.position_error[:, -1])
    heading = np.abs(np.asarray(run.error[:, -1, 2]))
    backwards = np.asarray(run.velocity[:, -1, 0]) < 0
    print(
        f"literal SMC on {name}: final position error min {final.min():.3f} m, "
        f"|e3| mean {heading.mean():.2f} rad, driving backwards {backwards.mean():.0%}"
    )
    assert np.all((final > 0.5) | (heading > np.pi / 2))


@pytest.mark.parametrize("v_d, w_d", [(0.234, 0.117), (0.15, -0.6), (0.05, 0.0), (0.26, 1.5)])
@pytest.mark.slow
def test_lqr_gain_matches_scipy_riccati(v_d, w_d):
    q, r, ts = np.array([1.0, 4.0, 1.0]), np.array([1.0, 0.5]), 0.01
    a = np.array([[0, w_d, 0], [-w_d, 0, v_d], [0, 0, 0]])
    b = np.array([[-1.0, 0], [0, 0], [0, -1]])
    m = np.zeros((5, 5))
    m[:3, :3], m[:3, 3:] = a, b
    e = scipy.linalg.expm(m * ts)
    ad, bd = e[:3, :3], e[:3, 3:]
    x = scipy.linalg.solve_discrete_are(ad, bd, np.diag(q), np.diag(r))
    expected = np.linalg.solve(np.diag(r) + bd.T @ x @ bd, bd.T @ x @ ad)
    got = lqr_gain(
        jnp.float32(v_d),
        jnp.float32(w_d),
        jnp.diag(jnp.asarray(q, jnp.float32)),
        jnp.diag(jnp.asarray(r, jnp.float32)),
        ts,
    )
    rel = np.linalg.norm(np.asarray(got) - expected) / np.linalg.norm(expected)
    assert rel < 1e-5, rel
    with jax.enable_x64(True):
        got64 = lqr_gain(
            jnp.float64(v_d),
            jnp.float64(w_d),
            jnp.diag(jnp.asarray(q)),
            jnp.diag(jnp.asarray(r)),
            ts,
        )
        chex.assert_trees_all_close(got64, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_lqr_gain_table_interpolation_is_close_to_the_exact_schedule():
    from jaxtrack.controllers.lqr import interpolate_gain

    ctrl = jt.controllers.lqr()
    points = jax.random.uniform(
        jax.random.key(0), (64, 2), minval=jnp.array([0.06, -1.9]), maxval=jnp.array([0.59, 1.9])
    )
    p = ctrl.params
    exact = jax.vmap(lambda x: lqr_gain(x[0], x[1], jnp.diag(p.q), jnp.diag(p.r), p.ts))(points)
    table = jax.vmap(lambda x: interpolate_gain(p, x[0], x[1]))(points)
    rel = jnp.linalg.norm(table - exact, axis=(1, 2)) / jnp.linalg.norm(exact, axis=(1, 2))
    assert float(rel.max()) < 1e-3, float(rel.max())


def test_lqr_gain_table_is_solved_once_per_weights_and_in_place_when_traced():
    from jaxtrack.controllers.lqr import gain_table

    first, again = jt.controllers.lqr(), jt.controllers.lqr()
    assert again.params.table is first.params.table  # the cached solve
    p = first.params
    chex.assert_trees_all_close(
        first.params.table, gain_table(p.q, p.r, ts=p.ts, v_floor=p.v_floor), rtol=1e-6
    )
    other = jt.controllers.lqr(q=(1.0, 1.0, 1.0))
    assert other.params.table is not first.params.table
    assert float(jnp.abs(other.params.table - first.params.table).max()) > 1e-3
    traced = jax.jit(lambda q: jt.controllers.lqr(q=q).params.table)(jnp.asarray(p.q))
    chex.assert_trees_all_close(traced, first.params.table, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_lqr_tracks_both_feasible_references(feasible_references):
    for ref in feasible_references.values():
        run = jt.simulate(
            jt.controllers.lqr(), ref, duration=DURATION, robots=ROBOTS, key=jax.random.key(1)
        )
        assert float(run.position_error[:, -1].max()) < 0.01


def test_pd_law_and_fusion_match_hand_computation():
    ref = sample(jt.references.circle(), jnp.float32(0.0))  # v_d 0.4, w_d 0.2
    gains = PDGains(kp=jnp.array([1.0, 2.0, 3.0]), kd=jnp.array([0.5, 0.25, 0.125]))
    e, de = jnp.array([0.1, -0.2, 0.3]), jnp.array([0.01, 0.02, -0.04])
    u = pd_command(gains, e, de, ref)
    by_hand = np.array([0.4 * np.cos(0.3) + 0.1 + 0.005, 0.2 - 0.4 + 0.9 + 0.005 - 0.005])
    chex.assert_trees_all_close(u, by_hand, rtol=1e-6)
    logits = jnp.array([0.0, np.log(2.0), np.log(5.0)])
    commands = jnp.array([[1.0, 0.0], [0.0, 1.0], [2.0, -1.0]])
    chex.assert_trees_all_close(
        (fusion_weights(logits), fuse(logits, commands)),
        (np.array([0.125, 0.25, 0.625]), np.array([1.375, -0.375])),
        rtol=1e-6,
    )


@pytest.mark.parametrize(
    "build, message",
    [
        (
            lambda: jt.controllers.kanayama(kx=float("nan")),
            "kanayama: kx must be a number >= 0 and at most 2000",
        ),
        (lambda: jt.controllers.kanayama(ky=0.0), "kanayama: ky must be a number > 0"),
        (lambda: jt.controllers.smc(eta=(0.1, -1.0)), "smc: eta must be 2 numbers"),
        (
            lambda: jt.controllers.smc(lam=(1.0, 2.0, 3.0)),
            r"smc: lam must be 2 numbers .* got shape \(3,\)",
        ),
        (lambda: jt.controllers.lqr(q=(1.0, float("inf"), 1.0)), "lqr: q must be 3 numbers"),
    ],
)
def test_bad_gains_fail_with_one_sentence(build, message):
    with pytest.raises(ValueError, match=message):
        build()
