"""Hyper-parameters as leaves and many agents in one program (docs/RL.md, "Many agents").

One single-agent trainer and one batch of three agents are compiled once per module and
shared by the tests (compilation dominates their time).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.rl import AgentValues, Pendulum, TD3Config, make_train, mean_return
from jaxtrack.rl.hyperparams import TD3Hyperparams, hyperparams_batch
from jaxtrack.rl.many import make_train_many

#: The tiny pendulum run of these tests (a few seconds per compiled program).
BASE = dict(
    num_envs=2,
    total_steps=400,
    batch_size=32,
    buffer_size=500,
    learning_starts=100,
    hidden_sizes=(16, 16),
    steps_per_chunk=50,
    actor_lr=1e-3,
    tau=0.01,
    checkpoint_every=2,
)
SEED = 3
CONFIG = TD3Config(**BASE)
K = 3
ACTOR_LR = [CONFIG.actor_lr, 3e-4, 3e-3]
TAU = [CONFIG.tau, 0.005, 0.02]
TORQUE = [2.0, 1.5, 2.5]  # agent 0: Pendulum's defaults
SPEED_COST = [0.1, 0.2, 0.05]
# Tolerance of a vmapped agent against its own single run: the critic's weight gradients
# are contractions over the mini-batch that XLA's CPU backend lowers, with the agent axis,
# as batched dot products with another summation order, so one update already differs in
# the last bits (the forward passes agree bitwise); training amplifies it over the run's
# ~150 updates to a few 1e-5 of each leaf's scale.
RTOL = 1e-3


def _envs() -> list[Pendulum]:
    return [Pendulum(max_torque=t, speed_cost=c) for t, c in zip(TORQUE, SPEED_COST, strict=True)]


def _keys() -> jax.Array:
    first = jax.random.key_data(jax.random.key(SEED))
    rest = jax.random.key_data(jax.random.split(jax.random.key(11), K - 1))
    return jnp.concatenate([first[None], rest])


def _hyperparams() -> TD3Hyperparams:
    return hyperparams_batch(CONFIG, K, actor_lr=ACTOR_LR, tau=TAU)


@pytest.fixture(scope="module")
def single():
    return make_train(CONFIG, Pendulum())


@pytest.fixture(scope="module")
def many():
    return make_train_many(CONFIG, Pendulum(), K)


@pytest.fixture(scope="module")
def batch_result(many):
    return many(_keys(), _hyperparams(), _envs())


@pytest.fixture(scope="module")
def single_runs(single):
    return [_single_run(single, i) for i in range(K)]


def _single_run(single, i: int):
    """Agent i alone: the shared single trainer with agent i's values (no recompilation)."""
    rows: list[dict] = []
    hp = jax.tree_util.tree_map(lambda x: x[i], _hyperparams())
    state = single.train(
        _keys()[i],
        progress=False,
        callback=lambda s, r: rows.append(r),
        values=AgentValues(hp, _envs()[i]),
    )
    return state, rows


