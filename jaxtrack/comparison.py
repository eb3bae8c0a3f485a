"""Paired comparisons of a sweep's controllers (docs/EVALUATION.md, "Paired ratios").

Every controller of a sweep meets the same robots (initial offsets, disturbance draws) in
a cell, so the per-robot ratio ``RMSE_c(i) / RMSE_b(i)`` compares the two on equal terms
and its confidence interval is much narrower than that of the difference of two means. A
robot that diverged under either controller has no ratio; ``n`` says how many remained.

The paper reports improvements over SMC as ``100 (SMC - X) / SMC`` of the mean
(:func:`improvement`); Table 4's RMSE, 0.061 for SMC and 0.048 for the hybrid, gives its
21.3 %.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxtrack.metrics import METRICS, mean_ci, student_t_quantile
from jaxtrack.pose_filter import SUFFIX

#: ``--baseline`` value that compares each controller with the best OTHER controller of
#: every cell (lowest mean RMSE over the robots none of them lost).
BEST = "best"


def summary(values: np.ndarray) -> dict[str, float]:
    """``{"mean", "ci95", "n", "robots"}`` of the finite entries of ``values``."""
    mean, half, n = mean_ci(values)
    return {"mean": mean, "ci95": half, "n": n, "robots": int(np.size(values))}


def per_robot(cell: Any, metric: str = "rmse") -> np.ndarray:
    """A sweep cell's per-robot ``metric`` (default the RMSE; any name of
    ``jaxtrack.metrics.METRICS``) as float64, NaN where the robot diverged."""
    values = np.asarray(cell.per_robot[metric], np.float64)
    return np.where(np.asarray(cell.per_robot["diverged"]), np.nan, values)


def _paired(numerator: np.ndarray, denominator: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both as float64, refused unless they hold one value per robot each."""
    numerator = np.asarray(numerator, np.float64)
    denominator = np.asarray(denominator, np.float64)
    if numerator.shape != denominator.shape:
        raise ValueError(
            f"paired values must have one entry per robot each, got {numerator.shape} "
            f"and {denominator.shape}."
        )
    return numerator, denominator


def paired_ratio(numerator: np.ndarray, denominator: np.ndarray) -> dict[str, float]:
    """Mean and 95 % CI (Student t) of ``numerator[i] / denominator[i]`` over the robots
    where both are finite."""
    numerator, denominator = _paired(numerator, denominator)
    with np.errstate(divide="ignore", invalid="ignore"):
        return summary(numerator / denominator)


def ratio_of_means(
    numerator: np.ndarray, denominator: np.ndarray, level: float = 0.95
) -> dict[str, float]:
    """``mean(numerator) / mean(denominator)`` over the robots where both are finite (the
    paper's statistic: its improvements are ratios of mean RMSE), with a paired
    delta-method interval: the ratio's variance is ``var(numerator - R denominator) /
    (n mean(denominator)^2)``, so a robot's two values are compared on the same draw.

    Returns ``{"ratio", "low", "high", "n", "robots"}`` (``low`` and ``high`` NaN with
    fewer than two robots)."""
    numerator, denominator = _paired(numerator, denominator)
    both = np.isfinite(numerator) & np.isfinite(denominator)
    a, b = numerator[both], denominator[both]
    n = int(a.size)
    out = {"ratio": math.nan, "low": math.nan, "high": math.nan, "n": n}
    out["robots"] = int(numerator.size)
    if n == 0 or b.mean() <= 0:
        return out
    ratio = float(a.mean() / b.mean())
    out["ratio"] = ratio
    if n > 1:
        spread = float(np.std(a - ratio * b, ddof=1)) / (math.sqrt(n) * float(b.mean()))
        half = student_t_quantile(0.5 + level / 2, n - 1) * spread
        out["low"], out["high"] = ratio - half, ratio + half
    return out


