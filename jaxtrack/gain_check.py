"""A check of the tuned gains on the evaluation cells (docs/TUNING.md): the controllers on
the evaluation's feasible cells with the evaluation's own cell draws
(:func:`jaxtrack.evaluation.cell_draws`), so the numbers are those of ``evaluate.py`` with
the same seed and robots, plus the count of robots that lose the reference (steady-state
RMSE above ``threshold``, docs/EVALUATION.md). ``python -m jaxtrack.tuning check``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from jaxtrack import disturbances as dist
from jaxtrack import metrics
from jaxtrack.checks import positive_int
from jaxtrack.controllers import registry
from jaxtrack.evaluation import cell_draws, reference_variant, validate_names
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import simulate

#: Steady-state RMSE above which a robot counts as having lost the reference (m).
LOST_THRESHOLD = 0.05


@dataclass
class CheckRow:
    """One controller on one feasible evaluation cell: per-robot arrays."""

    controller: str
    reference: str
    scenario: str
    rmse: np.ndarray
    steady: np.ndarray
    diverged: np.ndarray

    def lost(self, threshold: float = LOST_THRESHOLD) -> int:
        """Robots that diverged or whose steady-state RMSE exceeds ``threshold``."""
        return int(np.sum(self.diverged | ~(self.steady <= threshold)))


def check(
    controllers: Sequence[str] = ("kanayama", "smc", "lqr"),
    robots: int = 1024,
    duration: float = 60.0,
    seed: int = 0,
    scenarios: Sequence[str] = ("nominal", "noise"),
    references: Sequence[str] = ("circle", "figure_eight"),
    robot: RobotParams | None = None,
) -> list[CheckRow]:
    """The registry's default ``controllers`` on the feasible evaluation cells, with
    ``evaluation.sweep``'s keys and scenario handling (the same draws as ``evaluate.py
    --seed SEED --robots ROBOTS --scenarios SCENARIOS``)."""
    validate_names("controllers", controllers, tuple(registry.builders()))
    validate_names("scenarios", scenarios, dist.SCENARIOS)
    positive_int(robots, "robots")
    if not (math.isfinite(duration) and duration > metrics.TRANSIENT):
        raise ValueError(
            f"duration must be a number of seconds above the {metrics.TRANSIENT:g} s transient "
            f"that the steady-state RMSE leaves out, got {duration}."
        )
    robot = RobotParams() if robot is None else robot
    chosen = [dist.scenario(s) for s in scenarios]
    template = dist.union_flags(chosen)
    rows = []
    for name in controllers:
        controller = registry.builders()[name]()
        for rname in references:
            reference = reference_variant(rname, "feasible", robot)
            for sc in chosen:
                offsets, keys = cell_draws(seed, rname, "feasible", robots)
                rollout = simulate(
                    controller,
                    reference,
                    duration=duration,
                    plant="dynamic",
                    scenario=dist.as_superset(sc, template),
                    initial_offset=offsets,
                    robots=robots,
                    robot=robot,
                    robot_keys=keys,
                )
                s = metrics.summarize(rollout)
                rows.append(
                    CheckRow(
                        name,
                        rname,
                        sc.name,
                        np.asarray(s["rmse"]),
                        np.asarray(s["steady_rmse"]),
                        np.asarray(s["diverged"]),
                    )
                )
    return rows


def check_table(rows: list[CheckRow], threshold: float = LOST_THRESHOLD) -> str:
    """Per cell and controller: mean RMSE, mean and max steady-state RMSE, lost robots,
    and the ratio of the mean RMSE to the best other controller's in that cell."""
    lines = [
        "| reference | scenario | controller | RMSE (m) | steady RMSE (m) | max steady (m) "
        f"| lost (> {threshold * 1000:g} mm) | RMSE / best other |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cells: dict[tuple[str, str], list[CheckRow]] = {}
    for row in rows:
        cells.setdefault((row.reference, row.scenario), []).append(row)
    for (rname, scenario), group in cells.items():
        means = {r.controller: float(np.mean(r.rmse[~r.diverged])) for r in group}
        for r in group:
            others = [m for c, m in means.items() if c != r.controller]
            ratio = f"{means[r.controller] / min(others):.3f}" if others else "-"
            ok = ~r.diverged
            lines.append(
                f"| {rname} | {scenario} | {r.controller} | {means[r.controller]:.4f} "
                f"| {np.mean(r.steady[ok]):.4f} | {np.max(r.steady[ok]):.4f} "
                f"| {r.lost(threshold)} of {r.rmse.size} | {ratio} |"
            )
    return "\n".join(lines)


@dataclass
class CheckConfig:
    """The default gains on the feasible evaluation cells, with the evaluation's keys."""

    controllers: tuple[str, ...] = ("kanayama", "smc", "lqr")
    """Controllers to check (registry names)."""
    robots: int = 1024
    """Robots per cell."""
    duration: float = 60.0
    """Episode length in seconds (the evaluation's)."""
    seed: int = 0
    """The evaluation's root seed."""
    scenarios: tuple[str, ...] = ("nominal", "noise")
    """Disturbance scenarios."""
    threshold: float = LOST_THRESHOLD
    """Steady-state RMSE (m) above which a robot counts as lost."""


def split_names(values: Sequence[str]) -> list[str]:
    """Names given as ``a,b`` or as several values, as one list."""
    return [v for value in values for v in value.split(",") if v]


def run_check(config: CheckConfig) -> str:
    """Run the check of ``config`` and return its table (Markdown)."""
    if not (math.isfinite(config.threshold) and config.threshold > 0):
        raise ValueError(f"threshold must be a positive number of metres, got {config.threshold}.")
    rows = check(
        split_names(config.controllers),
        config.robots,
        config.duration,
        config.seed,
        split_names(config.scenarios),
    )
    return check_table(rows, config.threshold)
