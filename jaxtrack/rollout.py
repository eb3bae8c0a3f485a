"""Closed-loop simulation: ``lax.scan`` over time, ``vmap`` over robots.

The simulation core (docs/DESIGN.md, "The hierarchy and the environment"): a reset,
:func:`init_robot` (after :func:`resolve_scenario`), and one control sample,
:func:`control_step`, shared by :func:`run_batch` (and so :func:`simulate` and
:func:`evaluate_metrics`) and the training environment. One control sample at
``t_k = k Ts``:

1. sample the reference (``references.sample``);
2. the true tracking error of the pose before the step (eq. 5-6; metrics use the TRUE pose);
3. the controller sees the measured pose (noisy under the ``noise`` scenario) and the
   body velocities, and returns a raw command;
4. saturation, rate limit and latency (``robot.actuate``), shared by every controller;
5. the plant advances one sample (kinematic, or dynamic under the scenario's load).

Steps 4-5 run on ``disturbances.true_robot(scenario, robot)``: a stress scenario's latency
or actuator lag changes the true actuators, never what a controller is given.

What a run keeps (docs/EVALUATION.md, "Memory"): everything per step (``record``, a
:class:`Rollout`: 60 bytes per robot-step, checked against a memory budget), the final
states only, or the streaming metrics of ``jaxtrack.metrics`` accumulated in the scan
carry with per-group mean curves and a few traced robots.

A robot whose state becomes NaN or infinite is flagged in ``diverged``; the metrics and
mean curves leave it out, so it cannot poison the averages (docs/DESIGN.md, "Bad input
and NaN handling").
"""

from __future__ import annotations

import math
import numbers
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack import metrics as metrics_lib
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.controllers.base import Controller
from jaxtrack.references import Reference, ReferenceSample, sample
from jaxtrack.robot import (
    ActuatorState,
    PlantState,
    RobotParams,
    actuate,
    actuator_init,
    dynamic_step,
    kinematic_step,
    nominal_load,
    plant_init,
    validate_robot,
    wrap_angle,
)
from jaxtrack.seeds import is_int_seed, seed_key
from jaxtrack.tracking import Measurement, tracking_error

Array = jax.Array

PLANTS = ("kinematic", "dynamic")

#: Default memory budget of one run's arrays (GiB): :func:`simulate` and
#: :func:`evaluate_metrics` refuse a request whose estimate (:func:`memory_estimate`) is
#: above it, unless called with a larger ``max_memory_gb`` (or ``None``: no limit).
MEMORY_BUDGET_GB = 4.0
#: Bytes per robot-step of a recorded :class:`Rollout`: the 15 float32 of :class:`Step`,
#: twice (the scan's time-major output and its robot-major copy).
RECORD_BYTES_PER_ROBOT_STEP = 15 * 4 * 2
#: Copies of the per-robot carry (state and accumulators) a scan step holds at once
#: (input, output and the step's intermediates), in the estimate.
CARRY_COPIES = 3
#: Time steps per iteration of the scan's loop (``lax.scan(unroll=...)``).
SCAN_UNROLL = 2

#: Evaluation initial conditions (docs/EVALUATION.md): position uniform in a disc of this radius
#: around the reference's start (m) and heading offset uniform in +- this (rad).
OFFSET_RADIUS = 0.3
HEADING_OFFSET = 0.3


@struct.dataclass
class RobotState:
    """Everything one robot carries from one sample to the next."""

    plant: PlantState
    actuator: ActuatorState
    controller: Any
    disturbance: dist.DisturbanceDraw
    step: Array
    diverged: Array


@struct.dataclass
class Step:
    """What one sample records (true pose, reference, applied command, true error)."""

    pose: Array
    reference: Array
    reference_velocity: Array
    command: Array
    error: Array
    velocity: Array


