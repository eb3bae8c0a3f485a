"""The Gymnasium vector environment against single-environment calls (jaxtrack.gym_env).

    python benchmarks/bench_gym.py --robots 512 --rounds 5

Times ``rounds`` calls of ``TrackingVectorEnv.step`` on ``robots`` robots (one jitted
call each) against ``robots`` calls of ``TrackingGymEnv.step`` (one robot each, reset
when an episode ends), i.e. the same number of robot-steps; compilation is excluded
(one warm-up step of each first). Prints the robot-steps per second of both and the ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from jaxtrack import gym_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=512)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--structure", default="hybrid")
    args = parser.parse_args()
    load0 = os.getloadavg()[0]
    rng = np.random.default_rng(0)

    envs = gym_env.TrackingVectorEnv(args.robots, structure=args.structure)
    envs.reset(seed=0)
    size = envs.single_action_space.shape[0]
    t0 = time.perf_counter()
    envs.step(np.zeros((args.robots, size), np.float32))  # compiles
    vector_compile = time.perf_counter() - t0
    vector_times = []
    for _ in range(args.rounds):
        actions = rng.uniform(-1, 1, (args.robots, size)).astype(np.float32)
        t0 = time.perf_counter()
        envs.step(actions)
        vector_times.append(time.perf_counter() - t0)

    env = gym_env.TrackingGymEnv(structure=args.structure)
    env.reset(seed=0)
    t0 = time.perf_counter()
    env.step(np.zeros(size, np.float32))
    single_compile = time.perf_counter() - t0
    actions = rng.uniform(-1, 1, (args.robots, size)).astype(np.float32)
    t0 = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    single = time.perf_counter() - t0

    vector = float(np.median(vector_times))
    print(
        f"{args.structure}, {args.robots} robots, {os.cpu_count()} CPUs, load average "
        f"{load0:.1f} -> {os.getloadavg()[0]:.1f}"
    )
    print(
        f"vector env: {vector * 1e3:.1f} ms per step of {args.robots} robots (median of "
        f"{args.rounds}, range {min(vector_times) * 1e3:.1f}-{max(vector_times) * 1e3:.1f}); "
        f"{args.robots / vector:,.0f} robot-steps/s; first call {vector_compile:.1f} s"
    )
    print(
        f"single env: {single * 1e3:.1f} ms for {args.robots} step calls; "
        f"{args.robots / single:,.0f} robot-steps/s; first call {single_compile:.1f} s"
    )
    print(f"speed-up of the vector env: {single / vector:.1f}x")


if __name__ == "__main__":
    main()
