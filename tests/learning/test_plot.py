"""The +-2 sigma tube outline and the figure (matplotlib, no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from study.learning import GaussianMixture, LearnedTrajectory
from study.learning.plot import plot_demos_xy, save_learning_figure, tube_xy


def straight_model(sigma_mm: float) -> LearnedTrajectory:
    t = np.linspace(0.0, 10.0, 50)
    mean = np.column_stack([t * 3.0, np.full_like(t, 5.0), np.zeros_like(t)])
    cov = np.broadcast_to(np.diag([sigma_mm**2, sigma_mm**2, 0.01]), (t.size, 3, 3)).copy()
    g = GaussianMixture(priors=np.ones(1), means=np.zeros((1, 4)), covariances=np.eye(4)[None])
    return LearnedTrajectory(
        t_s=t, mean_mm=mean, cov_mm2=cov, gmm=g, mean_duration_s=10.0, durations_s=(10.0,), align="phase"
    )


def test_tube_half_width_is_two_sigma_across_the_path() -> None:
    outline = tube_xy(straight_model(0.7))
    m = 50
    np.testing.assert_allclose(outline[:m, 1], 5.0 + 1.4)  # the path runs along +x: the normal is +y
    np.testing.assert_allclose(outline[m:, 1], 5.0 - 1.4)
    np.testing.assert_allclose(outline[:m, 0], np.linspace(0.0, 30.0, m))


def test_figure_is_written(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    model = straight_model(0.5)
    demo = np.column_stack([model.t_s, model.mean_mm + 0.2])
    ax = Figure().add_subplot()
    plot_demos_xy(ax, model, [demo])
    assert len(ax.lines) == 4 and len(ax.patches) == 1
    path = save_learning_figure(tmp_path / "fig" / "gmr.png", model, [demo], title="test")
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 10_000
