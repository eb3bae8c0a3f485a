"""Speed of the tracking environment (docs/HYBRID.md, "Speed").

1. Environment steps per second of the batched hybrid environment (``BatchedAutoReset``
   over ``TrackingEnv``, one step = one 0.1 s decision interval of 10 control samples),
   of the same environment with the ``td3`` structure (the held command alone: what the
   environment costs without the hybrid's NNFZ, SMC and PD), and of the bare SMC rollout
   (``rollout.simulate(record=False)``) of the same robots, samples, training references
   and disturbance components, timed in the same run in interleaved rounds; the SMC
   rollout's rate is given in the same unit (robot decision intervals per second).
2. The latency of one control cycle of a trained-policy hybrid for one robot (actor,
   decode, hybrid command with the NNFZ adapting), jitted and called from Python as a
   robot's control loop would, against the paper's 12.5 ms (Table 3's sum).

    PYTHONPATH=. python benchmarks/bench_env.py --envs 512 --steps 20 --rounds 5

With ``--baseline DIR`` (another checkout, e.g. a ``git worktree`` of an older commit) it
instead compares the hybrid environment of the two checkouts: each round runs one fresh process
per checkout, baseline first (this script with ``PYTHONPATH`` set to that checkout, so it needs
the same import paths there), each compiling and then timing ``--repeats`` runs; it prints the
steps/s of each (median over rounds of each process's median), the per-round ratio, and the
largest difference of the rewards the two computed for the same robots and actions.

    PYTHONPATH=. python benchmarks/bench_env.py --baseline ../base --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import references
from jaxtrack.controllers import smc
from jaxtrack.controllers.policy import policy_controller
from jaxtrack.env import EnvConfig, TrackingEnv, scenario_table
from jaxtrack.rl import BatchedAutoReset
from jaxtrack.rl.networks import Actor
from jaxtrack.rollout import simulate
from jaxtrack.tracking import Measurement

#: The paper's control cycle (Table 3: TD3 inference 8.2 ms + NNFZ 2.1 ms + SMC 1.2 ms
#: + fusion and the rest), in ms.
PAPER_CYCLE_MS = 12.5
ROOT = Path(__file__).resolve().parent.parent


def env_runner(envs: int, steps: int, config: EnvConfig, structure: str = "hybrid"):
    batched = BatchedAutoReset(TrackingEnv(config, structure), envs)
    actions = jnp.zeros((envs, batched.action_size), jnp.float32)

    @jax.jit
    def run(key):
        state = batched.reset(key)

        def body(s, _):
            s, res = batched.step(s, actions)
            return s, res.reward

        _, rewards = jax.lax.scan(body, state, None, length=steps)
        return rewards

    return lambda: jax.block_until_ready(run(jax.random.key(0)))


def smc_runner(envs: int, steps: int, config: EnvConfig):
    refs = jax.vmap(references.training_reference)(jax.random.split(jax.random.key(1), envs))
    # All three disturbance components on (combined magnitudes), as in the env's superset.
    scenario = jax.tree_util.tree_map(lambda x: x[-1], scenario_table())
    duration = steps * config.decision_seconds

    def run():
        final = simulate(
            smc(),
            refs,
            duration=duration,
            scenario=scenario,
            robots=envs,
            record=False,
            batched_reference=True,
        )
        return jax.block_until_ready(final.plant.x)

    return run


def latency(config: EnvConfig, calls: int) -> dict[str, list[float]]:
    """Wall times (ms) of jitted control cycles for one robot: those with a decision
    (the actor runs) and those that hold it."""
    env = TrackingEnv(config, "hybrid")
    actor = Actor(hidden_sizes=(256, 256), action_size=env.action_size)
    params = actor.init(jax.random.key(0), jnp.zeros((env.observation_size,)))
    controller = policy_controller(env.structure, actor.apply, params, config)
    circle = references.feasible_variant(references.circle())
    # The reference samples and measurements come in as host (NumPy) data, as from a
    # robot's sensors; computing them is not part of the cycle.
    times_s = jnp.arange(calls + 10, dtype=jnp.float32) * config.robot_params().ts
    refs = jax.device_get(jax.jit(jax.vmap(references.sample, (None, 0)))(circle, times_s))
    apply = jax.jit(controller.apply)
    state = controller.init(jax.random.key(0))
    pose, velocity = np.array([2.0, 0.05, 1.6], np.float32), np.array([0.2, 0.1], np.float32)
    times: dict[str, list[float]] = {"decision": [], "held": []}
    for k in range(calls + 10):
        ref = jax.tree_util.tree_map(lambda x, k=k: x[k], refs)
        t0 = time.perf_counter()
        u, state = apply(state, Measurement(pose=pose, velocity=velocity), ref)
        jax.block_until_ready(u)
        if k >= 10:  # the first calls compile
            kind = "decision" if k % config.decision_interval == 0 else "held"
            times[kind].append(1e3 * (time.perf_counter() - t0))
    return times


def child(envs: int, steps: int, repeats: int, out: Path) -> None:
    """One process's share of ``--baseline``: compile, time ``repeats`` runs of the hybrid
    environment, write the rates (steps/s), the compile time and the rewards to ``out``."""
    run = env_runner(envs, steps, EnvConfig())
    t0 = time.perf_counter()
    rewards = np.asarray(run())
    compile_s = time.perf_counter() - t0
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        rates.append(envs * steps / (time.perf_counter() - t0))
    np.save(out.with_suffix(".npy"), rewards)
    out.write_text(json.dumps({"rates": rates, "compile_s": compile_s}))


def compare_checkouts(args: argparse.Namespace) -> None:
    """The hybrid environment's steps/s of ``args.baseline`` against this checkout, one fresh
    process per checkout per round, interleaved (baseline first)."""
    checkouts = {"baseline": args.baseline.resolve(), "this checkout": ROOT}
    rates: dict[str, list[float]] = {name: [] for name in checkouts}
    compile_s: dict[str, list[float]] = {name: [] for name in checkouts}
    rewards: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory(prefix="jaxtrack-bench-env-") as scratch:
        for index in range(args.rounds):
            for name, checkout in checkouts.items():
                out = Path(scratch) / f"{index}-{name.replace(' ', '-')}.json"
                env = {**os.environ, "PYTHONPATH": str(checkout), "JAXTRACK_COMPILE_CACHE": "off"}
                subprocess.run(
                    [sys.executable, __file__, "--envs", str(args.envs), "--steps",
                     str(args.steps), "--repeats", str(args.repeats), "--child", str(out)],
                    cwd=checkout, env=env, check=True,
                )  # fmt: skip
                result = json.loads(out.read_text())
                rates[name].append(statistics.median(result["rates"]))
                compile_s[name].append(result["compile_s"])
                rewards.setdefault(name, np.load(out.with_suffix(".npy")))
    base, this = rates["baseline"], rates["this checkout"]
    ratios = [t / b for t, b in zip(this, base, strict=True)]
    print(
        f"{args.envs} robots, {args.steps} decisions of {EnvConfig().decision_interval} samples "
        f"per run, {args.repeats} timed runs per process, {args.rounds} interleaved rounds of "
        f"fresh processes; jax {jax.__version__}, {jax.default_backend()}, "
        f"{platform.machine()}, {jax.device_count()} device(s)\n"
    )
    print("| checkout | env steps/s, median (range) | first call incl. compile (s), median |")
    print("|---|---:|---:|")
    for name, checkout in checkouts.items():
        values = rates[name]
        print(
            f"| {name} ({checkout.name}) | {statistics.median(values):,.0f} "
            f"({min(values):,.0f}-{max(values):,.0f}) | {statistics.median(compile_s[name]):.1f} |"
        )
    difference = np.abs(rewards["this checkout"] - rewards["baseline"])
    scale = np.abs(rewards["baseline"]).max()
    print(
        f"\nthis checkout / baseline, per round: median {statistics.median(ratios):.3f} "
        f"(range {min(ratios):.3f}-{max(ratios):.3f})\n"
        f"rewards of the same robots and actions: largest difference {difference.max():.3g} "
        f"(largest |reward| {scale:.3g})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=512)
    parser.add_argument("--steps", type=int, default=20, help="env steps (decisions) per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=1000, help="latency samples")
    parser.add_argument("--baseline", type=Path, help="another checkout to compare against")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per process")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.envs, args.steps, args.repeats, args.child)
        return
    if args.baseline:
        compare_checkouts(args)
        return
    config = EnvConfig()
    runners = {
        "hybrid env (BatchedAutoReset)": env_runner(args.envs, args.steps, config),
        "td3 env (same env, held command, no NNFZ)": env_runner(
            args.envs, args.steps, config, "td3"
        ),
        "SMC rollout (record=False)": smc_runner(args.envs, args.steps, config),
    }
    compile_s = {}
    for name, run in runners.items():
        t0 = time.perf_counter()
        run()
        compile_s[name] = time.perf_counter() - t0
    rates = {name: [] for name in runners}
    for _ in range(args.rounds):
        for name, run in runners.items():
            t0 = time.perf_counter()
            run()
            rates[name].append(args.envs * args.steps / (time.perf_counter() - t0))
    env_name, _, smc_name = list(runners)
    ratios = [e / s for e, s in zip(rates[env_name], rates[smc_name], strict=True)]
    print(
        f"{args.envs} robots, {args.steps} decisions of {config.decision_interval} samples per "
        f"round, {args.rounds} interleaved rounds; jax {jax.__version__}, "
        f"{jax.default_backend()}, {platform.machine()}, {jax.device_count()} device(s)\n"
    )
    print("| runner | env steps/s, median (range) | first call incl. compile (s) |")
    print("|---|---:|---:|")
    for name, values in rates.items():
        print(
            f"| {name} | {statistics.median(values):,.0f} ({min(values):,.0f}-"
            f"{max(values):,.0f}) | {compile_s[name]:.1f} |"
        )
    print(
        f"\nhybrid env / SMC rollout, per round: median {statistics.median(ratios):.3f} "
        f"(range {min(ratios):.3f}-{max(ratios):.3f})"
    )
    print(
        f"\nOne control cycle of a trained-policy hybrid for one robot (256-256 actor, "
        f"jitted, called from Python; paper: {PAPER_CYCLE_MS} ms):\n"
    )
    print("| cycle | calls | median (ms) | 90th percentile (ms) | max (ms) |")
    print("|---|---:|---:|---:|---:|")
    for kind, values in latency(config, args.calls).items():
        values = sorted(values)
        print(
            f"| {kind} | {len(values)} | {statistics.median(values):.3f} | "
            f"{values[int(0.9 * len(values))]:.3f} | {values[-1]:.3f} |"
        )


if __name__ == "__main__":
    main()
