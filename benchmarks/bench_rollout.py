"""Rollout throughput: robot-steps per second, JAX (jit + vmap + scan) vs NumPy.

The step: the corrected SMC on the dynamic plant (velocity loop, torque limits, RK4),
tracking the feasible circle, with saturation and rate limits, nominal scenario. The NumPy
version below is a straightforward vectorised implementation of the same step (arrays
over robots, one Python loop over time); the script first checks that both give the
same trajectory.

    python benchmarks/bench_rollout.py                 # the table in docs/PERFORMANCE.md
    python benchmarks/bench_rollout.py --devices 2     # robots sharded over both cores
    python benchmarks/bench_rollout.py --robots 1 64 --steps 500

The NumPy version runs on one core (NumPy's elementwise kernels are single-threaded);
``--devices N`` gives JAX N CPU devices (``--xla_force_host_platform_device_count``)
and shards the robot axis over them (docs/DESIGN.md, "Scale").
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

PARSER = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
PARSER.add_argument("--robots", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
PARSER.add_argument("--steps", type=int, default=2000)
PARSER.add_argument("--repeats", type=int, default=3)
PARSER.add_argument("--devices", type=int, default=1)
ARGS = PARSER.parse_args()
if ARGS.devices > 1:  # must be set before jax is imported
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={ARGS.devices}"

import jax
import numpy as np

import jaxtrack as jt
from jaxtrack.controllers.smc import DEFAULT_GAINS

ROBOT = jt.RobotParams()


# ------------------------------------------------------------------------------------------
# NumPy reference implementation (arrays of shape (robots,))
# ------------------------------------------------------------------------------------------


def numpy_rollout(pose, steps, radius, rate):
    """Same maths as jaxtrack's rollout for SMC + dynamic plant on a circle."""
    r = ROBOT
    lam, eta, phi = (np.array(DEFAULT_GAINS[k], np.float32) for k in ("lam", "eta", "phi"))
    n = pose.shape[0]
    x, y, th = (pose[:, i].astype(np.float32).copy() for i in range(3))
    v = np.zeros(n, np.float32)
    w = np.zeros(n, np.float32)
    integ = np.zeros((2, n), np.float32)
    u_prev = np.zeros((2, n), np.float32)
    last = np.zeros((2, n), np.float32)
    vd, wd = radius * rate, rate
    half, rad = r.half_track, r.wheel_radius
    for k in range(steps):
        t = k * r.ts
        ph = rate * t
        xd, yd, thd = radius * math.cos(ph), radius * math.sin(ph), ph + math.pi / 2
        ex, ey = xd - x, yd - y
        c, s = np.cos(th), np.sin(th)
        e1, e2 = c * ex + s * ey, -s * ex + c * ey
        e3 = np.arctan2(np.sin(thd - th), np.cos(thd - th))
        v_eq = vd * np.cos(e3) + lam[0] * e1
        w_eq = wd + lam[1] * e2
        s1 = e2 * w_eq - v_eq + vd * np.cos(e3) + lam[0] * e1
        s2 = -e1 * w_eq + vd * np.sin(e3) + lam[1] * e2
        u = np.stack(
            [
                v_eq + eta[0] * np.clip(s1 / phi[0], -1, 1),
                w_eq + eta[1] * np.clip(s2 / phi[1], -1, 1),
            ]
        )
        u[0] = np.clip(u[0], -r.v_max, r.v_max)
        u[1] = np.clip(u[1], -r.w_max, r.w_max)
        u[0] = u_prev[0] + np.clip(u[0] - u_prev[0], -r.a_max * r.ts, r.a_max * r.ts)
        u[1] = u_prev[1] + np.clip(u[1] - u_prev[1], -r.alpha_max * r.ts, r.alpha_max * r.ts)
        u_prev = u
        # velocity loop (computed-torque PI) and wheel torques
        wc = r.loop_bandwidth
        err = u - np.stack([v, w])
        integ = integ + err * r.ts
        acc = (u - last) / r.ts + 2 * wc * err + wc**2 * integ
        last = u
        force = r.mass * acc[0] + r.b_v * v
        moment = r.inertia * acc[1] + r.b_w * w
        tau_r = np.clip(rad / 2 * (force + moment / half), -r.torque_max, r.torque_max)
        tau_l = np.clip(rad / 2 * (force - moment / half), -r.torque_max, r.torque_max)
        f_body = (tau_r + tau_l) / rad
        m_body = half / rad * (tau_r - tau_l)

        def rates(state, f_body=f_body, m_body=m_body):
            xs, ys, ths, vs, ws = state
            return np.stack(
                [
                    vs * np.cos(ths),
                    vs * np.sin(ths),
                    ws,
                    (f_body - r.b_v * vs) / r.mass,
                    (m_body - r.b_w * ws) / r.inertia,
                ]
            )

        state = np.stack([x, y, th, v, w])
        k1 = rates(state)
        k2 = rates(state + r.ts / 2 * k1)
        k3 = rates(state + r.ts / 2 * k2)
        k4 = rates(state + r.ts * k3)
        x, y, th, v, w = state + r.ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        th = np.arctan2(np.sin(th), np.cos(th))
    return np.stack([x, y, th], -1)


