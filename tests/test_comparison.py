"""Paired ratios, the best-of-the-others baseline and the paper's improvement formula."""

import math

import numpy as np
import pytest

from jaxtrack import comparison
from jaxtrack.evaluation import Cell, SweepResult

EMPTY = np.zeros(0)


def cell(controller: str, scenario: str, rmse, diverged=None) -> Cell:
    rmse = np.asarray(rmse, np.float64)
    diverged = np.zeros(rmse.shape, bool) if diverged is None else np.asarray(diverged)
    return Cell(
        controller, "circle", "feasible", scenario, {}, EMPTY, EMPTY, EMPTY, EMPTY, EMPTY,
        per_robot={"rmse": rmse, "steady_rmse": rmse / 2, "diverged": diverged},
    )  # fmt: skip


def result(cells: list[Cell]) -> SweepResult:
    config = {
        "controllers": list(dict.fromkeys(c.controller for c in cells)),
        "references": ["circle"],
        "variants": ["feasible"],
        "scenarios": list(dict.fromkeys(c.scenario for c in cells)),
    }
    return SweepResult(cells, {}, EMPTY, config)


def test_paired_ratio_by_hand() -> None:
    # ratios 1, 2, 2: mean 5/3, sample std sqrt(1/3), t(0.975, 2) = 4.302653
    out = comparison.paired_ratio(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 1.5]))
    assert out["mean"] == pytest.approx(5 / 3)
    assert out["ci95"] == pytest.approx(4.302653 * math.sqrt(1 / 3) / math.sqrt(3), rel=1e-6)
    assert (out["n"], out["robots"]) == (3, 3)


def test_a_robot_lost_by_either_controller_has_no_ratio() -> None:
    out = comparison.paired_ratio(np.array([1.0, np.nan, 3.0]), np.array([2.0, 1.0, np.nan]))
    assert (out["mean"], out["n"], out["robots"]) == (0.5, 1, 3)
    with pytest.raises(ValueError, match="one entry per robot each"):
        comparison.paired_ratio(np.ones(3), np.ones(2))


def test_improvement_is_the_papers_formula_on_its_table_4() -> None:
    # Table 4, RMSE: SMC 0.061, hybrid 0.048, "21.3 % better"
    assert comparison.improvement(0.061, 0.048) == pytest.approx(21.31, abs=0.01)
    assert comparison.improvement(0.061, 0.072) < 0  # TD3 is worse than SMC
    assert math.isnan(comparison.improvement(0.0, 0.1))


def test_ratio_rows_against_a_named_and_the_best_other_controller() -> None:
    cells = [
        cell("a", "nominal", [1.0, 2.0]),
        cell("b", "nominal", [2.0, 2.0]),
        cell("smc", "nominal", [4.0, 1.0], diverged=[False, True]),
    ]
    (named,) = comparison.ratio_rows(result(cells), "b")
    assert sorted(named["ratio"]) == ["a", "smc"]
    assert named["ratio"]["a"]["ratio"] == pytest.approx(1.5 / 2.0)  # ratio of means
    assert named["ratio"]["smc"]["n"] == 1  # its second robot diverged
    assert named["ratio"]["smc"]["ratio"] == pytest.approx(4.0 / 2.0)  # on robot 0 alone
    (best,) = comparison.ratio_rows(result(cells), comparison.BEST)
    # means: a 1.5, b 2.0, smc 4.0 (the robot it lost is left out): the lowest is the
    # baseline, and the ratio is of the same means
    assert best["baseline"] == {"a": "b", "b": "a", "smc": "a"}
    assert best["ratio"]["b"]["ratio"] == pytest.approx(2.0 / 1.5)
    assert best["per_robot"]["b"]["mean"] == pytest.approx((2.0 + 1.0) / 2)  # beside it
    # with a pool, only its controllers are baselines ("a" is a trained run, say)
    (pooled,) = comparison.ratio_rows(result(cells), comparison.BEST, pool=["b", "smc"])
    assert pooled["baseline"] == {"a": "b", "b": "smc", "smc": "b"}
    text = comparison.ratio_tables(result(cells), comparison.BEST)
    assert "| nominal | 0.750 [" in text and "vs b" in text
    # improvement over SMC of the mean RMSE: a (4 - 1.5) / 4 = +62.5 %, b +50.0 %
    assert "| nominal | +62.5 | +50.0 |" in text
    assert "### Ratio of mean Steady-state RMSE against the best other baseline" in text
    # the steady-state level in mm: a's steady RMSE is half its RMSE, 0.75 m
    assert "| nominal | 750.00 ± " in text
    (steady,) = comparison.ratio_rows(result(cells), "b", metric="steady_rmse")
    assert steady["metric"] == "steady_rmse" and steady["values"]["a"]["mean"] == 0.75


