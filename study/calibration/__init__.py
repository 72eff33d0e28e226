"""Calibration of the rig (paper Sec. II-B/C, IV-A): pure functions on numpy arrays.

* :func:`pivot_calibration`: the probe tip in its marker frame, ^S_P T of eq. (1);
* :func:`eye_to_hand`: the tracker in the robot base, ^B_N T, and the reference marker on the
  flange, ^T_R T (eqs. (2)-(4)), with OpenCV's solvers, pose-pair selection, a refinement and
  outlier rejection;
* :func:`validate_hand_eye`: predicted versus measured positions at held-out configurations;
* :func:`register_points`: the headset registration of eq. (5), with FRE and a TRE estimate;
* :func:`tip_in_base` / :func:`tip2base`: the chain of eq. (1) used by capture and the live AR loop;
* :mod:`study.calibration.store`: the per-participant ``calibration.json``.

Frames follow ``docs/conventions.md``; everything is in millimetres.  See ``docs/calibration.md``.
"""

from study.calibration.chain import tip2base, tip_in_base, tip_transform
from study.calibration.errors import CalibrationError
from study.calibration.hand_eye import HAND_EYE_METHODS, HandEyeResult, eye_to_hand, hand_eye_residuals_mm
from study.calibration.pivot import PivotResult, pivot_calibration
from study.calibration.registration import RegistrationResult, expected_tre_mm, register_points
from study.calibration.validation import ErrorSummary, summarize_errors, validate_hand_eye

__all__ = [
    "HAND_EYE_METHODS",
    "CalibrationError",
    "ErrorSummary",
    "HandEyeResult",
    "PivotResult",
    "RegistrationResult",
    "expected_tre_mm",
    "eye_to_hand",
    "hand_eye_residuals_mm",
    "pivot_calibration",
    "register_points",
    "summarize_errors",
    "tip2base",
    "tip_in_base",
    "tip_transform",
    "validate_hand_eye",
]
