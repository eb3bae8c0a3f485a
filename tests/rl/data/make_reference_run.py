"""Write ``reference_run.npz``: a tiny pendulum TD3 run computed by the code *before*
hyper-parameters became pytree leaves (commit c99c537), for ``test_rl_many.py``'s bitwise
backwards-compatibility check.

Run it with that commit's ``jaxtrack`` first on the path (``git worktree add OLD c99c537``,
then, from this repository's root), with XLA's CPU code generation held to SSE4.2
(:data:`PORTABLE_XLA_FLAGS`, so that the bits do not depend on the CPU)::

    XLA_FLAGS=--xla_cpu_max_isa=SSE4_2 PYTHONPATH=OLD \
        python tests/rl/data/make_reference_run.py tests/rl/data/reference_run.npz

It uses only the public API that both versions share (``TD3Config``, ``make_train``,
``Pendulum``; ``checkpoint_every`` is for the batch-resume test and does not change the
run) and stores the final networks, optimiser states, replay buffer, environment
states, keys and counters, and the per-chunk metrics.
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from jaxtrack.rl import Pendulum, TD3Config, make_train

CONFIG = dict(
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
#: XLA flags of the reference run and of the test that reproduces it: no FMA and one vector
#: width, whatever the CPU's instruction set.
PORTABLE_XLA_FLAGS = "--xla_cpu_max_isa=SSE4_2"


def reference_arrays(state, rows) -> dict[str, np.ndarray]:
    """The parts of a final TrainState (and metrics rows) that both code versions have."""
    out: dict[str, np.ndarray] = {}
    parts = {
        "actor": state.agent.actor_params,
        "critic": state.agent.critic_params,
        "target_actor": state.agent.target_actor_params,
        "target_critic": state.agent.target_critic_params,
        "actor_opt": state.agent.actor_opt_state,
        "critic_opt": state.agent.critic_opt_state,
        "buffer": state.buffer.data,
        "env": state.env,
    }
    for name, tree in parts.items():
        for i, leaf in enumerate(jax.tree_util.tree_leaves(tree)):
            out[f"{name}_{i:03d}"] = np.asarray(leaf)
    out["key"] = np.asarray(state.key)
    out["counters"] = np.array(
        [state.env_steps, state.chunk, state.agent.critic_updates, state.agent.actor_updates]
    )
    out["metrics"] = np.array(
        [[r["mean_episode_return"], r["critic_loss"], r["actor_loss"], r["mean_q"]] for r in rows]
    )
    return out


def run() -> tuple:
    rows: list[dict] = []
    trainer = make_train(TD3Config(**CONFIG), Pendulum())
    state = trainer.train(
        jax.random.key(SEED), progress=False, callback=lambda s, r: rows.append(r)
    )
    return state, rows


if __name__ == "__main__":
    np.savez(sys.argv[1], **reference_arrays(*run()))
