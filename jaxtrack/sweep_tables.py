"""The sweep's results and how they are shown: the :class:`Cell` and :class:`SweepResult`
of ``jaxtrack.evaluation.sweep``, Tables 4-6 as Markdown with the paper's numbers beside
ours (:func:`markdown_tables`) and the strict JSON of docs/EVALUATION.md (:func:`to_json`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jaxtrack import metrics
from jaxtrack.controllers import registry
from jaxtrack.references import Feasibility

#: The paper's numbers (Tables 4-6), for the tables printed beside ours.
PAPER_TABLE4 = {  # circle: RMSE, IAE, effort, max position error, max orientation, convergence
    "TD3": (0.072, 8.4, 28.7, 0.31, 0.18, 4.2),
    "NNFZ": (0.085, 10.2, 22.3, 0.35, 0.22, 5.1),
    "SMC": (0.061, 7.1, 42.8, 0.24, 0.15, 2.8),
    "LQR+RL": (0.059, 6.8, 38.8, 0.22, 0.13, 2.5),
    "Hybrid": (0.048, 5.6, 21.4, 0.19, 0.11, 2.3),
}
PAPER_TABLE5 = {  # figure-eight: RMSE, IAE, effort, max error, settling time, overshoot
    "TD3": (0.085, 12.3, 45.2, 0.42, 5.8, 12.3),
    "NNFZ": (0.092, 14.1, 38.7, 0.38, 6.2, 8.7),
    "SMC": (0.078, 11.8, 52.1, 0.35, 3.9, 15.4),
    "LQR+RL": (0.070, 10.5, 40.5, 0.32, 4.2, 11.5),
    "Hybrid": (0.063, 9.2, 36.4, 0.28, 3.1, 6.2),
}
PAPER_TABLE6 = {  # RMSE by scenario: TD3, NNFZ, SMC, LQR+RL
    "nominal": (0.085, 0.092, 0.078, 0.070),
    "force": (0.128, 0.115, 0.089, 0.080),
    "params": (0.142, 0.108, 0.095, 0.085),
    "noise": (0.098, 0.101, 0.083, 0.076),
    "combined": (0.156, 0.124, 0.102, 0.092),
}
#: Table 6's two hybrid columns by scenario: "Hybrid Improvement %" (over SMC) and
#: "Performance Degradation %" (over its nominal RMSE; none for the nominal row).
PAPER_TABLE6_HYBRID = {
    "nominal": (19.2, None),
    "force": (16.9, 17.5),
    "params": (14.7, 28.6),
    "noise": (16.9, 9.5),
    "combined": (16.7, 34.9),
}
TABLE4_COLUMNS = (
    "rmse",
    "iae",
    "effort",
    "max_position_error",
    "max_heading_error",
    "convergence_time",
)
TABLE5_COLUMNS = ("rmse", "iae", "effort", "max_position_error", "settling_time", "overshoot")
#: Our controller names -> the paper's row names (only those the paper has), from the one
#: registry of controller names.
PAPER_NAMES = registry.paper_names()


@dataclass
class Cell:
    """One (controller, reference, variant, scenario) cell of the sweep."""

    controller: str
    reference: str
    variant: str
    scenario: str
    metrics: dict
    mean_position_error: np.ndarray = field(repr=False)
    mean_heading_error: np.ndarray = field(repr=False)
    mean_effort_rate: np.ndarray = field(repr=False)
    traces: np.ndarray = field(repr=False)
    reference_path: np.ndarray = field(repr=False)
    #: ``{metric: (robots,)}`` plus ``diverged``: the per-robot values behind ``metrics``,
    #: robot ``i`` the same draw for every controller (paired comparisons).
    per_robot: dict = field(repr=False, default_factory=dict)


@dataclass
class SweepResult:
    cells: list[Cell]
    feasibility: dict[str, dict[str, Feasibility]]
    time: np.ndarray
    config: dict


def _fmt(entry: dict) -> str:
    mean, half = entry["mean"], entry["ci95"]
    if not math.isfinite(mean):
        return "n/a"
    text = f"{mean:.4g}" + (f" ± {half:.2g}" if math.isfinite(half) else "")
    return text


def _find(result: SweepResult, controller, reference, variant, scenario) -> Cell | None:
    for c in result.cells:
        if (c.controller, c.reference, c.variant, c.scenario) == (
            controller,
            reference,
            variant,
            scenario,
        ):
            return c
    return None


def _paper_cells(name: str, table: dict, columns: Sequence[str]) -> list[str]:
    paper = PAPER_NAMES.get(name)
    if paper not in table:
        return ["—"] * len(columns)
    return [f"{x:g}" for x in table[paper]]


#: Printed under the first table with an overshoot column (docs/EVALUATION.md, "Metrics").
OVERSHOOT_NOTE = (
    "Overshoot is the largest lateral excursion past the reference, in % of the robot's "
    "initial lateral error |e2(0)|: a robot that starts almost on the reference's line "
    "divides by nearly zero, so a few robots make the mean and its CI huge (thousands of %, "
    "above all in the paper variant, whose infeasible references the robots cannot follow)."
)


def markdown_tables(result: SweepResult, omit: Sequence[str] = ()) -> str:
    """Tables 4 and 5 (nominal scenario, one per variant; without the columns of
    ``omit``) and Table 6 (RMSE by scenario), mean ± 95 % CI over robots, with the paper's
    numbers beside ours; then the Lyapunov decrease fraction by scenario
    (docs/EVALUATION.md, "Lyapunov check")."""
    lines: list[str] = []
    explained = False  # the overshoot note, once
    controllers = result.config["controllers"]
    specs = [
        ("circle", "Table 4: circle (eq. 41)", TABLE4_COLUMNS, PAPER_TABLE4),
        ("figure_eight", "Table 5: figure-eight (eq. 42)", TABLE5_COLUMNS, PAPER_TABLE5),
    ]
    for rname, title, all_columns, paper in specs:
        if rname not in result.config["references"]:
            continue
        shown = [i for i, c in enumerate(all_columns) if c not in omit]
        columns = [all_columns[i] for i in shown]
        for variant in result.config["variants"]:
            scenario = (
                "nominal"
                if "nominal" in result.config["scenarios"]
                else result.config["scenarios"][0]
            )
            lines.append(f"### {title}, {variant} variant, {scenario} scenario\n")
            header = [metrics.METRICS[c] for c in columns]
            lines.append("| Controller | " + " | ".join(header) + " | diverged |")
            lines.append("|---" * (len(columns) + 2) + "|")
            for cname in controllers:
                cell = _find(result, cname, rname, variant, scenario)
                row = [_fmt(cell.metrics[c]) for c in columns]
                div = cell.metrics["diverged"]
                lines.append(
                    f"| {cname} | " + " | ".join(row) + f" | {div['count']}/{div['robots']} |"
                )
            for cname in PAPER_NAMES:
                if PAPER_NAMES[cname] in paper:
                    lines.append(
                        f"| paper {PAPER_NAMES[cname]} | "
                        + " | ".join(_paper_cells(cname, paper, all_columns)[i] for i in shown)
                        + " | |"
                    )
            lines.append("")
            if "overshoot" in columns and not explained:
                lines.append(OVERSHOOT_NOTE + "\n")
                explained = True
    for rname in result.config["references"]:
        for variant in result.config["variants"]:
            lines.append(f"### Table 6: RMSE (m) by scenario, {rname}, {variant} variant\n")
            lines.append(
                "| Scenario | " + " | ".join(controllers) + " | paper TD3 | paper NNFZ "
                "| paper SMC | paper LQR+RL |"
            )
            lines.append("|---" * (len(controllers) + 5) + "|")
            for scenario in result.config["scenarios"]:
                row = [
                    _fmt(_find(result, c, rname, variant, scenario).metrics["rmse"])
                    for c in controllers
                ]
                paper = (
                    [f"{x:g}" for x in PAPER_TABLE6[scenario]]
                    if rname == "figure_eight" and scenario in PAPER_TABLE6
                    else ["—"] * 4
                )
                lines.append(f"| {scenario} | " + " | ".join(row + paper) + " |")
            lines.append("")
    for rname in result.config["references"]:
        for variant in result.config["variants"]:
            lines.append(
                f"### Lyapunov check (eq. 33-36): fraction of samples outside the bound "
                f"after which V decreases, {rname}, {variant} variant\n"
            )
            lines.append("| Scenario | " + " | ".join(controllers) + " |")
            lines.append("|---" * (len(controllers) + 1) + "|")
            for scenario in result.config["scenarios"]:
                row = [
                    _fmt(_find(result, c, rname, variant, scenario).metrics["lyapunov_decrease"])
                    for c in controllers
                ]
                lines.append(f"| {scenario} | " + " | ".join(row) + " |")
            lines.append("")
    return "\n".join(lines)


def strict_json(x: Any) -> Any:
    """``x`` with every NaN and infinity (at any depth of dicts and lists) as ``None``,
    so that ``json.dumps`` writes strict JSON."""
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [strict_json(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _per_robot_json(cell: Cell) -> dict:
    """A cell's per-robot values as lists (float32 values are exact as JSON numbers)."""
    return {
        k: [bool(x) for x in v] if k == "diverged" else strict_json([float(x) for x in v])
        for k, v in cell.per_robot.items()
    }


