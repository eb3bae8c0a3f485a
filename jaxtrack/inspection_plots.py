"""Figures of what a hybrid controller does (:mod:`jaxtrack.inspection`).

Each function draws one idea into a new matplotlib figure and returns it; none chooses a
backend. Robots that diverged are left out of every average.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from jaxtrack.controllers.structures import GAIN_FIELDS
from jaxtrack.inspection import GAIN_LABELS, GAIN_SLICES, Trace, binned
from jaxtrack.metrics import LYAPUNOV_BOUND

#: Panel titles of the gain groups (eq. 14, 32).
GROUP_TITLES = {
    "kp": "PD proportional gains Kp (eq. 14)",
    "kd": "PD derivative gains Kd (eq. 14)",
    "lam": "SMC slopes lambda (eq. 25)",
    "eta": "SMC switching gains eta (eq. 29)",
    "logits": "fusion weights softmax(alpha) (eq. 32)",
}
WEIGHT_LABELS = ("w_TD3 (PD)", "w_NNFZ", "w_SMC")


def _np(x: Any) -> np.ndarray:
    return np.asarray(x, np.float64)


def _spans(ax: Any, t: np.ndarray, mask: np.ndarray, color: str, label: str) -> None:
    """Shade the time intervals where ``mask`` holds (one legend entry)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(
            t[a],
            t[min(b, len(t) - 1)],
            color=color,
            alpha=0.25,
            lw=0,
            label=label if i == 0 else None,
        )


def trajectory_figure(tr: Trace, baseline: Any, baseline_name: str, robot: int = 0) -> Any:
    """x-y path of one robot: the reference, the hybrid and ``baseline`` (a Rollout with
    the same draws)."""
    fig, ax = plt.subplots(figsize=(8, 5))
    ref = _np(tr.rollout.reference[robot])
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
    # the baseline wide and light underneath, the hybrid thin on top: where the two paths
    # coincide, both stay visible
    for pose, name, color, width, alpha, z in (
        (_np(baseline.pose[robot]), f"{baseline_name} (best fixed-gain)", "C1", 4.0, 0.45, 2),
        (_np(tr.rollout.pose[robot]), "hybrid (learned)", "C0", 1.2, 1.0, 3),
    ):
        ax.plot(pose[:, 0], pose[:, 1], color=color, lw=width, alpha=alpha, zorder=z, label=name)
        ax.plot(pose[0, 0], pose[0, 1], "o", color=color, ms=5, zorder=z)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.set_title("path over the reference (dots: start)")
    fig.tight_layout()
    return fig


