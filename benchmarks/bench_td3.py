"""TD3 engine benchmark: updates/s, pendulum env steps/s, time to return -200 beside SB3.

Run from the repository root (the SB3 side needs ``bash benchmarks/setup_sb3_env.sh``)::

    PYTHONPATH=. python benchmarks/bench_td3.py --sb3-python /tmp/sb3venv/bin/python \
        --out docs/PERFORMANCE_RL.md

Prints a Markdown report (and writes it to ``--out``). Wall-clock numbers are from this
machine only; both libraries use all the CPU cores they find (JAX/XLA's and torch's
default thread pools), and evaluation time is excluded from both time-to-return clocks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.rl import TD3, BatchedAutoReset, Pendulum, TD3Config, make_train, mean_return
from jaxtrack.rl.buffer import Transition, buffer_add, buffer_init, buffer_sample


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def bench_updates(n_updates: int, hidden: tuple[int, ...]) -> float:
    """TD3 gradient updates per second (batch 256), one jitted lax.scan of updates."""
    cfg = TD3Config(hidden_sizes=hidden, batch_size=256, buffer_size=10_000)
    td3 = TD3(cfg, 3, 1)
    key = jax.random.key(0)
    k = jax.random.split(key, 4)
    n = 10_000
    data = Transition(
        obs=jax.random.normal(k[0], (n, 3)),
        action=jax.random.uniform(k[1], (n, 1), minval=-1, maxval=1),
        reward=-jax.random.uniform(k[2], (n,)),
        next_obs=jax.random.normal(k[3], (n, 3)),
        terminated=jnp.zeros((n,)),
    )
    buf = buffer_add(buffer_init(jax.tree_util.tree_map(lambda x: x[0], data), n), data)

    @jax.jit
    def run(agent, key):
        def one(agent, k):
            kb, kt = jax.random.split(k)
            agent, info = td3.update(agent, buffer_sample(buf, kb, 256), kt)
            return agent, info.critic_loss

        return jax.lax.scan(one, agent, jax.random.split(key, n_updates))

    agent = td3.init(key)
    jax.block_until_ready(run(agent, key))  # compile
    t = time.perf_counter()
    jax.block_until_ready(run(agent, jax.random.key(1)))
    return n_updates / (time.perf_counter() - t)


def bench_train_loop(n_steps: int) -> float:
    """Agent steps/s of the full training chunk (1 env, 1 update per step, 256-256)."""
    cfg = TD3Config(
        num_envs=1,
        total_steps=10 * n_steps,
        learning_starts=0,
        batch_size=256,
        buffer_size=100_000,
        steps_per_chunk=n_steps,
    )
    trainer = make_train(cfg, Pendulum())
    s = trainer.init(jax.random.key(0))
    for _ in range(2):  # the first chunk compiles and fills the buffer past the batch size
        s, _ = trainer.run_chunk(s)
    jax.block_until_ready(s)
    t = time.perf_counter()
    s, _ = trainer.run_chunk(s)
    jax.block_until_ready(s)
    return n_steps / (time.perf_counter() - t)


def bench_env(num_envs: int, n_steps: int) -> float:
    """Pendulum environment steps per second with auto-reset, random actions."""
    batched = BatchedAutoReset(Pendulum(), num_envs)

    @jax.jit
    def run(key):
        state = batched.reset(key)

        def body(c, k):
            s, acc = c
            a = jax.random.uniform(k, (num_envs, 1), minval=-1.0, maxval=1.0)
            s, res = batched.step(s, a)
            return (s, acc + jnp.sum(res.reward)), None

        (s, acc), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, n_steps))
        return acc

    jax.block_until_ready(run(jax.random.key(0)))
    t = time.perf_counter()
    jax.block_until_ready(run(jax.random.key(1)))
    return num_envs * n_steps / (time.perf_counter() - t)


def ours_time_to_return(cfg: TD3Config, seed: int, args: argparse.Namespace) -> dict:
    """Wall clock from make_train (compile included) to the first evaluation >= threshold."""
    env = Pendulum()
    t0 = time.perf_counter()
    eval_time = 0.0
    log: list[list[float]] = []
    reached: dict | None = None
    trainer = make_train(cfg, env)

    def cb(state, row):
        nonlocal eval_time, reached
        t_eval = time.perf_counter()
        train_s = t_eval - t0 - eval_time
        if row["env_steps"] % args.eval_every:
            return False
        ret = mean_return(
            env, state.actor_params, jax.random.key(10_000 + seed), args.eval_episodes
        )
        eval_time += time.perf_counter() - t_eval
        log.append([row["env_steps"], round(train_s, 2), round(ret, 1)])
        if ret >= args.threshold and reached is None:
            reached = {"env_steps": row["env_steps"], "wall_s": train_s, "return": ret}
            return True
        return False

    trainer.train(jax.random.key(seed), progress=False, callback=cb)
    return {"seed": seed, "reached": reached, "log": log}


def sb3(args: argparse.Namespace, *cli: str, stdin: str | None = None) -> dict:
    out = subprocess.run(
        [args.sb3_python, os.path.join(os.path.dirname(__file__), "sb3_td3.py"), *cli],
        input=stdin,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def gym_crosscheck(args: argparse.Namespace) -> float:
    """Max |difference| of one step (obs, reward) of our Pendulum vs gymnasium's.

    64 episodes x 200 steps of random actions (some beyond [-1, 1], to exercise the torque
    clip) from random states; every gymnasium step is replayed from the same (th, thdot).
    """
    rng = np.random.default_rng(0)
    init = np.stack([rng.uniform(-np.pi, np.pi, 64), rng.uniform(-1, 1, 64)], 1)
    actions = rng.uniform(-1.2, 1.2, (64, 200))
    spec = json.dumps({"init": init.tolist(), "actions": actions.tolist()})
    ref = np.asarray(sb3(args, "trajectory", stdin=spec)["trajectories"]).reshape(-1, 6)
    env = Pendulum()

    def one(th, thdot, a):
        s = env.step(env.state_from(th, thdot), a[None])
        return jnp.concatenate([s.obs, s.reward[None]])

    ours = jax.jit(jax.vmap(one))(
        jnp.asarray(ref[:, 0], jnp.float32),
        jnp.asarray(ref[:, 1], jnp.float32),
        jnp.asarray(actions.reshape(-1), jnp.float32),
    )
    return float(np.max(np.abs(np.asarray(ours, np.float64) - ref[:, 2:])))


def fmt_reached(r: dict) -> str:
    if r["reached"] is None:
        return "not reached"
    x = r["reached"]
    return f"{x['wall_s']:.1f} s ({x['env_steps']} steps, return {x['return']:.0f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sb3-python", default="/tmp/sb3venv/bin/python")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threshold", type=float, default=-200.0)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=20_000)
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--updates-per-step", type=int, default=1)
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads for the SB3 time-to-return runs (0: torch's default; "
        "docs/PERFORMANCE_RL.md compares 1 and the default)",
    )
    p.add_argument("--sb3-updates", type=int, default=1000)
    p.add_argument("--ours-hidden", nargs="+", default=["256,256", "64,64"])
    p.add_argument("--no-sb3", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args()

    lines: list[str] = []
    say = lines.append
    cmd = "PYTHONPATH=. python " + " ".join([os.path.relpath(sys.argv[0])] + sys.argv[1:])
    say("## TD3 engine (jaxtrack.rl)\n")
    say(f"Produced by `{cmd}`.\n")
    load0 = os.getloadavg()
    say(
        f"Machine: {cpu_name()}, {os.cpu_count()} CPU cores, no GPU; jax {jax.__version__} "
        f"on {jax.devices()[0].platform}; Python {platform.python_version()}.\n"
    )

    say("### Gradient updates per second (batch 256)\n")
    say("| implementation | networks | updates/s |")
    say("|---|---|---|")
    ups = bench_updates(2000, (256, 256))
    say(f"| jaxtrack TD3, jitted `lax.scan` of updates | 256-256 | {ups:.0f} |")
    loop = bench_train_loop(2000)
    say(f"| jaxtrack TD3, training chunk (1 env step + 1 update) | 256-256 | {loop:.0f} |")
    if not args.no_sb3:
        for arch, threads in (([256, 256], 0), ([256, 256], 1), ([400, 300], 1)):
            r = sb3(
                args,
                "updates",
                "--updates",
                str(args.sb3_updates),
                "--net-arch",
                *map(str, arch),
                "--torch-threads",
                str(threads),
            )
            say(
                f"| Stable-Baselines3 {r['sb3']} TD3 (torch {r['torch']}, "
                f"{r['torch_threads']} threads) | {arch[0]}-{arch[1]} | {r['updates_per_s']:.0f} |"
            )
    say("")
    say("### Pendulum environment steps per second (JAX, auto-reset, random actions)\n")
    say("| environments | env steps/s |")
    say("|---|---|")
    for n, steps in ((1, 20_000), (64, 5_000), (512, 2_000)):
        say(f"| {n} | {bench_env(n, steps):,.0f} |")
    say("")

    hiddens = [tuple(int(w) for w in h.split(",")) for h in args.ours_hidden]
    cfgs = [
        TD3Config(
            num_envs=args.num_envs,
            total_steps=args.max_steps,
            learning_starts=args.learning_starts,
            buffer_size=max(args.max_steps, 256),
            updates_per_step=args.updates_per_step,
            steps_per_chunk=max(args.eval_every // args.num_envs, 1),
            hidden_sizes=h,
        )
        for h in hiddens
    ]
    names = [f"jaxtrack {'-'.join(map(str, h))}" for h in hiddens]
    say(f"### Time to a mean return of {args.threshold:g} on Pendulum-v1\n")
    say(
        f"Deterministic policy evaluated every {args.eval_every} env steps on "
        f"{args.eval_episodes} episodes (evaluation time excluded); wall clock from the "
        "start of construction, JAX compilation and torch set-up included.\n"
    )
    c = cfgs[0]
    say(
        "* jaxtrack: TD3Config defaults (Table 2, docs/RL.md: actor lr 3e-4, critic lr 3e-3, "
        "batch 256, "
        f"exploration noise 0.2 -> 0.05) with num_envs={c.num_envs}, "
        f"updates_per_step={c.updates_per_step}, learning_starts={c.learning_starts}, "
        f"total_steps={c.total_steps}, hidden sizes as named."
    )
    say(
        "* Stable-Baselines3: rl-baselines3-zoo's tuned TD3 hyper-parameters for Pendulum-v1 "
        "(400-300, lr 1e-3, gamma 0.98, noise 0.1, learning_starts 10000, buffer 2e5), "
        f"torch threads: {args.torch_threads or 'default'} (see the first table for one thread "
        "against torch's default).\n"
    )
    head = ["seed", *names] + ([] if args.no_sb3 else ["Stable-Baselines3"])
    head += [] if args.no_sb3 else [f"speed-up, {n}" for n in names]
    say("| " + " | ".join(head) + " |")
    say("|" + "---|" * len(head))
    ours_all: list[tuple[str, dict]] = []
    sb3_all = []
    for seed in args.seeds:
        mine = [ours_time_to_return(cfg, seed, args) for cfg in cfgs]
        ours_all += list(zip(names, mine, strict=True))
        cells = [str(seed)] + [fmt_reached(m) for m in mine]
        if not args.no_sb3:
            theirs = sb3(
                args,
                "time-to-return",
                "--seed",
                str(seed),
                "--max-steps",
                str(args.max_steps),
                "--eval-every",
                str(args.eval_every),
                "--eval-episodes",
                str(args.eval_episodes),
                "--threshold",
                str(args.threshold),
                "--stop",
            )
            sb3_all.append(theirs)
            cells.append(fmt_reached(theirs))
            for m in mine:
                if m["reached"] and theirs["reached"]:
                    cells.append(f"{theirs['reached']['wall_s'] / m['reached']['wall_s']:.1f}x")
                else:
                    cells.append("-")
        say("| " + " | ".join(cells) + " |")
    say("")
    say("Evaluation logs `[env steps, training wall s, return]`:\n")
    for name, o in ours_all:
        say(f"* {name} seed {o['seed']}: `{o['log']}`")
    for s in sb3_all:
        say(f"* SB3 seed {s['seed']}: `{s['log']}`")
    say("")
    if not args.no_sb3:
        err = gym_crosscheck(args)
        say(
            "Dynamics cross-check: 12,800 gymnasium Pendulum-v1 steps (64 episodes of random "
            "actions, some beyond the torque limit) replayed one by one from the same state "
            "in our JAX Pendulum (float32 vs gymnasium's float64): max |difference| over "
            f"observations and rewards = {err:.2e}.\n"
        )
    say(
        f"Load average (1 min) at start {load0[0]:.1f}, at end {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores: other processes shared the machine when it was above that."
    )
    report = "\n".join(lines)
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write("# Performance of the TD3 engine\n\n" + report + "\n")


if __name__ == "__main__":
    main()
