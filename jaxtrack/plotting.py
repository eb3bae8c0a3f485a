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


def sweep_figures(result, directory: Path, scenario: str = "nominal") -> list[Path]:
    """For each reference and variant: trajectories over the reference, mean position
    and orientation error over time, mean control effort rate over time."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if scenario not in result.config["scenarios"]:
        scenario = result.config["scenarios"][0]
    written = []
    t = result.time
    for reference in result.config["references"]:
        for variant in result.config["variants"]:
            cells = _cells(result, reference, variant, scenario)
            stem = f"{reference}_{variant}_{scenario}"
            fig, ax = plt.subplots(figsize=(6, 5))
            ax.plot(*cells[0].reference_path.T, "k--", lw=1.5, label="reference")
            for i, cell in enumerate(cells):
                for j, trace in enumerate(cell.traces):
                    ax.plot(
                        *trace.T,
                        color=f"C{i}",
                        lw=0.8,
                        alpha=0.8,
                        label=cell.controller if j == 0 else None,
                    )
            ax.set(
                xlabel="x (m)",
                ylabel="y (m)",
                aspect="equal",
                title=f"{reference} ({variant}, {scenario}): trajectories",
            )
            ax.legend(fontsize=8)
            written.append(_save(fig, directory / f"{stem}_trajectories.png"))
            for attr, label, name in [
                ("mean_position_error", "mean position error (m)", "position_error"),
                ("mean_heading_error", "mean |e3| (rad)", "orientation_error"),
                ("mean_effort_rate", "mean v² + w²", "effort"),
            ]:
                fig, ax = plt.subplots(figsize=(7, 3.5))
                for i, cell in enumerate(cells):
                    ax.plot(t, getattr(cell, attr), color=f"C{i}", lw=1, label=cell.controller)
                ax.set(xlabel="t (s)", ylabel=label, title=f"{reference} ({variant}, {scenario})")
                if attr == "mean_position_error":
                    ax.set_yscale("log")
                ax.legend(fontsize=8)
                written.append(_save(fig, directory / f"{stem}_{name}.png"))
    return written


def _save(fig, path: Path) -> Path:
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
