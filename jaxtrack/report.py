"""The results document (``evaluate.py --report``; docs/EVALUATION.md, "The results report").

One Markdown file from one sweep: the paper's headline claims, each with where the paper
states it, recomputed from our numbers by the paper's statistic (the ratio of mean RMSE);
the paper's Tables 4-6 with the paper's numbers beside ours
(:func:`jaxtrack.evaluation.markdown_tables`) and what their columns measure; the ratios,
the steady-state levels in millimetres and the improvement over SMC
(:func:`jaxtrack.comparison.ratio_tables`); the oracle plan and the certified floor as
reference levels (:mod:`jaxtrack.report_bounds`); and the figures with their captions.
Every number in it is computed here from the sweep or from the paper's tables in
:mod:`jaxtrack.evaluation`; none is typed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxtrack import comparison, evaluation, metrics
from jaxtrack.report_bounds import floor_table as bounds_floor_table

#: The paper's headline improvements over SMC, as (reference, metric, the paper's table,
#: its columns, where the paper states it): the percentages are computed from those tables
#: with the paper's formula, 100 (SMC - Hybrid) / SMC. Table 5 labels its row "Improvement
#: over Best Individual (%)", but its numbers are against SMC.
CLAIMS = (
    ("circle", "rmse", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS,
     "abstract; Table 4, row 'Improvement over SMC (%)'"),
    ("circle", "iae", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS,
     "abstract; Table 4, row 'Improvement over SMC (%)'"),
    ("circle", "effort", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS,
     "abstract; Table 4, row 'Improvement over SMC (%)'"),
    ("figure_eight", "rmse", evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS,
     "abstract; Table 5, row 'Improvement over Best Individual (%)', against SMC"),
    ("figure_eight", "iae", evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS,
     "abstract; Table 5, row 'Improvement over Best Individual (%)', against SMC"),
)  # fmt: skip
#: The paper's scenarios of Table 6 (section 5.4), whose degradation it reports.
TABLE6_SCENARIOS = ("force", "params", "noise", "combined")


def paper_claim(
    reference: str, metric: str, table: dict, columns: Sequence[str], against: str = "SMC"
) -> float:
    """The paper's improvement of its Hybrid over its ``against`` row (%) in ``metric``."""
    column = list(columns).index(metric)
    return comparison.improvement(table[against][column], table["Hybrid"][column])


def paper_degradation(row: str) -> float:
    """The paper's worst degradation (%) over Table 6's disturbed scenarios: for
    ``"Hybrid"`` the largest of its column "Performance Degradation %"; for another row
    (TD3, NNFZ, SMC, LQR+RL) computed from its RMSE by scenario the same way."""
    if row == "Hybrid":
        return max(evaluation.PAPER_TABLE6_HYBRID[s][1] for s in TABLE6_SCENARIOS)
    column = ("TD3", "NNFZ", "SMC", "LQR+RL").index(row)
    nominal = evaluation.PAPER_TABLE6["nominal"][column]
    return 100 * (max(evaluation.PAPER_TABLE6[s][column] for s in TABLE6_SCENARIOS) / nominal - 1)


def _improvement_text(entry: dict) -> str:
    """``+x.x % [lo, hi]``: the improvement ``100 (1 - r)`` of a ratio of means ``r``."""
    if not np.isfinite(entry["ratio"]):
        return "n/a"
    text = f"{100 * (1 - entry['ratio']):+.1f} %"
    if np.isfinite(entry["low"]):
        text += f" [{100 * (1 - entry['high']):+.1f}, {100 * (1 - entry['low']):+.1f}]"
    return text


def headroom_claims(
    floors: Sequence[dict], fixed: Sequence[str], variant: str, scenario: str
) -> list[str]:
    """Per certified floor row of (``variant``, ``scenario``): the best of the ``fixed``
    baselines by mean RMSE on the floor's robots, its ratio of mean RMSE to the mean floor
    (bootstrap CI) and the room it leaves any controller, ``1 - 1/r``."""
    out = []
    for f in floors:
        if not (f["certified"] and f["variant"] == variant and f["scenario"] == scenario):
            continue
        candidates = [c for c in fixed if c in f["rmse"]]
        best_name = comparison.best_baseline(f["rmse"], candidates)
        if best_name is None or best_name not in f["ratio"]:
            continue
        entry = f["ratio"][best_name]
        room = 100 * (1 - 1 / entry["ratio"])
        interval = (
            f" (95 % CI {100 * (1 - 1 / entry['low']):.1f}-{100 * (1 - 1 / entry['high']):.1f} %)"
            if np.isfinite(entry["low"])
            else ""
        )
        claimed = [
            paper_claim(r, m, t, c)
            for r, m, t, c, _ in CLAIMS
            if (r, m) == (f["reference"], "rmse")
        ]
        versus = f"; the paper claims {claimed[0]:.1f} % over SMC" if claimed else ""
        out.append(
            f"The best fixed-gain baseline on the {f['reference'].replace('_', '-')} ({variant}, "
            f"{scenario}; lowest mean RMSE on the floor's {f['robots']} robots), {best_name}, "
            f"has {comparison.interval_text(entry)} times the mean certified floor (ratio of "
            "mean RMSE, 95 % paired bootstrap CI): on these robots no controller can lower "
            f"the mean RMSE below it by more than {room:.1f} %{interval}{versus}."
        )
    return out


