"""Crash-safe JSON files and JSON-lines logs.

``write_json_atomic`` writes to a temporary file in the same folder, fsyncs it and renames it over the
target, so a reader sees either the old or the new file, never half of one.  ``append_jsonl`` appends
one record per line and fsyncs, so an acknowledged log entry survives a kill -9 or a power cut.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from study.errors import DataFormatError

__all__ = ["append_jsonl", "fsync_dir", "read_json", "read_jsonl", "to_jsonable", "write_json_atomic"]


def to_jsonable(value: Any) -> Any:
    """Convert numpy arrays and scalars, paths and tuples to plain JSON types (recursively)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON to ``path`` atomically (temp file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(data), indent=2, sort_keys=False, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing or corrupt file raises :class:`DataFormatError` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataFormatError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None


def append_jsonl(path: str | Path, record: dict[str, Any], *, fsync: bool = True) -> None:
    """Append one JSON record as a line to ``path`` and (by default) fsync it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(to_jsonable(record), allow_nan=False) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        if fsync:
            os.fsync(f.fileno())


def read_jsonl(path: str | Path) -> tuple[list[dict[str, Any]], str | None]:
    """Read a JSON-lines log.

    Returns
    -------
    records : list of dict
        Every complete record before the first fault.
    fault : str or None
        ``"<file>:<line>: <reason>"`` for a truncated or corrupt line (typically the last one, cut by
        a crash), else None.
    """
    path = Path(path)
    records: list[dict[str, Any]] = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DataFormatError(f"{path}: file not found") from None
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            return (
                records,
                f"{path}:{i}: corrupt or truncated record ({exc.msg}); {len(records)} records before it kept",
            )
        if not isinstance(rec, dict):
            return records, f"{path}:{i}: expected a JSON object per line; {len(records)} records before it kept"
        records.append(rec)
    return records, None
