"""Demonstration recordings: a TSV of samples plus a JSON sidecar (``docs/data-format.md``).

The writer is crash-safe: the sidecar is written (atomically) before the first row with
``"clean_stop": false``; every row is appended and flushed as it arrives (and fsynced about once a
second), so a kill -9 loses at most the row being written; a clean :meth:`DemoWriter.close` rewrites
the sidecar with ``"clean_stop": true`` and the row counts.

The reader keeps every row before a fault (a truncated last line, a non-numeric cell) and says which
file and line the fault is on.  It reads regular files only, up to a size limit
(:data:`study.data.jsonio.MAX_TSV_BYTES`).

:func:`recording_files` lists the recordings of a folder by their canonical names and
:func:`recording_problem` says why a recording read from disk is not a complete one (cut, unchecked,
discarded, or holding impossible values): the analysis and the XDF export use the same two checks.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from study.data import jsonio
from study.data.jsonio import decode_utf8, read_json, read_regular_file, to_jsonable, write_json_atomic
from study.data.layout import numbered_files
from study.data.records import (
    check_object,
    check_version,
    optional_bool,
    optional_int,
    optional_number,
    optional_str,
    ordered_json,
    require,
    split_known,
)
from study.errors import DataFormatError

__all__ = [
    "DATA_FORMAT_VERSION",
    "JOINT_COLUMNS",
    "QUATERNION_COLUMNS",
    "REQUIRED_COLUMNS",
    "SIDECAR_KEYS",
    "SIDECAR_REQUIRED_KEYS",
    "DemoSidecar",
    "DemoTable",
    "DemoWriter",
    "read_demo",
    "recording_files",
    "recording_problem",
    "read_sidecar",
    "sidecar_path",
    "update_sidecar",
    "utc_now_iso",
    "write_demo",
]

DATA_FORMAT_VERSION = 1
REQUIRED_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
JOINT_COLUMNS = tuple(f"q{i}_rad" for i in range(1, 8))
_FSYNC_PERIOD_S = 1.0
#: A coordinate (any ``*_mm`` column) beyond this magnitude is not a measurement: the robot reaches
#: about 1.2 m from its base and the Polaris volume ends 2.4 m from the camera.
MAX_ABS_MM = 10_000.0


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


#: the %-conversion that formats a value of these exact types as :func:`_format_cell` does ("%.6f"
#: writes NaN as "nan", whatever its sign, and an infinity as "inf"; "%d" writes True as "1")
_CELL_CONVERSIONS: dict[type, str] = {
    float: "%.6f",
    np.float64: "%.6f",
    int: "%d",
    bool: "%d",
    np.int64: "%d",
    np.int32: "%d",
}


def _row_template(types: tuple[type, ...]) -> str | None:
    """The ``%`` template of a TSV line whose cells have these types, or None if one has no conversion."""
    conversions = [_CELL_CONVERSIONS.get(t) for t in types]
    if None in conversions:
        return None
    return "\t".join(conversions) + "\n"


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


#: The keys of a demo sidecar in format version 1 (``docs/data-format.md``), in the documented order.
SIDECAR_KEYS = (
    "format_version",
    "modality",
    "source_device",
    "capture",
    "rate_hz",
    "frame",
    "calibration",
    "synthetic",
    "columns",
    "start_time_utc",
    "end_time_utc",
    "clean_stop",
    "stop_reason",
    "n_rows",
    "n_invalid",
    "participant_id",
    "repetition",
    "discarded",
    "interrupted",
)
#: The keys :class:`DemoWriter` writes itself before the first row, which every sidecar therefore
#: has (``n_rows`` is null while the recording runs).  The other documented keys come from the
#: recorder's metadata and may be absent.
SIDECAR_REQUIRED_KEYS = ("format_version", "columns", "clean_stop", "n_rows")


@dataclass(frozen=True)
class DemoSidecar:
    """The JSON sidecar of a ``demo-<k>.tsv`` (or ``run-<k>.tsv``), format version 1.

    One attribute per documented key (``docs/data-format.md``); None where the key is absent or
    null.  :func:`read_sidecar` reads it, :class:`DemoWriter` writes it.

    Attributes
    ----------
    format_version : int
        1.
    columns : tuple of str
        The TSV header.
    clean_stop : bool
        True only after a clean stop; false while recording and for a cut recording.
    n_rows : int or None
        Rows written; None (null) while the recording runs or after a crash.
    modality, source_device, capture, frame, calibration : str or None
        See the table in ``docs/data-format.md``; ``frame`` is ``base`` or ``tracker``.
    rate_hz : float or None
        Nominal sample rate (Hz), as stored (an int stays an int).
    synthetic : bool or None
        True for simulated participants or devices.
    start_time_utc, end_time_utc : str or None
        ISO 8601.
    stop_reason : str or None
        ``stopped``, ``discarded: <reason>``, ``device lost: ...``, ...
    n_invalid : int or None
        Rows with ``valid`` 0.
    participant_id : str or None
    repetition : int or None
        Which repetition of the protocol this recording was for.
    discarded, interrupted : bool or None
        Set by the session when it does not count the recording / found it cut on resume.
    extra : dict
        Further keys a recorder adds (e.g. ``point``, ``tool``, ``simulation``, the run keys of a
        reproduction), verbatim.
    key_order : tuple of str
        The keys in the order of the file read (so :meth:`to_json` writes the same object back).
    """

    format_version: int
    columns: tuple[str, ...]
    clean_stop: bool
    n_rows: int | None
    modality: str | None = None
    source_device: str | None = None
    capture: str | None = None
    rate_hz: float | None = None
    frame: str | None = None
    calibration: str | None = None
    synthetic: bool | None = None
    start_time_utc: str | None = None
    end_time_utc: str | None = None
    stop_reason: str | None = None
    n_invalid: int | None = None
    participant_id: str | None = None
    repetition: int | None = None
    discarded: bool | None = None
    interrupted: bool | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, repr=False)
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Any, where: str) -> DemoSidecar:
        """Take a sidecar's JSON object apart.

        Parameters
        ----------
        data : object
            The parsed JSON.
        where : str
            The file, for messages.

        Raises
        ------
        DataFormatError
            Naming ``where`` and the key, if a required key is missing, the format version is not
            1, or a documented key has a value of the wrong type.
        """
        obj = check_object(data, where, "a demo sidecar")
        version = check_version(obj, where, DATA_FORMAT_VERSION)
        columns = require(obj, "columns", where)
        if not isinstance(columns, (list, tuple)) or not all(isinstance(c, str) for c in columns):
            raise DataFormatError(f"{where}: key 'columns' is {columns!r}, expected the list of column names")
        clean_stop = optional_bool(obj, "clean_stop", where, required=True)
        rate_hz = optional_number(obj, "rate_hz", where)
        if rate_hz is not None and rate_hz <= 0:
            raise DataFormatError(f"{where}: key 'rate_hz' is {rate_hz!r}, expected a sample rate above 0 Hz")
        n_rows = optional_int(obj, "n_rows", where, required=True)
        if n_rows is not None and n_rows < 0:
            raise DataFormatError(f"{where}: key 'n_rows' is {n_rows!r}, expected a count of rows (0 or more)")
        return cls(
            format_version=version,
            columns=tuple(columns),
            clean_stop=bool(clean_stop),
            n_rows=n_rows,
            modality=optional_str(obj, "modality", where),
            source_device=optional_str(obj, "source_device", where),
            capture=optional_str(obj, "capture", where),
            rate_hz=rate_hz,
            frame=optional_str(obj, "frame", where),
            calibration=optional_str(obj, "calibration", where),
            synthetic=optional_bool(obj, "synthetic", where),
            start_time_utc=optional_str(obj, "start_time_utc", where),
            end_time_utc=optional_str(obj, "end_time_utc", where),
            stop_reason=optional_str(obj, "stop_reason", where),
            n_invalid=optional_int(obj, "n_invalid", where),
            participant_id=optional_str(obj, "participant_id", where),
            repetition=optional_int(obj, "repetition", where),
            discarded=optional_bool(obj, "discarded", where),
            interrupted=optional_bool(obj, "interrupted", where),
            extra=split_known(obj, SIDECAR_KEYS),
            key_order=tuple(obj),
        )

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this sidecar (the same keys, values and order as the file read)."""
        values: dict[str, Any] = {key: getattr(self, key) for key in SIDECAR_KEYS}
        values["columns"] = list(self.columns)
        return ordered_json(values, SIDECAR_REQUIRED_KEYS, self.extra, self.key_order)


