"""The environment and the policy controller of a run's configuration.

A run's actor becomes a :class:`~jaxtrack.controllers.base.Controller` here: the policy
structure of ``config.controller`` (docs/HYBRID.md) evaluated on the actor's parameters.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.policy import policy_controller
from jaxtrack.env import TrackingEnv
from jaxtrack.learned.config import TrainConfig
from jaxtrack.rl import Actor


def make_env(config: TrainConfig) -> TrackingEnv:
    """The tracking environment of ``config.controller`` (jaxtrack.env)."""
    return TrackingEnv(config.env, config.controller)


def policy_builder(config: TrainConfig) -> Callable[[Any], Controller]:
    """``build(actor_params) -> Controller`` for ``config.controller``. Every controller
    it builds shares the same static parts (environment settings, actor module), so the
    rollouts of successive parameters reuse one compilation."""
    env = make_env(config)
    actor = Actor(hidden_sizes=config.td3.hidden_sizes, action_size=env.action_size)

    def build(actor_params: Any) -> Controller:
        return policy_controller(env.structure, actor.apply, actor_params, env.config)

    return build


def policy_from_params(config: TrainConfig, actor_params: Any) -> Controller:
    """The :class:`Controller` that runs ``actor_params`` as ``config.controller``."""
    return policy_builder(config)(actor_params)
