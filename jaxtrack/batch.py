"""One door into the simulation: a frozen spec of a batch, built by one function, and one
runner whose output is chosen by a value (docs/DESIGN.md, "The batch spec and
the runner").

* :func:`build_spec` turns a :class:`Request` (what ``simulate`` is asked for) into a
  checked :class:`BatchSpec`: float32 scenario leaves, the offsets and per-robot keys, the
  robot axis padded and sharded over the devices (``jaxtrack.sharding``).
* :func:`run` (checked against the memory budget, padding sliced off) and
  :func:`run_batch` (jitted, padded) run it: a ``lax.scan`` over time of the ``vmap``-ed
  per-robot :func:`jaxtrack.closed_loop.advance`; :func:`run_segments` runs several specs
  as static segments of one such scan (the sweep's scenarios). This is the package's one
  scan over time of a batch (``jaxtrack.env`` scans its decision interval over
  ``control_step``).

The output is one of :data:`FINAL` (the final states), :data:`RECORD` (also every step, a
:class:`~jaxtrack.records.Step` as ``(robots, steps, ...)``), :class:`Streaming` (also a
:class:`~jaxtrack.records.Stream`: metrics accumulated in the scan carry, per-group mean
curves, traced robots) or :class:`Traces` (the record plus what an observe hook takes from
each sample, for ``jaxtrack.inspection``), defined in ``jaxtrack.batch_outputs`` and
importable from here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack import metrics as metrics_lib
from jaxtrack.batch_outputs import (  # noqa: F401  (the outputs, importable from here)
    FINAL,
    RECORD,
    SCAN_UNROLL,
    FinalState,
    Observation,
    Record,
    Streaming,
    Traces,
)
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.closed_loop import RobotState, advance, init_robot, random_offsets, resolve_scenario
from jaxtrack.controllers.base import Controller
from jaxtrack.records import Step, Stream
from jaxtrack.references import Reference, ReferenceSample, sample
from jaxtrack.robot import RobotParams, validate_robot
from jaxtrack.seeds import is_int_seed, seed_key
from jaxtrack.sharding import (
    check_memory,
    memory_estimate,
    shard_robots,
    tree_bytes,
    unpad_robots,
)

Array = jax.Array


@dataclass(frozen=True)
class Axes:
    """Which inputs carry a leading robot axis. ``reference="groups"``: a leading axis of
    ``groups`` references, the robots in ``groups`` equal consecutive blocks, one
    reference each (sampled once per block and step; the sweep's cells)."""

    controller: bool = False
    reference: bool | str = False
    scenario: bool = False


@dataclass(frozen=True)
class Request:
    """What a batch is asked for, unchecked (the arguments of ``simulate``): see
    :func:`build_spec`."""

    duration: Any = 60.0
    plant: str = "dynamic"
    scenario: Any = "nominal"
    initial_offset: Any = None
    robots: Any = 1
    key: Any = None
    robot: RobotParams | None = None
    robot_keys: Any = None
    axes: Axes = Axes()
    groups: int = 1


@struct.dataclass
class BatchSpec:
    """A checked batch: the inputs of the runner, with the robot axis of ``offsets``,
    ``keys`` and the batched trees padded to ``sharding.padded_robots``, of which the first
    ``robots`` are real. Static fields (``steps``, ``plant``, ``axes``, ``groups``,
    ``robots``) are compiled in."""

    controller: Any
    reference: Any
    scenario: Any
    robot: RobotParams
    offsets: Array
    keys: Array
    steps: int = struct.field(pytree_node=False)
    plant: str = struct.field(pytree_node=False)
    axes: Axes = struct.field(pytree_node=False)
    groups: int = struct.field(pytree_node=False)
    robots: int = struct.field(pytree_node=False)


def as_key(key: Any) -> Array:
    """``None`` (seed 0), an integer seed from 0 to :data:`~jaxtrack.seeds.MAX_SEED` (the
    rule of ``evaluate.py --seed``, :func:`jaxtrack.seeds.seed_key`), or a JAX key; one
    sentence for anything else."""
    if key is None:
        return jax.random.key(0)
    if is_int_seed(key):
        return seed_key(key, "key")
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key) and key.shape == ():
        return key
    if dtype == jnp.uint32 and getattr(key, "shape", None) == (2,):
        return key
    raise ValueError(
        f"key must be an integer seed or a key from jax.random.key, got {type(key).__name__}."
    )


def _leading(tree: Any) -> int | None:
    leaves = jax.tree_util.tree_leaves(tree)
    return int(jnp.shape(leaves[0])[0]) if leaves and jnp.ndim(leaves[0]) > 0 else None


