"""Paired comparisons of a sweep's controllers (docs/EVALUATION.md, "Paired ratios").

Every controller of a sweep meets the same robots (initial offsets, disturbance draws) in
a cell, so a comparison of two controllers is paired robot by robot and its confidence
interval is much narrower than that of the difference of two unpaired means. The headline
statistic is the paper's: the ratio of mean RMSE (:func:`ratio_of_means`), and the best
baseline of a cell is the one with the lowest mean (:func:`best_baseline`), the same
statistic. A robot that diverged under either controller is left out; ``n`` says how many
remained. No ratio is formed of levels below :data:`NUMERICAL_ZERO`.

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


#: Mean levels (m) at or below which an error is numerical zero, not a controller's: a
#: converged robot's steady-state RMSE is float32 rounding of positions of a few metres,
#: 1e-7 to 1e-6 m. A ratio of two such levels is noise over noise, so no table forms one.
NUMERICAL_ZERO = 1e-4


def bootstrap_ratio_of_means(
    numerator: np.ndarray,
    denominator: np.ndarray,
    level: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """:func:`ratio_of_means` with a paired percentile-bootstrap interval: the robots are
    resampled with replacement ``resamples`` times (both values of a robot together, a
    NumPy generator seeded with ``seed``), and the interval holds the central ``level`` of
    the resampled ratios of means. Every resample is a ratio of means of the same robots,
    so where ``numerator >= denominator`` on every robot (a controller over its floor) no
    end falls below 1, as a Student-t interval on a few skewed robots can.

    Returns ``{"ratio", "low", "high", "n", "robots"}`` (``low`` and ``high`` NaN with
    fewer than two robots)."""
    out = ratio_of_means(numerator, denominator, level)
    numerator, denominator = _paired(numerator, denominator)
    both = np.isfinite(numerator) & np.isfinite(denominator)
    a, b = numerator[both], denominator[both]
    if not math.isfinite(out["ratio"]) or a.size < 2:
        return {**out, "low": math.nan, "high": math.nan}
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, a.size, size=(int(resamples), a.size))
    ratios = a[picks].mean(axis=1) / b[picks].mean(axis=1)
    low, high = np.quantile(ratios, [0.5 - level / 2, 0.5 + level / 2])
    return {**out, "low": float(low), "high": float(high)}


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
    "offsets, disturbance draws), so a ratio compares them on equal terms. Each ratio is "
    "the paper's statistic, the controller's mean RMSE over the baseline's mean RMSE, with "
    "a 95 % CI paired over robots (delta method), and the best baseline of a cell is the "
    "one with the lowest mean, the same statistic. Below 1 means a lower tracking error "
    "than the baseline; a CI that excludes 1 is a difference larger than the spread over "
    "robots. No ratio is formed where either mean is at most "
    f"{1000 * NUMERICAL_ZERO:g} mm (numerical zero, as a converged robot's steady state)."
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
    """Per (reference, variant, scenario): each controller's ratio of mean ``metric``
    (default the RMSE; :func:`ratio_of_means`, the paper's statistic) against ``baseline``
    (a controller of the sweep) or, with :data:`BEST`, against the other controller of
    ``pool`` (default: all of them) with the same measurement pipeline
    (:func:`same_pipeline`) and the lowest mean ``metric`` in that cell (the same
    statistic), whose name is given per controller. ``evaluate.py`` pools the registry
    controllers only, so that trained runs are compared with the fixed-gain baselines, not
    with each other. Each row has the per-controller summaries of ``metric``
    (``"values"``), the ratios, the mean per-robot ratio beside each (``"per_robot"``), the
    baseline of each ratio, and the controllers whose ratio is not formed because either
    mean is at most :data:`NUMERICAL_ZERO` (``"numerical_zero"``)."""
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
                ratios, per_robot_ratios, against, zero = {}, {}, {}, []
                for c in controllers:
                    if baseline == BEST:
                        others = [o for o in pool if o != c and o in values and same_pipeline(o, c)]
                        b = best_baseline(values, others)
                        if b is None:
                            continue
                    elif c == baseline:
                        continue
                    else:
                        b = baseline
                    against[c] = b
                    if not above_numerical_zero(values[c], values[b]):
                        zero.append(c)
                        continue
                    ratios[c] = ratio_of_means(values[c], values[b])
                    per_robot_ratios[c] = paired_ratio(values[c], values[b])
                rows.append(
                    {
                        "reference": reference,
                        "variant": variant,
                        "scenario": scenario,
                        "metric": metric,
                        "values": {c: summary(values[c]) for c in controllers},
                        "ratio": ratios,
                        "per_robot": per_robot_ratios,
                        "baseline": against,
                        "numerical_zero": zero,
                    }
                )
    return rows


def above_numerical_zero(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether both means over the robots that both kept exceed :data:`NUMERICAL_ZERO`."""
    both = np.isfinite(a) & np.isfinite(b)
    return bool(both.any()) and min(a[both].mean(), b[both].mean()) > NUMERICAL_ZERO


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
#: Metrics of :func:`ratio_tables` also given as levels in millimetres.
LEVEL_METRICS = ("steady_rmse",)


def _ratio_block(rows: list[dict], shown: list[str], baseline: str, title: str) -> list[str]:
    lines = [title + "\n", "| Scenario | " + " | ".join(shown) + " |"]
    lines.append("|---" * (len(shown) + 1) + "|")
    zero = f"n/a (< {1000 * NUMERICAL_ZERO:g} mm)"
    for r in rows:
        texts = []
        for c in shown:
            if c in r["numerical_zero"]:
                texts.append(zero)
                continue
            if c not in r["ratio"]:
                texts.append("n/a")
                continue
            text = interval_text(r["ratio"][c])
            texts.append(f"{text} vs {r['baseline'][c]}" if baseline == BEST else text)
        lines.append(f"| {r['scenario']} | " + " | ".join(texts) + " |")
    return [*lines, ""]


def _level_block(rows: list[dict], controllers: list[str], title: str) -> list[str]:
    lines = [title + "\n", "| Scenario | " + " | ".join(controllers) + " |"]
    lines.append("|---" * (len(controllers) + 1) + "|")
    for r in rows:
        texts = []
        for c in controllers:
            v = r["values"][c]
            if not math.isfinite(v["mean"]):
                texts.append("n/a")
            elif v["mean"] <= NUMERICAL_ZERO:
                texts.append(f"< {1000 * NUMERICAL_ZERO:g}")
            else:
                half = f" ± {1000 * v['ci95']:.2f}" if math.isfinite(v["ci95"]) else ""
                texts.append(f"{1000 * v['mean']:.2f}{half}")
        lines.append(f"| {r['scenario']} | " + " | ".join(texts) + " |")
    return [*lines, ""]


def ratio_tables(
    result: Any,
    baseline: str,
    pool: Sequence[str] | None = None,
    metrics: Sequence[str] = RATIO_METRICS,
) -> str:
    """Markdown: per (reference, variant) and metric of ``metrics``, the ratio of mean
    ``metric`` ([95 % CI], :func:`ratio_rows`) of each controller against ``baseline``
    (``pool`` as in :func:`ratio_rows`) by scenario, after the level in millimetres (mean
    ± 95 % CI) for the metrics of :data:`LEVEL_METRICS`; and, when the sweep has ``smc``,
    the paper's improvement over SMC (percent, of the mean RMSE)."""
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
                if m in LEVEL_METRICS:
                    title = (
                        f"### {name} (mm), {reference}, {variant} variant (mean ± 95 % CI "
                        f"over robots; levels at or below {1000 * NUMERICAL_ZERO:g} mm are "
                        "numerical zero)"
                    )
                    lines += _level_block(block, controllers, title)
                title = (
                    f"### Ratio of mean {name} against {against}, {reference}, {variant} "
                    "variant ([95 % CI], paired over robots)"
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
