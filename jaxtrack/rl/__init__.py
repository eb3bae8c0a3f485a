"""jaxtrack.rl: an environment-agnostic TD3 engine in JAX (paper Algorithm 1; docs/RL.md).

It sees only the environment protocol of :mod:`jaxtrack.rl.protocol`; nothing else of
jaxtrack is imported here. Modules: :mod:`~jaxtrack.rl.loop` (the pure loop),
:mod:`~jaxtrack.rl.trainer` (one agent), :mod:`~jaxtrack.rl.many` (K agents),
:mod:`~jaxtrack.rl.rundir` (the run-directory layer), :mod:`~jaxtrack.rl.metrics`
(``metrics.csv``), :mod:`~jaxtrack.rl.progress`, :mod:`~jaxtrack.rl.checkpoint`,
:mod:`~jaxtrack.rl.returns`; and a second trainer, :mod:`~jaxtrack.rl.apg` (analytic policy
gradients through a differentiable environment).
"""

from jaxtrack.rl.apg import APG, APGConfig, APGMetrics, APGState
from jaxtrack.rl.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from jaxtrack.rl.checkpoint import Checkpointer, CorruptCheckpointError, quiet_orbax, verify_step
from jaxtrack.rl.config import TD3Config
from jaxtrack.rl.hyperparams import TD3Hyperparams, hyperparams_batch
from jaxtrack.rl.loop import ChunkMetrics, Loop, TrainState
from jaxtrack.rl.many import BATCHING, ManyTrainer, make_train_many
from jaxtrack.rl.metrics import METRIC_FIELDS, DamagedMetricsError, metrics_damage
from jaxtrack.rl.networks import Actor
from jaxtrack.rl.pendulum import Pendulum, PendulumState
from jaxtrack.rl.progress import progress_bar
from jaxtrack.rl.protocol import Environment, check_environment
from jaxtrack.rl.returns import mean_return
from jaxtrack.rl.rundir import AgentValues, RunSpec
from jaxtrack.rl.td3 import TD3, AgentState
from jaxtrack.rl.trainer import Trainer, make_train
from jaxtrack.rl.wrappers import BatchedAutoReset, BatchState, StepResult

__all__ = [
    "APG",
    "BATCHING",
    "METRIC_FIELDS",
    "Actor",
    "APGConfig",
    "APGMetrics",
    "APGState",
    "AgentState",
    "AgentValues",
    "BatchState",
    "BatchedAutoReset",
    "BufferState",
    "Checkpointer",
    "ChunkMetrics",
    "CorruptCheckpointError",
    "DamagedMetricsError",
    "Environment",
    "Loop",
    "ManyTrainer",
    "Pendulum",
    "PendulumState",
    "RunSpec",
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
    "hyperparams_batch",
    "make_train",
    "make_train_many",
    "mean_return",
    "metrics_damage",
    "progress_bar",
    "quiet_orbax",
    "verify_step",
]
