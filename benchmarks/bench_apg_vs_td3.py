"""TD3 against the analytic-gradient trainer (``train.py --algorithm apg``) on the tracking
task at equal wall time, scored by train.py's own validation (docs/RL.md, "Analytic policy
gradients").

    python benchmarks/bench_apg_vs_td3.py --seeds 0 1 2 --out runs/apg-vs-td3

For each seed in turn (interleaved, so both meet the same machine load):

1. ``python train.py --seed S --out OUT/td3-seedS --no-final-evaluation``, every other
   setting at its default; its ``metrics.csv`` gives the wall time of its training loop
   (``wall_s``: the first chunk's compilation and the validations included).
2. ``python train.py --algorithm apg --seed S --out OUT/apg-seedS --no-final-evaluation
   --apg.max-seconds <that wall time>`` with ``--apg-args`` (its other settings), so the
   analytic-gradient run stops at the same wall time, its compilation and validations
   included.

Both validate on the same references, offsets and noise (``make_validator`` of their own
configs, which differ only in the trainer). Both run with the persistent compilation cache
off (``JAXTRACK_COMPILE_CACHE=off``), each compiling its programs. Prints a markdown table
per seed and trainer: the zero action's validation RMSE, the best and the last validation
RMSE (mm) and when the best came (s), environment steps and updates per second; ``--report``
also writes it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COLD = {**os.environ, "JAXTRACK_COMPILE_CACHE": "off"}


def train(args: list[str]) -> None:
    """``python train.py ARGS`` from the repository's root, cache off; stopped with us."""
    with subprocess.Popen([sys.executable, "train.py", *args], cwd=ROOT, env=COLD) as child:
        try:
            child.wait()
        except BaseException:
            child.terminate()
            raise
    if child.returncode:
        raise SystemExit(f"error: train.py {' '.join(args)} exited with {child.returncode}.")


def rows(run: Path) -> list[dict[str, float]]:
    with open(run / "metrics.csv", newline="") as f:
        return [
            {k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def summary_row(seed: int, trainer: str, run: Path) -> str:
    """One table row of ``run``: zero action, best and last validation (mm), when the best
    came (s), rates after the first update or chunk, wall time."""
    table = rows(run)
    summary = json.loads((run / "summary.json").read_text())
    validated = [r for r in table if math.isfinite(r.get("val_rmse", math.nan))]
    best = min(validated, key=lambda r: r["val_rmse"])
    timings = summary["timings"]
    zero = 1000 * summary["zero_action_validation"]["val_rmse"]
    return (
        f"| {seed} | {trainer} | {zero:.2f} | {1000 * best['val_rmse']:.2f} | {best['wall_s']:.0f} "
        f"| {1000 * validated[-1]['val_rmse']:.2f} | {table[-1]['wall_s']:.0f} "
        f"| {timings.get('env_steps_per_s', math.nan):.0f} "
        f"| {timings.get('updates_per_s', math.nan):.1f} | {len(validated)} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=Path("runs/apg-vs-td3"))
    parser.add_argument(
        "--apg-args",
        default="--num-envs 128 --apg.iterations 100000 --apg.learning-rate 1e-4 "
        "--validate-every 50",
        help="train.py options of the apg runs besides --algorithm, --seed, --out and the "
        "wall-time limit",
    )
    parser.add_argument("--report", type=Path, default=None, help="also write the table here")
    args = parser.parse_args()
    lines = [
        f"apg runs: {args.apg_args}",
        "",
        "| seed | trainer | zero action (mm) | best validation (mm) | at (s) "
        "| last validation (mm) | wall (s) | env steps/s | updates/s | validations |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for seed in args.seeds:
        td3 = args.out / f"td3-seed{seed}"
        apg = args.out / f"apg-seed{seed}"
        if not (td3 / "summary.json").is_file():
            train(["--seed", str(seed), "--out", str(td3), "--no-final-evaluation", "--overwrite"])
        budget = rows(td3)[-1]["wall_s"]
        train(
            [
                "--algorithm",
                "apg",
                "--seed",
                str(seed),
                "--out",
                str(apg),
                "--no-final-evaluation",
                "--overwrite",
                "--apg.max-seconds",
                f"{budget:.1f}",
                *args.apg_args.split(),
            ]
        )
        lines += [summary_row(seed, "td3", td3), summary_row(seed, "apg", apg)]
        print("\n".join(lines[-2:]), flush=True)
    text = "\n".join(lines)
    print("\n" + text)
    if args.report is not None:
        args.report.write_text(text + "\n")


if __name__ == "__main__":
    main()