def update_sidecar(path: str | Path, **changes: Any) -> DemoSidecar:
    """Change keys of a demo's sidecar on disk (atomically) and return the new record.

    For the session's marks on a recording that is already closed (``discarded``, ``interrupted``,
    a new ``stop_reason``): the other keys keep their values and order, new keys go last, and the
    result is checked as :func:`read_sidecar` reads it before it is written.

    Parameters
    ----------
    path : path-like
        The ``demo-<k>.tsv`` (or its ``.json``).
    **changes
        Keys and their new values (documented or not).

    Raises
    ------
    DataFormatError
        If the sidecar on disk is missing or not a format-1 sidecar, or a change gives a documented
        key a value of the wrong type (the file and the key are named; nothing is written then).
    """
    side = sidecar_path(path)
    content = {**read_sidecar(side).to_json(), **to_jsonable(changes)}
    record = DemoSidecar.from_json(content, str(side))
    write_json_atomic(side, record.to_json())
    return record


def read_sidecar(path: str | Path) -> DemoSidecar:
    """Read the sidecar of a demo (pass the ``.tsv`` or the ``.json``).

    Raises
    ------
    DataFormatError
        The file is missing or not JSON, or (naming the key) not a format-1 sidecar.
    """
    side = sidecar_path(path)
    return DemoSidecar.from_json(read_json(side), str(side))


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

    Attributes
    ----------
    sidecar : DemoSidecar
        The sidecar as last written; ``meta`` is its JSON object.

    Raises
    ------
    DataFormatError
        If the file exists, the columns lack ``t_s x_mm y_mm z_mm``, or ``meta`` gives a documented
        sidecar key a value of the wrong type (the message names the key).
    """

    def __init__(
        self, path: str | Path, columns: tuple[str, ...] | list[str], meta: dict[str, Any] | None = None
    ) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        _check_columns(self.columns, str(self.path))
        if self.path.exists():
            raise DataFormatError(
                f"{self.path}: already exists; recordings are never overwritten, choose a new demo number"
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.sidecar: DemoSidecar
        self.meta: dict[str, Any]
        opening: dict[str, Any] = {"format_version": DATA_FORMAT_VERSION, **(meta or {})}
        opening.update(
            columns=list(self.columns),
            start_time_utc=utc_now_iso(),
            clean_stop=False,
            n_rows=None,
            n_invalid=None,
        )
        self._write_sidecar(opening)
        self._file = open(self.path, "x", encoding="utf-8", newline="\n")
        self._file.write("\t".join(self.columns) + "\n")
        self._file.flush()
        self._last_fsync = time.monotonic()
        self._valid_index = self.columns.index("valid") if "valid" in self.columns else None
        self._templates: dict[tuple[type, ...], str | None] = {}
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
            values = tuple(row.get(c, math.nan) for c in self.columns)
        else:
            values = tuple(row)
            if len(values) != len(self.columns):
                raise DataFormatError(
                    f"{self.path}: row has {len(values)} values, header has {len(self.columns)} columns"
                )
        self._file.write(self._line(values))
        self._file.flush()
        self.n_rows += 1
        if self._valid_index is not None and not values[self._valid_index]:
            self.n_invalid += 1
        now = time.monotonic()
        if now - self._last_fsync >= _FSYNC_PERIOD_S:
            os.fsync(self._file.fileno())
            self._last_fsync = now

    def _line(self, values: tuple[Any, ...]) -> str:
        """The TSV line of one row: one ``%`` formatting per row where its cells' types allow it (the
        templates are kept per combination of types), else :func:`_format_cell` per cell; the same text."""
        types = tuple(map(type, values))
        try:
            template = self._templates[types]
        except KeyError:
            template = self._templates[types] = _row_template(types)
        if template is None:
            return "\t".join(map(_format_cell, values)) + "\n"
        return template % values

    def close(
        self, *, clean: bool = True, reason: str = "stopped", extra: dict[str, Any] | None = None
    ) -> dict[str, Any]:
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
        closing = dict(self.meta)
        closing.update(
            clean_stop=bool(clean),
            stop_reason=reason,
            end_time_utc=utc_now_iso(),
            n_rows=self.n_rows,
            n_invalid=self.n_invalid if self._valid_index is not None else 0,
        )
        if extra:
            closing.update(extra)
        self._write_sidecar(closing)
        return self.meta

    def add_meta(self, entries: dict[str, Any]) -> None:
        """Add sidecar entries known only once the device is connected (before the first row); given keys win."""
        if self.closed or not entries:
            return
        self._write_sidecar({**entries, **self.meta})

    def _write_sidecar(self, content: dict[str, Any]) -> None:
        """Check ``content`` as a :class:`DemoSidecar` and write it (atomically)."""
        side = sidecar_path(self.path)
        self.sidecar = DemoSidecar.from_json(to_jsonable(content), str(side))
        self.meta = self.sidecar.to_json()
        write_json_atomic(side, self.meta)

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.close(clean=False, reason=f"{exc_type.__name__}: {exc}")


def write_demo(
    path: str | Path, columns: tuple[str, ...] | list[str], rows: np.ndarray, meta: dict[str, Any] | None = None
) -> DemoTable:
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
        The JSON sidecar as read, None if it is missing or not JSON.
    fault : str or None
        ``"<file>:<line>: <reason>"`` if the file was truncated or corrupt (rows before it are kept).
    problems : tuple of str
        What is wrong with the sidecar (missing, not JSON, a missing key, ...), one message each.
    sidecar : DemoSidecar or None
        The sidecar as a typed record; None if it is missing or not a format-1 sidecar (``problems``
        says why).
    """

    path: Path
    columns: tuple[str, ...]
    data: np.ndarray
    meta: dict[str, Any] | None = None
    fault: str | None = None
    problems: tuple[str, ...] = field(default=())
    sidecar: DemoSidecar | None = None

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
        ok: np.ndarray = np.all(np.isfinite(self.points_mm), axis=1)
        if "valid" in self.columns:
            ok &= self.column("valid") > 0.5
        return ok

    @property
    def clean_stop(self) -> bool:
        """True if the sidecar says the recording stopped cleanly (False without a sidecar)."""
        return self.sidecar is not None and self.sidecar.clean_stop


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
        If the file is missing, not a regular file, bigger than
        :data:`~study.data.jsonio.MAX_TSV_BYTES`, not UTF-8, empty, or its header lacks a required
        column (always), or on a corrupt row when ``strict``.
    """
    path = Path(path)
    text = decode_utf8(read_regular_file(path, jsonio.MAX_TSV_BYTES), path)
    lines = text.split("\n")
    if not lines or not lines[0].strip():
        raise DataFormatError(f"{path}: line 1: empty file or missing header row ({' '.join(REQUIRED_COLUMNS)} ...)")
    columns = tuple(lines[0].rstrip("\r").split("\t"))
    _check_columns(columns, f"{path}:1")
    ends_with_newline = text.endswith("\n")
    body = lines[1:]
    if ends_with_newline:
        body = body[:-1]  # the empty string after the final newline
    data = _whole_table(body, len(columns)) if ends_with_newline and "\r" not in text else None
    fault = None
    if data is None:
        rows, fault = _rows_before_fault(path, body, columns, ends_with_newline)
        if fault and strict:
            raise DataFormatError(fault)
        data = np.array(rows, dtype=float).reshape(len(rows), len(columns))
    meta = None
    sidecar = None
    problems = []
    side = sidecar_path(path)
    if side.exists():
        try:
            raw = read_json(side)
            meta = raw if isinstance(raw, dict) else None
            sidecar = DemoSidecar.from_json(raw, str(side))
        except DataFormatError as exc:
            problems.append(str(exc))
    else:
        problems.append(f"{side}: sidecar missing")
    return DemoTable(
        path=path, columns=columns, data=data, meta=meta, fault=fault, problems=tuple(problems), sidecar=sidecar
    )


def _whole_table(body: list[str], n_columns: int) -> np.ndarray | None:
    """Every row at once, or None if some row is not ``n_columns`` numbers (then the fault is sought row by row).

    The common case, a complete recording, in one pass of ``float`` over all cells: the same
    conversion the row-by-row reader makes, so the same values.
    """
    if not body or set(map(str.count, body, itertools.repeat("\t"))) != {n_columns - 1}:
        return None
    cells = "\t".join(body).split("\t")
    try:
        values = np.fromiter(map(float, cells), dtype=float, count=len(cells))
    except ValueError:
        return None
    return values.reshape(len(body), n_columns)


def _rows_before_fault(
    path: Path, body: list[str], columns: tuple[str, ...], ends_with_newline: bool
) -> tuple[list[list[float]], str | None]:
    """The rows before the first truncated or corrupt line, and ``"<file>:<line>: <reason>"`` for it (or None)."""
    rows: list[list[float]] = []
    for i, line in enumerate(body, start=2):
        is_last = i == len(body) + 1
        if is_last and not ends_with_newline:
            return rows, (
                f"{path}:{i}: truncated last line (no line end; the recording was cut); {len(rows)} rows before it kept"
            )
        cells = line.rstrip("\r").split("\t")
        if len(cells) != len(columns):
            return rows, (
                f"{path}:{i}: expected {len(columns)} tab-separated values, "
                f"found {len(cells)}; {len(rows)} rows before it kept"
            )
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            col = columns[cells.index(bad)]
            return rows, (
                f"{path}:{i}: column {col!r} has the non-numeric value {bad!r}; {len(rows)} rows before it kept"
            )
    return rows, None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def recording_files(folder: str | Path, stem: str = "demo") -> tuple[list[tuple[int, Path]], list[tuple[Path, str]]]:
    """The recordings ``<stem>-<k>.tsv`` of a folder by their canonical names, and the other ``<stem>-*.tsv``.

    A recording is numbered k = 1, 2, ... without leading zeros (:class:`DemoWriter` is given
    ``demo-<k>.tsv``); ``demo-01.tsv``, ``demo-0.tsv`` or ``demo-1-old.tsv`` are copies or leftovers,
    not recordings, and counting them would count one demonstration twice.

    Returns
    -------
    recordings : list of (int, Path)
        Sorted by k.
    others : list of (Path, str)
        Every other ``<stem>-*.tsv`` with the reason it is not a recording.
    """
    found = numbered_files(folder, stem)
    numbered = {p for _, p in found}
    reason = (
        f"not a {'demonstration' if stem == 'demo' else 'recording'} file name: recordings are "
        f"{stem}-<k>.tsv with k = 1, 2, ... and no leading zeros, so a copy or leftover is not counted"
    )
    others = [(p, reason) for p in sorted(Path(folder).glob(f"{stem}-*.tsv")) if p not in numbered]
    return found, others


def _strip_path(message: str, path: Path) -> str:
    """A reader's message without the file it starts with (``<file>:<line>: x`` -> ``line <line>: x``)."""
    for prefix in (str(path), str(sidecar_path(path))):
        if message.startswith(prefix):
            message = message[len(prefix) :].lstrip(":")
            message = re.sub(r"^(\d+):\s*", r"line \1: ", message).strip()
            break
    return message


