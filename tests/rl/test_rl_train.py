"""The chunked training loop: warm-up, stored transitions, counters, determinism."""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest
from conftest import tiny_config

from jaxtrack.rl import Pendulum, TrainState, evaluate, make_train


def _leaves_equal(a: TrainState, b: TrainState) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


def test_warm_up_counters_and_stored_transitions() -> None:
    cfg = tiny_config(learning_starts=150, updates_per_step=3, policy_delay=2)
    env = Pendulum(max_episode_steps=20)
    trainer = make_train(cfg, env)
    s0 = trainer.init(jax.random.key(0))
    s1, m1 = trainer.run_chunk(s0)  # 50 agent steps x 2 envs = 100 env steps < 150
    assert int(s1.env_steps) == 100 and int(s1.chunk) == 1
    assert int(s1.agent.critic_updates) == 0 and int(m1.updates) == 0
    assert np.isnan(float(m1.critic_loss))
    # warm-up actions are uniform in [-1, 1], not the (near-deterministic) policy
    acts = np.asarray(s1.buffer.data.action[:100, 0])
    assert acts.min() < -0.8 and acts.max() > 0.8 and np.abs(acts.mean()) < 0.2
    # 2 envs x 50 steps of 20-step episodes: 4 episodes ended, all by truncation
    assert int(m1.episodes) == 4
    assert np.all(np.asarray(s1.buffer.data.terminated[:100]) == 0.0)
    # consecutive transitions chain: next_obs of step t is obs of step t+1 (same env)
    obs, nxt = np.asarray(s1.buffer.data.obs), np.asarray(s1.buffer.data.next_obs)
    np.testing.assert_array_equal(nxt[0:38:2], obs[2:40:2])  # env 0, inside an episode
    assert not np.allclose(nxt[38], obs[40])  # env 0 at its truncation: reset in between
    # transitions are real pendulum steps: reward from obs and action, next obs dynamics
    th = np.arctan2(obs[:100, 1], obs[:100, 0])
    u = 2.0 * acts
    cost = th**2 + 0.1 * obs[:100, 2] ** 2 + 0.001 * u**2
    np.testing.assert_allclose(np.asarray(s1.buffer.data.reward[:100]), -cost, atol=1e-4)
    # next chunk crosses learning_starts: learning after the steps that reach env steps
    # 150, 152, ..., 200, i.e. 26 agent steps x 3 updates; actor every 2nd update
    s2, m2 = trainer.run_chunk(s1)
    assert int(s2.agent.critic_updates) == 26 * 3
    assert int(s2.agent.actor_updates) == (26 * 3) // 2
    assert np.isfinite(float(m2.critic_loss)) and np.isfinite(float(m2.actor_loss))


def test_same_seed_is_bitwise_identical_and_seeds_differ() -> None:
    cfg = tiny_config(total_steps=400)
    trainer = make_train(cfg, Pendulum())
    a = trainer(jax.random.key(3))
    b = trainer(jax.random.key(3))
    c = trainer(jax.random.key(4))
    assert int(a.env_steps) == 400 and int(a.chunk) == 4
    assert _leaves_equal(a, b)
    assert not _leaves_equal(a, c)
    # train() is the same computation as chaining run_chunk
    s = trainer.init(jax.random.key(3))
    for _ in range(cfg.num_chunks):
        s, _ = trainer.run_chunk(s)
    assert _leaves_equal(a, s)


def test_metrics_csv_and_run_dir_guard(tmp_path) -> None:
    cfg = tiny_config(total_steps=400)
    trainer = make_train(cfg, Pendulum())
    trainer.train(jax.random.key(0), run_dir=tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["chunk"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400]
    # one update per agent step once env steps reach 100 (agent steps 50..200)
    assert int(rows[-1]["updates"]) == 151
    assert set(rows[0]) >= {"wall_s", "env_steps_per_s", "mean_episode_return", "mean_q"}
    assert float(rows[-1]["wall_s"]) >= float(rows[0]["wall_s"]) > 0
    with pytest.raises(FileExistsError, match="already holds a training run; pass resume=True"):
        trainer.train(jax.random.key(0), run_dir=tmp_path / "run", progress=False)


def test_callback_can_stop_early_and_evaluate_runs() -> None:
    cfg = tiny_config()
    trainer = make_train(cfg, Pendulum())
    seen = []

    def cb(state: TrainState, row: dict) -> bool:
        seen.append(row["chunk"])
        return row["chunk"] == 3

    state = trainer.train(jax.random.key(0), progress=False, callback=cb)
    assert seen == [1, 2, 3] and int(state.chunk) == 3
    r = evaluate(Pendulum(), state.actor_params, jax.random.key(0), episodes=4)
    assert -16.3 * 200 <= r <= 0.0
    # evaluation is deterministic and episodes end at the 200-step limit
    assert r == evaluate(Pendulum(), state.actor_params, jax.random.key(0), episodes=4)
    short = evaluate(Pendulum(max_episode_steps=5), state.actor_params, jax.random.key(0), 4)
    assert -16.3 * 5 <= short <= 0.0
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        evaluate(Pendulum(), state.actor_params, jax.random.key(0), episodes=0)
