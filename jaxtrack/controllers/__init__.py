"""Controllers behind one interface (docs/DESIGN.md, "Controllers"):
``init(params, key) -> state`` and
``apply(params, state, measurement, reference_sample) -> (u, state)``.

A trained run becomes a controller one layer up: :func:`jaxtrack.learned.load_controller`."""

from jaxtrack.controllers import registry
from jaxtrack.controllers.anfis import NNFZOptions, PretrainOptions, nnfz
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.fusion import fuse, fusion_weights
from jaxtrack.controllers.hybrid import hybrid_fixed
from jaxtrack.controllers.kanayama import kanayama
from jaxtrack.controllers.lqr import lqr
from jaxtrack.controllers.pd import pd
from jaxtrack.controllers.smc import smc

#: Controllers that ``evaluate.py`` can build by name, with their documented defaults
#: (a view of :data:`jaxtrack.controllers.registry.ENTRIES`, read at each use).
REGISTRY = registry.BUILDERS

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
    "smc",
]