@struct.dataclass
class Rollout(Step):
    """A batch of closed-loop runs: the :class:`Step` fields as ``(robots, steps, ...)``
    arrays, ``time`` ``(steps,)`` and the per-robot ``diverged`` flags. ``command`` is
    what reached the robot (after limits); ``error`` is the robot-frame error (eq. 6) of
    the TRUE pose."""

    time: Array
    diverged: Array
    ts: float = struct.field(pytree_node=False)

    @property
    def position_error(self) -> Array:
        """``e_p = |(x_d - x, y_d - y)|`` per robot and step (docs/EVALUATION.md, "Metrics")."""
        return jnp.linalg.norm(self.reference[..., :2] - self.pose[..., :2], axis=-1)


def initial_pose(reference: Reference, offset: Array) -> Array:
    """The robot's start pose: the reference's start pose plus ``offset``
    ``(dx, dy, dtheta)`` in the world frame."""
    start = sample(reference, jnp.float32(0.0)).pose
    pose = start + offset
    return pose.at[2].set(wrap_angle(pose[2]))


def random_offsets(
    key: Array, robots: int, radius: float = OFFSET_RADIUS, heading: float = HEADING_OFFSET
) -> Array:
    """Evaluation initial offsets: uniform in a disc of ``radius`` and in ``+-heading``."""
    k_r, k_a, k_h = jax.random.split(key, 3)
    r = radius * jnp.sqrt(jax.random.uniform(k_r, (robots,)))
    angle = jax.random.uniform(k_a, (robots,), minval=-jnp.pi, maxval=jnp.pi)
    dtheta = jax.random.uniform(k_h, (robots,), minval=-heading, maxval=heading)
    return jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle), dtheta], axis=-1)


def resolve_scenario(scenario: str | dist.Scenario, plant: str) -> dist.Scenario:
    """A scenario by name (or as given) with float32 leaves, checked against ``plant``.

    Python floats would be weakly typed and compile apart, so every leaf becomes a float32
    array. Raises ``ValueError`` with one sentence for an unknown plant or scenario name,
    for forces and mass changes on the kinematic plant, or for a negative latency, lag or
    mass factor."""
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; choose 'kinematic' or 'dynamic'.")
    if isinstance(scenario, str):
        scenario = dist.scenario(scenario)
    if not isinstance(scenario, dist.Scenario):
        raise ValueError(
            f"scenario must be a name ({', '.join(dist.ALL_SCENARIOS)}) or a "
            f"jaxtrack.disturbances.Scenario, got {type(scenario).__name__}."
        )
    latency, lag, mass, inertia = scenario.plant_change
    if latency < 0 or not (math.isfinite(lag) and lag >= 0):
        raise ValueError(
            f"scenario {scenario.name!r} needs latency_steps >= 0 and a finite actuator_lag "
            f">= 0, got {latency} and {lag}."
        )
    if not all(math.isfinite(x) and x > 0 for x in (mass, inertia)):
        raise ValueError(
            f"scenario {scenario.name!r} needs positive finite mass and inertia factors, got "
            f"{mass} and {inertia}."
        )
    scenario = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), scenario)
    if scenario.needs_dynamics and plant != "dynamic":
        raise ValueError(
            f"scenario {scenario.name!r} acts on forces and masses and needs plant='dynamic'."
        )
    return scenario


