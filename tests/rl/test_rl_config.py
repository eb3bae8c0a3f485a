"""Bad input (SPEC §12): one clear sentence naming the field and the allowed range."""

from __future__ import annotations

import pytest

from jaxtrack.rl import Pendulum, TD3Config, make_train


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"batch_size": 0}, r"^batch_size must be a positive integer, got 0\.$"),
        ({"batch_size": -5}, r"^batch_size must be a positive integer, got -5\.$"),
        (
            {"buffer_size": 100, "batch_size": 256},
            r"^buffer_size \(100\) must be at least batch_size \(256\)\.$",
        ),
        ({"policy_delay": 0}, r"^policy_delay must be a positive integer, got 0\.$"),
        ({"actor_lr": 0.0}, r"^actor_lr must be a finite number > 0, got 0\.0\.$"),
        ({"critic_lr": -1e-3}, r"^critic_lr must be a finite number > 0, got -0\.001\.$"),
        ({"critic_lr": float("nan")}, r"^critic_lr must be a finite number > 0, got nan\.$"),
        ({"tau": 0.0}, r"^tau must be in \(0, 1\], got 0\.0\.$"),
        ({"tau": 1.5}, r"^tau must be in \(0, 1\], got 1\.5\.$"),
        ({"num_envs": 0}, r"^num_envs must be a positive integer, got 0\.$"),
        ({"updates_per_step": 0}, r"^updates_per_step must be a positive integer"),
        ({"gamma": 1.2}, r"^gamma must be in \[0, 1\], got 1\.2\.$"),
        ({"hidden_sizes": ()}, r"^hidden_sizes must be a non-empty tuple"),
        ({"learning_starts": -1}, r"^learning_starts must be an integer >= 0"),
        ({"exploration_noise_start": -0.1}, r"^exploration_noise_start must be"),
    ],
)
def test_bad_config_is_one_clear_sentence(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TD3Config(**kwargs)


def test_edges_that_are_allowed() -> None:
    TD3Config(tau=1.0, policy_delay=1, buffer_size=256, batch_size=256, learning_starts=0)


def test_make_train_rejects_non_config_and_non_env() -> None:
    with pytest.raises(TypeError, match="config must be a TD3Config"):
        make_train({"batch_size": 3}, Pendulum())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="is not an environment"):
        make_train(TD3Config(), object())


def test_config_roundtrip() -> None:
    cfg = TD3Config(hidden_sizes=[64, 32], num_envs=4)  # type: ignore[arg-type]
    assert cfg.hidden_sizes == (64, 32)
    assert TD3Config.from_dict(cfg.to_dict()) == cfg
    assert TD3Config(total_steps=1001, num_envs=2, steps_per_chunk=100).num_chunks == 6
