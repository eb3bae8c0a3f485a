"""train.py's final comparison: a trained controller against the tuned baselines, paired,
in the cells of :data:`COMPARISON_REFERENCES` x :func:`comparison_scenarios` (the feasible
variant, evaluate.py's draws), and its table and one-sentence verdict (docs/EVALUATION.md,
"Paired ratios")."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from jaxtrack.comparison import (
    SHORT_VERDICTS,
    best_baseline,
    interval_text,
    paired_ratio,
    per_robot,
    ratio_of_means,
    ratio_text,
    summary,
    verdict,
    verdict_of,
)
from jaxtrack.controllers import REGISTRY
from jaxtrack.evaluation import sweep
from jaxtrack.robot import RobotParams

#: Cells of the final comparison: (reference, scenario), feasible variant (evaluate.py).
COMPARISON_REFERENCES = ("circle", "figure_eight")
COMPARISON_SCENARIOS = ("nominal", "noise")
#: The stress cells a run trained on randomised plants is compared in as well (its ranges
#: cover them; docs/HYBRID.md, "Plant randomisation").
COMPARISON_STRESS = ("lag", "latency-5", "heavy")


def comparison_scenarios(randomised_plants: bool) -> tuple[str, ...]:
    """The final comparison's scenarios: nominal and noise, and the stress cells for a run
    trained on randomised plants."""
    return COMPARISON_SCENARIOS + (COMPARISON_STRESS if randomised_plants else ())


def compare(
    trained: Any,
    baselines: Sequence[str],
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    name: str = "trained",
    scenarios: Sequence[str] = COMPARISON_SCENARIOS,
) -> list[dict]:
    """Per cell: RMSE of ``trained`` and of each baseline, and the paired per-robot ratio
    RMSE(trained) / RMSE(baseline) (mean and 95 % CI over robots), on the feasible
    circle and figure-eight in ``scenarios`` (nominal and noise), with evaluate.py's
    draws."""
    return compare_all({name: trained}, baselines, robots, duration, seed, None, scenarios)[name]


def compare_all(
    trained: dict[str, Any],
    baselines: Sequence[str],
    robots: int = 256,
    duration: float = 60.0,
    seed: int = 0,
    robot: RobotParams | None = None,
    scenarios: Sequence[str] = COMPARISON_SCENARIOS,
) -> dict[str, list[dict]]:
    """:func:`compare` for several trained controllers (name -> controller) in one sweep:
    the baselines are simulated once, on the same draws as every trained one, on ``robot``
    (default Table 1's), in ``scenarios``."""
    clash = sorted(set(trained) & set(baselines))
    if clash:
        raise ValueError(f"trained controllers may not be named like a baseline: {clash}.")
    controllers = {**trained, **{b: REGISTRY[b]() for b in baselines}}
    result = sweep(
        controllers,
        references=COMPARISON_REFERENCES,
        variants=("feasible",),
        scenarios=tuple(scenarios),
        robots=robots,
        duration=duration,
        seed=seed,
        robot=robot,
    )

    cells = {(c.controller, c.reference, c.scenario): c for c in result.cells}
    out: dict[str, list[dict]] = {}
    for name in trained:
        rows = out.setdefault(name, [])
        for reference in COMPARISON_REFERENCES:
            for scenario in scenarios:
                ours = per_robot(cells[(name, reference, scenario)])
                row: dict[str, Any] = {
                    "reference": reference,
                    "scenario": scenario,
                    "rmse": {name: summary(ours)},
                    "ratio": {},
                }
                theirs = {b: per_robot(cells[(b, reference, scenario)]) for b in baselines}
                row["ratio_of_means"] = {}
                for b in baselines:
                    row["rmse"][b] = summary(theirs[b])
                    row["ratio"][b] = paired_ratio(ours, theirs[b])
                    row["ratio_of_means"][b] = ratio_of_means(ours, theirs[b])
                # the lowest mean RMSE: the statistic of the verdict's ratio of means
                row["best_baseline"] = best_baseline(theirs, baselines)
                rows.append(row)
    return out


def run_verdict(rows: list[dict], name: str) -> str:
    """One sentence: ``name`` against the best baseline of each cell of :func:`compare`'s
    rows, by the ratio of mean RMSE and its 95 % CI (:func:`jaxtrack.verdict`)."""

    cells = [
        (
            f"{r['reference']}/{r['scenario']}",
            r["best_baseline"],
            r["ratio_of_means"][r["best_baseline"]],
        )
        for r in rows
        if r.get("best_baseline") is not None
    ]
    return verdict(name, cells)


def run_table(rows: list[dict], name: str) -> str:
    """The comparison as Markdown, one row per cell: the RMSE (mm) of ``name`` and of the
    best baseline of the cell (lowest mean RMSE), their ratio of mean RMSE with its 95 % CI
    (the verdict's statistic) and, beside it, the mean per-robot ratio. Every baseline's
    numbers are in ``summary.json``."""

    if not rows:
        return ""
    head = [
        "cell",
        f"{name} RMSE (mm)",
        "best baseline RMSE (mm)",
        "ratio of mean RMSE [95 % CI]",
        "mean per-robot ratio [95 % CI]",
        "verdict",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]

    def mm(e: dict) -> str:
        return "n/a" if not math.isfinite(e["mean"]) else f"{1000 * e['mean']:.2f}"

    for r in rows:
        best = r.get("best_baseline")
        cells = [f"{r['reference']} / {r['scenario']}", mm(r["rmse"][name])]
        if best is None:
            cells += ["n/a"] * 4
        else:
            entry = r["ratio_of_means"][best]
            cells += [
                f"{mm(r['rmse'][best])} ({best})",
                interval_text(entry),
                ratio_text(r["ratio"][best]),
                SHORT_VERDICTS[verdict_of(entry)],
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
