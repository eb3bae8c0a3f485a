"""Pendulum swing-up in JAX, matching gymnasium's ``Pendulum-v1`` (reference env for tests).

Dynamics, limits and reward are gymnasium's (``gymnasium/envs/classic_control/pendulum.py``):
g = 10, m = 1, l = 1, dt = 0.05, max speed 8, max torque 2, semi-implicit Euler

    u       = clip(2 a, -2, 2)                  (our actions are in [-1, 1])
    cost    = angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2   (the *old* th, thdot)
              (the 2, 0.1 and 0.001 are the fields max_torque, speed_cost, torque_cost)
    thdot'  = clip(thdot + (3 g / (2 l) sin th + 3 / (m l^2) u) dt, -8, 8)
    th'     = th + thdot' dt

observation [cos th, sin th, thdot], reward -cost, start th ~ U[-pi, pi], thdot ~ U[-1, 1],
and the 200-step ``TimeLimit`` as a *truncation* (never a termination).
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.checks import positive_int


@struct.dataclass
class PendulumState:
    """State of one pendulum, following :mod:`jaxtrack.rl.protocol`."""

    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict
    th: jax.Array
    thdot: jax.Array
    t: jax.Array


def angle_normalize(x: jax.Array) -> jax.Array:
    """Wrap an angle to [-pi, pi) exactly as gymnasium does."""
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


class Pendulum(struct.PyTreeNode):
    """gymnasium ``Pendulum-v1`` as a pure JAX environment; actions in [-1, 1].

    A pytree (docs/RL.md, "Environment protocol"): ``max_torque`` and the two cost weights
    are leaves, so a batch of agents can each train on their own values; the rest is static.
    The defaults are gymnasium's.
    """

    observation_size: ClassVar[int] = 3
    action_size: ClassVar[int] = 1

    max_episode_steps: int = struct.field(pytree_node=False, default=200)
    """Time limit (a truncation) in steps."""
    max_torque: float = 2.0
    """Torque at action 1, N m; the torque is clipped to +-max_torque."""
    speed_cost: float = 0.1
    """Weight of thdot^2 in the cost."""
    torque_cost: float = 0.001
    """Weight of u^2 in the cost."""
    g: float = struct.field(pytree_node=False, default=10.0)
    m: float = struct.field(pytree_node=False, default=1.0)
    l: float = struct.field(pytree_node=False, default=1.0)  # noqa: E741 (gymnasium's name)
    dt: float = struct.field(pytree_node=False, default=0.05)
    max_speed: float = struct.field(pytree_node=False, default=8.0)

    def __post_init__(self) -> None:
        positive_int(self.max_episode_steps, "max_episode_steps")

    @staticmethod
    def _obs(th: jax.Array, thdot: jax.Array) -> jax.Array:
        return jnp.stack([jnp.cos(th), jnp.sin(th), thdot]).astype(jnp.float32)

    def reset(self, key: jax.Array) -> PendulumState:
        """Start at th ~ U[-pi, pi], thdot ~ U[-1, 1] (gymnasium's default bounds)."""
        high = jnp.array([jnp.pi, 1.0], dtype=jnp.float32)
        th, thdot = jax.random.uniform(key, (2,), jnp.float32, -high, high)
        return self.state_from(th, thdot)

    def state_from(self, th: jax.Array, thdot: jax.Array, t: int = 0) -> PendulumState:
        """A state at a given angle and angular velocity (for tests and examples)."""
        th = jnp.asarray(th, jnp.float32)
        thdot = jnp.asarray(thdot, jnp.float32)
        zero = jnp.zeros((), jnp.float32)
        return PendulumState(
            obs=self._obs(th, thdot),
            reward=zero,
            terminated=zero,
            truncated=zero,
            info={},
            th=th,
            thdot=thdot,
            t=jnp.asarray(t, jnp.int32),
        )

    def step(self, state: PendulumState, action: jax.Array) -> PendulumState:
        """One gymnasium ``Pendulum-v1`` step; a = 1 means ``max_torque`` (2 N m)."""
        th, thdot = state.th, state.thdot
        u = jnp.clip(
            self.max_torque * jnp.asarray(action, jnp.float32).reshape(-1)[0],
            -self.max_torque,
            self.max_torque,
        )
        cost = angle_normalize(th) ** 2 + self.speed_cost * thdot**2 + self.torque_cost * u**2
        newthdot = (
            thdot
            + (3.0 * self.g / (2.0 * self.l) * jnp.sin(th) + 3.0 / (self.m * self.l**2) * u)
            * self.dt
        )
        newthdot = jnp.clip(newthdot, -self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        t = state.t + 1
        return PendulumState(
            obs=self._obs(newth, newthdot),
            reward=(-cost).astype(jnp.float32),
            terminated=jnp.zeros((), jnp.float32),
            truncated=(t >= self.max_episode_steps).astype(jnp.float32),
            info={},
            th=newth,
            thdot=newthdot,
            t=t,
        )
