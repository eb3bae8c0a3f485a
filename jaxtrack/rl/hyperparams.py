"""The searchable TD3 hyper-parameters as pytree leaves (docs/RL.md, "Many agents").

:class:`TD3Config` keeps every setting; the sizes and counts in it are static (they shape the
compiled program), while the fields of :class:`TD3Hyperparams` are float32 leaves carried in
:class:`jaxtrack.rl.td3.AgentState`, so agents that differ only in them share one compiled
program and can be batched with ``vmap`` (rejax style).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.checks import positive_int
from jaxtrack.rl.config import TD3Config


@struct.dataclass
class TD3Hyperparams:
    """Learning rates, discount, target and exploration noise of Algorithm 1 (Table 2).

    Each field has the meaning of the :class:`TD3Config` field of the same name. A single
    agent holds scalars; a batch of agents holds arrays with a leading agent axis.
    """

    actor_lr: Any
    critic_lr: Any
    gamma: Any
    tau: Any
    target_noise: Any
    target_noise_clip: Any
    exploration_noise_start: Any
    exploration_noise_end: Any
    exploration_anneal_fraction: Any

    @classmethod
    def from_config(cls, config: TD3Config) -> TD3Hyperparams:
        """The config's values as float32 scalars."""
        return cls(**{name: jnp.asarray(getattr(config, name), jnp.float32) for name in FIELDS})

    def agent_config(self, config: TD3Config, index: int | None = None) -> TD3Config:
        """``config`` with this agent's values (``index`` into a batch), validated by it.

        A leaf that is ``config``'s own value rounded to float32 keeps the config's value,
        so an agent trained with the config's settings records exactly that config (its
        checkpoints then load with it)."""
        values = {}
        for name in FIELDS:
            value = np.asarray(getattr(self, name))
            if index is None and value.shape != ():
                raise ValueError(
                    f"hyperparams.{name} must be a scalar for one agent, got shape {value.shape}."
                )
            leaf = value if index is None else value[index]
            own = getattr(config, name)
            values[name] = own if np.float32(own) == leaf else float(leaf)
        return dataclasses.replace(config, **values)


FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(TD3Hyperparams))
"""Names of the searchable fields, shared with :class:`TD3Config`."""


def hyperparams_batch(
    config: TD3Config, num_agents: int, **values: Sequence[float]
) -> TD3Hyperparams:
    """``num_agents`` agents' hyper-parameters: ``config``'s, except the fields given.

    Each keyword is a field of :class:`TD3Hyperparams` with one value per agent, e.g.
    ``hyperparams_batch(config, 3, actor_lr=[1e-3, 3e-4, 1e-4])``. Every agent's values are
    checked by :class:`TD3Config` (one sentence naming the agent and the field).
    """
    num_agents = positive_int(num_agents, "num_agents")
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ValueError(
            f"{', '.join(unknown)} is not a searchable hyper-parameter; the fields are "
            f"{', '.join(FIELDS)}."
        )
    columns: dict[str, np.ndarray] = {}
    for name in FIELDS:
        if name in values:
            column = np.asarray(values[name], dtype=np.float64)
            if column.shape != (num_agents,):
                raise ValueError(
                    f"{name} must have one value per agent ({num_agents}), got shape "
                    f"{column.shape}."
                )
        else:
            column = np.full((num_agents,), getattr(config, name), np.float64)
        columns[name] = column
    batch = TD3Hyperparams(**{n: jnp.asarray(c, jnp.float32) for n, c in columns.items()})
    check_batch(batch, config, num_agents)
    return batch


def check_batch(hyperparams: TD3Hyperparams, config: TD3Config, num_agents: int) -> None:
    """Refuse a batch whose leaves are not ``[num_agents]`` or whose values are invalid."""
    if not isinstance(hyperparams, TD3Hyperparams):
        raise TypeError(f"hyperparams must be a TD3Hyperparams, got {type(hyperparams).__name__}.")
    for name in FIELDS:
        shape = np.shape(getattr(hyperparams, name))
        if shape != (num_agents,):
            raise ValueError(
                f"hyperparams.{name} must have shape ({num_agents},), one value per agent, "
                f"got {shape}."
            )
    for i in range(num_agents):
        try:
            hyperparams.agent_config(config, i)
        except ValueError as e:
            raise ValueError(f"agent {i}: {e}") from None


def as_leaves(tree: Any) -> Any:
    """Every leaf as a strongly typed JAX array (Python floats become float32)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), tree)