def _rel_err(a, b) -> float:
    """Largest |a - b| over all leaves, each relative to the leaf's largest |b|."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.size:
            worst = max(worst, float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-30)))
    return worst


def _params(state):
    a = state.agent
    return (a.actor_params, a.critic_params, a.target_actor_params, a.target_critic_params)


def _constant_chunk(trainer, hyperparams: TD3Hyperparams):
    """The trainer's chunk with ``hyperparams`` closed over as compile-time constants.

    This is the program of a TD3 whose settings are Python constants of the code (as they
    were before they became leaves): XLA sees their values and may fold them."""
    constants = jax.tree_util.tree_map(np.asarray, hyperparams)

    def chunk(ts):
        traced = ts.agent.hyperparams
        out, metrics = trainer._run_chunk(ts.replace(agent=ts.agent.replace(hyperparams=constants)))
        return out.replace(agent=out.agent.replace(hyperparams=traced)), metrics

    return jax.jit(chunk)


def _run_chunks(chunk, state, count: int):
    rows = []
    for _ in range(count):
        state, metrics = chunk(state)
        rows.append(metrics)
    return state, rows


@pytest.mark.slow
def test_leaf_hyperparameters_give_the_bits_of_compile_time_constants(single) -> None:
    """The leaf path (settings carried in the state) equals the constant path (the same
    settings folded into the program) bitwise, both computed here, in one process.

    Both sides run on this machine with this JAX, so the check does not depend on the CPU
    or the installed versions (no stored bits)."""
    chunks = CONFIG.total_steps // (CONFIG.num_envs * CONFIG.steps_per_chunk)
    hp = TD3Hyperparams.from_config(CONFIG)
    start = single.init(jax.random.key(SEED))
    leaf_state, leaf_rows = _run_chunks(single.run_chunk, start, chunks)
    constant = _constant_chunk(single, hp)
    template = jax.eval_shape(single._init, jax.random.key(0))
    # the constant program really holds the values: it is not the leaf program
    assert constant.lower(template).as_text() != single.run_chunk.lower(template).as_text()
    const_state, const_rows = _run_chunks(constant, start, chunks)
    assert int(leaf_state.agent.critic_updates) > 100
    chex.assert_trees_all_equal(leaf_state, const_state)
    chex.assert_trees_all_equal(leaf_rows, const_rows)
    # and the comparison can fail: another constant tau gives other bits
    other, _ = _run_chunks(_constant_chunk(single, hp.replace(tau=jnp.float32(0.02))), start, 4)
    assert _rel_err(other.agent.target_critic_params, leaf_state.agent.target_critic_params) > 0


def test_configs_differing_in_hyperparameters_compile_to_one_program() -> None:
    """The chunk reads the searchable values from the state only, so its program is the same."""
    other = TD3Config(**{**BASE, "actor_lr": 5e-5, "tau": 0.3, "gamma": 0.5})
    texts = []
    for cfg in (CONFIG, other):
        trainer = make_train(cfg, Pendulum(max_torque=0.5))
        template = jax.eval_shape(trainer._init, jax.random.key(0))
        texts.append(jax.jit(trainer._run_chunk).lower(template).as_text())
    assert texts[0] == texts[1]
    # a static field does change it
    sized = make_train(TD3Config(**{**BASE, "batch_size": 16}), Pendulum())
    template = jax.eval_shape(sized._init, jax.random.key(0))
    assert jax.jit(sized._run_chunk).lower(template).as_text() != texts[0]


@pytest.mark.slow
def test_each_vmapped_agent_equals_its_own_single_run(many, batch_result, single_runs) -> None:
    singles = single_runs
    for i, (state, _) in enumerate(singles):
        agent = many.agent_state(batch_result, i)
        assert int(agent.env_steps) == int(state.env_steps) == 400
        assert int(agent.agent.critic_updates) == int(state.agent.critic_updates) > 100
        np.testing.assert_array_equal(agent.buffer.data.obs[:100], state.buffer.data.obs[:100])
        assert _rel_err(_params(agent), _params(state)) < RTOL, i
        np.testing.assert_array_equal(
            np.asarray(agent.agent.hyperparams.actor_lr), np.float32(ACTOR_LR[i])
        )
        np.testing.assert_array_equal(np.asarray(agent.env_model.max_torque), np.float32(TORQUE[i]))
    # agent 0 has the reference run's values: its single run is that run
    assert _rel_err(_params(many.agent_state(batch_result, 0)), _params(singles[0][0])) < RTOL
    # the agents really differ, by far more than the tolerance
    for i in range(1, K):
        a0 = many.agent_state(batch_result, 0)
        ai = many.agent_state(batch_result, i)
        assert _rel_err(_params(ai), _params(a0)) > 100 * RTOL


@pytest.mark.slow
def test_loop_batching_is_bitwise_each_single_run(single_runs) -> None:
    """batching='loop': the single chunk per agent inside one program, the same bits."""
    looped = make_train_many(CONFIG, Pendulum(), K, batching="loop")
    state = looped(_keys(), _hyperparams(), _envs())
    for i, (single_state, _) in enumerate(single_runs):
        agent = looped.agent_state(state, i)
        for a, b in zip(
            jax.tree_util.tree_leaves(agent), jax.tree_util.tree_leaves(single_state), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_hyperparameters_and_env_params_change_the_run(single, single_runs) -> None:
    """Only the learning rate, or only the torque, differs from the reference: both matter."""
    base, _ = single_runs[0]
    lr_only = jax.tree_util.tree_map(lambda x: x[0], _hyperparams()).replace(
        actor_lr=jnp.float32(3e-3)
    )
    by_lr = single.train(_keys()[0], progress=False, values=AgentValues(lr_only))
    by_torque = single.train(
        _keys()[0], progress=False, values=AgentValues(env=Pendulum(max_torque=1.0))
    )
    # warm-up transitions: the same actions, but a weaker torque moves the pendulum less
    np.testing.assert_array_equal(by_lr.buffer.data.obs[:100], base.buffer.data.obs[:100])
    assert not np.array_equal(by_torque.buffer.data.next_obs[:100], base.buffer.data.next_obs[:100])
    assert _rel_err(by_lr.agent.actor_params, base.agent.actor_params) > 0.1
    assert _rel_err(by_torque.agent.actor_params, base.agent.actor_params) > 0.1


def _agent_steps(run: Path, i: int) -> list[int]:
    return sorted(
        int(p.name) for p in (run / f"agent-{i}" / "checkpoints").iterdir() if p.name.isdigit()
    )


def test_batch_run_dirs_and_exact_resume(single, many, batch_result, tmp_path) -> None:
    run = tmp_path / "run"
    many.train(_keys(), AgentValues(_hyperparams(), _envs()), run_dir=run, progress=False)
    for i in range(K):
        agent_dir = run / f"agent-{i}"
        rows = (agent_dir / "metrics.csv").read_text().strip().splitlines()
        assert len(rows) == 1 + CONFIG.num_chunks
        stored = TD3Config.from_dict(json.loads((agent_dir / "config.json").read_text()))
        assert stored.actor_lr == pytest.approx(ACTOR_LR[i]) and stored.tau == pytest.approx(TAU[i])
        env_json = json.loads((agent_dir / "env.json").read_text())
        assert env_json[".max_torque"] == pytest.approx(TORQUE[i])
        assert _agent_steps(run, i) == [2, 4]
    # a kill after agent 0 saved chunk 4 and before agents 1 and 2 did
    for i in (1, 2):
        shutil.rmtree(run / f"agent-{i}" / "checkpoints" / "4")
    resumed = many.train(
        _keys(), AgentValues(_hyperparams(), _envs()), run_dir=run, resume=True, progress=False
    )
    for a, b in zip(
        jax.tree_util.tree_leaves(resumed), jax.tree_util.tree_leaves(batch_result), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for i in range(K):
        assert _agent_steps(run, i) == [2, 4]
        rows = (run / f"agent-{i}" / "metrics.csv").read_text().strip().splitlines()
        assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]
    # one agent's directory is an ordinary single run: Trainer.train resumes it alone
    alone = single.train(
        _keys()[1],
        progress=False,
        values=AgentValues(jax.tree_util.tree_map(lambda x: x[1], _hyperparams()), _envs()[1]),
        run_dir=run / "agent-1",
        resume=True,
    )
    for a, b in zip(
        jax.tree_util.tree_leaves(alone),
        jax.tree_util.tree_leaves(many.agent_state(batch_result, 1)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # resuming with other environment parameters is refused
    other = [Pendulum(max_torque=1.0)] * K
    with pytest.raises(ValueError, match="other environment parameters"):
        many.train(
            _keys(), AgentValues(_hyperparams(), other), run_dir=run, resume=True, progress=False
        )
    with pytest.raises(FileExistsError, match="resume=True"):
        many.train(_keys(), AgentValues(_hyperparams(), _envs()), run_dir=run, progress=False)


def test_bad_batches_get_one_sentence(many) -> None:
    with pytest.raises(ValueError, match=r"actor_lr must have one value per agent \(3\)"):
        hyperparams_batch(CONFIG, 3, actor_lr=[1e-3, 1e-3])
    with pytest.raises(ValueError, match="lr is not a searchable hyper-parameter"):
        hyperparams_batch(CONFIG, 3, lr=[1e-3] * 3)
    with pytest.raises(ValueError, match=r"agent 1: tau must be in \(0, 1\]"):
        hyperparams_batch(CONFIG, 3, tau=[0.1, 1.5, 0.1])
    with pytest.raises(ValueError, match="keys must hold one PRNG key per agent"):
        many.init(jax.random.split(jax.random.key(0), 2))
    with pytest.raises(ValueError, match=r"envs must hold one environment per agent \(3\), got 2"):
        many.init(_keys(), envs=_envs()[:2])
    with pytest.raises(ValueError, match="static fields must be equal"):
        many.init(_keys(), envs=[Pendulum(max_episode_steps=100)] * 3)
    with pytest.raises(ValueError, match="num_agents must be a positive integer"):
        make_train_many(CONFIG, Pendulum(), 0)
    with pytest.raises(ValueError, match="batching must be one of vmap, loop, got 'pmap'"):
        make_train_many(CONFIG, Pendulum(), 3, batching="pmap")


_DEVICES_SCRIPT = """
import jax
from jaxtrack.rl import Pendulum, TD3Config
from jaxtrack.rl.many import make_train_many
cfg = TD3Config(num_envs=2, total_steps=200, batch_size=8, buffer_size=100,
                learning_starts=10, hidden_sizes=(4,), steps_per_chunk=10)