#: Words of :func:`verdict`, by where a ratio's interval lies relative to 1; the last for a
#: cell without an interval (fewer than two robots kept by both controllers).
VERDICTS = ("better than", "no different from", "worse than", "not comparable with")
#: The same verdicts in one or two words, for table cells.
SHORT_VERDICTS = dict(
    zip(VERDICTS, ("better", "no different", "worse", "not comparable"), strict=True)
)


def verdict_of(entry: dict[str, float]) -> str:
    """One of :data:`VERDICTS` for a :func:`ratio_of_means` of an error (lower is better):
    better when the whole interval is below 1, worse when it is above, not comparable
    without an interval, else no different."""
    if not (math.isfinite(entry["low"]) and math.isfinite(entry["high"])):
        return VERDICTS[3]
    if entry["high"] < 1.0:
        return VERDICTS[0]
    if entry["low"] > 1.0:
        return VERDICTS[2]
    return VERDICTS[1]


def same_pipeline(a: str, b: str) -> bool:
    """Whether controllers ``a`` and ``b`` see the same measurements: both through the pose
    filter (``NAME+filter``, :mod:`jaxtrack.pose_filter`) or both raw. The best baseline of
    a controller is chosen among those of its own pipeline, so that a ratio says what the
    controller adds, not what the filter does."""
    return a.endswith(SUFFIX) == b.endswith(SUFFIX)


def best_baseline(values: dict[str, np.ndarray], candidates: Sequence[str]) -> str | None:
    """The candidate with the lowest mean of its finite ``values`` (the statistic of
    :func:`ratio_of_means`), or None when none has a finite mean."""
    means = {}
    for c in candidates:
        v = np.asarray(values[c], np.float64)
        v = v[np.isfinite(v)]
        if v.size:
            means[c] = float(v.mean())
    return min(means, key=means.get) if means else None


def verdict(name: str, cells: Sequence[tuple[str, str, dict[str, float]]]) -> str:
    """One sentence: how ``name`` compares with the best baseline of each cell.

    ``cells`` holds ``(cell label, best baseline, ratio_of_means entry)`` per cell; the
    sentence counts the cells where ``name`` is better, no different or worse (95 %
    interval of the ratio of mean RMSE below, across or above 1) and gives each ratio, with
    the robots left out because either controller lost them."""
    if not cells:
        return f"{name}: no cell to compare."
    words = [verdict_of(entry) for _, _, entry in cells]
    parts = []
    for label, against, entry in cells:
        lost = entry["robots"] - entry["n"]
        note = f" ({lost} of {entry['robots']} robots lost by either)" if lost else ""
        parts.append(f"{label} {interval_text(entry)} vs {against}{note}")
    n = len(cells)
    if len(set(words)) == 1:
        where = f"in all {n} cells" if n > 1 else "in its cell"
        lead = f"{words[0]} the best baseline {where}"
    else:
        tally = ", ".join(
            f"{SHORT_VERDICTS[w]} in {words.count(w)}" for w in VERDICTS if w in words
        )
        lead = f"mixed against the best baseline, {tally} of {n} cells"
    return (
        f"Verdict: {name} is {lead} (ratio of mean RMSE with its 95 % CI; below 1 means a "
        "lower error than the baseline): " + "; ".join(parts) + "."
    )


def sweep_verdict(result: Any, name: str, pool: Sequence[str]) -> str:
    """:func:`verdict` of controller ``name`` of a sweep against the best of ``pool`` (the
    registry controllers of the sweep with ``name``'s measurement pipeline, by lowest mean
    RMSE) in every cell."""
    cells = cells_by_key(result)
    out = []
    for reference in result.config["references"]:
        for variant in result.config["variants"]:
            for scenario in result.config["scenarios"]:
                key = (reference, variant, scenario)
                values = {c: per_robot(cells[(c, *key)]) for c in [name, *pool]}
                candidates = [c for c in pool if c != name and same_pipeline(c, name)]
                best = best_baseline(values, candidates)
                if best is not None:
                    label = (
                        f"{reference}/{scenario}"
                        if len(result.config["variants"]) == 1
                        else (f"{reference} {variant}/{scenario}")
                    )
                    out.append((label, best, ratio_of_means(values[name], values[best])))
    return verdict(name, out)


