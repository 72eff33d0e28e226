"""Validation of the eye-to-hand calibration at held-out configurations (paper Sec. IV-A).

The paper moved the robot to 8 Cartesian positions not used for the calibration and compared the
position predicted through the calibrated chain with the one measured, reporting the median +- sd
(1.93 +- 0.34 mm).  Here the predicted position of a point on the reference marker comes from the
robot's kinematics, ``tcp2base_i @ ref2tcp @ p``, and the measured one from the tracker through the
calibration, ``tracker2base @ ref2tracker_i @ p``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from study.calibration.errors import CalibrationError
from study.geometry import check_transform, check_transforms, transform_points

__all__ = ["ErrorSummary", "summarize_errors", "validate_hand_eye"]


@dataclass(frozen=True, eq=False)
class ErrorSummary:
    """Median +- sd and max of a set of position errors (mm), as the paper reports them.

    Attributes
    ----------
    errors_mm : ndarray, shape (n,)
    median_mm, sd_mm, max_mm : float
        ``sd_mm`` is the sample standard deviation (ddof = 1; 0 for a single error).
    """

    errors_mm: np.ndarray
    median_mm: float
    sd_mm: float
    max_mm: float

    @property
    def n(self) -> int:
        return int(len(self.errors_mm))

    def as_dict(self) -> dict[str, Any]:
        """The ``validation`` entry of calibration.json (``docs/data-format.md``)."""
        return {
            "median_mm": self.median_mm,
            "sd_mm": self.sd_mm,
            "max_mm": self.max_mm,
            "n": self.n,
            "errors_mm": self.errors_mm.tolist(),
        }


def summarize_errors(errors_mm: np.ndarray) -> ErrorSummary:
    """Median, sd (ddof 1) and max of position errors (n,) in mm; an empty or non-finite set is a ValueError."""
    e = np.asarray(errors_mm, dtype=float).ravel()
    if len(e) == 0 or not np.all(np.isfinite(e)):
        raise CalibrationError("summarize_errors: expected at least one finite error (mm)")
    return ErrorSummary(
        errors_mm=e,
        median_mm=float(np.median(e)),
        sd_mm=float(np.std(e, ddof=1)) if len(e) > 1 else 0.0,
        max_mm=float(np.max(e)),
    )


def validate_hand_eye(
    tracker2base: np.ndarray,
    ref2tcp: np.ndarray,
    tcp2base: np.ndarray,
    ref2tracker: np.ndarray,
    point_in_ref_mm: np.ndarray | None = None,
) -> ErrorSummary:
    """Predicted versus measured positions at held-out configurations (paper Sec. IV-A).

    Parameters
    ----------
    tracker2base, ref2tcp : ndarray, shape (4, 4)
        The calibration under test (:func:`~study.calibration.eye_to_hand`), mm.
    tcp2base : ndarray, shape (m, 4, 4)
        Flange poses at the validation configurations (not used for the calibration), mm.
    ref2tracker : ndarray, shape (m, 4, 4)
        The tracker's reference-marker poses at those configurations, mm.
    point_in_ref_mm : ndarray, shape (3,), optional
        The point compared (default: the marker origin).

    Returns
    -------
    ErrorSummary
        ``||tcp2base_i @ ref2tcp @ p - tracker2base @ ref2tracker_i @ p||`` per configuration.
    """
    X = check_transform(tracker2base, name="tracker2base", tol=1e-4)
    Y = check_transform(ref2tcp, name="ref2tcp", tol=1e-4)
    tcp = check_transforms(tcp2base, name="validation tcp2base", tol=1e-4)
    ref = check_transforms(ref2tracker, name="validation ref2tracker", tol=1e-4)
    if len(tcp) != len(ref):
        raise CalibrationError(
            f"validate_hand_eye: {len(tcp)} robot poses but {len(ref)} tracker poses; "
            "pass one of each per configuration"
        )
    p = np.zeros(3) if point_in_ref_mm is None else np.asarray(point_in_ref_mm, dtype=float)
    predicted = transform_points(tcp @ Y, p)
    measured = transform_points(X @ ref, p)
    return summarize_errors(np.linalg.norm(predicted - measured, axis=1))
