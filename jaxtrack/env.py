"""The trajectory-tracking environment of the hierarchy (paper section 3.2.1, docs/HYBRID.md).

One robot, on the :mod:`jaxtrack.rl.protocol` (``reset(key)``, ``step(state, action)``,
batched by :class:`jaxtrack.rl.wrappers.BatchedAutoReset`). One ``step`` is one decision
interval: the action is decoded once by the policy structure
(:mod:`jaxtrack.controllers.structures`) and held for ``decision_interval`` control
samples of :func:`jaxtrack.rollout.control_step` in a ``lax.scan``, so the limits, the
latency, the dynamic plant and the disturbance scenarios are the rollout's own.

* Observation: eq. 13 (13 values) through :func:`jaxtrack.tracking.observation`, from the
  MEASURED pose (noisy under noise), with the clipped error integral carried in the
  controller state (:func:`jaxtrack.controllers.policy.decision_observation`), then, with
  ``EnvConfig.history``, the last decisions' actions, commands and measured velocities.
* Reward: eq. 15-17 over the interval on the TRUE errors (:func:`interval_reward`).
* Episodes end by time limit (``truncated``: the critic keeps bootstrapping); a robot
  whose state turns non-finite or whose position error exceeds ``max_position_error``
  terminates with reward ``-divergence_penalty``.
* Domain randomisation per episode from the reset key (docs/HYBRID.md,
  "The environment"): a random training reference, a random initial offset and one of
  the five scenarios (as one superset scenario with per-robot magnitudes), and, under
  ``EnvConfig.plant``, the robot's true plant (``jaxtrack.plant_ranges``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack.controllers.policy import (
    decision_observation,
    held_controller,
    observation_size,
    push_history,
    take_decision,
)
from jaxtrack.controllers.registry import structure as make_structure
from jaxtrack.controllers.structures import Structure
from jaxtrack.env_config import EnvConfig
from jaxtrack.plant_ranges import PlantRanges
from jaxtrack.references import Reference, sample, training_reference
from jaxtrack.reward import TERMS, IntervalRecord, interval_reward
from jaxtrack.rollout import RobotState, control_step, init_robot, random_offsets
from jaxtrack.tracking import Measurement, error_rates

Array = jax.Array

__all__ = [
    "TERMS",
    "EnvConfig",
    "EnvState",
    "IntervalRecord",
    "TrackingEnv",
    "interval_reward",
    "measure_terms",
    "scenario_table",
]


@struct.dataclass
class EnvState:
    """One robot's episode (:mod:`jaxtrack.rl.protocol` fields first)."""

    obs: Array
    reward: Array
    terminated: Array
    truncated: Array
    info: dict
    robot: RobotState
    reference: Reference
    scenario: dist.Scenario
    command: Array
    decision: Array


def scenario_table(plant: PlantRanges | None = None) -> dist.Scenario:
    """The five scenarios as one superset scenario (all components on) whose leaves
    carry a leading axis of 5 (``disturbances.as_superset``), each drawing its true plant
    from ``plant`` (``None`` or the identity ranges: the nominal plant)."""
    ranges = None if plant is None or plant.is_identity else plant
    named = [dist.scenario(n).replace(plant_ranges=ranges) for n in dist.SCENARIOS]
    template = dist.union_flags(named)
    supersets = [dist.as_superset(s, template) for s in named]
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs, jnp.float32), *supersets)


