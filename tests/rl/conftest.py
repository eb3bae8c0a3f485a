"""Shared fixtures for the jaxtrack.rl tests: a tiny, fast TD3 configuration."""

from __future__ import annotations

import pytest

from jaxtrack.rl import TD3Config


def tiny_config(**overrides: object) -> TD3Config:
    """8 chunks of 50 agent steps x 2 envs, 32-32 networks: compiles and runs in seconds."""
    kw: dict = dict(
        num_envs=2,
        total_steps=800,
        batch_size=32,
        buffer_size=1000,
        learning_starts=100,
        hidden_sizes=(32, 32),
        steps_per_chunk=50,
        checkpoint_every=2,
        keep_checkpoints=3,
        updates_per_step=1,
    )
    kw.update(overrides)
    return TD3Config(**kw)


@pytest.fixture
def tiny() -> TD3Config:
    return tiny_config()
