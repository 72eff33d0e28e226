"""Errors of the robot layer."""

from __future__ import annotations

from study.errors import StudyError

__all__ = ["ReproductionError"]


class ReproductionError(StudyError, ValueError):
    """A reproduction cannot start or its input is unusable (says what and what to do)."""
