"""Closed-loop simulation, the public entry points: :func:`simulate` (the record or the
final states) and :func:`evaluate_metrics` (the streaming metrics).

Both build one :class:`~jaxtrack.batch.BatchSpec` (:func:`jaxtrack.batch.build_spec`) and
call the one runner (:func:`jaxtrack.batch.run`): a ``lax.scan`` over time of the
``vmap``-ed per-robot step of :mod:`jaxtrack.closed_loop` (docs/DESIGN.md, "The hierarchy
and the environment"; docs/DESIGN.md, "The batch spec and the runner").

What a run keeps (docs/EVALUATION.md, "Memory"): everything per step (a :class:`Rollout`:
60 bytes per robot-step, checked against a memory budget, :mod:`jaxtrack.sharding`), the
final states only, or the streaming metrics of ``jaxtrack.metrics`` accumulated in the
scan carry.

The names of the simulation core stay importable from here (``rollout.RobotState``,
``control_step``, ``init_robot``, ``random_offsets``, ``initial_pose``,
``resolve_scenario``, ``Rollout``, ``shard_robots``, ``unpad_robots``, ...): they live in
:mod:`jaxtrack.closed_loop`, :mod:`jaxtrack.records` and :mod:`jaxtrack.sharding`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from jaxtrack import batch
from jaxtrack import metrics as metrics_lib
from jaxtrack.closed_loop import (  # noqa: F401  (the simulation core's names, re-exported)
    HEADING_OFFSET,
    OFFSET_RADIUS,
    PLANTS,
    RobotState,
    control_step,
    init_robot,
    initial_pose,
    random_offsets,
    resolve_scenario,
)
from jaxtrack.controllers.base import Controller
from jaxtrack.records import Rollout, Step, Stream  # noqa: F401
from jaxtrack.references import Reference
from jaxtrack.robot import RobotParams
from jaxtrack.sharding import (  # noqa: F401
    CARRY_COPIES,
    MEMORY_BUDGET_GB,
    RECORD_BYTES_PER_ROBOT_STEP,
    padded_robots,
    shard_robots,
    unpad_robots,
)

Array = jax.Array


@dataclass(frozen=True)
class SimOptions:
    """The keyword options of :func:`simulate` beyond its eight arguments.

    ``robot``: the robot's parameters (default ``RobotParams()``). ``record``: every step
    (a :class:`Rollout`) or only the final per-robot :class:`RobotState`.
    ``batched_controller``/``batched_reference``/``batched_scenario``: the leaves carry a
    leading robot axis (a gain search, a training family). ``robot_keys`` (shape
    ``(robots,)``) overrides the per-robot keys split from ``key`` (to pair runs across a
    grid). ``max_memory_gb``: the memory budget (``None``: no limit)."""

    robot: RobotParams | None = None
    record: bool = True
    batched_controller: bool = False
    batched_reference: bool = False
    batched_scenario: bool = False
    robot_keys: Array | None = None
    max_memory_gb: float | None = MEMORY_BUDGET_GB


@dataclass(frozen=True)
class MetricOptions:
    """The keyword options of :func:`evaluate_metrics`: those of :class:`SimOptions`
    (but ``record``), and ``metrics`` (names of ``jaxtrack.metrics.METRICS``; default
    all), ``threshold`` and ``transient`` of the metrics."""

    robot: RobotParams | None = None
    batched_controller: bool = False
    batched_reference: bool = False
    batched_scenario: bool = False
    robot_keys: Array | None = None
    max_memory_gb: float | None = MEMORY_BUDGET_GB
    metrics: Any = None
    threshold: float = metrics_lib.THRESHOLD
    transient: float = metrics_lib.TRANSIENT


def _spec(controller, reference, duration, plant, scenario, initial_offset, robots, key, o):
    return batch.build_spec(
        controller,
        reference,
        batch.Request(
            duration=duration,
            plant=plant,
            scenario=scenario,
            initial_offset=initial_offset,
            robots=robots,
            key=key,
            robot=o.robot,
            robot_keys=o.robot_keys,
            axes=batch.Axes(o.batched_controller, o.batched_reference, o.batched_scenario),
        ),
    )


def simulate(
    controller: Controller,
    reference: Reference,
    duration: float = 60.0,
    plant: str = "dynamic",
    scenario: Any = "nominal",
    initial_offset: Any = None,
    robots: int = 1,
    key: Array | int | None = None,
    **options: Any,
) -> Rollout | RobotState:
    """Simulate ``robots`` robots tracking ``reference`` with ``controller``.

    ``initial_offset`` is the start pose minus the reference's start pose in the world
    frame: ``(dx, dy, dtheta)`` for every robot, an array ``(robots, 3)``, or ``None`` for
    the evaluation's random draws (disc of 0.3 m, +-0.3 rad) from ``key`` (a JAX key or an
    integer seed from 0 to 2^32 - 1, as ``evaluate.py --seed``; a negative seed is refused
    since it would alias another; ``None`` is seed 0). Each robot draws its own
    disturbances from ``key``; the same key gives the same draws whatever the controller
    (paired comparisons) and bitwise-identical results.

    ``options`` are the fields of :class:`SimOptions` (``robot``, ``record``,
    ``batched_controller``, ``batched_reference``, ``batched_scenario``, ``robot_keys``,
    ``max_memory_gb``); an unknown name is a ``TypeError``.

    Returns a :class:`Rollout` (``record=True``): every step of every robot, 60 bytes per
    robot-step (120 while it is being built), e.g. 0.69 GiB for 1024 robots x 60 s. A
    request estimated above ``max_memory_gb`` GiB (:data:`MEMORY_BUDGET_GB` by default,
    :func:`jaxtrack.batch.estimate`) is refused with one sentence; ``None`` lifts the
    limit. With ``record=False`` only the final per-robot :class:`RobotState` comes back
    (for benchmarks); for the metrics without the trajectories use
    :func:`evaluate_metrics`.
    """
    o = SimOptions(**options)
    spec = _spec(controller, reference, duration, plant, scenario, initial_offset, robots, key, o)
    final, steps_out = batch.run(spec, batch.RECORD if o.record else batch.FINAL, o.max_memory_gb)
    if not o.record:
        return final
    return Rollout(
        **vars(steps_out),
        time=jnp.arange(spec.steps, dtype=jnp.float32) * spec.robot.ts,
        diverged=final.diverged,
        ts=float(spec.robot.ts),
    )


def evaluate_metrics(
    controller: Controller,
    reference: Reference,
    duration: float = 60.0,
    plant: str = "dynamic",
    scenario: Any = "nominal",
    initial_offset: Any = None,
    robots: int = 1,
    key: Array | int | None = None,
    **options: Any,
) -> dict[str, Array]:
    """The per-robot metrics of the run :func:`simulate` would record, computed inside the
    scan (nothing per time step is kept): ``{name: (robots,)}`` plus ``diverged``, equal to
    ``jaxtrack.metrics.summarize(simulate(...))`` to float32 rounding. Arguments as in
    :func:`simulate`; ``options`` are the fields of :class:`MetricOptions` (``metrics``
    selects names of ``jaxtrack.metrics.METRICS``, default all). Memory: the robots'
    states only (e.g. 2.9 KiB per robot for the adapting NNFZ)."""
    o = MetricOptions(**options)
    if o.metrics is not None:
        metrics_lib.select(dict.fromkeys([*metrics_lib.METRICS, "diverged"]), o.metrics)
    spec = _spec(controller, reference, duration, plant, scenario, initial_offset, robots, key, o)
    config = metrics_lib.MetricConfig(
        float(spec.robot.ts), spec.steps, float(o.threshold), float(o.transient)
    )
    final, stream = batch.run(spec, batch.Streaming(config), o.max_memory_gb)
    out = {**stream.metrics, "diverged": final.diverged}
    return out if o.metrics is None else metrics_lib.select(out, o.metrics)