def control_step(
    controller: Controller,
    scenario: dist.Scenario,
    robot: RobotParams,
    plant: str,
    state: RobotState,
    ref: ReferenceSample,
) -> tuple[RobotState, Array, Array]:
    """Advance one robot by one control sample; ``ref`` is the reference sampled at this
    step's time. Returns the new state, the applied command ``u`` (2,) (after the limits)
    and the robot-frame error (3,) of the TRUE pose BEFORE the step against ``ref``
    (eq. 5-6).

    A non-finite pose, velocity or command sets ``diverged`` for good. The robot's own
    values may then turn NaN, but the other robots are untouched (separate lanes of the
    ``vmap``) and metrics and mean curves leave flagged robots out."""
    robot = dist.true_robot(scenario, robot)
    t = state.step.astype(jnp.float32) * robot.ts
    error = tracking_error(state.plant.pose, ref)
    measured = dist.measure(scenario, state.disturbance, state.plant.pose, state.step)
    u_raw, ctrl_state = controller.apply(
        state.controller, Measurement(pose=measured, velocity=state.plant.velocity), ref
    )
    u, actuator = actuate(robot, state.actuator, u_raw)
    if plant == "kinematic":
        plant_state = kinematic_step(robot, state.plant, u)
    else:
        load = (
            dist.body_load(scenario, state.disturbance, robot, t, state.plant.pose[2])
            if scenario.needs_dynamics
            else nominal_load(robot)
        )
        plant_state = dynamic_step(robot, state.plant, u, load)
    # One sum is non-finite exactly when any term is (inf - inf is NaN): one check, no stack.
    p = plant_state
    finite = jnp.isfinite(p.x + p.y + p.theta + p.v + p.w + u[0] + u[1])
    new = state.replace(
        plant=plant_state,
        actuator=actuator,
        controller=ctrl_state,
        step=state.step + 1,
        diverged=state.diverged | ~finite,
    )
    return new, u, error


def init_robot(
    controller: Controller,
    reference: Reference,
    scenario: dist.Scenario,
    robot: RobotParams,
    offset: Array,
    key: Array,
    duration: float,
) -> RobotState:
    """A robot at rest at the reference's start plus ``offset``, with its own draws."""
    k_dist, k_ctrl = jax.random.split(key)
    return RobotState(
        plant=plant_init(initial_pose(reference, offset)),
        actuator=actuator_init(dist.true_robot(scenario, robot)),
        controller=controller.init(k_ctrl),
        disturbance=dist.draw(scenario, k_dist, duration),
        step=jnp.int32(0),
        diverged=jnp.bool_(False),
    )


def _batched_axes(tree: Any, batched: bool) -> Any:
    """``vmap`` axes of ``tree``: a prefix (0 or None) for all of its leaves, so no tree of
    axis numbers is built in the shape of a :class:`RobotParams` (which checks its values)."""
    del tree
    return 0 if batched else None


