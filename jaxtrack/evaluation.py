"""Evaluation sweeps: controllers x references (paper / feasible) x scenarios x robots.

SPEC §9-§10. Each (controller, reference) pair is compiled once: the five scenarios run
through the same compiled rollout with the union of their components switched on and
the absent ones at zero magnitude (the same as switching them off, to float32 rounding), and the two
variants differ only in the time scale (a pytree leaf). Every cell uses the same initial
offsets and disturbance draws for every controller (a paired comparison): the cell key
depends on (reference, variant, scenario) and the seed only.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import disturbances as dist
from jaxtrack import metrics
from jaxtrack.controllers import REGISTRY, registry
from jaxtrack.controllers.base import Controller
from jaxtrack.references import (
    Feasibility,
    Reference,
    check_feasibility,
    circle,
    feasible_variant,
    figure_eight,
)
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import simulate

#: Evaluation references: the paper's eq. 41 and 42.
REFERENCES: dict[str, Callable[[], Reference]] = {"circle": circle, "figure_eight": figure_eight}
#: ``paper``: exact eq. 41-42 (infeasible); ``feasible``: time-scaled to 90 % of the limits.
VARIANTS = ("paper", "feasible")
#: Robots whose traces are kept per cell for the figures.
TRACE_ROBOTS = 4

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


@dataclass
class SweepResult:
    cells: list[Cell]
    feasibility: dict[str, dict[str, Feasibility]]
    time: np.ndarray
    config: dict


def validate_names(kind: str, names: Sequence[str], allowed: Sequence[str]) -> None:
    """One sentence for an unknown or empty selection."""
    if not names:
        raise ValueError(f"no {kind} selected; choose from {', '.join(allowed)}.")
    for name in names:
        if name not in allowed:
            raise ValueError(f"unknown {kind[:-1]} {name!r}; choose from {', '.join(allowed)}.")


def reference_variant(name: str, variant: str, robot: RobotParams) -> Reference:
    """The paper's reference ``name`` exactly (``paper``) or time-scaled (``feasible``)."""
    base = REFERENCES[name]()
    return base if variant == "paper" else feasible_variant(base, robot)


def cell_key(seed: int, reference: str, variant: str, scenario: str) -> jax.Array:
    """A key that depends on the cell, not on the controller (paired comparisons)."""
    tag = zlib.crc32(f"{reference}/{variant}/{scenario}".encode())
    return jax.random.fold_in(jax.random.key(seed), tag)


def sweep(
    controllers: Sequence[str] | dict[str, Controller],
    references: Sequence[str] = tuple(REFERENCES),
    variants: Sequence[str] = VARIANTS,
    scenarios: Sequence[str] = dist.SCENARIOS,
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    robot: RobotParams | None = None,
    progress: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run the sweep; ``controllers`` are registry names or ``{name: Controller}``."""
    robot = RobotParams() if robot is None else robot
    if not isinstance(controllers, dict):
        validate_names("controllers", controllers, tuple(REGISTRY))
        controllers = {name: REGISTRY[name]() for name in controllers}
    validate_names("references", references, tuple(REFERENCES))
    validate_names("variants", variants, VARIANTS)
    validate_names("scenarios", scenarios, dist.SCENARIOS)
    if not isinstance(robots, int) or robots < 1:
        raise ValueError(f"robots must be a positive integer, got {robots!r}.")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}.")
    chosen = [dist.scenario(s) for s in scenarios]
    template = dist.union_flags(chosen)
    feasibility = {
        r: {v: check_feasibility(reference_variant(r, v, robot), robot) for v in variants}
        for r in references
    }
    cells: list[Cell] = []
    time_axis = None
    for cname, controller in controllers.items():
        for rname in references:
            for variant in variants:
                reference = reference_variant(rname, variant, robot)
                for sc in chosen:
                    if progress:
                        progress(f"{cname} / {rname} ({variant}) / {sc.name}")
                    rollout = simulate(
                        controller,
                        reference,
                        duration=duration,
                        plant="dynamic",
                        scenario=dist.as_superset(sc, template),
                        robots=robots,
                        key=cell_key(seed, rname, variant, sc.name),
                        robot=robot,
                    )
                    cells.append(_cell(cname, rname, variant, sc.name, rollout))
                    time_axis = np.asarray(rollout.time)
    config = {
        "controllers": list(controllers),
        "references": list(references),
        "variants": list(variants),
        "scenarios": list(scenarios),
        "robots": robots,
        "duration": duration,
        "seed": seed,
        "plant": "dynamic",
    }
    return SweepResult(cells, feasibility, time_axis, config)


@jax.jit
def _mean_curves(position_error, error, command, diverged):
    """Means over the robots that did not diverge, per time step."""
    keep = ~diverged[:, None]
    count = jnp.maximum(jnp.sum(keep), 1)

    def mean(x):
        return jnp.sum(jnp.where(keep, x, 0.0), 0) / count

    return (
        mean(position_error),
        mean(jnp.abs(error[..., 2])),
        mean(command[..., 0] ** 2 + command[..., 1] ** 2),
    )


def _cell(controller, reference, variant, scenario, rollout) -> Cell:
    summary = metrics.aggregate(metrics.summarize(rollout))
    pe, he, eff = (
        np.asarray(x)
        for x in _mean_curves(
            rollout.position_error, rollout.error, rollout.command, rollout.diverged
        )
    )
    return Cell(
        controller,
        reference,
        variant,
        scenario,
        summary,
        pe,
        he,
        eff,
        np.asarray(rollout.pose[:TRACE_ROBOTS, :, :2]),
        np.asarray(rollout.reference[0, :, :2]),
    )


# --------------------------------------------------------------------------------------
# Tables and JSON
# --------------------------------------------------------------------------------------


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


def markdown_tables(result: SweepResult) -> str:
    """Tables 4 and 5 (nominal scenario, one per variant) and Table 6 (RMSE by scenario),
    mean ± 95 % CI over robots, with the paper's numbers beside ours."""
    lines: list[str] = []
    controllers = result.config["controllers"]
    specs = [
        ("circle", "Table 4: circle (eq. 41)", TABLE4_COLUMNS, PAPER_TABLE4),
        ("figure_eight", "Table 5: figure-eight (eq. 42)", TABLE5_COLUMNS, PAPER_TABLE5),
    ]
    for rname, title, columns, paper in specs:
        if rname not in result.config["references"]:
            continue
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
                        + " | ".join(_paper_cells(cname, paper, columns))
                        + " | |"
                    )
            lines.append("")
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
                    if rname == "figure_eight"
                    else ["—"] * 4
                )
                lines.append(f"| {scenario} | " + " | ".join(row + paper) + " |")
            lines.append("")
    return "\n".join(lines)


def to_json(result: SweepResult) -> dict:
    """The sweep as plain JSON (schema in docs/EVALUATION.md)."""

    def clean(x):
        return None if isinstance(x, float) and not math.isfinite(x) else x

    cells = [
        {
            "controller": c.controller,
            "reference": c.reference,
            "variant": c.variant,
            "scenario": c.scenario,
            "metrics": {
                k: {kk: clean(vv) for kk, vv in v.items()}
                for k, v in c.metrics.items()
                if k != "diverged"
            },
            "diverged": c.metrics["diverged"],
        }
        for c in result.cells
    ]
    feas = {
        r: {
            v: {
                k: clean(getattr(f, k))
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
