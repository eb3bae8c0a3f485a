"""Does jax2onnx export the flax actor of a trained run, and does onnxruntime then agree with
JAX? The evidence behind ``--format onnx`` building its graph with ``onnx`` itself
(docs/DEPLOY.md, "ONNX (the actor only)").

jax2onnx is not a dependency of jaxtrack (its requirement ``orbax-checkpoint<0.11.37``
would downgrade the orbax that writes the checkpoints); install it beside the extra in a
separate environment, without its dependencies:

    pip install -e ".[onnx]" && pip install --no-deps jax2onnx onnx-ir sympy mpmath
    PYTHONPATH=. python benchmarks/try_jax2onnx.py models/hybrid-seed0

Prints the versions, jax2onnx's nodes, and the largest |onnxruntime - JAX| over ``--rows``
observations (normal, std 2).
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import logging

import jax.numpy as jnp
import numpy as np
import onnxruntime as ort

from jaxtrack.learned import load_run
from jaxtrack.rl.networks import actor_from_params


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", nargs="?", default="models/hybrid-seed0")
    parser.add_argument("--rows", type=int, default=1024)
    args = parser.parse_args()
    names = ("jax2onnx", "onnx", "onnx-ir", "onnxruntime", "jax", "flax", "orbax-checkpoint")
    print("; ".join(f"{n} {md.version(n)}" for n in names))

    params = load_run(args.run).actor_params
    layers = params["params"]
    obs_size = int(layers["Dense_0"]["kernel"].shape[0])
    action_size = int(layers[f"Dense_{len(layers) - 1}"]["kernel"].shape[1])
    actor = actor_from_params(params, action_size)

    logging.getLogger("jax2onnx").setLevel(logging.ERROR)  # its optional plugins' imports
    from jax2onnx import to_onnx  # optional: this script only

    model = to_onnx(lambda obs: actor.apply(params, obs), [("B", obs_size)])
    print("nodes:", " ".join(n.op_type for n in model.graph.node))
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    obs = (2 * np.random.default_rng(0).normal(size=(args.rows, obs_size))).astype(np.float32)
    got = session.run(None, {session.get_inputs()[0].name: obs})[0]
    want = np.asarray(actor.apply(params, jnp.asarray(obs)))
    gap = float(np.max(np.abs(got - want)))
    print(f"max |onnxruntime - jax| over {args.rows} observations: {gap:.3g}")


if __name__ == "__main__":
    main()
