"""The M2 demonstration recording: tracker samples plus the solved configuration and its verdict.

One ``demo-<k>.tsv`` row per tracker frame (``docs/data-format.md``): the probe tip in {B}, the
probe marker's orientation, the RCM-constrained joints ``q1_rad .. q7_rad`` and ``feasible``, written
through the crash-safe :class:`~study.data.DemoWriter`.  ``feasible`` is 1 or 0, and ``nan`` for a
frame the live loop had to skip solving because it was behind (the position is still recorded).  The
sidecar gets a ``feasibility`` summary so the analysis can say how much of the demo was feasible.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from study.ar.feasibility import PROBE_MISSING, ArFrame
from study.data import JOINT_COLUMNS, QUATERNION_COLUMNS, DemoWriter
from study.geometry import quaternion_from_matrix

__all__ = ["M2_COLUMNS", "M2Recorder", "feasibility_summary"]

M2_COLUMNS = (
    "t_s", "x_mm", "y_mm", "z_mm", "valid", "frame", *QUATERNION_COLUMNS, *JOINT_COLUMNS, "feasible",
    "tip_error_mm", "rcm_error_mm", "probe_rcm_mm", "host_time_s", "quality",
)  # fmt: skip
NOT_EVALUATED = "not_evaluated"


def feasibility_summary(counts: Counter[str]) -> dict[str, Any]:
    """``{"n_feasible", "n_evaluated", "fraction_feasible", "by_status"}`` from per-status row counts.

    ``n_evaluated`` counts the rows whose frame was solved with the probe visible (not
    ``not_evaluated``, not ``probe_missing``); ``fraction_feasible`` is over those.
    """
    evaluated = sum(n for s, n in counts.items() if s not in (NOT_EVALUATED, PROBE_MISSING))
    feasible = counts.get("feasible", 0)
    return {
        "n_feasible": feasible,
        "n_evaluated": evaluated,
        "fraction_feasible": (feasible / evaluated) if evaluated else None,
        "by_status": dict(sorted(counts.items())),
    }


class M2Recorder:
    """Write M2 samples as they are solved.

    Parameters
    ----------
    path : path-like
        The new ``demo-<k>.tsv`` (never overwritten).
    meta : dict
        Sidecar content (modality, source_device, rate_hz, calibration, synthetic, ...);
        ``frame`` defaults to ``base``.
    rate_hz : float, optional
        The tracker's frame rate: ``t_s`` then follows the device frame numbers,
        ``(frame - first) / rate_hz`` (NDI's advice, as the tracker recorder does); without it,
        ``t_s`` is the host reception time since the first row.
    n_frames : int, optional
        The demonstration's length in device frames: rows whose frame number lies ``n_frames`` or
        more past the first row's are not written, and :attr:`complete` is set once the last frame of
        the span (or a later one) has arrived.

    Attributes
    ----------
    written_s : list of float or None
        Set it to a list to collect ``time.monotonic()`` after each row is written and flushed
        (frame-to-disk latency in benchmarks).
    complete : threading.Event
        Set when the ``n_frames`` span is recorded.
    """

    def __init__(self, path: str | Path, meta: dict[str, Any] | None = None, *, rate_hz: float | None = None,
                 n_frames: int | None = None) -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
        if n_frames is not None and n_frames < 1:
            raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
        meta = {"frame": "base", **(meta or {})}
        if rate_hz is not None:
            meta.setdefault("rate_hz", float(rate_hz))
        self.rate_hz = rate_hz
        self.writer = DemoWriter(path, M2_COLUMNS, meta)
        self.path = self.writer.path
        self._t0: float | None = None
        self._first_frame: int | None = None
        self.counts: Counter[str] = Counter()
        self.written_s: list[float] | None = None
        self.n_frames = n_frames
        self.complete = threading.Event()

    def write(self, frame: ArFrame, *, evaluated: bool = True) -> None:
        """Append one row; ``evaluated=False`` records the position without a verdict."""
        if self._t0 is None:
            self._t0 = frame.host_time_s
            self._first_frame = frame.frame_number
        if self.n_frames is not None:
            past = frame.frame_number - self._first_frame
            if past >= self.n_frames - 1:
                self.complete.set()
            if past >= self.n_frames:
                return
        if self.rate_hz is not None:
            t = (frame.frame_number - self._first_frame) / self.rate_hz
        else:
            t = frame.host_time_s - self._t0
        if frame.probe_visible:
            q_wxyz = quaternion_from_matrix(frame.stylus2base_mm[:3, :3])
            tip = frame.tip_in_base_mm
        else:
            q_wxyz = np.full(4, np.nan)
            tip = np.full(3, np.nan)
        status = frame.status if evaluated else NOT_EVALUATED
        self.counts[status] += 1
        if not evaluated:
            joints = [math.nan] * 7
            flag: float | bool = math.nan
        else:
            joints = list(frame.q_rad) if frame.probe_visible else [math.nan] * 7
            flag = frame.feasible
        row = [t, *tip, bool(frame.probe_visible), int(frame.frame_number), *q_wxyz, *joints, flag]
        if evaluated and frame.probe_visible:
            row += [frame.tip_error_mm, frame.rcm_error_mm, frame.probe_rcm_distance_mm]
        else:
            row += [math.nan, math.nan, frame.probe_rcm_distance_mm if frame.probe_visible else math.nan]
        row += [frame.host_time_s, frame.quality]
        self.writer.write_row(row)
        if self.written_s is not None:
            self.written_s.append(time.monotonic())

    def summary(self) -> dict[str, Any]:
        """``{"n_feasible", "n_evaluated", "fraction_feasible", "by_status"}`` of the rows so far.

        ``fraction_feasible`` is over the evaluated samples with the probe visible.
        """
        return feasibility_summary(self.counts)

    def close(self, *, clean: bool = True, reason: str = "stopped") -> dict[str, Any]:
        """Finalise the sidecar (with the feasibility summary) and return it."""
        return self.writer.close(clean=clean, reason=reason, extra={"feasibility": self.summary()})

    @property
    def closed(self) -> bool:
        return self.writer.closed
