"""Bad input (docs/RL.md, "Bad input"): one clear sentence naming the field and the range."""

from __future__ import annotations

import numpy as np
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
        ({"hidden_sizes": (32.5,)}, r"^hidden_sizes must be .* integer widths, got \(32\.5,\)\.$"),
        ({"hidden_sizes": 64}, r"^hidden_sizes must be a non-empty tuple .*, got 64\.$"),
        ({"learning_starts": -1}, r"^learning_starts must be an integer >= 0"),
        ({"exploration_noise_start": -0.1}, r"^exploration_noise_start must be"),
        ({"actor_lr": "3e-4"}, r"^actor_lr must be a number, got '3e-4'\.$"),
        ({"gamma": True}, r"^gamma must be a number, got True\.$"),
        ({"total_steps": 6000.0}, r"^total_steps must be a positive integer, got 6000\.0\.$"),
        # cross-field constraints: each value is fine alone, together the run breaks
        (
            {"total_steps": 6000},  # the default learning_starts is 10,000
            r"^learning_starts \(10000\) must be less than total_steps \(6000\): the first "
            r"learning_starts environment steps only collect random actions, so this run "
            r"would never learn\.$",
        ),
        ({"total_steps": 800, "learning_starts": 800}, r"^learning_starts \(800\) must be less"),
        (
            {"total_steps": 200, "learning_starts": 0, "steps_per_chunk": 100},
            r"^batch_size \(256\) must be at most total_steps \(200\): no update happens "
            r"before the buffer holds batch_size transitions, so this run would never learn\.$",
        ),
        (
            {"total_steps": 3000, "learning_starts": 0, "num_envs": 4},
            r"^num_envs \* steps_per_chunk \(4 x 1000 = 4000\) must be at most total_steps "
            r"\(3000\), since the run is whole chunks; lower steps_per_chunk\.$",
        ),
        (
            {"buffer_size": 8, "batch_size": 4, "num_envs": 16},
            r"^buffer_size \(8\) must be at least num_envs \(16\), since every agent step",
        ),
    ],
)
def test_bad_config_is_one_clear_sentence(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TD3Config(**kwargs)


def test_edges_that_are_allowed() -> None:
    edge = TD3Config(tau=1.0, policy_delay=1, buffer_size=256, batch_size=256, learning_starts=0)
    assert (edge.tau, edge.policy_delay, edge.buffer_size) == (1.0, 1, 256)
    # learning_starts below batch_size: learning simply waits for batch_size transitions
    # (docs/RL.md, "Algorithm"); the run may also be exactly one chunk and one batch
    one = TD3Config(total_steps=256, batch_size=256, learning_starts=0, steps_per_chunk=256)
    assert one.num_chunks == 1
    # a last, partial chunk is run whole: ceil(1001 / 1000) chunks
    assert TD3Config(total_steps=1001, learning_starts=1000, steps_per_chunk=1000).num_chunks == 2
    four = TD3Config(total_steps=1000, num_envs=4, steps_per_chunk=10, learning_starts=100)
    assert four.num_chunks == 25


def test_numpy_numbers_are_accepted_as_plain_python_numbers() -> None:
    cfg = TD3Config(
        num_envs=np.int64(2),
        total_steps=np.int32(20_000),
        learning_starts=np.int64(1000),
        hidden_sizes=np.array([16, 8]),
        actor_lr=np.float32(0.5),
    )
    assert cfg == TD3Config(
        num_envs=2, total_steps=20_000, learning_starts=1000, hidden_sizes=(16, 8), actor_lr=0.5
    )
    d = cfg.to_dict()
    assert type(d["num_envs"]) is int and type(d["actor_lr"]) is float
    assert d["hidden_sizes"] == [16, 8] and all(type(h) is int for h in d["hidden_sizes"])


def test_make_train_rejects_non_config_and_non_env() -> None:
    with pytest.raises(TypeError, match="config must be a TD3Config"):
        make_train({"batch_size": 3}, Pendulum())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="is not an environment"):
        make_train(TD3Config(), object())


def test_config_roundtrip() -> None:
    cfg = TD3Config(hidden_sizes=[64, 32], num_envs=4)  # type: ignore[arg-type]
    assert cfg.hidden_sizes == (64, 32)
    assert TD3Config.from_dict(cfg.to_dict()) == cfg
    cfg = TD3Config(total_steps=1001, num_envs=2, steps_per_chunk=100, learning_starts=0)
    assert cfg.num_chunks == 6
