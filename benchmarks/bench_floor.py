"""Certified RMSE floor (and optionally the oracle plan) on the evaluation's cells.

For the feasible circle and figure-eight, nominal scenario, the evaluation's offsets
(``evaluation.cell_key`` split exactly as ``rollout.simulate`` splits it), prints the
mean floor, the mean and largest relative duality gap, the mean oracle-plan RMSE, each
baseline's mean RMSE on the same robots, how many robots beat the floor (must be 0) and
the wall times. docs/BOUNDS.md quotes its output:

    python benchmarks/bench_floor.py --robots 1024 --duration 60
    python benchmarks/bench_floor.py --robots 0 --compare-robots 32 --rounds 3

``--compare-robots N`` also times the solver as it runs by default (the barrier method on
the first ``floor.FIRST_HORIZON_S`` seconds, all robots at once) against the same solver
on the whole horizon, on the first N robots, interleaved over ``--rounds`` rounds (the
first call of each compiles and is not counted): seconds per robot, median [range], the
ratio per round, and how far apart the two floors are.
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
    parser.add_argument("--robots", type=int, default=1024, help="0: only --compare-robots")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--references", nargs="*", default=["circle", "figure_eight"])
    parser.add_argument("--oracle", action="store_true", help="also run the oracle plan")
    parser.add_argument("--compare-robots", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=3)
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
        key = cell_key(args.seed, name, "feasible")
        k_offset, _ = jax.random.split(key)  # as simulate splits it
        offsets = random_offsets(k_offset, max(args.robots, args.compare_robots))
        starts = np.asarray(jax.vmap(lambda o, r=reference: initial_pose(r, o)[:2])(offsets))
        if args.compare_robots:
            compare(name, reference, starts[: args.compare_robots], robot, args)
        if not args.robots:
            continue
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


def compare(name: str, reference, starts: np.ndarray, robot: RobotParams, args) -> None:
    """The default solver against the whole-horizon one, interleaved (see the docstring)."""
    solvers = {"short first horizon": floor.FIRST_HORIZON_S, "whole horizon": args.duration}
    times: dict[str, list[float]] = {label: [] for label in solvers}
    results = {}
    for round_ in range(args.rounds + 1):
        for label, horizon in solvers.items():
            start = time.perf_counter()
            results[label] = floor.certified_floor(
                reference, starts, robot, args.duration, "nominal", first_horizon=horizon
            )
            if round_:  # round 0 compiles
                times[label].append((time.perf_counter() - start) / len(starts))
    short, whole = (np.asarray(results[label].rmse_floor) for label in solvers)
    ratio = np.asarray(times["short first horizon"]) / np.asarray(times["whole horizon"])
    print(f"{name}, {len(starts)} robots x {args.duration:g} s, {args.rounds} rounds:")
    for label, seconds in times.items():
        print(
            f"  {label}: {np.median(seconds):.3f} s per robot "
            f"[{min(seconds):.3f}, {max(seconds):.3f}], gap max "
            f"{100 * float(results[label].gap_rel.max()):.4f} %"
        )
    print(
        f"  short / whole per round: {np.median(ratio):.3f} [{ratio.min():.3f}, "
        f"{ratio.max():.3f}]; floors differ by at most "
        f"{float(np.max(np.abs(short / whole - 1))):.1e} relative"
    )


if __name__ == "__main__":
    main()