def claims(
    result: evaluation.SweepResult,
    paper_names: Mapping[str, str],
    floors: Sequence[dict] = (),
    pool: Sequence[str] | None = None,
    variant: str = "feasible",
) -> list[str]:
    """The paper's headline claims, one sentence each with where the paper states it and
    our numbers by the paper's statistic, the ratio of mean RMSE (nominal scenario of
    ``variant`` unless a claim is about scenarios; ``paper_names`` maps the sweep's
    controllers to the paper's rows, ``pool`` names the fixed-gain baselines, default all
    controllers). Improvements are ``100 (1 - r)`` with ``r`` the ratio of means and its
    95 % CI."""
    cells = comparison.cells_by_key(result)
    config = result.config
    hybrids = [c for c in config["controllers"] if paper_names.get(c) == "Hybrid"]
    out: list[str] = []
    if not hybrids or variant not in config["variants"]:
        return out
    scenario = "nominal" if "nominal" in config["scenarios"] else config["scenarios"][0]

    def values(c: str, reference: str, s: str = scenario, metric: str = "rmse") -> np.ndarray:
        return comparison.per_robot(cells[(c, reference, variant, s)], metric)

    def span(texts: dict[str, str]) -> str:
        if len(texts) == 1:
            return next(iter(texts.values()))
        return "; ".join(f"{h} {t}" for h, t in texts.items())

    where = f"({variant} variant, {scenario}; improvement [95 % CI] of the mean)"
    for reference, metric, table, columns, said in CLAIMS:
        if reference not in config["references"] or "smc" not in config["controllers"]:
            continue
        theirs = paper_claim(reference, metric, table, columns)
        ours = {
            h: comparison.ratio_of_means(
                values(h, reference, metric=metric), values("smc", reference, metric=metric)
            )
            for h in hybrids
        }
        holds = [e["ratio"] <= 1 - theirs / 100 for e in ours.values()]
        verdict = "holds" if all(holds) else ("partly holds" if any(holds) else "does not hold")
        what = "control effort" if metric == "effort" else metric.upper()
        texts = {h: _improvement_text(e) for h, e in ours.items()}
        out.append(
            f"The hybrid's {what} is {theirs:.1f} % below SMC's on the "
            f"{reference.replace('_', '-')} (paper: {said}): {verdict} here, "
            f"{span(texts)} {where}."
        )
    if "figure_eight" in config["references"]:
        individuals = [c for c in config["controllers"] if paper_names.get(c) != "Hybrid"]
        rmse = {c: values(c, "figure_eight") for c in individuals}
        best = comparison.best_baseline(rmse, individuals)
        if best is not None:
            t5, c5 = evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS
            r_paper = paper_claim("figure_eight", "rmse", t5, c5, "LQR+RL")
            i_paper = paper_claim("figure_eight", "iae", t5, c5, "LQR+RL")
            texts = {
                h: _improvement_text(
                    comparison.ratio_of_means(values(h, "figure_eight"), rmse[best])
                )
                for h in hybrids
            }
            out.append(
                "Table 5's row 'Improvement over Best Individual (%)' (19.2 % RMSE, 22.0 % "
                "IAE) is computed against SMC; against the paper's own best individual "
                f"controller, LQR+RL, its hybrid gains {r_paper:.1f} % in RMSE and "
                f"{i_paper:.1f} % in IAE. Here, against the best individual controller of the "
                f"figure-eight ({best}, lowest mean RMSE of the non-hybrid controllers), the "
                f"hybrid's RMSE improvement is {span(texts)} {where}."
            )
    cells_here = [(r, s) for r in config["references"] for s in config["scenarios"]]
    won = {h: 0 for h in hybrids}
    for r, s in cells_here:
        means = {c: float(np.nanmean(values(c, r, s))) for c in config["controllers"]}
        winner = min(means, key=means.get)
        if winner in won:
            won[winner] += 1
    out.append(
        "The hybrid has the lowest RMSE of all controllers under every disturbance (paper: "
        "section 6.3, Table 6, and section 6.4): the lowest mean RMSE in "
        f"{sum(won.values())} of {len(cells_here)} {variant} cells here"
        + (f", counting the {len(hybrids)} hybrid runs together." if len(hybrids) > 1 else ".")
    )
    disturbed = [s for s in TABLE6_SCENARIOS if s in config["scenarios"]]
    if "figure_eight" in config["references"] and "nominal" in config["scenarios"] and disturbed:
        worst = {}
        for c in config["controllers"]:
            if paper_names.get(c) not in ("Hybrid", "TD3"):
                continue
            entries = {
                s: comparison.ratio_of_means(
                    values(c, "figure_eight", s), values(c, "figure_eight", "nominal")
                )
                for s in disturbed
            }
            s_worst = max(entries, key=lambda s: entries[s]["ratio"])
            e = entries[s_worst]
            worst[c] = (
                f"{c} {100 * (e['ratio'] - 1):+.1f} % [{100 * (e['low'] - 1):+.1f}, "
                f"{100 * (e['high'] - 1):+.1f}] ({s_worst})"
            )
        if worst:
            out.append(
                "The hybrid's RMSE degrades by at most "
                f"{paper_degradation('Hybrid'):.1f} % under disturbances, TD3's by "
                f"{paper_degradation('TD3'):.1f} % (paper: Table 6, column 'Performance "
                "Degradation %', figure-eight; section 6.4 and section 7): the worst ratio of "
                "mean RMSE of a disturbed scenario over the nominal one on the same robots is, "
                "here, "
                + "; ".join(worst.values())
                + f" ({variant} figure-eight; "
                + ", ".join(disturbed)
                + ")."
            )
    fixed = list(config["controllers"]) if pool is None else list(pool)
    return out + headroom_claims(floors, fixed, variant, scenario)


