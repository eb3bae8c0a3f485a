"""Evaluation sweeps: controllers x references (paper / feasible) x scenarios x robots.

docs/EVALUATION.md. Per controller, every cell runs through one compiled streaming rollout
(:func:`jaxtrack.batch.run_segments`): each scenario is a static segment of the scan with
only its own disturbance components switched on and its own true plant (the stress cells'
latency, lag and mass factors included), and within a segment the (reference, variant)
cells are consecutive blocks of the robot axis (the references through one
:class:`SwitchedCurve`, the variants through the time scale, a pytree leaf). The metrics
accumulate inside the scan (``jaxtrack.metrics``); only per-cell mean curves and a few
traces come back. Every cell uses the same initial offsets and disturbance draws for every
controller (a paired comparison), and every scenario of a (reference, variant) runs the same
robots (common random numbers): the cell key depends on the reference, the variant and the
seed only (:func:`cell_key`).
"""

from __future__ import annotations

import functools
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
    PAPER_TABLE6_HYBRID,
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


def cell_key(seed: int, reference: str, variant: str) -> jax.Array:
    """A key that depends on the reference and variant, not on the controller (paired
    comparisons) nor on the scenario (common random numbers).

    Every scenario of a (reference, variant) runs the same robots: the same start offsets
    and per-robot keys, from which :func:`jaxtrack.disturbances.draw` splits each
    component's draws (impulses, mass and inertia, noise) alike in every scenario that has
    it. So the force cell's impulses are the combined cell's, and the difference between
    two rows of a scenario table is the scenario's effect, not another draw of robots. The
    tag is the one the nominal cell had when each scenario drew its own robots, so the
    nominal and stress cells kept theirs."""
    tag = zlib.crc32(f"{reference}/{variant}/nominal".encode())
    return jax.random.fold_in(jax.random.key(seed), tag)


def cell_draws(seed: int, reference: str, variant: str, robots: int):
    """The initial offsets ``(robots, 3)`` and per-robot keys of every scenario's cell of
    (``reference``, ``variant``), split from :func:`cell_key` exactly as
    ``simulate(..., key=cell_key(...))`` splits its key."""
    k_offset, k_robots = jax.random.split(cell_key(seed, reference, variant))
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
    """Units per compiled batch, all batches the same size (one compile): the largest
    divisor of ``cells`` whose batch fits the memory budget (``cell_bytes`` per unit) and
    keeps each device's part of the robots' states within :data:`BATCH_STATE_BYTES`
    (``cell_state_bytes`` per unit; a loop whose state outgrows the CPU caches runs slower
    per robot-step: measured for the adapting NNFZ, 2.9 KiB per robot). The sweep's units
    are (reference, variant) pairs, each with one cell in every scenario's segment.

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
    cells in the sweep)`` after it ran (for a progress bar over cells), the memory
    budget ``max_memory_gb`` (``None``: no limit), and the ``transient`` (s) after which
    the steady-state RMSE is taken."""

    robot: RobotParams | None = None
    progress: Callable[[str], None] | None = None
    cells_done: Callable[[int, int], None] | None = None
    max_memory_gb: float | None = MEMORY_BUDGET_GB
    transient: float = metrics.TRANSIENT


@dataclass(frozen=True)
class _Plan:
    """What every compiled rollout of one sweep shares: the scenarios with their own
    switches, and every (reference, variant) as itself and as a member of one
    :class:`SwitchedCurve` over all the sweep's references (so batches of the same shape
    share one program). The time axis and each pair's path ``(steps, 2)`` for the cells'
    figures are computed on first use, so a request the memory check refuses allocates
    neither."""

    robots: int
    duration: float
    steps: int
    seed: int
    robot: RobotParams
    scenarios: dict
    members: dict
    output: batch.Streaming

    @functools.cached_property
    def time_axis(self) -> np.ndarray:
        """The sample times ``(steps,)`` in seconds."""
        return np.arange(self.steps, dtype=np.float32) * np.float32(self.robot.ts)

    @functools.cached_property
    def paths(self) -> dict:
        """Each (reference, variant) pair's path ``(steps, 2)`` in metres."""
        times = jnp.asarray(self.time_axis)
        return {
            pair: np.asarray(_reference_path(exact, times))
            for pair, (exact, _) in self.members.items()
        }


