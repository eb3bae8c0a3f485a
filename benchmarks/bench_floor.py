"""Certified RMSE floor (and optionally the oracle plan) on the evaluation's cells.

For the feasible circle and figure-eight, nominal scenario, the evaluation's offsets
(``evaluation.cell_key`` split exactly as ``rollout.simulate`` splits it), prints the
mean floor, the mean and largest relative duality gap, the mean oracle-plan RMSE, each
baseline's mean RMSE on the same robots, how many robots beat the floor (must be 0) and
the wall times. docs/BOUNDS.md quotes its output:

    python benchmarks/bench_floor.py --robots 1024 --duration 60
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from jaxtrack import floor, metrics
from jaxtrack.controllers import REGISTRY
from jaxtrack.evaluation import cell_key, reference_variant
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import initial_pose, random_offsets, simulate

BASELINES = ("kanayama", "smc", "lqr")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--references", nargs="*", default=["circle", "figure_eight"])
    parser.add_argument("--oracle", action="store_true", help="also run the oracle plan")
    args = parser.parse_args()
    robot = RobotParams()
    steps = int(round(args.duration / robot.ts))
    ramp = np.concatenate([[0.0], np.cumsum(np.asarray(floor.fastest_command(robot, steps - 1)))])
    ramp *= robot.ts
    profile = np.asarray(floor.floor_profile(robot, steps - 1), np.float64)
    print(
        f"fastest ramp: per-sample mean speed peaks at {profile.max() / robot.ts:.4f} m/s "
        f"(v_max {robot.v_max}); kinematic ramp covers {ramp[100]:.4f} m by 1 s, "
        f"{ramp[-1]:.4f} m by {args.duration:g} s"
    )
    for scenario in ("nominal", "noise", "params", "force", "combined"):
        budget = floor.distance_budget(robot, steps, scenario)
        print(
            f"  budget {scenario}: {budget[100]:.4f} m by 1 s, {budget[-1]:.4f} m by "
            f"{args.duration:g} s (+{1000 * (budget[-1] - ramp[-1]):.1f} mm over the "
            f"kinematic ramp); torque demand "
            f"{floor.torque_demand(robot, steps, scenario):.3f} N m of {robot.torque_max}"
        )
    for name in args.references:
        reference = reference_variant(name, "feasible", robot)
        key = cell_key(args.seed, name, "feasible", "nominal")
        k_offset, _ = jax.random.split(key)  # as simulate splits it
        offsets = random_offsets(k_offset, args.robots)
        starts = np.asarray(jax.vmap(lambda o, r=reference: initial_pose(r, o)[:2])(offsets))
        start = time.perf_counter()
        result = floor.certified_floor(reference, starts, robot, args.duration, "nominal")
        floor_time = time.perf_counter() - start
        print(
            f"{name}: floor {result.rmse_floor.mean():.5f} m (certified={result.certified}), "
            f"gap mean {100 * result.gap_rel.mean():.4f} % max {100 * result.gap_rel.max():.4f} %"
            f", {floor_time:.1f} s for {args.robots} robots x {args.duration:g} s"
        )
        best = None
        for cname in BASELINES:
            start = time.perf_counter()
            rollout = simulate(
                REGISTRY[cname](), reference, args.duration, robots=args.robots, key=key
            )
            rmse = np.asarray(metrics.summarize(rollout)["rmse"])
            beaten = int(np.sum(rmse < result.rmse_floor))
            print(
                f"  {cname}: mean RMSE {rmse.mean():.5f} m, ratio to floor "
                f"{np.mean(rmse / result.rmse_floor):.3f}, robots below the floor {beaten}, "
                f"{time.perf_counter() - start:.1f} s"
            )
            best = rmse if best is None or rmse.mean() < best.mean() else best
        if args.oracle:
            from jaxtrack import oracle

            start = time.perf_counter()
            plan = oracle.oracle_plan(reference, offsets, robot, args.duration)
            at_or_below = np.mean(plan.rmse <= best * (1 + 1e-6))
            print(
                f"  oracle plan: mean RMSE {plan.rmse.mean():.5f} m, above the floor on "
                f"{int(np.sum(plan.rmse >= result.rmse_floor))}/{args.robots}, at or below "
                f"the best baseline on {100 * at_or_below:.1f} %, "
                f"{time.perf_counter() - start:.1f} s"
            )


if __name__ == "__main__":
    main()