def _time_major_to_robot_major(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def _position_error(pose: Array, ref: ReferenceSample) -> Array:
    """``e_p = |(x_d - x, y_d - y)|`` of one robot (as :attr:`Rollout.position_error`)."""
    return jnp.linalg.norm(jnp.stack([ref.x, ref.y]) - pose[:2])


@struct.dataclass
class Stream:
    """What a streaming run returns besides the final states: per-robot ``metrics``
    (``{name: (robots,)}``, see ``jaxtrack.metrics``), per-group ``mean_curves``
    ``(groups, steps, 3)`` (mean position error, mean ``|e3|``, mean ``v^2 + w^2`` over the
    group's robots not diverged by that sample) and ``traces`` ``(groups, trace, steps, 2)``
    (the true ``(x, y)`` of each group's first ``trace`` robots)."""

    metrics: dict
    mean_curves: Array
    traces: Array


@partial(
    jax.jit,
    static_argnames=(
        "steps",
        "plant",
        "output",
        "batched",
        "groups",
        "trace",
        "metric_config",
        "robots",
    ),
)
def run_batch(
    controller: Controller,
    reference: Reference,
    scenario: dist.Scenario,
    robot: RobotParams,
    offsets: Array,
    keys: Array,
    *,
    steps: int,
    plant: str,
    output: str = "final",
    batched: tuple[bool, bool | str, bool, bool] = (False, False, False, False),
    groups: int = 1,
    trace: int = 0,
    metric_config: metrics_lib.MetricConfig | None = None,
    robots: int | None = None,
) -> tuple[RobotState, Step | Stream | None]:
    """A batch of robots for ``steps`` samples: ``lax.scan`` over time of the
    ``vmap``-ed per-robot :func:`control_step`.

    ``batched`` says which of (controller, reference, scenario, robot) carry a leading
    robot axis; for the reference, ``"groups"`` means a leading axis of ``groups`` (the
    robots come in ``groups`` equal consecutive blocks, one reference each, sampled once
    per block and step). A shared reference is sampled once per step for all robots.

    ``output``: ``"final"``, only the final states; ``"record"``, also the per-step
    :class:`Step` as ``(robots, steps, ...)``; ``"stream"``, also a :class:`Stream`
    (metrics accumulated in the scan carry with ``metric_config``, mean curves per group,
    ``trace`` traced robots per group).

    ``robots``: how many of the leading entries of the robot axis are real robots (``None``:
    all); the rest is the padding of :func:`shard_robots`, copies of the last real robot,
    left out of the mean curves and traces (and of the groups). The per-robot outputs keep
    the padded length; callers slice it off with :func:`unpad_robots`."""
    if output not in ("final", "record", "stream"):
        raise ValueError(f"unknown output {output!r}; choose 'final', 'record' or 'stream'.")
    grouped = batched[1] == "groups"
    c_ax, r_ax, s_ax, p_ax = (
        _batched_axes(x, bool(b))
        for x, b in zip((controller, reference, scenario, robot), batched, strict=True)
    )
    n = offsets.shape[0]
    real = n if robots is None else robots
    per_group = real // groups
    duration = steps * robot.ts

    def per_robot(x):
        """Group-major leaves ``(groups, ...)`` as ``(n, ...)``, padding as the last robot."""
        x = jnp.repeat(x, per_group, 0)
        return jnp.concatenate([x, jnp.repeat(x[-1:], n - real, 0)]) if n > real else x

    if grouped:
        robot_reference = jax.tree_util.tree_map(per_robot, reference)
        states = jax.vmap(init_robot, in_axes=(c_ax, 0, s_ax, p_ax, 0, 0, None))(
            controller, robot_reference, scenario, robot, offsets, keys, duration
        )
    else:
        states = jax.vmap(init_robot, in_axes=(c_ax, r_ax, s_ax, p_ax, 0, 0, None))(
            controller, reference, scenario, robot, offsets, keys, duration
        )
    ref_ax = 0 if batched[1] else None

    def sample_at(t):
        if grouped:
            ref = jax.vmap(sample, in_axes=(0, None))(reference, t)
            return jax.tree_util.tree_map(per_robot, ref)
        if batched[1]:
            return jax.vmap(sample, in_axes=(0, None))(reference, t)
        return sample(reference, t)

    def step_one(c, s, r, state, ref):
        return control_step(c, s, r, plant, state, ref)

    step_all = jax.vmap(step_one, in_axes=(c_ax, s_ax, p_ax, 0, ref_ax))
    position_error_all = jax.vmap(_position_error, in_axes=(0, ref_ax))

    def record_body(states, k):
        ref = sample_at(k.astype(jnp.float32) * robot.ts)
        pose, velocity = states.plant.pose, states.plant.velocity
        new, u, error = step_all(controller, scenario, robot, states, ref)
        ref_pose = jnp.broadcast_to(ref.pose.T if batched[1] else ref.pose, (n, 3))
        ref_vel = jnp.broadcast_to(jnp.stack([ref.v, ref.w], -1), (n, 2))
        return new, Step(
            pose=pose,
            reference=ref_pose,
            reference_velocity=ref_vel,
            command=u,
            error=error,
            velocity=velocity,
        )

    def final_body(states, k):
        ref = sample_at(k.astype(jnp.float32) * robot.ts)
        return step_all(controller, scenario, robot, states, ref)[0], None

    sample_axes = metrics_lib.MetricSample(0, 0, 0, 0, ref_ax)
    update_all = jax.vmap(metrics_lib.update, in_axes=(0, sample_axes, None))

    def by_group(x):
        return x[:real].reshape((groups, per_group) + x.shape[1:])

    def stream_body(carry, k):
        states, acc = carry
        ref = sample_at(k.astype(jnp.float32) * robot.ts)
        pose, velocity = states.plant.pose, states.plant.velocity
        new, u, error = step_all(controller, scenario, robot, states, ref)
        pe = position_error_all(pose, ref)
        ref_vel = jnp.stack([ref.v, ref.w], -1)
        acc = update_all(
            acc, metrics_lib.MetricSample(pe, error, u, velocity, ref_vel), metric_config
        )
        keep = by_group(~new.diverged)
        count = jnp.maximum(jnp.sum(keep, axis=1), 1)
        curves = jnp.stack(
            [
                jnp.sum(jnp.where(keep, by_group(x), 0.0), axis=1) / count
                for x in (pe, jnp.abs(error[:, 2]), u[:, 0] ** 2 + u[:, 1] ** 2)
            ],
            axis=-1,
        )
        traced = jnp.stack([by_group(new_x)[:, :trace] for new_x in (pose[:, 0], pose[:, 1])], -1)
        return (new, acc), (curves, traced)

    if output == "final":
        final, _ = jax.lax.scan(final_body, states, jnp.arange(steps), unroll=SCAN_UNROLL)
        return final, None
    if output == "record":
        final, steps_out = jax.lax.scan(record_body, states, jnp.arange(steps), unroll=SCAN_UNROLL)
        return final, _time_major_to_robot_major(steps_out)
    acc0 = jax.vmap(lambda _: metrics_lib.init())(jnp.arange(n))
    (final, acc), (curves, traced) = jax.lax.scan(
        stream_body, (states, acc0), jnp.arange(steps), unroll=SCAN_UNROLL
    )
    return final, Stream(
        metrics=jax.vmap(metrics_lib.finalize, in_axes=(0, None))(acc, metric_config),
        mean_curves=jnp.swapaxes(curves, 0, 1),
        traces=jnp.transpose(traced, (1, 2, 0, 3)),
    )


def padded_robots(robots: int) -> int:
    """``robots`` rounded up to a multiple of the device count (of all processes): the
    length of the robot axis after :func:`shard_robots` (docs/DESIGN.md, "Scale")."""
    devices = jax.device_count()
    return -(-robots // devices) * devices


def shard_robots(tree: Any, robots: int) -> Any:
    """Place the leading (robot) axis of every leaf across all devices, those of every
    process in a multi-process run (docs/DESIGN.md, "Scale"; docs/EVALUATION.md,
    "Several processes").

    With one device the tree is returned as it is. Otherwise every leaf's robot axis is
    padded from ``robots`` to :func:`padded_robots` entries by repeating its last robot,
    so that every robot count uses every device. The padding robots are copies of robot
    ``robots - 1`` (same offset, key, scenario and reference), so they run the same
    finite computation and change nothing else: :func:`run_batch` called with
    ``robots=robots`` leaves them out of the mean curves and traces, and the caller slices
    them off every per-robot output with :func:`unpad_robots`. The rollout is
    data-parallel over robots, so ``jit`` partitions it and the robots need no
    communication (only mean curves sum across devices); on a CPU,
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` gives N devices, one per core.
    Every process passes the same ``tree`` and holds its own devices' part of the result;
    read a per-robot output back with :func:`jaxtrack.distributed.gather`.
    """
    devices = jax.devices()
    if len(devices) < 2:
        return tree
    pad = padded_robots(robots) - robots
    if pad:
        tree = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), tree
        )
    mesh = jax.sharding.Mesh(np.array(devices), ("robots",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("robots"))
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)
    # Devices of other processes: each process places the robots of its own devices.
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda index: x[index]), tree
    )


