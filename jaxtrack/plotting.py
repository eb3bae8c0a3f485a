"""Figures shared by ``evaluate.py``, ``train.py`` (the learning curve) and the notebooks
(matplotlib).

Importing this module leaves matplotlib's backend alone, so a notebook keeps its inline
backend and shows :func:`trajectory_figure`. Programs that only write files (the CLIs) call
:func:`use_file_backend` first, so they need no display.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import chex
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from jaxtrack.checks import positive_int


def use_file_backend() -> None:
    """Switch matplotlib to its file-only backend (Agg): for programs that write figures
    without a display. Never call it in a notebook: it replaces the inline backend."""
    matplotlib.use("Agg")


def _cells(result, reference, variant, scenario):
    return [
        c
        for c in result.cells
        if (c.reference, c.variant, c.scenario) == (reference, variant, scenario)
    ]


#: Seconds of each trace the trajectory figure's zoom shows: the transient, where the robots
#: converge from their start offsets and the controllers differ.
ZOOM_SECONDS = 4.0
#: Time (s) at which the captions name the controller with the lowest mean error.
CAPTION_TIME = 2.0
#: The curves over time of :func:`sweep_figures`: (cell attribute, y label, file name, scale
#: to the label's unit, y scale, what the caption calls it).
CURVES = (
    (
        "mean_position_error",
        "mean position error (mm)",
        "position_error",
        1000.0,
        "log",
        "mean position error",
    ),
    (
        "mean_heading_error",
        "mean |heading error e3| (rad)",
        "orientation_error",
        1.0,
        "log",
        "mean |heading error|",
    ),
    (
        "mean_effort_rate",
        "mean v² + ω² (m²/s², rad²/s²)",
        "effort",
        1.0,
        "linear",
        "mean effort rate v² + ω²",
    ),
)


def sweep_figures(result, directory: Path, scenario: str = "nominal") -> list[Path]:
    """For each reference and variant: trajectories over the reference (whole path and the
    first :data:`ZOOM_SECONDS`), mean position and orientation error over time, mean control
    effort rate over time. The paths of :func:`sweep_figures_with_captions`."""
    return [path for path, _ in sweep_figures_with_captions(result, directory, scenario)]


def sweep_figures_with_captions(
    result, directory: Path, scenario: str = "nominal"
) -> list[tuple[Path, str]]:
    """:func:`sweep_figures`'s PNGs, each with a one-sentence caption computed from the
    sweep (what to see in it), as ``(path, caption)``. ``scenario`` falls back to the
    sweep's first when the sweep lacks it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if scenario not in result.config["scenarios"]:
        scenario = result.config["scenarios"][0]
    written = []
    for reference in result.config["references"]:
        for variant in result.config["variants"]:
            cells = _cells(result, reference, variant, scenario)
            stem = f"{reference}_{variant}_{scenario}"
            where = f"{reference} ({variant}, {scenario})"
            fig = _trajectory_figure(cells, result.time, where)
            written.append(
                (
                    _save(fig, directory / f"{stem}_trajectories.png"),
                    _trajectory_caption(cells, result.time, where),
                )
            )
            for attr, label, name, scale, yscale, what in CURVES:
                fig = _curve_figure(cells, result.time, attr, label, scale, yscale, where)
                written.append(
                    (
                        _save(fig, directory / f"{stem}_{name}.png"),
                        _curve_caption(cells, result.time, attr, what, where),
                    )
                )
    return written


def _zoom_steps(time: np.ndarray, seconds: float = ZOOM_SECONDS) -> int:
    """Samples of the first ``seconds`` (at least two)."""
    return max(2, int(np.searchsorted(np.asarray(time), seconds, side="right")))


def _trajectory_figure(cells, time: np.ndarray, where: str) -> Figure:
    """Two panels: the whole paths over the reference, and their first seconds; the legend
    below both."""
    fig, (whole, zoom) = plt.subplots(1, 2, figsize=(11, 5.4), layout="constrained")
    n = _zoom_steps(time)
    reference = np.asarray(cells[0].reference_path)
    for ax, steps in ((whole, None), (zoom, n)):
        ax.plot(*reference[:steps].T, "k--", lw=1.5, zorder=3, label="reference")
        for i, cell in enumerate(cells):
            for j, trace in enumerate(np.asarray(cell.traces)):
                ax.plot(
                    *trace[:steps].T,
                    color=f"C{i}",
                    lw=0.9 if steps else 0.8,
                    alpha=0.8,
                    label=cell.controller if j == 0 else None,
                )
        ax.set(xlabel="x (m)", ylabel="y (m)")
        # the zoom's limits are fixed (_frame): equal axes by the box, not the data limits
        ax.set_aspect("equal", adjustable="box" if steps else "datalim")
    starts = np.asarray(cells[0].traces)[:, 0]  # the same robots under every controller
    zoom.plot(*starts.T, "ko", ms=4, zorder=4, label="start (robot)")
    _frame(zoom, np.concatenate([reference[:n], starts]))
    whole.set_title(f"{where}: whole paths", fontsize=10)
    zoom.set_title(f"first {time[n - 1]:.0f} s: converging from the start offsets", fontsize=10)
    handles, labels = zoom.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 5), fontsize=8)
    return fig


def _frame(ax, points: np.ndarray, margin: float = 0.15) -> None:
    """Limit ``ax`` to the box around ``points`` (m), ``margin`` of its size added on each
    side: paths that leave it (a controller far off) are cut, not allowed to shrink the
    rest."""
    low, high = points.min(axis=0), points.max(axis=0)
    pad = margin * max(float(np.max(high - low)), 1e-3)
    ax.set_xlim(low[0] - pad, high[0] + pad)
    ax.set_ylim(low[1] - pad, high[1] + pad)


