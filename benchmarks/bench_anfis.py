"""Cost of NNFZ online adaptation per robot-step, both RLS forms, and memory per robot.

Runs, in ONE process and on the same machine, the same jitted rollout (dynamic plant,
feasible circle, nominal scenario, ``record=False``) with the frozen NNFZ
(``adapt=False``), the adapting NNFZ with local RLS (the default) and with global RLS,
and the SMC for reference (``--no-global`` leaves out the global-RLS row, most of the run
time); each compiled once, then timed in ``--repeats`` rounds in which every row runs once
in turn. Each row shows its best round, its ratio to the frozen rollout's best round, and
the median and range over the rounds of its ratio to the frozen rollout of the same round.
Then the accuracy of the two RLS forms (teacher error and tracking RMSE on both feasible
references, 8 robots from random offsets; ``--no-accuracy`` skips it). Prints Markdown
tables and the command.

    PYTHONPATH=. python benchmarks/bench_anfis.py --robots 4096 --duration 1
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxtrack as jt
from jaxtrack.controllers.anfis import NNFZOptions, nnfz, replay_teacher_error
from jaxtrack.controllers.base import Controller


def state_floor(controller: Controller) -> Controller:
    """The frozen NNFZ's command, but carrying the adapting ``controller``'s state and
    rewriting every leaf each step (``x -> 0.999 x``) with no RLS or gradient math: the
    cost floor of carrying that state through the rollout's time scan."""
    frozen = nnfz(options=NNFZOptions(adapt=False))

    def apply(params, state, measurement, ref):
        u, _ = frozen.apply((), measurement, ref)
        touched = jax.tree_util.tree_map(
            lambda x: x * 0.999 if jnp.issubdtype(x.dtype, jnp.floating) else x + 1, state
        )
        return u, touched

    return Controller(controller.params, controller.init_fn, apply, "state_floor")


def state_bytes(controller) -> int:
    """Bytes of one robot's controller state (what ``vmap`` replicates per robot)."""
    state = controller.init(jax.random.key(0))
    return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(state)))


def interleaved_times(runs: dict[str, Callable[[], Any]], repeats: int) -> dict[str, list[float]]:
    """Wall times of ``repeats`` rounds after one compile call of each run; each round
    calls every run once in turn, so all rows see the same machine load (the machine may
    be shared: timing one row's repeats after another's lets load bursts skew ratios)."""
    for run in runs.values():
        jax.block_until_ready(run())
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            jax.block_until_ready(run())
            times[name].append(time.perf_counter() - start)
    return times


def reproducing_command(script: str, args: list[str]) -> str:
    """The shell command that reruns ``script`` with ``args``, with ``XLA_FLAGS`` in front
    when it is set (it changes the device count, and so the numbers)."""
    flags = os.environ.get("XLA_FLAGS")
    prefix = f"XLA_FLAGS={shlex.quote(flags)} " if flags else ""
    return " ".join([f"{prefix}PYTHONPATH=. python {script}", *map(shlex.quote, args)])


def accuracy_table(robots: int = 8, duration: float = 30.0) -> None:
    """Teacher error |u_SMC - u_NNFZ| in the last third and RMSE, local vs global RLS."""
    print(
        f"\nAccuracy ({robots} robots, {duration:g} s, random offsets, dynamic plant): "
        "mean |u_SMC - u_NNFZ| over the last third (v in m/s, w in rad/s), RMSE (m)\n"
    )
    print("| reference | controller | teacher error v | teacher error w | RMSE | steady RMSE |")
    print("|---|---|---:|---:|---:|---:|")
    for make in (jt.references.circle, jt.references.figure_eight):
        reference = jt.references.feasible_variant(make())
        for name, controller in (
            ("NNFZ frozen", nnfz(options=NNFZOptions(adapt=False))),
            ("NNFZ local RLS", nnfz(options=NNFZOptions(rls="local"))),
            ("NNFZ global RLS", nnfz(options=NNFZOptions(rls="global"))),
            ("SMC", jt.controllers.smc()),
        ):
            rollout = jt.simulate(controller, reference, duration=duration, robots=robots)
            teacher = np.abs(np.asarray(replay_teacher_error(controller, reference, rollout)))
            last = teacher[:, -teacher.shape[1] // 3 :].mean(axis=(0, 1))
            summary = jt.metrics.aggregate(jt.metrics.summarize(rollout))
            print(
                f"| {reference.name} | {name} | {last[0]:.2e} | {last[1]:.2e} | "
                f"{summary['rmse']['mean']:.4f} | {summary['steady_rmse']['mean']:.4f} |"
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[4096])
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-accuracy", action="store_true", help="skip the accuracy table")
    parser.add_argument(
        "--no-global",
        action="store_true",
        help="skip the global-RLS timing row (most of the run time; the accuracy table keeps it)",
    )
    args = parser.parse_args(argv)
    reference = jt.references.feasible_variant(jt.references.circle())
    steps = int(round(args.duration / jt.RobotParams().ts))
    rows = [
        ("SMC (no ANFIS)", jt.controllers.smc()),
        ("NNFZ frozen (adapt=False)", nnfz(options=NNFZOptions(adapt=False))),
        (
            "state floor: local-RLS state rewritten, no math",
            state_floor(nnfz(options=NNFZOptions(rls="local"))),
        ),
        ("NNFZ adapting, local RLS (default)", nnfz(options=NNFZOptions(rls="local"))),
    ]
    if not args.no_global:
        rows.append(("NNFZ adapting, global RLS", nnfz(options=NNFZOptions(rls="global"))))
    command = reproducing_command(
        "benchmarks/bench_anfis.py", sys.argv[1:] if argv is None else argv
    )
    print(
        f"Rollouts of {steps} steps (dynamic plant, feasible circle, record=False), best of "
        f'{args.repeats} interleaved rounds after a compile run ("x frozen": ratio of the '
        'best times; "per round": median and range over the rounds of the ratio to the '
        f"frozen rollout timed in the same round); {jax.device_count()} XLA "
        f"device(s); jax {jax.__version__}, "
        f"{jax.devices()[0].device_kind}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs\n"
    )
    print(
        "| robots | controller | rollout (s) | us per robot-step | x frozen | "
        "x frozen per round | state per robot |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|")
    for robots in args.robots:
        runs = {
            name: functools.partial(
                jt.simulate,
                controller,
                reference,
                duration=args.duration,
                robots=robots,
                record=False,
            )
            for name, controller in rows
        }
        times = interleaved_times(runs, args.repeats)
        frozen = np.asarray(times[rows[1][0]])
        for name, controller in rows:
            seconds = min(times[name])
            per_step = seconds / (robots * steps) * 1e6
            paired = np.asarray(times[name]) / frozen
            print(
                f"| {robots} | {name} | {seconds:.3f} | {per_step:.3f} | "
                f"{seconds / frozen.min():.2f} | {np.median(paired):.2f} "
                f"({paired.min():.2f}-{paired.max():.2f}) | "
                f"{state_bytes(controller) / 1024:.1f} KiB |",
                flush=True,
            )
    if not args.no_accuracy:
        accuracy_table()
    print(f"\nCommand: `{command.strip()}`")


if __name__ == "__main__":
    main()
