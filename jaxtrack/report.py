"""The results document (``evaluate.py --report``; docs/EVALUATION.md, "The results report").

One Markdown file from one sweep: the paper's Tables 4-6 with the paper's numbers beside
ours (:func:`jaxtrack.evaluation.markdown_tables`), the paired ratios and the improvement
over SMC (:func:`jaxtrack.comparison.ratio_tables`), the certified RMSE floor
(:mod:`jaxtrack.floor`) on the first robots of every cell with each controller's paired
ratio to it, the paper's headline claims recomputed from our numbers, and the figures.
Every number in it is computed here from the sweep or from the paper's tables in
:mod:`jaxtrack.evaluation`; none is typed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxtrack import comparison, evaluation, floor, inspection
from jaxtrack.inspection_plots import gains_over_time
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import initial_pose

#: The paper's headline improvements over SMC (abstract, Tables 4-5), as (reference, metric,
#: the paper's table): the percentages are computed from those tables with the paper's
#: formula, 100 (SMC - Hybrid) / SMC.
CLAIMS = (
    ("circle", "rmse", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS, "Table 4"),
    ("circle", "iae", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS, "Table 4"),
    ("circle", "effort", evaluation.PAPER_TABLE4, evaluation.TABLE4_COLUMNS, "Table 4"),
    ("figure_eight", "rmse", evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS, "Table 5"),
    ("figure_eight", "iae", evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS, "Table 5"),
)


@dataclass
class FloorCell:
    """The certified floor of the first ``robots`` robots of one (reference, variant,
    scenario) cell: their start positions (m), the floor per robot (m), the relative
    duality gaps, and whether it holds."""

    reference: str
    variant: str
    scenario: str
    starts: np.ndarray
    rmse_floor: np.ndarray
    gap_rel: np.ndarray
    certified: bool
    reason: str


def paper_claim(reference: str, metric: str, table: dict, columns: Sequence[str]) -> float:
    """The paper's improvement of its Hybrid over its SMC (%) in ``metric``."""
    column = list(columns).index(metric)
    return comparison.improvement(table["SMC"][column], table["Hybrid"][column])


def floor_cells(
    result: evaluation.SweepResult,
    robots: int,
    robot: RobotParams | None = None,
    iterations: int = floor.ITERATIONS,
) -> list[FloorCell]:
    """The floor for the first ``robots`` robots (the sweep's own draws) of every cell.

    The robots start where the sweep's robots start (:func:`jaxtrack.evaluation.cell_draws`
    with the sweep's robot count, sliced), so robot ``i``'s floor bounds robot ``i``'s RMSE
    under every controller. The cells of one reference path whose scenarios have the same
    distance budget (nominal, noise, latency and lag) are solved in one call, the robots
    they share (a stress cell has the nominal cell's) once."""
    robot = RobotParams() if robot is None else robot
    config = result.config
    count = min(int(robots), int(config["robots"]))
    steps = int(round(config["duration"] / robot.ts))
    cells = []  # (reference, variant, scenario, starts, budget)
    paths = {}
    for reference in config["references"]:
        for variant in config["variants"]:
            path = paths[reference, variant] = evaluation.reference_variant(
                reference, variant, robot
            )
            for scenario in config["scenarios"]:
                offsets, _ = evaluation.cell_draws(
                    config["seed"], reference, variant, scenario, config["robots"]
                )
                starts = jax.vmap(lambda o, p=path: initial_pose(p, o)[:2])(offsets[:count])
                budget = np.asarray(floor.distance_budget(robot, steps, scenario))
                cells.append((reference, variant, scenario, np.asarray(starts), budget))
    groups: dict[tuple, dict[bytes, list[int]]] = {}  # one solve per path and budget
    for i, (reference, variant, _, starts, budget) in enumerate(cells):
        same_robots = groups.setdefault((reference, variant, budget.tobytes()), {})
        same_robots.setdefault(starts.tobytes(), []).append(i)  # stress cells: nominal's
    solved: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # cell: (floor, gap) per robot
    for (reference, variant, _), same_robots in groups.items():
        members = list(same_robots.values())
        fr = floor.certified_floor(
            paths[reference, variant],
            np.concatenate([cells[m[0]][3] for m in members]),
            robot,
            config["duration"],
            cells[members[0][0]][2],
            iterations,
        )
        for j, m in enumerate(members):
            part = slice(j * count, (j + 1) * count)
            for i in m:
                solved[i] = (np.asarray(fr.rmse_floor[part]), np.asarray(fr.gap_rel[part]))
    out = []
    for i, (reference, variant, scenario, starts, _) in enumerate(cells):
        reason = floor.uncertified_reason(robot, steps, scenario)  # per scenario
        out.append(
            FloorCell(
                reference,
                variant,
                scenario,
                starts,
                np.asarray(solved[i][0], np.float64),
                np.asarray(solved[i][1], np.float64),
                not reason,
                reason,
            )
        )
    return out


