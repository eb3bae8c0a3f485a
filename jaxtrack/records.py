"""The record types of a closed-loop run: what one sample records (:class:`Step`), a
recorded batch (:class:`Rollout`) and what a streaming run returns (:class:`Stream`).

A module of its own so that ``jaxtrack.metrics`` (which summarizes a :class:`Rollout`)
and the simulation core (which builds one) both import it and not each other.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


@struct.dataclass
class Step:
    """What one sample records (true pose, reference, applied command, true error)."""

    pose: Array
    reference: Array
    reference_velocity: Array
    command: Array
    error: Array
    velocity: Array


@struct.dataclass
class Rollout(Step):
    """A batch of closed-loop runs: the :class:`Step` fields as ``(robots, steps, ...)``
    arrays, ``time`` ``(steps,)`` and the per-robot ``diverged`` flags. ``command`` is
    what reached the robot (after limits); ``error`` is the robot-frame error (eq. 6) of
    the TRUE pose."""

    time: Array
    diverged: Array
    ts: float = struct.field(pytree_node=False)

    @property
    def position_error(self) -> Array:
        """``e_p = |(x_d - x, y_d - y)|`` per robot and step (docs/EVALUATION.md, "Metrics")."""
        return jnp.linalg.norm(self.reference[..., :2] - self.pose[..., :2], axis=-1)


@struct.dataclass
class Stream:
    """What a streaming run returns besides the final states: per-robot ``metrics``
    (``{name: (robots,)}``, see ``jaxtrack.metrics``), per-group ``mean_curves``
    ``(groups, steps, 3)`` (mean position error, mean ``|e3|``, mean ``v^2 + w^2`` over the
    group's robots not diverged by that sample) and ``traces`` ``(groups, trace, steps, 2)``
    (the true ``(x, y)`` of each group's first ``trace`` robots)."""

    metrics: dict
    mean_curves: Array
    traces: Array