def max_error_note(result: evaluation.SweepResult, pool: Sequence[str] | None = None) -> str:
    """Why Tables 4-5 here leave out the maximum position error: on the same robot, the
    fixed-gain controllers (``pool``, default every controller) reach almost the same
    largest error, set by the start offset and the plant's acceleration from rest;
    measured on the nominal cells as the spread of a robot's largest error over them."""
    config = result.config
    scenario = "nominal" if "nominal" in config["scenarios"] else config["scenarios"][0]
    names = list(config["controllers"]) if pool is None else list(pool)
    cells = comparison.cells_by_key(result)
    spread, largest, start = [], [], []
    for reference in config["references"]:
        for variant in config["variants"]:
            per_controller = np.stack(
                [
                    comparison.per_robot(
                        cells[(c, reference, variant, scenario)], "max_position_error"
                    )
                    for c in names
                ]
            )
            spread.append(np.nanmax(per_controller, 0) - np.nanmin(per_controller, 0))
            largest.append(np.nanmean(per_controller, 0))
            offsets, _ = evaluation.cell_draws(config["seed"], reference, variant, config["robots"])
            start.append(np.hypot(*np.asarray(offsets[:, :2], np.float64).T))
    spread, largest, start = (np.concatenate(v) for v in (spread, largest, start))
    return (
        "The paper's column 'Max Error (m)' is left out of Tables 4-5 here. Every robot "
        f"starts at rest, {1000 * np.mean(start):.0f} mm from the reference on average, and "
        "the reference moves on while the robot accelerates: the largest position error "
        f"(mean {1000 * np.nanmean(largest):.0f} mm) is reached there, and on the same robot "
        f"the {len(names)} controllers {', '.join(names)} reach it to within "
        f"{1000 * np.nanmedian(spread):.2f} mm of each other at the median robot "
        f"({1000 * np.nanpercentile(spread, 95):.2f} mm at the 95th percentile; {scenario} "
        "cells). It measures the draw of start offsets and the plant's acceleration limit, "
        "not a controller; the steady-state RMSE below measures the error after the "
        "transient."
    )


