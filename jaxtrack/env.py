"""The trajectory-tracking environment of the hierarchy (paper section 3.2.1, docs/HYBRID.md).

One robot, on the :mod:`jaxtrack.rl.protocol` (``reset(key)``, ``step(state, action)``,
batched by :class:`jaxtrack.rl.wrappers.BatchedAutoReset`). One ``step`` is one decision
interval: the action is decoded once by the policy structure
(:mod:`jaxtrack.controllers.structures`) and held for ``decision_interval`` control
samples of :func:`jaxtrack.rollout.control_step` in a ``lax.scan``, so the limits, the
latency, the dynamic plant and the disturbance scenarios are the rollout's own.

* Observation: eq. 13 (13 values) through :func:`jaxtrack.tracking.observation`, from the
  MEASURED pose (noisy under noise), with the clipped error integral carried in the
  controller state (:func:`jaxtrack.controllers.policy.decision_observation`).
* Reward: eq. 15-17 over the interval on the TRUE errors (:func:`interval_reward`).
* Episodes end by time limit (``truncated``: the critic keeps bootstrapping); a robot
  whose state turns non-finite or whose position error exceeds ``max_position_error``
  terminates with reward ``-divergence_penalty``.
* Domain randomisation per episode from the reset key (docs/HYBRID.md,
  "The environment"): a random training reference, a random initial offset and one of
  the five scenarios (as one superset scenario with per-robot magnitudes).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import disturbances as dist
from jaxtrack.controllers.policy import decision_observation, held_controller
from jaxtrack.controllers.structures import Structure
from jaxtrack.controllers.structures import structure as make_structure
from jaxtrack.references import Reference, sample, training_reference
from jaxtrack.robot import RobotParams, validate_robot
from jaxtrack.rollout import RobotState, control_step, init_robot, random_offsets
from jaxtrack.tracking import Measurement, ObservationScales, error_rates

Array = jax.Array

#: The info entries of every :class:`EnvState` (reward terms before weighting).
TERMS = (
    "position",
    "heading",
    "error",
    "rate",
    "error_integral",
    "command",
    "smoothness",
    "safety",
    "efficiency",
)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Every setting of the tracking environment, with its default (the measurements
    behind the defaults are in docs/HYBRID.md, "Reward")."""

    decision_interval: int = 10
    """Control samples per agent decision (10 x Ts = 0.1 s)."""
    episode_seconds: float = 30.0
    """Episode length (s); the end is a truncation."""
    reference_pool: int = 4096
    """Training references drawn once, at construction, from ``reference_seed``; each
    episode picks one from its reset key. 0: a fresh ``training_reference`` draw at every
    reset (a draw costs about as much as 16 environment steps; docs/HYBRID.md, "Speed")."""
    reference_seed: int = 0
    """Seed of the reference pool."""
    offset_radius: float = 0.4
    """Initial position offset: uniform in a disc of this radius (m) around the start."""
    heading_offset: float = 0.4
    """Initial heading offset: uniform in +- this (rad)."""
    scenario_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)
    """Relative frequency of nominal, force, params, noise, combined episodes."""
    heading_weight: float = 0.1
    """c in |e|^2 = e1^2 + e2^2 + c e3^2 (m^2/rad^2), the norm of eq. 15."""
    error_weight: float = 120.0
    """a1 of eq. 15, on the interval mean of |e|^2 (1/m^2)."""
    rate_weight: float = 1.5
    """a2, on the interval mean of |de|^2 (s^2/m^2)."""
    integral_weight: float = 0.0
    """a3, on the integral of |e|^2 over the interval (1/(m^2 s))."""
    command_weight: float = 0.0
    """a4, on the interval mean of |u|^2."""
    smoothness_weight: float = 0.05
    """a5, on the interval mean of |du/dt|^2 of the applied command."""
    safety_weight: float = 0.0
    """a6, on the interval mean of R_safety (eq. 16)."""
    efficiency_weight: float = 0.0
    """a7, on R_efficiency (eq. 17)."""
    safety_beta: tuple[float, float] = (100.0, 1.0)
    """b1, b2 of eq. 16."""
    safe_velocity: tuple[float, float] = (0.2, 1.0)
    """v_safe (m/s), w_safe (rad/s) of eq. 16."""
    efficiency_gamma: float = 1.0
    """g1 of eq. 17: R_efficiency = -g1 int (v^2 + w^2) dt over the interval."""
    max_position_error: float = 1.0
    """A position error beyond this (m) ends the episode as diverged."""
    divergence_penalty: float | None = None
    """Reward of the transition in which the robot diverged (negated); ``None``: the
    discounted cost of staying at the threshold for ever, ``a1 d_max^2 / (1 - 0.99)``."""
    error_scale: tuple[float, float, float] = (0.3, 0.3, 0.5)
    """Observation scales of e (m, m, rad), see tracking.ObservationScales."""
    rate_scale: tuple[float, float, float] = (0.3, 0.3, 1.0)
    """Observation scales of de (m/s, m/s, rad/s)."""
    integral_clip: float = 1.0
    """Anti-wind-up clip and scale of the error integral (m s, rad s)."""
    robot: RobotParams = RobotParams()
    """The simulated robot (Table 1's TurtleBot3 Waffle Pi by default; e.g.
    --env.robot.mass 2.4 trains for another configuration, which evaluate.py then refuses,
    as its baselines and cells are the default robot's)."""

    def __post_init__(self) -> None:
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"robot must be a RobotParams, got {type(self.robot).__name__}.")
        validate_robot(self.robot)
        for name in ("decision_interval",):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        for name in ("reference_pool", "reference_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}.")
        positive = ("episode_seconds", "max_position_error", "integral_clip")
        non_negative = (
            "offset_radius",
            "heading_offset",
            "error_weight",
            "rate_weight",
            "integral_weight",
            "command_weight",
            "smoothness_weight",
            "safety_weight",
            "efficiency_weight",
            "efficiency_gamma",
            "heading_weight",
        )
        for name in positive + non_negative:
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and math.isfinite(value) and (value > 0 if name in positive else value >= 0)
            if not ok:
                bound = "> 0" if name in positive else ">= 0"
                raise ValueError(f"{name} must be a finite number {bound}, got {value!r}.")
        for name, size in (
            ("scenario_weights", len(dist.SCENARIOS)),
            ("safety_beta", 2),
            ("safe_velocity", 2),
            ("error_scale", 3),
            ("rate_scale", 3),
        ):
            values = np.asarray(getattr(self, name), np.float64)
            if values.shape != (size,) or not np.all(np.isfinite(values)) or np.any(values < 0):
                raise ValueError(
                    f"{name} must be {size} finite numbers >= 0, got {getattr(self, name)!r}."
                )
        penalty = self.divergence_penalty
        if penalty is not None and not (
            isinstance(penalty, int | float) and math.isfinite(penalty) and penalty >= 0
        ):
            raise ValueError(
                f"divergence_penalty must be None or a finite number >= 0, got {penalty!r}."
            )
        if sum(self.scenario_weights) <= 0:
            raise ValueError("scenario_weights must not all be zero.")
        if min(self.error_scale + self.rate_scale) <= 0:
            raise ValueError("error_scale and rate_scale must be positive.")
        if self.episode_decisions < 1:
            raise ValueError(
                f"episode_seconds ({self.episode_seconds}) is shorter than one decision "
                f"interval ({self.decision_seconds} s)."
            )

    @property
    def penalty(self) -> float:
        """The divergence penalty in force (see ``divergence_penalty``)."""
        if self.divergence_penalty is not None:
            return float(self.divergence_penalty)
        return self.error_weight * self.max_position_error**2 / (1 - 0.99)

    @property
    def decision_seconds(self) -> float:
        """One decision interval in seconds."""
        return self.decision_interval * self.robot_params().ts

    @property
    def episode_decisions(self) -> int:
        """Decisions per episode."""
        return int(round(self.episode_seconds / self.decision_seconds))

    def robot_params(self) -> RobotParams:
        """The simulated robot (``robot``)."""
        return self.robot

    def scales(self) -> ObservationScales:
        """The observation scales of eq. 13."""
        return ObservationScales(
            error=tuple(float(x) for x in self.error_scale),
            rate=tuple(float(x) for x in self.rate_scale),
            integral_clip=float(self.integral_clip),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable settings."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(self).items()}
        d["robot"] = dataclasses.asdict(self.robot)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnvConfig:
        """Inverse of :meth:`to_dict` (a run written before ``robot`` existed has the
        default robot)."""
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if "robot" in d:
            d["robot"] = RobotParams(**d["robot"])
        return cls(**d)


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


@struct.dataclass
class IntervalRecord:
    """The samples of one decision interval: the TRUE error before each sample (eq. 6),
    its rates (eq. 7-9, true velocities), the applied command and the true velocity."""

    error: Array
    rate: Array
    command: Array
    velocity: Array


def interval_reward(
    config: EnvConfig, record: IntervalRecord, previous_command: Array, ts: float
) -> tuple[Array, dict[str, Array]]:
    """Eq. 15-17 over one interval of ``n`` samples (docs/HYBRID.md, "Reward"):

    ``R = -a1 <|e|^2> - a2 <|de|^2> - a3 sum |e|^2 Ts - a4 <|u|^2> - a5 <|du/dt|^2>
    + a6 <R_safety> + a7 R_efficiency``, with ``<.>`` the mean over the samples,
    ``du/dt = (u_k - u_{k-1})/Ts`` (``u_{-1}`` = ``previous_command``),
    ``R_safety = exp(-b1 (|v| - v_safe)^2) exp(-b2 (|w| - w_safe)^2)`` and
    ``R_efficiency = -g1 sum (v^2 + w^2) Ts`` on the true body velocities, and
    ``|e|^2 = e1^2 + e2^2 + c e3^2`` (``c`` = ``heading_weight``).
    Returns the reward and the unweighted terms (:data:`TERMS`)."""
    p2 = record.error[:, 0] ** 2 + record.error[:, 1] ** 2
    h2 = record.error[:, 2] ** 2
    e2 = p2 + config.heading_weight * h2
    commands = jnp.concatenate([previous_command[None], record.command], axis=0)
    du = (commands[1:] - commands[:-1]) / ts
    v, w = jnp.abs(record.velocity[:, 0]), jnp.abs(record.velocity[:, 1])
    b1, b2 = config.safety_beta
    v_safe, w_safe = config.safe_velocity
    safety = jnp.exp(-b1 * (v - v_safe) ** 2) * jnp.exp(-b2 * (w - w_safe) ** 2)
    terms = {
        "position": jnp.mean(p2),
        "heading": jnp.mean(h2),
        "error": jnp.mean(e2),
        "rate": jnp.mean(jnp.sum(record.rate**2, axis=-1)),
        "error_integral": jnp.sum(e2) * ts,
        "command": jnp.mean(jnp.sum(record.command**2, axis=-1)),
        "smoothness": jnp.mean(jnp.sum(du**2, axis=-1)),
        "safety": jnp.mean(safety),
        "efficiency": -config.efficiency_gamma * jnp.sum(v**2 + w**2) * ts,
    }
    reward = (
        -config.error_weight * terms["error"]
        - config.rate_weight * terms["rate"]
        - config.integral_weight * terms["error_integral"]
        - config.command_weight * terms["command"]
        - config.smoothness_weight * terms["smoothness"]
        + config.safety_weight * terms["safety"]
        + config.efficiency_weight * terms["efficiency"]
    )
    return reward, terms


def scenario_table() -> dist.Scenario:
    """The five scenarios as one superset scenario (all components on) whose leaves
    carry a leading axis of 5 (``disturbances.as_superset``)."""
    named = [dist.scenario(n) for n in dist.SCENARIOS]
    template = dist.union_flags(named)
    supersets = [dist.as_superset(s, template) for s in named]
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs, jnp.float32), *supersets)


class TrackingEnv:
    """The tracking environment for one robot (module docstring); ``structure`` is a
    :class:`jaxtrack.controllers.structures.Structure` or its name."""

    observation_size: int = 13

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
        self.controller = held_controller(self.structure, self.robot, self.config.scales())
        self.scenarios = scenario_table()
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
            rs.controller.integral, measurement, ref, self.robot, self.config.scales()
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
        decoded = self.structure.decode(action)
        rs = state.robot.replace(controller=state.robot.controller.replace(decoded=decoded))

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
