"""Cost of LQR gain scheduling: interpolated gain table vs a Riccati solve per sample.

    python benchmarks/bench_lqr_schedule.py

Prints robot-steps per second for both schedules (1024 robots, feasible figure-eight,
dynamic plant, 10 s, best of 3 after a compile run) and their ratio.
"""

from __future__ import annotations

import time

import jax

import jaxtrack as jt


def rate(controller, reference, robots=1024, duration=10.0, repeats=3) -> float:
    def run():
        final = jt.simulate(
            controller,
            reference,
            duration=duration,
            robots=robots,
            key=jax.random.key(0),
            record=False,
        )
        final.plant.x.block_until_ready()

    run()
    best = min(_timed(run) for _ in range(repeats))
    return robots * duration / jt.RobotParams().ts / best


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    reference = jt.references.feasible_variant(jt.references.figure_eight())
    table = rate(jt.controllers.lqr(schedule="table"), reference)
    exact = rate(jt.controllers.lqr(schedule="exact"), reference)
    print("| schedule | robot-steps/s |\n|---|---:|")
    print(f"| table (default) | {table:,.0f} |\n| exact Riccati per sample | {exact:,.0f} |")
    print(f"\ntable / exact: {table / exact:.0f}x")


if __name__ == "__main__":
    main()
