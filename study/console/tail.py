"""Follow a demonstration TSV while its recorder writes it (the console's live view; no Qt).

Every recorder writes rows through :class:`study.data.DemoWriter`, which flushes each row as it
arrives, so reading the growing file is a view over any recorder (simulated participant, Polaris over
CAPI, FRI, the live AR loop) without the console knowing which one runs.  Only complete lines are
taken; a line still being written is read on the next poll.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study.data.demo import JOINT_COLUMNS

__all__ = ["DemoTail", "LiveSample"]


@dataclass(frozen=True)
class LiveSample:
    """What the live view shows after a poll.

    Attributes
    ----------
    n_rows, n_invalid : int
        Rows read so far and how many of them were not valid measurements.
    rate_hz : float
        Rows per second of the host clock over the last ``window_s`` (NaN until two polls).
    valid_fraction : float
        Fraction of valid rows among the last second's rows (NaN if none).
    elapsed_s : float
        ``t_s`` of the newest row (NaN if none).
    feasible : float
        The newest solved ``feasible`` value (1, 0) or NaN if the recorder writes none.
    joints_rad : ndarray, shape (7,), or None
        Newest joint positions, if the recorder writes ``q1_rad`` ... ``q7_rad``.
    """

    n_rows: int
    n_invalid: int
    rate_hz: float
    valid_fraction: float
    elapsed_s: float
    feasible: float
    joints_rad: np.ndarray | None


class DemoTail:
    """Incremental reader of a ``demo-<k>.tsv`` being written.

    Parameters
    ----------
    path : path-like
        The TSV (it may not exist yet).
    window_s : float
        Host-time window of the rate estimate, s.
    max_points : int
        Most recent tip positions kept for drawing.
    """

    def __init__(self, path: str | Path, *, window_s: float = 1.0, max_points: int = 20000) -> None:
        self.path = Path(path)
        self.window_s = float(window_s)
        self.columns: tuple[str, ...] | None = None
        self._offset = 0
        self._partial = b""
        self.n_rows = 0
        self.n_invalid = 0
        self._points: deque[tuple[float, float, float]] = deque(maxlen=max_points)
        self._arrivals: deque[tuple[float, int, int]] = deque()  # (host time, rows, valid rows)
        self._last: dict[str, float] = {}
        self._feasible = math.nan

    @property
    def points_mm(self) -> np.ndarray:
        """Recent tip positions, shape (n, 3), mm (NaN rows where the sample was invalid)."""
        if not self._points:
            return np.zeros((0, 3))
        return np.array(self._points, dtype=float)

    def poll(self, now_s: float | None = None) -> LiveSample:
        """Read what was appended since the last poll and return the live figures."""
        now = time.monotonic() if now_s is None else now_s
        new_rows, new_valid = 0, 0
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                chunk = f.read()
        except FileNotFoundError:
            chunk = b""
        if chunk:
            self._offset += len(chunk)
            data = self._partial + chunk
            lines = data.split(b"\n")
            self._partial = lines.pop()  # incomplete (or empty) tail
            for raw in lines:
                line = raw.decode("utf-8", errors="replace").rstrip("\r")
                if not line:
                    continue
                cells = line.split("\t")
                if self.columns is None:
                    self.columns = tuple(cells)
                    continue
                if len(cells) != len(self.columns):
                    continue
                try:
                    row = dict(zip(self.columns, (float(c) for c in cells)))
                except ValueError:
                    continue
                valid = all(math.isfinite(row.get(c, math.nan)) for c in ("x_mm", "y_mm", "z_mm"))
                if "valid" in row:
                    valid = valid and row["valid"] > 0.5
                self.n_rows += 1
                new_rows += 1
                if valid:
                    new_valid += 1
                else:
                    self.n_invalid += 1
                self._points.append(
                    (row.get("x_mm", math.nan), row.get("y_mm", math.nan), row.get("z_mm", math.nan))
                    if valid
                    else (math.nan,) * 3
                )
                self._last = row
                if math.isfinite(row.get("feasible", math.nan)):
                    self._feasible = row["feasible"]
        self._arrivals.append((now, new_rows, new_valid))
        while len(self._arrivals) > 2 and now - self._arrivals[1][0] >= self.window_s:
            self._arrivals.popleft()
        span = now - self._arrivals[0][0]
        rows_in_window = sum(r for _, r, _ in list(self._arrivals)[1:])
        valid_in_window = sum(v for _, _, v in list(self._arrivals)[1:])
        rate = rows_in_window / span if span > 0 else math.nan
        valid_fraction = valid_in_window / rows_in_window if rows_in_window else math.nan
        joints = None
        if all(c in self._last for c in JOINT_COLUMNS):
            joints = np.array([self._last[c] for c in JOINT_COLUMNS])
        return LiveSample(
            n_rows=self.n_rows,
            n_invalid=self.n_invalid,
            rate_hz=rate,
            valid_fraction=valid_fraction,
            elapsed_s=self._last.get("t_s", math.nan),
            feasible=self._feasible,
            joints_rad=joints,
        )
