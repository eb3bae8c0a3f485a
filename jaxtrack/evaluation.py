"""Evaluation sweeps: controllers x references (paper / feasible) x scenarios x robots.

docs/EVALUATION.md. Each (controller, reference) pair is one compiled streaming rollout
whose robot axis holds every (variant, scenario) cell as a block: the five scenarios run
through the union of their components with the absent ones at zero magnitude (the same as
switching them off, to float32 rounding), and the two variants differ only in the time
scale (a pytree leaf). The metrics accumulate inside the scan (``jaxtrack.metrics``);
only per-cell mean curves and a few traces come back. Every cell uses the same initial
offsets and disturbance draws for every controller (a paired comparison): the cell key
depends on (reference, variant, scenario) and the seed only. Stress scenarios whose true
plant differs statically (latency, actuator lag, mass factors) run in one compiled rollout
per distinct change.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import disturbances as dist
from jaxtrack import metrics
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.controllers import REGISTRY, registry
from jaxtrack.controllers.base import Controller
from jaxtrack.distributed import gather
from jaxtrack.references import (
    Feasibility,
    Reference,
    check_feasibility,
    circle,
    feasible_variant,
    figure_eight,
    rose,
    sample,
)
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import (
    CARRY_COPIES,
    MEMORY_BUDGET_GB,
    check_memory,
    memory_estimate,
    random_offsets,
    resolve_scenario,
    run_batch,
    shard_robots,
    unpad_robots,
)

#: Evaluation references: the paper's eq. 41 and 42, and the unseen ``rose`` (a stress
#: cell: no controller was trained or tuned on it; docs/EVALUATION.md, "Stress cells").
REFERENCES: dict[str, Callable[[], Reference]] = {
    "circle": circle,
    "figure_eight": figure_eight,
    "rose": rose,
}
#: The paper's references, the sweep's default.
PAPER_REFERENCES = ("circle", "figure_eight")
#: ``paper``: exact eq. 41-42 (infeasible); ``feasible``: time-scaled to 90 % of the limits.
VARIANTS = ("paper", "feasible")
#: Robots whose traces are kept per cell for the figures.
TRACE_ROBOTS = 4
#: Largest robot state (bytes, all robots of a batch) the sweep puts in one compiled batch.
BATCH_STATE_BYTES = 4 * 2**20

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
    #: ``{metric: (robots,)}`` plus ``diverged``: the per-robot values behind ``metrics``,
    #: robot ``i`` the same draw for every controller (paired comparisons).
    per_robot: dict = field(repr=False, default_factory=dict)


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
    """A key that depends on the cell, not on the controller (paired comparisons).

    A stress scenario (:data:`jaxtrack.disturbances.STRESS_SCENARIOS`) takes the nominal
    cell's key: it has no random component, so its robots are the nominal cell's (same
    offsets) and the difference between the two rows is the stress alone."""
    if scenario in dist.STRESS_SCENARIOS:
        scenario = "nominal"
    tag = zlib.crc32(f"{reference}/{variant}/{scenario}".encode())
    return jax.random.fold_in(jax.random.key(seed), tag)


def cell_draws(seed: int, reference: str, variant: str, scenario: str, robots: int):
    """The cell's initial offsets ``(robots, 3)`` and per-robot keys, split from
    :func:`cell_key` exactly as ``simulate(..., key=cell_key(...))`` splits its key."""
    k_offset, k_robots = jax.random.split(cell_key(seed, reference, variant, scenario))
    return random_offsets(k_offset, robots), jax.random.split(k_robots, robots)


def _stack(trees: list) -> object:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@jax.jit
def _reference_path(reference: Reference, time: jax.Array) -> jax.Array:
    """``(x_d, y_d)`` at every sample, ``(steps, 2)``."""
    ref = jax.vmap(sample, in_axes=(None, 0))(reference, time)
    return jnp.stack([ref.x, ref.y], -1)


@dataclass(frozen=True)
class SwitchedCurve:
    """A curve that is one of ``curves``, chosen by the ``branch`` leaf of its params
    (``lax.switch``): references with different curves then share one pytree structure and
    one compiled rollout. Each reference is sampled once per cell and step, so evaluating
    every branch under ``vmap`` costs little."""

    curves: tuple

    def __call__(self, p: dict, s: jax.Array) -> tuple[jax.Array, jax.Array]:
        branches = [
            lambda p, s, i=i, curve=curve: curve(p["parts"][i], s)
            for i, curve in enumerate(self.curves)
        ]
        return jax.lax.switch(p["branch"], branches, p, s)


def as_member(reference: Reference, branch: int, curve: SwitchedCurve, names) -> Reference:
    """``reference`` as branch ``branch`` of ``curve``: the same positions (and so the
    same samples), in the structure shared by every reference of ``names``."""
    parts = tuple(
        reference.params if i == branch else REFERENCES[name]().params
        for i, name in enumerate(names)
    )
    params = {"branch": jnp.int32(branch), "time_scale": reference.time_scale, "parts": parts}
    return Reference(params, curve, "+".join(names), None)


def plan_batches(
    cells: int, cell_bytes: int, max_memory_gb: float | None, cell_state_bytes: int = 0
) -> list[int]:
    """Cells per compiled batch, all batches the same size (one compile): the largest
    divisor of ``cells`` whose batch fits the memory budget and keeps the robots' states
    within :data:`BATCH_STATE_BYTES` (a scan whose carry outgrows the CPU caches runs
    slower per robot-step: measured for the adapting NNFZ, 2.9 KiB per robot)."""
    limit = cells
    if max_memory_gb is not None:
        limit = min(limit, int(max_memory_gb * 2**30 // max(cell_bytes, 1)))
    if cell_state_bytes:
        limit = min(limit, BATCH_STATE_BYTES // cell_state_bytes)
    size = max(d for d in range(1, cells + 1) if cells % d == 0 and d <= max(limit, 1))
    return [size] * (cells // size)


def progress_line(
    index: int, total: int, controller: str, batch: Sequence[tuple], robots: int, steps: int
) -> str:
    """``[index/total] controller: reference variant scenario, ... (cells x robots x steps)``
    for the ``index``-th of ``total`` compiled rollouts of a sweep (``batch`` holds its
    ``(reference, variant, scenario)`` cells)."""
    groups: dict[str, list[str]] = {}
    for reference, variant, scenario in batch:
        groups.setdefault(f"{reference} {variant}", []).append(scenario.name)
    named = "; ".join(f"{k}: {', '.join(v)}" for k, v in groups.items())
    return (
        f"[{index}/{total}] {controller}: {named} ({len(batch)} cells x {robots} robots x "
        f"{steps} steps)"
    )


def sweep(
    controllers: Sequence[str] | dict[str, Controller],
    references: Sequence[str] = PAPER_REFERENCES,
    variants: Sequence[str] = VARIANTS,
    scenarios: Sequence[str] = dist.SCENARIOS,
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    robot: RobotParams | None = None,
    progress: Callable[[str], None] | None = None,
    max_memory_gb: float | None = MEMORY_BUDGET_GB,
) -> SweepResult:
    """Run the sweep; ``controllers`` are registry names or ``{name: Controller}``.

    Per controller and reference, the cells of every variant and scenario run as ONE
    compiled streaming rollout (docs/EVALUATION.md, "How the sweep runs"): the cells
    are consecutive blocks of the robot axis (variants through the reference's time scale,
    scenarios through their zero-magnitude superset), the metrics accumulate in the scan
    carry, and only the per-cell mean curves and :data:`TRACE_ROBOTS` traces come back.
    A batch whose estimated memory exceeds ``max_memory_gb`` GiB is split; a single cell
    above it is refused with one sentence. The stress scenarios
    (:data:`jaxtrack.disturbances.STRESS_SCENARIOS`) change the true plant statically:
    each distinct change runs as its own compiled rollout, with the same controllers
    (docs/EVALUATION.md, "Stress cells")."""
    robot = RobotParams() if robot is None else robot
    if not isinstance(controllers, dict):
        validate_names("controllers", controllers, tuple(REGISTRY))
        controllers = {name: REGISTRY[name]() for name in controllers}
    validate_names("references", references, tuple(REFERENCES))
    validate_names("variants", variants, VARIANTS)
    validate_names("scenarios", scenarios, dist.ALL_SCENARIOS)
    robots = positive_int(robots, "robots")
    duration = positive_seconds(duration, "duration")
    steps = int(round(duration / robot.ts))
    if steps < 1:
        raise ValueError(f"duration {duration} s is shorter than one sample ({robot.ts} s).")
    chosen = [dist.scenario(s) for s in scenarios]
    template = dist.union_flags(chosen)
    supersets = {s.name: resolve_scenario(dist.as_superset(s, template), "dynamic") for s in chosen}
    feasibility = {
        r: {v: check_feasibility(reference_variant(r, v, robot), robot) for v in variants}
        for r in references
    }
    time_axis = np.arange(steps, dtype=np.float32) * np.float32(robot.ts)
    trace = min(TRACE_ROBOTS, robots)
    config = metrics.MetricConfig(float(robot.ts), steps)
    # Scenarios that change the true plant statically (the stress cells' latency, lag and
    # mass factors) cannot share a compiled rollout: one grid, and one program, per change.
    grids: dict[tuple, list] = {}
    for r in references:
        for v in variants:
            for s in chosen:
                grids.setdefault(s.plant_change, []).append((r, v, s))
    plans = {}
    for cname, controller in controllers.items():
        for change, grid in grids.items():
            cell_bytes = max(
                memory_estimate(
                    controller,
                    reference_variant(rname, variants[0], robot),
                    supersets[grid[0][2].name],
                    robot,
                    robots,
                    steps,
                    "stream",
                    trace=trace,
                )
                for rname in references
            )
            check_memory(
                cell_bytes, max_memory_gb, f"one sweep cell of {robots} robots for {steps} steps"
            )
            state_bytes = cell_bytes // CARRY_COPIES
            plans[cname, change] = plan_batches(len(grid), cell_bytes, max_memory_gb, state_bytes)
    cells: list[Cell] = []
    total = sum(len(p) for p in plans.values())
    done = 0
    for cname, controller in controllers.items():
        for change, grid in grids.items():
            start = 0
            for size in plans[cname, change]:
                batch = grid[start : start + size]
                start += size
                done += 1
                if progress:
                    progress(progress_line(done, total, cname, batch, robots, steps))
                cells.extend(
                    _run_cells(
                        controller,
                        cname,
                        batch,
                        robots,
                        steps,
                        seed,
                        robot,
                        supersets,
                        trace,
                        config,
                        time_axis,
                    )
                )
    result_config = {
        "controllers": list(controllers),
        "references": list(references),
        "variants": list(variants),
        "scenarios": list(scenarios),
        "robots": robots,
        "duration": duration,
        "seed": seed,
        "plant": "dynamic",
    }
    return SweepResult(cells, feasibility, time_axis, result_config)


def _run_cells(
    controller, cname, batch, robots, steps, seed, robot, supersets, trace, config, time_axis
) -> list[Cell]:
    """One compiled streaming rollout for the cells ``batch`` (reference, variant,
    scenario) of one controller, split back into :class:`Cell` s."""
    groups = len(batch)
    names = tuple(dict.fromkeys(r for r, _, _ in batch))
    curve = SwitchedCurve(tuple(REFERENCES[r]().curve for r in names))
    members = {}
    for rname, variant, _ in batch:
        if (rname, variant) not in members:
            own = reference_variant(rname, variant, robot)
            members[rname, variant] = (own, as_member(own, names.index(rname), curve, names))
    reference = _stack([members[r, v][1] for r, v, _ in batch])
    per_robot = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jnp.repeat(x, robots, axis=0), tree
    )
    scenario = per_robot(_stack([supersets[s.name] for _, _, s in batch]))
    draws = [cell_draws(seed, r, v, s.name, robots) for r, v, s in batch]
    offsets = jnp.concatenate([d[0] for d in draws])
    keys = jnp.concatenate([d[1] for d in draws])
    n = groups * robots
    # Padded to a multiple of the device count; run_batch leaves the padding out of the
    # curves and traces, and the metrics below keep the first n robots only.
    offsets, keys, scenario = shard_robots((offsets, keys, scenario), n)
    final, stream = run_batch(
        controller,
        reference,
        scenario,
        robot,
        offsets,
        keys,
        steps=steps,
        plant="dynamic",
        output="stream",
        batched=(False, "groups", True, False),
        groups=groups,
        trace=trace,
        metric_config=config,
        robots=n,
    )
    # On several processes each holds its devices' robots: gather them to every process.
    per_robot_metrics, diverged, curves, traces = gather(
        (stream.metrics, final.diverged, stream.mean_curves, stream.traces)
    )
    per_robot_metrics, diverged = unpad_robots((per_robot_metrics, diverged), n)
    out = []
    for g, (rname, variant, sc) in enumerate(batch):
        block = slice(g * robots, (g + 1) * robots)
        own = {**{k: v[block] for k, v in per_robot_metrics.items()}, "diverged": diverged[block]}
        summary = metrics.aggregate(own)
        path = np.asarray(_reference_path(members[rname, variant][0], jnp.asarray(time_axis)))
        out.append(
            Cell(
                cname,
                rname,
                variant,
                sc.name,
                summary,
                curves[g, :, 0],
                curves[g, :, 1],
                curves[g, :, 2],
                traces[g],
                path,
                own,
            )
        )
    return out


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


#: Printed under the first table with an overshoot column (docs/EVALUATION.md, "Metrics").
OVERSHOOT_NOTE = (
    "Overshoot is the largest lateral excursion past the reference, in % of the robot's "
    "initial lateral error |e2(0)|: a robot that starts almost on the reference's line "
    "divides by nearly zero, so a few robots make the mean and its CI huge (thousands of %, "
    "above all in the paper variant, whose infeasible references the robots cannot follow)."
)


def markdown_tables(result: SweepResult) -> str:
    """Tables 4 and 5 (nominal scenario, one per variant) and Table 6 (RMSE by scenario),
    mean ± 95 % CI over robots, with the paper's numbers beside ours; then the Lyapunov
    decrease fraction by scenario (docs/EVALUATION.md, "Lyapunov check")."""
    lines: list[str] = []
    explained = False  # the overshoot note, once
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
