"""jaxtrack: learning-augmented trajectory tracking of wheeled robots in JAX.

The public API: :func:`simulate`, :func:`evaluate_metrics`, :func:`check_feasibility`,
:class:`RobotParams`, the ``references``, ``controllers``, ``disturbances`` and ``metrics`` modules.
"""

from jaxtrack import controllers, disturbances, metrics, references
from jaxtrack.references import check_feasibility
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import Rollout, evaluate_metrics, simulate

__all__ = [
    "RobotParams",
    "Rollout",
    "check_feasibility",
    "controllers",
    "disturbances",
    "evaluate_metrics",
    "metrics",
    "references",
    "simulate",
]
__version__ = "0.1.0"