def _curve_figure(cells, time, attr, label, scale, yscale, where) -> Figure:
    """One mean curve per controller against time, the legend right of the axes."""
    fig, ax = plt.subplots(figsize=(8.5, 3.6), layout="constrained")
    for i, cell in enumerate(cells):
        ax.plot(time, scale * np.asarray(getattr(cell, attr)), color=f"C{i}", lw=1,
                label=cell.controller)  # fmt: skip
    ax.set(xlabel="t (s)", ylabel=label, title=where, yscale=yscale)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return fig


def _lowest_at(cells, time: np.ndarray, attr: str, t: float) -> str:
    """The controller whose ``attr`` curve is lowest at the sample nearest ``t``."""
    k = int(np.argmin(np.abs(np.asarray(time) - t)))
    return min(cells, key=lambda c: float(np.asarray(getattr(c, attr))[k])).controller


def _lowest_mean(cells, attr: str) -> str:
    """The controller whose ``attr`` curve has the lowest mean over the episode."""
    return min(cells, key=lambda c: float(np.mean(getattr(c, attr)))).controller


def _trajectory_caption(cells, time: np.ndarray, where: str) -> str:
    n = _zoom_steps(time)
    t = min(CAPTION_TIME, float(time[-1]))
    return (
        f"Paths of the first {len(cells[0].traces)} robots of each controller over the "
        f"{where} reference, whole (left) and their first {time[n - 1]:.0f} s (right), "
        "where the robots converge from their start offsets (dots) and the controllers "
        f"differ; {_lowest_at(cells, time, 'mean_position_error', t)} has the lowest mean "
        f"position error at t = {t:g} s."
    )


def _curve_caption(cells, time, attr: str, what: str, where: str) -> str:
    t = min(CAPTION_TIME, float(time[-1]))
    return (
        f"The {what} over the robots against time, {where}: the transient from the start "
        f"offsets, then the steady state; lowest at t = {t:g} s: "
        f"{_lowest_at(cells, time, attr, t)}, lowest on average over the episode: "
        f"{_lowest_mean(cells, attr)}."
    )


def _save(fig, path: Path) -> Path:
    if not fig.get_layout_engine():
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectory_figure(rollout, robots: int = 8, ax=None):
    """Quick look at a :class:`~jaxtrack.rollout.Rollout`: the paths of its first
    ``robots`` robots over the reference."""
    robots = positive_int(robots, "robots")
    try:
        chex.assert_rank([rollout.pose, rollout.reference], 3)
        chex.assert_equal_shape([rollout.pose, rollout.reference])
        chex.assert_axis_dimension(rollout.pose, 2, 3)
    except (AssertionError, AttributeError) as error:
        raise ValueError(
            "trajectory_figure needs a Rollout whose pose and reference are "
            f"(robots, steps, 3) arrays ({error})."
        ) from None
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    # Drawn on top of the robots' paths, which converge onto it.
    ax.plot(*np.asarray(rollout.reference[0, :, :2]).T, "k--", zorder=3, label="reference")
    for path in np.asarray(rollout.pose[:robots, :, :2]):
        ax.plot(*path.T, lw=0.8)
    ax.set(xlabel="x (m)", ylabel="y (m)", aspect="equal")
    ax.legend(fontsize=8)
    return ax


def plot_learning_curve(
    rows: list[dict[str, float]],
    path: Path,
    title: str,
    zero_action: dict[str, float] | None = None,
    selected_chunk: int | None = None,
) -> Path:
    """Mean episode return and validation RMSE against environment steps (PNG), with the
    validation RMSE of the zero action (``zero_action``, the structure's fixed-gain
    controller) as a dashed line and the selected model (the validation of chunk
    ``selected_chunk``, the best) as a star. Drawn on a bare
    :class:`matplotlib.figure.Figure`, so it neither needs nor changes a backend (a notebook
    that trains keeps its inline figures)."""
    steps = np.array([r["env_steps"] for r in rows])
    ret = np.array([r["mean_episode_return"] for r in rows])
    val = np.array([r.get("val_rmse", math.nan) for r in rows])
    fig = Figure(figsize=(7, 6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ok = np.isfinite(ret)
    ax1.plot(steps[ok], ret[ok], "-", lw=1.2)
    ax1.set_ylabel("mean episode return (reward units)")
    ax1.grid(alpha=0.3)
    ax1.set_title(title)
    for field, label in (("val_rmse_nominal", "nominal"), ("val_rmse_noise", "noise")):
        v = np.array([r.get(field, math.nan) for r in rows])
        ok = np.isfinite(v)
        if ok.any():
            ax2.plot(steps[ok], 1000 * v[ok], "o-", ms=3, label=label)
    ok = np.isfinite(val)
    if ok.any():
        ax2.plot(steps[ok], 1000 * val[ok], "k.-", lw=1.5, label="mean")
    if zero_action is not None:
        ax2.axhline(1000 * zero_action["val_rmse"], color="0.3", ls="--", label="zero action, mean")
    chosen = [
        r
        for r in rows
        if r.get("chunk") == selected_chunk and math.isfinite(r.get("val_rmse", math.nan))
    ]
    if chosen:
        ax2.plot(
            chosen[0]["env_steps"], 1000 * chosen[0]["val_rmse"], "*", ms=14, color="tab:red",
            label="selected model (best mean)",
        )  # fmt: skip
    if ok.any() or zero_action is not None:
        ax2.legend(loc="best", ncols=2, fontsize=8, framealpha=0.9)
    ax2.set_ylabel("validation RMSE (mm)")
    ax2.set_xlabel("environment steps (decision intervals)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path
