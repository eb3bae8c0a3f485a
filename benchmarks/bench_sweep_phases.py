"""Where a sweep's time goes, per controller: building the segments' inputs, tracing,
XLA compilation, the scan, and the host work after it (one fresh process).

The cells of ``python evaluate.py --controllers smc lqr --variants feasible --robots 1024
--duration 60`` by default: per controller, 2 references x feasible x the five scenarios in
one program (``evaluation.segment_specs``, ``batch.run_segments``). The persistent
compilation cache is not used, so the compile column is what a cold run pays.

    python benchmarks/bench_sweep_phases.py
    python benchmarks/bench_sweep_phases.py --controllers nnfz --duration 10
    python benchmarks/bench_sweep_phases.py --devices 1

Phases: ``inputs`` (the cells' draws and specs), ``trace`` (``run_segments.lower``: tracing
to StableHLO), ``compile`` (XLA), ``scan`` (the compiled program's first call, to the last
robot), and ``sweep again`` (a second, whole ``evaluation.sweep`` of the same controller and
cells, the program already compiled: the inputs, the scan, the gather, the aggregates and
the reference paths). Also the process's time from its start to the first phase (imports).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

STARTED = time.perf_counter()
ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controllers", nargs="+", default=["smc", "lqr"])
    parser.add_argument("--robots", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--devices", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    sys.path.insert(0, str(ROOT))
    import jax

    import jaxtrack as jt
    from jaxtrack import batch, evaluation
    from jaxtrack import disturbances as dist

    robot = jt.RobotParams()
    references, variants = evaluation.PAPER_REFERENCES, ["feasible"]
    chosen = [dist.scenario(s) for s in dist.SCENARIOS]
    cells = [(r, v, s) for s in chosen for r in references for v in variants]
    imports = time.perf_counter() - STARTED
    print(
        f"# {len(cells)} cells x {args.robots} robots x {args.duration:g} s per controller, "
        f"{jax.device_count()} devices; imports {imports:.1f} s\n"
    )
    print("| controller | inputs (s) | trace (s) | compile (s) | scan (s) | sweep again (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in args.controllers:
        controller = jt.controllers.REGISTRY[name]()
        times = []
        start = time.perf_counter()
        plan = evaluation.make_plan(
            references, variants, chosen, args.robots, args.duration, 0, robot
        )
        _, specs = evaluation.segment_specs(controller, cells, plan)
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        lowered = batch.run_segments.lower(specs, plan.output, same_reference=True)
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        compiled = lowered.compile()
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        jax.block_until_ready(compiled(specs))
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        evaluation.sweep(
            {name: controller},
            references=references,
            variants=variants,
            robots=args.robots,
            duration=args.duration,
        )
        times.append(time.perf_counter() - start)
        print(f"| {name} | " + " | ".join(f"{t:.1f}" for t in times) + " |")
    print("\nCommand: `python benchmarks/bench_sweep_phases.py " + " ".join(sys.argv[1:]) + "`")


if __name__ == "__main__":
    main()
