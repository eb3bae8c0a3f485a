"""The one registry of controller names (docs/DESIGN.md, "Controllers").

Each :class:`Entry` names a controller once: its builder (``None`` for names that are
trained runs, built from a run directory rather than from gains), the row name of the
paper's Tables 4-6 if the paper has one, and a one-line description. The views that
other modules use are derived from :data:`ENTRIES`: :func:`builders`
(``controllers.REGISTRY``, what ``evaluate.py --controllers`` builds by name and what
``tuning.BUILDERS`` draws from) and :func:`paper_names` (``evaluation.PAPER_NAMES``).
To add a controller, add one entry here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from jaxtrack.controllers.anfis import nnfz_from_settings
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.hybrid import hybrid_fixed
from jaxtrack.controllers.kanayama import kanayama
from jaxtrack.controllers.lqr import lqr
from jaxtrack.controllers.pd import pd
from jaxtrack.controllers.smc import smc


@dataclass(frozen=True)
class Entry:
    """One controller name: how to build it with its documented defaults (``None``: a
    trained run), the paper's row name (``None``: not in the paper) and what it is."""

    builder: Callable[..., Controller] | None
    paper_name: str | None
    description: str


#: Every controller name, in the order tables list them.
ENTRIES: dict[str, Entry] = {
    "kanayama": Entry(kanayama, None, "Kanayama's tracking law (Kanayama et al. 1990)"),
    "smc": Entry(smc, "SMC", "the corrected sliding-mode controller (eq. 25-30)"),
    "lqr": Entry(lqr, None, "discrete LQR scheduled on (v_d, w_d)"),
    "nnfz": Entry(
        nnfz_from_settings,
        "NNFZ",
        "the ANFIS, pre-trained on the SMC, adapting online (eq. 18-24)",
    ),
    "pd": Entry(pd, None, "the TD3 layer's PD law u_TD3 at fixed gains (eq. 14)"),
    "hybrid-fixed": Entry(
        hybrid_fixed, None, "the hybrid's zero action: PD, NNFZ and SMC fused at fixed weights"
    ),
    "td3": Entry(None, "TD3", "a trained run: the agent commands (v, w) directly"),
    "lqr-rl": Entry(None, "LQR+RL", "a trained run: the scheduled LQR plus a learned residual"),
    "hybrid": Entry(None, "Hybrid", "a trained run: the TD3-NNFZ-SMC hierarchy (eq. 31-32)"),
}


def builders() -> dict[str, Callable[..., Controller]]:
    """``{name: builder}`` of the names that can be built from gains alone."""
    return {name: e.builder for name, e in ENTRIES.items() if e.builder is not None}


def paper_names() -> dict[str, str]:
    """``{name: the paper's row name}`` of the names the paper reports."""
    return {name: e.paper_name for name, e in ENTRIES.items() if e.paper_name is not None}
