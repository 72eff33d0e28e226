"""Errors of the questionnaires."""

from __future__ import annotations

from study.errors import StudyError


class QuestionnaireError(StudyError, ValueError):
    """An answer is out of range, missing or inconsistent; the message names the item."""
