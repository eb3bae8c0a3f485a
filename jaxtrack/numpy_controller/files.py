"""The exported file: the ``.npz`` layout (:data:`FORMAT_VERSION`, the arrays each kind
needs), :func:`check_arrays` and :func:`load`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .controller import NumpyController

#: Version of the ``.npz`` layout; :func:`load` refuses any other.
FORMAT_VERSION = 1
#: File names that ``python -m jaxtrack.export --format numpy`` writes.
WEIGHTS_FILE = "controller.npz"
#: The directory the package is copied to, and the file a loader imports from it.
MODULE_DIR = "jaxtrack_controller"
MODULE_FILE = MODULE_DIR + "/__init__.py"
#: The adapting NNFZ's arrays (its premises, consequents, RLS settings and scales).
NNFZ_ARRAYS = (
    "nnfz_centres",
    "nnfz_log_widths",
    "nnfz_consequents",
    "nnfz_inputs",
    "nnfz_scalars",
    "nnfz_input_scales",
    "nnfz_output_scales",
    "nnfz_adapt",
)
#: Arrays every file of each kind must hold (besides ``format_version`` and ``kind``).
REQUIRED = {
    "kanayama": ("kx", "ky", "ktheta"),
    "pd": ("kp", "kd"),
    "smc": ("lam", "eta", "phi"),
    "lqr": ("lqr_table", "lqr_v_axis", "lqr_w_axis", "lqr_v_floor"),
    "nnfz": (
        *NNFZ_ARRAYS,
        "lam",
        "eta",
        "phi",
    ),
    "hybrid-fixed": (
        "hybrid_gains",
        "phi",
        *NNFZ_ARRAYS,
    ),
}
#: A trained run: the actor, the held decision and one structure's arrays.
POLICY_REQUIRED = (
    "structure",
    "actor_layers",
    "decision_interval",
    "ts",
    "obs_error_scale",
    "obs_rate_scale",
    "obs_integral_clip",
    "obs_reference_scale",
)
STRUCTURE_REQUIRED = {
    "hybrid": (
        "ranges_low",
        "ranges_centre",
        "ranges_high",
        "ranges_log",
        "phi",
        *NNFZ_ARRAYS,
    ),
    "td3": ("limits",),
    "td3-pd": ("ranges_low", "ranges_centre", "ranges_high", "ranges_log"),
    "lqr-rl": ("bound", "lqr_table", "lqr_v_axis", "lqr_w_axis", "lqr_v_floor"),
}


def check_arrays(arrays: Mapping[str, np.ndarray], path: str = "<arrays>") -> None:
    """Refuse (one sentence, ``ValueError``) arrays of another format version, of an
    unknown kind or with a missing array."""
    if "format_version" not in arrays:
        raise ValueError(f"{path} is not a jaxtrack NumPy controller (no format_version).")
    version = int(arrays["format_version"])
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format version {version}, but this module reads version "
            f"{FORMAT_VERSION}; export the controller again with this jaxtrack."
        )
    kind = str(arrays["kind"]) if "kind" in arrays else None
    if kind == "policy":
        structure = str(arrays["structure"]) if "structure" in arrays else None
        if structure is not None and structure not in STRUCTURE_REQUIRED:
            raise ValueError(f"{path} holds an unknown policy structure {structure!r}.")
        needed = POLICY_REQUIRED + STRUCTURE_REQUIRED.get(structure, ())
        if "actor_layers" in arrays:
            n = int(arrays["actor_layers"])
            needed += tuple(f"actor_{w}_{i}" for i in range(n) for w in ("kernel", "bias"))
    elif kind in REQUIRED:
        needed = REQUIRED[kind]
    else:
        raise ValueError(f"{path} holds an unknown controller kind {kind!r}.")
    missing = [name for name in needed if name not in arrays]
    if missing:
        raise ValueError(
            f"{path} lacks the array(s) {', '.join(missing)} of a {kind!r} controller; export "
            "it again."
        )


def load(path: str | Path) -> NumpyController:
    """The controller in ``path``: an exported directory (its ``controller.npz``) or the
    ``.npz`` file. Refuses (one sentence, ``ValueError``) a missing or unreadable file,
    another format version, or a missing array."""
    path = Path(path)
    if path.is_dir():
        path = path / WEIGHTS_FILE
    if not path.is_file():
        raise ValueError(f"{path} does not exist; export a controller there first.")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{path} is not a readable .npz file ({error}).") from None
    check_arrays(arrays, str(path))
    return NumpyController(arrays, str(path))
