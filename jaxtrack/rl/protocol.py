"""The environment protocol the TD3 engine sees (docs/RL.md, "Environment protocol").

An environment is any object with

* ``observation_size: int`` and ``action_size: int``;
* ``reset(key) -> State`` and ``step(state, action) -> State``, pure and jittable, for a
  *single* environment (batching is done by :class:`jaxtrack.rl.wrappers.BatchedAutoReset`);

where ``State`` is a :func:`flax.struct.dataclass` with at least

* ``obs``: float array ``[observation_size]``;
* ``reward``: float scalar, the reward of the transition that produced this state;
* ``terminated``: float or bool scalar, 1 if the episode ended in a terminal state
  (no bootstrapping from it);
* ``truncated``: float or bool scalar, 1 if the episode was cut (e.g. a time limit):
  the critic target keeps bootstrapping through it;
* ``info``: a dict (possibly empty) of arrays with a fixed structure.

Actions are float arrays ``[action_size]`` in [-1, 1]; the environment scales them to its
physical range. Any randomness the environment needs after ``reset`` must live in its
state (the wrapper passes a fresh key to ``reset`` on every auto-reset).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax


@runtime_checkable
class Environment(Protocol):
    """A single, pure, jittable environment (see the module docstring)."""

    observation_size: int
    action_size: int

    def reset(self, key: jax.Array) -> Any:
        """Start an episode; returns a State with reward 0 and no end flags."""
        ...

    def step(self, state: Any, action: jax.Array) -> Any:
        """Advance one step with an action in [-1, 1]^action_size."""
        ...


def check_environment(env: Any) -> None:
    """Raise ``TypeError`` (one sentence) if ``env`` does not follow the protocol."""
    missing = [
        name
        for name in ("observation_size", "action_size", "reset", "step")
        if not hasattr(env, name)
    ]
    if missing:
        raise TypeError(
            f"{type(env).__name__} is not an environment: it lacks {', '.join(missing)} "
            "(see jaxtrack.rl.protocol)."
        )
    for name in ("observation_size", "action_size"):
        value = getattr(env, name)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise TypeError(f"env.{name} must be a positive integer, got {value!r}.")
