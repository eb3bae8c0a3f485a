"""One robot's closed loop, one control sample at a time: the reset (:func:`init_robot`,
after :func:`resolve_scenario`) and the step (:func:`control_step`), shared by the batch
runner (``jaxtrack.batch``) and the training environment (``jaxtrack.env``).

One control sample at ``t_k = k Ts``:

1. sample the reference (``references.sample``; the caller does, once per step);
2. the true tracking error of the pose before the step (eq. 5-6; metrics use the TRUE pose);
3. the controller sees the measured pose (noisy under the ``noise`` scenario) and the
   body velocities, and returns a raw command;
4. saturation, rate limit and latency (``robot.actuate``), shared by every controller;
5. the plant advances one sample (kinematic, or dynamic under the scenario's load).

Steps 4-5 run on ``disturbances.true_robot(scenario, robot)``: a stress scenario's latency
or actuator lag changes the true actuators, never what a controller is given; so does a
drawn plant's (``jaxtrack.plant_ranges``, per robot).

A robot whose state becomes NaN or infinite is flagged in ``diverged``; the metrics and
mean curves leave it out, so it cannot poison the averages (docs/DESIGN.md, "Bad input
and NaN handling").
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack.controllers.base import Controller
from jaxtrack.references import Reference, ReferenceSample, pose_at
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
    wrap_angle,
)
from jaxtrack.tracking import Measurement, tracking_error

Array = jax.Array

PLANTS = ("kinematic", "dynamic")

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


def initial_pose(reference: Reference, offset: Array) -> Array:
    """The robot's start pose: the reference's start pose plus ``offset``
    ``(dx, dy, dtheta)`` in the world frame."""
    pose = pose_at(reference, jnp.float32(0.0)) + offset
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


def advance(
    controller: Controller,
    scenario: dist.Scenario,
    robot: RobotParams,
    plant: str,
    state: RobotState,
    ref: ReferenceSample,
) -> tuple[RobotState, Array, Array, Array]:
    """:func:`control_step`, also returning the measured pose the controller saw (3,)
    (for the observe hook of ``jaxtrack.batch.Traces``)."""
    robot = dist.true_robot(scenario, robot)
    t = state.step.astype(jnp.float32) * robot.ts
    error = tracking_error(state.plant.pose, ref)
    measured = dist.measure(scenario, state.disturbance, state.plant.pose, state.step)
    u_raw, ctrl_state = controller.apply(
        state.controller, Measurement(pose=measured, velocity=state.plant.velocity), ref
    )
    u, actuator = actuate(
        robot, state.actuator, u_raw, dist.drawn_delay(scenario, state.disturbance, robot)
    )
    if plant == "kinematic":
        plant_state = kinematic_step(robot, state.plant, u)
    else:
        load = (
            dist.body_load(scenario, state.disturbance, robot, t, state.plant.pose[2])
            if scenario.needs_dynamics
            else nominal_load(robot)
        )
        plant_state = dynamic_step(
            robot, state.plant, u, load, dist.drawn_lag_blend(state.disturbance)
        )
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
    return new, u, error, measured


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
    return advance(controller, scenario, robot, plant, state, ref)[:3]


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
        disturbance=dist.draw(scenario, k_dist, duration, robot.ts),
        step=jnp.int32(0),
        diverged=jnp.bool_(False),
    )
