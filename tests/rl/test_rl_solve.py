"""End to end: TD3 (Table 2 defaults, docs/RL.md; 256-256) solves the pendulum in 20k steps."""

from __future__ import annotations

import jax
import pytest

from jaxtrack.rl import Pendulum, TD3Config, make_train, mean_return

# Table 2 defaults (docs/RL.md) except the run length, the warm-up and the buffer (which
# needs no more than the run's 20,000 transitions). Two environments, one update per agent
# step: 10,000 gradient updates. Seeds 0-3 reach about -130 to -160 (docs/RL.md).
SOLVE = TD3Config(
    num_envs=2,
    total_steps=20_000,
    learning_starts=1_000,
    buffer_size=20_000,
    steps_per_chunk=1_000,
)


@pytest.mark.slow
def test_td3_solves_pendulum_within_20k_steps() -> None:
    env = Pendulum()
    state = make_train(SOLVE, env)(jax.random.key(0))
    assert int(state.env_steps) == 20_000
    ret = mean_return(env, state.actor_params, jax.random.key(123), episodes=16)
    assert ret >= -250.0, f"mean return {ret:.1f} over 16 episodes is below -250"
    # and it is a real improvement over the untrained policy
    untrained = make_train(SOLVE, env).init(jax.random.key(0)).actor_params
    assert mean_return(env, untrained, jax.random.key(123), episodes=16) < -600.0
