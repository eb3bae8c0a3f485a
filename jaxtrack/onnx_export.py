"""A trained run's actor as an ONNX model (docs/DEPLOY.md, "ONNX (the actor only)").

:func:`export_onnx` writes ``OUT/actor.onnx``: the actor's MLP (ReLU hidden layers, tanh
output, :class:`jaxtrack.rl.networks.Actor`) from observation to action in [-1, 1], built
node by node with the ``onnx`` package (``Gemm``, ``Relu``, ``Tanh``) from the weights that
the NumPy export reads (:func:`jaxtrack.numpy_export.controller_arrays`), and
``OUT/actor_onnx.json``, the observation layout it expects. The observation's construction,
the decoding of the action and the laws below it are not in the model: the NumPy export
(``--format numpy``) has them. ``python -m jaxtrack.export RUN OUT --format onnx`` calls it;
it needs the optional extra ``pip install -e ".[onnx]"``.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxtrack.learned import load_controller
from jaxtrack.numpy_controller.controller import actor_layers
from jaxtrack.numpy_export import BASELINES, controller_arrays
from jaxtrack.paths import check_new_directory, write_atomic

#: The model and its description in OUT.
ONNX_FILE = "actor.onnx"
INFO_FILE = "actor_onnx.json"
INPUT_NAME = "observation"
OUTPUT_NAME = "action"
#: ONNX opset of the model (Gemm, Relu and Tanh are unchanged since 13 and 14).
OPSET = 17
#: The names of eq. 13's 13 observation values (``jaxtrack.tracking.observation``).
OBSERVATION_NAMES = (
    "e_x / obs_error_scale[0]",
    "e_y / obs_error_scale[1]",
    "e_theta / obs_error_scale[2]",
    "de_x / obs_rate_scale[0]",
    "de_y / obs_rate_scale[1]",
    "de_theta / obs_rate_scale[2]",
    "clip(int e_x) / obs_integral_clip",
    "clip(int e_y) / obs_integral_clip",
    "clip(int e_theta) / obs_integral_clip",
    "v_d / v_max",
    "w_d / w_max",
    "dv_d / a_max",
    "dw_d / alpha_max",
)


def require_onnx() -> Any:
    """The ``onnx`` module, or one sentence (``ValueError``) naming the extra to install."""
    try:
        return importlib.import_module("onnx")
    except ImportError:
        raise ValueError(
            "--format onnx needs the optional packages onnx and onnxruntime: "
            'pip install -e ".[onnx]".'
        ) from None


def actor_model(layers: list[tuple[np.ndarray, np.ndarray]]) -> Any:
    """The ONNX ``ModelProto`` of the actor with these layers: ``observation`` [batch, obs]
    float32 -> ``action`` [batch, actions] in [-1, 1]; ``batch`` is a dynamic dimension."""
    onnx = require_onnx()
    helper, tp = onnx.helper, onnx.TensorProto
    initializers, nodes, x = [], [], INPUT_NAME
    for i, (kernel, bias) in enumerate(layers):
        last = i == len(layers) - 1
        w, b, y = f"kernel_{i}", f"bias_{i}", f"dense_{i}"
        initializers += [
            onnx.numpy_helper.from_array(np.asarray(kernel, np.float32), w),
            onnx.numpy_helper.from_array(np.asarray(bias, np.float32), b),
        ]
        nodes.append(helper.make_node("Gemm", [x, w, b], [y], name=f"Dense_{i}"))
        x = OUTPUT_NAME if last else f"relu_{i}"
        nodes.append(helper.make_node("Tanh" if last else "Relu", [y], [x], name=f"act_{i}"))
    obs_size, action_size = int(layers[0][0].shape[0]), int(layers[-1][0].shape[1])
    graph = helper.make_graph(
        nodes,
        "jaxtrack_actor",
        [helper.make_tensor_value_info(INPUT_NAME, tp.FLOAT, ["batch", obs_size])],
        [helper.make_tensor_value_info(OUTPUT_NAME, tp.FLOAT, ["batch", action_size])],
        initializers,
    )
    opsets = [helper.make_opsetid("", OPSET)]
    model = helper.make_model(
        graph,
        opset_imports=opsets,
        ir_version=helper.find_min_ir_version_for(opsets),
        producer_name="jaxtrack",
    )
    onnx.checker.check_model(model)
    return model


def _floats(x: np.ndarray) -> list[float]:
    """float32 values as the shortest decimals that read back to them (0.3, not 0.300000012)."""
    return [float(str(v)) for v in np.atleast_1d(np.asarray(x, np.float32))]


def observation_info(arrays: dict[str, np.ndarray], source: str) -> dict[str, Any]:
    """The layout of the model's input and output (``OUT/actor_onnx.json``)."""
    obs_size = int(arrays["actor_kernel_0"].shape[0])
    action_size = int(arrays[f"actor_kernel_{int(arrays['actor_layers']) - 1}"].shape[1])
    history = int(arrays["history"])
    row = [f"action[{j}]" for j in range(action_size)]
    row += ["command v / v_max", "command w / w_max", "v / v_max", "w / w_max"]
    names = list(OBSERVATION_NAMES)
    names += [f"history row {r} (newest first): {x}" for r in range(history) for x in row]
    if len(names) != obs_size:
        raise ValueError(f"the actor takes {obs_size} observation values, not {len(names)}.")
    v_max, w_max, a_max, alpha_max = _floats(arrays["obs_reference_scale"])
    return {
        "model": ONNX_FILE,
        "exported_from": source,
        "structure": str(arrays["structure"]),
        "input": {"name": INPUT_NAME, "shape": ["batch", obs_size], "dtype": "float32"},
        "output": {"name": OUTPUT_NAME, "shape": ["batch", action_size], "range": [-1.0, 1.0]},
        "observation": names,
        "obs_error_scale": _floats(arrays["obs_error_scale"]),
        "obs_rate_scale": _floats(arrays["obs_rate_scale"]),
        "obs_integral_clip": _floats(arrays["obs_integral_clip"])[0],
        "v_max": v_max,
        "w_max": w_max,
        "a_max": a_max,
        "alpha_max": alpha_max,
        "history": history,
        "decision_interval": int(arrays["decision_interval"]),
        "ts": _floats(arrays["ts"])[0],
        "note": (
            "The actor only. The observation (non-finite entries set to 0), the decoding of "
            "the action and the laws below it are those of the NumPy export (python -m "
            "jaxtrack.export RUN OUT --format numpy; docs/DEPLOY.md)."
        ),
    }


def export_onnx(source: str | os.PathLike, out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``out/actor.onnx`` (:func:`actor_model` of the run's actor) and
    ``out/actor_onnx.json`` (:func:`observation_info`) for the run directory ``source``.

    ``out`` must be new or empty unless ``overwrite`` (then those two files are replaced,
    others left alone). One sentence (``ValueError``) for a baseline name (no actor), a
    missing ``onnx`` package or what :func:`jaxtrack.learned.load_run` refuses."""
    target = Path(out)
    check_new_directory(target, overwrite)
    text = str(source)
    if text in BASELINES and not Path(text).exists():
        raise ValueError(
            f"{text} is a baseline, which has no actor to export; --format onnx takes a "
            "trained run (--format numpy exports baselines)."
        )
    require_onnx()  # before the load
    arrays = controller_arrays(load_controller(source))
    model = actor_model(actor_layers(arrays))
    target.mkdir(parents=True, exist_ok=True)
    write_atomic(target / ONNX_FILE, model.SerializeToString())
    info = json.dumps(observation_info(arrays, text), indent=2) + "\n"
    write_atomic(target / INFO_FILE, info)
    return target
