"""The validation RMSE of a run: its policy on fixed training-distribution references.

The references are draws of :func:`jaxtrack.references.training_reference` from a fixed
key (never the evaluation circle or figure-eight), the same for every seed, so runs of
different seeds are validated on the same references, offsets and noise. A run trained
on randomised plants (``EnvConfig.plant``) is validated on plants drawn from the same
ranges (its training distribution; the stress cells' exact values are not in the ranges
a run should use, docs/HYBRID.md, "Plant randomisation").
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from jaxtrack import disturbances as dist
from jaxtrack import metrics
from jaxtrack.learned.config import TrainConfig
from jaxtrack.learned.policy import policy_builder
from jaxtrack.references import training_reference
from jaxtrack.rollout import random_offsets, simulate

#: Columns added to the engine's metrics.csv: mean and per-scenario validation RMSE (m).
VALIDATION_FIELDS = ("val_rmse", "val_rmse_nominal", "val_rmse_noise")
#: Scenarios of the validation rollouts (each on every validation reference).
VALIDATION_SCENARIOS = ("nominal", "noise")
#: Root of the validation draws: fixed, independent of the training seed (the text is part
#: of the draws: another one validates on other references).
VALIDATION_KEY_TAG = "jaxtrack.training/validation"


def validation_set(count: int, robot: Any = None) -> tuple[Any, jax.Array, jax.Array]:
    """``count`` fixed training references (batched), offsets and robot keys."""
    root = jax.random.fold_in(jax.random.key(0), zlib.crc32(VALIDATION_KEY_TAG.encode()))
    k_ref, k_off, k_rob = jax.random.split(root, 3)
    refs = jax.vmap(lambda k: training_reference(k, robot))(jax.random.split(k_ref, count))
    return refs, random_offsets(k_off, count), jax.random.split(k_rob, count)


def make_validator(config: TrainConfig) -> Callable[[Any], dict[str, float]]:
    """``validate(actor_params) -> {val_rmse, val_rmse_<scenario>}`` (m), mean over the
    fixed validation references, on the dynamic plant."""
    build = policy_builder(config)
    refs, offsets, keys = validation_set(config.validation_references, config.env.robot_params())
    ranges = None if config.env.plant.is_identity else config.env.plant
    chosen = [dist.scenario(s).replace(plant_ranges=ranges) for s in VALIDATION_SCENARIOS]
    template = dist.union_flags(chosen)
    n = config.validation_references

    def validate(actor_params: Any) -> dict[str, float]:
        controller = build(actor_params)
        out: dict[str, float] = {}
        for sc in chosen:
            rollout = simulate(
                controller,
                refs,
                duration=config.validation_duration,
                plant="dynamic",
                scenario=dist.as_superset(sc, template),
                initial_offset=offsets,
                robots=n,
                robot=config.env.robot_params(),
                batched_reference=True,
                robot_keys=keys,
            )
            per_robot = metrics.summarize(rollout)
            rmse = np.asarray(per_robot["rmse"], np.float64)
            # a diverged robot counts as a failure, never as a good score
            rmse = np.where(np.asarray(per_robot["diverged"]), np.inf, rmse)
            out[f"val_rmse_{sc.name}"] = float(np.mean(rmse))
        out["val_rmse"] = float(np.mean([out[f"val_rmse_{s}"] for s in VALIDATION_SCENARIOS]))
        return out

    return validate
