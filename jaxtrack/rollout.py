"""Closed-loop simulation: ``lax.scan`` over time, ``vmap`` over robots (SPEC §1, §11).

One control sample at time ``t_k = k Ts``:

1. sample the reference (``references.sample``);
2. record the true pose and its tracking error (metrics use the TRUE pose);
3. the controller sees the measured pose (noisy under the ``noise`` scenario) and the
   body velocities, and returns a raw command;
4. saturation, rate limit and latency (``robot.actuate``), shared by every controller;
5. the plant advances one sample (kinematic, or dynamic under the scenario's load).

A robot whose state becomes NaN or infinite is flagged in ``Rollout.diverged``; the
metrics and mean curves leave it out, so it cannot poison the averages (SPEC §12).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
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
from jaxtrack.tracking import Measurement, tracking_error

Array = jax.Array

PLANTS = ("kinematic", "dynamic")

#: Evaluation initial conditions (SPEC §9): position uniform in a disc of this radius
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
        """``e_p = |(x_d - x, y_d - y)|`` per robot and step (SPEC §9)."""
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
    """SPEC §9 initial offsets: uniform in a disc of ``radius`` and in ``+-heading``."""
    k_r, k_a, k_h = jax.random.split(key, 3)
    r = radius * jnp.sqrt(jax.random.uniform(k_r, (robots,)))
    angle = jax.random.uniform(k_a, (robots,), minval=-jnp.pi, maxval=jnp.pi)
    dtheta = jax.random.uniform(k_h, (robots,), minval=-heading, maxval=heading)
    return jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle), dtheta], axis=-1)


def control_step(
    controller: Controller,
    scenario: dist.Scenario,
    robot: RobotParams,
    plant: str,
    state: RobotState,
    ref: ReferenceSample,
) -> tuple[RobotState, Array, Array]:
    """Advance one robot by one control sample; returns the new state, the applied
    command ``u`` (2,) and the robot-frame error (eq. 6, (3,)) of the TRUE pose before the
    step against ``ref``, the reference sampled at this step's time.

    A non-finite pose, velocity or command sets ``diverged`` for good. The robot's own
    values may then turn NaN, but the other robots are untouched (separate lanes of the
    ``vmap``) and metrics and mean curves leave flagged robots out."""
    t = state.step.astype(jnp.float32) * robot.ts
    true_error = tracking_error(state.plant.pose, ref)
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
    return new, u, true_error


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
        actuator=actuator_init(robot),
        controller=controller.init(k_ctrl),
        disturbance=dist.draw(scenario, k_dist, duration),
        step=jnp.int32(0),
        diverged=jnp.bool_(False),
    )


def _batched_axes(tree: Any, batched: bool) -> Any:
    return jax.tree_util.tree_map(lambda _: 0 if batched else None, tree)


def _time_major_to_robot_major(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tree)


@partial(jax.jit, static_argnames=("steps", "plant", "record", "batched"))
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
    record: bool,
    batched: tuple[bool, bool, bool, bool],
) -> tuple[RobotState, Step | None]:
    """A batch of robots for ``steps`` samples: ``lax.scan`` over time of the
    ``vmap``-ed per-robot :func:`control_step`.

    ``batched`` says which of (controller, reference, scenario, robot) carry a leading
    robot axis. A shared reference is sampled once per step for all robots. With
    ``record`` the per-step :class:`Step` comes back as ``(robots, steps, ...)``;
    without, only the final states."""
    c_ax, r_ax, s_ax, p_ax = (
        _batched_axes(x, b)
        for x, b in zip((controller, reference, scenario, robot), batched, strict=True)
    )
    duration = steps * robot.ts
    states = jax.vmap(init_robot, in_axes=(c_ax, r_ax, s_ax, p_ax, 0, 0, None))(
        controller, reference, scenario, robot, offsets, keys, duration
    )
    ref_ax = 0 if batched[1] else None
    sample_at = jax.vmap(sample, in_axes=(0, None)) if batched[1] else sample

    def step_one(c, s, r, state, ref):
        return control_step(c, s, r, plant, state, ref)

    step_all = jax.vmap(step_one, in_axes=(c_ax, s_ax, p_ax, 0, ref_ax))

    def body(states, k):
        ref = sample_at(reference, k.astype(jnp.float32) * robot.ts)
        pose, velocity = states.plant.pose, states.plant.velocity
        new, u, error = step_all(controller, scenario, robot, states, ref)
        if not record:
            return new, None
        n = pose.shape[0]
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

    final, steps_out = jax.lax.scan(body, states, jnp.arange(steps), unroll=2)
    return final, (_time_major_to_robot_major(steps_out) if record else None)


def shard_robots(tree: Any, robots: int) -> Any:
    """Place the leading (robot) axis of every leaf across all local devices (SPEC §11).

    With one device, or a robot count the devices do not divide, the tree is returned
    as it is. The rollout is data-parallel over robots, so ``jit`` partitions it without
    communication; on a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` gives
    N devices, one per core.
    """
    devices = jax.local_devices()
    if len(devices) < 2 or robots % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("robots",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("robots"))
    return jax.device_put(tree, sharding)


def _leading(tree: Any) -> int | None:
    leaves = jax.tree_util.tree_leaves(tree)
    return int(jnp.shape(leaves[0])[0]) if leaves and jnp.ndim(leaves[0]) > 0 else None


def simulate(
    controller: Controller,
    reference: Reference,
    duration: float = 60.0,
    plant: str = "dynamic",
    scenario: str | dist.Scenario = "nominal",
    initial_offset: Any = None,
    robots: int = 1,
    key: Array | None = None,
    robot: RobotParams | None = None,
    record: bool = True,
    batched_controller: bool = False,
    batched_reference: bool = False,
    batched_scenario: bool = False,
    robot_keys: Array | None = None,
) -> Rollout | RobotState:
    """Simulate ``robots`` robots tracking ``reference`` with ``controller``.

    ``initial_offset`` is the start pose minus the reference's start pose in the world
    frame: ``(dx, dy, dtheta)`` for every robot, an array ``(robots, 3)``, or ``None`` for
    SPEC §9's random draws (disc of 0.3 m, +-0.3 rad) from ``key``. Each robot draws its
    own disturbances from ``key``; the same key gives the same draws whatever the
    controller (paired comparisons) and bitwise-identical results.

    ``batched_*`` marks a controller, reference or scenario whose leaves carry a leading
    robot axis (a gain search, a training family). ``robot_keys`` (shape ``(robots,)``)
    overrides the per-robot keys split from ``key`` (to pair runs across a grid).
    Returns a :class:`Rollout`, or with ``record=False`` only the final per-robot
    :class:`RobotState` (for benchmarks).
    """
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; choose 'kinematic' or 'dynamic'.")
    if isinstance(scenario, str):
        scenario = dist.scenario(scenario)
    # Leaves as float32 arrays: Python floats would be weakly typed and compile apart.
    scenario = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), scenario)
    if scenario.needs_dynamics and plant != "dynamic":
        raise ValueError(
            f"scenario {scenario.name!r} acts on forces and masses and needs plant='dynamic'."
        )
    if not isinstance(robots, int) or isinstance(robots, bool) or robots < 1:
        raise ValueError(f"robots must be a positive integer, got {robots!r}.")
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}.")
    steps = int(round(duration / robot.ts))
    if steps < 1:
        raise ValueError(f"duration {duration} s is shorter than one sample ({robot.ts} s).")
    key = jax.random.key(0) if key is None else key
    k_offset, k_robots = jax.random.split(key)
    if initial_offset is None:
        offsets = random_offsets(k_offset, robots)
    else:
        offsets = jnp.asarray(initial_offset, jnp.float32)
        if offsets.shape == (3,):
            offsets = jnp.tile(offsets, (robots, 1))
        if offsets.shape != (robots, 3) or not bool(jnp.all(jnp.isfinite(offsets))):
            raise ValueError(
                "initial_offset must be finite (dx, dy, dtheta) or an array of "
                f"shape ({robots}, 3), got shape {tuple(offsets.shape)}."
            )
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
    elif robot_keys.shape != (robots,):
        raise ValueError(f"robot_keys must have shape ({robots},), got {robot_keys.shape}.")
    offsets, robot_keys = shard_robots((offsets, robot_keys), robots)
    controller, reference, scenario = (
        shard_robots(tree, robots) if flag else tree
        for tree, flag in zip((controller, reference, scenario), batched, strict=False)
    )
    final, steps_out = run_batch(
        controller,
        reference,
        scenario,
        robot,
        offsets,
        robot_keys,
        steps=steps,
        plant=plant,
        record=record,
        batched=batched,
    )
    if not record:
        return final
    return Rollout(
        **vars(steps_out),
        time=jnp.arange(steps, dtype=jnp.float32) * robot.ts,
        diverged=final.diverged,
        ts=float(robot.ts),
    )
