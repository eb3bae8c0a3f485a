"""The figures of the results report (``evaluate.py --report``; docs/EVALUATION.md, "The
results report"), each written with a one-sentence caption computed from the sweep.

* :func:`ratio_figures`: per reference and variant, each controller's ratio of mean RMSE to
  the best other baseline of the cell by scenario, with its 95 % CI (:func:`ratio_figure`).
* :func:`gain_figures_with_captions`: the gains and fusion weights a hybrid chose along one
  rollout, in the nominal and noise cells of the first reference and in the feasible cell
  where its ratio to the best fixed baseline is highest (:func:`weakest_cell`), stress cells
  included.

Every writer returns ``[(path, caption), ...]``; no caption holds a typed number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from jaxtrack import comparison, evaluation, inspection
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.base import Controller
from jaxtrack.inspection_plots import gains_over_time
from jaxtrack.metrics import METRICS
from jaxtrack.robot import RobotParams

__all__ = [
    "CLIP",
    "fixed_pool",
    "gain_figures_with_captions",
    "ratio_figure",
    "ratio_plot",
    "ratio_figures",
    "weakest_cell",
]

#: A written figure and its caption.
Captioned = tuple[Path, str]
#: Ratios above this are drawn at the top edge of :func:`ratio_figure` (just above the
#: others' CIs) with their value written below, so that a far-off controller (a TD3 run,
#: several times its baseline's RMSE) leaves the ratios near 1 readable.
CLIP = 2.0
#: Scenarios of section 5.4 whose gains figure the report always draws (the others
#: duplicate them: params is nominal's robots on other plants, combined adds noise).
GAIN_SCENARIOS = ("nominal", "noise")


# --------------------------------------------------------------------------------------
# The ratios by scenario
# --------------------------------------------------------------------------------------


def _ratio(entry: Mapping[str, float]) -> float:
    """The ratio of means of a row's entry (:func:`jaxtrack.comparison.ratio_rows`)."""
    return float(entry["ratio"])