def _offsets(initial_offset: Any, robots: int, key: Array) -> Array:
    if initial_offset is None:
        return random_offsets(key, robots)
    try:
        offsets = jnp.asarray(initial_offset, jnp.float32)
    except (TypeError, ValueError):
        offsets = jnp.zeros((0,))
    if offsets.shape == (3,):
        offsets = jnp.tile(offsets, (robots, 1))
    if offsets.shape != (robots, 3):
        raise ValueError(
            f"initial_offset must be (dx, dy, dtheta) or an array of shape ({robots}, 3), "
            f"got {initial_offset!r:.60}."
        )
    if not bool(jnp.all(jnp.isfinite(offsets))):
        raise ValueError("initial_offset must be finite; it holds NaN or infinite values.")
    return offsets


def build_spec(controller: Controller, reference: Reference, request: Request) -> BatchSpec:
    """The one way to a :class:`BatchSpec` (the reset's half of the simulation core):
    every check with one sentence, the offsets (``request.initial_offset``: ``(dx, dy,
    dtheta)``, ``(robots, 3)`` or ``None`` for the random draws from ``request.key``) and
    per-robot keys (``request.robot_keys``, or split from the key), float32 scenario
    leaves, the robot axis padded and sharded over the devices (``sharding.shard_robots``).
    """
    if not isinstance(controller, Controller):
        raise ValueError(
            "controller must be a jaxtrack Controller such as jt.controllers.smc(), got "
            f"{type(controller).__name__}."
        )
    if not isinstance(reference, Reference):
        shown = (
            f"the string {reference!r}" if isinstance(reference, str) else type(reference).__name__
        )
        raise ValueError(
            f"reference must be a Reference such as jt.references.circle(), got {shown}."
        )
    robot = RobotParams() if request.robot is None else request.robot
    validate_robot(robot)
    scenario = resolve_scenario(request.scenario, request.plant)
    robots = positive_int(request.robots, "robots")
    duration = positive_seconds(request.duration, "duration")
    steps = int(round(duration / robot.ts))
    if steps < 1:
        raise ValueError(f"duration {duration} s is shorter than one sample ({robot.ts} s).")
    k_offset, k_robots = jax.random.split(as_key(request.key))
    offsets = _offsets(request.initial_offset, robots, k_offset)
    axes = request.axes
    grouped = axes.reference == "groups"
    for flag, tree, what in (
        (axes.controller, controller, "controller"),
        (axes.reference and not grouped, reference, "reference"),
        (axes.scenario, scenario, "scenario"),
    ):
        if flag and _leading(tree) != robots:
            raise ValueError(f"a batched {what} needs a leading axis of {robots} robots.")
    if grouped and (_leading(reference) != request.groups or robots % request.groups):
        raise ValueError(
            f"grouped references need a leading axis of {request.groups} groups that divide "
            f"the {robots} robots."
        )
    robot_keys = request.robot_keys
    if robot_keys is None:
        robot_keys = jax.random.split(k_robots, robots)
    elif getattr(robot_keys, "shape", None) != (robots,):
        raise ValueError(
            f"robot_keys must have shape ({robots},), got {getattr(robot_keys, 'shape', None)}."
        )
    offsets, robot_keys = shard_robots((offsets, robot_keys), robots)
    controller, reference, scenario = (
        shard_robots(tree, robots) if flag and flag != "groups" else tree
        for tree, flag in (
            (controller, axes.controller),
            (reference, axes.reference),
            (scenario, axes.scenario),
        )
    )
    return BatchSpec(
        controller,
        reference,
        scenario,
        robot,
        offsets,
        robot_keys,
        steps,
        request.plant,
        axes,
        request.groups,
        robots,
    )


def estimate(
    controller: Controller,
    reference: Reference,
    scenario: dist.Scenario,
    robot: RobotParams,
    robots: int,
    steps: int,
    output: Any,
    groups: int = 1,
) -> int:
    """Bytes a run of ``robots`` robots for ``steps`` samples holds with ``output``
    (``sharding.memory_estimate``): ``controller``, ``reference`` and ``scenario`` are
    one robot's (no robot axis)."""
    state = jax.eval_shape(
        lambda: init_robot(
            controller,
            reference,
            scenario,
            robot,
            jnp.zeros(3),
            jax.random.key(0),
            steps * robot.ts,
        )
    )
    carry = tree_bytes(state)
    if isinstance(output, Streaming):
        carry += tree_bytes(jax.eval_shape(metrics_lib.init))
    return memory_estimate(carry, robots, steps, output.step_bytes(robots, groups))


