"""Errors of the study sessions."""

from __future__ import annotations

from study.errors import StudyError


class SessionError(StudyError):
    """A session cannot do what was asked (wrong state, missing participant, bad log)."""


class ConsentError(SessionError):
    """The participant has not given informed consent; no session step may run."""


class TransitionError(SessionError, ValueError):
    """An operator action or event is not allowed in the runner's current state."""


class ResumeError(SessionError):
    """An interrupted session cannot be continued (no log, an aborted session, a changed plan)."""
