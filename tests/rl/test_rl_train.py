"""The chunked training loop: warm-up, stored transitions, counters, determinism."""

from __future__ import annotations

import csv

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config

from jaxtrack.rl import Pendulum, PendulumState, TrainState, make_train, mean_return
from jaxtrack.rl.networks import Actor
from jaxtrack.rl.pendulum import angle_normalize


@pytest.mark.slow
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


@pytest.mark.slow
def test_same_seed_is_bitwise_identical_and_seeds_differ() -> None:
    cfg = tiny_config(total_steps=400)
    trainer = make_train(cfg, Pendulum())
    a = trainer(jax.random.key(3))
    b = trainer(jax.random.key(3))
    c = trainer(jax.random.key(4))
    assert int(a.env_steps) == 400 and int(a.chunk) == 4
    chex.assert_trees_all_equal(a, b, strict=True)
    with pytest.raises(AssertionError, match="Values not exactly equal"):
        chex.assert_trees_all_equal(a, c)
    # train() is the same computation as chaining run_chunk
    s = trainer.init(jax.random.key(3))
    for _ in range(cfg.num_chunks):
        s, _ = trainer.run_chunk(s)
    chex.assert_trees_all_equal(a, s, strict=True)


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


def test_callback_can_stop_early() -> None:
    cfg = tiny_config()
    trainer = make_train(cfg, Pendulum())
    seen = []

    def cb(state: TrainState, row: dict) -> bool:
        seen.append(row["chunk"])
        return row["chunk"] == 3

    state = trainer.train(jax.random.key(0), progress=False, callback=cb)
    assert seen == [1, 2, 3] and int(state.chunk) == 3 and int(state.env_steps) == 300


def _numpy_policy(params: dict, obs: np.ndarray) -> float:
    """The actor's forward pass in float64: ReLU hidden layers, tanh output."""
    layers = params["params"]
    x = obs
    for i in range(len(layers)):
        x = x @ np.asarray(layers[f"Dense_{i}"]["kernel"], np.float64)
        x = x + np.asarray(layers[f"Dense_{i}"]["bias"], np.float64)
        x = np.maximum(x, 0.0) if i < len(layers) - 1 else np.tanh(x)
    return float(x[0])


class _UprightEndsPendulum(Pendulum):
    """Pendulum whose episode terminates once the pole is within 0.5 rad of upright."""

    def step(self, state: PendulumState, action: jax.Array) -> PendulumState:
        s = super().step(state, action)
        upright = jnp.abs(angle_normalize(s.th)) < 0.5
        return s.replace(terminated=upright.astype(jnp.float32))