def floor_rows(result: evaluation.SweepResult, cells: Sequence[FloorCell]) -> list[dict]:
    """Per floor cell: the mean floor, the largest gap, and per controller its paired
    RMSE / floor ratio over the floor's robots and how many robots beat the floor (a
    certified floor is beaten by none)."""
    by_cell = comparison.cells_by_key(result)
    rows = []
    for fc in cells:
        n = fc.rmse_floor.size
        row: dict[str, Any] = {
            "reference": fc.reference,
            "variant": fc.variant,
            "scenario": fc.scenario,
            "robots": n,
            "certified": fc.certified,
            "reason": fc.reason,
            "floor": comparison.summary(fc.rmse_floor),
            "gap_rel_max": float(np.max(fc.gap_rel)),
            "ratio": {},
            "below_floor": {},
        }
        for c in result.config["controllers"]:
            rmse = comparison.per_robot(by_cell[(c, fc.reference, fc.variant, fc.scenario)])[:n]
            row["ratio"][c] = comparison.paired_ratio(rmse, fc.rmse_floor)
            row["below_floor"][c] = int(np.sum(rmse < fc.rmse_floor))
        rows.append(row)
    return rows


def floor_table(rows: Sequence[dict], controllers: Sequence[str]) -> str:
    """Markdown: per cell the mean floor, the largest duality gap, and each controller's
    paired RMSE / floor ratio (mean [95 % CI]) with the robots below the floor."""
    if not rows:
        return ""
    n = rows[0]["robots"]
    lines = [
        f"### Certified RMSE floor (first {n} robots of each cell): RMSE / floor, mean "
        "[95 % CI], robots below the floor in parentheses\n",
        "| Reference | Variant | Scenario | floor (mm) | largest gap | "
        + " | ".join(controllers)
        + " |",
        "|---" * (len(controllers) + 5) + "|",
    ]
    for r in rows:
        head = f"| {r['reference']} | {r['variant']} | {r['scenario']} | "
        if not r["certified"]:
            lines.append(
                head
                + f"no certified floor ({r['reason']}) | | "
                + " | ".join("" for _ in controllers)
                + " |"
            )
            continue
        texts = [
            f"{comparison.ratio_text(r['ratio'][c])} ({r['below_floor'][c]})" for c in controllers
        ]
        lines.append(
            head
            + f"{1000 * r['floor']['mean']:.2f} | {100 * r['gap_rel_max']:.3f} % | "
            + " | ".join(texts)
            + " |"
        )
    return "\n".join([*lines, ""])


