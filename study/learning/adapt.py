"""Adapting the learned trajectory to the operator's via-points (shared control, ``docs/shared-control.md``).

The deviation from the learned GMR mean, ``delta(t) = x(t) - mu(t)``, is a zero-mean Gaussian process
whose cross-covariance is built from the GMR covariance ``Sigma_d(t)`` (eqs. 9--11) and a compactly
supported temporal correlation ``psi`` (Wendland 1995, ``psi_{3,1}(r) = (1 - r)_+^4 (4 r + 1)``):

    k(t, t') = L(t) psi(|t - t'| / ell) L(t')^T,    L(t) = Sigma_d(t)^(1/2) (symmetric square root),

so ``k(t, t) = Sigma_d(t)``: the prior's marginals are the learned tube, and beyond ``ell`` (the
correlation time, :func:`correlation_time_s`) the correlation is exactly zero.  Conditioning on the
via-points ``(t_i, p_i, sd_i)`` (Rasmussen & Williams 2006, eqs. 2.23--2.24; the same algebra as ProMP
via-point conditioning, Paraschos et al. 2013):

* covariance: ``Sigma'(t) = Sigma_d(t) - K_tv (K_vv + S)^-1 K_vt``, ``S = blockdiag(sd_i^2 I_3)``;
* mean: the noise-free interpolation of the residuals ``r_i = p_i - mu(t_i)`` with the correlation
  alone, ``delta(t) = sum_j psi(|t - t_j| / ell) w_j`` with ``B W = R`` (``B = Psi_vv`` read through the
  grid's linear interpolation) -- the posterior mean of the "correlation-normalised" process (kernel
  ``psi I_3``; the operator trusted over the demonstrators' spread), which passes through each ``p_i``
  and does not amplify a correction where the tube widens (the docs give the numbers behind this choice).

Only samples within ``ell`` of a via-point change, so the cost grows with the window, not with the
trajectory's length.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Protocol

import numpy as np

__all__ = [
    "MAX_OVERSHOOT",
    "CORRELATION_TIME_RANGE_S",
    "GaussianTrajectory",
    "TrajectoryLike",
    "condition_on_via_points",
    "correlation_time_s",
    "wendland",
]

#: the clipping range (s) of the correlation time derived from the GMR (:func:`correlation_time_s`);
#: the upper end is further limited to a quarter of the trajectory's duration
CORRELATION_TIME_RANGE_S = (0.5, 5.0)
#: the adapted mean may deviate from the learned mean by at most this many times the largest via-point
#: residual (plus 0.1 mm); more means near-coincident via-points that conflict (a ValueError)
MAX_OVERSHOOT = 2.0
#: grid spacing (s) on which the mean's Rice length is measured (the study's 50 Hz)
_RICE_SPACING_S = 0.02
#: the correlation time is at least this many samples of the trajectory's grid
_MIN_SAMPLES_PER_ELL = 3
#: relative diagonal jitter of the noise-free interpolation (keeps coincident, agreeing via-points solvable)
_JITTER = 1e-10
#: relative slack (of the time axis' magnitude) within which a via-point time off an end is taken as the end
_TIME_SLACK = 1e-9
#: the tolerance floor (mm) of "passes within max(0.1 mm, sd)"
_PASS_FLOOR_MM = 0.1


class TrajectoryLike(Protocol):
    """Anything with a learned mean and covariance on a time grid (LearnedTrajectory, GaussianTrajectory)."""

    @property
    def t_s(self) -> np.ndarray: ...

    @property
    def mean_mm(self) -> np.ndarray: ...

    @property
    def cov_mm2(self) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class GaussianTrajectory:
    """A desired trajectory with its covariance, without the mixture it came from.

    Attributes
    ----------
    t_s : ndarray, shape (m,)
        Time (the phase), s, strictly increasing.
    mean_mm : ndarray, shape (m, 3)
        Mean position, mm.
    cov_mm2 : ndarray, shape (m, 3, 3)
        Covariance, mm^2.
    """

    t_s: np.ndarray
    mean_mm: np.ndarray
    cov_mm2: np.ndarray

    def __post_init__(self) -> None:
        for name, a in zip(("t_s", "mean_mm", "cov_mm2"), check_trajectory(self)):
            a = np.array(a, dtype=float)  # an own, read-only copy: the cached square roots stay valid
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def of(cls, trajectory: TrajectoryLike) -> GaussianTrajectory:
        """The mean and covariance of any trajectory (e.g. a LearnedTrajectory), as read-only copies.

        Wrap a trajectory once when it is adapted repeatedly (the online controller): the square roots
        of its covariance (:attr:`sqrt_cov_mm2`) are then computed once, not at every adaptation.
        """
        return cls(t_s=trajectory.t_s, mean_mm=trajectory.mean_mm, cov_mm2=trajectory.cov_mm2)

    @cached_property
    def sqrt_cov_mm2(self) -> np.ndarray:
        """Symmetric square roots ``L(t) = Sigma_d(t)^(1/2)``, shape (m, 3, 3), mm (computed once)."""
        out = _sqrtm_psd(self.cov_mm2)
        out.setflags(write=False)
        return out

    @classmethod
    def from_tsv(cls, path: str | Path) -> GaussianTrajectory:
        """Read a ``gmr.tsv`` (``docs/data-format.md``) through :func:`study.learning.store.read_trajectory_tsv`.

        Raises
        ------
        study.errors.DataFormatError
            The file is missing or malformed.
        """
        from study.learning.store import read_trajectory_tsv  # the file layer; this module stays pure numerics

        t, mean, cov = read_trajectory_tsv(path)
        return cls(t_s=t, mean_mm=mean, cov_mm2=cov)


def wendland(r: np.ndarray) -> np.ndarray:
    """Wendland's compactly supported C2 function ``psi_{3,1}(r) = (1 - r)_+^4 (4 r + 1)``.

    Positive definite in up to three dimensions (Wendland 1995), so in time; ``psi(0) = 1``,
    ``psi(r) = 0`` for ``r >= 1``.

    Parameters
    ----------
    r : array-like
        Distance in units of the support radius, ``r >= 0``.
    """
    r = np.abs(np.asarray(r, dtype=float))
    s = np.clip(1.0 - r, 0.0, None)
    return s**4 * (4.0 * r + 1.0)


def check_trajectory(trajectory: TrajectoryLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``t_s`` (m,), ``mean_mm`` (m, 3) and ``cov_mm2`` (m, 3, 3) of a trajectory as float arrays, checked.

    Raises
    ------
    ValueError
        Missing attributes, wrong shapes, NaN or infinite values, or times that do not increase.
    """
    try:
        t = np.asarray(trajectory.t_s, dtype=float)
        mean = np.asarray(trajectory.mean_mm, dtype=float)
        cov = np.asarray(trajectory.cov_mm2, dtype=float)
    except AttributeError as exc:
        raise ValueError(
            f"trajectory must have t_s (m,), mean_mm (m, 3) and cov_mm2 (m, 3, 3) "
            f"(a LearnedTrajectory or GaussianTrajectory), got {type(trajectory).__name__}: {exc}"
        ) from None
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"trajectory t_s must have shape (m,) with m >= 2, got {t.shape}")
    m = t.size
    if mean.shape != (m, 3):
        raise ValueError(f"trajectory mean_mm must have shape ({m}, 3), got {mean.shape}")
    if cov.shape != (m, 3, 3):
        raise ValueError(f"trajectory cov_mm2 must have shape ({m}, 3, 3), got {cov.shape}")
    for name, a in (("t_s", t), ("mean_mm", mean), ("cov_mm2", cov)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"trajectory {name} holds NaN or infinite values")
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValueError(f"trajectory t_s must increase strictly; sample {i + 1} ({t[i + 1]!r} s) follows {t[i]!r} s")
    return t, mean, cov


