"""A controller as arrays for :mod:`jaxtrack.numpy_controller` (docs/DEPLOY.md).

:func:`controller_arrays` turns a JAX :class:`~jaxtrack.controllers.base.Controller`
(a baseline by name, or a trained run through :func:`jaxtrack.learned.load_controller`) into the
flat ``{name: array}`` layout of ``numpy_controller.FORMAT_VERSION``; :func:`export_numpy`
writes it to ``OUT/controller.npz`` with a copy of the NumPy-only package as
``OUT/jaxtrack_controller/``. ``python -m jaxtrack.export RUN OUT --format numpy`` calls it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from jaxtrack import numpy_controller as nc
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.lqr import table_axes
from jaxtrack.controllers.policy import PolicyParams
from jaxtrack.controllers.structures import (
    HybridStructureParams,
    LQRRLParams,
    PDStructureParams,
)
from jaxtrack.learned import load_controller
from jaxtrack.paths import check_new_directory

#: Baselines that export by name (``python -m jaxtrack.export smc OUT --format numpy``).
BASELINES = ("kanayama", "smc", "lqr", "pd", "nnfz", "hybrid-fixed")


def _f32(x: Any) -> np.ndarray:
    return np.asarray(x, np.float32)


def _nnfz_arrays(params: Any) -> dict[str, np.ndarray]:
    """The ANFIS (``NNFZParams``): premises, consequents, rule inputs and RLS constants."""
    if params.rls != "local":
        raise ValueError(
            f"the NumPy export implements the local RLS form only, not {params.rls!r}; build "
            "the NNFZ with rls='local'."
        )
    return {
        "nnfz_centres": _f32(params.premise.centres),
        "nnfz_log_widths": _f32(params.premise.log_widths),
        "nnfz_consequents": _f32(params.consequents),
        "nnfz_inputs": np.asarray(params.rules.inputs, np.int64),
        "nnfz_scalars": _f32(
            [params.forgetting, params.p0, params.p_max, params.eta0, params.beta]
        ),
        "nnfz_input_scales": _f32(params.input_scales),
        "nnfz_output_scales": _f32(params.output_scales),
        "nnfz_adapt": np.asarray(bool(params.adapt)),
    }


def _lqr_arrays(params: Any) -> dict[str, np.ndarray]:
    if params.schedule != "table":
        raise ValueError(
            "the NumPy export takes the LQR's gain table; build it with schedule='table'."
        )
    v_axis, w_axis = table_axes(params.v_floor)
    return {
        "lqr_table": _f32(params.table),
        "lqr_v_axis": _f32(v_axis),
        "lqr_w_axis": _f32(w_axis),
        "lqr_v_floor": _f32(params.v_floor),
    }


def _hybrid_layers(layers: Any) -> dict[str, np.ndarray]:
    return {**_nnfz_arrays(layers.nnfz), "phi": _f32(layers.phi)}


def _range_arrays(ranges: Any) -> dict[str, np.ndarray]:
    """A structure's gain ranges (``structures.GainRanges``)."""
    return {
        "ranges_low": _f32(ranges.low),
        "ranges_centre": _f32(ranges.centre),
        "ranges_high": _f32(ranges.high),
        "ranges_log": np.asarray(ranges.log, bool),
    }


def _policy_arrays(params: Any) -> dict[str, np.ndarray]:
    structure = params.held.structure
    out: dict[str, np.ndarray] = {"structure": np.asarray(structure.name)}
    layers = params.actor_params["params"]
    n = len(layers)
    out["actor_layers"] = np.asarray(n)
    for i in range(n):
        out[f"actor_kernel_{i}"] = _f32(layers[f"Dense_{i}"]["kernel"])
        out[f"actor_bias_{i}"] = _f32(layers[f"Dense_{i}"]["bias"])
    scales, robot = params.held.scales, params.robot
    out.update(
        decision_interval=np.asarray(int(params.decision_interval)),
        history=np.asarray(int(params.held.history)),
        ts=_f32(params.held.ts),
        obs_error_scale=_f32(scales.error),
        obs_rate_scale=_f32(scales.rate),
        obs_integral_clip=_f32(scales.integral_clip),
        obs_reference_scale=_f32([robot.v_max, robot.w_max, robot.a_max, robot.alpha_max]),
    )
    sp = structure.params
    if structure.name == "hybrid" and isinstance(sp, HybridStructureParams):
        out.update(**_range_arrays(sp.ranges), **_hybrid_layers(sp.layers))
    elif structure.name == "td3":
        out["limits"] = _f32(sp)
    elif structure.name == "td3-pd" and isinstance(sp, PDStructureParams):
        out.update(_range_arrays(sp.ranges))
    elif structure.name == "lqr-rl" and isinstance(sp, LQRRLParams):
        out.update(bound=_f32(sp.bound), **_lqr_arrays(sp.lqr))
    else:
        raise ValueError(f"the NumPy export does not know the policy structure {structure.name!r}.")
    return out


