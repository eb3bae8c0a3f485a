"""The robot plant: TurtleBot3 Waffle Pi parameters, actuator limits and two plant models.

Paper references: kinematics eq. 1-3, dynamics eq. 4, limits eq. 11-12, Table 1.
Design decisions (docs/DESIGN.md, "Robot"):

* ``kinematic``: the saturated, rate-limited command *is* the body velocity; the pose is
  integrated exactly for a velocity held over one sample (zero-order hold) or with RK4.
* ``dynamic``: eq. 4 reduced to body velocities about the axle centre,
  ``m (dv/dt - d w^2) = (tau_R + tau_L)/r - b_v v + F_long`` and
  ``(I + m d^2) dw/dt + m d v w = (L/r)(tau_R - tau_L) - b_w w + M_ext`` (``L`` half the
  wheel separation, ``d`` the centre-of-mass offset ahead of the axle, 0 by default, which
  gives the equations of docs/DESIGN.md, "Robot"). A computed-torque PI velocity loop
  designed with the NOMINAL mass and inertia turns the command into wheel torques, clipped
  at ``torque_max``; the true plant may carry perturbed mass, inertia and friction
  (:class:`BodyLoad`). An actuator lag (:func:`lagged_command`) precedes the loop.

Everything here is per robot (scalars); batching is by ``jax.vmap`` outside."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array


@struct.dataclass
class RobotParams:
    """Physical and actuator parameters (Table 1; SI units).

    ``inertia`` (yaw, about the centre of mass) is an estimate: the URDF gives about
    0.02 kg m^2, the Gazebo model about 0.09; 0.03 sits between (docs/DESIGN.md,
    "Robot"). The viscous friction coefficients ``b_v`` (N s/m) and ``b_w`` (N m s/rad)
    give free-rolling time constants ``m/b_v = 3.6 s`` and ``I/b_w = 0.6 s``;
    ``torque_max`` (N m per wheel) is below the Dynamixel XM430's 3 N m stall torque.
    ``loop_bandwidth`` (rad/s) sets the low-level velocity PI loop. ``latency_steps``
    (command delay in control steps) and ``velocity_lag`` (time constant of a first-order
    actuator lag, s: on the kinematic plant the body velocity follows the command through
    it, on the dynamic plant the velocity loop's setpoint does, :func:`lagged_command`)
    are off by default; both are static (they change array shapes or code paths).
    """

    mass: float = 1.8
    wheel_radius: float = 0.033
    wheel_separation: float = 0.287
    v_max: float = 0.26
    w_max: float = 1.82
    a_max: float = 0.5
    alpha_max: float = 2.0
    ts: float = struct.field(pytree_node=False, default=0.01)
    inertia: float = 0.03
    com_offset: float = 0.0
    b_v: float = 0.5
    b_w: float = 0.05
    torque_max: float = 1.0
    loop_bandwidth: float = 20.0
    latency_steps: int = struct.field(pytree_node=False, default=0)
    velocity_lag: float = struct.field(pytree_node=False, default=0.0)

    def __post_init__(self) -> None:
        """Refuse an out-of-range Python or NumPy value with one sentence naming the field
        (:func:`validate_robot`'s rule: mass, inertia, wheel radius and separation, the
        limits, ``ts``, ``torque_max`` and ``loop_bandwidth`` positive; ``b_v``, ``b_w``
        and ``velocity_lag`` finite and >= 0). JAX arrays and tracers (the leaves under
        ``jit``, ``vmap`` or ``tree_map``) are left to :func:`validate_robot`."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if _concrete_number(value):
                _check_field(f.name, value)

    @property
    def half_track(self) -> float:
        """``L`` of the reduced eq. 4: half the wheel separation (m)."""
        return self.wheel_separation / 2

    def unlimited(self) -> RobotParams:
        """The same robot with the actuator limits (eq. 11-12) lifted, for analysis."""
        return self.replace(v_max=math.inf, w_max=math.inf, a_max=math.inf, alpha_max=math.inf)


#: Fields that must be positive (``inf`` allowed: :meth:`RobotParams.unlimited`).
POSITIVE_FIELDS = (
    "mass",
    "wheel_radius",
    "wheel_separation",
    "v_max",
    "w_max",
    "a_max",
    "alpha_max",
    "ts",
    "inertia",
    "torque_max",
    "loop_bandwidth",
)
#: Fields that must be finite and >= 0.
NONNEGATIVE_FIELDS = ("b_v", "b_w", "velocity_lag")


def _check_field(name: str, value: Any) -> None:
    """The one rule per field of :class:`RobotParams`: one sentence naming the field
    when a value (a number or every element of an array) is out of range."""
    if name == "latency_steps":
        if int(value) < 0:
            raise ValueError(f"latency_steps must be >= 0, got {value}.")
        return
    array = np.asarray(value, np.float64)
    if name in POSITIVE_FIELDS:
        bad, rule = ~(array > 0), "must be positive"
    elif name in NONNEGATIVE_FIELDS:
        bad, rule = ~((array >= 0) & np.isfinite(array)), "must be finite and >= 0"
    else:  # com_offset
        bad, rule = ~np.isfinite(array), "must be finite"
    if bad.any():
        shown = float(array[bad].flat[0]) if array.ndim else float(array)
        raise ValueError(f"robot parameter {name} {rule}, got {shown}.")


def _concrete_number(value: Any) -> bool:
    """A Python or NumPy number or array (not a JAX array or tracer, nor the sentinels
    that pytree utilities put in the leaves)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, int | float | np.integer | np.floating):
        return True
    return isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.number)


def validate_robot(robot: RobotParams) -> None:
    """Raise ``ValueError`` with one sentence when a robot parameter is out of range
    (concrete values of any kind, JAX arrays included; :class:`RobotParams` checks the
    Python and NumPy ones when it is built)."""
    for name in (*POSITIVE_FIELDS, *NONNEGATIVE_FIELDS, "com_offset", "latency_steps"):
        _check_field(name, getattr(robot, name))


def wrap_angle(angle: Array) -> Array:
    """Wrap to (-pi, pi] (docs/DESIGN.md, "Conventions").

    Computed as ``angle - 2 pi round(angle / 2 pi)`` (with -pi sent to pi), which equals
    the textbook ``atan2(sin, cos)`` to float rounding but is exact for small angles and
    much cheaper on XLA's CPU backend, where ``atan2`` dominated the rollout step
    (docs/PERFORMANCE.md). ``tests/test_robot.py`` checks it against ``atan2``.
    """
    wrapped = angle - 2 * jnp.pi * jnp.round(angle / (2 * jnp.pi))
    return jnp.where(wrapped <= -jnp.pi, wrapped + 2 * jnp.pi, wrapped)


# --------------------------------------------------------------------------------------
# Actuator limits and command pipeline (eq. 11-12, latency)
# --------------------------------------------------------------------------------------


# Channel by channel on scalars: on XLA's CPU backend, clipping a stacked (robots, 2)
# command against stacked limits was a large share of the rollout step.
def saturate(robot: RobotParams, v: Array, w: Array) -> tuple[Array, Array]:
    """Eq. 11: ``|v| <= v_max``, ``|w| <= w_max``."""
    return jnp.clip(v, -robot.v_max, robot.v_max), jnp.clip(w, -robot.w_max, robot.w_max)


def rate_limit(
    robot: RobotParams, v: Array, w: Array, v_prev: Array, w_prev: Array
) -> tuple[Array, Array]:
    """Eq. 12 in discrete time: each sample moves at most ``(a_max, alpha_max) * Ts``."""
    dv, dw = robot.a_max * robot.ts, robot.alpha_max * robot.ts
    return v_prev + jnp.clip(v - v_prev, -dv, dv), w_prev + jnp.clip(w - w_prev, -dw, dw)


@struct.dataclass
class ActuatorState:
    """The last limited command (for eq. 12), stored per channel (see
    :class:`PlantState` on why), and the latency line (oldest first)."""

    v_prev: Array
    w_prev: Array
    delay_line: Array

    @property
    def u_prev(self) -> Array:
        return jnp.stack([self.v_prev, self.w_prev], axis=-1)

    @classmethod
    def create(cls, u_prev: Array, delay_line: Array) -> ActuatorState:
        return cls(v_prev=u_prev[..., 0], w_prev=u_prev[..., 1], delay_line=delay_line)


def actuator_init(robot: RobotParams, u0: Array | None = None) -> ActuatorState:
    """Actuators at rest (or at ``u0``)."""
    u0 = jnp.zeros(2, jnp.float32) if u0 is None else jnp.asarray(u0, jnp.float32)
    return ActuatorState.create(u0, jnp.tile(u0, (robot.latency_steps, 1)))


def actuate(
    robot: RobotParams, state: ActuatorState, u_raw: Array, delay: Array | None = None
) -> tuple[Array, ActuatorState]:
    """Command pipeline shared by every controller: saturation, rate limit, latency.

    Returns the command that reaches the robot this sample and the new actuator state.
    ``u_prev`` is the limited command before the delay line, so the rate limit holds
    on what the robot receives whatever the latency. The delay is
    ``robot.latency_steps`` samples, or ``delay`` (a per-robot integer array, at most
    ``robot.latency_steps``, the line's length: a drawn plant, ``jaxtrack.plant_ranges``).
    """
    v, w = rate_limit(robot, *saturate(robot, u_raw[0], u_raw[1]), state.v_prev, state.w_prev)
    u_limited = jnp.stack([v, w])
    if robot.latency_steps == 0:
        return u_limited, ActuatorState.create(u_limited, state.delay_line)
    line = jnp.concatenate([state.delay_line, u_limited[None]], axis=0)
    out = line[0] if delay is None else line[robot.latency_steps - delay]
    return out, ActuatorState.create(u_limited, line[1:])


# --------------------------------------------------------------------------------------
# Kinematic plant (eq. 1-3)
# --------------------------------------------------------------------------------------


def unicycle_rates(pose: Array, v: Array, w: Array) -> Array:
    """Eq. 1-3: ``(dx, dy, dtheta) = (v cos theta, v sin theta, w)``."""
    return jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])


def integrate_pose_exact(pose: Array, v: Array, w: Array, dt: float) -> Array:
    """Exact solution of eq. 1-3 for ``(v, w)`` held over ``dt``.

    ``dx = v dt cos(theta + w dt/2) sinc(w dt/2)`` (and ``sin`` for ``dy``) is the
    closed-form arc, written with ``sinc`` so it is smooth through ``w = 0``.
    """
    half = w * dt / 2
    chord = v * dt * jnp.sinc(half / jnp.pi)
    heading = pose[2] + half
    return jnp.stack(
        [
            pose[0] + chord * jnp.cos(heading),
            pose[1] + chord * jnp.sin(heading),
            wrap_angle(pose[2] + w * dt),
        ]
    )


def rk4(f, y, dt: float):
    """One classic Runge-Kutta step of ``dy/dt = f(y)`` for an array or a pytree ``y``."""
    tm = jax.tree_util.tree_map
    k1 = f(y)
    k2 = f(tm(lambda a, k: a + dt / 2 * k, y, k1))
    k3 = f(tm(lambda a, k: a + dt / 2 * k, y, k2))
    k4 = f(tm(lambda a, k: a + dt * k, y, k3))
    return tm(lambda a, b, c, d, e: a + dt / 6 * (b + 2 * c + 2 * d + e), y, k1, k2, k3, k4)


@struct.dataclass
class PlantState:
    """True robot state: pose ``(x, y, theta)``, body velocity ``(v, w)``, the
    integrators of the low-level velocity loop (dynamic plant only) and the command
    applied at the previous sample (the loop's acceleration feed-forward).

    Stored component by component as scalars and read as arrays through ``pose``,
    ``velocity``, ``loop_integral`` and ``last_command``: XLA's CPU backend carries and
    fuses separate scalars much better than small stacked vectors (docs/PERFORMANCE.md).
    :meth:`update` writes the arrays back."""

    x: Array
    y: Array
    theta: Array
    v: Array
    w: Array
    integral_v: Array
    integral_w: Array
    last_v: Array
    last_w: Array

    @property
    def pose(self) -> Array:
        return jnp.stack([self.x, self.y, self.theta], axis=-1)

    @property
    def velocity(self) -> Array:
        return jnp.stack([self.v, self.w], axis=-1)

    @property
    def loop_integral(self) -> Array:
        return jnp.stack([self.integral_v, self.integral_w], axis=-1)

    @property
    def last_command(self) -> Array:
        return jnp.stack([self.last_v, self.last_w], axis=-1)

    def update(self, pose=None, velocity=None, loop_integral=None, last_command=None) -> PlantState:
        """A copy with the given arrays (last axis of size 3 or 2) written back."""
        fields = {}
        for names, value in (
            (("x", "y", "theta"), pose),
            (("v", "w"), velocity),
            (("integral_v", "integral_w"), loop_integral),
            (("last_v", "last_w"), last_command),
        ):
            if value is not None:
                fields.update({name: value[..., i] for i, name in enumerate(names)})
        return self.replace(**fields)


def plant_init(pose: Array, velocity: Array | None = None) -> PlantState:
    """A robot at ``pose``, at rest unless ``velocity`` is given (docs/DESIGN.md, "Robot")."""
    pose = jnp.asarray(pose, jnp.float32)
    velocity = jnp.zeros(2, jnp.float32) if velocity is None else jnp.asarray(velocity)
    velocity = velocity.astype(jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    return PlantState(
        x=pose[0],
        y=pose[1],
        theta=pose[2],
        v=velocity[0],
        w=velocity[1],
        integral_v=zero,
        integral_w=zero,
        last_v=velocity[0],
        last_w=velocity[1],
    )


def kinematic_step(
    robot: RobotParams, state: PlantState, u: Array, integrator: str = "exact"
) -> PlantState:
    """Advance the kinematic plant one sample with the applied command ``u = (v, w)``.

    With ``robot.velocity_lag > 0`` the body velocity follows ``u`` through a first-order
    lag (discretised exactly); otherwise it equals ``u``. (A drawn plant needs the dynamic
    plant, ``disturbances.Scenario.needs_dynamics``.)
    """
    if robot.velocity_lag > 0:
        blend = 1.0 - math.exp(-robot.ts / robot.velocity_lag)
        velocity = state.velocity + blend * (u - state.velocity)
    else:
        velocity = u
    v, w = velocity[0], velocity[1]
    if integrator == "exact":
        pose = integrate_pose_exact(state.pose, v, w, robot.ts)
    elif integrator == "rk4":
        pose = rk4(lambda q: unicycle_rates(q, v, w), state.pose, robot.ts)
        pose = pose.at[2].set(wrap_angle(pose[2]))
    else:
        raise ValueError(f"unknown integrator {integrator!r}; use 'exact' or 'rk4'.")
    return state.update(pose=pose, velocity=velocity, last_command=u)


# --------------------------------------------------------------------------------------
# Dynamic plant (eq. 4 reduced to body velocities) and its low-level loop
# --------------------------------------------------------------------------------------


@struct.dataclass
class BodyLoad:
    """What acts on the true plant this sample besides the wheels: the true mass and
    inertia (perturbed under the ``params`` scenario) and the external force along the
    heading and yaw moment (the ``force`` scenario)."""

    mass: Array
    inertia: Array
    force: Array
    moment: Array
    friction: Array | None = None
    """True viscous friction over nominal (``b_v``, ``b_w``); ``None``: nominal."""


def nominal_load(robot: RobotParams) -> BodyLoad:
    """No disturbance: the true plant has the nominal mass and inertia."""
    zero = jnp.zeros((), jnp.float32)
    return BodyLoad(
        mass=jnp.asarray(robot.mass, jnp.float32),
        inertia=jnp.asarray(robot.inertia, jnp.float32),
        force=zero,
        moment=zero,
    )


def wheel_torques(robot: RobotParams, force: Array, moment: Array) -> tuple[Array, Array]:
    """Split a body force and yaw moment into (right, left) wheel torques, each clipped
    at ``torque_max``: ``tau_R + tau_L = r F``, ``tau_R - tau_L = r M / L``."""
    r, half, limit = robot.wheel_radius, robot.half_track, robot.torque_max
    right = jnp.clip(r / 2 * (force + moment / half), -limit, limit)
    left = jnp.clip(r / 2 * (force - moment / half), -limit, limit)
    return right, left


def body_accelerations(
    robot: RobotParams, v: Array, w: Array, tau: tuple[Array, Array], load: BodyLoad
) -> tuple[Array, Array]:
    """``(dv/dt, dw/dt)`` of the reduced eq. 4 for wheel torques ``tau = (tau_R, tau_L)``.

    The plant's hot path works on scalars (tuples), not stacked vectors: on XLA's CPU
    backend the ``(robots, 2)`` intermediates of a stacked form cost layout copies that
    slowed the rollout (docs/PERFORMANCE.md)."""
    r, half, d = robot.wheel_radius, robot.half_track, robot.com_offset
    b_v, b_w = robot.b_v, robot.b_w
    if load.friction is not None:
        b_v, b_w = b_v * load.friction, b_w * load.friction
    force = (tau[0] + tau[1]) / r - b_v * v + load.force
    moment = half / r * (tau[0] - tau[1]) - b_w * w + load.moment
    dv = force / load.mass + d * w**2
    dw = (moment - load.mass * d * v * w) / (load.inertia + load.mass * d**2)
    return dv, dw


def cos_sin_small(angle: Array) -> tuple[Array, Array]:
    """``(cos, sin)`` of a small angle by Taylor polynomials to 7th order: float32-exact
    for ``|angle| < 0.3`` (truncation below 2e-9), and a handful of multiply-adds instead
    of two transcendental calls."""
    a2 = angle * angle
    cos = 1 - a2 / 2 * (1 - a2 / 12 * (1 - a2 / 30))
    sin = angle * (1 - a2 / 6 * (1 - a2 / 20 * (1 - a2 / 42)))
    return cos, sin


def dynamic_rates(
    robot: RobotParams, y: tuple, heading: tuple[Array, Array], tau: Array, load: BodyLoad
) -> tuple:
    """Time derivative of ``y = (x, y, dtheta, v, w)`` under constant torques and load.

    ``dtheta`` is the heading change since the start of the sample, whose ``(cos, sin)``
    are ``heading``; ``cos/sin(theta0 + dtheta)`` then follow from the angle-sum formulas
    with :func:`cos_sin_small` (``|dtheta| <= |w| Ts``), so the four RK4 stages need no
    transcendental calls. ``y`` is a tuple of scalars: XLA's CPU backend fuses those
    better than a stacked vector."""
    x, y_, dtheta, v, w = y
    c, s = cos_sin_small(dtheta)
    cos_theta = heading[0] * c - heading[1] * s
    sin_theta = heading[1] * c + heading[0] * s
    return (v * cos_theta, v * sin_theta, w, *body_accelerations(robot, v, w, tau, load))


def plant_step_torque(
    robot: RobotParams, state: PlantState, tau: Array, load: BodyLoad
) -> PlantState:
    """RK4 step of the dynamic plant with wheel torques held over the sample."""
    theta0 = state.theta
    heading = (jnp.cos(theta0), jnp.sin(theta0))
    y = (state.x, state.y, jnp.zeros_like(theta0), state.v, state.w)
    x, y_, dtheta, v, w = rk4(lambda z: dynamic_rates(robot, z, heading, tau, load), y, robot.ts)
    return state.replace(x=x, y=y_, theta=wrap_angle(theta0 + dtheta), v=v, w=w)


def velocity_loop(
    robot: RobotParams, state: PlantState, u: Array
) -> tuple[tuple[Array, Array], Array]:
    """Computed-torque PI velocity loop designed with the NOMINAL mass and inertia.

    ``F = m (a_ff + kp e_v + ki int e_v) + b_v v`` (and likewise the moment with ``I``),
    where ``a_ff = (u - u_prev)/Ts`` is the rate-limited command's own acceleration
    (``u_prev = state.last_command``) and ``kp = 2 wc``, ``ki = wc^2`` place both
    closed-loop poles at ``-wc`` (``wc = loop_bandwidth``). Returns the clipped wheel
    torques and the new integrals.
    """
    wc, ts = robot.loop_bandwidth, robot.ts
    inertia = (robot.mass, robot.inertia + robot.mass * robot.com_offset**2)
    friction = (robot.b_v, robot.b_w)
    effort, integral = [], []
    for i in (0, 1):
        error = u[i] - state.velocity[i]
        integral.append(state.loop_integral[i] + error * ts)
        accel = (u[i] - state.last_command[i]) / ts + 2 * wc * error + wc**2 * integral[i]
        effort.append(inertia[i] * accel + friction[i] * state.velocity[i])
    return wheel_torques(robot, *effort), jnp.stack(integral)


def lagged_command(
    robot: RobotParams, state: PlantState, u: Array, blend: Array | None = None
) -> Array:
    """The setpoint of the velocity loop under a first-order actuator lag.

    ``tau_a du_f/dt = u - u_f`` (``tau_a = robot.velocity_lag``) with the applied command
    ``u`` held over the sample, discretised exactly:
    ``u_f[k] = u_f[k-1] + (1 - exp(-Ts/tau_a)) (u[k] - u_f[k-1])``, where ``u_f[k-1]`` is
    the loop's previous setpoint (``state.last_command``, 0 at rest). A unit step from rest
    gives ``u_f[k] = 1 - exp(-(k+1) Ts/tau_a)``. ``u_f`` is a convex combination of
    admissible commands and its increments are a first-order filter of ``u``'s, so it
    respects eq. 11-12 whenever ``u`` does (docs/BOUNDS.md, "Stress cells"). Without a lag
    (``velocity_lag = 0``) the setpoint is ``u`` itself. A drawn plant's ``blend``
    (``jaxtrack.plant_ranges.lag_blend``, per robot) replaces the robot's lag when given.
    """
    if blend is None:
        if robot.velocity_lag <= 0:
            return u
        blend = 1.0 - math.exp(-robot.ts / robot.velocity_lag)
    return state.last_command + blend * (u - state.last_command)


def dynamic_step(
    robot: RobotParams, state: PlantState, u: Array, load: BodyLoad, blend: Array | None = None
) -> PlantState:
    """One sample of the dynamic plant: actuator lag (the robot's, or a drawn plant's
    ``blend``), velocity loop, torque limit, RK4 of eq. 4."""
    u = lagged_command(robot, state, u, blend)
    tau, integral = velocity_loop(robot, state, u)
    return plant_step_torque(robot, state, tau, load).update(loop_integral=integral, last_command=u)