def correlation_time_s(trajectory: TrajectoryLike) -> float:
    """The support radius ``ell`` (s) of the temporal correlation used for the adaptation, from the GMR.

    With the mixture at hand (``trajectory.gmm``, a :class:`~study.learning.LearnedTrajectory`):
    twice the median time standard deviation of the components, ``ell = 2 median_k sqrt(Sigma_tt,k)``
    -- the half-width of the window over which one component explains the trajectory, i.e. the time
    over which the demonstrators' deviations are modelled as one piece.  Without it (a
    :class:`GaussianTrajectory` read from ``gmr.tsv``): the mean's own correlation time, the Rice length
    of its velocity ``sqrt(sum |v - v_bar|^2 / sum |a|^2)`` (``v``, ``a`` the mean's velocity and
    acceleration on the grid; for a velocity with a squared-exponential autocorrelation of length
    ``lambda`` it is ``lambda``).  On the study's learned trajectories the two agree within ~20 %
    (``docs/shared-control.md``).  Either is clipped to :data:`CORRELATION_TIME_RANGE_S` and to at most a
    quarter of the duration, and is at least three grid samples.  A mean without acceleration (a
    straight line or a point) gets the upper end.

    Parameters
    ----------
    trajectory : LearnedTrajectory or GaussianTrajectory
        Anything with ``t_s`` (m,), ``mean_mm`` (m, 3), ``cov_mm2`` (m, 3, 3); ``gmm`` is used if present.

    Returns
    -------
    float
        ``ell``, s.
    """
    t, mean, _ = check_trajectory(trajectory)
    return _derived_correlation_time(trajectory, t, mean)


