"""Replay buffer: ring wrap-around, no unwritten slots, uniform sampling (chi-square)."""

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


def test_uniform_over_stored_items_chi_square() -> None:
    n_draws = 50_000
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=64)
    # 90 items into 64 slots: after wrapping, the stored items are 26..89
    state = buffer_add(state, _items(list(range(50))))
    state = buffer_add(state, _items(list(range(50, 90))))
    assert int(state.size) == 64
    keys = jax.random.split(jax.random.key(123), 10)
    x = np.concatenate([np.asarray(buffer_sample(state, k, n_draws // 10)["x"]) for k in keys])
    counts = np.bincount(x, minlength=90)
    assert counts[:26].sum() == 0  # overwritten items are gone
    observed = counts[26:]
    assert observed.min() > 0
    p = stats.chisquare(observed).pvalue
    assert p > 0.01, f"sampling is not uniform (chi-square p = {p:.2g})"


def test_chi_square_detects_a_biased_sampler() -> None:
    # guard: the test above has the power to reject a sampler that skips one slot
    rng = np.random.default_rng(0)
    x = rng.integers(0, 63, size=50_000)  # never draws slot 63
    observed = np.bincount(x, minlength=64)
    assert stats.chisquare(observed).pvalue < 0.01


def test_rejects_oversized_batch() -> None:
    state = buffer_init({"x": jnp.int32(0), "y": jnp.zeros(2)}, capacity=2)
    with pytest.raises(ValueError, match="capacity 2"):
        buffer_add(state, _items([1, 2, 3]))
