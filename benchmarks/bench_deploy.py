"""Latency per control cycle, one robot: the JAX controller (jitted, called from Python
once per cycle) against its NumPy export (``python -m jaxtrack.export ... --format
numpy``), and the peak RSS of a process that only loads and runs the NumPy controller
(docs/DEPLOY.md).

    python benchmarks/bench_deploy.py --cycles 10000
    python benchmarks/bench_deploy.py --baseline ../old-checkout --rounds 5 --cycles 3000

``--baseline ROOT`` times the NumPy package of another checkout (``ROOT/jaxtrack/
numpy_controller``, e.g. a ``git worktree`` of an older commit) against this one's on the same
exported arrays, both in every round (in alternating order), and prints the median and range
over ``--rounds`` of the per-round ratio of their medians, and whether the two give bitwise
the same commands and states along the same cycles (one robot, and a batch of ``BATCH``),
instead of the table below.

Each cycle feeds a fresh measurement (NumPy arrays, as a ROS callback would hold them)
and takes the command back as NumPy: for JAX that is the jitted ``apply`` plus the
transfer of ``u`` (``np.asarray`` blocks until it is computed). Median and 99th
percentile over ``--cycles`` cycles after ``--warmup`` (compilation excluded).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from types import ModuleType

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxtrack as jt  # noqa: E402
from jaxtrack import numpy_controller as nc  # noqa: E402
from jaxtrack.numpy_export import export_numpy, resolve  # noqa: E402
from jaxtrack.references import sample  # noqa: E402
from jaxtrack.tracking import Measurement  # noqa: E402

CONTROLLERS = ("models/hybrid-seed0", "kanayama", "smc", "lqr")
#: Robots of the batch whose bits ``--baseline`` also compares.
BATCH = 8


def inputs(cycles: int):
    """Per-cycle measurements and reference samples along the feasible figure-eight."""
    reference = jt.references.feasible_variant(jt.references.figure_eight())
    times = jnp.arange(cycles, dtype=jnp.float32) * 0.01
    refs = jax.vmap(sample, in_axes=(None, 0))(reference, times)
    fields = [np.asarray(getattr(refs, f)) for f in nc.Reference._fields]
    rng = np.random.default_rng(0)
    poses = np.stack([fields[0], fields[1], fields[2]], -1) + rng.normal(0, 0.05, (cycles, 3))
    poses = poses.astype(np.float32)
    velocities = np.stack([fields[3], fields[4]], -1).astype(np.float32)
    return fields, poses, velocities


def percentiles(ns: list[int]) -> tuple[float, float]:
    us = np.asarray(ns) / 1e3
    return float(np.median(us)), float(np.percentile(us, 99))


def summary(wall: list[int], cpu: list[int], warmup: int) -> tuple[float, float, float]:
    """Median and 99th percentile of the wall time and the median of this thread's CPU
    time per cycle (us); the CPU time leaves out the time the scheduler gave to other
    processes on a shared machine."""
    median, p99 = percentiles(wall[warmup:])
    return median, p99, percentiles(cpu[warmup:])[0]


def time_jax(source: str, fields, poses, velocities, warmup: int) -> tuple[float, float, float]:
    controller = resolve(source)
    apply = jax.jit(controller.apply)
    state = controller.init(jax.random.key(0))
    wall, cpu = [], []
    for k in range(poses.shape[0]):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        ref = jt.references.ReferenceSample(*(f[k] for f in fields))
        u, state = apply(state, Measurement(poses[k], velocities[k]), ref)
        u = np.asarray(u)
        wall.append(time.perf_counter_ns() - t0)
        cpu.append(time.thread_time_ns() - c0)
    return summary(wall, cpu, warmup)


def time_numpy(
    out: Path, fields, poses, velocities, warmup: int, package: ModuleType = nc
) -> tuple[float, float, float]:
    controller = package.load(out)
    state = controller.init()
    wall, cpu = [], []
    for k in range(poses.shape[0]):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        ref = package.Reference(*(f[k] for f in fields))
        u, state = controller.step(state, package.Measurement(poses[k], velocities[k]), ref)
        wall.append(time.perf_counter_ns() - t0)
        cpu.append(time.thread_time_ns() - c0)
    return summary(wall, cpu, warmup)


RSS_SCRIPT = """
import resource, sys, time
sys.path.insert(0, {out!r})
import numpy as np
import jaxtrack_controller as jc
data = np.load({data!r})
fields, poses, velocities = [data[f] for f in jc.Reference._fields], data["poses"], data["vel"]
controller = jc.load({out!r})
state = controller.init()
for k in range(poses.shape[0]):
    ref = jc.Reference(*(f[k] for f in fields))
    u, state = controller.step(state, jc.Measurement(poses[k], velocities[k]), ref)
