"""The results report's reference levels (docs/EVALUATION.md, "The results report"): the
certified RMSE floor (:mod:`jaxtrack.floor`) and the oracle plan (:mod:`jaxtrack.oracle`)
on the first robots of the sweep's own cells, and every controller's place between them.

Every controller's RMSE is at least the floor on every robot, so its headroom is given by
the paper's statistic, the ratio of mean RMSE, with a paired bootstrap interval
(:func:`jaxtrack.comparison.bootstrap_ratio_of_means`), whose ends cannot fall below 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from jaxtrack import comparison, evaluation, floor, oracle
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import initial_pose

#: A table entry where no ratio is formed (:data:`jaxtrack.comparison.NUMERICAL_ZERO`).
ZERO_TEXT = f"n/a (< {1000 * comparison.NUMERICAL_ZERO:g} mm)"


@dataclass
class FloorCell:
    """The certified floor of the first ``robots`` robots of one (reference, variant,
    scenario) cell: their start positions (m), the floor per robot (m), the relative
    duality gaps, and whether it holds."""

    reference: str
    variant: str
    scenario: str
    starts: np.ndarray
    rmse_floor: np.ndarray
    gap_rel: np.ndarray
    certified: bool
    reason: str


@dataclass
class OracleCell:
    """The oracle plan's RMSE (m) on the first robots of one nominal (reference, variant)
    cell."""

    reference: str
    variant: str
    rmse: np.ndarray


def _offsets(config: dict, reference: str, variant: str, count: int) -> np.ndarray:
    """The first ``count`` start offsets of the sweep's cells of (reference, variant)."""
    offsets, _ = evaluation.cell_draws(config["seed"], reference, variant, config["robots"])
    return np.asarray(offsets[:count])


def floor_cells(
    result: evaluation.SweepResult,
    robots: int,
    robot: RobotParams | None = None,
    iterations: int = floor.ITERATIONS,
) -> list[FloorCell]:
    """The floor for the first ``robots`` robots (the sweep's own draws) of every cell.

    The robots start where the sweep's robots start (:func:`jaxtrack.evaluation.cell_draws`
    with the sweep's robot count, sliced), so robot ``i``'s floor bounds robot ``i``'s RMSE
    under every controller. Every scenario of a (reference, variant) runs the same robots,
    so the scenarios with the same distance budget (nominal, noise, latency and lag) share
    one solve."""
    robot = RobotParams() if robot is None else robot
    config = result.config
    count = min(int(robots), int(config["robots"]))
    steps = int(round(config["duration"] / robot.ts))
    solved: dict[tuple, floor.FloorResult] = {}  # (reference, variant, budget) -> floor
    out = []
    for reference in config["references"]:
        for variant in config["variants"]:
            path = evaluation.reference_variant(reference, variant, robot)
            offsets = _offsets(config, reference, variant, count)
            starts = np.asarray(jax.vmap(lambda o, p=path: initial_pose(p, o)[:2])(offsets))
            for scenario in config["scenarios"]:
                budget = np.asarray(floor.distance_budget(robot, steps, scenario)).tobytes()
                key = (reference, variant, budget)
                if key not in solved:
                    solved[key] = floor.certified_floor(
                        path, starts, robot, config["duration"], scenario, iterations
                    )
                fr = solved[key]
                reason = floor.uncertified_reason(robot, steps, scenario)  # per scenario
                out.append(
                    FloorCell(
                        reference,
                        variant,
                        scenario,
                        starts,
                        np.asarray(fr.rmse_floor, np.float64),
                        np.asarray(fr.gap_rel, np.float64),
                        not reason,
                        reason,
                    )
                )
    return out


def oracle_cells(
    result: evaluation.SweepResult,
    robots: int,
    robot: RobotParams | None = None,
    steps: int = oracle.STEPS,
) -> list[OracleCell]:
    """The oracle plan (:func:`jaxtrack.oracle.oracle_plan`, nominal plant) for the first
    ``robots`` robots of every nominal (reference, variant) cell of the sweep."""
    robot = RobotParams() if robot is None else robot
    config = result.config
    if "nominal" not in config["scenarios"]:
        return []
    count = min(int(robots), int(config["robots"]))
    out = []
    for reference in config["references"]:
        for variant in config["variants"]:
            plan = oracle.oracle_plan(
                evaluation.reference_variant(reference, variant, robot),
                _offsets(config, reference, variant, count),
                robot,
                config["duration"],
                steps,
            )
            out.append(OracleCell(reference, variant, np.asarray(plan.rmse, np.float64)))
    return out


def floor_rows(result: evaluation.SweepResult, cells: Sequence[FloorCell]) -> list[dict]:
    """Per floor cell: the mean floor, the largest gap, and per controller its ratio of
    mean RMSE over the mean floor on the floor's robots (bootstrap interval, never below
    1) with how many robots beat the floor (a certified floor is beaten by none)."""
    by_cell = comparison.cells_by_key(result)
    rows = []
    for fc in cells:
        n = fc.rmse_floor.size
        row: dict[str, Any] = {
            "reference": fc.reference,
            "variant": fc.variant,
            "scenario": fc.scenario,
            "robots": n,
            "certified": fc.certified,
            "reason": fc.reason,
            "floor": comparison.summary(fc.rmse_floor),
            "gap_rel_max": float(np.max(fc.gap_rel)),
            "rmse": {},
            "ratio": {},
            "below_floor": {},
        }
        for c in result.config["controllers"]:
            rmse = comparison.per_robot(by_cell[(c, fc.reference, fc.variant, fc.scenario)])[:n]
            row["rmse"][c] = rmse
            row["below_floor"][c] = int(np.sum(rmse < fc.rmse_floor))
            if comparison.above_numerical_zero(rmse, fc.rmse_floor):
                row["ratio"][c] = comparison.bootstrap_ratio_of_means(rmse, fc.rmse_floor)
        rows.append(row)
    return rows


