"""Kinesthetic capture (modality M1): a hand-guided demonstration over FRI, through the recording pipeline.

:func:`record_robot_demo` builds the one pipeline (:mod:`study.recording`) with the robot as its
source (:class:`~study.devices.fri.source.FriSource`: the handshake into gravity compensation, an
answer every FRI cycle) and :class:`RobotRows` as its stage: one row per FRI cycle with the tool tip
in {B} by forward kinematics of the measured joints (eq. 12, ``X = phi(q)``, the protocol's tool
length) and ``t_s`` from the KRC's time stamps.  The writer is the pipeline's: the sidecar first with
``clean_stop: false``, every row flushed.  Faults are the source's (``device lost``, ``device
degraded``), every row before them kept; sequence gaps are counted (``fri.n_missing``), never
interpolated.

On the wall clock the FRI exchange runs in the pipeline's capture thread and the rows are made and
written in its stage thread, so an answer never waits for a flush or an fsync; while recording, the
interpreter's switch interval is bounded (0.2 ms) so that neither thread can hold the interpreter
lock across an FRI cycle, and the objects alive when it starts are frozen out of the garbage
collector (a collection then scans only the recording's own).  On the virtual KRC's lock-step clock
one thread answers, stages and writes.  :func:`record_robot_demo_in_child` is the same in a process
of its own (the console).
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from math import isfinite, nan, sqrt
from pathlib import Path
from typing import Any

from study.data import JOINT_COLUMNS, QUATERNION_COLUMNS
from study.devices.base import PoseFrame
from study.devices.fri.codec import DEFAULT_REMOTE_PORT
from study.devices.fri.remote import FriRemote
from study.devices.fri.source import FriFrame, FriSource, FriSourceSpec
from study.errors import DeviceError
from study.geometry import quaternion_from_rotation
from study.protocol import Protocol, load_protocol
from study.recording.pipeline import Clock, RecordingResult, Row
from study.recording.placement import PipelineSpec, Placement, Scheduling, record
from study.robot.kinematics import chain_floats

__all__ = [
    "ROBOT_DEMO_COLUMNS",
    "RobotDemoSummary",
    "RobotRows",
    "RobotRowsSpec",
    "record_robot_demo",
    "record_robot_demo_in_child",
]

log = logging.getLogger(__name__)

ROBOT_DEMO_COLUMNS = (
    ("t_s", "x_mm", "y_mm", "z_mm")
    + QUATERNION_COLUMNS
    + ("valid", "frame")
    + JOINT_COLUMNS
    + ("device_time_s", "quality", "host_time_s")
)
_SWITCH_INTERVAL_S = 0.0002
NON_FINITE_TAG = "non_finite"  # a measurement whose joints are not all finite: valid 0, pose NaN
_NAN7 = (nan,) * 7


def _all_finite(values: list[float]) -> bool:
    """True if every value is finite: one sum decides (a NaN or an infinity makes it non-finite), the
    exact test only where a finite sum overflowed."""
    total = sum(values)
    return total - total == 0.0 or all(isfinite(v) for v in values)


@dataclass
class RobotDemoSummary:
    """What :func:`record_robot_demo` did.

    Attributes
    ----------
    path : Path
        The demo TSV (its sidecar is next to it).
    n_rows : int
    duration_s : float
        KRC time from the first to the last row.
    clean_stop : bool
    stop_reason : str
    n_missing : int
        Cycles between the first and the last row whose measurement never arrived (sequence gaps).
    n_stale_dropped : int
        Reordered or duplicated measurements dropped unanswered.
    min_quality : str
        The lowest FRI quality seen while recording.
    krc_stat : dict
        The KRC's last statistics block (answer rate, latency, jitter, miss rate, miss counter).
    length_mm : float
        Tool-tip path length (eq. 16) of the recorded rows.
    """

    path: Path
    n_rows: int = 0
    duration_s: float = 0.0
    clean_stop: bool = False
    stop_reason: str = ""
    n_missing: int = 0
    n_stale_dropped: int = 0
    min_quality: str = ""
    krc_stat: dict[str, float] = field(default_factory=dict)
    length_mm: float = 0.0

    @classmethod
    def from_result(cls, result: RecordingResult) -> RobotDemoSummary:
        side = result.sidecar
        fri = side.get("fri") or {}
        return cls(
            result.path,
            result.n_rows,
            result.duration_s,
            result.clean_stop,
            result.stop_reason,
            int(fri.get("n_missing") or 0),
            int(fri.get("n_stale_dropped") or 0),
            str(fri.get("min_quality") or ""),
            dict(fri.get("krc_stat_last") or {}),
            float(result.stats.get("tool_path_mm") or 0.0),
        )


@dataclass
class RobotRowStats:
    """The tool tip's path length (eq. 16) over the rows made so far, mm."""

    tool_path_mm: float = 0.0


