"""The grids of the vectorised gain search (:mod:`jaxtrack.tuning`; docs/TUNING.md): the
gains of each fixed-gain baseline, and the pose filter's gains searched as ``NAME+filter``
with the baseline's own shipped gains fixed.
"""

from __future__ import annotations

from functools import partial
from typing import Any

from jaxtrack.controllers import registry
from jaxtrack.controllers.base import Controller
from jaxtrack.pose_filter import SUFFIX, pose_filter, with_pose_filter

#: Gain grids per controller: ``{argument: one tuple of candidates per component}``; the
#: grid is the product over every component, and a component with one candidate is fixed.
#: SMC: ``phi1`` only acts through ``eta1`` (the v-channel switching term), which the
#: first search found to make no difference up to 0.05 m/s, so it is fixed.
#: LQR: only the ratios of the weights matter, so ``r1 = 1``.
GRIDS: dict[str, dict[str, tuple[tuple[float, ...], ...]]] = {
    "kanayama": {
        "kx": ((1.0, 2.0, 4.0),),
        "ky": ((16.0, 32.0, 64.0, 128.0, 256.0),),
        "ktheta": ((4.0, 8.0, 16.0, 32.0),),
    },
    "smc": {
        "lam": ((1.0, 2.0, 4.0), (0.5, 1.0, 2.0)),
        "eta": ((0.0, 0.05), (1.0, 2.0, 4.0)),
        "phi": ((0.2,), (0.1, 0.2, 0.4)),
    },
    "lqr": {
        "q": ((2.0, 4.0, 8.0), (2.0, 4.0, 8.0), (2**-11, 2**-9, 2**-7)),
        "r": ((1.0,), (2**-7, 2**-6, 2**-5, 2**-4)),
    },
    # hybrid-fixed: the PD gains and the fusion logits; lam, eta stay the tuned SMC's
    # (each new pair re-trains the NNFZ offline) and only logit differences matter.
    "hybrid-fixed": {
        "kp": ((2.0, 4.0, 8.0), (16.0, 32.0, 64.0), (4.0, 8.0, 16.0)),
        "logits": ((0.0,), (0.0, 2.0), (0.0, 2.0)),
    },
}
#: Grid edges that are limits of the admissible gains, not of the search:
#: ``(controller, argument, component, "low" | "high")``. ``eta1 = 0`` is the smallest
#: switching gain; the LQR heading weight ``q3`` tends to its limit 0 (``lqr`` takes
#: positive weights only), over which the score is flat (docs/TUNING.md).
PHYSICAL_EDGES = {("smc", "eta", 0, "low"), ("lqr", "q", 2, "low")}
#: Builders of the searched controllers, from the one registry of controller names.
BUILDERS = {name: registry.ENTRIES[name].builder for name in GRIDS}
#: The pose filter's gains (:mod:`jaxtrack.pose_filter`), searched as ``NAME+filter`` with
#: the baseline's own tuned gains fixed (docs/TUNING.md, "The pose filter").
FILTER_GRID = {
    "position_gain": ((0.0005, 0.001, 0.002, 0.005, 0.01, 0.02),),
    "heading_gain": ((0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005),),
}
FILTERED = ("kanayama", "smc", "lqr")


def _filtered(name: str, **gains: Any) -> Controller:
    """``name``'s tuned defaults looking through the pose filter with ``gains``."""
    return with_pose_filter(BUILDERS[name](), pose_filter(**gains))


for _name in FILTERED:
    GRIDS[_name + SUFFIX] = FILTER_GRID
    BUILDERS[_name + SUFFIX] = partial(_filtered, _name)
