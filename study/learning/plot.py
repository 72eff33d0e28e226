"""Plots of a learned trajectory, like the paper's Fig. 8(b): demos, GMR mean and a +-2 sigma tube.

Plot functions take an ``ax`` and import matplotlib lazily (Agg backend for files), so the numerics
never depend on it.  Figures are built without pyplot, so saving one never touches a GUI.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from study.learning.trajectory import LearnedTrajectory

__all__ = ["plot_demos_xy", "plot_time_series", "save_learning_figure", "tube_xy"]

_AXES = ("x", "y", "z")
_MAX_DRAWN = 2000  # points drawn per demo: a 1 kHz demo is thinned by a stride, which a plot cannot show anyway


def _thin(demo: np.ndarray) -> np.ndarray:
    step = max(1, -(-len(demo) // _MAX_DRAWN))
    return demo[::step] if step > 1 else demo


def tube_xy(model: LearnedTrajectory, factor: float = 2.0) -> np.ndarray:
    """Outline of the ``factor``-sigma tube in the x-y plane, shape (2 m, 2), mm.

    At each step the tube's half-width is ``factor * sqrt(n^T Sigma_xy n)`` along the in-plane normal
    ``n`` of the mean path.
    """
    xy = model.mean_mm[:, :2]
    tangent = np.gradient(xy, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-12, tangent / np.maximum(norm, 1e-12), [1.0, 0.0])
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    sd = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", normal, model.cov_mm2[:, :2, :2], normal), 0.0))
    left = xy + factor * sd[:, None] * normal
    right = xy - factor * sd[:, None] * normal
    return np.vstack([left, right[::-1]])


def plot_demos_xy(ax: Any, model: LearnedTrajectory, demos: Sequence[np.ndarray] = (), *, factor: float = 2.0) -> Any:
    """Top view (x-y, mm): demos in grey, the ``factor``-sigma tube and the GMR mean X_d.

    Parameters
    ----------
    ax : matplotlib Axes
    model : LearnedTrajectory
    demos : sequence of ndarray, each shape (T_i, 4)
        ``t_s x_mm y_mm z_mm`` rows (valid samples).
    """
    for i, d in enumerate(map(_thin, demos)):
        ax.plot(d[:, 1], d[:, 2], color="0.6", lw=0.8, label="demonstrations" if i == 0 else None)
    ax.fill(*tube_xy(model, factor).T, color="tab:blue", alpha=0.25, lw=0, label=f"±{factor:g}σ")
    ax.plot(model.mean_mm[:, 0], model.mean_mm[:, 1], color="tab:red", lw=1.8, label="GMR $X_d$")
    ax.plot(*model.mean_mm[0, :2], "o", color="red", ms=5)
    ax.plot(*model.mean_mm[-1, :2], "o", mfc="white", mec="k", ms=5)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize="small")
    return ax


def plot_time_series(
    axes: Sequence[Any], model: LearnedTrajectory, demos: Sequence[np.ndarray] = (), *, factor: float = 2.0
) -> None:
    """x, y, z against normalised time on three axes: demos, mean and the ``factor``-sigma band."""
    std = model.std_mm
    for k, ax in enumerate(axes):
        for d in map(_thin, demos):
            t = d[:, 0] - d[0, 0]
            span = t[-1] if t[-1] > 0 else 1.0
            ax.plot(t / span * model.mean_duration_s, d[:, k + 1], color="0.6", lw=0.6)
        ax.fill_between(
            model.t_s,
            model.mean_mm[:, k] - factor * std[:, k],
            model.mean_mm[:, k] + factor * std[:, k],
            color="tab:blue",
            alpha=0.25,
            lw=0,
        )
        ax.plot(model.t_s, model.mean_mm[:, k], color="tab:red", lw=1.5)
        ax.set_ylabel(f"{_AXES[k]} (mm)")
    axes[-1].set_xlabel("normalised time (s)")


def save_learning_figure(
    path: str | Path, model: LearnedTrajectory, demos: Sequence[np.ndarray] = (), *, title: str = ""
) -> Path:
    """Write a PNG: top view with the tube (left) and x, y, z against time (right); returns the path."""
    from matplotlib.figure import Figure  # a bare Figure renders with Agg; pyplot's global state is untouched

    fig = Figure(figsize=(11, 5), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.2, 1))
    plot_demos_xy(fig.add_subplot(grid[:, 0]), model, demos)
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    plot_time_series(axes, model, demos)
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
