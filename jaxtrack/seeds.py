"""The one rule for integer seeds (``simulate(key=...)``, ``Trainer.train(key)``,
``evaluate.py --seed``): an integer from 0 to :data:`MAX_SEED`.

A negative seed is refused: ``jax.random.key`` folds it into the same 32-bit words as a
positive one, so it would silently alias another seed's draws; so is one above
:data:`MAX_SEED` (it would alias too, or overflow).
"""

from __future__ import annotations

import numbers
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import jax

#: Largest integer seed (the 32-bit seeds that jax.random.key maps one to one).
MAX_SEED = 2**32 - 1


def is_int_seed(value: Any) -> bool:
    """An integer (Python or NumPy, not a bool): what :func:`seed_key` converts."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_seed(value: Any, name: str = "seed") -> int:
    """``value`` as an int if it is an integer from 0 to :data:`MAX_SEED`; one sentence
    naming ``name`` (e.g. ``"--seed"``) for anything else."""
    if is_int_seed(value) and 0 <= int(value) <= MAX_SEED:
        return int(value)
    raise ValueError(f"{name} must be an integer from 0 to {MAX_SEED}, got {value!r}.")


def seed_key(value: Any, name: str = "seed") -> jax.Array:
    """``jax.random.key(value)`` for a seed that :func:`check_seed` accepts."""
    # imported here: evaluate.py checks --seed before it chooses the XLA device count,
    # which must happen before jax is first imported
    import jax

    return jax.random.key(check_seed(value, name))
