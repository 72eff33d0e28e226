"""How far a participant's session is, read from its session log (``sub-<id>/session.jsonl``).

One reading of the log for every view: the console's Start page (the participants table, the
resume prompt at launch) and ``study participants``.

* **not started**: no session log;
* **completed**: the log has ``session_completed``;
* **aborted**: the last ``session_aborted`` comes after the last ``session_resumed``;
* **interrupted**: anything else (the session ended without either, or it is running now).

``steps_done`` counts the ``step_completed`` and ``step_skipped`` records.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from study.data import session_log_path
from study.session.log import read_session_log
from study.session.runner import EventKind

__all__ = ["ProgressState", "SessionProgress", "last_record", "progress_from_records", "session_progress"]


class ProgressState(StrEnum):
    """Where a session stands, as its log says."""

    NOT_STARTED = "not started"
    INTERRUPTED = "interrupted"
    ABORTED = "aborted"
    COMPLETED = "completed"


@dataclass(frozen=True)
class SessionProgress:
    """How far one session is.

    Attributes
    ----------
    state : ProgressState
    steps_done : int
        Steps completed or skipped so far.
    """

    state: ProgressState
    steps_done: int = 0

    @property
    def resumable(self) -> bool:
        """The session can be continued (interrupted, or aborted with ``after_abort``)."""
        return self.state in (ProgressState.INTERRUPTED, ProgressState.ABORTED)

    @property
    def text(self) -> str:
        """``not started``, ``completed``, or ``interrupted, 3 steps done`` / ``aborted, 3 steps done``."""
        if self.resumable:
            return f"{self.state.value}, {self.steps_done} steps done"
        return self.state.value


def progress_from_records(records: Iterable[Mapping[str, Any]]) -> SessionProgress:
    """The progress of a session from its log records (in file order).

    An empty log counts as an interrupted session with nothing done (a log exists).
    """
    events = [str(r.get("event", "")) for r in records]
    done = sum(1 for e in events if e in (EventKind.STEP_COMPLETED, EventKind.STEP_SKIPPED))
    if EventKind.SESSION_COMPLETED in events:
        return SessionProgress(ProgressState.COMPLETED, done)
    last_abort = max((i for i, e in enumerate(events) if e == EventKind.SESSION_ABORTED), default=-1)
    last_resume = max((i for i, e in enumerate(events) if e == EventKind.SESSION_RESUMED), default=-1)
    return SessionProgress(ProgressState.ABORTED if last_abort > last_resume else ProgressState.INTERRUPTED, done)


def session_progress(data_root: str | Path, participant_id: str) -> SessionProgress:
    """The progress of ``participant_id``'s session in ``data_root`` (not started if it has no log)."""
    path = session_log_path(Path(data_root), participant_id)
    if not path.exists():
        return SessionProgress(ProgressState.NOT_STARTED, 0)
    records, _faults = read_session_log(path)
    return progress_from_records(records)


def last_record(records: Sequence[Mapping[str, Any]], *kinds: EventKind) -> Mapping[str, Any] | None:
    """The newest record whose ``event`` is one of ``kinds`` (None if there is none)."""
    return next((r for r in reversed(records) if r.get("event") in kinds), None)