def _bad_value(table: DemoTable) -> str | None:
    """The first impossible value of a table: a non-finite time stamp, an infinity, an absurd coordinate."""
    data = table.data
    if data.size == 0 or not _may_hold_bad_value(data, table.columns):
        return None
    for j, name in enumerate(table.columns):
        col = data[:, j]
        if name == "t_s" or name.endswith("time_s"):
            bad = ~np.isfinite(col)
            what = "time stamps must be finite"
        elif name.endswith("_mm"):
            bad = np.isinf(col) | (np.abs(np.nan_to_num(col)) > MAX_ABS_MM)
            what = f"a coordinate is NaN where invalid, else finite and within +-{MAX_ABS_MM:g} mm"
        else:
            bad = np.isinf(col)
            what = "values are finite (NaN where there is none)"
        if bad.any():
            i = int(np.argmax(bad))
            return f"line {i + 2}: column {name!r} is {float(col[i])!r}: {what}"
    return None


def _may_hold_bad_value(data: np.ndarray, columns: tuple[str, ...]) -> bool:
    """Whether :func:`_bad_value` could find anything: the same tests on the whole table at once.

    Almost every recording passes; only one that fails is searched column by column for the first
    bad value and its message.
    """
    times = [j for j, c in enumerate(columns) if c == "t_s" or c.endswith("time_s")]
    coordinates = [j for j, c in enumerate(columns) if c.endswith("_mm") and j not in times]
    return bool(
        np.isinf(data).any()
        or not np.isfinite(data[:, times]).all()
        or (np.abs(data[:, coordinates]) > MAX_ABS_MM).any()  # NaN compares False, as nan_to_num's 0 does
    )


