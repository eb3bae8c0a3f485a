"""The training-research table of docs/HYBRID.md ("Training results"), from run directories.

One row per ``train.py`` run: the settings that differ from today's ``TrainConfig``
defaults, the validation RMSE of the zero action and of the final policy, and the final
comparison's paired RMSE ratios (mean [95 % CI]) against each baseline it ran.

    PYTHONPATH=. python benchmarks/training_runs.py runs/e1 runs/e2 --against hybrid-fixed
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxtrack.comparison import ratio_text
from jaxtrack.learned import RUN_FILE, SUMMARY_FILE, TrainConfig


def changed_settings(config: dict) -> list[str]:
    """``name=value`` for every setting (td3.*, env.*, top level) that differs from the
    current defaults; the run's identity (seed, out, resume, ...) is left out. A setting
    that did not exist when the run was made is read as the engine's default, which the
    run used (``TrainConfig.from_dict``)."""
    defaults = TrainConfig().to_dict()
    config = TrainConfig.from_dict(config).to_dict()
    skip = {"out", "resume", "overwrite", "progress", "baselines", "final_evaluation"}
    out = []
    for key, value in config.items():
        if key in skip:
            continue
        if isinstance(value, dict):
            base = defaults.get(key, {})
            out += [f"{key}.{k}={v}" for k, v in value.items() if base.get(k) != v]
        elif defaults.get(key) != value:
            out.append(f"{key}={value}")
    return out


def row(run: Path, against: str) -> str:
    config = json.loads((run / RUN_FILE).read_text())
    summary = json.loads((run / SUMMARY_FILE).read_text())
    zero = summary.get("zero_action_validation") or {}
    final = summary.get("final", {})
    ratios = []
    for cell in summary.get("comparison", []):
        entry = cell["ratio"].get(against)
        if entry is not None:
            entry = {k: float("nan") if v is None else v for k, v in entry.items()}
            ratios.append(f"{cell['reference']} {cell['scenario']} {ratio_text(entry)}")
    timings = summary.get("timings", {})
    wall = timings.get("train_call_s", 0.0) + timings.get("final_evaluation_s", 0.0)

    def mm(value: float | None) -> str:
        return "n/a" if value is None else f"{1000 * value:.1f}"

    changed = ", ".join(f"`{c}`" for c in changed_settings(config)) or "the defaults"
    return (
        f"| {run.name} | {changed} | {mm(zero.get('val_rmse'))} | "
        f"{mm(final.get('val_rmse'))} | {'; '.join(ratios) or 'n/a'} | {wall:.0f} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="train.py run directories")
    parser.add_argument("--against", default="hybrid-fixed", help="baseline of the ratios")
    args = parser.parse_args(argv)
    missing = [str(r) for r in args.runs if not (r / SUMMARY_FILE).is_file()]
    if missing:
        print(f"error: no {SUMMARY_FILE} in {', '.join(missing)}.", file=sys.stderr)
        return 2
    print(
        f"| run | settings that differ from the defaults | zero-action val RMSE (mm) | "
        f"final val RMSE (mm) | paired RMSE ratio / {args.against}, mean [95 % CI] | "
        "train + comparison (s) |"
    )
    print("|---|---|---:|---:|---|---:|")
    for run in args.runs:
        print(row(run, args.against))
    return 0


if __name__ == "__main__":
    sys.exit(main())
