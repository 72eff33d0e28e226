"""Closed-form rotation matrix -> quaternion for one matrix per FRI cycle.

:func:`study.geometry.quaternion_from_matrix` (scipy's ``Rotation``) is the project's conversion
and the reference the tests check this one against; for one 3x3 matrix at a time it costs tens of
microseconds of array set-up, which matters once per FRI cycle in the recorder.  This is the same
conversion in Python floats (Shepperd's method: the square root is taken of the largest of
``1 + trace`` and ``1 + 2 R_ii - trace``, so it stays accurate near 180 degrees).
"""

from __future__ import annotations

from math import sqrt
from typing import Any

__all__ = ["quaternion_from_rotation"]


def quaternion_from_rotation(R: Any) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of one rotation matrix, scalar first, canonical (``w >= 0``).

    Parameters
    ----------
    R : array-like, shape (3, 3)
        A rotation matrix (orthonormal, det +1); not validated (this is the per-cycle path, the
        matrix comes from forward kinematics).

    Returns
    -------
    (w, x, y, z) : tuple of float
        With ``w >= 0``; for ``w == 0`` (a half turn) the first non-zero of ``x, y, z`` is positive,
        as :func:`study.geometry.quaternion_from_matrix` gives it.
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
