"""Wall time of one ``evaluate.py`` command with the persistent compilation cache off, cold
(an empty cache directory, written during the run) and warm (a directory an earlier run of the
same command filled), each in a fresh process, in interleaved rounds.

    python benchmarks/bench_compile_cache.py --rounds 3 -- \
        --controllers smc lqr --variants feasible --robots 1024 --duration 60

Everything after ``--`` is passed to ``evaluate.py``. Prints a Markdown table (median and range
over the rounds, and each mode's ratio to "off" in the same round) and the command line.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODES = ("off", "cold", "warm")


def run_once(args: list[str], cache: str) -> float:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAXTRACK_COMPILE_CACHE"] = cache
    started = time.perf_counter()
    subprocess.run(
        [sys.executable, str(ROOT / "evaluate.py"), *args],
        cwd=ROOT,
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("evaluate_args", nargs=argparse.REMAINDER)
    options = parser.parse_args()
    args = (
        options.evaluate_args[1:] if options.evaluate_args[:1] == ["--"] else options.evaluate_args
    )
    times: dict[str, list[float]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory(prefix="jaxtrack-bench-cache-") as scratch:
        warm = str(Path(scratch) / "warm")
        run_once(args, warm)  # fills the warm cache (not timed)
        for index in range(options.rounds):
            for mode in MODES:
                cache = {"off": "off", "cold": str(Path(scratch) / f"cold-{index}"), "warm": warm}
                seconds = run_once(args, cache[mode])
                times[mode].append(seconds)
                print(f"# round {index + 1} {mode}: {seconds:.1f} s", file=sys.stderr, flush=True)
    print(
        f"# {platform.machine()}, {os.cpu_count()} cores; {options.rounds} interleaved rounds, "
        "each run a fresh process"
    )
    print()
    print("| compilation cache | wall (s), median | range (s) | x off, per round: median (range) |")
    print("|---|---:|---:|---:|")
    for mode in MODES:
        ratios = [t / o for t, o in zip(times[mode], times["off"], strict=True)]
        print(
            f"| {mode} | {statistics.median(times[mode]):.1f} | {min(times[mode]):.1f}-"
            f"{max(times[mode]):.1f} | {statistics.median(ratios):.2f} "
            f"({min(ratios):.2f}-{max(ratios):.2f}) |"
        )
    print()
    print("Command: `python benchmarks/bench_compile_cache.py " + shlex.join(sys.argv[1:]) + "`")


if __name__ == "__main__":
    main()