def steady_window_note(result: evaluation.SweepResult) -> str:
    """Whether the steady-state window (from the sweep's ``transient``) leaves robots still
    converging, measured on the noise cells (else the nominal ones): per controller, how
    many robot runs are not settled (position error for good below the threshold) by the
    window's start, and the mean position error at that start over its mean in the
    window."""
    config = result.config
    scenario = next(
        (s for s in ("noise", "nominal") if s in config["scenarios"]), config["scenarios"][0]
    )  # noise sets the steady-state error; nominal robots converge to numerical zero
    transient = float(config.get("transient", metrics.TRANSIENT))
    start = int(np.searchsorted(result.time, transient - 1e-9))
    if start >= len(result.time):
        return (
            f"The steady-state RMSE covers the last sample only: these {config['duration']:g} "
            f"s episodes end before the {transient:g} s transient."
        )
    parts = []
    for c in config["controllers"]:
        late = total = 0
        level = []
        for cell in result.cells:
            if (cell.controller, cell.scenario) != (c, scenario):
                continue
            settled = comparison.per_robot(cell, "settling_time")
            late += int(np.sum(~(settled <= transient)))  # never settled counts
            total += settled.size
            curve = np.asarray(cell.mean_position_error, np.float64)
            level.append(curve[start] / max(curve[start:].mean(), 1e-12))
        parts.append(f"{c} {late} of {total} ({max(level):.2f}x)")
    return (
        f"The steady-state RMSE is taken from {transient:g} s to the end (`--transient`). "
        f"Robot runs of the {scenario} cells not settled within "
        f"{100 * metrics.THRESHOLD:g} cm by {transient:g} s, per controller, and in "
        "parentheses the largest ratio over the references of the mean position error at "
        f"{transient:g} s to its mean from there on (near 1 or below: the window starts "
        "after the transient): " + "; ".join(parts) + "."
    )


#: What the control effort is, here and in the paper.
EFFORT_NOTE = (
    "Control effort is ours: the sum of v² + ω² times Ts over the episode, v the forward "
    "speed in m/s and ω the turn rate in rad/s (so m²/s plus rad²/s, added as numbers; "
    'docs/EVALUATION.md, "Metrics"). The paper gives no definition or unit for its '
    "'Control Effort' (21.4-52.1), so its numbers and ours cannot be compared, only the "
    "ratios between controllers within one table."
)


def results_markdown(
    result: evaluation.SweepResult,
    *,
    command: str,
    paper_names: Mapping[str, str],
    baseline: str = comparison.BEST,
    pool: Sequence[str] | None = None,
    floors: Sequence[dict] = (),
    scale: str = "",
    figures: Sequence[tuple[str, str]] = (),
    notes: Sequence[str] = (),
    wall_s: float | None = None,
) -> str:
    """The whole document: the command, the claims, the tables with what their columns
    mean (and ``notes`` on the trained rows), the ratios, the reference levels (the
    ``scale`` table of :func:`jaxtrack.report_bounds.scale_table` and the floor), and the
    ``figures`` as (path, caption)."""
    config = result.config
    lines = [
        "# Results",
        "",
        "Generated by this command (do not edit by hand; run it again):",
        "",
        "```bash",
        command,
        "```",
        "",
        f"{len(config['controllers'])} controllers x {len(config['references'])} references x "
        f"{len(config['variants'])} variants x {len(config['scenarios'])} scenarios, "
        f"{config['robots']} robots per cell, {config['duration']:g} s episodes"
        + (f"; {wall_s:.0f} s wall on the machine that wrote it." if wall_s is not None else ".")
        + f" Seed {config['seed']}. Every controller meets the same robots in a cell, and "
        "every scenario of a reference runs the same robots (start offsets, and each "
        "disturbance component's draws wherever a scenario has it), so the difference "
        "between two rows of a scenario table is the scenario's effect.",
        "",
        "## The paper's claims against our numbers",
        "",
    ]
    lines += [f"* {c}" for c in claims(result, paper_names, floors, pool)] or [
        "* (needs a hybrid run)"
    ]
    lines += ["", "## Tables 4-6", ""]
    lines += [max_error_note(result, pool), "", EFFORT_NOTE, "", steady_window_note(result), ""]
    lines += [f"* {n}" for n in notes]
    lines += ["", evaluation.markdown_tables(result, omit=("max_position_error",))]
    lines += ["## Ratios", "", comparison.READING, ""]
    lines.append(comparison.ratio_tables(result, baseline, pool))
    if scale or floors:
        lines += ["## Reference levels: the oracle plan and the certified floor", ""]
        lines += [scale, bounds_floor_table(floors, config["controllers"])]
    if figures:
        lines += ["## Figures", ""]
        for path, caption in figures:
            lines += [f"![{Path(path).stem}]({path})", "", f"*{caption}*", ""]
    return "\n".join(lines)
