"""The outputs of the batch runner (``jaxtrack.batch``), chosen by a value: what a run
keeps of each step (docs/DESIGN.md, "The batch spec and the runner").

:data:`FINAL` (the final states), :data:`RECORD` (also every step), :class:`Streaming`
(the metrics accumulated in the scan carry, per-group mean curves, traced robots) and
:class:`Traces` (the record plus what an observe hook takes from each sample, an
:class:`Observation`). Each says how many bytes per step it keeps (``step_bytes``) and how
far the scan is unrolled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
from flax import struct

from jaxtrack import metrics as metrics_lib
from jaxtrack.closed_loop import RobotState
from jaxtrack.references import ReferenceSample
from jaxtrack.sharding import RECORD_BYTES_PER_ROBOT_STEP

Array = jax.Array

#: Time steps per iteration of the scan's loop (``lax.scan(unroll=...)``).
SCAN_UNROLL = 2


@struct.dataclass
class Observation:
    """One robot at one sample, for a :class:`Traces` hook: the state before and after
    the step, the reference sample, the applied command, the true error before the step
    and the measured pose the controller saw."""

    before: RobotState
    after: RobotState
    reference: ReferenceSample
    command: Array
    error: Array
    measured: Array


@dataclass(frozen=True)
class FinalState:
    """Output: the final per-robot states only."""

    verb = "simulating"
    unroll = SCAN_UNROLL

    def step_bytes(self, robots: int, groups: int) -> int:
        del robots, groups
        return 0


@dataclass(frozen=True)
class Record:
    """Output: the final states and every step, a :class:`Step` ``(robots, steps, ...)``."""

    verb = "recording"
    unroll = SCAN_UNROLL

    def step_bytes(self, robots: int, groups: int) -> int:
        del groups
        return RECORD_BYTES_PER_ROBOT_STEP * robots


@dataclass(frozen=True)
class Streaming:
    """Output: the final states and a :class:`Stream`: the metrics of ``config``
    accumulated in the scan carry, the mean curves per group and ``trace`` traced robots
    per group."""

    config: metrics_lib.MetricConfig
    trace: int = 0
    verb = "evaluating"
    unroll = SCAN_UNROLL

    def step_bytes(self, robots: int, groups: int) -> int:
        del robots
        return 4 * (3 + 2 * self.trace) * groups * 2


@dataclass(frozen=True)
class Traces:
    """Output: the final states, the record and, per robot and sample, what
    ``observe(controller, scenario, robot, observation)`` returns (one robot's
    :class:`Observation`; a pytree of arrays), both ``(robots, steps, ...)``. The scan is
    not unrolled (as ``inspection.trace`` always ran)."""

    observe: Callable
    verb = "tracing"
    unroll = 1

    def step_bytes(self, robots: int, groups: int) -> int:
        del groups
        return RECORD_BYTES_PER_ROBOT_STEP * robots


FINAL = FinalState()
RECORD = Record()
