"""The M2 columns as an add-on to the tracker recorder (``study.devices.tracker_recorder``).

:func:`~study.devices.tracker_recorder.record_tracker_demo` takes ``extra_columns`` and an ``extra``
callback that fills them for every row.  :class:`ArColumns` is that callback for M2: it solves the
RCM configuration for the probe frame, streams it to the headset if a server is given, and returns
``q1_rad .. q7_rad``, ``feasible`` and the residuals, so an M2 demo recorded by the tracker recorder
carries the same columns as one recorded by :class:`~study.ar.live.LiveLoop`::

    cols = ArColumns(evaluator, headset_frames, server)
    record_tracker_demo(tracker, path, stop_event=stop, calibration=cal, meta=meta,
                        extra_columns=cols.columns, extra=cols)

The callback runs in the recorder's writing thread (its reader thread keeps polling the device), so
the solve adds to the time-to-disk of each row but never makes the recorder miss a device frame.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

from study.ar.feasibility import PROBE_MISSING, ArFrame, RcmEvaluator
from study.ar.messages import HeadsetFrames, build_messages, pack_messages, scene_transforms_mm
from study.ar.recorder import feasibility_summary
from study.ar.server import HeadsetServer
from study.data import JOINT_COLUMNS
from study.devices.base import PoseFrame

__all__ = ["AR_EXTRA_COLUMNS", "ArColumns"]

AR_EXTRA_COLUMNS = (*JOINT_COLUMNS, "feasible", "tip_error_mm", "rcm_error_mm", "probe_rcm_mm")


class ArColumns:
    """``extra(probe_frame, all_frames) -> {column: value}`` for the tracker recorder.

    Parameters
    ----------
    evaluator : RcmEvaluator
    frames : HeadsetFrames
    server : HeadsetServer, optional
        Stream every evaluated frame to the headset as well.
    units : {"m", "mm"}
    """

    columns = AR_EXTRA_COLUMNS

    def __init__(self, evaluator: RcmEvaluator, frames: HeadsetFrames, server: HeadsetServer | None = None, *, units: str = "m") -> None:
        self.evaluator = evaluator
        self.frames = frames
        self.server = server
        self.units = units
        self.counts: Counter[str] = Counter()
        self.latest: ArFrame | None = None
        self._wall_minus_mono = time.time() - time.monotonic()

    def __call__(self, probe: PoseFrame, all_frames: Sequence[PoseFrame] = ()) -> Mapping[str, Any]:
        f = self.evaluator.evaluate(
            probe.pose_mm if probe.ok else None,
            frame_number=probe.frame_number,
            host_time_s=probe.host_time_s,
            quality=probe.quality,
        )
        self.latest = f
        self.counts[f.status] += 1
        if self.server is not None:
            transforms = scene_transforms_mm(f, self.evaluator.robot, self.frames)
            ts = probe.host_time_s + self._wall_minus_mono
            self.server.publish(pack_messages(build_messages(f, transforms, units=self.units, timestamp=ts)))
        if f.status == PROBE_MISSING:
            return {"feasible": 0}
        out: dict[str, Any] = dict(zip(JOINT_COLUMNS, (float(v) for v in f.q_rad)))
        out.update(
            feasible=int(f.feasible),
            tip_error_mm=f.tip_error_mm,
            rcm_error_mm=f.rcm_error_mm,
            probe_rcm_mm=f.probe_rcm_distance_mm if math.isfinite(f.probe_rcm_distance_mm) else math.nan,
        )
        return out

    def summary(self) -> dict[str, Any]:
        """Feasibility counts, in the form :class:`~study.ar.recorder.M2Recorder` puts in the sidecar."""
        return feasibility_summary(self.counts)