def unpad_robots(tree: Any, robots: int) -> Any:
    """The first ``robots`` entries of the leading axis of every leaf: a per-robot output
    of :func:`run_batch` without the padding of :func:`shard_robots`. A leaf without
    padding comes back as it is (no copy of a recorded rollout on one device)."""
    return jax.tree_util.tree_map(lambda x: x if x.shape[0] == robots else x[:robots], tree)


def _leading(tree: Any) -> int | None:
    leaves = jax.tree_util.tree_leaves(tree)
    return int(jnp.shape(leaves[0])[0]) if leaves and jnp.ndim(leaves[0]) > 0 else None


def _bytes(tree: Any) -> int:
    """Bytes of the array leaves of ``tree`` (arrays or shape structs; a key counts 8)."""
    total = 0
    for x in jax.tree_util.tree_leaves(tree):
        if hasattr(x, "dtype"):
            key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
            total += math.prod(x.shape) * (8 if key else np.dtype(x.dtype).itemsize)
    return total


def memory_estimate(
    controller: Controller,
    reference: Reference,
    scenario: dist.Scenario,
    robot: RobotParams,
    robots: int,
    steps: int,
    output: str,
    batched: tuple = (False, False, False, False),
    groups: int = 1,
    trace: int = 0,
) -> int:
    """Bytes of the arrays a :func:`run_batch` call holds, estimated before running it:
    ``CARRY_COPIES`` copies of the per-robot carry (the state from :func:`init_robot`,
    disturbance draws included, and for ``"stream"`` the metric accumulators) plus what
    comes back over time (``RECORD_BYTES_PER_ROBOT_STEP`` per robot-step for ``"record"``;
    ``(3 + 2 trace)`` float32 per group and step for ``"stream"``). The process adds its
    runtime and compiled code (about 0.5 GB)."""
    c, r, s, p = (
        jax.tree_util.tree_map(lambda x: x[0], tree) if flag else tree
        for tree, flag in zip((controller, reference, scenario, robot), batched, strict=True)
    )
    state = jax.eval_shape(
        lambda: init_robot(c, r, s, p, jnp.zeros(3), jax.random.key(0), steps * robot.ts)
    )
    per_robot = _bytes(state)
    if output == "stream":
        per_robot += _bytes(jax.eval_shape(metrics_lib.init))
    total = CARRY_COPIES * per_robot * robots
    if output == "record":
        total += RECORD_BYTES_PER_ROBOT_STEP * robots * steps
    elif output == "stream":
        total += 4 * (3 + 2 * trace) * groups * steps * 2
    return total


