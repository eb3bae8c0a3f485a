"""The sweep's scan body against the bare rollout, per robot-step (compilation excluded).

For SMC and LQR, 2 references x feasible x the five scenarios of section 5.4 (10 cells of
``--robots`` robots, the cells of ``python evaluate.py --controllers smc lqr --variants
feasible``) for ``--steps`` samples, three programs, each compiled once and then timed in
interleaved rounds:

* ``bare``: the rollout of ``benchmarks/bench_rollout.py`` (one reference, nominal
  scenario, final states only) on the same number of robots;
* ``segmented``: the sweep as it runs (``evaluation.segment_specs`` and
  ``batch.run_segments(..., same_reference=True)``: one segment per scenario with its own
  switches, the reference sampled once for all, streaming metrics, mean curves and traces);
* ``superset``: the sweep as it ran before the segments: the same cells as one segment
  whose scenario switches on every component, those a cell lacks at zero magnitude
  (``disturbances.as_superset``).

    python benchmarks/bench_sweep_body.py                    # docs/PERFORMANCE.md's table
    python benchmarks/bench_sweep_body.py --devices 2 --rounds 3
    python benchmarks/bench_sweep_body.py --per-scenario     # where the body's time goes

``--per-scenario`` times, instead, each scenario's segment alone (its 2 cells), once with the
sweep's streaming output and once with the final states only, against the bare rollout on as
many robots: what each disturbance component and the streaming metrics cost.

Each ``--devices`` count runs in its own process (the device count is fixed before JAX
loads). The table gives the median and range over rounds of each program's cost per
robot-step over the bare rollout's, measured in the same round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--robots", type=int, default=1024, help="robots per cell")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--controllers", nargs="+", default=["smc", "lqr"])
    parser.add_argument("--per-scenario", action="store_true")
    parser.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)
    return parser.parse_args()


def worker(args: argparse.Namespace) -> None:
    """Time the three programs on ``args.worker`` devices; print one JSON line."""
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.worker}"
    sys.path.insert(0, str(ROOT))
    import jax
    import jax.numpy as jnp

    import jaxtrack as jt
    from jaxtrack import batch, evaluation
    from jaxtrack import disturbances as dist
    from jaxtrack.closed_loop import resolve_scenario

    assert jax.device_count() == args.worker
    robot = jt.RobotParams()
    duration = args.steps * robot.ts
    references, variants = evaluation.PAPER_REFERENCES, ["feasible"]
    chosen = [dist.scenario(s) for s in dist.SCENARIOS]
    plan = evaluation.make_plan(references, variants, chosen, args.robots, duration, 0, robot)
    pairs = [(r, v) for r in references for v in variants]
    cells = [(r, v, s) for s in chosen for r, v in pairs]
    n = len(cells) * args.robots
    template = dist.union_flags(chosen)
    results: dict[str, dict[str, list[float]]] = {}
    for name in args.controllers:
        controller = jt.controllers.REGISTRY[name]()
        _, specs = evaluation.segment_specs(controller, cells, plan)
        draws = [evaluation.cell_draws(0, r, v, args.robots) for r, v, _ in cells]
        supersets = [resolve_scenario(dist.as_superset(s, template), "dynamic") for *_, s in cells]
        scenario = jax.tree_util.tree_map(
            lambda *xs: jnp.repeat(jnp.stack(xs), args.robots, axis=0), *supersets
        )
        superset = batch.build_spec(
            controller,
            evaluation._stack([plan.members[r, v][1] for r, v, _ in cells]),
            batch.Request(
                duration=duration,
                scenario=scenario,
                initial_offset=jnp.concatenate([d[0] for d in draws]),
                robots=n,
                robot=robot,
                robot_keys=jnp.concatenate([d[1] for d in draws]),
                axes=batch.Axes(reference="groups", scenario=True),
                groups=len(cells),
            ),
        )
        bare = batch.build_spec(
            controller,
            jt.references.feasible_variant(jt.references.circle(), robot),
            batch.Request(duration=duration, robots=n, robot=robot),
        )
        timed = n
        programs = {
            "bare": lambda bare=bare: batch.run_batch(bare, batch.FINAL),
            "segmented": lambda specs=specs: batch.run_segments(
                specs, plan.output, same_reference=True
            ),
            "superset": lambda spec=superset: batch.run_batch(spec, plan.output),
        }
        if args.per_scenario:
            one = [(r, v, s) for s in chosen[:1] for r, v in pairs]
            bare = batch.build_spec(
                controller,
                jt.references.feasible_variant(jt.references.circle(), robot),
                batch.Request(duration=duration, robots=len(one) * args.robots, robot=robot),
            )
            programs = {"bare": lambda bare=bare: batch.run_batch(bare, batch.FINAL)}
            for sc in chosen:
                _, alone = evaluation.segment_specs(
                    controller, [(r, v, sc) for r, v in pairs], plan
                )
                for out_name, out in (("streaming", plan.output), ("final", batch.FINAL)):
                    programs[f"{sc.name} {out_name}"] = lambda alone=alone, out=out: (
                        batch.run_segments(alone, out, same_reference=True)
                    )
            timed = len(one) * args.robots
        for run in programs.values():
            jax.block_until_ready(run())  # compile
        seconds: dict[str, list[float]] = {k: [] for k in programs}
        for _ in range(args.rounds):
            for key, run in programs.items():
                start = time.perf_counter()
                jax.block_until_ready(run())
                seconds[key].append(time.perf_counter() - start)
        results[name] = {k: [s / (timed * args.steps) for s in v] for k, v in seconds.items()}
    print(json.dumps(results))


def ratio(times: list[float], bare: list[float]) -> str:
    """Median [min, max] over rounds of ``times / bare``, round by round."""
    ratios = [a / b for a, b in zip(times, bare, strict=True)]
    return f"{statistics.median(ratios):.2f}x [{min(ratios):.2f}, {max(ratios):.2f}]"


def main() -> None:
    args = parse_args()
    if args.worker:
        worker(args)
        return
    cells = 2 if args.per_scenario else 10
    print(
        f"{cells} cells x {args.robots} robots x {args.steps} steps, {args.rounds} interleaved "
        "rounds; cost per robot-step over the bare rollout's in the same round: median "
        "[min, max]\n"
    )
    if args.per_scenario:
        print("| controller | devices | bare (ns/robot-step) | scenario | streaming | final |")
        print("|---|---:|---:|---|---:|---:|")
    else:
        print("| controller | devices | bare (ns/robot-step) | segmented | superset |")
        print("|---|---:|---:|---:|---:|")
    for devices in args.devices:
        command = [sys.executable, __file__, "--worker", str(devices)]
        command += ["--robots", str(args.robots), "--steps", str(args.steps)]
        command += ["--rounds", str(args.rounds), "--controllers", *args.controllers]
        command += ["--per-scenario"] if args.per_scenario else []
        out = subprocess.run(command, capture_output=True, text=True)
        if out.returncode:
            sys.exit(f"error: the worker on {devices} devices failed:\n{out.stderr[-2000:]}")
        results = json.loads(out.stdout.strip().splitlines()[-1])
        for name, per in results.items():
            ns = statistics.median(per["bare"]) * 1e9
            if args.per_scenario:
                for sc in ("nominal", "force", "params", "noise", "combined"):
                    cols = [ratio(per[f"{sc} {o}"], per["bare"]) for o in ("streaming", "final")]
                    print(f"| {name} | {devices} | {ns:.1f} | {sc} | {cols[0]} | {cols[1]} |")
            else:
                cols = [ratio(per[key], per["bare"]) for key in ("segmented", "superset")]
                print(f"| {name} | {devices} | {ns:.1f} | {cols[0]} | {cols[1]} |")


if __name__ == "__main__":
    main()
