"""The configuration of a training run (``train.py``'s options) and its checks.

:class:`TrainConfig` is what one run trains (a policy structure of docs/HYBRID.md with the
TD3 engine of :mod:`jaxtrack.rl` on the environment of :mod:`jaxtrack.env`), how long, and
how it is validated and compared; ``train_config.json`` in the run directory is its
:meth:`~TrainConfig.to_dict`. :func:`check_config` refuses a bad one with one sentence
naming the option.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from jaxtrack.checks import positive_int
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.registry import STRUCTURES
from jaxtrack.env import EnvConfig
from jaxtrack.rl import BATCHING, TD3Config
from jaxtrack.rl.apg import APGConfig
from jaxtrack.seeds import MAX_SEED, check_seed

#: Keys an exported model adds to its train_config.json
#: (:func:`jaxtrack.learned.store.export_model`).
EXPORT_FIELDS = ("exported_from", "exported_from_chunk")
#: Fields of TrainConfig that say how to run and evaluate, not what is trained: they
#: may differ between a run and its --resume.
RUNTIME_FIELDS = (
    "out",
    "resume",
    "overwrite",
    "progress",
    "final_evaluation",
    "eval_robots",
    "eval_duration",
    "eval_seed",
    "baselines",
)
#: The trainers: the paper's TD3 (the default) and analytic policy gradients through the
#: simulator (docs/RL.md, "Analytic policy gradients").
ALGORITHMS = ("td3", "apg")
#: Settings of the engine that train_config.json keeps at its top level (``--num-envs``,
#: ``--total-steps``), as every run directory has them.
TOP_LEVEL_TD3 = ("num_envs", "total_steps")

#: TD3 defaults for this project's 2-core CPU: a run of
#: ``python train.py --num-envs 512`` finishes in at most 10 minutes wall, compilation
#: and the final comparison included. The last three settings keep the agent at its
#: tuned zero action unless the critic values a change; without them the trained hybrid
#: was 11-14 % worse than hybrid-fixed (docs/HYBRID.md, "Training results").
DEFAULT_TD3 = TD3Config(
    num_envs=512,
    total_steps=2_048_000,
    batch_size=256,
    buffer_size=250_000,
    learning_starts=10_240,
    hidden_sizes=(64, 64),
    updates_per_step=8,
    steps_per_chunk=20,
    checkpoint_every=20,
    keep_checkpoints=2,
    gamma=0.95,
    actor_output_scale=0.01,
    actor_action_penalty=5.0,
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs (``train.py``'s options).

    Validate with :func:`check_config` (``train`` does): construction never raises, so
    that the command line reports bad values as one ``error:`` sentence.
    """

    controller: str = "hybrid"
    """Policy structure to train: hybrid, td3 or lqr-rl (docs/HYBRID.md)."""
    algorithm: str = "td3"
    """Trainer: td3 (the paper's) or apg (analytic gradients through the simulator, the
    --apg.* options; docs/RL.md, "Analytic policy gradients")."""
    seed: int = 0
    """Root seed of the run (networks, exploration, episode draws)."""
    seeds: int = 1
    """Agents trained together in one program, with seeds seed .. seed+seeds-1; each
    writes its own run into <out>/seed-<s>/ (docs/HYBRID.md, "Several seeds in one
    program")."""
    batching: str = "vmap"
    """How --seeds agents share the program: vmap (vectorised) or loop (one after another,
    bitwise each seed's single run; docs/RL.md, "Many agents")."""
    out: Path | None = None
    """Run directory (default: runs/<controller>-seed<seed>)."""
    resume: bool = False
    """Continue the run in --out from its newest valid checkpoint."""
    overwrite: bool = False
    """Replace the run in --out (only a training run, and only after validation)."""
    validate_every: int = 10
    """Validation RMSE every this many chunks (and after the last chunk)."""
    validation_references: int = 16
    """Fixed training-distribution references of the validation (one robot each)."""
    validation_duration: float = 20.0
    """Length of each validation rollout (s)."""
    eval_robots: int = 256
    """Robots per cell of the final comparison with the baselines."""
    eval_duration: float = 60.0
    """Episode length of the final comparison (s), as evaluate.py."""
    eval_seed: int = 0
    """Seed of the final comparison's paired draws (evaluate.py's --seed)."""
    baselines: tuple[str, ...] = ("kanayama", "smc", "lqr", "nnfz", "hybrid-fixed")
    """Registry controllers to compare with in the final comparison."""
    final_evaluation: bool = True
    """Run the final comparison with the baselines after training."""
    progress: bool = True
    """Show a progress bar."""
    td3: TD3Config = DEFAULT_TD3
    """TD3 hyper-parameters (docs/RL.md); its robots in parallel and environment steps of
    the run are named at the top level of train.py's options."""
    apg: APGConfig = APGConfig()
    """The analytic-gradient trainer's settings (with --algorithm apg; its actor and its
    number of robots are the same options as TD3's)."""
    env: EnvConfig = EnvConfig()
    """The tracking environment: decision interval, episode, reward weights,
    randomisation (docs/HYBRID.md)."""

    @property
    def run_dir(self) -> Path:
        """``out``, or ``runs/<controller>-seed<seed>`` (``-seeds<first>-<last>`` for a
        group of ``--seeds``)."""
        if self.out is not None:
            return self.out
        if self.seeds == 1:
            return Path("runs") / f"{self.controller}-seed{self.seed}"
        return Path("runs") / f"{self.controller}-seeds{self.seed}-{self.seed + self.seeds - 1}"

    def agent_configs(self) -> list[TrainConfig]:
        """The single run of each agent: its own seed, ``--out <run_dir>/seed-<s>``
        (just ``[self]`` without ``--seeds``)."""
        if self.seeds == 1:
            return [self]
        return [
            dataclasses.replace(
                self, seed=s, seeds=1, out=self.run_dir / f"seed-{s}", overwrite=False
            )
            for s in range(self.seed, self.seed + self.seeds)
        ]

    @property
    def num_envs(self) -> int:
        """Robots simulated in parallel (``td3.num_envs``)."""
        return self.td3.num_envs

    @property
    def total_steps(self) -> int:
        """Environment steps of the run (``td3.total_steps``)."""
        return self.td3.total_steps

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (``train_config.json``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["out"] = None if self.out is None else str(self.out)
        d["baselines"] = list(self.baselines)
        d["td3"] = {k: v for k, v in self.td3.to_dict().items() if k not in TOP_LEVEL_TD3}
        d.update({k: getattr(self.td3, k) for k in TOP_LEVEL_TD3})
        d["apg"] = self.apg.to_dict()
        d["env"] = self.env.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`."""
        d = {k: v for k, v in d.items() if k not in EXPORT_FIELDS}
        d["out"] = None if d.get("out") is None else Path(d["out"])
        d["baselines"] = tuple(d["baselines"])
        engine = {**d["td3"], **{k: d.pop(k) for k in TOP_LEVEL_TD3}}
        d["td3"] = TD3Config.from_dict(engine)
        # a run written before the second trainer existed is a TD3 run
        d["algorithm"] = d.get("algorithm", "td3")
        d["apg"] = APGConfig.from_dict(d["apg"]) if "apg" in d else APGConfig()
        d["env"] = EnvConfig.from_dict(d["env"])
        return cls(**d)


def structures() -> tuple[str, ...]:
    """Names of the policy structures (docs/HYBRID.md)."""
    return tuple(STRUCTURES)


def check_config(config: TrainConfig) -> TD3Config:
    """Raise ``ValueError`` (one sentence) for a bad config; return the engine's config
    (``config.td3``, which checks its own fields when it is made)."""
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}.")
    names = structures()
    if config.controller not in names:
        raise ValueError(
            f"unknown controller {config.controller!r}; choose from {', '.join(names)}."
        )
    if config.algorithm not in ALGORITHMS:
        raise ValueError(
            f"unknown algorithm {config.algorithm!r}; choose from {', '.join(ALGORITHMS)}."
        )
    if config.algorithm == "apg" and config.seeds != 1:
        raise ValueError("--algorithm apg trains one seed per run; leave --seeds at 1.")
    if config.algorithm == "apg" and config.resume:
        raise ValueError(
            "--algorithm apg does not resume (its run keeps the selected actor, not a "
            "checkpoint); start a new run, or --overwrite this one."
        )
    positive_int(config.seeds, "--seeds")
    check_seed(config.seed, "--seed")
    if config.seed + config.seeds - 1 > MAX_SEED:
        raise ValueError(
            f"--seed {config.seed} with --seeds {config.seeds} reaches seed "
            f"{config.seed + config.seeds - 1}; the last seed must be at most {MAX_SEED}."
        )
    check_seed(config.eval_seed, "--eval-seed")
    if config.batching not in BATCHING:
        raise ValueError(
            f"--batching must be one of {', '.join(BATCHING)}, got {config.batching!r}."
        )
    positive_int(config.validate_every, "--validate-every")
    positive_int(config.validation_references, "--validation-references")
    positive_int(config.eval_robots, "--eval-robots")
    for name in ("validation_duration", "eval_duration"):
        value = getattr(config, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} must be a positive number of seconds, got {value!r}.")
    if config.resume and config.overwrite:
        raise ValueError("--resume and --overwrite exclude each other; choose one.")
    for name in config.baselines if config.final_evaluation else ():
        if name not in REGISTRY:
            raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(REGISTRY)}.")
    return config.td3
