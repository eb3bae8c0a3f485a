"""Shared test setup: JAX's persistent compilation cache (compilation dominates short
tests; jaxtrack.compile_cache) and small, fixed shapes so compiled rollouts are reused
across tests."""

import os
from pathlib import Path

import pytest

from jaxtrack import compile_cache

# The suite's cache is the checkout's .jax_cache, never the user's; the command lines the tests
# start as subprocesses inherit the variable and share it.
os.environ[compile_cache.ENV] = str(Path(__file__).resolve().parent.parent / ".jax_cache")
compile_cache.enable()

import jaxtrack as jt  # noqa: E402


@pytest.fixture(scope="session")
def feasible_references():
    """The paper's circle and figure-eight, time-scaled to 90 % of the limits."""
    return {
        "circle": jt.references.feasible_variant(jt.references.circle()),
        "figure_eight": jt.references.feasible_variant(jt.references.figure_eight()),
    }