def floor_table(rows: Sequence[dict], controllers: Sequence[str]) -> str:
    """Markdown: per cell the mean floor, the largest duality gap, and each controller's
    ratio of mean RMSE over the mean floor [95 % bootstrap CI] with the robots below the
    floor."""
    if not rows:
        return ""
    n = rows[0]["robots"]
    lines = [
        f"### Certified RMSE floor (first {n} robots of each cell): ratio of mean RMSE to "
        "the mean floor [95 % paired bootstrap CI], robots below the floor in parentheses\n",
        "| Reference | Variant | Scenario | floor (mm) | largest gap | "
        + " | ".join(controllers)
        + " |",
        "|---" * (len(controllers) + 5) + "|",
    ]
    for r in rows:
        head = f"| {r['reference']} | {r['variant']} | {r['scenario']} | "
        if not r["certified"]:
            lines.append(
                head
                + f"no certified floor ({r['reason']}) | | "
                + " | ".join("" for _ in controllers)
                + " |"
            )
            continue
        texts = [f"{_text(r['ratio'].get(c))} ({r['below_floor'][c]})" for c in controllers]
        lines.append(
            head
            + f"{1000 * r['floor']['mean']:.2f} | {100 * r['gap_rel_max']:.3f} % | "
            + " | ".join(texts)
            + " |"
        )
    return "\n".join([*lines, ""])


def _ratio(statistic, numerator: np.ndarray, denominator: np.ndarray) -> dict | None:
    """``statistic(numerator, denominator)``, or None where either mean is numerical
    zero (:data:`jaxtrack.comparison.NUMERICAL_ZERO`)."""
    if not comparison.above_numerical_zero(numerator, denominator):
        return None
    return statistic(numerator, denominator)


def _text(entry: dict | None) -> str:
    return ZERO_TEXT if entry is None else comparison.interval_text(entry)


def scale_rows(
    result: evaluation.SweepResult,
    floors: Sequence[FloorCell],
    oracles: Sequence[OracleCell],
    pool: Sequence[str] | None = None,
) -> list[dict]:
    """Per nominal cell with an oracle plan and a certified floor: on the robots both
    cover, the mean RMSE of the floor, the oracle plan and every controller, each
    controller's ratio of mean RMSE over the floor (bootstrap), over the oracle plan and
    over the best fixed-gain baseline of ``pool`` (delta method; the best by mean RMSE on
    these robots)."""
    by_cell = comparison.cells_by_key(result)
    by_floor = {(f.reference, f.variant, f.scenario): f for f in floors if f.certified}
    controllers = list(result.config["controllers"])
    pool = controllers if pool is None else list(pool)
    rows = []
    for oc in oracles:
        fc = by_floor.get((oc.reference, oc.variant, "nominal"))
        if fc is None:
            continue
        n = min(oc.rmse.size, fc.rmse_floor.size)
        bound, plan = fc.rmse_floor[:n], oc.rmse[:n]
        rmse = {
            c: comparison.per_robot(by_cell[(c, oc.reference, oc.variant, "nominal")])[:n]
            for c in controllers
        }
        best = comparison.best_baseline(rmse, [c for c in pool if c in rmse])
        levels = {"floor": bound, "oracle plan": plan, **rmse}
        bootstrap, delta = comparison.bootstrap_ratio_of_means, comparison.ratio_of_means
        rows.append(
            {
                "reference": oc.reference,
                "variant": oc.variant,
                "robots": n,
                "best": best,
                "mean": {k: float(np.nanmean(v)) for k, v in levels.items()},
                "over_floor": {
                    k: _ratio(bootstrap, v, bound) for k, v in levels.items() if k != "floor"
                },
                "over_oracle": {c: _ratio(delta, rmse[c], plan) for c in controllers},
                "over_best": {  # the floor's ratio is at most 1: bootstrap
                    k: _ratio(bootstrap if k == "floor" else delta, v, rmse[best])
                    for k, v in levels.items()
                    if best is not None and k != best
                },
            }
        )
    return rows


def scale_table(rows: Sequence[dict]) -> str:
    """Markdown: per nominal cell, the floor, the oracle plan and every controller on one
    scale (mean RMSE in mm; ratios of mean RMSE with 95 % CIs)."""
    lines: list[str] = []
    for r in rows:
        lines += [
            f"### From the best fixed gains to the oracle plan to the floor: {r['reference']}, "
            f"{r['variant']} variant, nominal, first {r['robots']} robots\n",
            f"| Level | mean RMSE (mm) | / floor [bootstrap CI] | / oracle plan [CI] | "
            f"/ best fixed gains ({r['best']}) [CI] |",
            "|---|---|---|---|---|",
        ]
        order = sorted(r["mean"], key=r["mean"].get)
        for k in order:
            floor_text = "1" if k == "floor" else _text(r["over_floor"][k])
            oracle_text = (
                "1"
                if k == "oracle plan"
                else (_text(r["over_oracle"][k]) if k in r["over_oracle"] else "")
            )
            best_text = "1" if k == r["best"] else _text(r["over_best"][k])
            lines.append(
                f"| {k} | {1000 * r['mean'][k]:.2f} | {floor_text} | {oracle_text} | {best_text} |"
            )
        lines.append("")
    return "\n".join(lines)