def _rice_length_s(t: np.ndarray, mean: np.ndarray) -> float:
    """``sqrt(sum |v - v_bar|^2 / sum |a|^2)`` on a grid of at most 50 Hz (so file rounding adds no noise)."""
    stride = max(1, int(round(_RICE_SPACING_S / float(np.median(np.diff(t))))))
    ts, xs = t[::stride], mean[::stride]
    if ts.size < 3:
        return np.inf
    v = np.gradient(xs, ts, axis=0)
    a = np.gradient(v, ts, axis=0)
    num, den = float(np.sum((v - v.mean(axis=0)) ** 2)), float(np.sum(a**2))
    v_scale = float(np.sqrt(np.mean(np.sum(v**2, axis=1))))
    if np.sqrt(den / ts.size) * (ts[-1] - ts[0]) <= 1e-9 * max(v_scale, 1e-12):
        return np.inf  # no acceleration beyond rounding: a straight line or a point
    return float(np.sqrt(num / den))


def _derived_correlation_time(trajectory: TrajectoryLike, t: np.ndarray, mean: np.ndarray) -> float:
    duration = float(t[-1] - t[0])
    gmm = getattr(trajectory, "gmm", None)
    covariances = getattr(gmm, "covariances", None)
    if covariances is not None and np.ndim(covariances) == 3:
        ell = 2.0 * float(np.median(np.sqrt(np.asarray(covariances, dtype=float)[:, 0, 0])))
    else:
        ell = _rice_length_s(t, mean)
    lo, hi = CORRELATION_TIME_RANGE_S
    hi = max(lo, min(hi, duration / 4.0))
    ell = float(np.clip(ell, lo, hi))
    return max(ell, _MIN_SAMPLES_PER_ELL * float(np.max(np.diff(t))))