#: How to read the paired ratios; printed once above them.
READING = (
    "How to read the ratios: every controller of a cell meets the same robots (start "
    "offsets, disturbance draws), so a ratio compares them on equal terms: the "
    "controller's RMSE over the baseline's. Below 1 means a lower tracking error than the "
    "baseline; a 95 % CI that excludes 1 is a difference larger than the spread over "
    "robots. The tables give the mean of the per-robot ratios; the verdicts at the end "
    "give the ratio of the mean RMSE, the statistic of the paper's improvements."
)


def interval_text(entry: dict[str, float]) -> str:
    """``ratio [low, high]`` of a :func:`ratio_of_means` (``n/a`` without robots)."""
    if not math.isfinite(entry["ratio"]):
        return "n/a"
    if not math.isfinite(entry["low"]):
        return f"{entry['ratio']:.3f}"
    return f"{entry['ratio']:.3f} [{entry['low']:.3f}, {entry['high']:.3f}]"


def improvement(baseline: float, value: float) -> float:
    """The paper's improvement over a baseline, in percent: ``100 (baseline - value) /
    baseline`` (positive: ``value`` is lower, i.e. better for an error)."""
    if not (math.isfinite(baseline) and math.isfinite(value)) or baseline == 0:
        return math.nan
    return 100.0 * (baseline - value) / baseline


def check_baseline(baseline: str | None, controllers: list[str]) -> None:
    """``baseline`` must be one of ``controllers`` or :data:`BEST` (with two or more)."""
    if baseline is None:
        return
    if baseline == BEST:
        if len(controllers) < 2:
            raise ValueError("--baseline best needs at least two --controllers.")
        return
    if baseline not in controllers:
        raise ValueError(
            f"--baseline {baseline!r} is not one of the evaluated controllers "
            f"({', '.join(controllers)}); name one of them or 'best'."
        )


def cells_by_key(result: Any) -> dict[tuple[str, str, str, str], Any]:
    """A sweep's cells by (controller, reference, variant, scenario)."""
    return {(c.controller, c.reference, c.variant, c.scenario): c for c in result.cells}


def ratio_rows(
    result: Any, baseline: str, pool: Sequence[str] | None = None, metric: str = "rmse"
) -> list[dict[str, Any]]:
    """Per (reference, variant, scenario): each controller's paired ``metric`` ratio
    (default the RMSE) against ``baseline`` (a controller of the sweep) or, with
    :data:`BEST`, against the best other controller of ``pool`` (default: all of them) with
    the same measurement pipeline (:func:`same_pipeline`) in that cell by the mean of
    ``metric``, whose name is given per controller.
    ``evaluate.py`` pools the registry controllers only, so that trained runs are compared
    with the fixed-gain baselines, not with each other. Each row has the per-controller
    summaries of ``metric`` (``"values"``), the ratios and the baseline of each ratio."""
    controllers = list(result.config["controllers"])
    check_baseline(baseline, controllers)
    pool = controllers if pool is None else list(pool)
    cells = cells_by_key(result)
    rows = []
    for reference in result.config["references"]:
        for variant in result.config["variants"]:
            for scenario in result.config["scenarios"]:
                values = {
                    c: per_robot(cells[(c, reference, variant, scenario)], metric)
                    for c in controllers
                }
                means = {c: summary(values[c])["mean"] for c in controllers}
                ratios, against = {}, {}
                for c in controllers:
                    if baseline == BEST:
                        others = {
                            o: m
                            for o, m in means.items()
                            if o != c and o in pool and same_pipeline(o, c) and math.isfinite(m)
                        }
                        if not others:
                            continue
                        b = min(others, key=others.get)
                    elif c == baseline:
                        continue
                    else:
                        b = baseline
                    ratios[c] = paired_ratio(values[c], values[b])
                    against[c] = b
                rows.append(
                    {
                        "reference": reference,
                        "variant": variant,
                        "scenario": scenario,
                        "metric": metric,
                        "values": {c: summary(values[c]) for c in controllers},
                        "ratio": ratios,
                        "baseline": against,
                    }
                )
    return rows


