"""The results report: the paper's claims from its tables, the floor on the sweep's own
robots, and ``evaluate.py --report`` end to end on a tiny sweep."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import comparison, evaluation, floor, report, report_bounds
from jaxtrack.controllers import REGISTRY

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402

ROBOTS, DURATION = 6, 2.0


@pytest.fixture(scope="module")
def tiny_sweep() -> evaluation.SweepResult:
    names = ("smc", "kanayama", "hybrid-fixed")
    return evaluation.sweep(
        {n: REGISTRY[n]() for n in names},
        references=("circle",),
        variants=("feasible",),
        scenarios=("nominal",),
        robots=ROBOTS,
        duration=DURATION,
    )


def test_the_paper_claims_are_its_abstract_numbers():
    # the abstract: 21.3 % RMSE, 21.1 % IAE, 50 % effort (circle); 19.2 % RMSE, 22.0 % IAE
    got = [round(report.paper_claim(r, m, t, c), 1) for r, m, t, c, _ in report.CLAIMS]
    assert got == [21.3, 21.1, 50.0, 19.2, 22.0]


@pytest.mark.slow
def test_the_floor_is_computed_for_the_sweeps_own_robots(tiny_sweep):
    (fc,) = report_bounds.floor_cells(tiny_sweep, robots=3)
    assert fc.rmse_floor.shape == (3,) and fc.certified
    cell = comparison.cells_by_key(tiny_sweep)[("smc", "circle", "feasible", "nominal")]
    # the traces are the first robots' true positions from t = 0: the floor's starts
    np.testing.assert_array_equal(fc.starts, cell.traces[:3, 0, :])
    (row,) = report_bounds.floor_rows(tiny_sweep, [fc])
    for name in ("smc", "kanayama", "hybrid-fixed"):
        rmse = comparison.per_robot(comparison.cells_by_key(tiny_sweep)[(name, *row_key(row))])
        assert np.all(rmse[:3] >= fc.rmse_floor)  # no controller beats a certified floor
        assert row["below_floor"][name] == 0
        entry = row["ratio"][name]  # the ratio of means, its interval never below 1
        assert entry["ratio"] == pytest.approx(rmse[:3].mean() / fc.rmse_floor.mean())
        assert 1.0 <= entry["low"] <= entry["ratio"] <= entry["high"]


@pytest.mark.slow
def test_cells_solved_together_have_the_floor_of_each_cell_solved_alone():
    """floor_cells solves the cells of one path and budget once (nominal, noise and lag
    here: every scenario runs the same robots) and heavy on its own: each cell's floor
    equals certified_floor on that cell's own starts and scenario, to the rounding of a
    float64 solve in a batch of another size (measured 1.5e-9 relative)."""
    config = {
        "references": ["circle"],
        "variants": ["feasible"],
        "scenarios": ["nominal", "noise", "lag", "heavy"],
        "robots": 3,
        "duration": 2.0,
        "seed": 0,
    }
    cells = report_bounds.floor_cells(types.SimpleNamespace(config=config), robots=3)
    assert [c.scenario for c in cells] == config["scenarios"]
    for c in cells[1:]:
        np.testing.assert_array_equal(c.starts, cells[0].starts)
    path = evaluation.reference_variant("circle", "feasible", jt.RobotParams())
    for c in cells:
        alone = floor.certified_floor(path, c.starts, duration=2.0, scenario=c.scenario)
        np.testing.assert_allclose(c.rmse_floor, alone.rmse_floor, rtol=1e-6)
        np.testing.assert_allclose(c.gap_rel, alone.gap_rel, atol=1e-7)
        assert c.certified == alone.certified


def row_key(row: dict) -> tuple[str, str, str]:
    return row["reference"], row["variant"], row["scenario"]


def test_claims_are_recomputed_from_the_sweep(tiny_sweep):
    cells = comparison.cells_by_key(tiny_sweep)
    # call hybrid-fixed the paper's Hybrid: its improvement over SMC, by the ratio of mean
    # RMSE, is the claim's number
    lines = report.claims(tiny_sweep, {"hybrid-fixed": "Hybrid", "smc": "SMC"})

    def rmse(name):
        return comparison.per_robot(cells[(name, "circle", "feasible", "nominal")])

    entry = comparison.ratio_of_means(rmse("hybrid-fixed"), rmse("smc"))
    rmse_line = next(line for line in lines if line.startswith("The hybrid's RMSE"))
    expected = 100 * (1 - entry["ratio"])
    assert "Table 4, row 'Improvement over SMC (%)'): " in rmse_line
    assert f"here, {expected:+.1f} % [{100 * (1 - entry['high']):+.1f}, " in rmse_line
    assert ("does not hold" in rmse_line) == (expected < 21.3)
    best = next(line for line in lines if "lowest RMSE of all controllers" in line)
    assert "(paper: section 6.3, Table 6, and section 6.4)" in best
    means = {c: rmse(c).mean() for c in ("smc", "kanayama", "hybrid-fixed")}
    won = int(min(means, key=means.get) == "hybrid-fixed")
    assert f"in {won} of 1 feasible cells" in best


def test_the_papers_own_numbers_behind_the_relabelled_claims():
    # Table 5's "Improvement over Best Individual" against LQR+RL (0.070 m, 10.5 m s)
    t5, c5 = evaluation.PAPER_TABLE5, evaluation.TABLE5_COLUMNS
    assert round(report.paper_claim("figure_eight", "rmse", t5, c5, "LQR+RL"), 1) == 10.0
    assert round(report.paper_claim("figure_eight", "iae", t5, c5, "LQR+RL"), 1) == 12.4
    # Table 6's worst degradation: the hybrid's column (combined), TD3's from its RMSE
    assert report.paper_degradation("Hybrid") == 34.9
    assert round(report.paper_degradation("TD3"), 1) == 83.5


def test_the_best_floor_baseline_and_its_headroom_use_the_ratio_of_means():
    """The headroom sentence names the baseline with the lowest mean RMSE on the floor's
    robots (not the lowest mean per-robot ratio) and gives 1 - 1/r of its ratio of means."""
    floor_values = np.array([0.010, 0.020, 0.100])
    # a: lower mean RMSE; b: lower mean per-robot ratio (its small robots are close)
    a = np.array([0.016, 0.030, 0.105])
    b = np.array([0.011, 0.021, 0.150])
    assert a.mean() < b.mean() and np.mean(a / floor_values) > np.mean(b / floor_values)
    row = {
        "reference": "circle", "variant": "feasible", "scenario": "nominal", "robots": 3,
        "certified": True, "rmse": {"a": a, "b": b},
        "ratio": {n: comparison.bootstrap_ratio_of_means(v, floor_values) for n, v in
                  (("a", a), ("b", b))},
    }  # fmt: skip
    (line,) = report.headroom_claims([row], ["a", "b"], "feasible", "nominal")
    r = a.mean() / floor_values.mean()
    assert f"robots), a, has {r:.3f} [" in line
    assert f"by more than {100 * (1 - 1 / r):.1f} %" in line


@pytest.mark.slow
def test_evaluate_writes_the_report_and_refuses_to_overwrite_it(tmp_path, capsys):
    target = tmp_path / "docs" / "RESULTS.md"
    args = ["--controllers", "smc", "kanayama", "--references", "circle", "--variants"]
    args += ["feasible", "--scenarios", "nominal", "--robots", "3", "--duration", "1"]
    args += ["--report", str(target), "--floor-robots", "2"]
    assert evaluate.main(args) == 0, capsys.readouterr().err
    text = target.read_text()
    assert "python evaluate.py " + " ".join(args) in text  # the command that regenerates it
    assert "### Table 4: circle (eq. 41), feasible variant" in text
    assert "### Certified RMSE floor (first 2 robots of each cell)" in text
    assert "### Ratio of mean RMSE against the best other baseline of the cell" in text
    figures = sorted(p.name for p in (tmp_path / "docs" / "RESULTS_figures").iterdir())
    assert figures and all(f"(RESULTS_figures/{name})" in text for name in figures)
    before = target.read_bytes()
    assert evaluate.main(args) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert target.read_bytes() == before
    bad = [*args[:-1], "-1", "--overwrite"]
    assert evaluate.main(bad) == 2
    assert "--floor-robots must be 0 or more, got -1." in capsys.readouterr().err
    alone = [*args[:-1], "0", "--oracle-robots", "2", "--overwrite"]
    assert evaluate.main(alone) == 2
    assert "--oracle-robots needs --floor-robots above 0" in capsys.readouterr().err
    assert target.read_bytes() == before


def test_the_report_forms_no_ratio_of_levels_at_numerical_zero(tiny_sweep):
    """With every robot's steady-state RMSE at float32 rounding level (1e-6 m, as a
    converged nominal robot's), the document prints the levels as below 0.1 mm and no
    steady-state ratio in any table; the RMSE ratios, well above the line, stay."""
    import dataclasses

    cells = [
        dataclasses.replace(c, per_robot={**c.per_robot, "steady_rmse": np.full(ROBOTS, 1e-6)})
        for c in tiny_sweep.cells
    ]
    text = report.results_markdown(
        dataclasses.replace(tiny_sweep, cells=cells),
        command="python evaluate.py",
        paper_names={"hybrid-fixed": "Hybrid"},
    )
    steady = text.split("### Ratio of mean Steady-state RMSE")[1].split("###")[0]
    rows = [line for line in steady.splitlines() if line.startswith("| nominal")]
    assert rows == ["| nominal" + " | n/a (< 0.1 mm)" * 3 + " |"]
    assert "| nominal | < 0.1 | < 0.1 | < 0.1 |" in text
    rmse = text.split("### Ratio of mean RMSE")[1].split("###")[0]
    assert rmse.count(" vs ") == 3


def test_the_scale_table_sets_each_controller_between_the_floor_and_the_oracle_plan():
    """On hand-made robots: the best fixed baseline is the lowest mean RMSE, every level's
    ratio to the floor is its ratio of means with a bootstrap interval at or above 1, the
    floor's ratio to the best baseline stays at or below 1, and the table lists the levels
    from the lowest mean up."""
    from jaxtrack.sweep_tables import Cell, SweepResult

    empty = np.zeros(0)
    bound = np.array([0.010, 0.020, 0.030, 0.040])
    plan = bound * 1.05
    rmse = {"a": bound * 1.10, "b": bound * np.array([1.01, 1.01, 1.01, 1.30])}
    cells = [
        Cell(c, "circle", "feasible", "nominal", {}, empty, empty, empty, empty, empty,
             per_robot={"rmse": v, "diverged": np.zeros(4, bool)})
        for c, v in rmse.items()
    ]  # fmt: skip
    config = {"controllers": ["a", "b"], "references": ["circle"], "variants": ["feasible"]}
    result = SweepResult(cells, {}, empty, config)
    floors = [
        report_bounds.FloorCell("circle", "feasible", "nominal", empty, bound, bound, True, "")
    ]
    oracles = [report_bounds.OracleCell("circle", "feasible", plan)]
    (row,) = report_bounds.scale_rows(result, floors, oracles)
    # a has the lower mean RMSE, b the lower mean per-robot ratio to the floor (1.08 < 1.10)
    assert row["best"] == "a" and row["robots"] == 4
    for name, values in (("a", rmse["a"]), ("b", rmse["b"]), ("oracle plan", plan)):
        entry = row["over_floor"][name]
        assert entry["ratio"] == pytest.approx(values.mean() / bound.mean())
        assert entry["low"] >= 1.0
    assert row["over_best"]["floor"]["high"] <= 1.0
    assert row["over_oracle"]["b"]["ratio"] == pytest.approx(rmse["b"].mean() / plan.mean())
    table = report_bounds.scale_table([row])
    levels = [line.split(" | ")[0][2:] for line in table.splitlines() if line.startswith("| ")]
    assert levels[1:] == ["floor", "oracle plan", "a", "b"]