def spec_estimate(spec: BatchSpec, output: Any) -> int:
    """:func:`estimate` of the padded batch ``spec`` (what runs)."""
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
    axes = spec.axes
    return estimate(
        first(spec.controller) if axes.controller else spec.controller,
        first(spec.reference) if axes.reference else spec.reference,
        first(spec.scenario) if axes.scenario else spec.scenario,
        spec.robot,
        spec.offsets.shape[0],
        spec.steps,
        output,
    )


def _position_error(pose: Array, ref: ReferenceSample) -> Array:
    """``e_p = |(x_d - x, y_d - y)|`` of one robot (as ``Rollout.position_error``)."""
    return jnp.linalg.norm(jnp.stack([ref.x, ref.y]) - pose[:2])


def _robot_major(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tree)


@dataclass(frozen=True)
class _Program:
    """One segment of a scan: its initial carry, ``sample_at(k)`` (its robots' reference
    samples at step ``k``), its body ``(carry, k, ref) -> (carry, out)`` and
    ``finish(carry, outs)``, which turns the scan's result into the runner's output."""

    init: Any
    sample_at: Callable
    body: Callable
    finish: Callable


def _program(spec: BatchSpec, output: Any) -> _Program:
    """The per-step work of ``spec`` with ``output``: the ``vmap``-ed per-robot step, the
    sample of the reference, and what ``output`` keeps of each step."""
    controller, reference, scenario, robot = (
        spec.controller,
        spec.reference,
        spec.scenario,
        spec.robot,
    )
    axes, groups, plant = spec.axes, spec.groups, spec.plant
    grouped = axes.reference == "groups"
    c_ax, r_ax, s_ax = (
        0 if flag else None for flag in (axes.controller, axes.reference, axes.scenario)
    )
    n = spec.offsets.shape[0]
    real = spec.robots
    per_group = real // groups
    duration = spec.steps * robot.ts

    def per_robot(x):
        """Group-major leaves ``(groups, ...)`` as ``(n, ...)``, padding as the last robot."""
        x = jnp.repeat(x, per_group, 0)
        return jnp.concatenate([x, jnp.repeat(x[-1:], n - real, 0)]) if n > real else x

    init_reference = jax.tree_util.tree_map(per_robot, reference) if grouped else reference
    states = jax.vmap(init_robot, in_axes=(c_ax, 0 if grouped else r_ax, s_ax, None, 0, 0, None))(
        controller, init_reference, scenario, robot, spec.offsets, spec.keys, duration
    )
    ref_ax = 0 if axes.reference else None

    def sample_at(k):
        t = k.astype(jnp.float32) * robot.ts
        if grouped:
            ref = jax.vmap(sample, in_axes=(0, None))(reference, t)
            return jax.tree_util.tree_map(per_robot, ref)
        if axes.reference:
            return jax.vmap(sample, in_axes=(0, None))(reference, t)
        return sample(reference, t)

    def step_one(c, s, r, state, ref):
        return advance(c, s, r, plant, state, ref)

    step_all = jax.vmap(step_one, in_axes=(c_ax, s_ax, None, 0, ref_ax))

    def record(states, ref, u, error):
        return Step(
            pose=states.plant.pose,
            reference=jnp.broadcast_to(ref.pose.T if axes.reference else ref.pose, (n, 3)),
            reference_velocity=jnp.broadcast_to(jnp.stack([ref.v, ref.w], -1), (n, 2)),
            command=u,
            error=error,
            velocity=states.plant.velocity,
        )

    streaming = isinstance(output, Streaming)
    if streaming:
        config, trace = output.config, output.trace
        sample_axes = metrics_lib.MetricSample(0, 0, 0, 0, ref_ax)
        update_all = jax.vmap(metrics_lib.update, in_axes=(0, sample_axes, None))
        position_error_all = jax.vmap(_position_error, in_axes=(0, ref_ax))

        def by_group(x):
            return x[:real].reshape((groups, per_group) + x.shape[1:])

    if isinstance(output, Traces):
        obs_axes = Observation(0, 0, ref_ax, 0, 0, 0)
        observe_all = jax.vmap(output.observe, in_axes=(c_ax, s_ax, None, obs_axes))

    def body(carry, k, ref):
        states, acc = carry
        new, u, error, measured = step_all(controller, scenario, robot, states, ref)
        if isinstance(output, FinalState):
            return (new, acc), None
        if isinstance(output, Record):
            return (new, acc), record(states, ref, u, error)
        if isinstance(output, Traces):
            obs = Observation(states, new, ref, u, error, measured)
            return (new, acc), (
                record(states, ref, u, error),
                observe_all(controller, scenario, robot, obs),
            )
        pose, velocity = states.plant.pose, states.plant.velocity
        pe = position_error_all(pose, ref)
        ref_vel = jnp.stack([ref.v, ref.w], -1)
        acc = update_all(acc, metrics_lib.MetricSample(pe, error, u, velocity, ref_vel), config)
        keep = by_group(~new.diverged)
        count = jnp.maximum(jnp.sum(keep, axis=1), 1)
        curves = jnp.stack(
            [
                jnp.sum(jnp.where(keep, by_group(x), 0.0), axis=1) / count
                for x in (pe, jnp.abs(error[:, 2]), u[:, 0] ** 2 + u[:, 1] ** 2)
            ],
            axis=-1,
        )
        traced = jnp.stack([by_group(x)[:, :trace] for x in (pose[:, 0], pose[:, 1])], -1)
        return (new, acc), (curves, traced)

    def finish(carry, out):
        final, acc = carry
        if streaming:
            curves, traced = out
            return final, Stream(
                metrics=jax.vmap(metrics_lib.finalize, in_axes=(0, None))(acc, config),
                mean_curves=jnp.swapaxes(curves, 0, 1),
                traces=jnp.transpose(traced, (1, 2, 0, 3)),
            )
        return final, (None if out is None else _robot_major(out))

    acc0 = jax.vmap(lambda _: metrics_lib.init())(jnp.arange(n)) if streaming else None
    return _Program((states, acc0), sample_at, body, finish)


