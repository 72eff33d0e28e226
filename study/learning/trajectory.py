"""The desired trajectory X_d(t) learned from demonstrations (paper Sec. II-D).

Pipeline of :func:`learn_trajectory`:

1. per demo, drop the samples flagged invalid (occluded tracker frames) -- they are excluded, never
   interpolated in;
2. put the demos on one time axis: phase in [0, 1] from each demo's first to last valid sample,
   scaled to the mean duration (``align="phase"``, the default), or additionally DTW-aligned to the
   demo of median duration (``align="dtw"``);
3. subsample each demo to at most ``max_samples_per_demo`` samples nearest a uniform time grid
   (a 1 kHz FRI recording of 25 s has 25,000 samples; 300 per demo describe the contour finely and
   keep fitting and BIC selection well under a second);
4. fit a GMM over ``[t, x, y, z]`` (eqs. 6--8), choosing K by BIC unless given;
5. regress ``X_d(t)`` and its conditional covariance by GMR (eqs. 9--11) on a uniform grid over
   ``[0, mean duration]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from study.learning.gmm import GaussianMixture, fit_gmm, n_parameters
from study.learning.gmr import gmr
from study.learning.timing import dtw_align, normalise_time, subsample_uniform

__all__ = ["ALIGN_METHODS", "LearnedTrajectory", "learn_trajectory", "select_components"]

logger = logging.getLogger(__name__)

ALIGN_METHODS = ("phase", "dtw")
DEFAULT_K_RANGE = (1, 20)


@dataclass(frozen=True, eq=False)
class LearnedTrajectory:
    """A learned desired trajectory with its uncertainty.

    Attributes
    ----------
    t_s : ndarray, shape (m,)
        Normalised time, s (0 to the mean demo duration).
    mean_mm : ndarray, shape (m, 3)
        ``X_d(t)``, the GMR conditional mean (eqs. 9--11), mm, in the demos' frame.
    cov_mm2 : ndarray, shape (m, 3, 3)
        Covariance of the conditional mixture at each ``t``, mm^2.
    gmm : GaussianMixture
        The mixture over ``[t_s, x_mm, y_mm, z_mm]``.
    mean_duration_s : float
        The common duration the demos were normalised to.
    durations_s : tuple of float
        Each demo's duration from its first to its last valid sample.
    align : str
        ``"phase"`` or ``"dtw"``.
    bic : dict of int to float
        BIC of each K tried (empty if K was given).
    demo_names : tuple of str
        Where each demo came from (paths relative to the data root, or labels).
    n_samples_used : tuple of int
        Samples of each demo that entered the fit (valid, after subsampling).
    n_invalid : tuple of int
        Samples of each demo excluded as invalid.
    settings : dict
        ``max_samples_per_demo``, ``rate_hz``, ``random_state``, ``reference_demo`` (DTW) ...
    """

    t_s: np.ndarray
    mean_mm: np.ndarray
    cov_mm2: np.ndarray
    gmm: GaussianMixture
    mean_duration_s: float
    durations_s: tuple[float, ...]
    align: str
    bic: dict[int, float] = field(default_factory=dict)
    demo_names: tuple[str, ...] = ()
    n_samples_used: tuple[int, ...] = ()
    n_invalid: tuple[int, ...] = ()
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def n_components(self) -> int:
        return self.gmm.n_components

    @property
    def std_mm(self) -> np.ndarray:
        """Per-axis standard deviation, shape (m, 3), mm."""
        return np.sqrt(np.maximum(np.diagonal(self.cov_mm2, axis1=1, axis2=2), 0.0))

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GMR mean (m, 3) mm and covariance (m, 3, 3) mm^2 at normalised times ``t_s`` (m,)."""
        return gmr(self.gmm.priors, self.gmm.means, self.gmm.covariances, np.asarray(t_s, dtype=float))


