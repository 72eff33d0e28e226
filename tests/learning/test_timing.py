"""Time normalisation, subsampling and DTW."""

from __future__ import annotations

import numpy as np
import pytest

from study.learning import dtw_align, dtw_path, normalise_time
from study.learning.timing import subsample_uniform


def brute_force_dtw(a: np.ndarray, b: np.ndarray) -> float:
    n, m = len(a), len(b)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            D[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    return float(D[n, m])


def test_normalise_time() -> None:
    t = np.array([2.0, 3.0, 4.5, 6.0])
    np.testing.assert_allclose(normalise_time(t, 10.0), [0.0, 2.5, 6.25, 10.0])
    with pytest.raises(ValueError, match="positive duration"):
        normalise_time(np.array([1.0, 1.0]), 5.0)


@pytest.mark.parametrize("seed, n, m", [(0, 7, 9), (1, 12, 5), (2, 1, 4), (3, 10, 10)])
def test_dtw_cost_matches_brute_force(seed: int, n: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
    path, cost = dtw_path(a, b)
    assert cost == pytest.approx(brute_force_dtw(a, b), rel=1e-12)
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (n - 1, m - 1)
    steps = np.diff(path, axis=0)
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(axis=1) >= 1)
    # the cost is the sum of local costs along the returned path
    assert cost == pytest.approx(np.linalg.norm(a[path[:, 0]] - b[path[:, 1]], axis=1).sum(), rel=1e-12)


def test_dtw_align_recovers_a_known_warp() -> None:
    """A demo that runs the same curve with a different speed profile is re-timed onto the reference."""
    s_ref = np.linspace(0.0, 1.0, 200)
    curve = lambda s: np.column_stack([40 * np.cos(3 * s), 30 * np.sin(3 * s), 5 * s])  # noqa: E731
    t_ref = s_ref * 20.0
    s_demo = np.linspace(0.0, 1.0, 150) ** 1.6  # slow start, fast end
    t_aligned = dtw_align(curve(s_demo), curve(s_ref), t_ref)
    np.testing.assert_allclose(t_aligned, s_demo * 20.0, atol=20.0 / 199 * 1.5)


def test_subsample_keeps_gaps() -> None:
    t = np.concatenate([np.arange(0, 5, 0.001), np.arange(8, 10, 0.001)])  # a 3 s gap
    idx = subsample_uniform(t, 100)
    assert idx.size <= 100 and np.all(np.diff(idx) > 0)
    picked = t[idx]
    assert not np.any((picked > 5.0) & (picked < 8.0))
    assert np.max(np.diff(picked[picked < 5.0])) < 0.11
    np.testing.assert_array_equal(subsample_uniform(t[:50], 100), np.arange(50))