def test_no_ratio_is_formed_of_levels_at_numerical_zero() -> None:
    """Converged robots' steady-state RMSE (float32 rounding, about 1e-6 m) gets a level
    but no ratio; a level just above the line does."""
    zero = comparison.NUMERICAL_ZERO
    cells = [
        cell("a", "nominal", [2e-6, 1e-6]),
        cell("b", "nominal", [1e-6, 4e-6]),
        cell("c", "nominal", [0.05, 0.06]),
        cell("a", "noise", [2.2 * zero, 2.4 * zero]),  # steady: 1.1 and 1.2 x the line
        cell("b", "noise", [2.4 * zero, 2.6 * zero]),
        cell("c", "noise", [0.05, 0.06]),
    ]
    rows = comparison.ratio_rows(result(cells), comparison.BEST, metric="steady_rmse")
    nominal, noise = rows
    assert sorted(nominal["numerical_zero"]) == ["a", "b", "c"]  # c's baseline is at zero
    assert nominal["ratio"] == {}
    assert noise["numerical_zero"] == [] and sorted(noise["ratio"]) == ["a", "b", "c"]
    text = comparison.ratio_tables(result(cells), comparison.BEST)
    steady = text.split("### Ratio of mean Steady-state RMSE")[1].split("###")[0]
    lines = [line for line in steady.splitlines() if line.startswith("| nominal")]
    assert lines == ["| nominal | n/a (< 0.1 mm) | n/a (< 0.1 mm) | n/a (< 0.1 mm) |"]
    levels = text.split("### Steady-state RMSE (mm)")[1].split("###")[0]
    assert "| nominal | < 0.1 | < 0.1 | 27.50 ± " in levels


def test_baseline_must_be_evaluated() -> None:
    with pytest.raises(ValueError, match=r"--baseline 'x' is not one of the evaluated"):
        comparison.check_baseline("x", ["a", "b"])
    comparison.check_baseline(None, ["a"])
    comparison.check_baseline("a", ["a", "b"])


def test_ratio_of_means_by_hand_and_lost_robots() -> None:
    a, b = np.array([1.0, 2.0, 3.0, np.nan]), np.array([1.0, 1.0, 2.0, 5.0])
    out = comparison.ratio_of_means(a, b)
    r = 2.0 / (4.0 / 3.0)  # means over the three robots both kept
    d = a[:3] - r * b[:3]
    half = 4.302653 * np.std(d, ddof=1) / (math.sqrt(3) * (4.0 / 3.0))
    assert out["ratio"] == pytest.approx(r)
    assert (out["low"], out["high"]) == pytest.approx((r - half, r + half), rel=1e-6)
    assert (out["n"], out["robots"]) == (3, 4)


def test_ratio_of_means_interval_covers_the_true_ratio() -> None:
    """95 % intervals over 500 simulated paired samples of 64 skewed robots cover the true
    ratio of means (0.9 by construction) in at least 93 % of them, and are not so wide that
    they cover it always (an unpaired variance would)."""
    rng = np.random.default_rng(7)
    true, covered = 0.9, 0
    for _ in range(500):
        baseline = rng.lognormal(np.log(0.03), 0.5, 64)  # skewed, like per-robot RMSE
        # paired: the same robot's difficulty, a mean-one multiplicative noise of its own
        noise = rng.lognormal(-0.5 * 0.2**2, 0.2, 64)
        entry = comparison.ratio_of_means(true * baseline * noise, baseline)
        covered += entry["low"] <= true <= entry["high"]
    assert 0.93 * 500 <= covered <= 0.98 * 500, covered


