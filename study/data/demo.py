"""Demonstration recordings: a TSV of samples plus a JSON sidecar (``docs/data-format.md``).

The writer is crash-safe: the sidecar is written (atomically) before the first row with
``"clean_stop": false``; every row is appended and flushed as it arrives (and fsynced about once a
second), so a kill -9 loses at most the row being written; a clean :meth:`DemoWriter.close` rewrites
the sidecar with ``"clean_stop": true`` and the row counts.

The reader keeps every row before a fault (a truncated last line, a non-numeric cell) and says which
file and line the fault is on.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from study.data.jsonio import read_json, write_json_atomic
from study.errors import DataFormatError

__all__ = [
    "DATA_FORMAT_VERSION",
    "JOINT_COLUMNS",
    "QUATERNION_COLUMNS",
    "REQUIRED_COLUMNS",
    "DemoTable",
    "DemoWriter",
    "read_demo",
    "sidecar_path",
    "utc_now_iso",
    "write_demo",
]

DATA_FORMAT_VERSION = 1
REQUIRED_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
JOINT_COLUMNS = tuple(f"q{i}_rad" for i in range(1, 8))
_FSYNC_PERIOD_S = 1.0


def utc_now_iso() -> str:
    """The current UTC time as ISO 8601 with microseconds."""
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def sidecar_path(tsv_path: str | Path) -> Path:
    """``demo-3.tsv`` -> ``demo-3.json``."""
    return Path(tsv_path).with_suffix(".json")


def _format_cell(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    if math.isnan(v):
        return "nan"
    return f"{v:.6f}"  # 1e-6 mm, s or rad: far below any device's resolution


def _check_columns(columns: tuple[str, ...], where: str) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise DataFormatError(
            f"{where}: header is missing the required column(s) {', '.join(missing)} "
            f"(a demo TSV starts with {' '.join(REQUIRED_COLUMNS)})"
        )
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes:
        raise DataFormatError(f"{where}: header repeats the column(s) {', '.join(dupes)}")
    bad = [c for c in columns if not c or any(ch.isspace() for ch in c)]
    if bad:
        raise DataFormatError(f"{where}: header has empty or blank-containing column names {bad!r}")


class DemoWriter:
    """Append demonstration samples to a TSV as they arrive, crash-safe.

    Parameters
    ----------
    path : path-like
        The ``demo-<k>.tsv`` file to create (it must not exist: recordings are never overwritten).
    columns : sequence of str
        Column names; must include ``t_s x_mm y_mm z_mm``.
    meta : dict
        Sidecar content (source device, rate, calibration, modality, ...).  ``format_version``,
        ``columns``, ``start_time_utc``, ``clean_stop`` and the row counts are filled in here.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...] | list[str], meta: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        _check_columns(self.columns, str(self.path))
        if self.path.exists():
            raise DataFormatError(f"{self.path}: already exists; recordings are never overwritten, choose a new demo number")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.meta: dict[str, Any] = {"format_version": DATA_FORMAT_VERSION, **(meta or {})}
        self.meta.update(
            columns=list(self.columns),
            start_time_utc=utc_now_iso(),
            clean_stop=False,
            n_rows=None,
            n_invalid=None,
        )
        write_json_atomic(sidecar_path(self.path), self.meta)
        self._file = open(self.path, "x", encoding="utf-8", newline="\n")
        self._file.write("\t".join(self.columns) + "\n")
        self._file.flush()
        self._last_fsync = time.monotonic()
        self._valid_index = self.columns.index("valid") if "valid" in self.columns else None
        self.n_rows = 0
        self.n_invalid = 0
        self.closed = False

    def write_row(self, row: dict[str, Any] | list[Any] | tuple[Any, ...]) -> None:
        """Append one sample (a dict by column name, or a sequence in column order) and flush it."""
        if self.closed:
            raise DataFormatError(f"{self.path}: writer is closed")
        if isinstance(row, dict):
            unknown = set(row) - set(self.columns)
            if unknown:
                raise DataFormatError(f"{self.path}: row has columns not in the header: {sorted(unknown)}")
            values = [row.get(c, math.nan) for c in self.columns]
        else:
            values = list(row)
            if len(values) != len(self.columns):
                raise DataFormatError(f"{self.path}: row has {len(values)} values, header has {len(self.columns)} columns")
        self._file.write("\t".join(_format_cell(v) for v in values) + "\n")
        self._file.flush()
        self.n_rows += 1
        if self._valid_index is not None and not values[self._valid_index]:
            self.n_invalid += 1
        now = time.monotonic()
        if now - self._last_fsync >= _FSYNC_PERIOD_S:
            os.fsync(self._file.fileno())
            self._last_fsync = now

    def close(self, *, clean: bool = True, reason: str = "stopped", extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Close the file and finalise the sidecar.

        ``clean=False`` (a device dropped out, an abort) keeps ``clean_stop: false`` and records the
        reason, so the analysis can flag the demo.
        """
        if self.closed:
            return self.meta
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self.closed = True
        self.meta.update(
            clean_stop=bool(clean),
            stop_reason=reason,
            end_time_utc=utc_now_iso(),
            n_rows=self.n_rows,
            n_invalid=self.n_invalid if self._valid_index is not None else 0,
        )
        if extra:
            self.meta.update(extra)
        write_json_atomic(sidecar_path(self.path), self.meta)
        return self.meta

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.close(clean=False, reason=f"{exc_type.__name__}: {exc}")


def write_demo(path: str | Path, columns: tuple[str, ...] | list[str], rows: np.ndarray, meta: dict[str, Any] | None = None) -> DemoTable:
    """Write a whole recording at once (simulated demos, reproductions); returns what was written."""
    rows = np.asarray(rows, dtype=float)
    with DemoWriter(path, columns, meta) as w:
        for r in rows:
            w.write_row(r.tolist())
    return read_demo(path)


@dataclass(frozen=True, eq=False)
class DemoTable:
    """A demonstration read from disk.

    Attributes
    ----------
    path : Path
    columns : tuple of str
    data : ndarray, shape (n_rows, n_columns)
        Every complete row before the first fault, as float.
    meta : dict or None
        The JSON sidecar, None if it is missing.
    fault : str or None
        ``"<file>:<line>: <reason>"`` if the file was truncated or corrupt (rows before it are kept).
    """

    path: Path
    columns: tuple[str, ...]
    data: np.ndarray
    meta: dict[str, Any] | None = None
    fault: str | None = None
    problems: tuple[str, ...] = field(default=())

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise DataFormatError(f"{self.path}: no column {name!r} (columns: {' '.join(self.columns)})") from None

    def has(self, name: str) -> bool:
        return name in self.columns

    @property
    def t_s(self) -> np.ndarray:
        return self.column("t_s")

    @property
    def points_mm(self) -> np.ndarray:
        """Tool-tip positions, shape (n, 3), mm (NaN where the sample is invalid)."""
        return self.data[:, [self.columns.index(c) for c in ("x_mm", "y_mm", "z_mm")]]

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of valid samples: the ``valid`` column if present, and finite positions."""
        ok = np.all(np.isfinite(self.points_mm), axis=1)
        if "valid" in self.columns:
            ok &= self.column("valid") > 0.5
        return ok

    @property
    def clean_stop(self) -> bool:
        return bool(self.meta and self.meta.get("clean_stop"))


def read_demo(path: str | Path, *, strict: bool = False) -> DemoTable:
    """Read a demo TSV and its sidecar.

    Parameters
    ----------
    path : path-like
    strict : bool
        If True, a truncated or corrupt row raises :class:`DataFormatError`; by default the rows before
        it are returned and ``DemoTable.fault`` says where it is.

    Raises
    ------
    DataFormatError
        If the file is missing, empty, or its header lacks a required column (always), or on a corrupt
        row when ``strict``.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataFormatError(f"{path}: file not found") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    lines = text.split("\n")
    if not lines or not lines[0].strip():
        raise DataFormatError(f"{path}: line 1: empty file or missing header row ({' '.join(REQUIRED_COLUMNS)} ...)")
    columns = tuple(lines[0].rstrip("\r").split("\t"))
    _check_columns(columns, f"{path}:1")
    ends_with_newline = text.endswith("\n")
    body = lines[1:]
    if ends_with_newline:
        body = body[:-1]  # the empty string after the final newline
    rows: list[list[float]] = []
    fault = None
    for i, line in enumerate(body, start=2):
        is_last = i == len(body) + 1
        if is_last and not ends_with_newline:
            fault = f"{path}:{i}: truncated last line (no line end; the recording was cut); {len(rows)} rows before it kept"
            break
        cells = line.rstrip("\r").split("\t")
        if len(cells) != len(columns):
            fault = f"{path}:{i}: expected {len(columns)} tab-separated values, found {len(cells)}; {len(rows)} rows before it kept"
            break
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            col = columns[cells.index(bad)]
            fault = f"{path}:{i}: column {col!r} has the non-numeric value {bad!r}; {len(rows)} rows before it kept"
            break
    if fault and strict:
        raise DataFormatError(fault)
    data = np.array(rows, dtype=float).reshape(len(rows), len(columns))
    meta = None
    problems = []
    side = sidecar_path(path)
    if side.exists():
        try:
            meta = read_json(side)
        except DataFormatError as exc:
            problems.append(str(exc))
    else:
        problems.append(f"{side}: sidecar missing")
    if meta is not None and meta.get("format_version") not in (None, DATA_FORMAT_VERSION):
        problems.append(f"{side}: format_version {meta.get('format_version')!r}, this reader knows {DATA_FORMAT_VERSION}")
    return DemoTable(path=path, columns=columns, data=data, meta=meta, fault=fault, problems=tuple(problems))


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
