"""The report's figures and their captions (jaxtrack.report_figures, jaxtrack.plotting):
hand-made sweeps and ratio rows for the drawing and the choices, one tiny real sweep for
the gains of the weakest cell."""

from __future__ import annotations

import math

import matplotlib
import numpy as np
import pytest

from jaxtrack import comparison, evaluation, plotting, report_figures
from jaxtrack.controllers import REGISTRY
from jaxtrack.sweep_tables import Cell, SweepResult

matplotlib.use("Agg")

PNG = b"\x89PNG\r\n\x1a\n"
STEPS, TS = 200, 0.05  # 10 s


def fake_cell(controller: str, error: np.ndarray, start: float) -> Cell:
    """A feasible circle cell whose mean curves are ``error`` and whose 2 traces start at
    ``(start, 0)`` and ``(start, 0.1)``."""
    t = np.arange(STEPS) * TS
    path = np.stack([np.cos(0.1 * t), np.sin(0.1 * t)], axis=-1)
    traces = np.stack([path + [start, 0.0], path + [start, 0.1]]) * 1.0
    traces[:, 0] = [[start, 0.0], [start, 0.1]]
    return Cell(controller, "circle", "feasible", "nominal", {}, error, error, error,
                traces, path)  # fmt: skip


@pytest.fixture
def fake_sweep() -> SweepResult:
    """Two controllers: ``fast`` lowest at t = 2 s, ``steady`` lowest on average."""
    t = np.arange(STEPS) * TS
    fast = np.where(t < 3, 0.01, 0.5)
    steady = np.full(STEPS, 0.1)
    config = {"controllers": ["fast", "steady"], "references": ["circle"]}
    config |= {"variants": ["feasible"], "scenarios": ["nominal"]}
    cells = [fake_cell("fast", fast, 0.2), fake_cell("steady", steady, 0.2)]
    return SweepResult(cells, {}, t, config)


def test_every_sweep_figure_is_written_with_a_caption_from_the_data(fake_sweep, tmp_path):
    written = plotting.sweep_figures_with_captions(fake_sweep, tmp_path)
    names = [p.name for p, _ in written]
    assert sorted(names) == sorted(p.name for p in tmp_path.iterdir())
    assert sorted(names) == [
        f"circle_feasible_nominal_{k}.png"
        for k in ("effort", "orientation_error", "position_error", "trajectories")
    ]  # the names evaluate.py --figures has always written
    for path, caption in written:
        assert path.read_bytes()[:8] == PNG
        assert caption.endswith(".") and caption.count(". ") == 0  # one sentence
    captions = dict(zip(names, (c for _, c in written), strict=True))
    error = captions["circle_feasible_nominal_position_error.png"]
    assert "lowest at t = 2 s: fast" in error and "on average over the episode: steady" in error
    assert "fast has the lowest" in captions["circle_feasible_nominal_trajectories.png"]
    assert plotting.sweep_figures(fake_sweep, tmp_path / "again") == [
        tmp_path / "again" / n for n in names
    ]


def test_the_trajectory_figure_zooms_on_the_first_seconds_with_the_legend_outside(fake_sweep):
    cells = fake_sweep.cells
    fig = plotting._trajectory_figure(cells, fake_sweep.time, "circle")
    whole, zoom = fig.axes
    assert not whole.get_legend() and not zoom.get_legend() and len(fig.legends) == 1
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["reference", "fast", "steady", "start (robot)"]
    n = plotting._zoom_steps(fake_sweep.time)
    assert fake_sweep.time[n - 1] == pytest.approx(plotting.ZOOM_SECONDS)
    shown = np.concatenate([cells[0].reference_path[:n], cells[0].traces[:, 0]])
    pad = 0.15 * np.max(np.ptp(shown, axis=0))
    # the zoom frames the first seconds (the x range may widen for the equal aspect)
    assert zoom.get_ylim()[0] <= shown[:, 1].min() and zoom.get_ylim()[1] >= shown[:, 1].max()
    assert zoom.get_xlim()[1] - zoom.get_xlim()[0] < np.ptp(whole.get_xlim())
    assert zoom.get_ylim()[1] <= shown[:, 1].max() + pad + 1e-9
    for line in zoom.get_lines()[1:-1]:  # the controllers' traces, reference and starts aside
        assert len(line.get_xdata()) == n
    assert {ax.get_xlabel() for ax in fig.axes} == {"x (m)"}
    assert {ax.get_ylabel() for ax in fig.axes} == {"y (m)"}
    matplotlib.pyplot.close(fig)


