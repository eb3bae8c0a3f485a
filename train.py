"""Train a learned tracking controller (hybrid, td3 or lqr-rl) with TD3 on many robots.

    python train.py --num-envs 512
    python train.py --controller td3 --seed 1 --total-steps 500000 --out runs/td3-short
    python train.py --out runs/hybrid-seed0 --resume       # continue after an interruption
    python evaluate.py --controllers runs/hybrid-seed0 kanayama smc lqr nnfz hybrid-fixed

Writes the run directory (train_config.json, metrics.csv, checkpoints/, learning_curve.png,
summary.json; see jaxtrack/training.py) and prints the trained policy against the tuned
baselines with paired RMSE ratios.
"""

from __future__ import annotations

import dataclasses
import sys

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec, StructTypeInfo

from jaxtrack import distributed
from jaxtrack.rl import CorruptCheckpointError, TD3Config
from jaxtrack.rl import DamagedMetricsError
from jaxtrack.training import DEFAULT_TD3, TrainConfig, prepare, run_plan

#: Why train.py refuses a multi-process run (docs/RL.md, "Several devices").
MULTI_PROCESS_MISSING = (
    "its environments are split over this process's devices only, and its checkpoints, "
    "resume and progress read the whole training state (environments, replay buffer) "
    "from them"
)
#: TD3 fields that TrainConfig sets itself (--num-envs, --total-steps).
_OWN_FIELDS = ("num_envs", "total_steps")


class OptionError(Exception):
    """A bad --td3.* value (not a ValueError, so tyro lets it reach main)."""


def _registry() -> ConstructorRegistry:
    """--td3.* options for every TD3Config field except those TrainConfig sets."""
    registry = ConstructorRegistry()

    @registry.struct_rule
    def td3_rule(info: StructTypeInfo) -> StructConstructorSpec | None:
        if info.type is not TD3Config:
            return None
        from tyro.constructors._struct_spec_dataclass import dataclass_rule

        spec = dataclass_rule(info)
        fields = tuple(f for f in spec.fields if f.name not in _OWN_FIELDS)

        def instantiate(**kwargs: object) -> TD3Config:
            try:  # placeholders for the fields that TrainConfig replaces
                return dataclasses.replace(DEFAULT_TD3, **kwargs)
            except ValueError as error:
                raise OptionError(f"td3 option: {error}") from None

        return StructConstructorSpec(instantiate=instantiate, fields=fields)

    return registry


def main(argv: list[str] | None = None) -> int:
    try:
        distributed.single_process_only("train.py", MULTI_PROCESS_MISSING)
        config = tyro.cli(
            TrainConfig, args=argv, description=__doc__.split("\n\n")[0], registry=_registry()
        )
        plan = prepare(config)
    except (ValueError, OptionError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        run_plan(plan)
    # every checkpoint of the run is damaged, or metrics.csv lacks rows the checkpoint has
    except (CorruptCheckpointError, DamagedMetricsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