def gains_over_time(tr: Trace, robot: int = 0, large_error: float = 0.1) -> Any:
    """The 10 gains and 3 fusion weights one robot used over time, with the force
    impulses and the samples of position error above ``large_error`` (m) shaded."""
    t = _np(tr.rollout.time)
    g = _np(tr.gains[robot])
    force = _np(tr.force[robot]) > 0
    large = _np(tr.rollout.position_error[robot]) > large_error
    fig, axes = plt.subplots(len(GAIN_FIELDS), 1, figsize=(10.5, 11), sharex=True)
    for ax, name in zip(axes, GAIN_FIELDS, strict=True):
        sl = GAIN_SLICES[name]
        values = _np(tr.weights[robot]) if name == "logits" else g[:, sl]
        labels = WEIGHT_LABELS if name == "logits" else GAIN_LABELS[sl]
        for j in range(values.shape[1]):
            ax.plot(t, values[:, j], lw=1.1, label=labels[j])
        _spans(ax, t, force, "red", "force impulse")
        _spans(ax, t, large, "grey", f"|e_p| > {large_error} m")
        ax.set_title(GROUP_TITLES[name], fontsize=9)
        ax.set_ylabel("weight (-)" if name == "logits" else "gain (units in legend)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # off the curves
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def gains_vs_state(tr: Trace, bins: int = 12) -> Any:
    """Each gain (rows: groups) against |e| = |(e1, e2, e3)|, e3 and the reference
    curvature, as the binned mean over every robot and sample."""
    keep = ~_np(tr.rollout.diverged).astype(bool)
    err = _np(tr.rollout.error)[keep]
    states = (
        (np.linalg.norm(err, axis=-1), "|e| (m, rad mixed)"),
        (err[..., 2], "e3 (rad)"),
        (_np(tr.curvature)[keep], "reference curvature w_d/v_d (1/m)"),
    )
    fig, axes = plt.subplots(len(GAIN_FIELDS), 3, figsize=(12, 13), sharex="col")
    for row, name in enumerate(GAIN_FIELDS):
        sl = GAIN_SLICES[name]
        values = _np(tr.weights)[keep] if name == "logits" else _np(tr.gains)[keep][..., sl]
        labels = WEIGHT_LABELS if name == "logits" else GAIN_LABELS[sl]
        for col, (x, xlabel) in enumerate(states):
            ax = axes[row, col]
            centres, means, _ = binned(x, values, bins)
            for j in range(means.shape[1]):
                ax.plot(centres, means[:, j], "o-", ms=3, lw=1, label=labels[j])
            ax.set_ylabel("weight (-)" if name == "logits" else "gain (units in legend)")
            if col == 0:
                ax.legend(fontsize=7)
            if row == len(GAIN_FIELDS) - 1:
                ax.set_xlabel(xlabel)
            ax.set_title(
                f"{GROUP_TITLES[name].split(' (')[0]} vs {xlabel.split(' (')[0]}", fontsize=8
            )
    fig.suptitle(
        f"binned mean over {int(keep.sum())} robots and all samples ({bins} equal-count bins)"
    )
    fig.tight_layout()
    return fig


def gains_by_group(groups: Mapping[str, Trace], title: str) -> Any:
    """Mean gain (and fusion weight) per group of runs (e.g. per scenario, or far vs
    near starts), with the standard deviation over robots and samples as error bars."""
    names = list(groups)
    fig, axes = plt.subplots(1, len(GAIN_FIELDS), figsize=(15, 3.8))
    width = 0.8 / len(names)
    for ax, field in zip(axes, GAIN_FIELDS, strict=True):
        sl = GAIN_SLICES[field]
        labels = WEIGHT_LABELS if field == "logits" else GAIN_LABELS[sl]
        for i, name in enumerate(names):
            tr = groups[name]
            keep = ~_np(tr.rollout.diverged).astype(bool)
            v = _np(tr.weights)[keep] if field == "logits" else _np(tr.gains)[keep][..., sl]
            v = v.reshape(-1, v.shape[-1])
            x = np.arange(v.shape[1]) + (i - (len(names) - 1) / 2) * width
            ax.bar(x, v.mean(0), width, yerr=v.std(0), capsize=2, label=name)
        ax.set_xticks(np.arange(len(labels)))
        ax.set_xticklabels([lab.split(" ")[0] for lab in labels], fontsize=8)
        ax.set_xlabel("gain" if field != "logits" else "layer")
        ax.set_ylabel("weight (-)" if field == "logits" else "gain (units in the label)")
        ax.set_title(GROUP_TITLES[field].split(" (")[0], fontsize=9)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _mf(centre: float, width: float, x: np.ndarray) -> np.ndarray:
    return np.exp(-((x - centre) ** 2) / (2 * width**2))


INPUT_NAMES = ("e1 / 0.3 m", "e2 / 0.3 m", "e3 / 0.5 rad")
CHANNELS = ("v", "w")


def membership_figure(tr: Trace, robot: int = 0) -> Any:
    """The Gaussian membership functions (eq. 18) of each channel's inputs, pre-trained
    (dashed) and after one robot's online adaptation (solid)."""
    rules = tr.rules
    fig, axes = plt.subplots(2, rules.n_in, figsize=(5 * rules.n_in, 6), squeeze=False)
    x = np.linspace(-2.0, 2.0, 401)
    c0, w0 = _np(tr.premise_before.centres), _np(tr.premise_before.widths)
    c1, w1 = _np(tr.premise_after.centres[robot]), _np(tr.premise_after.widths[robot])
    for ch in range(2):
        for i in range(rules.n_in):
            ax = axes[ch, i]
            for m in range(rules.n_mfs):
                color = f"C{m}"
                ax.plot(x, _mf(c0[ch, i, m], w0[ch, i, m], x), "--", color=color, lw=1)
                ax.plot(x, _mf(c1[ch, i, m], w1[ch, i, m], x), "-", color=color, lw=1.3)
            ax.set_xlabel(f"scaled input {INPUT_NAMES[rules.inputs[ch][i]]} (-)")
            ax.set_ylabel("membership mu (-)")
            ax.set_title(
                f"channel {CHANNELS[ch]}, input {INPUT_NAMES[rules.inputs[ch][i]]}", fontsize=9
            )
    axes[0, 0].plot([], [], "k--", label="pre-trained")
    axes[0, 0].plot([], [], "k-", label=f"after adaptation (robot {robot})")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def consequent_figure(tr: Trace, robot: int = 0) -> Any:
    """Each rule's constant consequent ``p_j0`` (eq. 21) on the 2-input grid, pre-trained
    and after one robot's online adaptation, per channel (a ``channel`` rule base)."""
    rules = tr.rules
    if rules.n_in != 2:
        raise ValueError(f"consequent_figure draws 2-input grids, this rule base has {rules.n_in}.")
    n = rules.n_mfs
    before = _np(tr.consequents_before)[:, 0].reshape(2, n, n)
    after = _np(tr.consequents_after[robot])[:, 0].reshape(2, n, n)
    fig, axes = plt.subplots(2, 3, figsize=(12, 7))
    for ch in range(2):
        lim = max(np.abs(before[ch]).max(), np.abs(after[ch]).max())
        panels = (
            (before[ch], "pre-trained", lim),
            (after[ch], "after adaptation", lim),
            (after[ch] - before[ch], "change", None),
        )
        for col, (grid, name, lm) in enumerate(panels):
            ax = axes[ch, col]
            lm = np.abs(grid).max() if lm is None else lm
            im = ax.imshow(grid, origin="lower", cmap="coolwarm", vmin=-lm, vmax=lm)
            ax.set_xlabel(f"MF index of {INPUT_NAMES[rules.inputs[ch][1]]} (0 = most negative)")
            ax.set_ylabel(f"MF index of {INPUT_NAMES[rules.inputs[ch][0]]}")
            ax.set_title(f"channel {CHANNELS[ch]}: p_j0, {name}", fontsize=9)
            fig.colorbar(im, ax=ax, label="consequent (scaled output, -)")
    fig.tight_layout()
    return fig


def firing_figure(tr: Trace, robot: int = 0) -> Any:
    """Which rules fire along one robot's rollout: normalised activation (eq. 20) of each
    rule over time, per channel."""
    t = _np(tr.rollout.time)
    f = _np(tr.firing[robot])
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for ch, ax in enumerate(axes):
        im = ax.imshow(
            f[:, ch].T,
            aspect="auto",
            origin="lower",
            extent=(t[0], t[-1], -0.5, f.shape[-1] - 0.5),
            cmap="viridis",
            vmin=0,
            vmax=1,
        )
        ax.set_ylabel("rule index j (-)")
        ax.set_title(f"channel {CHANNELS[ch]}: normalised firing strength wbar_j", fontsize=9)
        fig.colorbar(im, ax=ax, label="wbar_j (-)")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def lyapunov_figure(tr: Trace, robots: int = 4, bound: float = LYAPUNOV_BOUND) -> Any:
    """Eq. 33's ``V`` along the first ``robots`` rollouts (left) and ``|e|`` against the
    ultimate bound of eq. 36 (right)."""
    t = _np(tr.rollout.time)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4))
    n = min(robots, tr.lyapunov.shape[0])
    for r in range(n):
        a.semilogy(t, np.maximum(_np(tr.lyapunov[r]), 1e-12), lw=1, label=f"robot {r}")
        b.semilogy(t, np.linalg.norm(_np(tr.rollout.error[r]), axis=-1), lw=1, label=f"robot {r}")
    a.axhline(0.5 * bound**2, color="k", ls="--", lw=1, label="V on the bound, s = 0")
    b.axhline(bound, color="k", ls="--", lw=1, label=f"ultimate bound {bound}")
    a.set_ylabel("V (eq. 33, mixed units)")
    b.set_ylabel("|e| = |(e1, e2, e3)| (m, rad mixed)")
    for ax in (a, b):
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=8)
    a.set_title("Lyapunov candidate V = (s.s + e.e)/2", fontsize=9)
    b.set_title("tracking error against the ultimate bound of eq. 36", fontsize=9)
    fig.tight_layout()
    return fig
