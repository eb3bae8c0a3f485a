"""ANFIS structure: sizes, scales, the rule base and the premise parameters (eq. 18-19).

* Inputs (layer 1): the robot-frame errors scaled to order one,
  ``x = (e1 / 0.3 m, e2 / 0.3 m, e3 / 0.5 rad)`` (:data:`INPUT_SCALES`, the observation
  scales of ``tracking.ObservationScales``).
* Premises (layer 2): ``n_mfs`` Gaussian membership functions per input, centres spread
  evenly over [-1, 1] of the scaled input, stored as log-widths so that gradient steps
  can never make them non-positive, and floored at :data:`MIN_WIDTH` (scaled units) so
  that no membership function collapses onto a point.
* Rule base (docs/NNFZ.md): 5 MFs on 3 inputs is 125 rules, not Table 2's 25. The
  default ``"channel"`` is one 5 x 5 grid per channel, v on (e1, e3) and w on (e2, e3)
  (the structure of Kanayama's law), 25 rules each; ``"full"`` is the 125-rule grid on
  (e1, e2, e3) for each channel. Each channel has its own premises and consequents.
* Outputs: ``OUTPUT_SCALES = (v_max, w_max) = (0.26 m/s, 1.82 rad/s)``, so the ANFIS
  output and the error of eq. 23 are in order-one units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.checks import number_in_range

Array = jax.Array

#: Number of ANFIS inputs (e1, e2, e3) and output channels (v, w).
N_INPUTS = 3
N_CHANNELS = 2
#: Input scales (m, m, rad): the scaled errors are order one.
INPUT_SCALES = (0.3, 0.3, 0.5)
#: Output scales (m/s, rad/s) = the Waffle Pi's (v_max, w_max).
OUTPUT_SCALES = (0.26, 1.82)
#: Named rule bases: the input indices each channel's grid is built on.
RULE_BASES = {"channel": ((0, 2), (1, 2)), "full": ((0, 1, 2), (0, 1, 2))}
RLS_FORMS = ("local", "global")
#: Smallest membership-function width (scaled input units).
MIN_WIDTH = 0.05


@struct.dataclass
class RuleBase:
    """Static structure: for each channel the inputs its grid uses, and the MFs per input.
    Rule ``j`` of a grid has MF indices ``np.unravel_index(j, (n_mfs,) * n_in)``."""

    inputs: tuple[tuple[int, ...], ...] = struct.field(pytree_node=False)
    n_mfs: int = struct.field(pytree_node=False)

    @property
    def n_in(self) -> int:
        return len(self.inputs[0])

    @property
    def n_rules(self) -> int:
        return self.n_mfs**self.n_in


def rule_base(rules: str | Sequence[Sequence[int]] = "channel", n_mfs: int = 5) -> RuleBase:
    """Validate and build a :class:`RuleBase`: ``"channel"``, ``"full"`` or, for each of
    the two channels, a tuple of distinct input indices (0 = e1, 1 = e2, 2 = e3), the same
    number for both channels."""
    if isinstance(n_mfs, bool) or not isinstance(n_mfs, int | np.integer) or n_mfs < 2:
        raise ValueError(
            f"n_mfs (membership functions per input) must be an integer >= 2, got {n_mfs!r}."
        )
    message = (
        "rule_base must be 'channel', 'full' or two tuples (v, w) of distinct input indices "
        f"in 0..{N_INPUTS - 1} of the same length, got {rules!r}."
    )
    if isinstance(rules, str):
        if rules not in RULE_BASES:
            raise ValueError(message)
        inputs = RULE_BASES[rules]
    else:
        try:
            inputs = tuple(tuple(int(i) for i in channel) for channel in rules)
        except (TypeError, ValueError):
            raise ValueError(message) from None
        ok = (
            len(inputs) == N_CHANNELS
            and len(inputs[0]) >= 1
            and all(len(c) == len(inputs[0]) for c in inputs)
            and all(len(set(c)) == len(c) and all(0 <= i < N_INPUTS for i in c) for c in inputs)
        )
        if not ok:
            raise ValueError(message)
    return RuleBase(inputs=inputs, n_mfs=int(n_mfs))


@struct.dataclass
class Premise:
    """Centres and log-widths of the Gaussian MFs, shape ``(channels, n_in, n_mfs)``."""

    centres: Array
    log_widths: Array

    @property
    def widths(self) -> Array:
        return jnp.exp(self.log_widths)


def init_premise(
    rules: RuleBase, centres: Any = None, widths: Any = None, width: float | None = None
) -> Premise:
    """Premises on the grid: by default ``n_mfs`` centres evenly over [-1, 1] and equal
    widths ``width`` (default: half the centre spacing, neighbours cross at
    ``exp(-1/2)``). ``centres``/``widths`` arrays of shape ``(2, n_in, n_mfs)`` override."""
    shape = (N_CHANNELS, rules.n_in, rules.n_mfs)
    spacing = 2.0 / (rules.n_mfs - 1)
    if width is None:
        width = spacing / 2
    width = number_in_range(
        width, "width", 0.0, math.inf, low_open=True, allowed="a positive finite number"
    )
    if centres is None:
        centres = np.broadcast_to(np.linspace(-1.0, 1.0, rules.n_mfs), shape)
    if widths is None:
        widths = np.full(shape, width)
    centres, widths = np.asarray(centres, np.float64), np.asarray(widths, np.float64)
    for name, value in (("centres", centres), ("widths", widths)):
        if value.shape != shape:
            raise ValueError(
                f"{name} must have shape (channels, inputs, n_mfs) = {shape} for this rule "
                f"base, got {value.shape}."
            )
    if not np.all(np.isfinite(centres)):
        raise ValueError("centres must be finite.")
    if not (np.all(np.isfinite(widths)) and np.all(widths > 0)):
        raise ValueError(
            f"widths must be positive and finite, got minimum {float(np.min(widths))}."
        )
    return Premise(
        centres=jnp.asarray(centres, jnp.float32),
        log_widths=jnp.asarray(np.log(widths), jnp.float32),
    )


def _floor_widths(premise: Premise) -> Premise:
    return premise.replace(log_widths=jnp.maximum(premise.log_widths, math.log(MIN_WIDTH)))
