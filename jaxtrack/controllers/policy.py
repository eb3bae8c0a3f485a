"""Decisions held between agent steps, and a trained actor as a controller (docs/HYBRID.md).

The agent decides every ``decision_interval`` control samples (paper section 3.2.1) and
holds its action in between. :func:`held_controller` is the one per-sample law both the
tracking environment (:mod:`jaxtrack.env`) and a trained policy run: it applies the
structure's command with the held decoded action and carries the integral of the
measured error (eq. 13). :func:`policy_controller` adds the decisions: at every
``decision_interval``-th sample it computes the eq. 13 observation
(:func:`decision_observation`, the environment's own), calls the actor and decodes its
action, so ``simulate`` and the evaluation treat a trained run like any baseline.

With a history of ``k`` decisions (``EnvConfig.history``; docs/HYBRID.md, "Observation
history") the observation also holds, for each of the last ``k`` decisions, its action, the
structure's last command of that interval and the measured body velocity at its end
(:class:`History`, :func:`push_history`), so that the policy can tell a lagged, delayed or
heavy robot from the nominal one; both the environment and :func:`policy_controller` keep it
in the held state, the same way.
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
class History:
    """The last decisions, newest first: ``rows[i]`` is ``[action, command / (v_max,
    w_max), measured velocity / (v_max, w_max)]`` of the decision ``i + 1`` back (zeros
    before the episode's first); ``action`` is the decision in force and ``command`` the
    structure's last command (m/s, rad/s), the parts of the next row."""

    rows: Array
    action: Array
    command: Array


def history_width(action_size: int) -> int:
    """Values per row of :class:`History`."""
    return action_size + 4


@struct.dataclass
class HeldState:
    """Per-robot state between decisions: the held decoded action, the structure's own
    controller state, the clipped integral of the measured error (m s, m s, rad s) and, with
    a history in the observation, the :class:`History` (``None`` without)."""

    decoded: Any
    inner: Any
    integral: Array
    history: History | None = None


@struct.dataclass
class HeldParams:
    structure: Structure
    scales: ObservationScales = struct.field(pytree_node=False)
    ts: float = struct.field(pytree_node=False)
    history: int = struct.field(pytree_node=False, default=0)
    limits: tuple[float, float] = struct.field(pytree_node=False, default=(1.0, 1.0))


def _held_init(params: HeldParams, key: Array) -> HeldState:
    size = params.structure.action_size
    history = None
    if params.history:
        history = History(
            rows=jnp.zeros((params.history, history_width(size)), jnp.float32),
            action=jnp.zeros((size,), jnp.float32),
            command=jnp.zeros((2,), jnp.float32),
        )
    return HeldState(
        decoded=params.structure.decode(jnp.zeros((size,))),
        inner=params.structure.init(key),
        integral=jnp.zeros((3,), jnp.float32),
        history=history,
    )


def take_decision(params: HeldParams, state: HeldState, action: Array) -> HeldState:
    """``state`` holding ``action`` (decoded) from now on, remembered for the history."""
    state = state.replace(decoded=params.structure.decode(action))
    if state.history is None:
        return state
    return state.replace(history=state.history.replace(action=jnp.asarray(action, jnp.float32)))


def push_history(
    params: HeldParams, state: HeldState, velocity: Array, push: Array | bool = True
) -> HeldState:
    """At the end of a decision interval: its row (the action held, the last command and
    the measured ``velocity`` now, both scaled by the limits) becomes the newest, where
    ``push`` (a traced flag: no interval has ended before an episode's first decision)."""
    h = state.history
    if h is None:
        return state
    limits = jnp.asarray(params.limits, jnp.float32)
    row = jnp.concatenate([h.action, h.command / limits, velocity / limits])
    row = jnp.where(jnp.isfinite(row), row, 0.0)
    rows = jnp.concatenate([row[None], h.rows[:-1]], axis=0)
    return state.replace(history=h.replace(rows=jnp.where(push, rows, h.rows)))


def held_apply(
    params: HeldParams, state: HeldState, measurement: Measurement, ref: ReferenceSample
) -> tuple[Array, HeldState]:
    """One control sample with the held decision; the error integral advances by
    ``Ts e`` (anti-wind-up clipped, :func:`jaxtrack.tracking.clip_integral`)."""
    error = tracking_error(measurement.pose, ref)
    u, inner = params.structure.command(state.decoded, state.inner, measurement, ref)
    integral = clip_integral(state.integral + params.ts * error, params.scales)
    state = state.replace(inner=inner, integral=integral)
    if state.history is not None:
        state = state.replace(history=state.history.replace(command=u))
    return u, state


def held_controller(
    structure: Structure,
    robot: RobotParams,
    scales: ObservationScales | None = None,
    history: int = 0,
) -> Controller:
    """The per-sample law of ``structure`` with a held decision (initially the zero
    action's); the environment sets it at every decision (:func:`take_decision`) and,
    with ``history`` decisions in the observation, keeps the :class:`History`."""
    scales = ObservationScales() if scales is None else scales
    params = HeldParams(
        structure=structure,
        scales=scales,
        ts=float(robot.ts),
        history=int(history),
        limits=(float(robot.v_max), float(robot.w_max)),
    )
    return Controller(params, _held_init, held_apply, f"held-{structure.name}")


def observation_size(action_size: int, history: int = 0) -> int:
    """Length of :func:`decision_observation`: eq. 13's 13 values and the history."""
    return 13 + history * history_width(action_size)


def decision_observation(
    state: HeldState,
    measurement: Measurement,
    ref: ReferenceSample,
    robot: RobotParams,
    scales: ObservationScales,
) -> Array:
    """Eq. 13 (13 values, scaled by :func:`jaxtrack.tracking.observation`) from the
    measured pose and velocities and the error integral of ``state``, then its history's
    rows, newest first; non-finite entries (a diverged robot) become 0."""
    error = tracking_error(measurement.pose, ref)
    rates = error_rates(error, measurement.velocity, ref)
    obs = observation(error, rates, state.integral, ref, robot, scales)
    if state.history is not None:
        obs = jnp.concatenate([obs, state.history.rows.reshape(-1)])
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
    decide = state.sample % params.decision_interval == 0

    def new_decision(h: HeldState) -> HeldState:
        # the interval that ends now becomes the history's newest row (none before the first)
        h = push_history(params.held, h, measurement.velocity, state.sample > 0)
        obs = decision_observation(h, measurement, ref, params.robot, params.held.scales)
        return take_decision(params.held, h, params.actor_apply(params.actor_params, obs))

    held = jax.lax.cond(decide, new_decision, lambda h: h, state.held)
    u, held = held_apply(params.held, held, measurement, ref)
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
    (decision interval, observation scales, history, robot)."""
    robot = env_config.robot_params()
    history = env_config.history or 0
    held = held_controller(structure, robot, env_config.scales(), history).params
    params = PolicyParams(
        held=held,
        actor_params=actor_params,
        robot=robot,
        actor_apply=actor_apply,
        decision_interval=int(env_config.decision_interval),
    )
    return Controller(params, _policy_init, _policy_apply, f"policy-{structure.name}")
