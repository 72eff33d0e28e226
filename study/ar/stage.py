"""The M2 stage of the recording pipeline: tracker frame -> RCM configuration -> verdict -> headset, and the M2 row.

:class:`ArStage` is the per-frame stage (:class:`study.recording.pipeline.Stage`) of every M2
recording, live or simulated, in the console's process or in a capture process of its own.  For each
batch of probe frames it solves the newest (:class:`~study.ar.feasibility.RcmEvaluator`: eq. (1), the
RCM-constrained configuration and its feasibility), packs it as OpenIGTLink messages in the headset
frame (:mod:`study.ar.messages`) and hands them to ``publish`` (a
:class:`~study.ar.server.HeadsetServer`, which drops stale frames per client).  Frames that piled up
while it was busy are recorded with their position only (``feasible`` = nan), so nothing measured is
ever lost.

One ``demo-<k>.tsv`` row per tracker frame (``docs/data-format.md``, the M2 recording)::

    t_s x_mm y_mm z_mm valid frame qw qx qy qz q1_rad .. q7_rad feasible tip_error_mm rcm_error_mm
    probe_rcm_mm host_time_s quality

and the sidecar gets a ``feasibility`` summary, so the analysis can say how much of the demo was feasible.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.ar.feasibility import PROBE_MISSING, ArFrame, FeasibilityLimits, RcmEvaluator
from study.ar.messages import (
    DEFAULT_HEADER_VERSION,
    HEADER_VERSIONS,
    HeadsetFrames,
    pack_frame,
    scene_transforms_mm,
)
from study.data import JOINT_COLUMNS, QUATERNION_COLUMNS
from study.devices.base import PoseFrame
from study.errors import StudyError
from study.geometry import quaternion_from_matrix
from study.protocol import Protocol
from study.recording.pipeline import Row
from study.recording.rows import tracker_facts

__all__ = ["M2_COLUMNS", "NOT_EVALUATED", "ArCalibration", "ArStage", "ArStageSpec", "ArStats", "feasibility_summary"]

M2_COLUMNS = (
    "t_s", "x_mm", "y_mm", "z_mm", "valid", "frame", *QUATERNION_COLUMNS, *JOINT_COLUMNS, "feasible",
    "tip_error_mm", "rcm_error_mm", "probe_rcm_mm", "host_time_s", "quality",
)  # fmt: skip
NOT_EVALUATED = "not_evaluated"
_NAN4 = (math.nan,) * 4
_NAN7 = (math.nan,) * 7


def feasibility_summary(counts: Mapping[str, int]) -> dict[str, Any]:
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


@dataclass(frozen=True, eq=False)
class ArCalibration:
    """The three calibrated transforms the M2 stage needs (mm).

    Attributes
    ----------
    tracker2base : ndarray, shape (4, 4)
        ^B_N T, eye-to-hand (eqs. 2-4).
    tip_in_stylus_mm : ndarray, shape (3,)
        ^S_P T, pivot calibration.
    tracker2headset : ndarray, shape (4, 4)
        Headset registration (eq. 5).
    source : str
        Where they came from, for the recording's sidecar (``calibration`` key).
    """

    tracker2base: np.ndarray
    tip_in_stylus_mm: np.ndarray
    tracker2headset: np.ndarray
    source: str

    @classmethod
    def from_file(cls, path: str | Path) -> ArCalibration:
        """From ``calibration.json``; a missing section raises StudyError naming the step to run."""
        from study.calibration.store import load_calibration

        cal = load_calibration(path)
        steps = {"pivot": cal.tip_in_stylus_mm, "hand-eye": cal.tracker2base, "headset": cal.tracker2headset}
        missing = [name for name, value in steps.items() if value is None]
        if missing:
            todo = ", ".join(f"`study calibrate {m}`" for m in missing)
            raise StudyError(
                f"{path}: the live AR stream needs the pivot, hand-eye and headset calibrations; run {todo} first"
            )
        return cls(cal.tracker2base, cal.tip_in_stylus_mm, cal.tracker2headset, str(path))  # type: ignore[arg-type]


@dataclass
class ArStats:
    """Counters of the AR stage; ``latency_s``: tracker reception -> frame handed to the sockets, per solved frame."""

    frames_solved: int = 0
    frames_skipped: int = 0
    frames_feasible: int = 0
    frames_missing: int = 0
    latency_s: list[float] | None = None


class ArStage:
    """Solve, judge, stream and make the M2 row of each probe frame.

    Parameters
    ----------
    evaluator : RcmEvaluator
        Calibration, RCM and solver.
    frames : HeadsetFrames
        ``tracker2base``, ``tracker2headset`` and the RCM, for the stream.
    publish : callable, optional
        ``publish(data: bytes)``: where the packed OpenIGTLink messages of each solved frame go (a
        :meth:`HeadsetServer.publish`); None streams nothing.
    pack_lazily : bool
        Hand ``publish`` the function that packs the frame instead of the bytes (a
        :meth:`HeadsetServer.publish` takes either and packs only for a client): a stream nobody
        watches then costs no packing.
    units : {"m", "mm"}
        Translation unit on the wire.
    header_version : {1, 2}
        OpenIGTLink header version of the messages (:func:`~study.ar.messages.pack_frame`).
    on_frame : callable, optional
        Called with every solved :class:`ArFrame` (keep it short).
    keep_latency : bool
        Keep every solved frame's latency in :attr:`stats` (benchmarks and tests).
    """

    columns = M2_COLUMNS[1:]

    def __init__(
        self,
        evaluator: RcmEvaluator,
        frames: HeadsetFrames,
        publish: Callable[[bytes], Any] | None = None,
        *,
        units: str = "m",
        header_version: int = DEFAULT_HEADER_VERSION,
        on_frame: Callable[[ArFrame], None] | None = None,
        keep_latency: bool = False,
        pack_lazily: bool = False,
    ) -> None:
        if units not in ("m", "mm"):
            raise ValueError(f"units: expected 'm' or 'mm', got {units!r}")
        if header_version not in HEADER_VERSIONS:
            raise ValueError(f"header_version: expected 1 or 2, got {header_version!r}")
        self.header_version = header_version
        self.evaluator = evaluator
        self.frames = frames
        self.publish = publish
        self.units = units
        self.on_frame = on_frame
        self.pack_lazily = pack_lazily
        self.stats = ArStats(latency_s=[] if keep_latency else None)
        self.latest: ArFrame | None = None
        self._wall_minus_mono = time.time() - time.monotonic()

    def meta(self) -> dict[str, Any]:
        return {"frame": "base"}

    def rows(self, batch: Sequence[PoseFrame]) -> list[Row]:
        """Solve the newest frame of ``batch`` (stream it); the older ones are recorded unsolved."""
        self.stats.frames_skipped += len(batch) - 1
        newest = batch[-1]
        frame = self.evaluator.evaluate(
            newest.pose_mm if newest.ok else None,
            frame_number=newest.frame_number,
            host_time_s=newest.host_time_s,
            quality=newest.quality,
        )
        self.stats.frames_solved += 1
        self.stats.frames_feasible += bool(frame.feasible)
        self.stats.frames_missing += not frame.probe_visible
        if self.publish is not None:
            stamp = newest.host_time_s + self._wall_minus_mono
            self.publish(self._packer(frame, stamp) if self.pack_lazily else self._pack(frame, stamp))
        if self.stats.latency_s is not None:
            self.stats.latency_s.append(time.monotonic() - newest.host_time_s)
        self.latest = frame
        if self.on_frame is not None:
            self.on_frame(frame)
        return [*(self._unsolved_row(f) for f in batch[:-1]), self._row(frame)]

    def _pack(self, frame: ArFrame, stamp: float) -> bytes:
        """The OpenIGTLink messages of one solved frame, stamped ``stamp`` (seconds since 1970)."""
        transforms = scene_transforms_mm(frame, self.evaluator.robot, self.frames)
        return pack_frame(frame, transforms, units=self.units, timestamp=stamp, header_version=self.header_version)

    def _packer(self, frame: ArFrame, stamp: float) -> Callable[[], bytes]:
        return lambda: self._pack(frame, stamp)

    def _row(self, f: ArFrame) -> Row:
        if not f.probe_visible:
            return _m2_row(f.frame_number, f.host_time_s, f.quality, f.status, feasible=f.feasible)
        return _m2_row(
            f.frame_number, f.host_time_s, f.quality, f.status, tip=f.tip_in_base_mm,
            q_wxyz=_quaternion(f.stylus2base_mm), joints=f.q_rad, feasible=f.feasible,
            errors=(f.tip_error_mm, f.rcm_error_mm, f.probe_rcm_distance_mm),
        )  # fmt: skip

    def _unsolved_row(self, f: PoseFrame) -> Row:
        """A frame the stage had no time to solve: its position (eq. (1)), no verdict."""
        if not f.ok:
            return _m2_row(f.frame_number, f.host_time_s, math.nan, NOT_EVALUATED)
        ev = self.evaluator
        s2b = ev.tracker2base @ np.asarray(f.pose_mm, dtype=float)
        tip = (s2b @ np.append(ev.tip_in_stylus_mm, 1.0))[:3]
        return _m2_row(f.frame_number, f.host_time_s, f.quality, NOT_EVALUATED, tip=tip,
                       q_wxyz=_quaternion(s2b))  # fmt: skip

    def sidecar(self, tags: Counter[str], capture: Mapping[str, Any]) -> dict[str, Any]:
        return {**tracker_facts(capture), "feasibility": feasibility_summary(tags)}


def _quaternion(pose: np.ndarray) -> tuple[float, float, float, float]:
    """The canonical ``(w, x, y, z)`` of a pose's rotation, as :func:`~study.geometry.quaternion_from_matrix`.

    scipy's ``from_matrix`` (Markley's method: the largest of the diagonal and the trace picks the
    formula) and ``as_quat(canonical=True)``, operation by operation in Python floats, so the row's
    values are the same to the bit (``tests/ar/test_stage.py`` checks it) at a twentieth of scipy's
    per-call cost.  scipy first orthogonalises a matrix that is not orthonormal within 1e-12; such
    a matrix (never one of the pipeline's) goes to scipy itself.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = pose[:3, :3].tolist()
    if not _orthonormal(r00, r01, r02, r10, r11, r12, r20, r21, r22):
        return tuple(quaternion_from_matrix(pose[:3, :3]).tolist())  # type: ignore[return-value]
    m = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
    trace = r00 + r11 + r22
    decision = (r00, r11, r22, trace)
    choice = 0
    for i in (1, 2, 3):  # the first maximum, as numpy's argmax
        if decision[i] > decision[choice]:
            choice = i
    q = [0.0, 0.0, 0.0, 0.0]  # x, y, z, w
    if choice != 3:
        i, j, k = choice, (choice + 1) % 3, (choice + 2) % 3
        q[i] = 1 - trace + 2 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q = [r21 - r12, r02 - r20, r10 - r01, 1 + trace]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    if w < 0 or (w == 0 and (x < 0 or (x == 0 and (y < 0 or (y == 0 and z < 0))))):
        x, y, z, w = -x, -y, -z, -w
    return w, x, y, z


def _orthonormal(*r: float) -> bool:
    """True if the rows of the 3x3 matrix ``r`` (row after row) are orthonormal within 1e-13, its determinant positive.

    Tighter than scipy's test (1e-12), so that a matrix taken here is one scipy would not orthogonalise.
    """
    a, b, c = r[0:3], r[3:6], r[6:9]
    for u, v, target in ((a, a, 1.0), (b, b, 1.0), (c, c, 1.0), (a, b, 0.0), (a, c, 0.0), (b, c, 0.0)):
        if not abs(u[0] * v[0] + u[1] * v[1] + u[2] * v[2] - target) <= 1e-13:
            return False
    det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])
    return det > 0.5


