"""Do two simulated studies of the same seed hold the same data?

A study's files are a function of its seed, except the fields that record when and on which host
process they were made: wall-clock time stamps, the host's receive times, the loopback port of the
virtual KRC, the pseudo-terminal of the tracker's serial line, the link's measured latency and
jitter, the writer's receive-to-disk times and the replay check's run time.
:func:`tree_differences` compares two data roots file by file with those fields left out
(:data:`WALL_CLOCK_KEYS`, :data:`WALL_CLOCK_COLUMNS`) and everything else to the byte: sample
values as written, frame numbers, every metric in a sidecar or session log.

Used by the tests (a study run with worker processes against one without) and by
``benchmarks/bench_main.py`` (today's code against the baseline commit).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["WALL_CLOCK_COLUMNS", "WALL_CLOCK_KEYS", "tree_differences"]

#: JSON keys (at any depth) whose values are wall-clock or host facts, not data
WALL_CLOCK_KEYS = frozenset(
    {
        "time_utc",
        "monotonic_s",
        "start_time_utc",
        "end_time_utc",
        "written_utc",
        "completed_utc",
        "krc_address",
        "latency_ms",
        "jitter_ms",
        "receive_to_disk_ms",
        "elapsed_s",
        "realtime_factor",
    }
)
#: TSV columns whose values are wall-clock or host facts
WALL_CLOCK_COLUMNS = frozenset({"host_time_s", "enrolled_utc"})
#: the pseudo-terminal the kernel gave the tracker simulator's serial line (in ``source_device``)
_PTY = re.compile(r"/dev/pts/\d+")


def _without_clock(value: Any, skip: frozenset[str] = WALL_CLOCK_KEYS) -> Any:
    if isinstance(value, dict):
        return {k: _without_clock(v, skip) for k, v in value.items() if k not in skip}
    if isinstance(value, list):
        return [_without_clock(v, skip) for v in value]
    if isinstance(value, str):
        return _PTY.sub("/dev/pts/N", value)
    return value


def _json_difference(a: Any, b: Any, where: str = "") -> str | None:
    """The first path at which two JSON values differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{where}.{key} only in {'the second' if key not in a else 'the first'}"
            found = _json_difference(a[key], b[key], f"{where}.{key}")
            if found:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} against {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = _json_difference(x, y, f"{where}[{i}]")
            if found:
                return found
        return None
    return None if a == b else f"{where}: {a!r} against {b!r}"


def _tsv_difference(a: str, b: str) -> str | None:
    rows_a, rows_b = a.splitlines(), b.splitlines()
    header = rows_a[0].split("\t") if rows_a else []
    if not rows_b or rows_b[0].split("\t") != header:
        return "the header differs"
    if len(rows_a) != len(rows_b):
        return f"{len(rows_a) - 1} against {len(rows_b) - 1} rows"
    keep = [j for j, name in enumerate(header) if name not in WALL_CLOCK_COLUMNS]
    for i, (ra, rb) in enumerate(zip(rows_a, rows_b, strict=True)):
        if ra == rb:
            continue
        ca, cb = ra.split("\t"), rb.split("\t")
        for j in keep:
            if j >= len(ca) or j >= len(cb) or ca[j] != cb[j]:
                return f"row {i}, column {header[j]}: {ca[j : j + 1]} against {cb[j : j + 1]}"
    return None


def _file_difference(fa: Path, fb: Path, skip: frozenset[str]) -> str | None:
    data_a, data_b = fa.read_bytes(), fb.read_bytes()
    if data_a == data_b:
        return None
    if fa.suffix == ".json":
        return _json_difference(_without_clock(json.loads(data_a), skip), _without_clock(json.loads(data_b), skip))
    if fa.suffix == ".jsonl":
        lines_a, lines_b = data_a.decode().splitlines(), data_b.decode().splitlines()
        if len(lines_a) != len(lines_b):
            return f"{len(lines_a)} against {len(lines_b)} records"
        for i, (la, lb) in enumerate(zip(lines_a, lines_b, strict=True)):
            found = _json_difference(_without_clock(json.loads(la), skip), _without_clock(json.loads(lb), skip))
            if found:
                return f"record {i + 1}{found}"
        return None
    if fa.suffix == ".tsv":
        return _tsv_difference(data_a.decode(), data_b.decode())
    return "the bytes differ"


def tree_differences(a: str | Path, b: str | Path, also_skip: Iterable[str] = ()) -> list[str]:
    """Every file of two data roots whose data differ, with the first difference; [] if none.

    Files are compared by their relative paths; a file in one root only is a difference.
    ``also_skip`` names further JSON keys to leave out (a field one version of the code adds).
    """
    skip = WALL_CLOCK_KEYS | frozenset(also_skip)
    a, b = Path(a), Path(b)
    names_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    names_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    found = [f"{name}: only in {a if name in names_a else b}" for name in sorted(names_a ^ names_b)]
    for name in sorted(names_a & names_b):
        diff = _file_difference(a / name, b / name, skip)
        if diff:
            found.append(f"{name}: {diff}")
    return found