def _controllers(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every controller of ``rows`` in the order of their ``values``."""
    return list(dict.fromkeys(c for r in rows for c in r["values"]))


def ratio_plot(rows: Sequence[Mapping[str, Any]], title: str, clip: float = CLIP) -> Figure:
    """The figure of :func:`ratio_figure` (not written): one marker per controller and
    scenario with its 95 % CI as error bars (``ax.containers``, labelled by controller)."""
    if not rows:
        raise ValueError("ratio_plot needs at least one row.")
    controllers = _controllers(rows)
    fig, ax = plt.subplots(figsize=(9, 4.2), layout="constrained")
    width = 0.8 / len(controllers)
    clipped = []
    for i, c in enumerate(controllers):
        x0 = (i - (len(controllers) - 1) / 2) * width
        points = [(k + x0, r["ratio"][c]) for k, r in enumerate(rows) if _has_ratio(r, c)]
        _errorbars(ax, [(x, e) for x, e in points if _ratio(e) <= clip], f"C{i}", c)
        clipped += [(x, e, f"C{i}") for x, e in points if _ratio(e) > clip]
        for k, r in enumerate(rows):
            if c in r.get("numerical_zero", ()):
                ax.plot(k + x0, 1.0, "x", color=f"C{i}", ms=6)
    edge = _edge(rows, controllers, clip)
    stacked: dict[int, int] = {}  # per scenario, the clipped values written so far
    for x, e, color in clipped:
        below = stacked.get(round(x), 0)
        stacked[round(x)] = below + 1
        _clipped_marker(ax, x, e, color, edge, below)
    ax.axhline(1.0, color="k", ls="--", lw=1, label="1: the baseline's level")
    if any(r.get("numerical_zero") for r in rows):
        ax.plot([], [], "x", color="0.3", label="no ratio (both levels\nnumerical zero)")
    if clipped:
        ax.plot([], [], "^", color="0.3", label=f"above {clip:g}: value\n[95 % CI] written")
        ax.set_ylim(top=edge + 0.02 * (edge - 1.0))
    ax.set_xticks(range(len(rows)), [r["scenario"] for r in rows])
    ax.set_xlim(-0.5, len(rows) - 0.5)
    ax.set(xlabel="scenario", ylabel=f"ratio of mean {_metric_name(rows)} (-)", title=title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return fig


def _has_ratio(row: Mapping[str, Any], c: str) -> bool:
    return c in row["ratio"] and math.isfinite(_ratio(row["ratio"][c]))


def _metric_name(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows' metric as the tables name it, without its unit ("RMSE")."""
    return METRICS.get(rows[0]["metric"], rows[0]["metric"]).split(" (")[0]


def _errorbars(ax: Any, points: list, color: str, label: str) -> None:
    """One marker per ``(x, entry)`` at its ratio, error bars from ``low`` to ``high``
    (none where the entry has no interval)."""
    y = np.array([_ratio(e) for _, e in points], np.float64)
    low = np.array([e.get("low", math.nan) for _, e in points], np.float64)
    high = np.array([e.get("high", math.nan) for _, e in points], np.float64)
    yerr = np.nan_to_num(np.stack([y - low, high - y]), nan=0.0).reshape(2, -1)
    ax.errorbar([x for x, _ in points], y, yerr=yerr, fmt="o", ms=4, capsize=3, color=color,
                label=label)  # fmt: skip


def _edge(rows: Sequence[Mapping[str, Any]], controllers: list[str], clip: float) -> float:
    """Where the ratios above ``clip`` are drawn: above every CI at or below ``clip`` by a
    third of their span, so that those fill the panel."""
    values = [1.0]
    for r in rows:
        for c in controllers:
            if _has_ratio(r, c) and _ratio(r["ratio"][c]) <= clip:
                e = r["ratio"][c]
                values += [v for v in (_ratio(e), e.get("low"), e.get("high"))
                           if v is not None and math.isfinite(v)]  # fmt: skip
    top, bottom = max(values), min(values)
    return top + max(0.3 * (top - bottom), 0.02)


def _clipped_marker(
    ax: Any, x: float, entry: Mapping[str, float], color: str, edge: float, below: int = 0
):
    """A ratio above the clip: a triangle at ``edge``, its value and CI written below it,
    ``below`` text blocks lower where other clipped values of the scenario are written."""
    ax.plot(x, edge, "^", color=color, ms=7, clip_on=False)
    text = f"{_ratio(entry):.2f}"
    if math.isfinite(entry.get("low", math.nan)):
        text += f"\n[{entry['low']:.2f}, {entry['high']:.2f}]"
    ax.annotate(text, (x, edge), xytext=(0, -6 - 20 * below), textcoords="offset points",
                ha="center", va="top", fontsize=7, color=color)  # fmt: skip


def ratio_figure(
    rows: Sequence[Mapping[str, Any]], path: Path, title: str, clip: float = CLIP
) -> Captioned:
    """Write one PNG of the ratio rows of one reference and variant
    (:func:`jaxtrack.comparison.ratio_rows`): per scenario (x) each controller's ratio of
    mean metric to its baseline, with its 95 % CI as error bars, a line at 1, ratios above
    ``clip`` drawn as triangles at the top edge with their value and CI written, the
    controllers without a ratio (``numerical_zero``) as crosses at 1
    (:func:`ratio_plot`). Returns the path and its caption."""
    path = Path(path)
    fig = ratio_plot(rows, title, clip)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    controllers = _controllers(rows)
    clipped = any(_ratio(r["ratio"][c]) > clip for r in rows for c in controllers
                  if _has_ratio(r, c))  # fmt: skip
    return path, _ratio_caption(rows, controllers, _metric_name(rows), clip if clipped else None)


def _ratio_caption(rows, controllers: list[str], name: str, clip: float | None) -> str:
    """What to see in :func:`ratio_figure`: how to read it, and its highest ratio."""
    entries = [
        (_ratio(r["ratio"][c]), c, r["scenario"])
        for r in rows
        for c in controllers
        if _has_ratio(r, c)
    ]
    where = f"{rows[0]['reference']} ({rows[0]['variant']})"
    text = (
        f"Each controller's ratio of mean {name} to its baseline's on the same robots, "
        f"{where}, per scenario, with its 95 % CI: below the dashed line at 1 is a lower "
        "error than the baseline"
    )
    on_scale = entries if clip is None else [e for e in entries if e[0] <= clip]
    if clip is not None:
        above = sorted({c for ratio, c, _ in entries if ratio > clip})
        text += (
            f", ratios above {clip:g} ({', '.join(above)}) sit at the top edge with their value "
            "written"
        )
    if on_scale:
        ratio, c, scenario = max(on_scale)
        text += f"; the highest on the scale is {c}'s in {scenario}, {ratio:.2f}"
    return text + "."


def ratio_figures(
    rows: Sequence[Mapping[str, Any]], directory: Path, clip: float = CLIP
) -> list[Captioned]:
    """:func:`ratio_figure` per (reference, variant) of ``rows``, into ``directory`` as
    ``ratios_<metric>_<reference>_<variant>.png``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, str, str], list] = {}
    for r in rows:
        groups.setdefault((r["metric"], r["reference"], r["variant"]), []).append(r)
    written = []
    for (metric, reference, variant), block in groups.items():
        name = METRICS.get(metric, metric).split(" (")[0]
        baselines = {b for r in block for b in r["baseline"].values()}
        against = next(iter(baselines)) if len(baselines) == 1 else "the best other baseline"
        title = f"{reference} ({variant}): ratio of mean {name} against {against}"
        target = directory / f"ratios_{metric}_{reference}_{variant}.png"
        written.append(ratio_figure(block, target, title, clip))
    return written


# --------------------------------------------------------------------------------------
# The hybrid's gains, where it is weakest
# --------------------------------------------------------------------------------------


def fixed_pool(result: evaluation.SweepResult, exclude: str) -> list[str]:
    """The sweep's fixed-gain baselines: its registry controllers other than ``exclude``."""
    return [c for c in result.config["controllers"] if c in REGISTRY and c != exclude]


def weakest_cell(
    rows: Sequence[Mapping[str, Any]], controller: str, variant: str = "feasible"
) -> tuple[str, str] | None:
    """The ``(reference, scenario)`` of ``variant`` where ``controller``'s ratio in ``rows``
    (:func:`jaxtrack.comparison.ratio_rows`) is highest; ``None`` where it has none."""
    ratios = {
        (r["reference"], r["scenario"]): _ratio(r["ratio"][controller])
        for r in rows
        if r["variant"] == variant and controller in r["ratio"]
    }
    ratios = {k: v for k, v in ratios.items() if math.isfinite(v)}
    return max(ratios, key=ratios.get) if ratios else None


def _robot_zero(result: evaluation.SweepResult, reference: str, variant: str):
    """The key and start offset ``(1, 3)`` of the sweep's first robot of (reference,
    variant), the same in every scenario."""
    seed, robots = result.config["seed"], result.config["robots"]
    offsets, _ = evaluation.cell_draws(seed, reference, variant, robots)
    return evaluation.cell_key(seed, reference, variant), offsets[:1]


def _gains_caption(tr: inspection.Trace, name: str, where: str, why: str) -> str:
    """What to see in one gains figure: the cell, why it is drawn, the mean weights."""
    w = inspection.weight_summary(tr)["mean"]
    shaded = "grey: position error above 0.1 m"
    if bool(np.any(np.asarray(tr.force[0]) > 0)):
        shaded += ", red: force impulses"
    return (
        f"The gains and fusion weights {name} chose along the sweep's first robot of "
        f"{where}{why}; its mean fusion weights were TD3 {w['td3']:.2f}, NNFZ "
        f"{w['nnfz']:.2f}, SMC {w['smc']:.2f} ({shaded})."
    )


def gain_figures_with_captions(
    controller: Controller,
    name: str,
    result: evaluation.SweepResult,
    directory: Path,
    rows: Sequence[Mapping[str, Any]] | None = None,
    pool: Sequence[str] | None = None,
    robot: RobotParams | None = None,
) -> list[Captioned]:
    """PNGs of the gains and fusion weights the hybrid ``controller`` (the sweep's
    controller ``name``) chose over one rollout (:func:`jaxtrack.inspection.trace`, the
    sweep's first robot of the cell, :func:`jaxtrack.inspection_plots.gains_over_time`):
    in the nominal and noise cells of the sweep's first reference (feasible), and in the
    feasible cell where its ratio of mean RMSE to the best fixed baseline is highest
    (:func:`weakest_cell` of ``rows``, default ``ratio_rows(result, "best", pool)`` with
    ``pool`` default :func:`fixed_pool`), a stress cell included. Returns
    ``[(path, caption), ...]``, written as ``hybrid_gains_<reference>_<scenario>.png``."""
    config = result.config
    if "feasible" not in config["variants"]:
        return []
    robot = RobotParams() if robot is None else robot
    pool = fixed_pool(result, name) if pool is None else list(pool)
    if rows is None:
        rows = comparison.ratio_rows(result, comparison.BEST, pool) if pool else []
    cells = [(config["references"][0], s) for s in GAIN_SCENARIOS if s in config["scenarios"]]
    weakest = weakest_cell(rows, name)
    if weakest is not None and weakest not in cells:
        cells.append(weakest)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for reference, scenario in cells:
        tr = _trace_robot_zero(controller, result, reference, scenario, robot)
        target = directory / f"hybrid_gains_{reference}_{scenario}.png"
        _save_gains(tr, target, f"{name}: gains and fusion weights, {reference} (feasible), "
                    f"{scenario}")  # fmt: skip
        why = ""
        if (reference, scenario) == weakest:
            why = _weakest_clause(_row(rows, reference, "feasible", scenario), name)
        where = f"the {reference} (feasible, {scenario}) cell"
        written.append((target, _gains_caption(tr, name, where, why)))
    return written


def _trace_robot_zero(
    controller: Controller,
    result: evaluation.SweepResult,
    reference: str,
    scenario: str,
    robot: RobotParams,
) -> inspection.Trace:
    """The :class:`jaxtrack.inspection.Trace` of the sweep's first robot of the feasible
    cell (its key and start offset; under a stress cell, its true plant)."""
    key, offset = _robot_zero(result, reference, "feasible")
    path = evaluation.reference_variant(reference, "feasible", robot)
    duration = float(result.config["duration"])
    return inspection.trace(controller, path, scenario, duration, robots=1, key=key,
                            initial_offset=offset, robot=robot)  # fmt: skip


def _save_gains(tr: inspection.Trace, target: Path, title: str) -> None:
    """Write :func:`jaxtrack.inspection_plots.gains_over_time` of ``tr`` under ``title``."""
    fig = gains_over_time(tr)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(target, dpi=90, bbox_inches="tight")
    plt.close(fig)


def _row(rows: Sequence[Mapping[str, Any]], *cell: str) -> Mapping[str, Any]:
    """The row of ``rows`` of one ``(reference, variant, scenario)`` cell."""
    return next(r for r in rows if (r["reference"], r["variant"], r["scenario"]) == cell)


def _weakest_clause(row: Mapping[str, Any], name: str) -> str:
    """The caption's clause of the weakest cell: the ratio, its CI and its baseline."""
    e = row["ratio"][name]
    ci = f" [{e['low']:.2f}, {e['high']:.2f}]" if math.isfinite(e.get("low", math.nan)) else ""
    return (
        f", where its ratio of mean RMSE to the best fixed baseline ({row['baseline'][name]}) "
        f"is {_ratio(e):.2f}{ci}, the highest of the feasible cells"
    )
