"""Disturbance scenarios of the paper's section 5.4, sampled per robot.

A :class:`Scenario` holds the magnitudes (pytree leaves) and which components are on
(static flags, so a component that is off costs nothing). Per robot, :func:`draw`
samples one realisation from a key: the true mass and inertia scales, the impulse
schedule and the measurement-noise key. Inside the rollout, :func:`body_load` gives the
force and moment on the true plant at time ``t`` and :func:`measure` the noisy pose.

Defaults (section 5.4; docs/DESIGN.md, "Scenarios"):

* ``force``: 5 N in a uniformly random world direction, held 0.1 s, at intervals drawn
  from U[2, 3] s, acting at a lateral offset from U[-0.1, 0.1] m. The component along
  the heading accelerates the robot, the offset gives the yaw moment ``-offset F_long``,
  the lateral component is taken by the no-slip constraint.
* ``params``: true mass and inertia each scaled by U[0.8, 1.2]; the controllers and
  the low-level loop keep the nominal values.
* ``noise``: Gaussian on the measured pose, 0.05 m on x and y, 0.1 rad on theta.
* ``combined``: all three.

Stress cells beyond the paper (docs/EVALUATION.md, "Stress cells"), :data:`STRESS_SCENARIOS`:
the true plant differs from the one every controller and its gains were designed and tuned
for, and nothing is re-tuned:

* ``latency-2``, ``latency-5``: the command reaches the robot 2 or 5 samples late
  (``latency_steps``, added to the robot's own, ``robot.actuate``).
* ``lag``: a first-order actuator lag of 0.1 s before the velocity loop
  (``actuator_lag``, ``robot.lagged_command``).
* ``heavy``: true mass and yaw inertia 1.3 x nominal (``mass_factor``,
  ``inertia_factor``); the low-level loop keeps the nominal values.

These changes are static (:attr:`Scenario.plant_change`; :func:`true_robot` gives the robot
the plant runs as), so each distinct one compiles its own rollout.

Plant randomisation (training; docs/HYBRID.md, "Plant randomisation"): a scenario with
``plant_ranges`` (:class:`jaxtrack.plant_ranges.PlantRanges`, static) draws each robot's
lag, extra latency, mass, inertia, friction and noise factors per episode
(:attr:`DisturbanceDraw.plant`), on top of its own components.

The ``force`` and ``params`` components act on the dynamic plant only.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.plant_ranges import PlantDraw, PlantRanges, draw_plant
from jaxtrack.robot import BodyLoad, RobotParams, wrap_angle

Array = jax.Array


@struct.dataclass
class Scenario:
    """Disturbance magnitudes (leaves) and the components that are on (static).

    The true mass is ``mass_factor`` times nominal, and under ``params`` also times
    ``1 + param_spread u``, ``u`` uniform in [-1, 1] per robot (likewise the inertia with
    ``inertia_factor``).
    ``latency_steps`` (samples) and ``actuator_lag`` (s) change the true actuators
    (:func:`true_robot`). These four are static (:attr:`plant_change`), not leaves: a
    leaf would change the tree of every stored training state that holds a scenario."""

    force_magnitude: float = 5.0
    force_duration: float = 0.1
    force_interval: tuple[float, float] = struct.field(pytree_node=False, default=(2.0, 3.0))
    force_offset: float = 0.1
    param_spread: float = 0.2
    noise_position: float = 0.05
    noise_heading: float = 0.1
    force: bool = struct.field(pytree_node=False, default=False)
    params: bool = struct.field(pytree_node=False, default=False)
    noise: bool = struct.field(pytree_node=False, default=False)
    mass_factor: float = struct.field(pytree_node=False, default=1.0)
    inertia_factor: float = struct.field(pytree_node=False, default=1.0)
    latency_steps: int = struct.field(pytree_node=False, default=0)
    actuator_lag: float = struct.field(pytree_node=False, default=0.0)
    name: str = struct.field(pytree_node=False, default="custom")
    plant_ranges: PlantRanges | None = struct.field(pytree_node=False, default=None)

    def __post_init__(self) -> None:
        """Impulses never overlap: each lasts at most the shortest gap between two starts
        (:func:`world_force` finds the one active impulse by index). Checked where the
        duration is given as a Python or NumPy number or array, as a user writes it; a JAX
        value (traced, abstract, or sharded over other processes' devices, as a
        ``tree_map`` rebuilds it) is not read back here."""
        duration = self.force_duration
        if not isinstance(duration, (int, float, np.ndarray, np.generic)):
            return
        longest = float(np.max(np.asarray(duration)))
        if longest > float(self.force_interval[0]):
            raise ValueError(
                f"force_duration {longest:g} s is longer than the shortest gap between "
                f"impulses ({float(self.force_interval[0]):g} s); impulses must not overlap."
            )

    @property
    def needs_dynamics(self) -> bool:
        """Forces, mass, inertia and friction changes only exist on the dynamic plant."""
        return (
            self.force
            or self.params
            or self.plant_change[2:] != (1.0, 1.0)
            or self.plant_ranges is not None
        )

    @property
    def plant_change(self) -> tuple[int, float, float, float]:
        """The static changes of the true plant, ``(latency_steps, actuator_lag,
        mass_factor, inertia_factor)``: scenarios that share them can run in one compiled
        rollout."""
        return (
            int(self.latency_steps),
            float(self.actuator_lag),
            float(self.mass_factor),
            float(self.inertia_factor),
        )


#: Stress values: command latency (samples), actuator lag time constant (s), and the
#: heavy robot's mass and inertia factor.
STRESS_LATENCIES = (2, 5)
STRESS_LAG = 0.1
STRESS_HEAVY = 1.3

#: The one registry of named scenarios: ``name -> (is a stress cell beyond the paper,
#: the Scenario's settings)``. Every list of scenario names is a view of it.
NAMED_SCENARIOS: dict[str, tuple[bool, dict]] = {
    "nominal": (False, {}),
    "force": (False, {"force": True}),
    "params": (False, {"params": True}),
    "noise": (False, {"noise": True}),
    "combined": (False, {"force": True, "params": True, "noise": True}),
    **{f"latency-{n}": (True, {"latency_steps": n}) for n in STRESS_LATENCIES},
    "lag": (True, {"actuator_lag": STRESS_LAG}),
    "heavy": (True, {"mass_factor": STRESS_HEAVY, "inertia_factor": STRESS_HEAVY}),
}
#: The scenarios of section 5.4.
SCENARIOS = tuple(name for name, (stress, _) in NAMED_SCENARIOS.items() if not stress)
#: Stress cells beyond the paper (module docstring; docs/EVALUATION.md, "Stress cells").
STRESS_SCENARIOS = tuple(name for name, (stress, _) in NAMED_SCENARIOS.items() if stress)
#: Every name :func:`scenario` knows.
ALL_SCENARIOS = tuple(NAMED_SCENARIOS)


def scenario(name: str) -> Scenario:
    """A named scenario: those of section 5.4 (:data:`SCENARIOS`) or a stress cell
    (:data:`STRESS_SCENARIOS`)."""
    if name not in NAMED_SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(NAMED_SCENARIOS)}.")
    return Scenario(name=name, **NAMED_SCENARIOS[name][1])


def true_robot(scenario_: Scenario, robot: RobotParams) -> RobotParams:
    """The robot the true plant runs as under ``scenario_``: its ``latency_steps`` added
    to the robot's, its ``actuator_lag`` (when positive) as the robot's ``velocity_lag``.
    The controllers never see it: they get no robot at all (``rollout.control_step``).
    Under ``plant_ranges`` the delay line is longer by the largest drawn latency
    (:func:`drawn_delay`)."""
    latency, lag = scenario_.plant_change[:2]
    if scenario_.plant_ranges is not None:
        latency += scenario_.plant_ranges.max_latency
    if latency == 0 and lag == 0:
        return robot
    return robot.replace(
        latency_steps=robot.latency_steps + latency,
        velocity_lag=lag if lag > 0 else robot.velocity_lag,
    )


def drawn_delay(scenario_: Scenario, d: DisturbanceDraw, true: RobotParams) -> Array | None:
    """A drawn plant's total command delay (samples) on the :func:`true_robot` ``true``
    (``None``: the robot's own, ``true.latency_steps``)."""
    if d.plant is None:
        return None
    return true.latency_steps - scenario_.plant_ranges.max_latency + d.plant.latency


def drawn_lag_blend(d: DisturbanceDraw) -> Array | None:
    """A drawn plant's actuator-lag blend (``None``: the robot's own lag)."""
    return None if d.plant is None else d.plant.lag_blend


def as_superset(scenario_: Scenario, template: Scenario) -> Scenario:
    """``scenario_`` expressed with ``template``'s flags, components it lacks set to zero.

    Lets one compiled sweep run several scenarios: a switched-off component becomes a
    zero-magnitude one, which gives the same result (zero force, unit scales, zero
    noise; equal to float32 rounding, as XLA fuses the code differently). It takes the
    template's name too, so that every scenario shares one compiled rollout (the name
    is static), but keeps its own :attr:`Scenario.plant_change` (static too: scenarios
    that differ in it compile apart).
    """
    return scenario_.replace(
        force_magnitude=scenario_.force_magnitude if scenario_.force else 0.0,
        param_spread=scenario_.param_spread if scenario_.params else 0.0,
        noise_position=scenario_.noise_position if scenario_.noise else 0.0,
        noise_heading=scenario_.noise_heading if scenario_.noise else 0.0,
        force=template.force,
        params=template.params,
        noise=template.noise,
        name=template.name,
    )


def union_flags(scenarios: list[Scenario]) -> Scenario:
    """A template whose flags are on wherever any of ``scenarios`` has them on."""
    return Scenario(
        force=any(s.force for s in scenarios),
        params=any(s.params for s in scenarios),
        noise=any(s.noise for s in scenarios),
        name="union",
    )


@struct.dataclass
class DisturbanceDraw:
    """One robot's realisation of a scenario (``plant``: its drawn plant under
    ``plant_ranges``, else ``None``)."""

    mass_scale: Array
    inertia_scale: Array
    impulse_start: Array
    impulse_direction: Array
    impulse_offset: Array
    noise_key: Array
    plant: PlantDraw | None = None


def impulse_count(scenario_: Scenario, duration: float) -> int:
    """Static number of impulses that can fall within ``duration``."""
    if not scenario_.force:
        return 0
    return int(math.ceil(duration / float(scenario_.force_interval[0]))) + 1


def _scale(scenario_: Scenario, factor: float, spread: Array, key: Array) -> Array:
    """``factor (1 + spread u)``, ``u`` uniform in [-1, 1], under ``params``; else
    ``factor``."""
    if scenario_.params:
        scale = 1.0 + spread * jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
    else:
        scale = jnp.float32(1.0)
    return scale if factor == 1.0 else jnp.float32(factor) * scale


def draw(
    scenario_: Scenario, key: Array, duration: float, ts: float | None = None
) -> DisturbanceDraw:
    """Sample one robot's disturbances for an episode of ``duration`` seconds (``ts``, the
    sample time, is needed under ``plant_ranges``: the drawn lag's blend)."""
    k_mass, k_inertia, k_gap, k_dir, k_off, k_noise = jax.random.split(key, 6)
    spread = jnp.asarray(scenario_.param_spread, jnp.float32)
    n = impulse_count(scenario_, duration)
    lo, hi = scenario_.force_interval
    gaps = jax.random.uniform(k_gap, (n,), minval=lo, maxval=hi)
    offset = jnp.asarray(scenario_.force_offset, jnp.float32)
    mass_scale = _scale(scenario_, scenario_.mass_factor, spread, k_mass)
    inertia_scale = _scale(scenario_, scenario_.inertia_factor, spread, k_inertia)
    plant = None
    if scenario_.plant_ranges is not None:
        # a key of its own, so that the other draws are those without ranges
        if ts is None:
            raise ValueError("a scenario with plant_ranges needs the sample time ts to draw.")
        plant = draw_plant(scenario_.plant_ranges, jax.random.fold_in(key, 7), ts)
        mass_scale = mass_scale * plant.mass_factor
        inertia_scale = inertia_scale * plant.inertia_factor
    return DisturbanceDraw(
        mass_scale=mass_scale,
        inertia_scale=inertia_scale,
        impulse_start=jnp.cumsum(gaps),
        impulse_direction=jax.random.uniform(k_dir, (n,), minval=-jnp.pi, maxval=jnp.pi),
        impulse_offset=offset * jax.random.uniform(k_off, (n,), minval=-1.0, maxval=1.0),
        noise_key=k_noise,
        plant=plant,
    )


def world_force(scenario_: Scenario, d: DisturbanceDraw, t: Array) -> tuple[Array, Array]:
    """World-frame force ``(Fx, Fy)`` and its lateral offset at time ``t``.

    The impulses start in increasing order and never overlap (:class:`Scenario`), so the
    only one that can be active is the last to have started: it is found by index, and one
    cosine and sine are evaluated per step instead of one per scheduled impulse."""
    if not scenario_.force:
        zero = jnp.zeros((), jnp.float32)
        return jnp.stack([zero, zero]), zero
    last = jnp.maximum(jnp.sum(t >= d.impulse_start) - 1, 0)
    start = d.impulse_start[last]
    active = (t >= start) & (t < start + scenario_.force_duration)
    magnitude = scenario_.force_magnitude * active
    direction = d.impulse_direction[last]
    force = jnp.stack([magnitude * jnp.cos(direction), magnitude * jnp.sin(direction)])
    return force, active * d.impulse_offset[last]


def body_load(
    scenario_: Scenario, d: DisturbanceDraw, robot: RobotParams, t: Array, heading: Array
) -> BodyLoad:
    """True mass and inertia, force along the heading and yaw moment at time ``t``."""
    force, offset = world_force(scenario_, d, t)
    longitudinal = force[0] * jnp.cos(heading) + force[1] * jnp.sin(heading)
    return BodyLoad(
        mass=robot.mass * d.mass_scale,
        inertia=robot.inertia * d.inertia_scale,
        force=longitudinal,
        moment=-offset * longitudinal,
        friction=None if d.plant is None else d.plant.friction_factor,
    )


def measure(scenario_: Scenario, d: DisturbanceDraw, pose: Array, step: Array) -> Array:
    """The pose the controllers see at control step ``step`` (noisy under ``noise``)."""
    if not scenario_.noise:
        return pose
    sigma = jnp.stack(
        [jnp.asarray(scenario_.noise_position)] * 2 + [jnp.asarray(scenario_.noise_heading)]
    )
    if d.plant is not None:
        sigma = sigma * d.plant.noise_factor
    noisy = pose + sigma * jax.random.normal(jax.random.fold_in(d.noise_key, step), (3,))
    return noisy.at[2].set(wrap_angle(noisy[2]))
