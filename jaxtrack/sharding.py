"""Where a batch's robots live and what they may cost: the robot axis placed across the
devices (:func:`shard_robots`, padded to :func:`padded_robots`; :func:`unpad_robots`) and
the memory budget of one run (:func:`memory_estimate`, :func:`check_memory`;
docs/DESIGN.md, "Scale"; docs/EVALUATION.md, "Memory").

It imports no jaxtrack module: the batch runner (``jaxtrack.batch``) and the sweep
(``jaxtrack.evaluation``) use it, never the other way round.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: Default memory budget of one run's arrays (GiB): ``simulate`` and ``evaluate_metrics``
#: refuse a request whose estimate (:func:`memory_estimate`) is above it, unless called
#: with a larger ``max_memory_gb`` (or ``None``: no limit).
MEMORY_BUDGET_GB = 4.0
#: Bytes per robot-step of a recorded ``Rollout``: the 15 float32 of ``Step``, twice (the
#: scan's time-major output and its robot-major copy).
RECORD_BYTES_PER_ROBOT_STEP = 15 * 4 * 2
#: Copies of the per-robot carry (state and accumulators) a scan step holds at once
#: (input, output and the step's intermediates), in the estimate.
CARRY_COPIES = 3


def padded_robots(robots: int) -> int:
    """``robots`` rounded up to a multiple of the device count (of all processes): the
    length of the robot axis after :func:`shard_robots` (docs/DESIGN.md, "Scale")."""
    devices = jax.device_count()
    return -(-robots // devices) * devices


def shard_robots(tree: Any, robots: int) -> Any:
    """Place the leading (robot) axis of every leaf across all devices, those of every
    process in a multi-process run (docs/DESIGN.md, "Scale"; docs/EVALUATION.md,
    "Several processes").

    With one device the tree is returned as it is. Otherwise every leaf's robot axis is
    padded from ``robots`` to :func:`padded_robots` entries by repeating its last robot,
    so that every robot count uses every device. The padding robots are copies of robot
    ``robots - 1`` (same offset, key, scenario and reference), so they run the same
    finite computation and change nothing else: the batch runner (``jaxtrack.batch``) with
    ``robots`` real robots leaves them out of the mean curves and traces, and the caller slices
    them off every per-robot output with :func:`unpad_robots`. The rollout is
    data-parallel over robots, so ``jit`` partitions it and the robots need no
    communication (only mean curves sum across devices); on a CPU,
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` gives N devices, one per core.
    Every process passes the same ``tree`` and holds its own devices' part of the result;
    read a per-robot output back with :func:`jaxtrack.distributed.gather`.
    """
    devices = jax.devices()
    if len(devices) < 2:
        return tree
    pad = padded_robots(robots) - robots
    if pad:
        tree = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), tree
        )
    mesh = jax.sharding.Mesh(np.array(devices), ("robots",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("robots"))
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)
    # Devices of other processes: each process places the robots of its own devices.
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda index: x[index]), tree
    )


def unpad_robots(tree: Any, robots: int) -> Any:
    """The first ``robots`` entries of the leading axis of every leaf: a per-robot output
    of the batch runner without the padding of :func:`shard_robots`. A leaf without
    padding comes back as it is (no copy of a recorded rollout on one device)."""
    return jax.tree_util.tree_map(lambda x: x if x.shape[0] == robots else x[:robots], tree)


def tree_bytes(tree: Any) -> int:
    """Bytes of the array leaves of ``tree`` (arrays or shape structs; a key counts 8)."""
    total = 0
    for x in jax.tree_util.tree_leaves(tree):
        if hasattr(x, "dtype"):
            key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
            total += math.prod(x.shape) * (8 if key else np.dtype(x.dtype).itemsize)
    return total


def memory_estimate(carry_bytes: int, robots: int, steps: int, step_bytes: int) -> int:
    """Bytes of the arrays a batch run holds, estimated before running it:
    :data:`CARRY_COPIES` copies of the per-robot carry (``carry_bytes`` per robot: the
    robot's state, disturbance draws included, and any metric accumulators) plus what
    comes back over time (``step_bytes`` per step, all robots; e.g.
    :data:`RECORD_BYTES_PER_ROBOT_STEP` per robot for a recorded rollout). The process adds
    its runtime and compiled code (about 0.5 GB)."""
    return CARRY_COPIES * carry_bytes * robots + step_bytes * steps


def check_memory(estimate: int, max_memory_gb: float | None, what: str) -> None:
    """One sentence when ``estimate`` bytes exceed ``max_memory_gb`` GiB (``None``: no
    limit)."""
    if max_memory_gb is None:
        return
    if not (
        isinstance(max_memory_gb, numbers.Real)
        and not isinstance(max_memory_gb, bool)
        and math.isfinite(max_memory_gb)
        and max_memory_gb > 0
    ):
        raise ValueError(
            f"max_memory_gb must be a positive number of GiB or None, got {max_memory_gb!r}."
        )
    if estimate > max_memory_gb * 2**30:
        raise ValueError(
            f"{what} needs about {estimate / 2**30:.3g} GiB, above the memory budget of "
            f"{max_memory_gb:g} GiB; use fewer robots or a shorter duration, or pass a "
            "larger max_memory_gb (None for no limit)."
        )