def claims(
    result: evaluation.SweepResult,
    paper_names: Mapping[str, str],
    floors: Sequence[dict] = (),
    pool: Sequence[str] | None = None,
    variant: str = "feasible",
) -> list[str]:
    """The paper's headline claims, one sentence each, with our numbers (nominal scenario
    of ``variant``; ``paper_names`` maps the sweep's controllers to the paper's rows,
    ``pool`` names the fixed-gain baselines, default all controllers)."""
    by_cell = comparison.cells_by_key(result)
    config = result.config
    hybrids = [c for c in config["controllers"] if paper_names.get(c) == "Hybrid"]
    out: list[str] = []
    if "smc" not in config["controllers"] or variant not in config["variants"]:
        return out
    scenario = "nominal" if "nominal" in config["scenarios"] else config["scenarios"][0]
    for reference, metric, table, columns, where in CLAIMS:
        if reference not in config["references"]:
            continue
        theirs = paper_claim(reference, metric, table, columns)
        smc = by_cell[("smc", reference, variant, scenario)].metrics[metric]["mean"]
        ours = {
            h: comparison.improvement(
                smc, by_cell[(h, reference, variant, scenario)].metrics[metric]["mean"]
            )
            for h in hybrids
        }
        if not ours:
            continue
        low, high = min(ours.values()), max(ours.values())
        verdict = (
            "holds" if low >= theirs else ("does not hold" if high < theirs else "partly holds")
        )
        span = (
            f"{low:+.1f} %"
            if len(ours) == 1
            else f"{low:+.1f} to {high:+.1f} % over {len(ours)} hybrid runs"
        )
        what = "control effort" if metric == "effort" else metric.upper()
        out.append(
            f"The hybrid's {what} is {theirs:.1f} % below SMC's on the "
            f"{reference.replace('_', '-')} (paper, {where}): {verdict} here, {span} "
            f"({variant} variant, {scenario})."
        )
    if hybrids:
        cells = [(r, s) for r in config["references"] for s in config["scenarios"]]
        best = {h: 0 for h in hybrids}
        for r, s in cells:
            means = {
                c: by_cell[(c, r, variant, s)].metrics["rmse"]["mean"]
                for c in config["controllers"]
            }
            winner = min(means, key=means.get)
            if winner in best:
                best[winner] += 1
        out.append(
            "The hybrid has the lowest RMSE of all controllers in every scenario (paper, "
            f"section 5): the lowest mean RMSE in {sum(best.values())} of {len(cells)} "
            f"{variant} cells here"
            + (f", counting the {len(hybrids)} hybrid runs together." if len(hybrids) > 1 else ".")
        )
    nominal = [
        f
        for f in floors
        if f["certified"] and f["variant"] == variant and f["scenario"] == scenario
    ]
    fixed = list(config["controllers"]) if pool is None else list(pool)
    for f in nominal:
        ratios = {c: f["ratio"][c]["mean"] for c in fixed if c in f["ratio"]}
        if not ratios:
            continue
        best_name = min(ratios, key=ratios.get)
        entry = f["ratio"][best_name]
        room = 100 * (1 - 1 / entry["mean"])
        claimed = [
            paper_claim(r, m, t, c)
            for r, m, t, c, _ in CLAIMS
            if (r, m) == (f["reference"], "rmse")
        ]
        versus = f"; the paper claims {claimed[0]:.1f} % over SMC" if claimed else ""
        out.append(
            f"The best fixed-gain baseline on the {f['reference'].replace('_', '-')} ({variant}, "
            f"{scenario}), {best_name}, is {comparison.ratio_text(entry)} times the certified "
            f"floor on the floor's {f['robots']} robots (paired mean [95 % CI]): on them no "
            f"controller can beat it by more than {room:.1f} % in RMSE on average{versus}."
        )
    return out


def gain_figures(
    controller: Any,
    reference: str,
    scenarios: Sequence[str],
    duration: float,
    directory: Any,
    robot: RobotParams | None = None,
) -> list[Any]:
    """PNG per scenario of section 5.4 in ``scenarios``: the gains and fusion weights a
    hybrid ``controller`` chose over time along one rollout of the feasible ``reference``
    (:func:`jaxtrack.inspection.trace`, :func:`jaxtrack.inspection_plots.gains_over_time`)."""
    import matplotlib.pyplot as plt

    robot = RobotParams() if robot is None else robot
    path = evaluation.reference_variant(reference, "feasible", robot)
    table = inspection.scenarios()
    written = []
    for name in scenarios:
        if name not in table:  # the stress cells change the plant, not the draws
            continue
        tr = inspection.trace(controller, path, table[name], duration, robots=1, robot=robot)
        fig = gains_over_time(tr)
        fig.suptitle(f"hybrid gains and fusion weights, {reference} (feasible), {name}")
        fig.tight_layout()
        target = Path(directory) / f"hybrid_gains_{reference}_{name}.png"
        fig.savefig(target, dpi=90)
        plt.close(fig)
        written.append(target)
    return written


def results_markdown(
    result: evaluation.SweepResult,
    *,
    command: str,
    paper_names: Mapping[str, str],
    baseline: str = comparison.BEST,
    pool: Sequence[str] | None = None,
    floors: Sequence[dict] = (),
    figures: Sequence[str] = (),
    wall_s: float | None = None,
) -> str:
    """The whole document: the command, the claims, the tables, the floor, the figures."""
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
        f"{config['robots']} robots per cell (paired draws, seed {config['seed']}), "
        f"{config['duration']:g} s episodes"
        + (f"; {wall_s:.0f} s wall on the machine that wrote it." if wall_s is not None else "."),
        "",
        "## The paper's claims against our numbers",
        "",
    ]
    lines += [f"* {c}" for c in claims(result, paper_names, floors, pool)] or [
        "* (needs smc and a hybrid run)"
    ]
    lines += ["", "## Tables 4-6", "", evaluation.markdown_tables(result), "## Paired ratios", ""]
    lines.append(comparison.ratio_tables(result, baseline, pool))
    if floors:
        lines += ["## Certified floor", "", floor_table(floors, config["controllers"])]
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{name}]({name})" for name in figures]
        lines.append("")
    return "\n".join(lines)
