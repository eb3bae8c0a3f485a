"""The reward of one decision interval of the tracking environment (eq. 15-17,
docs/HYBRID.md, "Reward"): :class:`IntervalRecord` holds the interval's samples,
:func:`interval_reward` weighs its terms (:data:`TERMS`) by the :class:`EnvConfig`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.env_config import EnvConfig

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
