"""jaxtrack: learning-augmented trajectory tracking of wheeled robots in JAX.

The public API: :func:`simulate`, :func:`check_feasibility`, :class:`RobotParams`, the
``references``, ``controllers``, ``disturbances`` and ``metrics`` modules.

They are loaded on first use (PEP 562), so ``import jaxtrack.rl`` (the TD3 engine, which
needs none of them) does not pay for the tracking stack; ``import jaxtrack as jt;
jt.simulate`` works as before.
"""

from __future__ import annotations

import importlib as _importlib
import importlib.util as _importlib_util
import types as _types
import typing as _typing

if _typing.TYPE_CHECKING:  # for type checkers and IDEs; at run time these load lazily
    from jaxtrack import controllers, disturbances, metrics, references
    from jaxtrack.references import check_feasibility
    from jaxtrack.robot import RobotParams
    from jaxtrack.rollout import Rollout, simulate

# public name -> (module, attribute in it, or None for the module itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "RobotParams": ("jaxtrack.robot", "RobotParams"),
    "Rollout": ("jaxtrack.rollout", "Rollout"),
    "check_feasibility": ("jaxtrack.references", "check_feasibility"),
    "controllers": ("jaxtrack.controllers", None),
    "disturbances": ("jaxtrack.disturbances", None),
    "metrics": ("jaxtrack.metrics", None),
    "references": ("jaxtrack.references", None),
    "simulate": ("jaxtrack.rollout", "simulate"),
}

__all__ = [  # the keys of _LAZY, written out for tools that read __all__ statically
    "RobotParams",
    "Rollout",
    "check_feasibility",
    "controllers",
    "disturbances",
    "metrics",
    "references",
    "simulate",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> _typing.Any:
    """Import a public name of :data:`__all__`, or a submodule, on first access (PEP 562)."""
    if name in _LAZY:
        module_name, attr = _LAZY[name]
        module = _importlib.import_module(module_name)
        value = module if attr is None else getattr(module, attr)
        globals()[name] = value  # later look-ups skip this function
        return value
    # any submodule, as an attribute (``jt.rollout.random_offsets``), as before
    if not name.startswith("_") and _importlib_util.find_spec(f"{__name__}.{name}") is not None:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    loaded = {n for n, v in globals().items() if isinstance(v, _types.ModuleType)}
    return sorted((set(__all__) | {"__version__"} | loaded) - {n for n in loaded if n[0] == "_"})
