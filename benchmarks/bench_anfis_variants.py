"""Implementation choices of the NNFZ online step, timed against each other in one run.

The adapting NNFZ rollout (dynamic plant, feasible circle, ``record=False``) with the
library's online step and with the alternatives it replaced, each compiled once and
then timed in interleaved repeats (best and median), beside the frozen NNFZ:

* ``library``: :func:`jaxtrack.controllers.anfis.rls_local_update` with the trace bound
  and ``1 / lambda`` folded into one factor, and the premise gradient's grid marginals
  as unrolled adds of slices;
* ``two-pass RLS``: the covariance divided by ``lambda`` in one pass, then scaled by the
  trace bound in a second;
* ``reduction marginals``: the grid marginals as ``jnp.sum`` over axes;
* ``first implementation (both)``: both of the above, the online step as first written;

and two parts of the library step alone, to show where its cost lies:

* ``consequents only``: the forward pass and the RLS on the consequents, premises held;
* ``premises only``: the premise gradient step, consequents and covariances held (carried
  through the scan untouched);

and two simplifications of the algorithm that the library does not offer, to show what
changing it would buy:

* ``what-if: diagonal covariance``: each rule's covariance kept diagonal (4 entries
  updated instead of 10, each capped at ``p_max`` in place of the trace bound; the other 6
  are still carried, untouched, so the state is not smaller);
* ``what-if: covariance never updated``: the consequents' RLS step with the covariance
  held at its initial value (no covariance writes; ``P phi`` still computed from all 10
  entries), a reference point for what simplifying the covariance update can save.

Set ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` to shard the robots over two
XLA devices.

    PYTHONPATH=. python benchmarks/bench_anfis_variants.py --robots 4096
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
from unittest import mock

import jax
import jax.numpy as jnp
from bench_anfis import (  # benchmarks/ is the script's directory
    interleaved_times,
    reproducing_command,
)

import jaxtrack as jt
from jaxtrack.controllers import anfis
from jaxtrack.controllers.anfis import controller, layers, online, rls
from jaxtrack.controllers.base import Controller


def _p_phi(p, phi):
    """``P_j phi`` from the packed covariance entries, per coefficient."""
    n = phi.shape[0]
    return [sum(p[rls._packed(i, j)] * phi[j] for j in range(n)) for i in range(n)]


def _consequent_update(consequents, p_phi, wbar, phi, target, forgetting):
    """The local RLS update of the consequents given ``P_j phi``; returns them and
    ``s_j = wbar_j / (lambda + wbar_j phi' P_j phi)`` (the gain is ``s_j P_j phi``)."""
    n = phi.shape[0]
    scale = wbar / (forgetting + wbar * sum(p_phi[i] * phi[i] for i in range(n)))
    error = jnp.asarray(target)[..., None] - layers._combine(consequents, phi)
    return tuple(consequents[i] + (scale * error) * p_phi[i] for i in range(n)), scale


def two_pass_rls(consequents, p, wbar, phi, target, forgetting, p_max):
    """The local RLS update with the covariance as first written: ``(P - K phi' P) /
    lambda``, then the trace bound in a second pass over the covariance entries (the
    consequent update is the library's)."""
    n = phi.shape[0]
    packed = rls._packed
    p_phi = _p_phi(p, phi)
    consequents, scale = _consequent_update(consequents, p_phi, wbar, phi, target, forgetting)
    gain = [scale * p_phi[i] for i in range(n)]
    p = [(p[packed(i, j)] - gain[i] * p_phi[j]) / forgetting for i, j in anfis.PACKED]
    bound = jnp.minimum(1.0, n * p_max / sum(p[packed(i, i)] for i in range(n)))
    return consequents, tuple(entry * bound for entry in p)


def diagonal_rls(consequents, p, wbar, phi, target, forgetting, p_max):
    """What-if, not offered by the library: each rule's covariance kept diagonal (4 of the
    10 packed entries updated, each capped at ``p_max``; the others carried untouched)."""
    n = phi.shape[0]
    diagonal = [rls._packed(i, i) for i in range(n)]
    p_phi = [p[diagonal[i]] * phi[i] for i in range(n)]
    consequents, scale = _consequent_update(consequents, p_phi, wbar, phi, target, forgetting)
    p = list(p)
    for i, k in enumerate(diagonal):
        p[k] = jnp.minimum((p[k] - scale * p_phi[i] ** 2) / forgetting, p_max)
    return consequents, tuple(p)


def held_covariance_rls(consequents, p, wbar, phi, target, forgetting, p_max):
    """What-if, a cost floor: the consequents updated with gains from the covariance,
    which is never updated (carried through the scan untouched)."""
    consequents, _ = _consequent_update(consequents, _p_phi(p, phi), wbar, phi, target, forgetting)
    return consequents, p


def reduction_marginal(grid, axis):
    """The grid marginal as a library reduction over the other axes."""
    return jnp.sum(grid, axis=tuple(a for a in range(grid.ndim) if a != axis))


def consequents_only(params, state, x, target):
    """The online step without the premise update: forward pass, then RLS."""
    y, wbar = anfis.anfis_forward(
        state.premise, state.consequents, x, params.rules, coefficient_axis=None
    )
    consequents, covariance = anfis.consequent_step(
        params, state.consequents, state.covariance, wbar, anfis.regressor(x), target
    )
    return y, state.replace(consequents=consequents, covariance=covariance, k=state.k + 1)


def premises_only(params, state, x, target):
    """The online step without the RLS: the premise gradient step alone."""
    y, _, grad = anfis.premise_gradient(state.premise, state.consequents, x, target, params.rules)
    premise = anfis.premise_step(params, state.premise, grad, state.k)
    return y, state.replace(premise=premise, k=state.k + 1)


VARIANTS = {
    "library": {},
    "two-pass RLS": {"rls_local_update": two_pass_rls},
    "reduction marginals": {"_marginal": reduction_marginal},
    "first implementation (both)": {
        "rls_local_update": two_pass_rls,
        "_marginal": reduction_marginal,
    },
    "consequents only": {"adapt_step": consequents_only},
    "premises only": {"adapt_step": premises_only},
    "what-if: diagonal covariance": {"rls_local_update": diagonal_rls},
    "what-if: covariance never updated": {"rls_local_update": held_covariance_rls},
}
#: The anfis submodule in which each patched name is looked up while tracing.
PATCHED_IN = {"rls_local_update": online, "_marginal": online, "adapt_step": controller}


def compiled_rollout(controller, reference, robots, steps, patches):
    """A rollout function compiled (first call) with ``patches`` applied to the anfis
    submodules (:data:`PATCHED_IN`) while it is traced; a fresh ``apply_fn`` object per
    variant gives it its own compilation."""
    apply_fn = functools.partial(anfis.nnfz_apply)
    variant = Controller(controller.params, controller.init_fn, apply_fn, controller.name)

    def run():
        return jt.simulate(variant, reference, duration=steps * 0.01, robots=robots, record=False)

    with contextlib.ExitStack() as stack:
        for name, replacement in patches.items():
            stack.enter_context(mock.patch.object(PATCHED_IN[name], name, replacement))
        jax.block_until_ready(run())
    return run


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    reference = jt.references.feasible_variant(jt.references.circle())
    frozen = anfis.nnfz(options=anfis.NNFZOptions(adapt=False))
    adapting = anfis.nnfz()
    runs = {"NNFZ frozen": compiled_rollout(frozen, reference, args.robots, args.steps, {})}
    for name, patches in VARIANTS.items():
        runs[f"adapting, {name}"] = compiled_rollout(
            adapting, reference, args.robots, args.steps, patches
        )
    times = interleaved_times(runs, args.repeats)
    frozen_best = min(times["NNFZ frozen"])
    print(
        f"{args.robots} robots x {args.steps} steps, {jax.device_count()} XLA device(s), "
        f"{args.repeats} interleaved repeats after a compile run\n"
    )
    print("| rollout | best ms/step | median ms/step | best x frozen |")
    print("|---|---:|---:|---:|")
    for name, samples in times.items():
        samples = sorted(samples)
        print(
            f"| {name} | {samples[0] / args.steps * 1e3:.3f} | "
            f"{samples[len(samples) // 2] / args.steps * 1e3:.3f} | "
            f"{samples[0] / frozen_best:.2f} |"
        )
    command = reproducing_command(
        "benchmarks/bench_anfis_variants.py", sys.argv[1:] if argv is None else argv
    )
    print(f"\nCommand: `{command}`")


if __name__ == "__main__":
    main()
