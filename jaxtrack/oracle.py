"""The oracle plan: the best open-loop command sequence found with full foresight
(docs/BOUNDS.md, "The oracle plan").

Per robot, the command sequence that minimises the RMSE, found by gradient descent
(optax's Adam) through the rollout's own differentiable dynamic plant
(:func:`jaxtrack.robot.actuate` then :func:`jaxtrack.robot.dynamic_step`, nominal load),
all robots at once. Commands are parameterised so that every actuator limit (eq. 11-12)
holds by construction: ``u_k = clip(u_{k-1} + (a_max, alpha_max) Ts sin(z_k), -limit,
limit)`` from ``u_{-1} = 0`` (``sin`` rather than ``tanh`` so that a warm start at the
rate limit inverts exactly). It is an achievable level, not a bound: it finds local
optima, warm-started from the commands of the best baseline rollout of each robot.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxtrack import metrics
from jaxtrack.checks import positive_int, positive_seconds
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.base import Controller
from jaxtrack.references import Reference, sample
from jaxtrack.robot import (
    RobotParams,
    actuate,
    actuator_init,
    dynamic_step,
    nominal_load,
    plant_init,
    validate_robot,
)
from jaxtrack.rollout import initial_pose, simulate

Array = jax.Array

#: Baselines whose rollouts warm-start the plan (the best one per robot).
WARM_START = ("kanayama", "smc", "lqr")
#: Adam steps and learning rate (on the ``sin`` parameters).
STEPS = 300
LEARNING_RATE = 0.002


@struct.dataclass
class OraclePlan:
    """Per robot: the planned commands ``(robots, steps, 2)`` (admissible, so ``actuate``
    passes them unchanged), their RMSE measured by :func:`jaxtrack.rollout.simulate` (m)
    and the warm start's RMSE (m)."""

    commands: Array
    rmse: Array
    warm_start_rmse: Array


def commands_from_parameters(robot: RobotParams, z: Array) -> Array:
    """Admissible applied commands ``(steps, 2)`` from free parameters ``z``."""
    step = jnp.array([robot.a_max, robot.alpha_max], jnp.float32) * robot.ts
    limit = jnp.array([robot.v_max, robot.w_max], jnp.float32)

    def body(u_prev, zk):
        u = jnp.clip(u_prev + step * jnp.sin(zk), -limit, limit)
        return u, u

    return jax.lax.scan(body, jnp.zeros(2, jnp.float32), z)[1]


def parameters_from_commands(robot: RobotParams, commands: Array) -> Array:
    """The inverse of :func:`commands_from_parameters` for admissible commands."""
    step = jnp.array([robot.a_max, robot.alpha_max], jnp.float32) * robot.ts
    previous = jnp.concatenate([jnp.zeros((1, 2), commands.dtype), commands[:-1]])
    return jnp.arcsin(jnp.clip((commands - previous) / step, -1.0, 1.0))


def mean_square_error(robot: RobotParams, reference: Reference, offset: Array, z: Array) -> Array:
    """``RMSE^2`` of one robot driven open loop by the commands of ``z``: the rollout's
    loop (error at ``t_k`` before the ``k``-th step, then actuate and the dynamic plant)."""
    commands = commands_from_parameters(robot, z)
    load = nominal_load(robot)

    def body(carry, inputs):
        plant, act = carry
        k, u_raw = inputs
        ref = sample(reference, k * robot.ts)
        error = jnp.sum((plant.pose[:2] - ref.pose[:2]) ** 2)
        u, act = actuate(robot, act, u_raw)
        return (dynamic_step(robot, plant, u, load), act), error

    init = (plant_init(initial_pose(reference, offset)), actuator_init(robot))
    steps = jnp.arange(commands.shape[0], dtype=jnp.float32)
    return jnp.mean(jax.lax.scan(body, init, (steps, commands))[1])


def replay(commands: Array) -> Controller:
    """A controller that plays back ``commands`` ``(robots, steps, 2)`` (batched)."""

    def init(params, key):
        del params, key
        return jnp.int32(0)

    def apply(params, step, measurement, ref):
        del measurement, ref
        return params[jnp.minimum(step, params.shape[0] - 1)], step + 1

    return Controller(commands, init, apply, "oracle")


@partial(jax.jit, static_argnames=("steps",))
def _optimise(robot, reference, offsets, z0, steps: int):
    optimiser = optax.adam(LEARNING_RATE)
    loss = jax.vmap(mean_square_error, in_axes=(None, None, 0, 0))

    def total(z):
        values = loss(robot, reference, offsets, z)
        return jnp.sum(values), values

    def body(carry, _):
        z, state, best_z, best = carry
        (_, values), grad = jax.value_and_grad(total, has_aux=True)(z)
        improved = values < best
        best_z = jnp.where(improved[:, None, None], z, best_z)
        best = jnp.minimum(values, best)
        updates, state = optimiser.update(grad, state)
        return (optax.apply_updates(z, updates), state, best_z, best), None

    init = (z0, optimiser.init(z0), z0, jnp.full(z0.shape[0], jnp.inf, jnp.float32))
    (z, _, best_z, best), _ = jax.lax.scan(body, init, None, length=steps)
    final = loss(robot, reference, offsets, z)
    return jnp.where((final < best)[:, None, None], z, best_z)


def oracle_plan(
    reference: Reference,
    offsets: Array,
    robot: RobotParams | None = None,
    duration: float = 60.0,
    steps: int = STEPS,
) -> OraclePlan:
    """The oracle plan for robots starting at rest at the reference's start plus
    ``offsets`` ``(robots, 3)`` (as ``simulate``'s ``initial_offset``), nominal scenario."""
    robot = RobotParams() if robot is None else robot
    validate_robot(robot)
    duration = positive_seconds(duration, "duration")
    steps = positive_int(steps, "steps")
    offsets = jnp.asarray(offsets, jnp.float32)
    if offsets.ndim != 2 or offsets.shape[1] != 3 or offsets.shape[0] < 1:
        raise ValueError(f"offsets must have shape (robots, 3), got shape {tuple(offsets.shape)}.")
    if not bool(jnp.all(jnp.isfinite(offsets))):
        raise ValueError("offsets must be finite.")
    robots = offsets.shape[0]

    def measure(commands):
        rollout = simulate(
            replay(commands),
            reference,
            duration,
            initial_offset=offsets,
            robots=robots,
            robot=robot,
            batched_controller=True,
        )
        return np.asarray(metrics.summarize(rollout)["rmse"])

    best_rmse, best_commands = None, None
    for name in WARM_START:
        rollout = simulate(
            REGISTRY[name](),
            reference,
            duration,
            initial_offset=offsets,
            robots=robots,
            robot=robot,
        )
        rmse = np.asarray(metrics.summarize(rollout)["rmse"])
        if best_rmse is None:
            best_rmse, best_commands = rmse, rollout.command
        else:
            better = rmse < best_rmse
            best_rmse = np.where(better, rmse, best_rmse)
            best_commands = jnp.where(better[:, None, None], rollout.command, best_commands)
    z0 = jax.vmap(parameters_from_commands, in_axes=(None, 0))(robot, best_commands)
    z = _optimise(robot, reference, offsets, z0, steps)
    commands = jax.vmap(commands_from_parameters, in_axes=(None, 0))(robot, z)
    return OraclePlan(commands=commands, rmse=measure(commands), warm_start_rmse=best_rmse)
