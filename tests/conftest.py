"""Shared test setup: JAX's persistent compilation cache (compilation dominates short
tests; jaxtrack.compile_cache) and small, fixed shapes so compiled rollouts are reused
across tests."""

import gc
import os
from pathlib import Path

import jax
import pytest

from jaxtrack import compile_cache

# The suite's cache is the checkout's .jax_cache, never the user's; the command lines the tests
# start as subprocesses inherit the variable, and write and read it as users' runs do.
os.environ[compile_cache.ENV] = str(Path(__file__).resolve().parent.parent / ".jax_cache")
compile_cache.enable()

import jaxtrack as jt  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compiled programs after each test module. Each XLA CPU
    executable holds about 3 memory maps; a whole suite in one process compiles enough
    programs to reach the kernel's limit (vm.max_map_count, 65530), and XLA then crashed
    with SIGSEGV while compiling or serialising. The persistent cache above gives later
    modules their programs back from disk."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def feasible_references():
    """The paper's circle and figure-eight, time-scaled to 90 % of the limits."""
    return {
        "circle": jt.references.feasible_variant(jt.references.circle()),
        "figure_eight": jt.references.feasible_variant(jt.references.figure_eight()),
    }