class TrackingEnv:
    """The tracking environment for one robot (module docstring); ``structure`` is a
    :class:`jaxtrack.controllers.structures.Structure` or its name."""

    def __init__(self, config: EnvConfig | None = None, structure: Structure | str = "hybrid"):
        self.config = EnvConfig() if config is None else config
        if not isinstance(self.config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(self.config).__name__}.")
        self.robot = self.config.robot_params()
        self.structure = (
            make_structure(structure, self.robot) if isinstance(structure, str) else structure
        )
        if not isinstance(self.structure, Structure):
            raise ValueError(f"structure must be a Structure or a name, got {structure!r}.")
        self.action_size = int(self.structure.action_size)
        history = self.config.history or 0
        self.observation_size = observation_size(self.action_size, history)
        self.controller = held_controller(self.structure, self.robot, self.config.scales(), history)
        self.scenarios = scenario_table(self.config.plant)
        weights = np.asarray(self.config.scenario_weights, np.float64)
        self.scenario_probabilities = jnp.asarray(weights / weights.sum(), jnp.float32)
        self.episode_decisions = self.config.episode_decisions
        self.reference_pool = None
        if self.config.reference_pool:
            keys = jax.random.split(
                jax.random.key(self.config.reference_seed), self.config.reference_pool
            )
            draw = jax.jit(jax.vmap(lambda k: training_reference(k, self.robot)))
            self.reference_pool = draw(keys)

    # -- helpers ----------------------------------------------------------------------
    def _reference_at(self, reference: Reference, robot_state: RobotState):
        return sample(reference, robot_state.step.astype(jnp.float32) * self.robot.ts)

    def _observe(self, reference: Reference, scenario: dist.Scenario, rs: RobotState) -> Array:
        ref = self._reference_at(reference, rs)
        measured = dist.measure(scenario, rs.disturbance, rs.plant.pose, rs.step)
        measurement = Measurement(pose=measured, velocity=rs.plant.velocity)
        return decision_observation(
            rs.controller, measurement, ref, self.robot, self.config.scales()
        )

    def _info(self, terms: dict[str, Array], position_error: Array) -> dict[str, Array]:
        return {**terms, "position_error": position_error}

    # -- protocol ---------------------------------------------------------------------
    def episode_draws(self, key: Array) -> tuple[Reference, Array, dist.Scenario, Array]:
        """The randomised episode of ``key``: reference, initial offset ``(dx, dy,
        dtheta)``, scenario and the robot key of ``rollout.init_robot`` (its disturbance
        draws), so the same episode can be re-run with ``rollout.simulate``."""
        k_ref, k_offset, k_scenario, k_robot = jax.random.split(key, 4)
        if self.reference_pool is None:
            reference = training_reference(k_ref, self.robot)
        else:
            index = jax.random.randint(k_ref, (), 0, self.config.reference_pool)
            reference = jax.tree_util.tree_map(lambda x: x[index], self.reference_pool)
        offset = random_offsets(
            k_offset, 1, radius=self.config.offset_radius, heading=self.config.heading_offset
        )[0]
        index = jax.random.choice(k_scenario, len(dist.SCENARIOS), p=self.scenario_probabilities)
        scenario = jax.tree_util.tree_map(lambda x: x[index], self.scenarios)
        return reference, offset, scenario, k_robot

    def reset(self, key: Array) -> EnvState:
        """A new episode: random reference, offset and scenario from ``key``."""
        reference, offset, scenario, k_robot = self.episode_draws(key)
        rs = init_robot(
            self.controller,
            reference,
            scenario,
            self.robot,
            offset,
            k_robot,
            self.config.episode_seconds,
        )
        zero = jnp.zeros((), jnp.float32)
        terms = {name: zero for name in TERMS}
        return EnvState(
            obs=self._observe(reference, scenario, rs),
            reward=zero,
            terminated=zero,
            truncated=zero,
            info=self._info(terms, jnp.linalg.norm(offset[:2])),
            robot=rs,
            reference=reference,
            scenario=scenario,
            command=jnp.zeros((2,), jnp.float32),
            decision=jnp.int32(0),
        )

    def run_interval(self, state: EnvState, action: Array) -> tuple[RobotState, IntervalRecord]:
        """Hold ``action`` (decoded once) for one decision interval; the robot state after
        it and the :class:`IntervalRecord` of its samples."""
        held = take_decision(self.controller.params, state.robot.controller, action)
        rs = state.robot.replace(controller=held)

        def body(rs: RobotState, _: Any) -> tuple[RobotState, IntervalRecord]:
            ref = self._reference_at(state.reference, rs)
            velocity = rs.plant.velocity
            rs, u, error = control_step(
                self.controller, state.scenario, self.robot, "dynamic", rs, ref
            )
            rate = error_rates(error, velocity, ref)
            return rs, IntervalRecord(error=error, rate=rate, command=u, velocity=velocity)

        return jax.lax.scan(body, rs, None, length=self.config.decision_interval)

    def step(self, state: EnvState, action: Array) -> EnvState:
        """One decision interval with ``action`` in [-1, 1]^action_size."""
        rs, record = self.run_interval(state, action)
        held = push_history(self.controller.params, rs.controller, rs.plant.velocity)
        rs = rs.replace(controller=held)
        reward, terms = interval_reward(self.config, record, state.command, self.robot.ts)
        ref = self._reference_at(state.reference, rs)
        position_error = jnp.hypot(ref.x - rs.plant.pose[0], ref.y - rs.plant.pose[1])
        diverged = (
            rs.diverged
            | ~jnp.isfinite(reward)
            | ~(position_error <= self.config.max_position_error)
        )
        decision = state.decision + 1
        terminated = diverged.astype(jnp.float32)
        truncated = ((decision >= self.episode_decisions) & ~diverged).astype(jnp.float32)
        reward = jnp.where(diverged, -self.config.penalty, reward)
        clean = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)  # noqa: E731
        return state.replace(
            obs=self._observe(state.reference, state.scenario, rs),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            info=self._info({k: clean(v) for k, v in terms.items()}, clean(position_error)),
            robot=rs,
            command=clean(record.command[-1]),
            decision=decision,
        )


