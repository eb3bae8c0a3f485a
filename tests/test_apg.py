"""The analytic-gradient trainer (jaxtrack.rl.apg): its gradient is the derivative of the
window's loss (against a central finite difference along a random direction), one update
lowers the loss of the same window, and bad settings are refused with one sentence."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from jaxtrack.env import TrackingEnv
from jaxtrack.env_config import EnvConfig
from jaxtrack.rl import Pendulum
from jaxtrack.rl.apg import APG, APGConfig


def _along_the_gradient(apg: APG, params, envs, eps: float) -> tuple[float, float]:
    """The window loss's derivative along its gradient's direction ``d = g / |g|``: by
    autodiff (``|g|``) and by a central difference of step ``eps`` (a wrong gradient, in
    size or direction, makes the two differ)."""
    loss = jax.jit(lambda p: apg.window_loss(p, envs)[0])
    grad = jax.jit(jax.grad(lambda p: apg.window_loss(p, envs)[0]))(params)
    norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grad))))
    moved = lambda s: jax.tree_util.tree_map(lambda p, g: p + s * g / norm, params, grad)  # noqa: E731
    numeric = (float(loss(moved(eps))) - float(loss(moved(-eps)))) / (2 * eps)
    return norm, numeric


def _one_update_lowers_the_loss(apg: APG, state) -> tuple[float, float]:
    """The loss of the same window before and after one update; the update also carried the
    environments on by the window (the next update starts where this one ended)."""
    before = float(apg.window_loss(state.actor_params, state.envs)[0])
    new, metrics = jax.jit(apg.update)(state)
    assert float(metrics.loss) == pytest.approx(before, rel=1e-5)  # the window it stepped on
    np.testing.assert_array_equal(
        new.envs.episode_length, state.envs.episode_length + apg.config.horizon
    )
    after = float(apg.window_loss(new.actor_params, state.envs)[0])
    return before, after


def test_the_gradient_and_one_update_on_the_pendulum():
    """Gymnasium's pendulum, 4 environments, 5 steps per window, a small actor at full
    output scale (actions away from the clip)."""
    apg = APG(APGConfig(horizon=5, learning_rate=1e-3), Pendulum(), 4, (16,), 0.3)
    state = apg.init(jax.random.key(0))
    analytic, numeric = _along_the_gradient(apg, state.actor_params, state.envs, 1e-2)
    assert analytic > 1e-3  # the check is not of a flat loss
    assert numeric == pytest.approx(analytic, rel=2e-2)
    before, after = _one_update_lowers_the_loss(apg, state)
    assert after < before


@pytest.mark.slow
def test_the_gradient_and_one_update_through_the_tracking_environment():
    """The hybrid structure's environment (plant, PD, SMC, the adapting NNFZ and the fusion
    inside each decision), 2 robots, 2 decisions per window (20 control samples)."""
    env = TrackingEnv(EnvConfig(), "hybrid")
    apg = APG(APGConfig(horizon=2, learning_rate=1e-3), env, 2, (8,), 0.5)
    state = apg.init(jax.random.key(3))
    # 3 s of the zero action first: at an episode's start the wheel's rate limits saturate
    # and the command's derivative in the action is zero (so is the gradient, correctly)
    step = jax.jit(apg.envs.step)
    zero = jnp.zeros((2, env.action_size), jnp.float32)
    for _ in range(30):
        envs, _ = step(state.envs, zero)
        state = state.replace(envs=envs)
    analytic, numeric = _along_the_gradient(apg, state.actor_params, state.envs, 1e-2)
    assert analytic > 1e-4  # measured 1.4e-3; the difference agreed to 0.1 %
    assert numeric == pytest.approx(analytic, rel=2e-2)
    before, after = _one_update_lowers_the_loss(apg, state)
    assert after < before


@struct.dataclass
class _MaskedInfinity:
    """One step, reward ``-a^2``, beside a masked branch ``exp(1000 a)`` that is infinite
    for the actions taken: forward finite, backward ``0 * inf``."""

    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict


class _MaskedInfinityEnv:
    observation_size, action_size = 1, 1

    def reset(self, key):
        zero = jnp.zeros((), jnp.float32)
        return _MaskedInfinity(jnp.ones((1,), jnp.float32), zero, zero, zero, {})

    def step(self, state, action):
        a = action[0]
        reward = jnp.where(state.obs[0] > 2.0, jnp.exp(1000.0 * a), -(a**2))
        return state.replace(reward=reward)


def test_a_non_finite_gradient_is_not_applied():
    apg = APG(APGConfig(horizon=2), _MaskedInfinityEnv(), 4, (8,), 1.0)
    state = apg.init(jax.random.key(5))
    new, metrics = jax.jit(apg.update)(state)
    assert np.isfinite(float(metrics.loss)) and not np.isfinite(float(metrics.grad_norm))
    chex.assert_trees_all_equal(new.actor_params, state.actor_params)
    chex.assert_trees_all_equal(new.opt_state, state.opt_state)
    assert int(new.iteration) == 1


@pytest.mark.parametrize(
    ("field", "value"),
    [("iterations", 0), ("horizon", -1), ("learning_rate", 0.0), ("max_grad_norm", np.inf)],
)
def test_bad_settings_are_refused_with_one_sentence(field, value):
    with pytest.raises(ValueError, match=rf"^apg\.{field} must be a positive .*\.$"):
        APGConfig(**{field: value})
