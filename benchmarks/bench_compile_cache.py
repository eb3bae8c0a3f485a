"""Wall time of one ``evaluate.py`` command with the persistent compilation cache off, cold
(an empty cache directory, written during the run) and warm (a directory an earlier run of the
same command filled), each in a fresh process, in interleaved rounds; ``--baseline DIR`` adds
the same command run from another checkout (e.g. a ``git worktree`` of an older commit), with
whatever cache setting that checkout has, as the first row of each round; ``--modes`` picks
which of off, cold and warm run. Every run's standard output (the tables) is compared with the
first row's (a line diff, leaving out the wall-time line).

    python benchmarks/bench_compile_cache.py --rounds 3 -- \
        --controllers smc lqr --variants feasible --robots 1024 --duration 60

Everything after ``--`` is passed to ``evaluate.py``. Prints a Markdown table (median and range
over the rounds, and each row's ratio to the first row of the same round) and the command line.
"""

from __future__ import annotations

import argparse
import difflib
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


def run_once(args: list[str], cache: str, checkout: Path = ROOT) -> tuple[float, list[str]]:
    """Seconds of one ``evaluate.py`` process of ``checkout`` with ``JAXTRACK_COMPILE_CACHE``,
    and the lines it printed, less the wall-time line."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAXTRACK_COMPILE_CACHE"] = cache
    env["PYTHONPATH"] = str(checkout)
    started = time.perf_counter()
    out = subprocess.run(
        [sys.executable, str(checkout / "evaluate.py"), *args],
        cwd=checkout,
        env=env,
        check=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    seconds = time.perf_counter() - started
    return seconds, [line for line in out.stdout.splitlines() if "s wall" not in line]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--baseline", type=Path, help="another checkout, run first each round")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("evaluate_args", nargs=argparse.REMAINDER)
    options = parser.parse_args()
    args = (
        options.evaluate_args[1:] if options.evaluate_args[:1] == ["--"] else options.evaluate_args
    )
    rows = ([f"baseline {options.baseline}"] if options.baseline else []) + options.modes
    times: dict[str, list[float]] = {row: [] for row in rows}
    printed: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="jaxtrack-bench-cache-") as scratch:
        warm = str(Path(scratch) / "warm")
        if "warm" in rows:
            run_once(args, warm)  # fills the warm cache (not timed)
        for index in range(options.rounds):
            for row in rows:
                if options.baseline and row == rows[0]:
                    seconds, lines = run_once(args, "off", options.baseline.resolve())
                else:
                    cold = str(Path(scratch) / f"cold-{index}")
                    cache = {"off": "off", "cold": cold, "warm": warm}[row]
                    seconds, lines = run_once(args, cache)
                times[row].append(seconds)
                printed.setdefault(row, lines)
                print(f"# round {index + 1} {row}: {seconds:.1f} s", file=sys.stderr, flush=True)
    print(
        f"# {platform.machine()}, {os.cpu_count()} cores; {options.rounds} interleaved rounds, "
        "each run a fresh process"
    )
    print()
    print(f"| run | wall (s), median | range (s) | x {rows[0]}, per round: median (range) |")
    print("|---|---:|---:|---:|")
    for row in rows:
        ratios = [t / o for t, o in zip(times[row], times[rows[0]], strict=True)]
        print(
            f"| {row} | {statistics.median(times[row]):.1f} | {min(times[row]):.1f}-"
            f"{max(times[row]):.1f} | {statistics.median(ratios):.2f} "
            f"({min(ratios):.2f}-{max(ratios):.2f}) |"
        )
    print()
    first = printed[rows[0]]
    for row in rows[1:]:
        diff = [
            line
            for line in difflib.unified_diff(first, printed[row], rows[0], row, n=0, lineterm="")
            if line[:1] in "+-" and line[:3] not in ("+++", "---")
        ]
        verdict = "the same lines as" if not diff else f"{len(diff)} lines added or removed against"
        print(f"{row}: {verdict} {rows[0]} (every printed line but the wall time)")
        for line in diff[:20]:
            print(f"    {line}")
    print()
    print("Command: `python benchmarks/bench_compile_cache.py " + shlex.join(sys.argv[1:]) + "`")


if __name__ == "__main__":
    main()