def recording_problem(table: DemoTable, what: str = "demonstration") -> str | None:
    """Why a recording read by :func:`read_demo` is not a complete, usable one; None if it is.

    The checks, in this order: the sidecar is readable (without it the row count and the clean stop
    cannot be checked); the TSV has no fault (a cut or corrupt line); the operator did not discard
    it; it stopped cleanly; it has rows, as many as the sidecar's ``n_rows``; every time stamp is
    finite, no value is infinite and no coordinate (``*_mm``) lies beyond :data:`MAX_ABS_MM`.

    Parameters
    ----------
    table : DemoTable
    what : str
        What the recording is, for the messages (``demonstration``, ``reproduction run``).

    Returns
    -------
    str or None
        The reason, without the file name (the caller names the file).
    """
    path = table.path
    side = table.sidecar
    if side is None:
        why = "; ".join(_strip_path(p, path) for p in table.problems) or "sidecar missing"
        return (
            f"sidecar {sidecar_path(path).name} missing or unreadable ({why}): its row count and clean stop "
            f"cannot be checked, so the {what} is not used"
        )
    if table.fault:
        return f"{_strip_path(table.fault, path)}; an incomplete {what} is not used as a complete one"
    if side.discarded:
        return f"discarded by the operator ({side.stop_reason if side.stop_reason is not None else 'no reason given'})"
    if not side.clean_stop:
        return (
            "recording was cut (sidecar clean_stop false, stop_reason "
            f"{side.stop_reason if side.stop_reason is not None else 'none'!r}); "
            f"rows kept on disk, not used as a complete {what}"
        )
    n = len(table.data)
    if side.n_rows is None:
        return f"the sidecar has no row count (n_rows null) although clean_stop is true; {n} rows not used"
    if n == 0:
        return f"empty {what} (header only, no samples" + (
            f"; the sidecar says {side.n_rows} rows)" if side.n_rows else ")"
        )
    if side.n_rows != n:
        return (
            f"the sidecar says {side.n_rows} rows, the file has {n}: cut or changed after the recording closed; "
            f"an incomplete {what} is not used as a complete one"
        )
    return _bad_value(table)
