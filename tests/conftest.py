"""Shared test setup: JAX's persistent compilation cache (compilation dominates short
tests) and small, fixed shapes so compiled rollouts are reused across tests."""

from pathlib import Path

import jax
import pytest

jax.config.update(
    "jax_compilation_cache_dir", str(Path(__file__).resolve().parent.parent / ".jax_cache")
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import jaxtrack as jt  # noqa: E402


@pytest.fixture(scope="session")
def feasible_references():
    """The paper's circle and figure-eight, time-scaled to 90 % of the limits."""
    return {
        "circle": jt.references.feasible_variant(jt.references.circle()),
        "figure_eight": jt.references.feasible_variant(jt.references.figure_eight()),
    }
