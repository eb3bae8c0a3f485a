"""Controllers behind one interface (docs/DESIGN.md, "Controllers"):
``init(params, key) -> state`` and
``apply(params, state, measurement, reference_sample) -> (u, state)``."""

import os

from jaxtrack.controllers import registry
from jaxtrack.controllers.anfis import NNFZOptions, PretrainOptions, nnfz
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.fusion import fuse, fusion_weights
from jaxtrack.controllers.hybrid import hybrid_fixed
from jaxtrack.controllers.kanayama import kanayama
from jaxtrack.controllers.lqr import lqr
from jaxtrack.controllers.pd import pd
from jaxtrack.controllers.smc import smc


def trained(run_dir, robot=None):
    """A run of train.py as a :class:`Controller` (:func:`jaxtrack.training.policy`; with
    ``robot``, refused unless the run was trained for it). ``run_dir`` must be a path
    (``str`` or ``os.PathLike``); anything else is refused with one sentence."""
    if not isinstance(run_dir, str | os.PathLike):
        raise TypeError(
            "run_dir must be a path to a run directory of train.py (a str or os.PathLike, "
            f"e.g. 'runs/hybrid'), got {type(run_dir).__name__}."
        )
    from jaxtrack.training import policy as load

    return load(run_dir, robot)


#: Controllers that ``evaluate.py`` can build by name, with their documented defaults
#: (derived from :data:`jaxtrack.controllers.registry.ENTRIES`).
REGISTRY = registry.builders()

__all__ = [
    "Controller",
    "NNFZOptions",
    "PretrainOptions",
    "REGISTRY",
    "fuse",
    "fusion_weights",
    "hybrid_fixed",
    "kanayama",
    "lqr",
    "nnfz",
    "pd",
    "registry",
    "trained",
    "smc",
]