assert jax.device_count() == 2
try:
    make_train_many(cfg, Pendulum(), 3)
except ValueError as e:
    print("ERROR:", e)
many = make_train_many(cfg, Pendulum(), 2)
state = many.init(jax.random.split(jax.random.key(0), 2))
kernel = state.agent.actor_params["params"]["Dense_0"]["kernel"]
print("SHARDS:", sorted(s.device.id for s in kernel.addressable_shards), kernel.shape)
print("SHARED:", len(state.env_steps.sharding.device_set))
try:
    make_train_many(cfg, Pendulum(), 2, devices=jax.devices(), batching="loop")
except ValueError as e:
    print("LOOP:", e)
"""


@pytest.mark.slow
def test_agent_count_must_divide_the_device_count() -> None:
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    out = subprocess.run(
        [sys.executable, "-c", _DEVICES_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert (
        "ERROR: 3 agents cannot be split evenly over 2 devices; use a multiple of 2 agents or "
        "pass devices= with a count that divides them." in out.stdout
    )
    assert "SHARDS: [0, 1] (2, 3, 4)" in out.stdout  # one agent's kernel on each device
    assert "SHARED: 2" in out.stdout  # the shared counters are replicated
    assert "LOOP: batching='loop' runs the agents one after another on one device" in out.stdout


class _PlainPendulum:
    """The pendulum as a plain object (not a pytree): a constant of the program."""

    observation_size = 3
    action_size = 1

    def __init__(self) -> None:
        self.inner = Pendulum()

    def reset(self, key: jax.Array):
        return self.inner.reset(key)

    def step(self, state, action: jax.Array):
        return self.inner.step(state, action)


@pytest.mark.slow
def test_plain_environment_and_evaluating_an_agents_env(many, batch_result) -> None:
    cfg = TD3Config(
        num_envs=2,
        total_steps=200,
        batch_size=8,
        buffer_size=100,
        learning_starts=10,
        hidden_sizes=(4,),
        steps_per_chunk=10,
    )
    plain = make_train_many(cfg, _PlainPendulum(), 2)
    state = plain.init(jax.random.split(jax.random.key(0), 2))
    assert state.env_model is None and plain.agent_state(state, 1).env_model is None
    with pytest.raises(ValueError, match="_PlainPendulum is not a pytree"):
        plain.init(jax.random.split(jax.random.key(0), 2), envs=[_PlainPendulum()] * 2)
    # an agent's own environment (array leaves) evaluates like the equal Python object
    agent = many.agent_state(batch_result, 1)
    key = jax.random.key(5)
    got = mean_return(agent.env_model, agent.actor_params, key, episodes=2, max_steps=20)
    want = mean_return(_envs()[1], agent.actor_params, key, episodes=2, max_steps=20)
    assert got == pytest.approx(want, rel=1e-6)


def test_pendulum_leaves_enter_its_step() -> None:
    """The reward weights and the torque limit are used, as in gymnasium's formula."""
    env = Pendulum(max_torque=1.5, speed_cost=0.3, torque_cost=0.01)
    th, thdot, a = 0.7, -2.0, 0.8
    nxt = jax.jit(env.step)(env.state_from(th, thdot), jnp.array([a]))
    u = 1.5 * a
    assert float(nxt.reward) == pytest.approx(-(th**2 + 0.3 * thdot**2 + 0.01 * u**2), rel=1e-6)
    new_thdot = thdot + (3 * 10.0 / 2 * np.sin(th) + 3.0 * u) * 0.05
    assert float(nxt.thdot) == pytest.approx(new_thdot, rel=1e-6)
    # the same step with the leaves as traced arrays (as in a batch of agents)
    traced = jax.jit(lambda e, s: e.step(s, jnp.array([a])))(env, env.state_from(th, thdot))
    assert float(traced.reward) == float(nxt.reward)