def make_plan(
    references: Sequence[str],
    variants: Sequence[str],
    scenarios: Sequence[dist.Scenario],
    robots: int,
    duration: float,
    seed: int,
    robot: RobotParams,
    transient: float = metrics.TRANSIENT,
) -> _Plan:
    """What every compiled rollout of a sweep of these cells shares (checked arguments;
    the steady-state RMSE from ``transient`` seconds on)."""
    steps = int(round(duration / robot.ts))
    names = tuple(references)
    curve = SwitchedCurve(tuple(REFERENCES[r]().curve for r in names))
    members = {}
    for r in references:
        for v in variants:
            exact = reference_variant(r, v, robot)
            members[r, v] = (exact, as_member(exact, names.index(r), curve, names))
    config = metrics.MetricConfig(float(robot.ts), steps, transient=float(transient))
    return _Plan(
        robots,
        duration,
        steps,
        seed,
        robot,
        {s.name: resolve_scenario(s, "dynamic") for s in scenarios},
        members,
        batch.Streaming(config, min(TRACE_ROBOTS, robots)),
    )


def _batches(
    pairs: list, scenarios: list, cell_bytes: int, budget: float | None
) -> list[list[tuple]]:
    """The sweep's compiled rollouts for one controller, each a list of ``(reference,
    variant, scenario)`` cells: blocks of ``(reference, variant)`` pairs with every
    scenario (:func:`plan_batches` over the pairs; the state limit is per segment, as each
    scenario's segment is its own loop over its robots), or single cells where one pair
    with every scenario exceeds the memory budget."""
    fits = budget is None or len(scenarios) * cell_bytes <= budget * 2**30
    if not fits:
        return [[(r, v, s)] for r, v in pairs for s in scenarios]
    sizes = plan_batches(
        len(pairs),
        len(scenarios) * cell_bytes,
        budget,
        cell_bytes // CARRY_COPIES,
        jax.device_count(),
    )
    out, start = [], 0
    for size in sizes:
        out.append([(r, v, s) for s in scenarios for r, v in pairs[start : start + size]])
        start += size
    return out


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

    Per controller, the cells run as ONE compiled streaming rollout (docs/EVALUATION.md,
    "How the sweep runs"): each scenario is a static segment of the scan (its own
    switches and its own true plant, so the stress cells' latency, lag and mass changes
    join the same program), and within a segment the (reference, variant) cells are
    consecutive blocks of the robot axis (the references through one switched curve, the
    variants through its time scale). The metrics accumulate in the scan carry, and only
    the per-cell mean curves and :data:`TRACE_ROBOTS` traces come back. Where the memory
    budget ``max_memory_gb`` GiB or the per-segment state limit (:func:`plan_batches`)
    asks for it, the (reference, variant) pairs are split over several rollouts of one
    shape (one compile); a single cell above the budget is refused with one sentence."""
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
    transient = positive_seconds(o.transient, "transient")  # beyond the end: the last sample
    plan = make_plan(references, variants, chosen, robots, duration, seed, robot, transient)
    feasibility = {
        r: {v: check_feasibility(plan.members[r, v][0], robot) for v in variants}
        for r in references
    }
    pairs = [(r, v) for r in references for v in variants]
    plans = {}
    for cname, controller in controllers.items():
        cell_bytes = max(
            batch.estimate(
                controller, plan.members[r, variants[0]][1], sc, robot, robots, steps, plan.output
            )
            for r in references
            for sc in plan.scenarios.values()
        )
        check_memory(
            cell_bytes, o.max_memory_gb, f"one sweep cell of {robots} robots for {steps} steps"
        )
        plans[cname] = _batches(pairs, chosen, cell_bytes, o.max_memory_gb)
    done: dict[tuple, Cell] = {}
    total = sum(len(p) for p in plans.values())
    everything = len(controllers) * len(pairs) * len(chosen)
    index = 0
    for cname, controller in controllers.items():
        for cells_batch in plans[cname]:
            index += 1
            if o.progress:
                o.progress(progress_line(index, total, cname, cells_batch, robots, steps))
            for cell in _run_cells(controller, cname, cells_batch, plan):
                done[cname, cell.reference, cell.variant, cell.scenario] = cell
            if o.cells_done:
                o.cells_done(len(done), everything)
    # The cells in the order of every sweep so far: per controller, the scenarios that share
    # the nominal plant first, then each change of the true plant, each over (reference,
    # variant, scenario).
    changes = list(dict.fromkeys(s.plant_change for s in chosen))
    cells = [
        done[cname, r, v, s.name]
        for cname in controllers
        for change in changes
        for r, v in pairs
        for s in chosen
        if s.plant_change == change
    ]
    result_config = {
        "controllers": list(controllers),
        "references": list(references),
        "variants": list(variants),
        "scenarios": list(scenarios),
        "robots": robots,
        "duration": duration,
        "seed": seed,
        "plant": "dynamic",
        "transient": transient,
    }
    return SweepResult(cells, feasibility, plan.time_axis, result_config)


def segment_specs(
    controller: Controller, cells: list, plan: _Plan
) -> tuple[list[list[tuple]], tuple[batch.BatchSpec, ...]]:
    """The ``cells`` (reference, variant, scenario) of one compiled rollout as segments,
    one per scenario, and their :class:`~jaxtrack.batch.BatchSpec` s: a segment's cells
    are consecutive blocks of its robot axis, with the cells' own draws
    (:func:`cell_draws`)."""
    robots, robot = plan.robots, plan.robot
    by_scenario: dict[str, list] = {}
    for cell in cells:
        by_scenario.setdefault(cell[2].name, []).append(cell)
    specs = []
    for name, group in by_scenario.items():
        draws = [cell_draws(plan.seed, r, v, robots) for r, v, _ in group]
        specs.append(
            batch.build_spec(
                controller,
                _stack([plan.members[r, v][1] for r, v, _ in group]),
                batch.Request(
                    duration=plan.duration,
                    scenario=plan.scenarios[name],
                    initial_offset=jnp.concatenate([d[0] for d in draws]),
                    robots=len(group) * robots,
                    robot=robot,
                    robot_keys=jnp.concatenate([d[1] for d in draws]),
                    axes=batch.Axes(reference="groups"),
                    groups=len(group),
                ),
            )
        )
    return list(by_scenario.values()), tuple(specs)


def _run_cells(controller: Controller, cname: str, cells: list, plan: _Plan) -> list[Cell]:
    """One compiled streaming rollout for the ``cells`` (reference, variant, scenario) of
    one controller (:func:`jaxtrack.batch.run_segments`: a segment per scenario, the
    cells of a scenario as blocks of its robot axis), split back into :class:`Cell` s."""
    segments, specs = segment_specs(controller, cells, plan)
    # Each segment is padded to a multiple of the device count; the runner leaves the
    # padding out of the curves and traces, and the metrics below keep the real robots.
    results = batch.run_segments(specs, plan.output, same_reference=True)
    # On several processes each holds its devices' robots: gather them to every process.
    gathered = gather(
        [
            (stream.metrics, final.diverged, stream.mean_curves, stream.traces)
            for final, stream in results
        ]
    )
    out = []
    robots = plan.robots
    for group, spec, (per_robot_metrics, diverged, curves, traces) in zip(
        segments, specs, gathered, strict=True
    ):
        per_robot_metrics, diverged = unpad_robots((per_robot_metrics, diverged), spec.robots)
        for g, (rname, variant, sc) in enumerate(group):
            block = slice(g * robots, (g + 1) * robots)
            own = {
                **{k: v[block] for k, v in per_robot_metrics.items()},
                "diverged": diverged[block],
            }
            out.append(
                Cell(
                    cname,
                    rname,
                    variant,
                    sc.name,
                    metrics.aggregate(own),
                    curves[g, :, 0],
                    curves[g, :, 1],
                    curves[g, :, 2],
                    traces[g],
                    plan.paths[rname, variant],
                    own,
                )
            )
    return out
