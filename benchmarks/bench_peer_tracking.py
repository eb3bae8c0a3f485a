"""jaxtrack's TD3 (train.py) against Stable-Baselines3's TD3 on the tracking task, at equal
wall time, scored by train.py's own validation (docs/PERFORMANCE_RL.md, "On the tracking
task").

    bash benchmarks/setup_sb3_env.sh                     # once: /tmp/sb3venv
    python benchmarks/bench_peer_tracking.py --seeds 0 1 2 --out runs/peer --libraries sb3 sbx

For each seed in turn (interleaved, so that the libraries meet the same machine load):

1. ``python train.py --seed S --out OUT/jaxtrack-seedS --no-final-evaluation`` with every
   other setting at its default and its compilation cache off (``JAXTRACK_COMPILE_CACHE=off``,
   as the peers' side has none); its ``metrics.csv`` gives the wall clock of the training
   loop (``wall_s``, the first chunk's compilation and the validations included) and the
   validation RMSE at each validation.
2. ``benchmarks/sb3_tracking.py`` in the SB3 virtualenv, for each of ``--libraries``
   (Stable-Baselines3's TD3 on torch, or sbx's on JAX), for the same wall time as that run
   (the jitted environment's compilation included), saving its actor every twentieth of it.
3. Each snapshot scored by :func:`jaxtrack.learned.validation.make_validator` with the
   jaxtrack run's own config: the same references, offsets, noise and duration.

Results accumulate in ``OUT/peer.json``: a later call with other ``--libraries`` keeps the
jaxtrack runs and the peers already there and gives the new peer the same wall time. Prints a
markdown report of everything in it (``--report`` also writes it): per seed and library the
validation RMSE at the end and at its best, environment steps and updates per second; the
curves as lists.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxtrack.learned.store import stored_config
from jaxtrack.learned.validation import make_validator

ROOT = Path(__file__).resolve().parents[1]
#: Both libraries compile their programs afresh in every run: train.py's persistent
#: compilation cache is off (SB3's process compiles the jitted environment without one).
COLD = {**os.environ, "JAXTRACK_COMPILE_CACHE": "off"}


def run_child(command: list[str], stdout: int | None = None) -> str:
    """Run ``command`` (cache off, from the repository's root) and return its stdout; if
    this process is interrupted or terminated meanwhile, the child is stopped too (no
    training left running into the next call's folders)."""
    with subprocess.Popen(command, cwd=ROOT, env=COLD, stdout=stdout, text=True) as child:
        try:
            out, _ = child.communicate()
        except BaseException:
            child.terminate()
            child.wait()
            raise
    if child.returncode:
        raise subprocess.CalledProcessError(child.returncode, command)
    return out or ""


def run_jaxtrack(seed: int, out: Path, total_steps: int | None) -> dict:
    """train.py with its defaults; the validation curve and throughput from metrics.csv."""
    run = out / f"jaxtrack-seed{seed}"
    command = [sys.executable, str(ROOT / "train.py"), "--seed", str(seed), "--out", str(run)]
    command += ["--no-final-evaluation", "--no-progress"]
    if total_steps is not None:
        command += ["--total-steps", str(total_steps)]
    t0 = time.perf_counter()
    run_child(command, stdout=subprocess.DEVNULL)
    process_s = time.perf_counter() - t0
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    curve = [
        (float(r["wall_s"]), int(r["env_steps"]), float(r["val_rmse"]))
        for r in rows
        if r.get("val_rmse")
    ]
    last = rows[-1]
    wall = float(last["wall_s"])
    return {
        "run": run,
        "wall_s": wall,
        "process_s": process_s,
        "curve": curve,
        "env_steps_per_s": int(last["env_steps"]) / wall,
        "updates_per_s": int(last["updates"]) / wall,
    }


def run_peer(python: str, library: str, seed: int, seconds: float, out: Path, threads: int) -> dict:
    """benchmarks/sb3_tracking.py in the SB3 virtualenv: its JSON line and snapshot folder."""
    snapshots = out / f"{library}-seed{seed}"
    command = [python, str(ROOT / "benchmarks" / "sb3_tracking.py"), "--seed", str(seed)]
    command += ["--wall-seconds", f"{seconds:.1f}", "--snapshot-seconds", f"{seconds / 20:.2f}"]
    command += ["--out", str(snapshots), "--torch-threads", str(threads), "--library", library]
    payload = json.loads(run_child(command, stdout=subprocess.PIPE).strip().splitlines()[-1])
    payload["dir"] = str(snapshots)
    return payload


def actor_params(path: Path) -> dict:
    """An SB3 snapshot (flax layout) as the actor's parameter tree."""
    data = np.load(path)
    n = len([k for k in data.files if k.startswith("kernel_")])
    return {
        "params": {
            f"Dense_{i}": {"kernel": data[f"kernel_{i}"], "bias": data[f"bias_{i}"]}
            for i in range(n)
        }
    }


def zero_action_params(path: Path) -> dict:
    """The same network with a zero output layer: the structure's zero action."""
    params = actor_params(path)
    last = params["params"][f"Dense_{len(params['params']) - 1}"]
    last["kernel"], last["bias"] = np.zeros_like(last["kernel"]), np.zeros_like(last["bias"])
    return params


NAMES = {"jaxtrack": "jaxtrack", "sb3": "Stable-Baselines3", "sbx": "sbx"}


def report(results: dict) -> str:
    """The markdown report of ``peer.json``'s results (all seeds and libraries in it)."""
    mm = 1e3
    seeds = sorted(results["seeds"], key=int)
    versions = sorted({r["version"] for s in seeds for r in results["seeds"][s]["peers"].values()})
    lines = [
        f"jax {jax.__version__}; {', '.join(versions)}; torch {results['torch']}; "
        f"{os.cpu_count()} CPUs. Validation RMSE of the zero action (the structure's tuned "
        f"gains): {results['zero_rmse'] * mm:.2f} mm.",
        "",
        "| seed | library | wall (s) | env steps/s | updates/s | val RMSE at the end (mm) "
        "| best val RMSE (mm) | at wall (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    curves = []
    for seed in seeds:
        entry = results["seeds"][seed]
        sides = [("jaxtrack", entry["jaxtrack"])] + sorted(entry["peers"].items())
        for library, side in sides:
            curve = side["curve"]
            end, best = curve[-1], min(curve, key=lambda c: c[2])
            lines.append(
                f"| {seed} | {NAMES[library]} | {end[0]:.0f} | {side['env_steps_per_s']:.0f} "
                f"| {side['updates_per_s']:.0f} | {end[2] * mm:.2f} | {best[2] * mm:.2f} "
                f"| {best[0]:.0f} |"
            )
            points = ", ".join(f"({w:.0f}, {n}, {v * mm:.2f})" for w, n, v in curve)
            curves.append(f"* {NAMES[library]} seed {seed}: {points}")
    lines += ["", "Curves, (wall s, environment steps, validation RMSE mm):", "", *curves]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--libraries", nargs="+", choices=("sb3", "sbx"), default=["sb3"])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "peer")
    parser.add_argument("--sb3-python", default="/tmp/sb3venv/bin/python")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    parser.add_argument(
        "--total-steps", type=int, default=None, help="train.py's --total-steps (a short trial)"
    )
    parser.add_argument("--report", type=Path, default=None, help="also write the report here")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stops the child (run_child)
    if not Path(args.sb3_python).exists():
        sys.exit(f"error: {args.sb3_python} not found; run bash benchmarks/setup_sb3_env.sh.")
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "peer.json"
    results = json.loads(store.read_text()) if store.exists() else {"seeds": {}}
    validate = None
    for seed in args.seeds:
        entry = results["seeds"].setdefault(str(seed), {"peers": {}})
        if "jaxtrack" not in entry:  # a run of an earlier call is kept: its wall is the budget
            entry["jaxtrack"] = run_jaxtrack(seed, args.out, args.total_steps)
        ours = entry["jaxtrack"]
        print(f"seed {seed}: jaxtrack {ours['wall_s']:.0f} s", flush=True)
        for library in args.libraries:
            if library in entry["peers"]:
                continue
            theirs = run_peer(
                args.sb3_python, library, seed, ours["wall_s"], args.out, args.torch_threads
            )
            print(f"seed {seed}: {library} {theirs['snapshots'][-1]['wall_s']:.0f} s", flush=True)
            if validate is None:
                validate = make_validator(stored_config(Path(ours["run"])))
            folder = Path(theirs["dir"])
            theirs["curve"] = [
                (
                    snap["wall_s"],
                    snap["env_steps"],
                    validate(actor_params(folder / snap["file"]))["val_rmse"],
                )
                for snap in theirs["snapshots"]
            ]
            if "zero_rmse" not in results:
                first = folder / theirs["snapshots"][0]["file"]
                results["zero_rmse"] = validate(zero_action_params(first))["val_rmse"]
                results["torch"] = theirs["torch"]
            entry["peers"][library] = theirs
            store.write_text(json.dumps(results, default=str))
    text = report(results)
    print(text)
    if args.report is not None:
        args.report.write_text(text + "\n")


if __name__ == "__main__":
    main()