# ------------------------------------------------------------------------------------------


def time_jax(robots, steps, reference, controller, repeats):
    duration = steps * ROBOT.ts
    offsets = jt.rollout.random_offsets(jax.random.key(0), robots)

    def run():
        return jt.simulate(
            controller,
            reference,
            duration=duration,
            robots=robots,
            initial_offset=offsets,
            record=False,
        ).plant.pose.block_until_ready()

    start = time.perf_counter()
    run()
    compile_s = time.perf_counter() - start
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return robots * steps / best, compile_s


def time_numpy(robots, steps, reference, repeats):
    pose = np.asarray(
        jax.vmap(lambda o: jt.rollout.initial_pose(reference, o))(
            jt.rollout.random_offsets(jax.random.key(0), robots)
        )
    )
    radius = float(reference.params["radius"])
    rate = float(reference.params["rate"] * reference.params["time_scale"])
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        numpy_rollout(pose, steps, radius, rate)
        best = min(best, time.perf_counter() - start)
    return robots * steps / best


def check_agreement(reference, controller, robots=16, steps=500):
    offsets = jt.rollout.random_offsets(jax.random.key(0), robots)
    final = jt.simulate(
        controller,
        reference,
        duration=steps * ROBOT.ts,
        robots=robots,
        initial_offset=offsets,
        record=False,
    )
    pose = np.asarray(jax.vmap(lambda o: jt.rollout.initial_pose(reference, o))(offsets))
    radius = float(reference.params["radius"])
    rate = float(reference.params["rate"] * reference.params["time_scale"])
    mine = numpy_rollout(pose, steps, radius, rate)
    return float(np.max(np.abs(mine[:, :2] - np.asarray(final.plant.pose[:, :2]))))


def main() -> None:
    args = ARGS
    reference = jt.references.feasible_variant(jt.references.circle())
    controller = jt.controllers.smc()
    gap = check_agreement(reference, controller)
    print(
        f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}"
    )
    print(f"# NumPy vs JAX final position after 500 steps, 16 robots: max gap {gap:.2e} m")
    print(f"# {args.steps} control steps per run, best of {args.repeats}\n")
    print("| robots | JAX robot-steps/s | JAX compile (s) | NumPy robot-steps/s | JAX / NumPy |")
    print("|---:|---:|---:|---:|---:|")
    for robots in args.robots:
        jax_rate, compile_s = time_jax(robots, args.steps, reference, controller, args.repeats)
        np_steps = max(50, min(args.steps, 400_000 // robots))
        np_rate = time_numpy(robots, np_steps, reference, args.repeats)
        print(
            f"| {robots} | {jax_rate:,.0f} | {compile_s:.1f} | {np_rate:,.0f} | "
            f"{jax_rate / np_rate:.1f}x |",
            flush=True,
        )


if __name__ == "__main__":
    main()
