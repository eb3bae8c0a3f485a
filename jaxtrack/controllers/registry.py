"""The one registry of controller names (docs/DESIGN.md, "Controllers").

Each :class:`Entry` names a controller once: its builder from gains (``None`` for a learned
structure, which a run directory supplies), its policy structure if it is learned (what
``train.py --controller`` trains), the row name of the paper's Tables 4-6 if the paper has
one, and a one-line description. Every list of names elsewhere is a view of
:data:`ENTRIES`, read when it is used (so an entry added at run time shows everywhere):
:data:`BUILDERS` (``controllers.REGISTRY``: what ``evaluate.py --controllers`` builds by
name), :data:`STRUCTURES` (``train.py --controller``), :data:`PAPER_NAMES`. To add a
fixed-gain controller, write its file and add one entry here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from jaxtrack.controllers.anfis import nnfz_from_settings
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.hybrid import hybrid_fixed
from jaxtrack.controllers.kanayama import kanayama
from jaxtrack.controllers.lqr import lqr
from jaxtrack.controllers.pd import pd
from jaxtrack.controllers.smc import smc
from jaxtrack.controllers.structures import (
    Structure,
    hybrid_structure,
    lqr_rl_structure,
    td3_pd_structure,
    td3_structure,
)
from jaxtrack.robot import RobotParams


def _hybrid_for(robot: RobotParams | None = None) -> Structure:
    """The hybrid's structure: its gain ranges do not depend on the robot."""
    del robot
    return hybrid_structure()


@dataclass(frozen=True)
class Entry:
    """One controller name: how to build it with its documented defaults (``None``: a
    learned structure), the paper's row name (``None``: not in the paper), what it is, and
    for a learned name its policy structure for a robot."""

    builder: Callable[..., Controller] | None
    paper_name: str | None
    description: str
    structure: Callable[[RobotParams | None], Structure] | None = None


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
    "td3": Entry(None, "TD3", "a trained run: the agent commands (v, w) directly", td3_structure),
    "td3-pd": Entry(
        None,
        None,
        "a trained run: the agent sets the gains of the TD3 layer's PD law (eq. 14)",
        td3_pd_structure,
    ),
    "lqr-rl": Entry(
        None,
        "LQR+RL",
        "a trained run: the scheduled LQR plus a learned residual",
        lqr_rl_structure,
    ),
    "hybrid": Entry(
        None, "Hybrid", "a trained run: the TD3-NNFZ-SMC hierarchy (eq. 31-32)", _hybrid_for
    ),
}


class _View(Mapping):
    """``{name: field}`` of the entries whose ``field`` is set, read from :data:`ENTRIES`
    at each use."""

    def __init__(self, field: str) -> None:
        self._field = field

    def __getitem__(self, name: str) -> Any:
        value = getattr(ENTRIES[name], self._field) if name in ENTRIES else None
        if value is None:
            raise KeyError(name)
        return value

    def __iter__(self) -> Iterator[str]:
        return (n for n, e in ENTRIES.items() if getattr(e, self._field) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __repr__(self) -> str:
        return f"{{{', '.join(repr(n) for n in self)}}}"


#: Builders of the names that can be built from gains alone.
BUILDERS: Mapping[str, Callable[..., Controller]] = _View("builder")
#: Policy structures of the learned names (``train.py --controller``).
STRUCTURES: Mapping[str, Callable[[RobotParams | None], Structure]] = _View("structure")
#: The paper's row names of the names it reports.
PAPER_NAMES: Mapping[str, str] = _View("paper_name")


def builders() -> dict[str, Callable[..., Controller]]:
    """``{name: builder}`` of the names that can be built from gains alone (a copy)."""
    return dict(BUILDERS)


def paper_names() -> dict[str, str]:
    """``{name: the paper's row name}`` of the names the paper reports (a copy)."""
    return dict(PAPER_NAMES)


def structure(name: str, robot: RobotParams | None = None) -> Structure:
    """The policy structure called ``name`` (hybrid, td3 or lqr-rl) for ``robot``."""
    if name not in STRUCTURES:
        raise ValueError(f"unknown policy structure {name!r}; choose from {', '.join(STRUCTURES)}.")
    return STRUCTURES[name](robot)
