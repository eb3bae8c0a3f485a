"""Training runs of the learned controllers (``train.py``) and run directories as controllers.

One run trains one policy structure (``hybrid``, ``td3`` or ``lqr-rl``, docs/HYBRID.md)
with the TD3 engine of :mod:`jaxtrack.rl` (or, ``--algorithm apg``, with analytic gradients
through the simulator, :mod:`jaxtrack.rl.apg`) on the tracking environment of
:mod:`jaxtrack.env`:

* :mod:`~jaxtrack.learned.config`: :class:`TrainConfig` and its checks;
* :mod:`~jaxtrack.learned.policy`: the environment and the policy controller of a config;
* :mod:`~jaxtrack.learned.store`: the run directory (checks, :func:`load_run`,
  :func:`load_controller`, :func:`export_model`);
* :mod:`~jaxtrack.learned.validation`: the validation RMSE during training;
* :mod:`~jaxtrack.learned.driver`: :func:`train` (``prepare`` then ``run_plan``);
* :mod:`~jaxtrack.learned.apg_driver`: the run of ``--algorithm apg``;
* :mod:`~jaxtrack.learned.lifecycle`: what both do around their trainer (the run
  directory's start, the zero action's validation, the final comparison and summary);
* :mod:`~jaxtrack.learned.notebook_run`: the run a notebook inspects (a small one if none).

A finished (or interrupted) run is a controller: ``load_controller(run_dir)`` returns it,
and ``evaluate.py --controllers runs/hybrid-seed0`` takes the directory like a name.
"""

from jaxtrack.learned.config import DEFAULT_TD3, TrainConfig, check_config
from jaxtrack.learned.driver import Plan, RunResult, prepare, run_plan, train
from jaxtrack.learned.policy import make_env, policy_builder, policy_from_params
from jaxtrack.learned.store import (
    ACTOR_FILE,
    BEST_FILE,
    CURVE_FILE,
    GROUP_FILE,
    RUN_FILE,
    SUMMARY_FILE,
    LoadedRun,
    export_model,
    load_controller,
    load_run,
    read_metrics,
    write_json_atomic,
)
from jaxtrack.learned.validation import VALIDATION_FIELDS, VALIDATION_SCENARIOS, make_validator

__all__ = [
    "ACTOR_FILE",
    "BEST_FILE",
    "CURVE_FILE",
    "DEFAULT_TD3",
    "GROUP_FILE",
    "RUN_FILE",
    "SUMMARY_FILE",
    "VALIDATION_FIELDS",
    "VALIDATION_SCENARIOS",
    "LoadedRun",
    "Plan",
    "RunResult",
    "TrainConfig",
    "check_config",
    "export_model",
    "load_controller",
    "load_run",
    "make_env",
    "make_validator",
    "policy_builder",
    "policy_from_params",
    "prepare",
    "read_metrics",
    "run_plan",
    "train",
    "write_json_atomic",
]
