"""The same evaluation sweep on 1 process (1 and 2 devices) and on 2 processes of 1 device.

Each round starts every setting afresh, one after the other (interleaved, so that a change
of the machine's load hits all of them alike): one process with ``JAX_NUM_CPU_DEVICES=1``,
one with ``=2``, and two processes of one device each through :mod:`jaxtrack.launch`
(gloo collectives over localhost). Every process runs the sweep once to compile it (a
persistent compilation cache in a temporary directory makes later rounds load it), then
``--repeats`` more times, timed: the time of a compiled sweep, gathers to every process
included, start-up and compilation not. Prints every sample, then the median and range per
setting, and the machine's load average.

    python benchmarks/bench_processes.py                       # docs/PERFORMANCE.md
    python benchmarks/bench_processes.py --robots 64 --duration 2 --rounds 1   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: (label, processes, devices per process)
SETTINGS = [("1 process, 1 device", 1, 1), ("1 process, 2 devices", 1, 2)]
SETTINGS += [("2 processes, 1 device each", 2, 1)]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2, help="timed sweeps per process")
    parser.add_argument("--robots", type=int, default=1000, help="robots per cell")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per episode")
    parser.add_argument("--scenarios", default="nominal,combined")
    parser.add_argument("--controller", default="lqr")
    parser.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def worker(args: argparse.Namespace) -> None:
    """One process of a setting: join, compile, time ``repeats`` sweeps; process 0 writes
    the times to ``args.worker``."""
    from jaxtrack import distributed

    distributed.join()
    import jax

    from jaxtrack import evaluation

    def sweep() -> evaluation.SweepResult:
        return evaluation.sweep(
            [args.controller],
            references=["figure_eight"],
            variants=["feasible"],
            scenarios=args.scenarios.split(","),
            robots=args.robots,
            duration=args.duration,
        )

    first = sweep()
    times = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        result = sweep()
        times.append(time.perf_counter() - started)
    same = all(
        (a.per_robot["rmse"] == b.per_robot["rmse"]).all()
        for a, b in zip(first.cells, result.cells, strict=True)
    )
    if distributed.is_main_process():
        record = {"times": times, "devices": jax.device_count(), "repeatable": bool(same)}
        record["rmse"] = [float(c.metrics["rmse"]["mean"]) for c in result.cells]
        args.worker.write_text(json.dumps(record))


def run_setting(args: argparse.Namespace, processes: int, devices: int, cache: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "times.json"
        script = [str(Path(__file__).resolve()), "--worker", str(out)]
        script += ["--robots", str(args.robots), "--duration", str(args.duration)]
        script += ["--scenarios", args.scenarios, "--controller", args.controller]
        script += ["--repeats", str(args.repeats)]
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update(PYTHONPATH=str(ROOT), JAX_COMPILATION_CACHE_DIR=cache)
        if processes == 1:
            env["JAX_NUM_CPU_DEVICES"] = str(devices)
            command = [sys.executable, *script]
        else:
            command = [sys.executable, "-m", "jaxtrack.launch", "--processes", str(processes)]
            command += ["--devices-per-process", str(devices), "--", *script]
        subprocess.run(command, env=env, cwd=ROOT, check=True)
        return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        worker(args)
        return 0
    cells = len(args.scenarios.split(","))
    load_before = os.getloadavg()
    samples: dict[str, list[float]] = {label: [] for label, _, _ in SETTINGS}
    rmse: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as cache:
        for round_ in range(args.rounds):
            for label, processes, devices in SETTINGS:
                record = run_setting(args, processes, devices, cache)
                assert record["devices"] == processes * devices and record["repeatable"]
                samples[label] += record["times"]
                rmse[label] = record["rmse"]
                shown = ", ".join(f"{t:.2f}" for t in record["times"])
                print(f"round {round_ + 1}, {label}: {shown} s", flush=True)
    load_after = os.getloadavg()
    robot_steps = cells * args.robots * round(args.duration / 0.01)
    print(
        f"\n{cells} cells x {args.robots} robots x {args.duration:g} s ({args.controller}, "
        f"figure_eight feasible), {args.rounds} rounds x {args.repeats} timed sweeps; "
        f"load average (1, 5, 15 min) before {load_before}, after {load_after}; "
        f"{os.cpu_count()} cores\n"
    )
    print("| setting | median (s) | range (s) | robot-steps/s (median) |")
    print("|---|---|---|---|")
    for label, times in samples.items():
        median = statistics.median(times)
        print(
            f"| {label} | {median:.2f} | {min(times):.2f} - {max(times):.2f} | "
            f"{robot_steps / median:.3g} |"
        )
    base = rmse[SETTINGS[0][0]]
    for label, values in rmse.items():
        gap = max(abs(a - b) / abs(b) for a, b in zip(values, base, strict=True))
        print(f"mean RMSE per cell, {label}: {values} (largest relative gap to 1 device {gap:.2g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
