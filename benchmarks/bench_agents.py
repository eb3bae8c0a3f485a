"""Many TD3 agents in one jitted program against the same agents run one after another.

Run from the repository root::

    PYTHONPATH=. python benchmarks/bench_agents.py --out /tmp/bench_agents.md

16 pendulum agents with different seeds, actor learning rates and a reward weight (the
pendulum's ``speed_cost``) train the same number of steps three ways, in one run of this
script, wall clock from construction on (compilation included, as a user runs it):

* **vmapped**: ``make_train_many(config, env, 16)(keys, hyperparams, envs)``, one program;
* **loop**: the same with ``batching="loop"`` (the single chunk per agent, ``lax.map``);
* **sequential, one config each**: ``make_train(config_i, env_i).train(key_i)`` per agent,
  so each run compiles its own program, as sixteen separate runs do;
* **sequential, one trainer**: one ``make_train(config, env)`` whose compiled chunk is
  reused through ``train(key_i, values=AgentValues(...))``.

It also reports how far each vmapped agent is from its own sequential run (docs/RL.md,
"Many agents", explains why they are not bitwise equal).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.rl import AgentValues, Pendulum, TD3Config, make_train
from jaxtrack.rl.hyperparams import hyperparams_batch
from jaxtrack.rl.many import make_train_many


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def rel_err(a: object, b: object) -> float:
    """Largest |a - b| over all leaves, each relative to the leaf's largest |b|."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.size:
            worst = max(worst, float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-30)))
    return worst


def block(state: object) -> object:
    return jax.block_until_ready(state)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--total-steps", type=int, default=2000)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--out", default=None, help="also write the Markdown report here")
    args = parser.parse_args()
    k = args.agents
    config = TD3Config(
        num_envs=1,
        total_steps=args.total_steps,
        learning_starts=500,
        batch_size=128,
        buffer_size=args.total_steps,
        hidden_sizes=tuple(args.hidden),
        steps_per_chunk=500,
    )
    actor_lr = np.geomspace(1e-4, 3e-3, k)
    speed_cost = np.linspace(0.05, 0.2, k)
    hp = hyperparams_batch(config, k, actor_lr=actor_lr)
    envs = [Pendulum(speed_cost=float(c)) for c in speed_cost]
    keys = jax.random.key_data(jax.random.split(jax.random.key(0), k))
    load0 = os.getloadavg()

    t = time.perf_counter()
    many = make_train_many(config, Pendulum(), k)
    batch = block(many(keys, hp, envs))
    t_many = time.perf_counter() - t

    t = time.perf_counter()
    looped = block(make_train_many(config, Pendulum(), k, batching="loop")(keys, hp, envs))
    t_loop = time.perf_counter() - t

    t = time.perf_counter()
    for i in range(k):
        block(make_train(hp.agent_config(config, i), envs[i])(keys[i]))
    t_configs = time.perf_counter() - t

    t = time.perf_counter()
    trainer = make_train(config, Pendulum())
    singles = []
    for i in range(k):
        hp_i = jax.tree_util.tree_map(lambda x, i=i: x[i], hp)
        singles.append(
            block(trainer.train(keys[i], progress=False, values=AgentValues(hp_i, envs[i])))
        )
    t_one = time.perf_counter() - t

    agents = [many.agent_state(batch, i) for i in range(k)]
    errors = [
        rel_err(agents[i].agent.actor_params, singles[i].agent.actor_params) for i in range(k)
    ]
    loop_equal = all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for i in range(k)
        for a, b in zip(
            jax.tree_util.tree_leaves(many.agent_state(looped, i)),
            jax.tree_util.tree_leaves(singles[i]),
            strict=True,
        )
    )
    spread = min(
        rel_err(agents[i].agent.actor_params, agents[0].agent.actor_params) for i in range(1, k)
    )
    load1 = os.getloadavg()
    updates = int(batch.agent.critic_updates)
    lines = [
        f"Produced by `PYTHONPATH=. python benchmarks/bench_agents.py` (defaults: {k} agents).",
        "",
        f"Machine: {cpu_name()}, {os.cpu_count()} CPU cores, no GPU; jax {jax.__version__} "
        f"on {jax.devices()[0].platform}; Python {platform.python_version()}.",
        "",
        f"{k} pendulum agents, seeds split from key 0, actor_lr geometric from 1e-4 to 3e-3, "
        "the reward weight speed_cost linear from 0.05 to 0.2; each agent "
        f"{config.num_chunks * config.steps_per_chunk} environment steps and {updates} "
        f"updates, {'-'.join(map(str, config.hidden_sizes))} networks, batch "
        f"{config.batch_size}. Wall clock from construction, compilation included.",
        "",
        "| run | wall s | vmapped is faster by | loop is faster by |",
        "|---|---|---|---|",
        f"| {k} agents vmapped in one program (`batching='vmap'`) | {t_many:.1f} | | |",
        f"| {k} agents one after another in one program (`batching='loop'`) | {t_loop:.1f} | | |",
        f"| {k} sequential runs, one config each (each compiles) | {t_configs:.1f} | "
        f"{t_configs / t_many:.1f}x | {t_configs / t_loop:.1f}x |",
        f"| {k} sequential runs, one trainer (one compilation) | {t_one:.1f} | "
        f"{t_one / t_many:.1f}x | {t_one / t_loop:.1f}x |",
        "",
        "Largest difference of a vmapped agent's final actor parameters from its own "
        f"sequential run (relative to each leaf's scale): {max(errors):.1e}; between agent 0 "
        f"and the others: at least {spread:.2f}. `batching='loop'` agents bitwise equal to "
        f"their sequential runs: {loop_equal}.",
        "",
        f"Load average (1 min) at start {load0[0]:.1f}, at end {load1[0]:.1f} on "
        f"{os.cpu_count()} cores: the machine was shared with other jobs.",
    ]
    report = "\n".join(lines)
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write(report + "\n")


if __name__ == "__main__":
    jnp.zeros(())  # initialise the backend before the clocks start
    main()
