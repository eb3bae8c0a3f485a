"""Decisions held between agent steps, and a trained actor as a controller (docs/HYBRID.md).

The agent decides every ``decision_interval`` control samples (paper section 3.2.1) and
holds its action in between. :func:`held_controller` is the one per-sample law both the
tracking environment (:mod:`jaxtrack.env`) and a trained policy run: it applies the
structure's command with the held decoded action and carries the integral of the
measured error (eq. 13). :func:`policy_controller` adds the decisions: at every
``decision_interval``-th sample it computes the eq. 13 observation
(:func:`decision_observation`, the environment's own), calls the actor and decodes its
action, so ``simulate`` and the evaluation treat a trained run like any baseline.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.structures import Structure
from jaxtrack.references import ReferenceSample
from jaxtrack.robot import RobotParams
from jaxtrack.tracking import (
    Measurement,
    ObservationScales,
    clip_integral,
    error_rates,
    observation,
    tracking_error,
)

Array = jax.Array


@struct.dataclass
class HeldState:
    """Per-robot state between decisions: the held decoded action, the structure's own
    controller state and the clipped integral of the measured error (m s, m s, rad s)."""

    decoded: Any
    inner: Any
    integral: Array


@struct.dataclass
class HeldParams:
    structure: Structure
    scales: ObservationScales = struct.field(pytree_node=False)
    ts: float = struct.field(pytree_node=False)


def _held_init(params: HeldParams, key: Array) -> HeldState:
    return HeldState(
        decoded=params.structure.decode(jnp.zeros((params.structure.action_size,))),
        inner=params.structure.init(key),
        integral=jnp.zeros((3,), jnp.float32),
    )


def held_apply(
    params: HeldParams, state: HeldState, measurement: Measurement, ref: ReferenceSample
) -> tuple[Array, HeldState]:
    """One control sample with the held decision; the error integral advances by
    ``Ts e`` (anti-wind-up clipped, :func:`jaxtrack.tracking.clip_integral`)."""
    error = tracking_error(measurement.pose, ref)
    u, inner = params.structure.command(state.decoded, state.inner, measurement, ref)
    integral = clip_integral(state.integral + params.ts * error, params.scales)
    return u, state.replace(inner=inner, integral=integral)


def held_controller(
    structure: Structure, robot: RobotParams, scales: ObservationScales | None = None
) -> Controller:
    """The per-sample law of ``structure`` with a held decision (initially the zero
    action's); the environment sets ``state.decoded`` at every decision."""
    scales = ObservationScales() if scales is None else scales
    params = HeldParams(structure=structure, scales=scales, ts=float(robot.ts))
    return Controller(params, _held_init, held_apply, f"held-{structure.name}")


def decision_observation(
    integral: Array,
    measurement: Measurement,
    ref: ReferenceSample,
    robot: RobotParams,
    scales: ObservationScales,
) -> Array:
    """Eq. 13 (13 values, scaled by :func:`jaxtrack.tracking.observation`) from the
    measured pose and velocities; non-finite entries (a diverged robot) become 0."""
    error = tracking_error(measurement.pose, ref)
    rates = error_rates(error, measurement.velocity, ref)
    obs = observation(error, rates, integral, ref, robot, scales)
    return jnp.where(jnp.isfinite(obs), obs, 0.0)


@struct.dataclass
class PolicyParams:
    held: HeldParams
    actor_params: Any
    robot: RobotParams
    actor_apply: Callable[[Any, Array], Array] = struct.field(pytree_node=False)
    decision_interval: int = struct.field(pytree_node=False)


@struct.dataclass
class PolicyState:
    held: HeldState
    sample: Array


def _policy_init(params: PolicyParams, key: Array) -> PolicyState:
    return PolicyState(held=_held_init(params.held, key), sample=jnp.int32(0))


def _policy_apply(
    params: PolicyParams, state: PolicyState, measurement: Measurement, ref: ReferenceSample
) -> tuple[Array, PolicyState]:
    held = state.held
    decide = state.sample % params.decision_interval == 0

    def new_decision(h: HeldState) -> Any:
        obs = decision_observation(h.integral, measurement, ref, params.robot, params.held.scales)
        action = params.actor_apply(params.actor_params, obs)
        return params.held.structure.decode(action)

    decoded = jax.lax.cond(decide, new_decision, lambda h: h.decoded, held)
    u, held = held_apply(params.held, held.replace(decoded=decoded), measurement, ref)
    return u, PolicyState(held=held, sample=state.sample + 1)


def policy_controller(
    structure: Structure,
    actor_apply: Callable[[Any, Array], Array],
    actor_params: Any,
    env_config: Any,
) -> Controller:
    """A controller that runs ``actor_apply(actor_params, obs)`` (an actor of
    :mod:`jaxtrack.rl.networks`) every ``env_config.decision_interval`` samples on the
    environment's observation and holds the decoded action in between.

    ``env_config`` is the :class:`jaxtrack.env.EnvConfig` the actor was trained with
    (decision interval, observation scales, robot)."""
    robot = env_config.robot_params()
    held = held_controller(structure, robot, env_config.scales()).params
    params = PolicyParams(
        held=held,
        actor_params=actor_params,
        robot=robot,
        actor_apply=actor_apply,
        decision_interval=int(env_config.decision_interval),
    )
    return Controller(params, _policy_init, _policy_apply, f"policy-{structure.name}")
