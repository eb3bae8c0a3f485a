"""Replay buffer: ring wrap-around, no unwritten slots, uniform sampling (chi-square).

The sampling tests fail on a sampler that skips a slot or favours some slots (tried: drawing
from ``[0, size - 1)``, and ``randint(0, capacity) % size``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxtrack.rl import buffer_add, buffer_init, buffer_sample


def _items(values: list[int]) -> dict:
    v = jnp.asarray(values, jnp.int32)
    return {"x": v, "y": jnp.stack([v, -v], axis=1).astype(jnp.float32)}


@pytest.mark.slow
def test_wraps_around() -> None:
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=5)
    for batch in ([0, 1, 2], [3, 4, 5], [6, 7, 8]):
        state = buffer_add(state, _items(batch))
    # slots 0-2 <- 0,1,2; slots 3,4,0 <- 3,4,5; slots 1,2,3 <- 6,7,8
    np.testing.assert_array_equal(state.data["x"], [5, 6, 7, 8, 4])
    np.testing.assert_array_equal(state.data["y"][:, 1], [-5, -6, -7, -8, -4])
    assert int(state.position) == 4
    assert int(state.size) == 5


def test_never_returns_unwritten_slots() -> None:
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=100)
    state = buffer_add(state, _items([1, 2, 3, 4, 5, 6, 7]))
    sample = jax.jit(buffer_sample, static_argnums=2)(state, jax.random.key(0), 5000)
    x = np.asarray(sample["x"])
    assert set(x.tolist()) == {1, 2, 3, 4, 5, 6, 7}  # never 0 (an unwritten slot)
    np.testing.assert_array_equal(np.asarray(sample["y"])[:, 1], -x)  # leaves stay aligned


@pytest.mark.parametrize(
    ("capacity", "batches", "stored"),
    [
        (64, [range(50), range(50, 90)], range(26, 90)),  # wrapped: items 0-25 overwritten
        (100, [range(20), range(20, 37)], range(37)),  # partly filled: 37 of 100 slots
    ],
)
def test_uniform_over_stored_items_chi_square(
    capacity: int, batches: list[range], stored: range
) -> None:
    n_draws = 50_000
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=capacity)
    for batch in batches:
        state = buffer_add(state, _items(list(batch)))
    assert int(state.size) == len(stored)
    keys = jax.random.split(jax.random.key(123), 10)
    sample = jax.jit(buffer_sample, static_argnums=2)
    x = np.concatenate([np.asarray(sample(state, k, n_draws // 10)["x"]) for k in keys])
    counts = np.bincount(x, minlength=max(stored) + 1)
    assert counts.sum() == n_draws
    assert counts[: stored.start].sum() == 0  # overwritten items are gone
    observed = counts[stored.start :]
    assert observed.min() > 0, "a stored item is never drawn"
    # every stored item is drawn with probability 1 / size (expected count n / size)
    p = stats.chisquare(observed).pvalue
    assert p > 0.01, f"sampling is not uniform (chi-square p = {p:.2g})"


def test_rejects_oversized_batch() -> None:
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=2)
    with pytest.raises(ValueError, match="capacity 2"):
        buffer_add(state, _items([1, 2, 3]))
