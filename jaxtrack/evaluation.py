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

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import batch, metrics
from jaxtrack import disturbances as dist
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.closed_loop import random_offsets, resolve_scenario
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.base import Controller
from jaxtrack.distributed import gather
from jaxtrack.references import (
    Reference,
    check_feasibility,
    feasible_variant,
    named_references,
    sample,
)
from jaxtrack.robot import RobotParams
from jaxtrack.sharding import CARRY_COPIES, MEMORY_BUDGET_GB, check_memory, unpad_robots
from jaxtrack.sweep_tables import (  # noqa: F401  (the sweep's tables, importable from here)
    OVERSHOOT_NOTE,
    PAPER_NAMES,
    PAPER_TABLE4,
    PAPER_TABLE5,
    PAPER_TABLE6,
    TABLE4_COLUMNS,
    TABLE5_COLUMNS,
    Cell,
    SweepResult,
    markdown_tables,
    strict_json,
    to_json,
)

#: Evaluation references: the paper's eq. 41 and 42, and the unseen ``rose`` (a stress
#: cell: no controller was trained or tuned on it; docs/EVALUATION.md, "Stress cells"), from
#: the registry :data:`jaxtrack.references.REFERENCES`.
REFERENCES: dict[str, Callable[[], Reference]] = named_references("paper", "stress")
#: The paper's references, the sweep's default.
PAPER_REFERENCES = tuple(named_references("paper"))
#: ``paper``: exact eq. 41-42 (infeasible); ``feasible``: time-scaled to 90 % of the limits.
VARIANTS = ("paper", "feasible")
#: Robots whose traces are kept per cell for the figures.
TRACE_ROBOTS = 4
#: Largest robot state (bytes, all robots of a batch) the sweep puts in one compiled batch.
BATCH_STATE_BYTES = 4 * 2**20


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
    cells: int,
    cell_bytes: int,
    max_memory_gb: float | None,
    cell_state_bytes: int = 0,
    devices: int = 1,
) -> list[int]:
    """Cells per compiled batch, all batches the same size (one compile): the largest
    divisor of ``cells`` whose batch fits the memory budget and keeps each device's part of
    the robots' states within :data:`BATCH_STATE_BYTES` (a scan whose carry outgrows the CPU
    caches runs slower per robot-step: measured for the adapting NNFZ, 2.9 KiB per robot).

    With several ``devices``, a size that is a multiple of the device count is preferred
    whenever one fits: the cells are consecutive blocks of the sharded robot axis, so each
    device then holds whole cells and the per-cell mean curves need no collective inside
    the scan (docs/EVALUATION.md, "How the sweep runs")."""
    limit = cells
    if max_memory_gb is not None:
        limit = min(limit, int(max_memory_gb * 2**30 // max(cell_bytes, 1)))
    if cell_state_bytes:
        limit = min(limit, devices * BATCH_STATE_BYTES // cell_state_bytes)
    fitting = [d for d in range(1, cells + 1) if cells % d == 0 and d <= max(limit, 1)]
    whole = [d for d in fitting if d % devices == 0]
    size = max(whole or fitting)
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


@dataclass(frozen=True)
class SweepOptions:
    """The keyword options of :func:`sweep`: the robot's parameters (default
    ``RobotParams()``), a ``progress`` callback given one line per compiled rollout
    (:func:`progress_line`) before it runs, a ``cells_done`` callback given ``(cells done,
    cells in the sweep)`` after it ran (for a progress bar over cells), and the memory
    budget ``max_memory_gb`` (``None``: no limit)."""

    robot: RobotParams | None = None
    progress: Callable[[str], None] | None = None
    cells_done: Callable[[int, int], None] | None = None
    max_memory_gb: float | None = MEMORY_BUDGET_GB


@dataclass(frozen=True)
class _Plan:
    """What every compiled rollout of one sweep shares."""

    robots: int
    duration: float
    steps: int
    seed: int
    robot: RobotParams
    supersets: dict
    output: batch.Streaming
    time_axis: np.ndarray


def sweep(
    controllers: Sequence[str] | dict[str, Controller],
    references: Sequence[str] = PAPER_REFERENCES,
    variants: Sequence[str] = VARIANTS,
    scenarios: Sequence[str] = dist.SCENARIOS,
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    **options: Any,
) -> SweepResult:
    """Run the sweep; ``controllers`` are registry names or ``{name: Controller}``;
    ``options`` are the fields of :class:`SweepOptions` (``robot``, ``progress``,
    ``cells_done``, ``max_memory_gb``).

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
    o = SweepOptions(**options)
    robot = RobotParams() if o.robot is None else o.robot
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
    config = metrics.MetricConfig(float(robot.ts), steps)
    output = batch.Streaming(config, min(TRACE_ROBOTS, robots))
    plan = _Plan(robots, duration, steps, seed, robot, supersets, output, time_axis)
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
                batch.estimate(
                    controller,
                    reference_variant(rname, variants[0], robot),
                    supersets[grid[0][2].name],
                    robot,
                    robots,
                    steps,
                    output,
                )
                for rname in references
            )
            check_memory(
                cell_bytes, o.max_memory_gb, f"one sweep cell of {robots} robots for {steps} steps"
            )
            state_bytes = cell_bytes // CARRY_COPIES
            plans[cname, change] = plan_batches(
                len(grid), cell_bytes, o.max_memory_gb, state_bytes, jax.device_count()
            )
    cells: list[Cell] = []
    total = sum(len(p) for p in plans.values())
    done = 0
    for cname, controller in controllers.items():
        for change, grid in grids.items():
            start = 0
            for size in plans[cname, change]:
                cells_batch = grid[start : start + size]
                start += size
                done += 1
                if o.progress:
                    o.progress(progress_line(done, total, cname, cells_batch, robots, steps))
                cells.extend(_run_cells(controller, cname, cells_batch, plan))
                if o.cells_done:
                    o.cells_done(len(cells), len(controllers) * sum(map(len, grids.values())))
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


def _run_cells(controller: Controller, cname: str, cells: list, plan: _Plan) -> list[Cell]:
    """One compiled streaming rollout for the ``cells`` (reference, variant, scenario) of
    one controller, split back into :class:`Cell` s."""
    robots, robot = plan.robots, plan.robot
    groups = len(cells)
    names = tuple(dict.fromkeys(r for r, _, _ in cells))
    curve = SwitchedCurve(tuple(REFERENCES[r]().curve for r in names))
    members = {}
    for rname, variant, _ in cells:
        if (rname, variant) not in members:
            own = reference_variant(rname, variant, robot)
            members[rname, variant] = (own, as_member(own, names.index(rname), curve, names))
    reference = _stack([members[r, v][1] for r, v, _ in cells])
    per_robot = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jnp.repeat(x, robots, axis=0), tree
    )
    scenario = per_robot(_stack([plan.supersets[s.name] for _, _, s in cells]))
    draws = [cell_draws(plan.seed, r, v, s.name, robots) for r, v, s in cells]
    n = groups * robots
    spec = batch.build_spec(
        controller,
        reference,
        batch.Request(
            duration=plan.duration,
            scenario=scenario,
            initial_offset=jnp.concatenate([d[0] for d in draws]),
            robots=n,
            robot=robot,
            robot_keys=jnp.concatenate([d[1] for d in draws]),
            axes=batch.Axes(reference="groups", scenario=True),
            groups=groups,
        ),
    )
    # Padded to a multiple of the device count; the runner leaves the padding out of the
    # curves and traces, and the metrics below keep the first n robots only.
    final, stream = batch.run_batch(spec, plan.output)
    # On several processes each holds its devices' robots: gather them to every process.
    per_robot_metrics, diverged, curves, traces = gather(
        (stream.metrics, final.diverged, stream.mean_curves, stream.traces)
    )
    per_robot_metrics, diverged = unpad_robots((per_robot_metrics, diverged), n)
    out = []
    time_axis = jnp.asarray(plan.time_axis)
    for g, (rname, variant, sc) in enumerate(cells):
        block = slice(g * robots, (g + 1) * robots)
        own = {**{k: v[block] for k, v in per_robot_metrics.items()}, "diverged": diverged[block]}
        summary = metrics.aggregate(own)
        path = np.asarray(_reference_path(members[rname, variant][0], time_axis))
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