class RobotRows:
    """FRI frames -> M1 rows: tool tip and flange orientation by forward kinematics of the measured joints (eq. 12).

    One pass of :func:`~study.robot.kinematics.chain_floats` and the closed-form quaternion per row
    (this runs once per FRI cycle).

    Parameters
    ----------
    tool_length_mm : float
        The instrument's shaft length (the protocol's ``[tool]``).
    """

    columns = ROBOT_DEMO_COLUMNS[1:]

    def __init__(self, tool_length_mm: float) -> None:
        self.tool_length_m = tool_length_mm / 1000.0
        self.stats = RobotRowStats()
        self._last_tip: tuple[float, float, float] | None = None

    def meta(self) -> dict[str, Any]:
        return {"frame": "base", "tool_length_mm": self.tool_length_m * 1000.0}

    def rows(self, batch: Sequence[PoseFrame]) -> list[Row]:
        return [self.row(f) for f in batch]

    def row(self, f: PoseFrame) -> Row:
        """The row of one frame (after ``t_s``); a frame whose joints are not all finite gives a NaN pose, ``valid`` 0.

        The chain in plain floats (:func:`~study.robot.kinematics.chain_floats`): the same numbers as
        :func:`~study.robot.kinematics.chain_state`, without the arrays of a state no one else reads.
        """
        if isinstance(f, FriFrame):
            qs = f.joint_values
        else:
            q = f.joints_rad
            assert q is not None, "a robot frame carries its measured joints"
            qs = q.tolist()
        tail = (f.frame_number, *qs, f.device_time_s, int(f.quality), f.host_time_s)
        if not _all_finite(qs):  # never a valid row from a non-finite joint value
            return Row((*_NAN7, 0, *tail), NON_FINITE_TAG)
        rotation, (tx, ty, tz) = chain_floats(qs, self.tool_length_m)[2:4]
        x, y, z = 1000.0 * tx, 1000.0 * ty, 1000.0 * tz
        quat = quaternion_from_rotation((rotation[0:3], rotation[3:6], rotation[6:9]))
        if self._last_tip is not None:
            lx, ly, lz = self._last_tip
            self.stats.tool_path_mm += sqrt((x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2)
        self._last_tip = (x, y, z)
        return Row((x, y, z, *quat, 1, *tail))

    def sidecar(self, tags: Counter[str], capture: Mapping[str, Any]) -> dict[str, Any]:
        return {"fri": {**capture.get("fri", {}), "n_non_finite": int(tags.get(NON_FINITE_TAG, 0))}}


class RobotRowsSpec:
    """A picklable recipe for :class:`RobotRows`."""

    def __init__(self, tool_length_mm: float) -> None:
        self.tool_length_mm = float(tool_length_mm)

    def build(self, publish: Any = None, on_frame: Any = None) -> RobotRows:
        return RobotRows(self.tool_length_mm)


@contextmanager
def _interpreter_for_fri_cycles() -> Iterator[None]:
    """While recording: a bounded switch interval, so that the stage thread cannot hold the GIL across an
    FRI cycle, and the objects alive at the start frozen out of the cyclic garbage collector.

    Unfrozen, the first collection of an older generation during a recording scans everything the
    imports and the handshake left (about 70 000 objects: 1.5 ms holding the GIL, a missed 1 ms cycle);
    frozen, a collection only scans what the recording itself allocated.  Both are restored afterwards,
    so nothing frozen is kept from the collector for longer than the recording.
    """
    switch = sys.getswitchinterval()
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch)


def _pipeline_spec(source: Any, proto: Protocol, clock: Clock) -> PipelineSpec:
    # the source's packet time-out bounds silence; the pipeline's read time-out is only its upper bound
    return PipelineSpec(
        source, RobotRowsSpec(proto.tool.shaft_length_mm), clock=clock, tool_id="flange", read_timeout_s=5.0
    )


def _meta(
    modality: str, mode: str, synthetic: bool, description: str, extra_meta: Mapping[str, Any] | None
) -> dict[str, Any]:
    return {
        "modality": modality,
        "source_device": description,
        "calibration": "none (tool tip by forward kinematics of the measured joints)",
        "synthetic": bool(synthetic),
        "fri_mode": mode,
        **dict(extra_meta or {}),
    }


