"""The session log ``sub-<id>/session.jsonl``: one JSON record per transition or operator action.

Each record is appended and fsynced before the runner acts on it, so an acknowledged action survives
a kill -9 or a power cut.  Every record has::

    {"format_version": 1, "seq": 17, "time_utc": "2026-...", "monotonic_s": 1234.5,
     "event": "demo_completed", ...event-specific keys}

``seq`` counts from 1 across the whole log, including the records of a resumed session;
``monotonic_s`` is the host's monotonic clock (for durations within one process run only).
The reader tolerates a record cut by a crash (it is reported, skipped, and later records are kept).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from study.data import append_jsonl
from study.data.demo import DATA_FORMAT_VERSION, utc_now_iso
from study.errors import DataFormatError

__all__ = ["SessionLog", "format_record", "read_session_log", "short_value"]

log = logging.getLogger(__name__)


def read_session_log(path: str | Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Read a session log.

    Returns
    -------
    records : list of dict
        Every well-formed record, in file order.
    faults : list of str
        ``"<file>:<line>: <reason>"`` for each line that is cut or not a JSON object (skipped).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataFormatError(f"{path}: session log not found") from None
    records: list[dict[str, Any]] = []
    faults: list[str] = []
    for i, line in enumerate(text.split("\n"), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            faults.append(f"{path}:{i}: corrupt or cut record ({exc.msg}), skipped")
            continue
        if not isinstance(rec, dict) or "event" not in rec:
            faults.append(f"{path}:{i}: not a session record (a JSON object with an 'event'), skipped")
            continue
        records.append(rec)
    return records, faults


_HEADER_KEYS = frozenset({"format_version", "seq", "time_utc", "monotonic_s", "event"})


def short_value(v: Any, width: int = 110) -> str:
    """A log value, short: numbers to 4 significant digits, long lists of records counted, long text cut to
    ``width``."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        if len(v) > 4 and all(isinstance(x, dict) for x in v):
            return f"[{len(v)} items]"
        text = "[" + ", ".join(short_value(x, 40) for x in v) + "]"
    elif isinstance(v, dict):
        text = "{" + ", ".join(f"{k}: {short_value(x, 60)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    return text if len(text) <= width else text[: width - 3] + "..."


def format_record(record: dict[str, Any]) -> str:
    """One line for a record: ``seq``, the time of day (UTC), the event, then its non-empty keys, short."""
    rest = ", ".join(
        f"{k}={short_value(v)}" for k, v in record.items() if k not in _HEADER_KEYS and v not in (None, "", [], {})
    )
    return f"{record.get('seq', ''):>4} {str(record.get('time_utc', ''))[11:19]} {record.get('event', ''):<18} {rest}"


class SessionLog:
    """Append-only, fsynced JSON-lines log of one participant's session.

    Parameters
    ----------
    path : path-like
        ``sub-<id>/session.jsonl``; created on the first :meth:`append`.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._seq = 0
        if self.path.exists():
            records, faults = read_session_log(self.path)
            for fault in faults:
                log.warning("%s", fault)
            self._seq = max((int(r.get("seq", 0)) for r in records), default=0)
            self._repair_line_end()

    def _repair_line_end(self) -> None:
        """If a crash cut the last record, end its line so the next record starts on its own line."""
        with open(self.path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return
            f.seek(-1, os.SEEK_END)
            last = f.read(1)
        if last != b"\n":
            with open(self.path, "ab") as f:
                f.write(b"\n")
                f.flush()
                os.fsync(f.fileno())
            log.warning("%s: the last record was cut by a crash; it is kept as it is and skipped by readers", self.path)

    @property
    def exists(self) -> bool:
        return self.path.exists() and self.path.stat().st_size > 0

    def append(self, event: str, **payload: Any) -> dict[str, Any]:
        """Append one record (fsynced) and return it."""
        self._seq += 1
        record = {
            "format_version": DATA_FORMAT_VERSION,
            "seq": self._seq,
            "time_utc": utc_now_iso(),
            "monotonic_s": round(time.monotonic(), 6),
            "event": event,
            **payload,
        }
        append_jsonl(self.path, record)
        return record

    def records(self) -> list[dict[str, Any]]:
        """All well-formed records so far."""
        if not self.path.exists():
            return []
        return read_session_log(self.path)[0]
