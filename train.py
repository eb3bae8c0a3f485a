"""Train a learned tracking controller (hybrid, td3 or lqr-rl) with TD3 on many robots.

    python train.py --num-envs 512
    python train.py --controller td3 --seed 1 --total-steps 500000 --out runs/td3-short
    python train.py --algorithm apg --num-envs 128 --apg.max-seconds 180   # analytic gradients
    python train.py --out runs/hybrid-seed0 --resume       # continue after an interruption
    python evaluate.py --controllers runs/hybrid-seed0 kanayama smc lqr nnfz hybrid-fixed

Writes the run directory (train_config.json, metrics.csv, checkpoints/, learning_curve.png,
summary.json; see jaxtrack/learned/store.py) and prints the trained policy against the tuned
baselines with paired RMSE ratios.
"""

from __future__ import annotations

import sys

import tyro

from jaxtrack import compile_cache, distributed
from jaxtrack.learned import TrainConfig, prepare, run_plan
from jaxtrack.rl import CorruptCheckpointError, DamagedMetricsError

#: Why train.py refuses a multi-process run (docs/RL.md, "Several devices").
MULTI_PROCESS_MISSING = (
    "its environments are split over this process's devices only, and its checkpoints, "
    "resume and progress read the whole training state (environments, replay buffer) "
    "from them"
)


def main(argv: list[str] | None = None) -> int:
    """Parse the options, check everything, train; 2 (and one sentence) on bad input. A
    value that a config refuses when it is made (``--num-envs 0``, ``--td3.batch-size 0``)
    is reported by tyro in its own box, with the same sentence."""
    try:
        distributed.single_process_only("train.py", MULTI_PROCESS_MISSING)
        try:
            config = tyro.cli(TrainConfig, args=argv, description=__doc__.split("\n\n")[0])
        except SystemExit as done:  # --help (0), or tyro's box on stderr (2)
            return int(done.code or 0)
        compile_cache.enable()
        plan = prepare(config)
    except (ValueError, OSError) as error:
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