def measure_terms(
    config: EnvConfig, structure: Structure | str = "hybrid", episodes: int = 256, seed: int = 0
) -> dict[str, float]:
    """Mean per-step value of every unweighted reward term (:data:`TERMS`), of the
    reward and of the terminations, over ``episodes`` whole episodes of the ZERO action
    (for ``hybrid``: ``hybrid-fixed``), each from its own reset key."""
    env = TrackingEnv(config, structure)
    action = jnp.zeros((env.action_size,), jnp.float32)

    def episode(key: Array) -> dict[str, Array]:
        def body(state: EnvState, _: Any) -> tuple[EnvState, dict[str, Array]]:
            state = env.step(state, action)
            return state, {**state.info, "reward": state.reward, "terminated": state.terminated}

        _, out = jax.lax.scan(body, env.reset(key), None, length=env.episode_decisions)
        return out

    keys = jax.random.split(jax.random.key(seed), episodes)
    out = jax.jit(jax.vmap(episode))(keys)
    return {k: float(jnp.mean(v)) for k, v in out.items()}


def main() -> None:
    """``python -m jaxtrack.env``: the reward terms of the zero action (docs/HYBRID.md)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--structure", default="hybrid")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = EnvConfig()
    means = measure_terms(config, args.structure, args.episodes, args.seed)
    weights = {
        "position": -config.error_weight,
        "heading": -config.error_weight * config.heading_weight,
        "error": -config.error_weight,
        "rate": -config.rate_weight,
        "error_integral": -config.integral_weight,
        "command": -config.command_weight,
        "smoothness": -config.smoothness_weight,
        "safety": config.safety_weight,
        "efficiency": config.efficiency_weight,
    }
    print(
        f"zero action of {args.structure!r}, {args.episodes} episodes of "
        f"{config.episode_seconds} s (seed {args.seed}), per decision interval:\n"
    )
    print("| term | mean (unweighted) | weight | mean weighted |")
    print("|---|---:|---:|---:|")
    for name in TERMS:
        if name in ("position", "heading"):
            print(
                f"| ({name} part of error) | {means[name]:.4g} | {weights[name]:g} "
                f"| {weights[name] * means[name]:.4g} |"
            )
            continue
        print(
            f"| {name} | {means[name]:.4g} | {weights[name]:g} "
            f"| {weights[name] * means[name]:.4g} |"
        )
    print(
        f"\nmean reward {means['reward']:.4g}, mean position error "
        f"{means['position_error']:.4g} m, terminations per step {means['terminated']:.3g}"
    )


if __name__ == "__main__":
    main()