def select_components(
    data: np.ndarray, k_range: tuple[int, int] = DEFAULT_K_RANGE, *, random_state: int = 0, **fit_kwargs: Any
) -> tuple[GaussianMixture, dict[int, float]]:
    """Fit K = k_min .. k_max components and keep the fit with the lowest BIC.

    Parameters
    ----------
    data : ndarray, shape (n, d)
    k_range : (int, int)
        Inclusive range of K; K values the data cannot support (fewer than ``d + 1`` samples per
        component) are skipped.
    random_state : int

    Returns
    -------
    gmm : GaussianMixture
        The fit with the lowest BIC.
    bic : dict of int to float
        ``-2 n LL + p ln n`` for each K tried (``p`` from :func:`study.learning.gmm.n_parameters`).
    """
    n, d = data.shape
    k_lo, k_hi = int(k_range[0]), int(k_range[1])
    k_hi = min(k_hi, n // (d + 1))
    if k_lo < 1 or k_hi < k_lo:
        raise ValueError(
            f"no K in {tuple(k_range)} fits {n} samples in {d} dimensions (at most {n // (d + 1)} components)"
        )
    curve: dict[int, float] = {}
    best: GaussianMixture | None = None
    for k in range(k_lo, k_hi + 1):
        g = fit_gmm(data, k, random_state=random_state, **fit_kwargs)
        curve[k] = float(-2.0 * g.log_likelihood * n + n_parameters(k, d) * np.log(n))
        if best is None or curve[k] < curve[best.n_components]:
            best = g
    assert best is not None
    if best.n_components == k_hi and k_hi > k_lo:
        logger.warning(
            "BIC chose the largest K tried (%d); the curve may still be falling -- consider a wider k_range", k_hi
        )
    else:
        logger.info("BIC chose K=%d of %d..%d", best.n_components, k_lo, k_hi)
    return best, curve


def _check_demos(
    demos: Sequence[np.ndarray], valid: Sequence[np.ndarray] | None, names: Sequence[str]
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Validate the demos; returns per demo (t_s of valid samples, points_mm, n_invalid)."""
    if len(demos) < 2:
        raise ValueError(f"need at least 2 demonstrations to learn a trajectory, got {len(demos)}")
    if valid is not None and len(valid) != len(demos):
        raise ValueError(f"valid has {len(valid)} masks for {len(demos)} demos")
    out = []
    for i, demo in enumerate(demos):
        name = names[i]
        a = np.asarray(demo, dtype=float)
        if a.ndim != 2 or a.shape[1] != 4:
            raise ValueError(f"demo {name}: expected shape (T, 4) with columns t_s x_mm y_mm z_mm, got {a.shape}")
        mask = np.ones(a.shape[0], dtype=bool)
        if valid is not None:
            mask = np.asarray(valid[i], dtype=bool)
            if mask.shape != (a.shape[0],):
                raise ValueError(f"demo {name}: valid mask has shape {mask.shape}, expected ({a.shape[0]},)")
        bad = mask & ~np.all(np.isfinite(a), axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"demo {name}: {int(bad.sum())} sample(s) not flagged invalid hold NaN or infinite values, "
                f"first at row {row}; "
                "flag them invalid (valid = 0) so they are excluded"
            )
        t, p = a[mask, 0], a[mask, 1:]
        if t.size < 2:
            raise ValueError(f"demo {name}: has {t.size} valid sample(s); at least 2 are needed")
        if np.any(np.diff(t) <= 0):
            row = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise ValueError(
                f"demo {name}: time t_s does not increase after valid sample {row} ({t[row]!r} then {t[row + 1]!r} s)"
            )
        out.append((t, p, int((~mask).sum())))
    return out


def learn_trajectory(
    demos: Sequence[np.ndarray],
    n_components: int | None = None,
    *,
    valid: Sequence[np.ndarray] | None = None,
    names: Sequence[str] | None = None,
    align: str = "phase",
    max_samples_per_demo: int = 300,
    rate_hz: float = 50.0,
    k_range: tuple[int, int] = DEFAULT_K_RANGE,
    random_state: int = 0,
    reg_covar: float = 1e-6,
    tol: float = 1e-3,
) -> LearnedTrajectory:
    """Learn ``X_d(t)`` with GMM/GMR from demonstrations (paper Sec. II-D).

    Parameters
    ----------
    demos : sequence of array-like, each shape (T_i, 4)
        Columns ``t_s, x_mm, y_mm, z_mm``.
    n_components : int, optional
        Number of Gaussians; None chooses it by BIC over ``k_range``.
    valid : sequence of array-like of bool, each shape (T_i,), optional
        False for samples to exclude (occluded or out of volume; their positions may be NaN).
        Without it every sample must be finite.
    names : sequence of str, optional
        Labels of the demos for messages and the model file (default ``demo 1``, ``demo 2``, ...).
    align : {"phase", "dtw"}
        ``"phase"`` (default): phase normalisation to the mean duration.  ``"dtw"``: additionally
        re-time each demo onto the demo of median duration by dynamic time warping of positions.
    max_samples_per_demo : int
        Subsampling cap per demo (samples nearest a uniform time grid).
    rate_hz : float
        Sampling rate of the returned trajectory on ``[0, mean duration]``.
    k_range : (int, int)
        K tried by BIC.
    random_state : int
        Seed of the EM initialisation.
    reg_covar, tol : float
        See :func:`study.learning.fit_gmm`.

    Returns
    -------
    LearnedTrajectory

    Raises
    ------
    ValueError
        Fewer than 2 demos, a demo with fewer than 2 valid samples, NaNs in samples not flagged invalid,
        non-increasing time, or ``n_components`` larger than the samples allow; the message names the
        demo.
    """
    names = tuple(names) if names is not None else tuple(f"demo {i + 1}" for i in range(len(demos)))
    if len(names) != len(demos):
        raise ValueError(f"{len(names)} names for {len(demos)} demos")
    if align not in ALIGN_METHODS:
        raise ValueError(f"align must be one of {', '.join(ALIGN_METHODS)}, got {align!r}")
    if max_samples_per_demo < 2 or not rate_hz > 0:
        raise ValueError(f"need max_samples_per_demo >= 2 and rate_hz > 0, got {max_samples_per_demo}, {rate_hz}")
    checked = _check_demos(demos, valid, names)
    durations = tuple(float(t[-1] - t[0]) for t, _, _ in checked)
    mean_duration = float(np.mean(durations))
    parts_t, parts_p = [], []
    for t, p, _ in checked:
        keep = subsample_uniform(t, max_samples_per_demo)
        parts_t.append(normalise_time(t[keep], mean_duration))
        parts_p.append(p[keep])
    settings: dict[str, Any] = {
        "max_samples_per_demo": int(max_samples_per_demo),
        "rate_hz": float(rate_hz),
        "random_state": int(random_state),
        "reg_covar": float(reg_covar),
        "tol": float(tol),
        "k_range": [int(k_range[0]), int(k_range[1])],
    }
    if align == "dtw":
        ref = int(np.argsort(durations)[len(durations) // 2])
        settings["reference_demo"] = names[ref]
        parts_t = [
            parts_t[i] if i == ref else dtw_align(parts_p[i], parts_p[ref], parts_t[ref]) for i in range(len(parts_p))
        ]
    data = np.column_stack([np.concatenate(parts_t), np.concatenate(parts_p)])
    n_used = tuple(int(p.shape[0]) for p in parts_p)
    if n_components is None:
        g, curve = select_components(data, k_range, random_state=random_state, reg_covar=reg_covar, tol=tol)
    else:
        if data.shape[0] < n_components * 5:
            raise ValueError(
                f"n_components={n_components} is more than the {data.shape[0]} samples of {len(demos)} demos allow "
                f"(at most {data.shape[0] // 5}: a component needs 5 samples in [t, x, y, z]); "
                "use fewer components or longer demos"
            )
        g = fit_gmm(data, n_components, random_state=random_state, reg_covar=reg_covar, tol=tol)
        curve = {}
    n_steps = max(2, int(round(mean_duration * rate_hz)) + 1)
    t_grid = np.linspace(0.0, mean_duration, n_steps)
    mean, cov = gmr(g.priors, g.means, g.covariances, t_grid)
    logger.info(
        "learned X_d from %d demos (%d samples, %s), K=%d, mean duration %.2f s",
        len(demos),
        data.shape[0],
        align,
        g.n_components,
        mean_duration,
    )
    return LearnedTrajectory(
        t_s=t_grid,
        mean_mm=mean,
        cov_mm2=cov,
        gmm=g,
        mean_duration_s=mean_duration,
        durations_s=durations,
        align=align,
        bic=curve,
        demo_names=names,
        n_samples_used=n_used,
        n_invalid=tuple(n for _, _, n in checked),
        settings=settings,
    )
