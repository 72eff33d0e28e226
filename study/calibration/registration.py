"""Paired-point rigid registration (eq. (5)) with FRE and Fitzpatrick's TRE estimate.

The headset calibration collects the same points in the tracker frame {N} and in the HoloLens world
frame {H}; the rigid transform minimising ``sum_i ||p_H,i - (R p_N,i + T)||^2`` (eq. (5)) is found by
the SVD method of Arun et al. with the reflection guard (Umeyama), here through scipy's
:meth:`Rotation.align_vectors`, which always returns a proper rotation.

The expected target registration error at a point ``r`` follows Fitzpatrick, West and Maurer (1998)::

    TRE^2(r) ~= FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2)

with ``d_k`` the distance of ``r`` from the k-th principal axis of the fiducial configuration and
``f_k`` the RMS distance of the fiducials from that axis; FLE is estimated from the FRE as
``FLE^2 = FRE^2 * N / (N - 2)`` (the expected ``FRE^2 = (1 - 2/N) FLE^2``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from study.calibration.errors import CalibrationError

__all__ = ["MIN_POINTS", "RegistrationResult", "expected_tre_mm", "register_points"]

MIN_POINTS = 3
#: points whose second principal extent is below this fraction of the first are called collinear
_COLLINEAR_RATIO = 1e-3


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Result of :func:`register_points`.

    Attributes
    ----------
    a2b : ndarray, shape (4, 4)
        The rigid transform mapping frame-A points onto frame-B points (eq. (5)).
    fre_mm : float
        Fiducial registration error: RMS of ``||p_b - a2b p_a||`` over the points, mm.
    residuals_mm : ndarray, shape (n,)
        ``||p_b,i - a2b p_a,i||`` per point, mm.
    p_in_a : ndarray, shape (n, 3)
        The fiducials in frame A (kept for the TRE estimate).
    """

    a2b: np.ndarray
    fre_mm: float
    residuals_mm: np.ndarray
    p_in_a: np.ndarray

    @property
    def n_points(self) -> int:
        return int(len(self.p_in_a))

    def tre_mm(self, target_in_a: np.ndarray, fle_mm: float | None = None) -> float | np.ndarray:
        """Expected TRE (mm) at target point(s) in frame A; see :func:`expected_tre_mm`."""
        return expected_tre_mm(self.p_in_a, target_in_a, fle_mm=fle_mm if fle_mm is not None else self.fle_mm)

    @property
    def fle_mm(self) -> float:
        """Fiducial localisation error estimated from the FRE, ``FRE * sqrt(N / (N - 2))`` (inf for N = 3)."""
        n = self.n_points
        return float(self.fre_mm * np.sqrt(n / (n - 2))) if n > 2 else float("inf")


def _check_points(p: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"register_points: {name}: expected points of shape (n, 3) in mm, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise CalibrationError(
            f"register_points: {name}: expected finite coordinates, got NaN or inf; drop unmeasured points"
        )
    return p


def _principal_extents(p: np.ndarray) -> np.ndarray:
    return np.linalg.svd(p - p.mean(axis=0), compute_uv=False)


def register_points(p_in_a: np.ndarray, p_in_b: np.ndarray) -> RegistrationResult:
    """Rigid transform ``a2b`` minimising ``sum ||p_b - (R p_a + t)||^2`` over paired rows (eq. (5)).

    Parameters
    ----------
    p_in_a : array-like, shape (n, 3)
        Points in frame A (e.g. the tracker {N}), mm.
    p_in_b : array-like, shape (n, 3)
        The same points, same order, in frame B (e.g. the headset {H}), mm.

    Returns
    -------
    RegistrationResult

    Raises
    ------
    ValueError
        Shapes differ, fewer than 3 points, or the points are collinear (the rotation about their
        line is then undetermined).
    """
    a = _check_points(p_in_a, "p_in_a")
    b = _check_points(p_in_b, "p_in_b")
    if a.shape != b.shape:
        raise CalibrationError(
            f"register_points: p_in_a has shape {a.shape} but p_in_b has shape {b.shape}; pass paired rows"
        )
    n = len(a)
    if n < MIN_POINTS:
        raise CalibrationError(
            f"register_points: got {n} point pairs, need at least {MIN_POINTS} non-collinear points; "
            "collect more points"
        )
    for p, name in ((a, "p_in_a"), (b, "p_in_b")):
        s = _principal_extents(p)
        if s[0] <= 0 or s[1] / s[0] < _COLLINEAR_RATIO:
            raise CalibrationError(
                f"register_points: {name}: the {n} points are collinear (or coincide); need at least "
                f"{MIN_POINTS} non-collinear points: collect points spread in two directions"
            )
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    # align_vectors(x, y) finds C with x ~= C y: the SVD solution with the reflection guard
    rot, _ = Rotation.align_vectors(b - cb, a - ca)
    R = rot.as_matrix()
    a2b = np.eye(4)
    a2b[:3, :3] = R
    a2b[:3, 3] = cb - R @ ca
    residuals = np.linalg.norm(b - (a @ R.T + a2b[:3, 3]), axis=1)
    return RegistrationResult(a2b=a2b, fre_mm=float(np.sqrt(np.mean(residuals**2))), residuals_mm=residuals, p_in_a=a)


def expected_tre_mm(fiducials_mm: np.ndarray, target_mm: np.ndarray, *, fle_mm: float) -> float | np.ndarray:
    """Fitzpatrick's expected TRE at target point(s) for a fiducial configuration.

    ``TRE^2 = FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2)`` (Fitzpatrick, West and Maurer, IEEE TMI
    17(5), 1998, eq. (46)).

    Parameters
    ----------
    fiducials_mm : array-like, shape (n, 3)
    target_mm : array-like, shape (3,) or (m, 3)
        In the same frame as the fiducials.
    fle_mm : float
        RMS fiducial localisation error (mm).

    Returns
    -------
    float or ndarray of shape (m,)
    """
    f = np.asarray(fiducials_mm, dtype=float)
    r = np.asarray(target_mm, dtype=float)
    n = len(f)
    c = f.mean(axis=0)
    _, _, vt = np.linalg.svd(f - c)
    q = (f - c) @ vt.T  # fiducials in principal coordinates
    rt = (np.atleast_2d(r) - c) @ vt.T
    ratio = np.zeros(len(rt))
    for k in range(3):
        others = [j for j in range(3) if j != k]
        f2 = np.mean(np.sum(q[:, others] ** 2, axis=1))  # squared RMS distance of fiducials from axis k
        d2 = np.sum(rt[:, others] ** 2, axis=1)
        ratio += d2 / f2
    tre = np.sqrt(fle_mm**2 / n * (1.0 + ratio / 3.0))
    return float(tre[0]) if r.ndim == 1 else tre
