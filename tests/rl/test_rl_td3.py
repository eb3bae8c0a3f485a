"""TD3 update rules on hand-computed batches (Algorithm 1, steps 10-15; docs/RL.md)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.rl import TD3, TD3Config, Transition
from jaxtrack.rl.td3 import (
    actor_loss,
    clipped_double_q_target,
    critic_loss,
    exploration_std,
    smoothed_target_action,
    soft_update,
)


def _cfg(**kw: object) -> TD3Config:
    base: dict = dict(hidden_sizes=(8, 8), batch_size=4, buffer_size=16, learning_starts=0)
    base.update(kw)
    return TD3Config(**base)


def _batch(n: int = 4, obs: int = 3, act: int = 1) -> Transition:
    k = jax.random.split(jax.random.key(7), 3)
    return Transition(
        obs=jax.random.normal(k[0], (n, obs)),
        action=jax.random.uniform(k[1], (n, act), minval=-1, maxval=1),
        reward=jnp.arange(n, dtype=jnp.float32),
        next_obs=jax.random.normal(k[2], (n, obs)),
        terminated=jnp.zeros((n,), jnp.float32),
    )


def test_clipped_double_q_target_by_hand() -> None:
    y = clipped_double_q_target(
        reward=jnp.array([1.0, 2.0, 3.0]),
        terminated=jnp.array([0.0, 1.0, 0.0]),
        next_q1=jnp.array([10.0, 5.0, -1.0]),
        next_q2=jnp.array([8.0, 7.0, -2.0]),
        gamma=0.9,
    )
    # min(10, 8) = 8 -> 1 + 7.2; terminated -> 2; min(-1, -2) = -2 -> 3 - 1.8
    np.testing.assert_allclose(y, [8.2, 2.0, 1.2], rtol=1e-6)


def _constant_critics(params: dict, c1: float, c2: float) -> dict:
    """Twin critic params whose outputs are the constants c1 and c2 everywhere."""
    zeroed = jax.tree_util.tree_map(jnp.zeros_like, params)
    last = sorted(zeroed["params"])[-1]
    bias = zeroed["params"][last]["bias"].at[:, 0].set(jnp.array([c1, c2]))
    zeroed["params"][last]["bias"] = bias
    return zeroed


@pytest.mark.parametrize(("c1", "c2"), [(5.0, 3.0), (-2.0, 4.0)])
@pytest.mark.slow
def test_target_uses_min_of_target_critics_and_masks_termination(c1: float, c2: float) -> None:
    cfg = _cfg(gamma=0.5, target_noise=0.2)
    td3 = TD3(cfg, 3, 1)
    state = td3.init(jax.random.key(0))
    state = state.replace(target_critic_params=_constant_critics(state.critic_params, c1, c2))
    batch = _batch().replace(terminated=jnp.array([0.0, 1.0, 0.0, 1.0]))
    y = td3.target(state, batch, jax.random.key(1))
    r = np.arange(4.0)
    expected = r + 0.5 * (1 - np.array([0, 1, 0, 1])) * min(c1, c2)
    np.testing.assert_allclose(y, expected, rtol=1e-6)


def test_truncated_transitions_bootstrap() -> None:
    # A truncation is stored as terminated = 0 (see test_rl_wrappers), so its target keeps
    # the bootstrap term, unlike a termination.
    y_trunc = clipped_double_q_target(jnp.array([1.0]), jnp.array([0.0]), 4.0, 6.0, 0.99)
    y_term = clipped_double_q_target(jnp.array([1.0]), jnp.array([1.0]), 4.0, 6.0, 0.99)
    np.testing.assert_allclose(y_trunc, [1.0 + 0.99 * 4.0], rtol=1e-6)
    np.testing.assert_allclose(y_term, [1.0], rtol=1e-6)


def test_smoothing_noise_is_clipped() -> None:
    a = smoothed_target_action(jnp.zeros((10_000, 1)), jax.random.key(0), 10.0, 0.5)
    assert float(jnp.max(jnp.abs(a))) == pytest.approx(0.5)
    assert float(jnp.mean(jnp.abs(a) == 0.5)) > 0.9  # std 10 -> nearly always clipped
    b = smoothed_target_action(jnp.full((10_000, 1), 0.9), jax.random.key(0), 0.2, 0.5)
    assert float(jnp.max(b)) == 1.0 and float(jnp.min(b)) >= 0.4 - 1e-6
    c = smoothed_target_action(jnp.zeros((10_000, 1)), jax.random.key(0), 0.2, 0.5)
    assert float(jnp.std(c)) == pytest.approx(0.2 * 0.987, rel=0.05)  # 2.5-sigma clip


def test_critic_loss_by_hand() -> None:
    q = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    y = jnp.array([1.0, 1.0])
    # critic 1: mean(0, 1) = 0.5; critic 2: mean(4, 9) = 6.5
    assert float(critic_loss(q, y)) == pytest.approx(7.0)
    assert float(actor_loss(jnp.array([1.0, 3.0]))) == pytest.approx(-2.0)


def test_soft_update_formula() -> None:
    target = {"a": jnp.array([1.0, 2.0]), "b": jnp.array(4.0)}
    online = {"a": jnp.array([3.0, 6.0]), "b": jnp.array(0.0)}
    out = soft_update(target, online, 0.25)
    chex.assert_trees_all_close(out, {"a": jnp.array([1.5, 3.0]), "b": jnp.array(3.0)})
    assert soft_update(target, online, 1.0)["b"] == 0.0


def _changed(a: object, b: object) -> bool:
    """True if any leaf of two same-structured trees differs."""
    chex.assert_trees_all_equal_shapes_and_dtypes(a, b)
    try:
        chex.assert_trees_all_equal(a, b)
    except AssertionError:
        return True
    return False


def test_actor_and_targets_update_only_every_policy_delay() -> None:
    cfg = _cfg(policy_delay=3, tau=0.1)
    td3 = TD3(cfg, 3, 1)
    state = td3.init(jax.random.key(0))
    batch = _batch()
    update = jax.jit(td3.update)
    flags = []
    for i in range(6):
        new, info = update(state, batch, jax.random.key(10 + i))
        flags.append(bool(info.actor_updated))
        assert _changed(state.critic_params, new.critic_params)  # critics: every update
        actor_moved = _changed(state.actor_params, new.actor_params)
        targets_moved = _changed(state.target_critic_params, new.target_critic_params)
        assert actor_moved == targets_moved == ((i + 1) % 3 == 0)
        assert _changed(state.target_actor_params, new.target_actor_params) == actor_moved
        if actor_moved:
            # soft update with the *new* critic parameters
            expected = soft_update(state.target_critic_params, new.critic_params, 0.1)
            chex.assert_trees_all_close(expected, new.target_critic_params, rtol=1e-6, atol=1e-7)
        state = new
    assert flags == [False, False, True, False, False, True]
    assert int(state.critic_updates) == 6 and int(state.actor_updates) == 2


@pytest.mark.slow
def test_critic_update_reduces_loss_on_a_fixed_batch() -> None:
    td3 = TD3(_cfg(critic_lr=1e-2), 3, 1)
    state = td3.init(jax.random.key(0))
    batch = _batch()
    update = jax.jit(td3.update)
    losses = []
    for _ in range(50):
        state, info = update(state, batch, jax.random.key(0))
        losses.append(float(info.critic_loss))
    assert losses[-1] < 0.5 * losses[0]


def test_exploration_noise_annealing() -> None:
    cfg = TD3Config(
        total_steps=1000,
        exploration_noise_start=0.3,
        exploration_noise_end=0.1,
        exploration_anneal_fraction=0.5,
        buffer_size=1000,
        learning_starts=0,
    )
    got = [float(exploration_std(s, cfg)) for s in (0, 250, 500, 900)]
    np.testing.assert_allclose(got, [0.3, 0.2, 0.1, 0.1], rtol=1e-6)
    instant = TD3Config(exploration_anneal_fraction=0.0, exploration_noise_end=0.07)
    assert float(exploration_std(0, instant)) == pytest.approx(0.07)


@pytest.mark.slow
def test_xavier_initialisation_and_twin_critics_differ() -> None:
    td3 = TD3(TD3Config(), 3, 1)
    state = td3.init(jax.random.key(0))
    k = state.actor_params["params"]["Dense_1"]["kernel"]  # 256 x 256
    limit = np.sqrt(6.0 / (256 + 256))
    assert float(jnp.max(jnp.abs(k))) <= limit
    assert float(jnp.std(k)) == pytest.approx(limit / np.sqrt(3.0), rel=0.02)
    assert float(jnp.max(jnp.abs(state.actor_params["params"]["Dense_1"]["bias"]))) == 0.0
    c = state.critic_params["params"]["Dense_1"]["kernel"]
    assert c.shape == (2, 256, 256) and not np.array_equal(c[0], c[1])


def test_actor_loss_action_penalty_by_hand() -> None:
    q1 = jnp.array([1.0, 3.0])
    a = jnp.array([[0.5, -1.0], [0.0, 2.0]])  # |a|^2 = 1.25 and 4, mean 2.625
    assert float(actor_loss(q1, a, 0.4)) == pytest.approx(-2.0 + 0.4 * 2.625)
    assert float(actor_loss(q1, a, 0.0)) == pytest.approx(-2.0)


def test_actor_output_scale_scales_only_the_output_layer() -> None:
    base = TD3(TD3Config(hidden_sizes=(8, 8)), 3, 2).init(jax.random.key(0)).actor_params
    scaled = TD3(TD3Config(hidden_sizes=(8, 8), actor_output_scale=0.25), 3, 2)
    params = scaled.init(jax.random.key(0)).actor_params
    chex.assert_trees_all_equal(params["params"]["Dense_0"], base["params"]["Dense_0"])
    np.testing.assert_array_equal(
        params["params"]["Dense_2"]["kernel"], 0.25 * base["params"]["Dense_2"]["kernel"]
    )
    zero = TD3(TD3Config(hidden_sizes=(8, 8), actor_output_scale=0.0), 3, 2)
    obs = jax.random.normal(jax.random.key(1), (5, 3))
    out = zero.actor.apply(zero.init(jax.random.key(0)).actor_params, obs)
    np.testing.assert_array_equal(out, np.zeros((5, 2)))


@pytest.mark.slow
def test_action_penalty_pulls_the_actor_to_the_zero_action() -> None:
    """With a flat critic (all weights zero) only the penalty has a gradient: the actor's
    actions shrink; without the penalty they do not move."""
    obs = jax.random.normal(jax.random.key(2), (64, 3))
    sizes = []
    for penalty in (0.0, 1.0):
        td3 = TD3(TD3Config(hidden_sizes=(8, 8), actor_action_penalty=penalty), 3, 2)
        state = td3.init(jax.random.key(0))
        flat = jax.tree_util.tree_map(jnp.zeros_like, state.critic_params)
        state = state.replace(critic_params=flat)
        before = float(jnp.mean(td3.actor.apply(state.actor_params, obs) ** 2))

        def loss(params, td3=td3, flat=flat):
            a = td3.actor.apply(params, obs)
            q1 = td3.critic.apply(jax.tree_util.tree_map(lambda p: p[0], flat), obs, a)
            return actor_loss(q1, a, td3.config.actor_action_penalty)

        params = state.actor_params
        for _ in range(50):
            grads = jax.grad(loss)(params)
            params = jax.tree_util.tree_map(lambda p, g: p - 0.05 * g, params, grads)
        sizes.append((before, float(jnp.mean(td3.actor.apply(params, obs) ** 2))))
    (free_before, free_after), (pen_before, pen_after) = sizes
    assert free_after == pytest.approx(free_before)
    assert pen_after < 0.5 * pen_before
