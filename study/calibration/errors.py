"""Errors of the calibration functions."""

from __future__ import annotations

from study.errors import StudyError

__all__ = ["CalibrationError"]


class CalibrationError(StudyError, ValueError):
    """Calibration input that cannot give a trustworthy result (too few poses, degenerate motion,
    non-rigid matrices, collinear points).  A ``ValueError``, as the calibration API documents, and a
    :class:`~study.errors.StudyError`, so the CLI prints its message instead of a traceback."""
