"""The evaluation sweep, old against new: wall time, peak memory, effective robot-steps/s.

Runs ``python evaluate.py`` (the default 80 cells: kanayama smc lqr nnfz x circle,
figure_eight x paper, feasible x 5 scenarios) in a fresh process per round, compilation
included, as a user runs it: the OLD code (the sweep as of commit 6feda7d, which recorded
every trajectory) and the NEW (this tree), interleaved round by round, each under
``/usr/bin/time -v`` for its peak resident memory; and, in the same rounds, the bare
rollout of ``benchmarks/bench_rollout.py`` on the same device count, for the effective
rate. Both sweeps get the same explicit gains (``--gain``), so a change of the default
gains cannot make them run different controllers, and the script compares their Markdown
tables digit by digit (the new output appends the Lyapunov table, which the old lacks).

    python benchmarks/bench_sweep.py                      # the numbers in docs/PERFORMANCE.md
    python benchmarks/bench_sweep.py --old-tree /tmp/old  # an existing checkout of 6feda7d
    python benchmarks/bench_sweep.py --robots 64 --duration 6 --rounds 1   # a quick look
    python benchmarks/bench_sweep.py --nnfz-batches 300   # 20 NNFZ cells: 1, 4 or 20 per batch

Without ``--old-tree`` it creates one with ``git worktree add --detach`` at
``/tmp/jaxtrack-sweep-old`` (kept for the next run). The machine may be shared with other
jobs: interleaving old and new makes each round's ratio a fair comparison under the same
load, and the table gives every round.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OLD_COMMIT = "6feda7d"
#: The default gains at 6feda7d, passed to both sweeps. The NNFZ's SMC teacher is its
#: default ``smc()`` in each tree (not a number ``--gain`` can set).
GAINS = [
    "kanayama.kx=4.0",
    "kanayama.ky=64.0",
    "kanayama.ktheta=12.0",
    "smc.lam=2.0,1.0",
    "smc.eta=0.0,2.0",
    "smc.phi=0.2,0.2",
    "lqr.q=8.0,8.0,0.0625",
    "lqr.r=1.0,0.0625",
    "nnfz.forgetting=0.995",
    "nnfz.eta0=0.01",
    "nnfz.beta=0.1",
]
CONTROLLERS = ["kanayama", "smc", "lqr", "nnfz"]
CELLS = len(CONTROLLERS) * 2 * 2 * 5


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old-tree", type=Path, default=None)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--robots", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--devices", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench_sweep"))
    parser.add_argument("--nnfz-batches", type=int, default=0, metavar="STEPS")
    return parser.parse_args()


def nnfz_batches(args) -> None:
    """20 cells of 1024 adapting-NNFZ robots for STEPS samples, streamed as 1 batch of 20
    cells, 5 of 4 or 20 of 1 (one compile each), interleaved rounds: robot-steps/s."""
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    sys.path.insert(0, str(ROOT))
    import time

    import jax
    import jax.numpy as jnp

    import jaxtrack as jt
    from jaxtrack import batch, metrics
    from jaxtrack import disturbances as dist
    from jaxtrack import evaluation as ev
    from jaxtrack import rollout as ro

    controller, robot, robots, steps = (
        jt.controllers.nnfz(),
        jt.RobotParams(),
        1024,
        args.nnfz_batches,
    )
    names = ev.PAPER_REFERENCES
    curve = ev.SwitchedCurve(tuple(ev.REFERENCES[r]().curve for r in names))
    member = ev.as_member(ev.reference_variant("circle", "feasible", robot), 0, curve, names)
    template = dist.union_flags([dist.scenario(s) for s in dist.SCENARIOS])
    scenario = ro.resolve_scenario(dist.as_superset(dist.scenario("combined"), template), "dynamic")
    config = metrics.MetricConfig(robot.ts, steps)

    def inputs(groups):
        n = groups * robots
        scenarios = jax.tree_util.tree_map(lambda x: jnp.repeat(x[None], n, 0), scenario)
        request = batch.Request(
            duration=steps * robot.ts,
            scenario=scenarios,
            initial_offset=ro.random_offsets(jax.random.key(0), n),
            robots=n,
            robot=robot,
            robot_keys=jax.random.split(jax.random.key(1), n),
            axes=batch.Axes(reference="groups", scenario=True),
            groups=groups,
        )
        return batch.build_spec(controller, ev._stack([member] * groups), request)

    def run(groups, calls, spec):
        for _ in range(calls):
            # The spec holds the padding of shard_robots; the runner leaves it out.
            out = batch.run_batch(spec, batch.Streaming(config, trace=4))
            jax.block_until_ready(out)

    plans = {20: 1, 4: 5, 1: 20}
    prepared = {g: inputs(g) for g in plans}
    for g in plans:
        run(g, 1, prepared[g])  # compile
    for k in range(args.rounds):
        for g, calls in plans.items():
            start = time.perf_counter()
            run(g, calls, prepared[g])
            rate = 20 * robots * steps / (time.perf_counter() - start)
            print(f"round {k + 1}: {g} cells per batch x {calls}: {rate:,.0f} robot-steps/s")


def old_tree(path: Path | None) -> Path:
    if path is not None:
        return path
    path = Path("/tmp/jaxtrack-sweep-old")
    if not (path / "evaluate.py").exists():
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), OLD_COMMIT],
            check=True,
        )
    return path


def timed(command: list[str], cwd: Path, env: dict) -> tuple[str, float, float]:
    """Run ``command`` under ``/usr/bin/time -v``; its stdout, wall (s) and peak RSS (GB)."""
    proc = subprocess.run(
        ["/usr/bin/time", "-v", *command], cwd=cwd, env=env, capture_output=True, text=True
    )
    if proc.returncode:
        sys.exit(f"error: {' '.join(command)} failed in {cwd}:\n{proc.stderr[-2000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", proc.stderr)
    parts = [float(x) for x in wall.group(1).split(":")]
    seconds = sum(x * 60**i for i, x in enumerate(reversed(parts)))
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    return proc.stdout, seconds, rss_kb / 1e6


def sweep(tree: Path, args, markdown: Path) -> tuple[float, float]:
    env = {
        **os.environ,
        "PYTHONPATH": str(tree),
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={args.devices}",
    }
    command = [sys.executable, "evaluate.py", "--robots", str(args.robots)]
    command += ["--duration", str(args.duration), "--controllers", *CONTROLLERS]
    command += [x for gain in GAINS for x in ("--gain", gain)]
    command += ["--markdown", str(markdown), "--overwrite"]
    _, wall, rss = timed(command, tree, env)
    return wall, rss


def bare_rollout(args) -> float:
    """Robot-steps/s of bench_rollout.py's bare SMC rollout at ``--robots`` (same devices)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "benchmarks/bench_rollout.py", "--robots", str(args.robots)]
    command += ["--devices", str(args.devices)]
    out, _, _ = timed(command, ROOT, env)
    row = [line for line in out.splitlines() if line.startswith(f"| {args.robots} |")][0]
    return float(row.split("|")[2].replace(",", ""))


