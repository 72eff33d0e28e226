"""Rigid transforms in the ``A2B`` convention.

``A2B`` is the 4x4 homogeneous transform that maps coordinates of a point expressed in frame A into
frame B: ``p_in_B = A2B @ p_in_A``.  Hence ``tcp2base @ ref2tcp == ref2base`` and
``invert(A2B) == B2A``.  The convention and the paper's frames are written down once in
``docs/conventions.md``.

Quaternions are scalar-first ``(w, x, y, z)``, the order NDI trackers report (``q0 qx qy qz``);
scipy's :class:`~scipy.spatial.transform.Rotation` does the maths.
"""

from __future__ import annotations

from collections.abc import Iterable
from math import sqrt
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "check_rotation",
    "check_transform",
    "check_transforms",
    "compose",
    "invert",
    "make_transform",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
    "quaternion_from_rotation",
    "random_transforms",
    "rotation_angle_deg",
    "transform_from_pq",
    "transform_points",
    "pq_from_transform",
]

_ORTHONORMAL_TOL = 1e-6


def check_rotation(R: np.ndarray, *, name: str = "R", tol: float = _ORTHONORMAL_TOL) -> np.ndarray:
    """Return ``R`` as a float (3, 3) rotation matrix or raise ``ValueError``.

    Parameters
    ----------
    R : array-like, shape (3, 3)
        Candidate rotation matrix.
    name : str
        Name used in the error message.
    tol : float
        Tolerance on ``R.T @ R == I`` and ``det(R) == 1``.
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name}: expected a rotation matrix of shape (3, 3), got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > tol:
        raise ValueError(f"{name}: expected an orthonormal rotation matrix, R^T R deviates from I by {err:.3g}")
    det = np.linalg.det(R)
    if abs(det - 1.0) > tol:
        raise ValueError(f"{name}: expected a proper rotation (det +1), got det {det:.6g}")
    return R


def check_transform(A2B: np.ndarray, *, name: str = "A2B", tol: float = _ORTHONORMAL_TOL) -> np.ndarray:
    """Return ``A2B`` as a float (4, 4) rigid transform or raise ``ValueError``.

    Checks the shape, finiteness, the bottom row ``0 0 0 1`` and an orthonormal, proper rotation block.
    """
    A2B = np.asarray(A2B, dtype=float)
    if A2B.shape != (4, 4):
        raise ValueError(f"{name}: expected a rigid transform of shape (4, 4), got shape {A2B.shape}")
    if not np.all(np.isfinite(A2B)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if np.max(np.abs(A2B[3] - (0.0, 0.0, 0.0, 1.0))) > tol:
        raise ValueError(f"{name}: expected the bottom row 0 0 0 1, got {A2B[3].tolist()}")
    check_rotation(A2B[:3, :3], name=f"{name} rotation block", tol=tol)
    return A2B


def check_transforms(A2Bs: np.ndarray, *, name: str = "A2Bs", tol: float = _ORTHONORMAL_TOL) -> np.ndarray:
    """Return a stack of rigid transforms as float (n, 4, 4) or raise ``ValueError`` naming the index."""
    A2Bs = np.asarray(A2Bs, dtype=float)
    if A2Bs.ndim != 3 or A2Bs.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected a stack of rigid transforms of shape (n, 4, 4), got shape {A2Bs.shape}")
    for i, A2B in enumerate(A2Bs):
        check_transform(A2B, name=f"{name}[{i}]", tol=tol)
    return A2Bs


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation (either may be omitted)."""
    A2B = np.eye(4)
    if R is not None:
        A2B[:3, :3] = check_rotation(R)
    if t is not None:
        t = np.asarray(t, dtype=float)
        if t.shape != (3,):
            raise ValueError(f"t: expected a translation of shape (3,), got shape {t.shape}")
        A2B[:3, 3] = t
    return A2B


def invert(A2B: np.ndarray) -> np.ndarray:
    """Invert one (4, 4) or a stack (n, 4, 4) of rigid transforms exactly (R^T, -R^T t)."""
    A2B = np.asarray(A2B, dtype=float)
    if A2B.shape[-2:] != (4, 4):
        raise ValueError(f"invert: expected shape (4, 4) or (n, 4, 4), got shape {A2B.shape}")
    R = A2B[..., :3, :3]
    t = A2B[..., :3, 3]
    B2A = np.zeros_like(A2B)
    RT = np.swapaxes(R, -1, -2)
    B2A[..., :3, :3] = RT
    B2A[..., :3, 3] = -np.einsum("...ij,...j->...i", RT, t)
    B2A[..., 3, 3] = 1.0
    return B2A


