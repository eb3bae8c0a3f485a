"""jaxtrack.tuning: the paired search scores, the two stages, grid edges, the check on
the evaluation cells, and the command line (help starts nothing; bad input is one
sentence)."""

import math

import jax
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import evaluation, metrics, tuning

# Small fixed shapes shared by the tests (one compiled rollout for all of them).
ROBOTS, CHUNK, DURATION = 3, 4, 10.5
GOOD = {"kx": 2.0, "ky": 32.0, "ktheta": 8.0}
WEAK = {"kx": 0.1, "ky": 0.5, "ktheta": 0.1}


@pytest.mark.slow
def test_score_equals_each_controller_simulated_alone():
    """Two gain points x three robots in chunks of four (the chunks cut across the
    points and the last is padded): each point's scores are those of a plain rollout
    of that controller on the same references, offsets and disturbance keys."""
    key = jax.random.key(4)
    controllers = [jt.controllers.kanayama(**GOOD), jt.controllers.kanayama(**WEAK)]
    rmse, steady = tuning.score(controllers, ROBOTS, DURATION, ("noise",), key, chunk=CHUNK)
    assert rmse.shape == steady.shape == (1, 2, ROBOTS)
    refs = tuning.training_references(tuning._tag(key, "references"), ROBOTS)
    offsets = jt.rollout.random_offsets(tuning._tag(key, "offsets"), ROBOTS)
    keys = jax.random.split(tuning._tag(key, "robots"), ROBOTS)
    for i, controller in enumerate(controllers):
        rollout = jt.simulate(
            controller,
            refs,
            duration=DURATION,
            scenario="noise",
            robots=ROBOTS,
            initial_offset=offsets,
            robot_keys=keys,
            batched_reference=True,
        )
        expected = metrics.summarize(rollout)
        np.testing.assert_allclose(rmse[0, i], expected["rmse"], rtol=1e-5)
        np.testing.assert_allclose(steady[0, i], expected["steady_rmse"], rtol=1e-5)
    assert np.all(rmse[0, 1] > rmse[0, 0])  # the weak gains track worse on every draw


def tiny_search(name: str, **options) -> tuning.SearchResult:
    """``tuning.search`` at the shared small shapes, on the noise scenario."""
    return tuning.search(
        name,
        robots_per_point=ROBOTS,
        duration=DURATION,
        scenarios=("noise",),
        screen_robots=ROBOTS,
        final_duration=DURATION,
        chunk=CHUNK,
        **options,
    )


@pytest.mark.slow
def test_search_screens_then_scores_the_finalists_and_the_defaults(monkeypatch):
    grid = {k: ((GOOD[k], WEAK[k]),) for k in GOOD}
    monkeypatch.setitem(tuning.GRIDS, "kanayama", grid)
    result = tiny_search("kanayama", finalists=2)
    assert len(result.points) == 8 and len(result.finalists) == 2
    assert result.best == GOOD and result.best_score == pytest.approx(min(result.scores))
    assert result.chosen() == GOOD  # GOOD also are the shipped defaults, kept or not
    assert result.screen_scores[result.finalists[0]] == result.screen_scores.min()
    # The shipped defaults are scored on the final draws too (not as a candidate): they are
    # GOOD, so they score what the best candidate scores on the same draws.
    best = int(np.flatnonzero(result.scores == result.best_score)[0])
    assert result.default_score == pytest.approx(result.best_score, rel=1e-6)
    assert result.default_lost == int(result.lost[best])
    assert tuning.grid_edges("kanayama", result.best) == [
        "kx[0]=2 (high)",
        "ky[0]=32 (high)",
        "ktheta[0]=8 (high)",
    ]
    table = tuning.search_table([result])
    assert "kx=2, ky=32, ktheta=8" in table


def test_the_best_point_loses_the_fewest_robots_then_has_the_lowest_rmse():
    assert tuning.pick_best(np.array([0.1, 0.3, 0.2]), np.array([1, 0, 0])) == 2
    assert tuning.pick_best(np.array([0.1, 0.3, 0.2]), np.array([0, 0, 0])) == 0


def test_the_shipped_defaults_stay_unless_beaten_by_more_than_the_tie_margin():
    assert tuning.keeps_default(0.0400, 0, 0.0400 * (1 + tuning.TIE / 2), 0)
    assert not tuning.keeps_default(0.0400, 0, 0.0400 * (1 + 2 * tuning.TIE), 0)
    assert not tuning.keeps_default(0.0400, 0, 0.0399, 1)  # fewer lost robots wins


