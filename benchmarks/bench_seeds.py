"""K seeds of train.py in one program (``--seeds K``) against K sequential train.py runs.

    PYTHONPATH=. python benchmarks/bench_seeds.py --seeds 3 --total-steps 204800 --rounds 2

Each round runs, in turn, K separate ``train.py --seed s`` commands (each process imports
JAX, builds the environment and compiles its own program, as a user starting K runs does),
one ``train.py --seeds K`` (``--batching vmap``) and one with ``--batching loop``; wall time
of the whole commands, final comparison off (it is one sweep either way). Prints a Markdown
table with the median and range over rounds and the per-round ratios.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent


@dataclasses.dataclass
class Options:
    seeds: int = 3
    """Agents (K)."""
    num_envs: int = 512
    """Environments per agent."""
    total_steps: int = 204_800
    """Environment steps per agent (train.py --total-steps)."""
    rounds: int = 2
    """Interleaved rounds."""
    controller: str = "hybrid"
    """Policy structure."""


def timed(args: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, env=env, capture_output=True
    )
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(proc.stderr.decode()[-2000:])
    return wall


def main(opt: Options) -> None:
    common = ["--controller", opt.controller, "--num-envs", str(opt.num_envs)]
    common += ["--total-steps", str(opt.total_steps), "--no-final-evaluation", "--no-progress"]
    walls: dict[str, list[float]] = {"sequential": [], "vmap": [], "loop": []}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(opt.rounds):
            out = Path(tmp) / f"round{r}"
            walls["sequential"].append(
                sum(
                    timed([*common, "--seed", str(s), "--out", str(out / f"seq-{s}")])
                    for s in range(opt.seeds)
                )
            )
            for batching in ("vmap", "loop"):
                args = [*common, "--seeds", str(opt.seeds), "--batching", batching]
                walls[batching].append(timed([*args, "--out", str(out / batching)]))
            shutil.rmtree(out)
    load.append(os.getloadavg()[0])

    def stat(values: list[float]) -> str:
        v = np.asarray(values)
        return f"{np.median(v):.1f} ({v.min():.1f}-{v.max():.1f})"

    print(
        f"Produced by `PYTHONPATH=. python benchmarks/bench_seeds.py --seeds {opt.seeds} "
        f"--total-steps {opt.total_steps} --rounds {opt.rounds}`.\n"
    )
    print(
        f"{platform.machine()}, {os.cpu_count()} cores; {opt.controller}, {opt.num_envs} "
        f"environments per agent, {opt.total_steps} steps per agent; {opt.rounds} rounds; "
        f"load average (1 min) {load[0]:.1f} at start, {load[1]:.1f} at end.\n"
    )
    print("| run | wall s, median (range) | K sequential runs / this, per round |")
    print("|---|---:|---:|")
    seq = np.asarray(walls["sequential"])
    print(f"| {opt.seeds} sequential train.py runs | {stat(walls['sequential'])} | |")
    for batching in ("vmap", "loop"):
        ratio = seq / np.asarray(walls[batching])
        print(
            f"| train.py --seeds {opt.seeds} --batching {batching} | {stat(walls[batching])} | "
            f"{np.median(ratio):.2f}x ({ratio.min():.2f}-{ratio.max():.2f}) |"
        )


if __name__ == "__main__":
    main(tyro.cli(Options))
