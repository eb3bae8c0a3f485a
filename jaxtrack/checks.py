"""The argument checks every module shares: integers, counts, seconds and bounded numbers.

Each returns the value as a plain Python number or raises ``ValueError`` with one sentence that
names the argument (``name``, e.g. ``"robots"`` or ``"--num-envs"``). NumPy scalars are accepted;
a ``bool`` is never a number here. This module imports only the standard library and NumPy, so
the command lines can run their checks before JAX starts.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def is_int(value: Any) -> bool:
    """An integer (Python or NumPy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def positive_int(value: Any, name: str) -> int:
    """``value`` as an ``int`` if it is an integer >= 1; one sentence otherwise."""
    if is_int(value) and value >= 1:
        return int(value)
    raise ValueError(f"{name} must be a positive integer, got {value!r}.")


def positive_seconds(value: Any, name: str) -> float:
    """A positive finite number of seconds (Python, NumPy or a 0-d floating array) as a
    ``float``; one sentence otherwise."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    scalar = getattr(value, "shape", None) == () and np.issubdtype(
        getattr(value, "dtype", np.dtype(object)), np.floating
    )
    if (real or scalar) and math.isfinite(float(value)) and float(value) > 0:
        return float(value)
    raise ValueError(f"{name} must be a positive number of seconds, got {value!r}.")


def number_in_range(
    value: Any,
    name: str,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    allowed: str | None = None,
) -> float:
    """``value`` as a finite ``float`` in ``[low, high]`` (``(low, high]`` when ``low_open``);
    one sentence otherwise, saying what is ``allowed`` (by default the interval)."""
    if allowed is None:
        allowed = f"a number in {'(' if low_open else '['}{low:g}, {high:g}]"
    if isinstance(value, bool):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.") from None
    if not math.isfinite(x) or x > high or x < low or (low_open and x == low):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    return x