def record_robot_demo(
    out: str | Path,
    *,
    port: int = DEFAULT_REMOTE_PORT,
    seconds: float = 60.0,
    protocol: Protocol | str | Path | None = None,
    modality: str = "M1",
    mode: str = "gravity_compensation",
    until_finished: bool = False,
    close_krc: bool = False,
    synthetic: bool = False,
    connect_timeout_s: float = 5.0,
    packet_timeout_s: float = 0.5,
    handshake_timeout_s: float = 5.0,
    extra_meta: dict[str, Any] | None = None,
    remote: FriRemote | None = None,
    scheduling: Scheduling = Scheduling.NORMAL,
    clock: Clock = Clock.WALL,
    stop_event: threading.Event | None = None,
) -> RobotDemoSummary:
    """Record one kinesthetic demonstration from the robot over FRI.

    Parameters
    ----------
    out : path-like
        The ``demo-<k>.tsv`` to create (never overwritten).
    port : int
        UDP port the remote binds (the KRL program sends there).
    seconds : float
        Longest recording (s of KRC time from the first row).
    protocol : Protocol or path, optional
        Gives the tool length for the forward kinematics and ``robot.krc_address`` (the only KRC
        accepted, if set; default: the paper's protocol).
    modality : str
        The protocol modality id written to the sidecar.
    mode : {"gravity_compensation", "monitor"}
        ``gravity_compensation`` performs the handshake to CMD in joint impedance with zero stiffness
        and records from the first CMD cycle; ``monitor`` records in MON without commanding.
    until_finished, close_krc, connect_timeout_s, packet_timeout_s, handshake_timeout_s, remote :
        The source's (:class:`~study.devices.fri.source.FriSource`).
    synthetic : bool
        Mark the demo as synthetic (the virtual KRC and a simulated participant).
    extra_meta : dict, optional
        More sidecar keys.
    scheduling : Scheduling
        ``FIFO``: run the FRI loop (and the writer thread) under ``SCHED_FIFO`` while recording;
        recommended at a 1 ms cycle.
    clock : Clock
        ``WALL`` (the default, also against the virtual KRC's lock-step clock): the FRI exchange in the
        capture thread, rows written in the stage thread, so an answer never waits for the disk.
        ``LOCKSTEP`` answers, stages and writes in one thread (a KRC that waits for every answer
        without a time-out).
    stop_event : threading.Event, optional
        The operator's stop: the recording ends cleanly (``"stopped by the operator"``) and the KRC is
        taken out of command mode.

    Returns
    -------
    RobotDemoSummary

    Raises
    ------
    FriTimeoutError
        If no KRC answers or the handshake to CMD does not complete (the file is then left empty
        and flagged ``clean_stop: false``).
    """
    if not seconds > 0:
        raise ValueError(f"seconds: expected a positive duration, got {seconds}")
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    source = FriSource(
        port,
        mode=mode,
        until_finished=until_finished,
        close_krc=close_krc,
        connect_timeout_s=connect_timeout_s,
        packet_timeout_s=packet_timeout_s,
        handshake_timeout_s=handshake_timeout_s,
        remote=remote,
        krc_address=proto.robot.krc_address,
        krl=proto.robot.krl,
    )
    meta = _meta(modality, mode, synthetic, source.description, extra_meta)
    with _interpreter_for_fri_cycles():
        result = record(
            _pipeline_spec(source, proto, clock),
            out,
            meta,
            scheduling=scheduling,
            stop_event=stop_event,
            duration_s=seconds,
        )
    summary = RobotDemoSummary.from_result(result)
    log.info("recorded %d rows to %s (%s)", summary.n_rows, summary.path, summary.stop_reason)
    return summary


def record_robot_demo_in_child(
    out: str | Path,
    *,
    stop_event: threading.Event | None = None,
    scheduling: Scheduling = Scheduling.FIFO,
    port: int = DEFAULT_REMOTE_PORT,
    seconds: float = 60.0,
    protocol: Protocol | str | Path | None = None,
    modality: str = "M1",
    mode: str = "gravity_compensation",
    synthetic: bool = False,
    extra_meta: dict[str, Any] | None = None,
    **source_kwargs: Any,
) -> RobotDemoSummary:
    """:func:`record_robot_demo` in a process of its own (the operator console's M1 path).

    The FRI loop answers every cycle (1 ms) from a capture process (``Placement.CHILD``), so the
    console's painting and plots cannot make an answer late; ``scheduling`` asks for ``SCHED_FIFO``
    there, and the sidecar's ``capture`` entry says which it got.  ``source_kwargs`` are
    :class:`~study.devices.fri.source.FriSource`'s (``remote`` excepted).  A console that dies ends
    the recording as cut.

    Raises
    ------
    DeviceError
        The recorder failed (no KRC, a broken link before the first row) or its process died; the
        rows it wrote are kept, with the sidecar's ``clean_stop: false``.
    """
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    source_kwargs.setdefault("krc_address", proto.robot.krc_address)
    source_kwargs.setdefault("krl", proto.robot.krl)
    spec = FriSourceSpec(port, mode=mode, **source_kwargs)
    meta = _meta(modality, mode, synthetic, f"kuka_lwr4plus (FRI 1.x over UDP 127.0.0.1:{port})", extra_meta)
    result = record(
        _pipeline_spec(spec, proto, Clock.WALL),
        out,
        meta,
        placement=Placement.CHILD,
        scheduling=scheduling,
        stop_event=stop_event,
        duration_s=seconds,
    )
    if result.exit_code not in (0, None) or (result.error is not None and result.n_rows == 0):
        raise DeviceError(f"{out}: the FRI recorder process failed: {result.error}")
    return RobotDemoSummary.from_result(result)
