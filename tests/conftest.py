"""Shared test setup: JAX's persistent compilation cache (compilation dominates short
tests; jaxtrack.compile_cache) and small, fixed shapes so compiled rollouts are reused
across tests."""

import os
from pathlib import Path

import jax
import pytest

from jaxtrack import compile_cache

# The suite's cache is the checkout's .jax_cache, never the user's; the command lines the tests
# start as subprocesses inherit the variable, and write and read it as users' runs do.
os.environ[compile_cache.ENV] = str(Path(__file__).resolve().parent.parent / ".jax_cache")
compile_cache.enable()
# This long-lived process only reads the cache. Late in a full run (after about 500 tests), XLA
# crashed with SIGSEGV while serialising a newly compiled program for the cache (in JAX's
# put_executable_and_time, the same program each time, in three of the four latest full runs);
# the same program serialises fine in a fresh process. A threshold no compilation reaches
# keeps JAX from serialising anything here.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)

import jaxtrack as jt  # noqa: E402


@pytest.fixture(scope="session")
def feasible_references():
    """The paper's circle and figure-eight, time-scaled to 90 % of the limits."""
    return {
        "circle": jt.references.feasible_variant(jt.references.circle()),
        "figure_eight": jt.references.feasible_variant(jt.references.figure_eight()),
    }