def _sqrtm_psd(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots of a stack of covariances (w, 3, 3); negative rounding eigenvalues become 0."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    return (vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]) @ np.swapaxes(vecs, 1, 2)


def _interp_rows(t_grid: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (m, ...) from ``t_grid`` to ``t`` (n,)."""
    flat = values.reshape(values.shape[0], -1)
    out = np.column_stack([np.interp(t, t_grid, flat[:, j]) for j in range(flat.shape[1])])
    return out.reshape((t.size,) + values.shape[1:])


def _check_via_points(
    t_grid: np.ndarray, t_s: np.ndarray, points_mm: np.ndarray, sd_mm: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    if t.ndim == 0:
        t = t[None]
    if t.ndim != 1:
        raise ValueError(f"via-point times t_s must have shape (n,), got {t.shape}")
    n = t.size
    p = np.asarray(points_mm, dtype=float)
    if p.shape == (3,) and n == 1:
        p = p[None]
    if p.shape != (n, 3) and not (n == 0 and p.size == 0):
        raise ValueError(f"points_mm must have shape ({n}, 3) for {n} via-point time(s), got {p.shape}")
    p = p.reshape(n, 3)
    sd = np.asarray(sd_mm, dtype=float)
    if sd.ndim == 0:
        sd = np.full(n, float(sd))
    if sd.shape != (n,):
        raise ValueError(f"sd_mm must be a scalar or have shape ({n},), got {sd.shape}")
    t0, t1 = float(t_grid[0]), float(t_grid[-1])
    # a time off the ends by rounding only (phase arithmetic) is taken as the end
    slack = _TIME_SLACK * max(1.0, abs(t0), abs(t1))
    t = np.where((t < t0) & (t >= t0 - slack), t0, np.where((t > t1) & (t <= t1 + slack), t1, t))
    for i in range(n):
        if not np.isfinite(t[i]):
            raise ValueError(f"via-point {i}: time {float(t[i])} is not finite")
        if not t0 <= t[i] <= t1:
            raise ValueError(
                f"via-point {i}: time {t[i]:.6g} s is outside the trajectory's time range [{t0:.6g}, {t1:.6g}] s; "
                "give it on the trajectory's own time axis (the phase)"
            )
        if not np.all(np.isfinite(p[i])):
            raise ValueError(f"via-point {i} (t = {t[i]:.6g} s): point {p[i].tolist()} holds NaN or infinite values")
        if not (np.isfinite(sd[i]) and sd[i] > 0):
            raise ValueError(
                f"via-point {i} (t = {t[i]:.6g} s): sd_mm must be positive and finite, got {float(sd[i])} "
                "(the via-point's tolerance, mm)"
            )
    return t, p, sd


def condition_on_via_points(
    trajectory: TrajectoryLike,
    t_s: np.ndarray,
    points_mm: np.ndarray,
    sd_mm: float | np.ndarray,
    *,
    correlation_time_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Condition the learned trajectory on the operator's via-points (``docs/shared-control.md``).

    Parameters
    ----------
    trajectory : LearnedTrajectory or GaussianTrajectory
        ``t_s`` (m,) s, ``mean_mm`` (m, 3) mm, ``cov_mm2`` (m, 3, 3) mm^2.
    t_s : array-like, shape (n,)
        Via-point times on the trajectory's own time axis (the phase), s, inside ``[t_s[0], t_s[-1]]``.
    points_mm : array-like, shape (n, 3)
        Via-point positions, mm, in the trajectory's frame.
    sd_mm : float or array-like, shape (n,)
        Each via-point's tolerance (standard deviation), mm, positive.
    correlation_time_s : float, optional
        Support radius ``ell`` of the temporal correlation, s; default :func:`correlation_time_s` of the
        trajectory.

    Returns
    -------
    mean_mm : ndarray, shape (m, 3)
        Adapted mean on ``trajectory.t_s``: passes through each via-point (within ``max(0.1 mm, sd)``
        on the grid) and equals the learned mean (exactly) farther than ``ell`` from every via-point.
    cov_mm2 : ndarray, shape (m, 3, 3)
        Adapted covariance: symmetric positive semi-definite, never larger than the learned one,
        at most ``sd^2`` at each via-point, the learned one farther than ``ell`` from every via-point.

    Raises
    ------
    ValueError
        A via-point outside the time range, a non-positive or non-finite sd, NaN, wrong shapes
        (the message names the via-point), a non-positive correlation time or one shorter than three
        grid samples, or via-points so close in time that passing through all of them would swing the
        trajectory by more than :data:`MAX_OVERSHOOT` times the largest correction (the message names
        the pair).
    """
    t_grid, mean, cov = check_trajectory(trajectory)
    t_v, p_v, sd_v = _check_via_points(t_grid, t_s, points_mm, sd_mm)
    mean_out, cov_out = mean.copy(), cov.copy()
    n = t_v.size
    if n == 0:
        return mean_out, cov_out
    if correlation_time_s is None:
        ell = _derived_correlation_time(trajectory, t_grid, mean)
    else:
        ell = float(correlation_time_s)
        dt_max = float(np.max(np.diff(t_grid)))
        if not (np.isfinite(ell) and ell >= _MIN_SAMPLES_PER_ELL * dt_max):
            raise ValueError(
                f"correlation_time_s must be finite and at least {_MIN_SAMPLES_PER_ELL} grid samples "
                f"({_MIN_SAMPLES_PER_ELL * dt_max:.6g} s), got {correlation_time_s!r}"
            )

    # the samples within ell of some via-point: the only ones that change (psi is 0 beyond ell)
    lo = np.searchsorted(t_grid, t_v - ell, side="right")
    hi = np.searchsorted(t_grid, t_v + ell, side="left")
    mask = np.zeros(t_grid.size, dtype=bool)
    for a, b in zip(lo, hi):
        mask[a:b] = True
    win = np.flatnonzero(mask)
    psi_wv = wendland((t_grid[win, None] - t_v[None, :]) / ell)  # (w, n)
    psi_vv = wendland((t_v[:, None] - t_v[None, :]) / ell)  # (n, n)

    # mean: noise-free interpolation of the residuals with the correlation psi; the weights make the
    # grid's linear interpolation (what a controller following the grid sees) pass through each p_i,
    # so B holds psi_j interpolated from the grid at t_i (= psi_vv when the via-points lie on the grid)
    mu_v = _interp_rows(t_grid, mean, t_v)  # (n, 3)
    resid = p_v - mu_v
    k = np.clip(np.searchsorted(t_grid, t_v, side="right") - 1, 0, t_grid.size - 2)
    lam = (t_v - t_grid[k]) / (t_grid[k + 1] - t_grid[k])
    b_vv = (1.0 - lam)[:, None] * wendland((t_grid[k, None] - t_v[None, :]) / ell) + lam[:, None] * wendland(
        (t_grid[k + 1, None] - t_v[None, :]) / ell
    )
    weights = np.linalg.solve(b_vv + _JITTER * np.eye(n), resid)  # (n, 3)
    delta_v = b_vv @ weights
    miss = np.linalg.norm(delta_v - resid, axis=1)
    tol = np.maximum(_PASS_FLOOR_MM, sd_v)
    delta_w = psi_wv @ weights  # (w, 3)
    r_max = float(np.max(np.linalg.norm(resid, axis=1)))
    swing = float(np.max(np.linalg.norm(delta_w, axis=1))) if win.size else 0.0
    if np.any(miss > 0.5 * tol) or swing > MAX_OVERSHOOT * r_max + _PASS_FLOOR_MM:
        raise ValueError(_conflict_message(t_v, resid, ell, miss, tol, swing, r_max))
    mean_out[win] += delta_w

    # covariance: GP posterior with k(t, t') = L(t) psi L(t')^T and the via-points' noise S
    l_v = _sqrtm_psd(_interp_rows(t_grid, cov, t_v))  # (n, 3, 3)
    k_vv = (psi_vv[:, None, :, None] * np.einsum("iab,jbc->iajc", l_v, l_v)).reshape(3 * n, 3 * n)
    k_vv[np.diag_indices(3 * n)] += np.repeat(sd_v**2, 3)
    l_blk = np.zeros((3 * n, 3 * n))
    for i in range(n):
        l_blk[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = l_v[i]
    core = l_blk @ np.linalg.solve(k_vv, l_blk)  # (3n, 3n), L_v (K_vv + S)^-1 L_v
    core = 0.5 * (core + core.T)
    # the whitened reduction M(t) = sum_jk psi_j(t) psi_k(t) core_jk (w, 3, 3), PSD by construction
    w = win.size
    red = (psi_wv @ core.reshape(n, 9 * n)).reshape(w, 3, n, 3)
    red = (np.swapaxes(red, 2, 3) @ psi_wv[:, None, :, None])[..., 0]
    sqrt_cov = getattr(trajectory, "sqrt_cov_mm2", None)
    l_w = np.asarray(sqrt_cov)[win] if sqrt_cov is not None else _sqrtm_psd(cov[win])
    cov_w = cov[win] - l_w @ red @ l_w
    cov_out[win] = 0.5 * (cov_w + np.swapaxes(cov_w, 1, 2))
    return mean_out, cov_out


def _conflict_message(
    t_v: np.ndarray, resid: np.ndarray, ell: float, miss: np.ndarray, tol: np.ndarray, swing: float, r_max: float
) -> str:
    """Name the pair of via-points that conflict most: close in time, far apart in their corrections."""
    n = t_v.size
    if n < 2:  # not reachable with psi <= 1; kept so that the message never names a pair that is not there
        return f"via-point 0 (t = {t_v[0]:.6g} s): the interpolation misses it by {np.max(miss / tol):.3g} x tolerance"
    best, pair = -1.0, (0, 0)
    for i in range(n):
        for j in range(i + 1, n):
            score = float(np.linalg.norm(resid[i] - resid[j])) / max(abs(t_v[i] - t_v[j]), 1e-12)
            if score > best:
                best, pair = score, (i, j)
    i, j = pair
    return (
        f"via-points {i} (t = {t_v[i]:.6g} s) and {j} (t = {t_v[j]:.6g} s) conflict: they are "
        f"{abs(t_v[i] - t_v[j]):.3g} s apart (the correlation time is {ell:.3g} s) but their corrections differ by "
        f"{np.linalg.norm(resid[i] - resid[j]):.3g} mm, so passing through both would swing the trajectory by "
        f"{swing:.3g} mm (largest correction {r_max:.3g} mm; misses {np.max(miss / tol):.3g} x tolerance); "
        "merge them, or space them further apart in time"
    )