def to_json(result: SweepResult, per_robot: bool = False) -> dict:
    """The sweep as plain JSON (schema in docs/EVALUATION.md); ``per_robot`` adds every
    robot's metrics to each cell."""
    cells = [
        {
            "controller": c.controller,
            "reference": c.reference,
            "variant": c.variant,
            "scenario": c.scenario,
            "metrics": {
                k: {kk: strict_json(vv) for kk, vv in v.items()}
                for k, v in c.metrics.items()
                if k != "diverged"
            },
            "diverged": c.metrics["diverged"],
            **({"per_robot": _per_robot_json(c)} if per_robot else {}),
        }
        for c in result.cells
    ]
    feas = {
        r: {
            v: {
                k: strict_json(getattr(f, k))
                for k in (
                    "peak_v",
                    "peak_w",
                    "peak_dv",
                    "peak_dw",
                    "min_v",
                    "feasible",
                    "max_time_scale",
                )
            }
            for v, f in per.items()
        }
        for r, per in result.feasibility.items()
    }
    return {
        "schema": "jaxtrack.sweep/1",
        "config": result.config,
        "feasibility": feas,
        "cells": cells,
        "paper": {"table4": PAPER_TABLE4, "table5": PAPER_TABLE5, "table6": PAPER_TABLE6},
    }