def check_memory(estimate: int, max_memory_gb: float | None, what: str) -> None:
    """One sentence when ``estimate`` bytes exceed ``max_memory_gb`` GiB (``None``: no
    limit)."""
    if max_memory_gb is None:
        return
    if not (
        isinstance(max_memory_gb, numbers.Real)
        and not isinstance(max_memory_gb, bool)
        and math.isfinite(max_memory_gb)
        and max_memory_gb > 0
    ):
        raise ValueError(
            f"max_memory_gb must be a positive number of GiB or None, got {max_memory_gb!r}."
        )
    if estimate > max_memory_gb * 2**30:
        raise ValueError(
            f"{what} needs about {estimate / 2**30:.3g} GiB, above the memory budget of "
            f"{max_memory_gb:g} GiB; use fewer robots or a shorter duration, or pass a "
            "larger max_memory_gb (None for no limit)."
        )


@struct.dataclass
class Prepared:
    """Checked, float32, sharded inputs of one :func:`run_batch` call: the robot axis of
    ``offsets``, ``keys`` and the batched trees padded to :func:`padded_robots`, of which
    the first ``robots`` are real."""

    controller: Any
    reference: Any
    scenario: Any
    robot: RobotParams
    offsets: Array
    keys: Array
    steps: int = struct.field(pytree_node=False)
    plant: str = struct.field(pytree_node=False)
    batched: tuple = struct.field(pytree_node=False)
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


