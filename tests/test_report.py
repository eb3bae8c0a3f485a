"""The results report: the paper's claims from its tables, the floor on the sweep's own
robots, and ``evaluate.py --report`` end to end on a tiny sweep."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import comparison, evaluation, floor, report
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
    (fc,) = report.floor_cells(tiny_sweep, robots=3)
    assert fc.rmse_floor.shape == (3,) and fc.certified
    cell = comparison.cells_by_key(tiny_sweep)[("smc", "circle", "feasible", "nominal")]
    # the traces are the first robots' true positions from t = 0: the floor's starts
    np.testing.assert_array_equal(fc.starts, cell.traces[:3, 0, :])
    (row,) = report.floor_rows(tiny_sweep, [fc])
    for name in ("smc", "kanayama", "hybrid-fixed"):
        rmse = comparison.per_robot(comparison.cells_by_key(tiny_sweep)[(name, *row_key(row))])
        assert np.all(rmse[:3] >= fc.rmse_floor)  # no controller beats a certified floor
        assert row["below_floor"][name] == 0
        assert row["ratio"][name]["mean"] == pytest.approx(np.mean(rmse[:3] / fc.rmse_floor))


@pytest.mark.slow
def test_cells_solved_together_have_the_floor_of_each_cell_solved_alone():
    """floor_cells solves the cells of one path and budget in one call (nominal, noise and
    lag here; lag has the nominal cell's robots) and heavy on its own: each cell's floor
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
    cells = report.floor_cells(types.SimpleNamespace(config=config), robots=3)
    assert [c.scenario for c in cells] == config["scenarios"]
    np.testing.assert_array_equal(cells[2].starts, cells[0].starts)
    assert not np.array_equal(cells[1].starts, cells[0].starts)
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
    # call hybrid-fixed the paper's Hybrid: its improvement over SMC is the claim's number
    lines = report.claims(tiny_sweep, {"hybrid-fixed": "Hybrid", "smc": "SMC"})
    smc = cells[("smc", "circle", "feasible", "nominal")].metrics["rmse"]["mean"]
    ours = cells[("hybrid-fixed", "circle", "feasible", "nominal")].metrics["rmse"]["mean"]
    rmse_line = next(line for line in lines if line.startswith("The hybrid's RMSE"))
    expected = comparison.improvement(smc, ours)
    assert f"here, {expected:+.1f} % (feasible variant, nominal)." in rmse_line
    assert ("does not hold" in rmse_line) == (expected < 21.3)
    best = next(line for line in lines if "lowest RMSE of all controllers" in line)
    means = {
        c: cells[(c, "circle", "feasible", "nominal")].metrics["rmse"]["mean"]
        for c in ("smc", "kanayama", "hybrid-fixed")
    }
    won = int(min(means, key=means.get) == "hybrid-fixed")
    assert f"in {won} of 1 feasible cells" in best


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
    assert "### Paired RMSE ratio against the best other baseline of the cell" in text
    figures = sorted(p.name for p in (tmp_path / "docs" / "RESULTS_figures").iterdir())
    assert figures and all(f"(RESULTS_figures/{name})" in text for name in figures)
    before = target.read_bytes()
    assert evaluate.main(args) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert target.read_bytes() == before
    bad = [*args[:-1], "-1", "--overwrite"]
    assert evaluate.main(bad) == 2
    assert "--floor-robots must be 0 or more, got -1." in capsys.readouterr().err


@pytest.mark.slow
def test_gain_figures_draw_one_rollout_per_paper_scenario(tmp_path):
    written = report.gain_figures(
        REGISTRY["hybrid-fixed"](), "circle", ["nominal", "lag"], 1.0, tmp_path
    )
    assert [p.name for p in written] == ["hybrid_gains_circle_nominal.png"]  # lag: a stress cell
    assert written[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