@pytest.mark.parametrize(("attr", "unit"), [(c[0], c[1]) for c in plotting.CURVES])
def test_the_curves_have_units_and_the_legend_right_of_the_axes(fake_sweep, attr, unit):
    _, label, _, scale, yscale, _ = next(c for c in plotting.CURVES if c[0] == attr)
    fig = plotting._curve_figure(fake_sweep.cells, fake_sweep.time, attr, label, scale,
                                 yscale, "circle")  # fmt: skip
    fig.canvas.draw()
    (ax,) = fig.axes
    assert ax.get_xlabel() == "t (s)" and ax.get_ylabel() == unit and "(" in unit
    assert ax.get_legend().get_bbox_to_anchor().x0 > ax.get_window_extent().x1 - 1
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), scale * 0.1)
    matplotlib.pyplot.close(fig)


def test_the_effort_axis_names_both_units():
    labels = {c[0]: c[1] for c in plotting.CURVES}
    assert labels["mean_effort_rate"] == "mean v² + ω² (m²/s², rad²/s²)"
    assert labels["mean_position_error"] == "mean position error (mm)"


def entry(ratio: float, low: float, high: float) -> dict[str, float]:
    return {"ratio": ratio, "low": low, "high": high, "n": 8, "robots": 8}


def row(scenario: str, ratios: dict, variant: str = "feasible", zero=(), reference="circle"):
    """A row of the new ``comparison.ratio_rows`` form."""
    names = list(dict.fromkeys(["smc", "kanayama", "hybrid", "td3", "pd", *ratios]))
    return {
        "reference": reference,
        "variant": variant,
        "scenario": scenario,
        "metric": "rmse",
        "values": {c: {"mean": 0.01, "ci95": 0.001, "n": 8, "robots": 8} for c in names},
        "ratio": ratios,
        "baseline": {c: "kanayama" if c != "kanayama" else "smc" for c in names},
        "numerical_zero": list(zero),
    }


@pytest.fixture
def rows() -> list[dict]:
    return [
        row("nominal", {"smc": entry(1.02, 0.99, 1.04), "kanayama": entry(0.98, 0.975, 0.99),
                        "hybrid": entry(1.05, 0.99, 1.11), "td3": entry(7.1, 6.5, 7.7)}),
        row("lag", {"smc": entry(1.01, 0.995, 1.05), "kanayama": entry(0.99, 0.96, 1.0),
                    "hybrid": entry(1.28, 1.2, 1.36), "td3": entry(6.9, 6.0, 7.8)}, zero=["pd"]),
        row("noise", {"smc": entry(1.0, 0.98, 1.02), "kanayama": entry(1.0, 0.98, 1.02),
                      "hybrid": entry(1.1, math.nan, math.nan), "td3": entry(7.3, 7.0, 7.6)}),
    ]  # fmt: skip


def test_the_ratio_figures_error_bars_are_the_rows_intervals(rows):
    fig = report_figures.ratio_plot(rows, "circle")
    fig.canvas.draw()
    (ax,) = fig.axes
    bars = {c.get_label(): c for c in ax.containers}
    assert list(bars) == ["smc", "kanayama", "hybrid", "td3", "pd"]  # every one in the legend
    assert len(bars["pd"].lines[0].get_xdata()) == 0  # numerical zero: a cross at 1 instead
    for name in ("smc", "kanayama"):
        (segments,) = [lc.get_segments() for lc in bars[name].lines[2]]
        got = [(s[0][1], s[1][1]) for s in segments]
        want = [(r["ratio"][name]["low"], r["ratio"][name]["high"]) for r in rows]
        np.testing.assert_allclose(got, want)
        np.testing.assert_allclose(
            bars[name].lines[0].get_ydata(), [r["ratio"][name]["ratio"] for r in rows]
        )
    # no interval (fewer than two robots): a marker without a bar
    segments = bars["hybrid"].lines[2][0].get_segments()
    assert segments[2][0][1] == segments[2][1][1] == pytest.approx(1.1)
    # td3, above the clip: no marker on the scale, its value and CI written at the top edge
    assert len(bars["td3"].lines[0].get_xdata()) == 0
    texts = [t.get_text() for t in ax.texts]
    assert "7.10\n[6.50, 7.70]" in texts and "7.30\n[7.00, 7.60]" in texts
    assert ax.get_ylim()[1] < 2.0 and ax.get_ylim()[0] > 0.9  # the ratios near 1 readable
    assert any(list(line.get_ydata()) == [1.0, 1.0] for line in ax.get_lines())  # the line at 1
    assert ax.get_legend().get_bbox_to_anchor().x0 > ax.get_window_extent().x1 - 1
    assert [t.get_text() for t in ax.get_xticklabels()] == ["nominal", "lag", "noise"]
    matplotlib.pyplot.close(fig)