def prepare(
    controller: Controller,
    reference: Reference,
    duration: Any = 60.0,
    plant: str = "dynamic",
    scenario: str | dist.Scenario = "nominal",
    initial_offset: Any = None,
    robots: Any = 1,
    key: Any = None,
    robot: RobotParams | None = None,
    batched_controller: bool = False,
    batched_reference: bool = False,
    batched_scenario: bool = False,
    robot_keys: Array | None = None,
) -> Prepared:
    """The input handling of :func:`simulate` (the reset's half of the simulation core):
    every check with one sentence, the offsets and per-robot keys, float32 scenario
    leaves, the robot axis padded and sharded over the local devices
    (:func:`shard_robots`)."""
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
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    scenario = resolve_scenario(scenario, plant)
    robots = positive_int(robots, "robots")
    duration = positive_seconds(duration, "duration")
    steps = int(round(duration / robot.ts))
    if steps < 1:
        raise ValueError(f"duration {duration} s is shorter than one sample ({robot.ts} s).")
    k_offset, k_robots = jax.random.split(as_key(key))
    if initial_offset is None:
        offsets = random_offsets(k_offset, robots)
    else:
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
    batched = (batched_controller, batched_reference, batched_scenario, False)
    for flag, tree, what in zip(
        batched,
        (controller, reference, scenario),
        ("controller", "reference", "scenario"),
        strict=False,
    ):
        if flag and _leading(tree) != robots:
            raise ValueError(f"a batched {what} needs a leading axis of {robots} robots.")
    if robot_keys is None:
        robot_keys = jax.random.split(k_robots, robots)
    elif getattr(robot_keys, "shape", None) != (robots,):
        raise ValueError(
            f"robot_keys must have shape ({robots},), got {getattr(robot_keys, 'shape', None)}."
        )
    offsets, robot_keys = shard_robots((offsets, robot_keys), robots)
    controller, reference, scenario = (
        shard_robots(tree, robots) if flag else tree
        for tree, flag in zip((controller, reference, scenario), batched, strict=False)
    )
    return Prepared(
        controller, reference, scenario, robot, offsets, robot_keys, steps, plant, batched, robots
    )


def _run(p: Prepared, output: str, max_memory_gb: float | None, **kwargs) -> tuple:
    """:func:`run_batch` on ``p`` after the memory check (of the padded batch, which is
    what runs), with the padding sliced off the per-robot outputs."""
    padded = p.offsets.shape[0]
    estimate = memory_estimate(
        p.controller, p.reference, p.scenario, p.robot, padded, p.steps, output, p.batched
    )
    what = {"record": "recording", "final": "simulating", "stream": "evaluating"}[output]
    check_memory(estimate, max_memory_gb, f"{what} {p.robots} robots for {p.steps} steps")
    final, out = run_batch(
        p.controller,
        p.reference,
        p.scenario,
        p.robot,
        p.offsets,
        p.keys,
        steps=p.steps,
        plant=p.plant,
        output=output,
        batched=p.batched,
        robots=p.robots,
        **kwargs,
    )
    final = unpad_robots(final, p.robots)
    if output == "record":
        out = unpad_robots(out, p.robots)
    elif output == "stream":
        out = out.replace(metrics=unpad_robots(out.metrics, p.robots))
    return final, out


