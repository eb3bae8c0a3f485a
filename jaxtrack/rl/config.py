"""TD3 configuration (paper Algorithm 1, Table 2; defaults in docs/RL.md), validated.

Bad values are refused with one sentence naming the field and what is allowed
(docs/DESIGN.md, "Bad input and NaN handling"; the list is in docs/RL.md, "Bad input").
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Annotated, Any

import tyro

from jaxtrack.checks import is_int, positive_int


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """Hyper-parameters of the TD3 engine (Algorithm 1; defaults from Table 2, docs/RL.md).

    Step counting: ``total_steps`` and ``learning_starts`` count *environment steps*
    (transitions). One agent step acts in all ``num_envs`` environments at once, so it
    collects ``num_envs`` transitions and is followed by ``updates_per_step`` gradient
    updates (critic updates; the actor and targets move every ``policy_delay`` of them).
    The run is a whole number of jitted chunks of ``steps_per_chunk`` agent steps, so the
    number of environment steps actually taken is ``total_steps`` rounded up to a multiple
    of ``num_envs * steps_per_chunk`` (see :attr:`num_chunks`).
    """

    # a command line that nests this config names these two at its top level (train.py's
    # --num-envs and --total-steps, not --td3.num-envs)
    num_envs: Annotated[int, tyro.conf.arg(prefix_name=False)] = 1
    """Environments (robots) stepped in parallel (vmap), each an independent episode."""
    total_steps: Annotated[int, tyro.conf.arg(prefix_name=False)] = 1_000_000
    """Environment steps (transitions) of the whole run, rounded up to whole chunks of
    num_envs x steps_per_chunk."""
    batch_size: int = 256
    """Mini-batch size N of Algorithm 1, step 10."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (transitions)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (Table 2)."""
    critic_lr: float = 3e-3
    """Adam learning rate of the twin critics (Table 2)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Soft target update rate, theta' <- tau theta + (1 - tau) theta' (step 15)."""
    policy_delay: int = 2
    """d of Algorithm 1: actor and target updates every d critic updates (step 13)."""
    target_noise: float = 0.2
    """Std of the target policy smoothing noise epsilon' (step 11)."""
    target_noise_clip: float = 0.5
    """epsilon' is clipped to [-target_noise_clip, target_noise_clip]."""
    exploration_noise_start: float = 0.2
    """Std of the Gaussian exploration noise at the start of learning (step 7)."""
    exploration_noise_end: float = 0.05
    """Std of the exploration noise after annealing."""
    exploration_anneal_fraction: float = 0.5
    """Fraction of ``total_steps`` over which the noise is linearly annealed."""
    learning_starts: int = 10_000
    """Environment steps of uniform random actions before learning (warm-up)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critics (ReLU)."""
    actor_output_scale: float = 1.0
    """Factor on the Xavier-initialised output weights of the actor: 1 is Table 2's
    initialisation; near 0 the initial policy is near the zero action."""
    actor_action_penalty: float = 0.0
    """beta of the actor loss -Q1(s, pi(s)) + beta |pi(s)|^2 (reward units per squared
    action): the agent leaves the zero action only where the critic values it more than
    this; 0 is Algorithm 1."""
    updates_per_step: int = 1
    """Gradient (critic) updates after each agent step."""
    steps_per_chunk: int = 1000
    """Agent steps per jitted chunk (one ``lax.scan``), i.e. per metrics row."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many chunks (when training with a ``run_dir``)."""
    keep_checkpoints: int = 3
    """How many of the most recent checkpoints to keep."""

    def __post_init__(self) -> None:
        try:
            widths = tuple(self.hidden_sizes)
        except TypeError:
            widths = ()
        if not widths or not all(is_int(h) and h > 0 for h in widths):
            raise ValueError(
                "hidden_sizes must be a non-empty tuple of positive integer widths, got "
                f"{self.hidden_sizes!r}."
            )
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in widths))
        _positive_int(self, "num_envs")
        _positive_int(self, "total_steps")
        _positive_int(self, "batch_size")
        _positive_int(self, "buffer_size")
        _positive_int(self, "policy_delay")
        _positive_int(self, "updates_per_step")
        _positive_int(self, "steps_per_chunk")
        _positive_int(self, "checkpoint_every")
        _positive_int(self, "keep_checkpoints")
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"buffer_size ({self.buffer_size}) must be at least batch_size ({self.batch_size})."
            )
        if self.buffer_size < self.num_envs:
            raise ValueError(
                f"buffer_size ({self.buffer_size}) must be at least num_envs "
                f"({self.num_envs}), since every agent step stores num_envs transitions."
            )
        for name in (
            "actor_lr",
            "critic_lr",
            "gamma",
            "tau",
            "target_noise",
            "target_noise_clip",
            "exploration_noise_start",
            "exploration_noise_end",
            "exploration_anneal_fraction",
            "actor_output_scale",
            "actor_action_penalty",
        ):
            _real(self, name)
        for name in ("actor_lr", "critic_lr"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}.")
        if not (math.isfinite(self.tau) and 0 < self.tau <= 1):
            raise ValueError(f"tau must be in (0, 1], got {self.tau!r}.")
        if not (math.isfinite(self.gamma) and 0 <= self.gamma <= 1):
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma!r}.")
        for name in (
            "target_noise",
            "target_noise_clip",
            "exploration_noise_start",
            "exploration_noise_end",
            "actor_output_scale",
            "actor_action_penalty",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")
        if not (0 <= self.exploration_anneal_fraction <= 1):
            raise ValueError(
                "exploration_anneal_fraction must be in [0, 1], got "
                f"{self.exploration_anneal_fraction!r}."
            )
        if not is_int(self.learning_starts) or self.learning_starts < 0:
            raise ValueError(
                f"learning_starts must be an integer >= 0, got {self.learning_starts!r}."
            )
        object.__setattr__(self, "learning_starts", int(self.learning_starts))
        # cross-field constraints: settings each valid alone that together break the run
        if self.learning_starts >= self.total_steps:
            raise ValueError(
                f"learning_starts ({self.learning_starts}) must be less than total_steps "
                f"({self.total_steps}): the first learning_starts environment steps only "
                "collect random actions, so this run would never learn."
            )
        if self.batch_size > self.total_steps:
            raise ValueError(
                f"batch_size ({self.batch_size}) must be at most total_steps "
                f"({self.total_steps}): no update happens before the buffer holds "
                "batch_size transitions, so this run would never learn."
            )
        chunk = self.num_envs * self.steps_per_chunk
        if chunk > self.total_steps:
            raise ValueError(
                f"num_envs * steps_per_chunk ({self.num_envs} x {self.steps_per_chunk} = "
                f"{chunk}) must be at most total_steps ({self.total_steps}), since the run "
                "is whole chunks; lower steps_per_chunk."
            )

    @property
    def num_chunks(self) -> int:
        """Chunks in the run: ``ceil(total_steps / (num_envs * steps_per_chunk))``."""
        return -(-self.total_steps // (self.num_envs * self.steps_per_chunk))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (stored beside checkpoints)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TD3Config:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)


def _real(cfg: TD3Config, name: str) -> None:
    """Check that a setting is a real number (not a bool or a string); store it as float."""
    value = getattr(cfg, name)
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}.")
    object.__setattr__(cfg, name, float(value))


def _positive_int(cfg: TD3Config, name: str) -> None:
    """Check a count; NumPy integers are accepted and stored as ``int`` (JSON-friendly)."""
    object.__setattr__(cfg, name, positive_int(getattr(cfg, name), name))
