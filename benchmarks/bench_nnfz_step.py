"""Cost of the adapting NNFZ's online step (eq. 22-24) per robot-step, against the SMC.

In ONE process, compiled once each and then timed in ``--repeats`` interleaved rounds
(every row once per round, so all rows see the same machine load): the SMC, the frozen
NNFZ (``adapt=False``), the adapting NNFZ (the package's step), the adapting NNFZ with
the reference copy of the step (``tests/test_anfis_step.py``) and the state floor (the
frozen NNFZ carrying the adapting state, every leaf rewritten each step, no learning
maths: ``bench_anfis.state_floor``), each

* in a closed-loop rollout (``jt.simulate(..., record=False)``: dynamic plant, feasible
  circle, nominal scenario), at each of ``--robots``;
* as the controller's ``apply`` alone, ``vmap``-ed over the robots and scanned over the
  steps with the state carried (fixed measurements and reference samples), at each of
  ``--robots``;

plus XLA's cost analysis (flops and bytes accessed per robot-step) of the compiled
``apply`` alone. Times are the median over the rounds and their range; "x SMC" is the
median and range over the rounds of the ratio to the SMC timed in the same round.
Prints Markdown tables and the command.

    PYTHONPATH=. python benchmarks/bench_nnfz_step.py --robots 1024 4096
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from bench_anfis import (  # benchmarks/ is the script's directory
    interleaved_times,
    reproducing_command,
    state_floor,
)

import jaxtrack as jt
from jaxtrack.controllers.anfis import NNFZOptions, nnfz, teacher_target
from jaxtrack.controllers.anfis.controller import NNFZParams
from jaxtrack.controllers.base import Controller
from jaxtrack.references import sample
from jaxtrack.tracking import Measurement, feed_forward, tracking_error
from tests.test_anfis_step import reference_adapt_step


def reference_apply(params: NNFZParams, state: Any, measurement: Measurement, ref: Any):
    """``nnfz_apply`` with the reference copy of the online step."""
    error = tracking_error(measurement.pose, ref)
    target = teacher_target(params.teacher, error, ref, params.output_scales)
    y, state = reference_adapt_step(params, state, error / params.input_scales, target)
    return feed_forward(error, ref) + params.output_scales * y, state


def controllers() -> dict[str, Controller]:
    adapting = nnfz()
    return {
        "SMC": jt.controllers.smc(),
        "NNFZ frozen (adapt=False)": nnfz(options=NNFZOptions(adapt=False)),
        "NNFZ adapting (package step)": adapting,
        "NNFZ adapting (reference step)": Controller(
            adapting.params, adapting.init_fn, reference_apply, "nnfz"
        ),
        "state floor: frozen NNFZ, adapting state rewritten, no learning": state_floor(adapting),
    }


def step_inputs(robots: int, steps: int, ts: float) -> tuple[Measurement, Any]:
    """Measurements near the feasible circle (random offsets) and its samples, ``(steps,
    robots, ...)``."""
    reference = jt.references.feasible_variant(jt.references.circle())
    refs = jax.vmap(lambda t: sample(reference, t))(jnp.arange(steps, dtype=jnp.float32) * ts)
    offsets = jax.random.uniform(jax.random.key(1), (steps, robots, 3), minval=-0.2, maxval=0.2)
    pose = jnp.stack([refs.x, refs.y, refs.theta], -1)[:, None, :] + offsets
    velocity = jnp.stack([refs.v, refs.w], -1)[:, None, :] * jnp.ones((1, robots, 1))
    refs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a[:, None], (steps, robots)), refs)
    return Measurement(pose=pose, velocity=velocity), refs


def apply_alone(controller: Controller, robots: int, steps: int, ts: float):
    """The controller's ``apply`` alone, ``vmap``-ed over the robots and scanned over the
    steps with its state carried; returns the run (a jitted call) and its inputs."""
    measurements, refs = step_inputs(robots, steps, ts)
    states = jax.vmap(controller.init)(jax.random.split(jax.random.key(0), robots))
    step = jax.vmap(controller.apply)

    @jax.jit
    def run(states, measurements, refs):
        def body(states, inputs):
            u, states = step(states, *inputs)
            return states, u[:, 0]

        return jax.lax.scan(body, states, (measurements, refs))

    return functools.partial(run, states, measurements, refs)


def cost_per_robot_step(controller: Controller, robots: int) -> tuple[float, float]:
    """XLA's flops and bytes accessed of one ``vmap``-ed ``apply``, per robot."""
    measurements, refs = step_inputs(robots, 1, jt.RobotParams().ts)
    states = jax.vmap(controller.init)(jax.random.split(jax.random.key(0), robots))
    args = (states, *jax.tree_util.tree_map(lambda a: a[0], (measurements, refs)))
    compiled = jax.jit(jax.vmap(controller.apply)).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return cost["flops"] / robots, cost["bytes accessed"] / robots


def table(title: str, rows: dict[str, Controller], runs_for, robots_list, repeats, steps):
    print(f"\n{title}\n")
    print("| robots | controller | us per robot-step, median (range) | x SMC per round |")
    print("|---:|---|---:|---:|")
    for robots in robots_list:
        times = interleaved_times(
            {name: runs_for(controller, robots) for name, controller in rows.items()}, repeats
        )
        smc = np.asarray(times["SMC"])
        for name in rows:
            per_step = np.asarray(times[name]) / (robots * steps) * 1e6
            ratio = np.asarray(times[name]) / smc
            print(
                f"| {robots} | {name} | {np.median(per_step):.3f} "
                f"({per_step.min():.3f}-{per_step.max():.3f}) | {np.median(ratio):.2f} "
                f"({ratio.min():.2f}-{ratio.max():.2f}) |",
                flush=True,
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cost-robots", type=int, default=1024)
    args = parser.parse_args(argv)
    ts = jt.RobotParams().ts
    steps = int(round(args.duration / ts))
    reference = jt.references.feasible_variant(jt.references.circle())
    rows = controllers()
    print(
        f"{steps} steps, {args.repeats} interleaved rounds after a compile run; "
        f"{jax.device_count()} XLA device(s); jax {jax.__version__}, "
        f"{jax.devices()[0].device_kind}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs"
    )
    table(
        "Closed-loop rollout (dynamic plant, feasible circle, nominal, record=False)",
        rows,
        lambda controller, robots: functools.partial(
            jt.simulate,
            controller,
            reference,
            duration=args.duration,
            robots=robots,
            record=False,
        ),
        args.robots,
        args.repeats,
        steps,
    )
    table(
        "Controller apply alone (vmap over robots, scan over steps, state carried)",
        rows,
        lambda controller, robots: apply_alone(controller, robots, steps, ts),
        args.robots,
        args.repeats,
        steps,
    )
    print(f"\nXLA cost analysis of one vmap-ed apply ({args.cost_robots} robots), per robot-step\n")
    print("| controller | flops | bytes accessed | flops x SMC |")
    print("|---|---:|---:|---:|")
    costs = {name: cost_per_robot_step(c, args.cost_robots) for name, c in rows.items()}
    for name, (flops, accessed) in costs.items():
        print(f"| {name} | {flops:.0f} | {accessed:.0f} | {flops / costs['SMC'][0]:.1f} |")
    command = reproducing_command(
        "benchmarks/bench_nnfz_step.py", sys.argv[1:] if argv is None else argv
    )
    print(f"\nCommand: `{command}`")


if __name__ == "__main__":
    main()