def _numpy_return(
    params: dict, th: float, thdot: float, steps: int, upright_ends: bool
) -> tuple[float, int]:
    """Return and length of one episode, gymnasium Pendulum-v1's equations in NumPy."""
    total = 0.0
    for t in range(steps):
        obs = np.array([np.cos(th), np.sin(th), thdot])
        u = float(np.clip(2.0 * _numpy_policy(params, obs), -2.0, 2.0))
        total -= ((th + np.pi) % (2 * np.pi) - np.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        thdot = float(np.clip(thdot + (3 * 10.0 / 2 * np.sin(th) + 3.0 * u) * 0.05, -8, 8))
        th = th + thdot * 0.05
        if upright_ends and abs((th + np.pi) % (2 * np.pi) - np.pi) < 0.5:
            return total, t + 1
    return total, steps


@pytest.mark.slow
def test_a_subclass_env_is_never_run_with_its_parents_compiled_program(monkeypatch) -> None:
    """JAX's tree structures of ``Pendulum`` and a subclass with the same fields compare
    equal (their hashes differ), so a jit cache keyed on the structure alone returned the
    parent's program for the subclass whenever the lookup landed in the same bucket: the
    suite once saw the non-terminating return (-1556) for ``_UprightEndsPendulum`` (-157).
    ``evaluate`` passes the class as a static argument, which keys the program by it."""
    import jaxtrack.rl.returns as train_module

    plain, upright = Pendulum(max_episode_steps=200), _UprightEndsPendulum(max_episode_steps=200)
    assert jax.tree_util.tree_structure(plain) == jax.tree_util.tree_structure(upright)
    seen = []
    compiled = train_module._evaluate_pytree_env

    def spy(*args):
        seen.append(args)
        return compiled(*args)

    monkeypatch.setattr(train_module, "_evaluate_pytree_env", spy)
    params = Actor(hidden_sizes=(16, 8), action_size=1).init(
        jax.random.key(42), jnp.zeros((3,), jnp.float32)
    )
    key = jax.random.key(9)
    first = mean_return(plain, params, key, episodes=6, max_steps=1000)
    second = mean_return(upright, params, key, episodes=6, max_steps=1000)
    assert [args[6] for args in seen] == [Pendulum, _UprightEndsPendulum]
    assert second != first


@pytest.mark.parametrize(
    ("episode_steps", "max_steps", "upright_ends"),
    [
        (200, 1000, False),  # every episode truncated by the 200-step limit
        (5, 1000, False),  # a shorter limit
        (200, 7, False),  # cut by max_steps
        (200, 1000, True),  # episodes that terminate at different steps
    ],
)
def test_evaluate_equals_a_numpy_rollout(
    episode_steps: int, max_steps: int, upright_ends: bool
) -> None:
    env = (_UprightEndsPendulum if upright_ends else Pendulum)(max_episode_steps=episode_steps)
    params = Actor(hidden_sizes=(16, 8), action_size=1).init(
        jax.random.key(42), jnp.zeros((3,), jnp.float32)
    )
    key, episodes = jax.random.key(9), 6
    # episode i starts from env.reset(jax.random.split(key, episodes)[i]) (evaluate's doc)
    starts = jax.vmap(env.reset)(jax.random.split(key, episodes))
    th0, thdot0 = np.asarray(starts.th, np.float64), np.asarray(starts.thdot, np.float64)
    assert len(set(th0.tolist())) == episodes  # different start states
    steps = min(episode_steps, max_steps)
    runs = [
        _numpy_return(params, a, b, steps, upright_ends) for a, b in zip(th0, thdot0, strict=True)
    ]
    if upright_ends:
        assert len({n for _, n in runs}) > 2, runs  # the episodes really end apart
    expected = np.mean([r for r, _ in runs])
    got = mean_return(env, params, key, episodes=episodes, max_steps=max_steps)
    assert got == pytest.approx(expected, rel=1e-5)  # float32 vs float64: about 3e-7
    assert got == mean_return(env, params, key, episodes=episodes, max_steps=max_steps)


def test_evaluate_rejects_bad_counts() -> None:
    params = Actor(hidden_sizes=(4,), action_size=1).init(jax.random.key(0), jnp.zeros((3,)))
    with pytest.raises(ValueError, match="^episodes must be a positive integer, got 0\\.$"):
        mean_return(Pendulum(), params, jax.random.key(0), episodes=0)
    with pytest.raises(ValueError, match="^max_steps must be a positive integer, got -1\\.$"):
        mean_return(Pendulum(), params, jax.random.key(0), max_steps=-1)


@pytest.mark.slow
def test_pure_train_vmapped_over_two_keys_equals_the_two_single_runs() -> None:
    """``make_train(config, env)`` is PureJaxRL's pure ``train(key)``: with no run
    directory and no progress bar, ``jax.jit(jax.vmap(train))(keys)`` runs the whole
    schedule for two keys at once, and each agent's state equals its own single run
    ``train(key)``. Compared with ``chex.assert_trees_all_close`` at rtol = atol = 1e-5 on
    every leaf of the final :class:`TrainState` (networks, optimisers, buffer, keys,
    counters), since the batched matrix products may sum in another order; the integer
    leaves (counters, keys, buffer position) then match exactly."""
    cfg = tiny_config(total_steps=400, hidden_sizes=(16, 16))
    train = make_train(cfg, Pendulum())
    keys = jax.random.split(jax.random.key(21), 2)
    batch = jax.jit(jax.vmap(train))(keys)
    assert batch.env_steps.shape == (2,) and batch.chunk.tolist() == [cfg.num_chunks] * 2
    for i in range(2):
        alone = train(keys[i])
        assert int(alone.agent.critic_updates) > 100
        agent = jax.tree_util.tree_map(lambda x, i=i: x[i], batch)
        chex.assert_trees_all_close(agent, alone, rtol=1e-5, atol=1e-5)
    # the two agents really differ (their keys do), by far more than the tolerance
    with pytest.raises(AssertionError):
        chex.assert_trees_all_close(
            batch.agent.actor_params,
            jax.tree_util.tree_map(lambda x: x[::-1], batch.agent.actor_params),
            rtol=1e-2,
            atol=1e-2,
        )
