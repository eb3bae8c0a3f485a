"""Export trained runs in their small, loadable form (``training.export_model``).

    python -m jaxtrack.export runs/hybrid-seeds0-2/seed-0 models/hybrid-seed0

Writes the run's ``train_config.json`` and its actor parameters (``actor.msgpack``; no
replay buffer, critics or optimiser states: a few kB to a few hundred kB). The directory
it writes is a controller like the run: ``evaluate.py --controllers models/hybrid-seed0``,
``jaxtrack.controllers.trained(...)`` and ``training.load_run(...)`` take it.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro


@dataclass
class ExportConfig:
    """Export one training run."""

    run: Annotated[Path, tyro.conf.Positional]
    """Run directory of train.py (one agent's directory for a --seeds group)."""
    out: Annotated[Path, tyro.conf.Positional]
    """New (or empty) directory for the model."""


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ExportConfig, args=argv, description=__doc__.split("\n\n")[0])
    from jaxtrack.paths import check_new_directory

    try:
        check_new_directory(config.out)  # before the heavy imports and the load
        from jaxtrack.training import export_model

        out = export_model(config.run, config.out)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"exported {config.run} to {out} ({size / 1024:.1f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