assert "jax" not in sys.modules
hwm = [line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM")]
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, int(hwm[0]) / 1024)
"""


def numpy_process_rss(out: Path, fields, poses, velocities, scratch: Path) -> float:
    """Peak RSS (MiB, ``getrusage`` ``ru_maxrss``) of a fresh Python that imports NumPy
    and the exported module, loads the controller and runs every cycle.

    Linux carries ``ru_maxrss`` over ``exec`` from the memory the process had before it,
    which for a child forked from this benchmark is the benchmark's own (over 1 GB with
    JAX). So the child is started by a small ``sh`` (``sh -c 'python ...; exit $?'``, not
    exec-ed), whose own fork is small; ``VmHWM`` of ``/proc/self/status`` (the peak of the
    process's own memory since its exec) must agree."""
    data = scratch / "inputs.npz"
    named = dict(zip(nc.Reference._fields, fields, strict=True))
    np.savez(data, poses=poses, vel=velocities, **named)
    script = textwrap.dedent(RSS_SCRIPT.format(out=str(out), data=str(data)))
    (scratch / "rss.py").write_text(script)
    command = f'"{sys.executable}" rss.py; exit $?'
    result = subprocess.run(
        ["sh", "-c", command], capture_output=True, text=True, check=True, cwd=scratch
    )
    maxrss, hwm = (float(x) for x in result.stdout.split())
    if abs(maxrss - hwm) > 0.1 * hwm + 2:
        print(f"warning: ru_maxrss {maxrss:.0f} MiB but VmHWM {hwm:.0f} MiB", file=sys.stderr)
    return maxrss


def numpy_op_us(repeats: int = 20_000) -> float:
    """Median cost of one tiny NumPy operation (``a + a``, 3 float32) in us: the unit
    the NumPy controller's cycle is made of, which a loaded machine inflates."""
    a = np.ones(3, np.float32)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        a + a  # noqa: B018
        samples.append(time.perf_counter_ns() - t0)
    return float(np.median(samples)) / 1e3


def load_package(root: Path, name: str) -> ModuleType:
    """The package ``root/jaxtrack/numpy_controller`` imported under ``name`` (its modules
    import each other relatively, so another name keeps it apart from this checkout's)."""
    import importlib.util

    folder = root / "jaxtrack" / "numpy_controller"
    if not (folder / "__init__.py").is_file():
        raise SystemExit(f"error: {folder} is not a NumPy controller package.")
    spec = importlib.util.spec_from_file_location(
        name, folder / "__init__.py", submodule_search_locations=[str(folder)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def same_bits(
    out: Path, fields, poses, velocities, baseline: ModuleType, robots: int | None = None
) -> bool:
    """Whether this checkout's and ``baseline``'s controllers give bitwise the same command
    and state at every cycle of the inputs (float32 bytes compared): one robot, or with
    ``robots`` a batch of that many (robot ``i``'s pose shifted by ``i`` cm)."""
    ours, theirs = nc.load(out), baseline.load(out)
    state_a, state_b = ours.init(robots), theirs.init(robots)
    if robots is not None:
        shift = 0.01 * np.arange(robots, dtype=np.float32)[:, None]
        poses = poses[:, None, :] + shift
        velocities = np.broadcast_to(velocities[:, None, :], (len(velocities), robots, 2))

    def flat(state: dict) -> bytes:
        return b"".join(
            flat(v) if isinstance(v, dict) else np.asarray(v).tobytes()
            for _, v in sorted(state.items())
        )

    for k in range(poses.shape[0]):
        ref_a = nc.Reference(*(f[k] for f in fields))
        ref_b = baseline.Reference(*(f[k] for f in fields))
        u_a, state_a = ours.step(state_a, nc.Measurement(poses[k], velocities[k]), ref_a)
        u_b, state_b = theirs.step(state_b, baseline.Measurement(poses[k], velocities[k]), ref_b)
        if np.asarray(u_a).tobytes() != np.asarray(u_b).tobytes() or flat(state_a) != flat(state_b):
            return False
    return True


def compare(args: argparse.Namespace, fields, poses, velocities) -> None:
    """This checkout's NumPy controllers against ``--baseline``'s: per round both timed, in
    alternating order; then whether they agree bitwise along the same cycles."""
    baseline = load_package(args.baseline.resolve(), "baseline_numpy_controller")
    print(
        "| controller | this checkout: median (us) | baseline: median (us) "
        f"| per-round ratio: median [range] | bitwise equal: 1 / {BATCH} robots |"
    )
    print("|---|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for source in args.controllers:
            out = export_numpy(source, Path(tmp) / source.replace("/", "_"))
            times: dict[str, list[float]] = {"ours": [], "theirs": []}
            for r in range(args.rounds):
                order = (("ours", nc), ("theirs", baseline))
                for name, package in order if r % 2 == 0 else order[::-1]:
                    median = time_numpy(out, fields, poses, velocities, args.warmup, package)[0]
                    times[name].append(median)
            ratio = np.asarray(times["ours"]) / np.asarray(times["theirs"])
            equal = [
                same_bits(out, fields, poses, velocities, baseline, robots)
                for robots in (None, BATCH)
            ]
            print(
                f"| {source} | {np.median(times['ours']):.0f} | {np.median(times['theirs']):.0f} "
                f"| {np.median(ratio):.3f} [{ratio.min():.3f}, {ratio.max():.3f}] "
                f"| {' / '.join('yes' if same else 'NO' for same in equal)} |",
                flush=True,
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    parser.add_argument("--baseline", type=Path, default=None, help="another checkout's root")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of --baseline")
    args = parser.parse_args()
    load0 = os.getloadavg()[0]
    fields, poses, velocities = inputs(args.cycles + args.warmup)
    if args.baseline is not None:
        compare(args, fields, poses, velocities)
        load1 = os.getloadavg()[0]
        print(f"\n{args.cycles} cycles per round; load average {load0:.1f} -> {load1:.1f}")
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        for source in args.controllers:
            out = export_numpy(source, scratch / source.replace("/", "_"))
            jax_times = time_jax(source, fields, poses, velocities, args.warmup)
            numpy_times = time_numpy(out, fields, poses, velocities, args.warmup)
            rss = numpy_process_rss(out, fields, poses, velocities, scratch)
            rows.append((source, *jax_times, *numpy_times, rss))
            print(f"{source}: jax {jax_times}, numpy {numpy_times} us, {rss:.0f} MiB", flush=True)
    import resource

    jax_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print()
    load1 = os.getloadavg()[0]
    op = numpy_op_us()
    print(
        f"{args.cycles} cycles per controller, one robot; jax {jax.__version__}, numpy "
        f"{np.__version__}, {os.cpu_count()} CPUs, load average {load0:.1f} -> {load1:.1f}; "
        f"one tiny NumPy op (a + a, 3 float32, timer included) {op:.2f} us"
    )
    print()
    print(
        "| controller | JAX jitted: median / p99 (us) | JAX CPU median (us) "
        "| NumPy: median / p99 (us) | NumPy CPU median (us) | NumPy process peak RSS (MiB) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for source, jm, jp, jc, nm, np99, ncpu, rss in rows:
        print(
            f"| {source} | {jm:.0f} / {jp:.0f} | {jc:.0f} | {nm:.0f} / {np99:.0f} | {ncpu:.0f} "
            f"| {rss:.0f} |"
        )
    print()
    print(f"peak RSS of this benchmark process (JAX, every controller): {jax_rss:.0f} MiB")


if __name__ == "__main__":
    main()
