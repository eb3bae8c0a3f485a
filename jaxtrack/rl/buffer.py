"""A jittable replay buffer of pure functions (Algorithm 1, steps 3, 9, 10; docs/RL.md).

The buffer is a pytree of arrays with a leading ``capacity`` axis, a write position and a
fill count. :func:`buffer_add` writes a batch of transitions in a ring (wrapping around),
:func:`buffer_sample` draws ``batch_size`` indices uniformly (with replacement) among the
written slots only: O(batch) work, independent of the capacity.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.checks import positive_int


@struct.dataclass
class Transition:
    """One stored transition (s, a, r, s', terminated) of Algorithm 1, step 9."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class BufferState:
    """Ring-buffer storage: ``data`` leaves have shape ``[capacity, ...]``."""

    data: Any
    position: jax.Array  # int32: next slot to write
    size: jax.Array  # int32: number of written slots, <= capacity

    @property
    def capacity(self) -> int:
        """Number of slots (static)."""
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def buffer_init(example: Any, capacity: int) -> BufferState:
    """An empty buffer for items shaped like ``example`` (one item, no batch axis)."""
    capacity = positive_int(capacity, "capacity")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return BufferState(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def buffer_add(state: BufferState, batch: Any) -> BufferState:
    """Write a batch of items (leading axis ``n <= capacity``) at the ring position."""
    capacity = state.capacity
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} items to a buffer of capacity {capacity}.")
    idx = (state.position + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(lambda d, b: d.at[idx].set(b.astype(d.dtype)), state.data, batch)
    return BufferState(
        data=data,
        position=(state.position + n) % capacity,
        size=jnp.minimum(state.size + n, capacity),
    )


def buffer_sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` items drawn uniformly with replacement from the written slots.

    The caller must ensure ``state.size >= 1`` (the TD3 loop only samples after its
    warm-up); indices are drawn from ``[0, size)``, so unwritten slots are never returned.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree_util.tree_map(lambda d: d[idx], state.data)