def test_the_verdict_follows_the_interval() -> None:
    def entry(low: float, high: float) -> dict:
        return {"ratio": (low + high) / 2, "low": low, "high": high, "n": 8, "robots": 8}

    better, same, worse = entry(0.90, 0.98), entry(0.97, 1.02), entry(1.01, 1.2)
    assert [comparison.verdict_of(e) for e in (better, same, worse)] == list(
        comparison.VERDICTS[:3]
    )
    one = comparison.verdict("hybrid", [("circle/nominal", "smc", same)])
    assert one.startswith("Verdict: hybrid is no different from the best baseline in its cell")
    assert "circle/nominal 0.995 [0.970, 1.020] vs smc" in one
    mixed = comparison.verdict(
        "hybrid", [("a", "smc", better), ("b", "lqr", worse), ("c", "smc", worse)]
    )
    assert "mixed against the best baseline, better in 1, worse in 2 of 3 cells" in mixed
    assert comparison.verdict("x", [("a", "smc", worse)] * 2).startswith(
        "Verdict: x is worse than the best baseline in all 2 cells"
    )
    # no interval (fewer than two robots kept by both): not comparable, and the lost robots
    # are said
    lost = {"ratio": 1.2, "low": math.nan, "high": math.nan, "n": 1, "robots": 8}
    assert comparison.verdict_of(lost) == "not comparable with"
    text = comparison.verdict("x", [("a", "smc", better), ("b", "smc", lost)])
    assert "better in 1, not comparable in 1 of 2 cells" in text
    assert "b 1.200 vs smc (7 of 8 robots lost by either)" in text


def test_best_baseline_is_the_lowest_mean_the_ratio_of_means_uses() -> None:
    # per robot, b beats a on 3 of 4 robots, but a has the lower MEAN: a is the best by the
    # statistic of the ratio of means
    values = {"a": np.array([0.02, 0.02, 0.02, 0.02]), "b": np.array([0.01, 0.01, 0.01, 0.06])}
    assert comparison.best_baseline(values, ["a", "b"]) == "a"
    assert comparison.best_baseline({"a": np.array([np.nan])}, ["a"]) is None


def test_bootstrap_interval_of_a_ratio_bounded_by_one_never_reaches_below_it() -> None:
    """A controller's RMSE is at least its floor on every robot, so the ratio of means is
    at least 1; the bootstrap interval over 8 skewed robots (where a Student-t interval
    on the per-robot ratios reached 0.93 and below) keeps both ends at 1 or above, in
    each of 200 draws, and is that of the ratio of means on resampled robots."""
    rng = np.random.default_rng(3)
    t_below = 0
    for _ in range(200):
        bound = rng.lognormal(np.log(0.03), 0.8, 8)
        rmse = bound * (1 + rng.lognormal(np.log(0.05), 1.5, 8))  # a few far above
        entry = comparison.bootstrap_ratio_of_means(rmse, bound)
        assert 1.0 <= entry["low"] <= entry["ratio"] <= entry["high"]
        assert entry["ratio"] == pytest.approx(rmse.mean() / bound.mean())
        per_robot = comparison.paired_ratio(rmse, bound)
        t_below += per_robot["mean"] - per_robot["ci95"] < 1.0
    assert t_below > 0  # the interval it replaces does go below 1 on such robots
    # the same seed gives the same interval; lost robots are left out of both
    a = np.array([2.0, 3.0, np.nan, 4.0])
    b = np.array([1.0, 1.5, 1.0, 3.0])
    one, two = (comparison.bootstrap_ratio_of_means(a, b) for _ in range(2))
    assert one == two and (one["n"], one["robots"]) == (3, 4)
    assert one["ratio"] == pytest.approx(9.0 / 5.5)


def test_bootstrap_interval_covers_the_true_ratio() -> None:
    """At least 93 % of 500 simulated paired samples of 128 skewed robots (the report's
    floor robots) cover the true ratio of means (0.9). A percentile bootstrap covers less
    on fewer robots (measured: 91.8 % at 64, 85 % at 8), which is why the report solves
    the floor for 128 or more."""
    rng = np.random.default_rng(11)
    true, covered = 0.9, 0
    for _ in range(500):
        baseline = rng.lognormal(np.log(0.03), 0.5, 128)
        noise = rng.lognormal(-0.5 * 0.2**2, 0.2, 128)
        entry = comparison.bootstrap_ratio_of_means(
            true * baseline * noise, baseline, resamples=1000
        )
        covered += entry["low"] <= true <= entry["high"]
    assert 0.93 * 500 <= covered <= 0.99 * 500, covered
