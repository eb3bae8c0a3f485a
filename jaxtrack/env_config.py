"""The settings of the tracking environment (:class:`EnvConfig`; docs/HYBRID.md,
"The environment" and "Reward"): decision interval, episode length, reference pool,
domain randomisation, the weights of eq. 15-17, the observation scales of eq. 13 and the
simulated robot, each checked at construction (one sentence per bad value).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxtrack import disturbances as dist
from jaxtrack.checks import is_int, number_in_range, positive_int
from jaxtrack.plant_ranges import PlantRanges
from jaxtrack.robot import RobotParams, validate_robot
from jaxtrack.tracking import ObservationScales


def _check_number(value: Any, name: str, bound: str, alternative: str = "") -> None:
    """One sentence unless ``value`` is a finite Python ``int`` or ``float`` (not a bool,
    not a string, which :func:`~jaxtrack.checks.number_in_range` would parse) ``bound``
    (``"> 0"`` or ``">= 0"``)."""
    allowed = f"{alternative}a finite number {bound}"
    if not isinstance(value, int | float):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    number_in_range(value, name, 0.0, low_open=bound == "> 0", allowed=allowed)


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
    history: int | None = None
    """Decisions of history in the observation (their actions, last commands and measured
    velocities; docs/HYBRID.md, "Observation history"), 1 to ``episode_decisions``;
    ``None``: eq. 13 alone."""
    plant: PlantRanges = PlantRanges()
    """Plant randomisation: the ranges of each episode's true actuator lag, latency, mass,
    inertia, friction and noise (docs/HYBRID.md, "Plant randomisation"); the identity
    ranges train on the nominal plant."""

    def __post_init__(self) -> None:
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"robot must be a RobotParams, got {type(self.robot).__name__}.")
        if not isinstance(self.plant, PlantRanges):
            raise ValueError(f"plant must be a PlantRanges, got {type(self.plant).__name__}.")
        validate_robot(self.robot)
        object.__setattr__(
            self, "decision_interval", positive_int(self.decision_interval, "decision_interval")
        )
        for name in ("reference_pool", "reference_seed"):
            value = getattr(self, name)
            if not (is_int(value) and value >= 0):
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}.")
            object.__setattr__(self, name, int(value))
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
            _check_number(getattr(self, name), name, "> 0" if name in positive else ">= 0")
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
        if self.divergence_penalty is not None:
            _check_number(self.divergence_penalty, "divergence_penalty", ">= 0", "None or ")
        if sum(self.scenario_weights) <= 0:
            raise ValueError("scenario_weights must not all be zero.")
        if min(self.error_scale + self.rate_scale) <= 0:
            raise ValueError("error_scale and rate_scale must be positive.")
        if self.episode_decisions < 1:
            raise ValueError(
                f"episode_seconds ({self.episode_seconds}) is shorter than one decision "
                f"interval ({self.decision_seconds} s)."
            )
        if self.history is not None:
            if not (is_int(self.history) and 1 <= self.history <= self.episode_decisions):
                raise ValueError(
                    f"history must be None (eq. 13 alone) or a number of decisions from 1 to "
                    f"the episode's {self.episode_decisions}, got {self.history!r}."
                )
            object.__setattr__(self, "history", int(self.history))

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
        d["plant"] = self.plant.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnvConfig:
        """Inverse of :meth:`to_dict`; also takes a partial dict, whose ``robot`` and
        ``plant`` may be given as dicts or as objects (a run written before ``robot`` or
        ``plant`` existed has the default robot and the nominal plant, which is what it
        trained on)."""
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if isinstance(d.get("robot"), dict):
            d["robot"] = RobotParams(**d["robot"])
        if isinstance(d.get("plant"), dict):
            d["plant"] = PlantRanges.from_dict(d["plant"])
        return cls(**d)