def test_the_ratio_figure_is_written_with_its_caption(rows, tmp_path):
    ((path, caption),) = report_figures.ratio_figures(rows, tmp_path)
    assert path == tmp_path / "ratios_rmse_circle_feasible.png"
    assert path.read_bytes()[:8] == PNG
    assert "ratios above 2 (td3) sit at the top edge" in caption
    assert "the highest on the scale is hybrid's in lag, 1.28" in caption
    near = [{**r, "ratio": {c: e for c, e in r["ratio"].items() if c != "td3"}} for r in rows]
    _, caption = report_figures.ratio_figure(near, tmp_path / "near.png", "near")
    assert "top edge" not in caption and "the highest on the scale is hybrid's in lag" in caption


def test_clipped_values_of_one_scenario_are_written_one_below_the_other(rows):
    rows[1]["ratio"]["smc"] = entry(2.5, 2.2, 2.8)  # a second ratio above the clip in lag
    fig = report_figures.ratio_plot(rows, "circle")
    (ax,) = fig.axes
    offsets = {t.get_text().split("\n")[0]: t.xyann[1] for t in ax.texts}
    assert offsets["6.90"] != offsets["2.50"]  # lag: stacked, not on top of each other
    assert offsets["7.10"] == offsets["7.30"]  # one per scenario: the same height
    matplotlib.pyplot.close(fig)


def test_the_weakest_cell_is_the_one_with_the_highest_ratio(rows):
    assert report_figures.weakest_cell(rows, "hybrid") == ("circle", "lag")
    assert report_figures.weakest_cell(rows, "kanayama") == ("circle", "noise")
    other = [
        *rows,
        row("heavy", {"hybrid": entry(3.0, 2.0, 4.0)}, variant="paper"),
        row("heavy", {"hybrid": entry(math.nan, math.nan, math.nan)}),
        row("nominal", {"hybrid": entry(1.2, 1.1, 1.3)}, reference="figure_eight"),
    ]
    assert report_figures.weakest_cell(other, "hybrid") == ("circle", "lag")  # feasible only
    assert report_figures.weakest_cell(other, "hybrid", "paper") == ("circle", "heavy")
    assert report_figures.weakest_cell(rows, "pd") is None  # numerical zero: no ratio


@pytest.fixture(scope="module")
def tiny_sweep() -> evaluation.SweepResult:
    return evaluation.sweep(
        {n: REGISTRY[n]() for n in ("smc", "hybrid-fixed")},
        references=("circle",),
        variants=("feasible",),
        scenarios=("nominal", "lag"),
        robots=3,
        duration=1.0,
    )


@pytest.mark.slow
def test_the_gains_figures_cover_nominal_and_the_weakest_cell_a_stress_cell(tiny_sweep, tmp_path):
    assert report_figures.fixed_pool(tiny_sweep, "hybrid-fixed") == ["smc"]
    hand = [row("nominal", {"hybrid-fixed": entry(1.01, 1.0, 1.02)}),
            row("lag", {"hybrid-fixed": entry(1.3, 1.2, 1.4)})]  # fmt: skip
    written = report_figures.gain_figures_with_captions(
        REGISTRY["hybrid-fixed"](), "hybrid-fixed", tiny_sweep, tmp_path, rows=hand
    )
    assert [p.name for p, _ in written] == [
        "hybrid_gains_circle_nominal.png",
        "hybrid_gains_circle_lag.png",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p, _ in written)
    for path, caption in written:
        assert path.read_bytes()[:8] == PNG and caption.endswith(".")
    assert "highest" not in written[0][1]
    assert (
        "(feasible, lag) cell, where its ratio of mean RMSE to the best fixed baseline "
        "(kanayama) is 1.30 [1.20, 1.40], the highest of the feasible cells"
    ) in written[1][1]


@pytest.mark.slow
def test_the_traced_rollout_is_the_sweeps_first_robot_under_the_stress_plant(tiny_sweep):
    """The gains figure's rollout of a stress cell is the sweep's own robot 0, on the lag's
    true plant: its path equals the sweep's trace, and differs from the nominal plant's."""
    by_key = comparison.cells_by_key(tiny_sweep)
    controller = REGISTRY["hybrid-fixed"]()
    robot = report_figures.RobotParams()
    paths = {}
    for scenario in ("nominal", "lag"):
        tr = report_figures._trace_robot_zero(controller, tiny_sweep, "circle", scenario, robot)
        paths[scenario] = np.asarray(tr.rollout.pose[0, :, :2])
        sweep_trace = by_key[("hybrid-fixed", "circle", "feasible", scenario)].traces[0]
        np.testing.assert_allclose(paths[scenario], sweep_trace, atol=1e-5)
    assert np.max(np.abs(paths["lag"] - paths["nominal"])) > 1e-3