def simulate(
    controller: Controller,
    reference: Reference,
    duration: float = 60.0,
    plant: str = "dynamic",
    scenario: str | dist.Scenario = "nominal",
    initial_offset: Any = None,
    robots: int = 1,
    key: Array | int | None = None,
    robot: RobotParams | None = None,
    record: bool = True,
    batched_controller: bool = False,
    batched_reference: bool = False,
    batched_scenario: bool = False,
    robot_keys: Array | None = None,
    max_memory_gb: float | None = MEMORY_BUDGET_GB,
) -> Rollout | RobotState:
    """Simulate ``robots`` robots tracking ``reference`` with ``controller``.

    ``initial_offset`` is the start pose minus the reference's start pose in the world
    frame: ``(dx, dy, dtheta)`` for every robot, an array ``(robots, 3)``, or ``None`` for
    the evaluation's random draws (disc of 0.3 m, +-0.3 rad) from ``key`` (a JAX key or an
    integer seed from 0 to 2^32 - 1, as ``evaluate.py --seed``; a negative seed is refused
    since it would alias another; ``None`` is seed 0). Each robot draws its own
    disturbances from ``key``; the same key gives the same draws whatever the controller
    (paired comparisons) and bitwise-identical results.

    ``batched_*`` marks a controller, reference or scenario whose leaves carry a leading
    robot axis (a gain search, a training family). ``robot_keys`` (shape ``(robots,)``)
    overrides the per-robot keys split from ``key`` (to pair runs across a grid).

    Returns a :class:`Rollout` (``record=True``): every step of every robot, 60 bytes per
    robot-step (120 while it is being built), e.g. 0.69 GiB for 1024 robots x 60 s. A
    request estimated above ``max_memory_gb`` GiB (:data:`MEMORY_BUDGET_GB` by default,
    :func:`memory_estimate`) is refused with one sentence; ``None`` lifts the limit. With
    ``record=False`` only the final per-robot :class:`RobotState` comes back (for
    benchmarks); for the metrics without the trajectories use :func:`evaluate_metrics`.
    """
    p = prepare(
        controller,
        reference,
        duration,
        plant,
        scenario,
        initial_offset,
        robots,
        key,
        robot,
        batched_controller,
        batched_reference,
        batched_scenario,
        robot_keys,
    )
    final, steps_out = _run(p, "record" if record else "final", max_memory_gb)
    if not record:
        return final
    return Rollout(
        **vars(steps_out),
        time=jnp.arange(p.steps, dtype=jnp.float32) * p.robot.ts,
        diverged=final.diverged,
        ts=float(p.robot.ts),
    )


def evaluate_metrics(
    controller: Controller,
    reference: Reference,
    duration: float = 60.0,
    plant: str = "dynamic",
    scenario: str | dist.Scenario = "nominal",
    initial_offset: Any = None,
    robots: int = 1,
    key: Array | int | None = None,
    robot: RobotParams | None = None,
    batched_controller: bool = False,
    batched_reference: bool = False,
    batched_scenario: bool = False,
    robot_keys: Array | None = None,
    metrics: Any = None,
    threshold: float = metrics_lib.THRESHOLD,
    transient: float = metrics_lib.TRANSIENT,
    max_memory_gb: float | None = MEMORY_BUDGET_GB,
) -> dict[str, Array]:
    """The per-robot metrics of the run :func:`simulate` would record, computed inside the
    scan (nothing per time step is kept): ``{name: (robots,)}`` plus ``diverged``, equal to
    ``jaxtrack.metrics.summarize(simulate(...))`` to float32 rounding. Arguments as in
    :func:`simulate`; ``metrics`` selects names of ``jaxtrack.metrics.METRICS`` (default:
    all). Memory: the robots' states only (e.g. 2.9 KiB per robot for the adapting NNFZ)."""
    if metrics is not None:
        metrics_lib.select(dict.fromkeys([*metrics_lib.METRICS, "diverged"]), metrics)
    p = prepare(
        controller,
        reference,
        duration,
        plant,
        scenario,
        initial_offset,
        robots,
        key,
        robot,
        batched_controller,
        batched_reference,
        batched_scenario,
        robot_keys,
    )
    config = metrics_lib.MetricConfig(
        float(p.robot.ts), p.steps, float(threshold), float(transient)
    )
    final, stream = _run(p, "stream", max_memory_gb, metric_config=config)
    out = {**stream.metrics, "diverged": final.diverged}
    return out if metrics is None else metrics_lib.select(out, metrics)