def compare(old: str, new: str) -> str:
    """Where the new tables differ from the old (the new adds tables at the end)."""
    old_lines, new_lines = old.rstrip("\n").splitlines(), new.splitlines()
    moved = [
        f"  old: {a}\n  new: {b}" for a, b in zip(old_lines, new_lines, strict=False) if a != b
    ]
    if not moved:
        return f"identical: all {len(old_lines)} lines of the old tables"
    return f"{len(moved)} of {len(old_lines)} lines differ:\n" + "\n".join(moved)


def main() -> None:
    args = parse_args()
    if args.nnfz_batches:
        nnfz_batches(args)
        return
    tree = old_tree(args.old_tree)
    args.out.mkdir(parents=True, exist_ok=True)
    robot_steps = CELLS * args.robots * round(args.duration / 0.01)
    print(
        f"# {CELLS} cells x {args.robots} robots x {args.duration:g} s = {robot_steps:,} "
        f"robot-steps; {args.devices} XLA CPU devices; old = {OLD_COMMIT} in {tree}; "
        f"load average at start {os.getloadavg()[0]:.1f}\n",
        flush=True,
    )
    print(
        "| round | old wall (s) | new wall (s) | new / old | old peak RSS (GB) | "
        "new peak RSS (GB) | new robot-steps/s | bare rollout robot-steps/s | new / bare |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for k in range(args.rounds):
        old_wall, old_rss = sweep(tree, args, args.out / f"old_{k}.md")
        new_wall, new_rss = sweep(ROOT, args, args.out / f"new_{k}.md")
        bare = bare_rollout(args)
        rate = robot_steps / new_wall
        rows.append((old_wall, new_wall, new_wall / old_wall, old_rss, new_rss, rate, bare))
        print(
            f"| {k + 1} | {old_wall:.1f} | {new_wall:.1f} | {new_wall / old_wall:.3f} | "
            f"{old_rss:.2f} | {new_rss:.2f} | {rate:,.0f} | {bare:,.0f} | {rate / bare:.3f} |",
            flush=True,
        )
    med = [statistics.median(col) for col in zip(*rows, strict=True)]
    print(
        f"| median | {med[0]:.1f} | {med[1]:.1f} | {med[2]:.3f} | {med[3]:.2f} | {med[4]:.2f} "
        f"| {med[5]:,.0f} | {med[6]:,.0f} | {med[5] / med[6]:.3f} |\n"
    )
    old_md = (args.out / "old_0.md").read_text()
    print(
        "Tables, new against old (round 1):", compare(old_md, (args.out / "new_0.md").read_text())
    )
    same = all(
        (args.out / f"{who}_{k}.md").read_text() == (args.out / f"{who}_0.md").read_text()
        for who in ("old", "new")
        for k in range(args.rounds)
    )
    print("Every round printed the same tables as round 1:", same)


if __name__ == "__main__":
    main()
