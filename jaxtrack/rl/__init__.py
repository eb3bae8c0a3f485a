"""jaxtrack.rl: an environment-agnostic TD3 engine in JAX (paper Algorithm 1; docs/RL.md).

It sees only the environment protocol of :mod:`jaxtrack.rl.protocol`; nothing else of
jaxtrack is imported here.
"""

from jaxtrack.rl.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from jaxtrack.rl.checkpoint import Checkpointer, CorruptCheckpointError, quiet_orbax, verify_step
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, hyperparams_batch
from jaxtrack.rl.many import BATCHING, ManyTrainer, make_train_many
from jaxtrack.rl.networks import Actor
from jaxtrack.rl.pendulum import Pendulum, PendulumState
from jaxtrack.rl.protocol import Environment, check_environment
from jaxtrack.rl.td3 import TD3, AgentState
from jaxtrack.rl.train import (
    ChunkMetrics,
    DamagedMetricsError,
    Trainer,
    TrainState,
    evaluate,
    make_train,
    metrics_damage,
    progress_bar,
)
from jaxtrack.rl.wrappers import BatchedAutoReset, BatchState, StepResult

__all__ = [
    "Actor",
    "BATCHING",
    "DamagedMetricsError",
    "metrics_damage",
    "progress_bar",
    "quiet_orbax",
    "verify_step",
    "AgentState",
    "BatchState",
    "BatchedAutoReset",
    "BufferState",
    "Checkpointer",
    "ChunkMetrics",
    "CorruptCheckpointError",
    "Environment",
    "ManyTrainer",
    "Pendulum",
    "PendulumState",
    "StepResult",
    "TD3",
    "TD3Config",
    "TD3Hyperparams",
    "TrainState",
    "Trainer",
    "Transition",
    "buffer_add",
    "buffer_init",
    "buffer_sample",
    "check_environment",
    "evaluate",
    "hyperparams_batch",
    "make_train",
    "make_train_many",
]
