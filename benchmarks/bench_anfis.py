"""Cost of NNFZ online adaptation per robot-step, both RLS forms, and memory per robot.

Runs, in ONE process and on the same machine, the same jitted rollout (dynamic plant,
feasible circle, nominal scenario, ``record=False``) with the frozen NNFZ
(``adapt=False``), the adapting NNFZ with local RLS (the default) and with global RLS,
and the SMC for reference; each timed as the best of ``--repeats`` runs after a warm-up
(compile) run. Prints a Markdown table and the command.

    PYTHONPATH=. python benchmarks/bench_anfis.py --robots 4096 --duration 5
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import jax
import numpy as np

import jaxtrack as jt
from jaxtrack.controllers.anfis import nnfz


def state_bytes(controller) -> int:
    """Bytes of one robot's controller state (what ``vmap`` replicates per robot)."""
    state = controller.init(jax.random.key(0))
    return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(state)))


def time_rollout(controller, reference, robots: int, duration: float, repeats: int) -> float:
    run = lambda: jt.simulate(  # noqa: E731
        controller, reference, duration=duration, robots=robots, record=False
    )
    jax.block_until_ready(run())
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run())
        best = min(best, time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4096)
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    reference = jt.references.feasible_variant(jt.references.circle())
    steps = int(round(args.duration / jt.RobotParams().ts))
    rows = [
        ("SMC (no ANFIS)", jt.controllers.smc()),
        ("NNFZ frozen (adapt=False)", nnfz(adapt=False)),
        ("NNFZ adapting, local RLS (default)", nnfz(rls="local")),
        ("NNFZ adapting, global RLS", nnfz(rls="global")),
    ]
    results = []
    for name, controller in rows:
        seconds = time_rollout(controller, reference, args.robots, args.duration, args.repeats)
        results.append((name, seconds, state_bytes(controller)))
    frozen = results[1][1]
    command = "PYTHONPATH=. python benchmarks/bench_anfis.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    print(
        f"{args.robots} robots x {steps} steps (dynamic plant, feasible circle), "
        f"best of {args.repeats}; jax {jax.__version__}, {jax.devices()[0].device_kind}, "
        f"{platform.processor() or platform.machine()}\n"
    )
    print("| controller | rollout (s) | us per robot-step | x frozen | state per robot |")
    print("|---|---:|---:|---:|---:|")
    for name, seconds, nbytes in results:
        per_step = seconds / (args.robots * steps) * 1e6
        print(
            f"| {name} | {seconds:.3f} | {per_step:.3f} | {seconds / frozen:.2f} | "
            f"{nbytes / 1024:.1f} KiB |"
        )
    print(f"\nCommand: `{command.strip()}`")


if __name__ == "__main__":
    main()