def compose(*transforms: np.ndarray | Iterable[np.ndarray]) -> np.ndarray:
    """Matrix product of transforms, left to right: ``compose(B2C, A2B) == A2C``.

    Stacks broadcast, so ``compose(tracker2base, stylus2tracker_n)`` maps n poses at once.
    """
    if not transforms:
        raise ValueError("compose: expected at least one transform")
    out = np.asarray(transforms[0], dtype=float)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(A2B: np.ndarray, p_in_A: np.ndarray) -> np.ndarray:
    """Map points from frame A to frame B.

    Parameters
    ----------
    A2B : array-like, shape (4, 4) or (n, 4, 4)
    p_in_A : array-like, shape (3,) or (n, 3)

    Returns
    -------
    p_in_B : ndarray, shape of ``p_in_A`` broadcast against ``A2B``
    """
    A2B = np.asarray(A2B, dtype=float)
    p = np.asarray(p_in_A, dtype=float)
    if p.shape[-1] != 3:
        raise ValueError(f"transform_points: expected points of shape (..., 3), got shape {p.shape}")
    return np.einsum("...ij,...j->...i", A2B[..., :3, :3], p) + A2B[..., :3, 3]


def matrix_from_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) from scalar-first unit quaternions (..., 4) ``(w, x, y, z)``.

    The quaternion is normalised; a zero or non-finite quaternion raises ``ValueError``.
    """
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion: expected shape (..., 4) in order (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise ValueError("quaternion: expected a finite, non-zero quaternion (w, x, y, z)")
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternion(s) ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"quaternion_from_matrix: expected shape (..., 3, 3), got shape {R.shape}")
    q = Rotation.from_matrix(R).as_quat(canonical=True, scalar_first=True)
    return q


def quaternion_from_rotation(R: Any) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of one rotation matrix, scalar first, canonical (``w >= 0``).

    The same conversion as :func:`quaternion_from_matrix` in plain floats (Shepperd's method: the
    square root is taken of the largest of ``1 + trace`` and ``1 + 2 R_ii - trace``, so it stays
    accurate near 180 degrees), for one matrix per device cycle, where scipy's array set-up would
    cost tens of microseconds.

    Parameters
    ----------
    R : array-like, shape (3, 3)
        A rotation matrix (orthonormal, det +1); not validated (this is the per-cycle path, the
        matrix comes from forward kinematics).

    Returns
    -------
    (w, x, y, z) : tuple of float
        With ``w >= 0``; for ``w == 0`` (a half turn) the first non-zero of ``x, y, z`` is positive,
        as :func:`quaternion_from_matrix` gives it.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (tuple(map(float, row)) for row in R)
    trace = r00 + r11 + r22
    if trace >= r00 and trace >= r11 and trace >= r22:
        s = 2.0 * sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0 or (w == 0.0 and (x < 0.0 or (x == 0.0 and (y < 0.0 or (y == 0.0 and z < 0.0))))):
        n = -n
    return w / n, x / n, y / n, z / n


def transform_from_pq(pq: np.ndarray) -> np.ndarray:
    """(4, 4) or (n, 4, 4) transforms from ``[tx, ty, tz, qw, qx, qy, qz]`` rows."""
    pq = np.asarray(pq, dtype=float)
    if pq.shape[-1] != 7:
        raise ValueError(f"transform_from_pq: expected shape (..., 7) as [tx ty tz qw qx qy qz], got {pq.shape}")
    out = np.zeros(pq.shape[:-1] + (4, 4))
    out[..., :3, :3] = matrix_from_quaternion(pq[..., 3:])
    out[..., :3, 3] = pq[..., :3]
    out[..., 3, 3] = 1.0
    return out


def pq_from_transform(A2B: np.ndarray) -> np.ndarray:
    """``[tx, ty, tz, qw, qx, qy, qz]`` row(s) from (4, 4) or (n, 4, 4) transforms."""
    A2B = np.asarray(A2B, dtype=float)
    return np.concatenate([A2B[..., :3, 3], quaternion_from_matrix(A2B[..., :3, :3])], axis=-1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation (degrees) of (..., 3, 3) rotation matrices, in [0, 180]."""
    R = np.asarray(R, dtype=float)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def random_transforms(n: int, rng: np.random.Generator, *, translation_scale: float = 100.0) -> np.ndarray:
    """``n`` uniformly random rotations with normal translations (std ``translation_scale``), (n, 4, 4)."""
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    out[:, :3, 3] = rng.normal(scale=translation_scale, size=(n, 3))
    out[:, 3, 3] = 1.0
    return out
