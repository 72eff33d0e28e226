"""Putting demonstrations of different durations and speeds on one time axis.

Two ways, both of which only re-time the recorded samples -- no position is ever interpolated:

* :func:`normalise_time` (the default in :func:`study.learning.learn_trajectory`): each demo's valid
  samples get the phase ``(t - t_first) / (t_last - t_first)`` in [0, 1], scaled to the mean duration,
  so every demo starts at 0 and ends at the mean duration.
* :func:`dtw_path` / :func:`dtw_align`: dynamic time warping of each demo's positions against a
  reference demo; every sample takes the (mean) time of the reference samples it is matched to.

There is no dynamic time warping in numpy or scipy, hence the small implementation here (the
accumulated-cost recurrence is vectorised over anti-diagonals).
"""

from __future__ import annotations

import numpy as np

__all__ = ["dtw_align", "dtw_path", "normalise_time", "subsample_uniform"]


def normalise_time(t_s: np.ndarray, duration_s: float) -> np.ndarray:
    """Map sample times to phase in [0, 1] times ``duration_s``.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Increasing sample times of one demo's valid samples, s.
    duration_s : float
        The common duration (the mean over demos), s.

    Returns
    -------
    t_norm_s : ndarray, shape (n,)
        ``(t - t[0]) / (t[-1] - t[0]) * duration_s``.
    """
    t_s = np.asarray(t_s, dtype=float)
    span = t_s[-1] - t_s[0]
    if not span > 0:
        raise ValueError(f"a demo needs a positive duration to be normalised, got {span!r} s")
    return (t_s - t_s[0]) / span * duration_s


def subsample_uniform(t_s: np.ndarray, max_samples: int) -> np.ndarray:
    """Indices of at most ``max_samples`` samples, the ones nearest a uniform time grid.

    A grid time that falls in a gap selects the sample at the gap's edge, which is then used once
    (duplicates are dropped): gaps stay gaps.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Increasing sample times.
    max_samples : int

    Returns
    -------
    index : ndarray of int, shape (<= max_samples,)
        Increasing indices into ``t_s``.
    """
    n = t_s.size
    if n <= max_samples:
        return np.arange(n)
    grid = np.linspace(t_s[0], t_s[-1], max_samples)
    right = np.clip(np.searchsorted(t_s, grid), 1, n - 1)
    left = right - 1
    nearest = np.where(grid - t_s[left] <= t_s[right] - grid, left, right)
    return np.unique(nearest)


def dtw_path(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Dynamic time warping of two sequences of points (Euclidean local cost).

    Parameters
    ----------
    a : ndarray, shape (n, k)
    b : ndarray, shape (m, k)

    Returns
    -------
    path : ndarray of int, shape (p, 2)
        Matched index pairs ``(i, j)``, from ``(0, 0)`` to ``(n - 1, m - 1)``, monotone.
    cost : float
        Accumulated cost along the path (the units of ``a``).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    n, m = a.shape[0], b.shape[0]
    C = np.sqrt(np.maximum((a * a).sum(1)[:, None] - 2.0 * a @ b.T + (b * b).sum(1)[None, :], 0.0))
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for s in range(2, n + m + 1):  # anti-diagonal i + j = s (1-based): its cells depend on s-1, s-2 only
        i = np.arange(max(1, s - m), min(n, s - 1) + 1)
        j = s - i
        D[i, j] = C[i - 1, j - 1] + np.minimum(np.minimum(D[i - 1, j - 1], D[i - 1, j]), D[i, j - 1])
    i, j = n, m
    path = [(n - 1, m - 1)]
    while (i, j) != (1, 1):
        steps = ((i - 1, j - 1), (i - 1, j), (i, j - 1))
        i, j = min(steps, key=lambda ij: D[ij])
        path.append((i - 1, j - 1))
    return np.array(path[::-1], dtype=np.intp), float(D[n, m])


def dtw_align(points: np.ndarray, reference_points: np.ndarray, reference_t_s: np.ndarray) -> np.ndarray:
    """Re-time a demo onto a reference demo's time axis by DTW.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        The demo's valid positions, mm.
    reference_points : ndarray, shape (m, 3)
        The reference demo's valid positions, mm.
    reference_t_s : ndarray, shape (m,)
        The reference's (normalised) times, s.

    Returns
    -------
    t_s : ndarray, shape (n,)
        For each of the demo's samples, the mean time of the reference samples DTW matched it to.
    """
    path, _ = dtw_path(points, reference_points)
    matched_t = np.asarray(reference_t_s, dtype=float)[path[:, 1]]
    sums = np.bincount(path[:, 0], weights=matched_t, minlength=points.shape[0])
    counts = np.bincount(path[:, 0], minlength=points.shape[0])
    return sums / counts