def controller_arrays(controller: Controller) -> dict[str, np.ndarray]:
    """The arrays of ``controller`` in the layout of ``numpy_controller.FORMAT_VERSION``.

    Takes ``kanayama``, the corrected ``smc``, ``lqr`` (gain table), ``pd``, ``nnfz`` (local
    RLS), ``hybrid-fixed`` and trained policies (``hybrid``, ``td3``, ``lqr-rl``); refuses
    anything else with one sentence."""
    if not isinstance(controller, Controller):
        raise ValueError(f"expected a jaxtrack Controller, got {type(controller).__name__}.")
    name, p = controller.name, controller.params
    head = {"format_version": np.asarray(nc.FORMAT_VERSION), "name": np.asarray(name)}
    if name == "kanayama":
        body = {"kx": _f32(p.kx), "ky": _f32(p.ky), "ktheta": _f32(p.ktheta)}
    elif name == "smc":
        body = {"lam": _f32(p.lam), "eta": _f32(p.eta), "phi": _f32(p.phi)}
    elif name == "pd":
        body = {"kp": _f32(p.kp), "kd": _f32(p.kd)}
    elif name == "lqr":
        body = _lqr_arrays(p)
    elif name == "nnfz":
        body = {
            **_nnfz_arrays(p),
            "lam": _f32(p.teacher.lam),
            "eta": _f32(p.teacher.eta),
            "phi": _f32(p.teacher.phi),
        }
    elif name == "hybrid-fixed":
        g = p.gains
        flat = np.concatenate([_f32(x).ravel() for x in (g.kp, g.kd, g.lam, g.eta, g.logits)])
        body = {"hybrid_gains": flat, **_hybrid_layers(p.layers)}
    elif isinstance(p, PolicyParams):
        name = "policy"
        body = _policy_arrays(p)
    else:
        raise ValueError(
            f"the NumPy export does not know the controller {name!r}; it takes "
            f"{', '.join(BASELINES)} and trained runs."
        )
    arrays = {**head, "kind": np.asarray(name), **body}
    nc.check_arrays(arrays, f"the export of {controller.name!r}")
    return arrays


def resolve(source: str | os.PathLike) -> Controller:
    """A baseline name of :data:`BASELINES` (default gains) or a run directory."""
    text = str(source)
    if text in BASELINES and not Path(text).exists():
        return REGISTRY[text]()
    return load_controller(source)


def export_numpy(
    source: str | os.PathLike | Controller, out: str | os.PathLike, overwrite: bool = False
) -> Path:
    """Write ``out/controller.npz`` (the arrays of :func:`controller_arrays`) and
    ``out/jaxtrack_controller/`` (a copy of the package :mod:`jaxtrack.numpy_controller`;
    ``import jaxtrack_controller`` with ``out`` on ``sys.path``).

    ``source``: a Controller, a baseline name or a run directory. ``out`` must be new or
    empty unless ``overwrite`` (then the weights and the package are replaced, and an
    older export's ``jaxtrack_controller.py`` removed, others left alone); one sentence
    (``ValueError``) otherwise."""
    target = Path(out)
    check_new_directory(target, overwrite)
    controller = source if isinstance(source, Controller) else resolve(source)
    arrays = controller_arrays(controller)
    target.mkdir(parents=True, exist_ok=True)
    tmp = target / (nc.WEIGHTS_FILE + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, target / nc.WEIGHTS_FILE)
    package = target / nc.MODULE_DIR
    if package.is_dir():
        shutil.rmtree(package)
    (target / (nc.MODULE_DIR + ".py")).unlink(missing_ok=True)  # an older export's one file
    source_dir = Path(nc.__file__).parent
    shutil.copytree(source_dir, package, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return target