def test_grid_points_cover_the_product_and_edges_skip_physical_limits():
    points = tuning.grid_points("smc")
    sizes = [len(c) for comps in tuning.GRIDS["smc"].values() for c in comps]
    assert len(points) == math.prod(sizes) == len({str(p) for p in points})
    assert all(len(p["lam"]) == 2 for p in points)
    grid = tuning.GRIDS["smc"]
    best = {
        "lam": (grid["lam"][0][-1], grid["lam"][1][1]),  # lam1 on its upper edge
        "eta": (0.0, grid["eta"][1][1]),  # eta1 = 0 is a physical limit
        "phi": (grid["phi"][0][0], grid["phi"][1][0]),  # phi1 fixed; phi2 on its lower edge
    }
    assert tuning.grid_edges("smc", best) == [
        f"lam[0]={grid['lam'][0][-1]:g} (high)",
        f"phi[1]={grid['phi'][1][0]:g} (low)",
    ]


@pytest.mark.slow
def test_check_gives_the_evaluation_sweep_numbers():
    """Same cell keys and scenario handling as ``evaluation.sweep``: same numbers."""
    kwargs = dict(robots=ROBOTS, duration=DURATION, seed=3)
    rows = tuning.check(["kanayama"], scenarios=["noise"], references=["circle"], **kwargs)
    sweep = evaluation.sweep(["kanayama"], ["circle"], ["feasible"], ["noise"], **kwargs)
    (cell,) = sweep.cells
    (row,) = rows
    assert np.mean(row.rmse) == pytest.approx(cell.metrics["rmse"]["mean"], rel=1e-5)
    assert np.mean(row.steady) == pytest.approx(cell.metrics["steady_rmse"]["mean"], rel=1e-5)
    assert row.lost(threshold=0.0) == ROBOTS and row.lost(threshold=1e9) == 0
    assert f"| circle | noise | kanayama | {np.mean(row.rmse):.4f} |" in tuning.check_table(rows)


def test_a_lost_robot_is_one_that_diverged_or_drifted_away():
    row = tuning.CheckRow(
        "x",
        "circle",
        "noise",
        np.zeros(4),
        np.array([0.01, 0.2, np.nan, 0.01]),
        np.array([False, False, False, True]),
    )
    assert row.lost(0.05) == 3


@pytest.mark.slow
def test_the_pose_filter_gains_are_searched_on_the_steady_state_error(monkeypatch):
    """``kanayama+filter``: the filter's gains with Kanayama's shipped gains, scored by the
    steady-state RMSE under noise; the identity filter (gains of 1) scores worst, and the
    best point filters the position (on 3 robots the heading gain is within the spread)."""
    grid = {"position_gain": ((1.0, 0.05),), "heading_gain": ((1.0, 0.05),)}
    monkeypatch.setitem(tuning.GRIDS, "kanayama+filter", grid)
    result = tiny_search("kanayama+filter", finalists=4, metric="steady_rmse")
    assert result.best["position_gain"] == 0.05
    identity = result.points.index({"position_gain": 1.0, "heading_gain": 1.0})
    assert result.screen_scores[identity] == result.screen_scores.max()
    np.testing.assert_allclose(result.scores, result.steady, rtol=1e-6)  # the score's metric
    assert result.rmse is not None and np.all(result.rmse > result.steady)
    table = tuning.search_table([result])
    assert "shipped defaults: steady RMSE, lost" in table
    defaults = jt.pose_filter.pose_filter()
    shipped = {k: float(getattr(defaults, k)) for k in ("position_gain", "heading_gain")}
    assert result.chosen() in (result.best, shipped)
    with pytest.raises(ValueError, match="metric must be one of rmse, steady_rmse"):
        tuning.search("kanayama+filter", metric="iae")


def test_help_prints_and_starts_nothing(monkeypatch, capsys):
    def boom(*args, **kwargs):
        raise AssertionError("--help started a run")

    monkeypatch.setattr(tuning, "search", boom)
    monkeypatch.setattr(tuning, "check", boom)
    for argv in (["--help"], ["search", "--help"], ["check", "--help"]):
        with pytest.raises(SystemExit) as exit_:
            tuning.main(argv)
        assert exit_.value.code == 0
    out = capsys.readouterr().out
    for word in ("search", "check", "--robots-per-point", "--screen-robots", "--threshold"):
        assert word in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["search", "--controllers", "pd"], "unknown controller 'pd'; choose from kanayama"),
        (["search", "--robots-per-point", "0"], "robots per point must be a positive integer"),
        (["search", "--duration", "5"], "duration must be a number of seconds above the 10 s"),
        (["search", "--scenarios", "storm"], "unknown scenario 'storm'; choose from"),
        (["search", "--finalists", "0"], "finalists must be a positive integer, got 0"),
        (["search", "--controllers", "pd+filter"], "unknown controller 'pd+filter'; choose"),
        (["check", "--robots", "0"], "robots must be a positive integer, got 0"),
        (["check", "--threshold", "-1"], "threshold must be a positive number of metres"),
        (["check", "--controllers", "pid"], "unknown controller 'pid'; choose from"),
    ],
)
def test_bad_arguments_are_one_sentence_and_exit_code_2(monkeypatch, argv, message, capsys):
    monkeypatch.setattr(tuning, "simulate", lambda *a, **k: pytest.fail("a run started"))
    assert tuning.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