def ratio_text(entry: dict[str, float]) -> str:
    """``mean [low, high]`` of a :func:`paired_ratio` (``n/a`` without robots)."""
    mean, half = entry["mean"], entry["ci95"]
    if not math.isfinite(mean):
        return "n/a"
    if not math.isfinite(half):
        return f"{mean:.3f}"
    return f"{mean:.3f} [{mean - half:.3f}, {mean + half:.3f}]"


#: Metrics of :func:`ratio_tables`: the RMSE and the steady-state RMSE (after the
#: transient, where measurement noise rather than the initial offset sets the error).
RATIO_METRICS = ("rmse", "steady_rmse")


def _ratio_block(rows: list[dict], shown: list[str], baseline: str, title: str) -> list[str]:
    lines = [title + "\n", "| Scenario | " + " | ".join(shown) + " |"]
    lines.append("|---" * (len(shown) + 1) + "|")
    for r in rows:
        texts = []
        for c in shown:
            if c not in r["ratio"]:
                texts.append("n/a")
                continue
            text = ratio_text(r["ratio"][c])
            texts.append(f"{text} vs {r['baseline'][c]}" if baseline == BEST else text)
        lines.append(f"| {r['scenario']} | " + " | ".join(texts) + " |")
    return [*lines, ""]


def ratio_tables(
    result: Any,
    baseline: str,
    pool: Sequence[str] | None = None,
    metrics: Sequence[str] = RATIO_METRICS,
) -> str:
    """Markdown: per (reference, variant) and metric of ``metrics``, the paired ratio (mean
    [95 % CI]) of each controller against ``baseline`` (``pool`` as in :func:`ratio_rows`)
    by scenario; and, when the sweep has ``smc``, the paper's improvement over SMC
    (percent, of the mean RMSE)."""
    by_metric = {
        m: ratio_rows(result, baseline, pool, m) for m in dict.fromkeys((*metrics, "rmse"))
    }
    controllers = list(result.config["controllers"])
    shown = [c for c in controllers if baseline == BEST or c != baseline]
    against = "the best other baseline of the cell" if baseline == BEST else baseline
    lines: list[str] = []
    for reference in result.config["references"]:
        for variant in result.config["variants"]:
            here = (reference, variant)
            for m in metrics:
                block = [r for r in by_metric[m] if (r["reference"], r["variant"]) == here]
                name = METRICS[m].split(" (")[0]
                title = (
                    f"### Paired {name} ratio against {against}, {reference}, {variant} "
                    "variant (mean [95 % CI] over robots)"
                )
                lines += _ratio_block(block, shown, baseline, title)
            if "smc" not in controllers:
                continue
            block = [r for r in by_metric["rmse"] if (r["reference"], r["variant"]) == here]
            others = [c for c in controllers if c != "smc"]
            lines.append(
                f"### Improvement over SMC (%), 100 (SMC - X) / SMC of the mean RMSE, "
                f"{reference}, {variant} variant\n"
            )
            lines.append("| Scenario | " + " | ".join(others) + " |")
            lines.append("|---" * (len(others) + 1) + "|")
            for r in block:
                smc = r["values"]["smc"]["mean"]
                values = [improvement(smc, r["values"][c]["mean"]) for c in others]
                lines.append(
                    f"| {r['scenario']} | "
                    + " | ".join("n/a" if not math.isfinite(v) else f"{v:+.1f}" for v in values)
                    + " |"
                )
            lines.append("")
    return "\n".join(lines)