@partial(jax.jit, static_argnames=("output", "same_reference"))
def run_segments(
    specs: tuple[BatchSpec, ...], output: Any, same_reference: bool = False
) -> tuple[tuple[RobotState, Any], ...]:
    """Run several batches as static segments of ONE ``lax.scan`` over time (one compiled
    program): each segment ``specs[i]`` keeps its own controller, reference groups, scenario
    (its own static switches: a component it lacks costs nothing) and true plant (its own
    latency, lag and mass factors), and its own padded robot axis. Returns
    :func:`run_batch`'s output for every segment, in order. The segments share the time
    axis only: every spec needs the same ``steps``.

    ``same_reference=True`` promises that every segment has the same reference (the same
    groups and values, and so the same robots per segment): it is sampled once per step,
    from the first segment, for all of them (the sweep's scenarios; the reference's
    derivatives by forward-mode autodiff are most of what there is to trace)."""
    steps = {spec.steps for spec in specs}
    if len(steps) != 1:
        raise ValueError(f"segments of one scan need the same number of steps, got {steps}.")
    if same_reference:
        first = specs[0]
        layout = lambda spec: (  # noqa: E731
            spec.offsets.shape,
            spec.groups,
            spec.robots,
            spec.axes.reference,
            jax.tree_util.tree_structure(spec.reference),
        )
        if any(layout(spec) != layout(first) for spec in specs):
            raise ValueError("segments that share a reference need the same robots and groups.")
    programs = [_program(spec, output) for spec in specs]

    def body(carry, k):
        shared = programs[0].sample_at(k) if same_reference else None
        pairs = [
            p.body(c, k, p.sample_at(k) if shared is None else shared)
            for p, c in zip(programs, carry, strict=True)
        ]
        return tuple(c for c, _ in pairs), tuple(o for _, o in pairs)

    carry, outs = jax.lax.scan(
        body,
        tuple(p.init for p in programs),
        jnp.arange(steps.pop()),
        unroll=output.unroll,
    )
    return tuple(p.finish(c, o) for p, c, o in zip(programs, carry, outs, strict=True))


@partial(jax.jit, static_argnames=("output",))
def run_batch(spec: BatchSpec, output: Any) -> tuple[RobotState, Any]:
    """Run ``spec`` with ``output`` (one of :data:`FINAL`, :data:`RECORD`,
    :class:`Streaming`, :class:`Traces`): ``lax.scan`` over time of the ``vmap``-ed
    per-robot step (:func:`run_segments` with one segment). Returns the final states and
    ``None``, a :class:`Step`, a :class:`Stream` or ``(Step, observed)``. The per-robot
    outputs keep the padded robot axis (``sharding.unpad_robots`` slices it off); the
    padding is left out of the mean curves and traces."""
    return run_segments((spec,), output)[0]


def run(spec: BatchSpec, output: Any, max_memory_gb: float | None = None) -> tuple:
    """:func:`run_batch` after the memory check of the padded batch (``max_memory_gb``
    GiB; ``None``: no limit), with the padding sliced off every per-robot output."""
    check_memory(
        spec_estimate(spec, output),
        max_memory_gb,
        f"{output.verb} {spec.robots} robots for {spec.steps} steps",
    )
    final, out = run_batch(spec, output)
    final = unpad_robots(final, spec.robots)
    if isinstance(output, Streaming):
        out = out.replace(metrics=unpad_robots(out.metrics, spec.robots))
    elif out is not None:
        out = unpad_robots(out, spec.robots)
    return final, out
