"""Export trained runs in their small, loadable form (:func:`jaxtrack.learned.export_model`), any
controller as NumPy code plus weights (``--format numpy``), or a run's actor as ONNX (``--format
onnx``; docs/DEPLOY.md).

    python -m jaxtrack.export runs/hybrid-seeds0-2/seed-0 models/hybrid-seed0
    python -m jaxtrack.export models/hybrid-seed0 deploy/hybrid --format numpy
    python -m jaxtrack.export smc deploy/smc --format numpy
    python -m jaxtrack.export models/hybrid-seed0 deploy/hybrid-onnx --format onnx

``--format jax`` (the default) writes the run's ``train_config.json`` and its actor
parameters (``actor.msgpack``; no replay buffer, critics or optimiser states: a few kB to a
few hundred kB). The directory it writes is a controller like the run: ``evaluate.py
--controllers models/hybrid-seed0``, :func:`jaxtrack.learned.load_controller` and
:func:`jaxtrack.learned.load_run` take it.

``--format numpy`` writes ``controller.npz`` (the controller's arrays, with a format
version) and ``jaxtrack_controller/`` (the package :mod:`jaxtrack.numpy_controller`,
which needs NumPy only): a run directory, or a baseline by name (kanayama, smc, lqr, pd, nnfz,
hybrid-fixed, default gains).

``--format onnx`` writes a trained run's actor alone as ``actor.onnx`` (observation
``[batch, obs]`` float32 -> action ``[batch, actions]`` in [-1, 1]) and ``actor_onnx.json``
(the observation layout); :mod:`jaxtrack.onnx_export`, the optional extra ``pip install -e
".[onnx]"``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from jaxtrack import compile_cache
from jaxtrack.learned import export_model
from jaxtrack.numpy_export import export_numpy
from jaxtrack.onnx_export import export_onnx
from jaxtrack.paths import check_new_directory


@dataclass
class ExportConfig:
    """Export one training run (or, with --format numpy, a baseline by name)."""

    run: Annotated[str, tyro.conf.Positional]
    """Run directory of train.py (one agent's directory for a --seeds group); with
    --format numpy also a baseline name (kanayama, smc, lqr, pd, nnfz, hybrid-fixed)."""
    out: Annotated[Path, tyro.conf.Positional]
    """New (or empty) directory for the model."""
    format: Literal["jax", "numpy", "onnx"] = "jax"
    """jax: train_config.json + actor.msgpack; numpy: controller.npz + jaxtrack_controller/;
    onnx: actor.onnx (the actor only, observation -> action in [-1, 1]) + actor_onnx.json
    (its observation layout), trained runs only, needs pip install -e ".[onnx]"."""
    overwrite: bool = False
    """With --format numpy or onnx: replace the exported files in an existing, non-empty OUT."""


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ExportConfig, args=argv, description=__doc__.split("\n\n")[0])

    try:
        # the output directory first, before the heavy imports and the load
        replaces = config.format in ("numpy", "onnx")
        check_new_directory(config.out, config.overwrite if replaces else None)
        compile_cache.enable()
        if config.format == "numpy":
            out = export_numpy(config.run, config.out, overwrite=config.overwrite)
        elif config.format == "onnx":
            out = export_onnx(config.run, config.out, overwrite=config.overwrite)
        else:
            if config.overwrite:
                raise ValueError("--overwrite applies to --format numpy and onnx only.")
            out = export_model(Path(config.run), config.out)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"exported {config.run} to {out} ({config.format}, {size / 1024:.1f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