def _m2_row(
    frame_number: int,
    host_time_s: float,
    quality: float,
    tag: str,
    *,
    tip: Any = None,
    q_wxyz: Any = _NAN4,
    joints: Any = _NAN7,
    feasible: float | bool = math.nan,
    errors: tuple[float, float, float] = (math.nan, math.nan, math.nan),
) -> Row:
    """One M2 row after ``t_s`` (:data:`M2_COLUMNS`); no ``tip``: the probe was not seen (``valid`` 0, nan)."""
    visible = tip is not None
    position = tuple(tip) if visible else (math.nan,) * 3
    values = (*position, visible, int(frame_number), *q_wxyz, *joints, feasible, *errors, host_time_s, quality)
    return Row(values, tag)


@dataclass(frozen=True, eq=False)
class ArStageSpec:
    """How to build an :class:`ArStage` (picklable, for a capture process): the protocol and the calibration.

    ``units`` and ``header_version`` None take the protocol's ``[headset]`` settings.
    """

    protocol: Protocol
    calibration: ArCalibration
    units: str | None = None
    header_version: int | None = None
    keep_latency: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def build(
        self,
        publish: Callable[[bytes], Any] | None = None,
        on_frame: Callable[[ArFrame], None] | None = None,
        *,
        pack_lazily: bool = False,
    ) -> ArStage:
        """The stage with the protocol's RCM, limits and headset units and this calibration.

        ``pack_lazily``: ``publish`` takes the function that packs a frame (:class:`ArStage`).
        """
        proto, cal = self.protocol, self.calibration
        evaluator = RcmEvaluator(FeasibilityLimits.from_protocol(proto), cal.tracker2base, cal.tip_in_stylus_mm)
        frames = HeadsetFrames(cal.tracker2base, cal.tracker2headset, proto.rcm.point_mm)
        return ArStage(
            evaluator,
            frames,
            publish,
            units=self.units or proto.headset.units,
            header_version=self.header_version or proto.headset.header_version,
            on_frame=on_frame,
            keep_latency=self.keep_latency,
            pack_lazily=pack_lazily,
        )
