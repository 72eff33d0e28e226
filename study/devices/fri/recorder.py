"""Kinesthetic capture (modality M1): record a hand-guided demonstration over FRI to the data layout.

:func:`record_robot_demo` binds the FRI port as the remote PC, brings the KRC into joint impedance
with zero stiffness (gravity compensation), and writes one row per FRI cycle to a demo TSV through
:class:`~study.data.DemoWriter` (crash-safe: sidecar first with ``clean_stop: false``, every row
flushed).  The tool tip is computed in {B} by forward kinematics of the measured joints
(eq. 12, ``X = phi(q)``) with the protocol's tool length; ``t_s`` is the KRC's time stamp since the
first recorded packet.

A fault ends the recording and is flagged in the sidecar (``clean_stop: false``, ``stop_reason``),
with every row before it kept: the KRC stopped sending (``device lost``), the quality fell below OK
or the KRC left command mode (``device degraded``).  The file is written on a background thread (the
FRI answer never waits for a flush or an fsync), rows handed over in small batches; a kill loses at
most the rows not yet written (about 20 ms of them).  The operator's stop (``stop_event``) ends the
recording cleanly.  Sequence gaps (lost packets) are counted in
the sidecar (``fri.n_missing``); missing cycles are never interpolated.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from math import sqrt
from pathlib import Path
from typing import Any

import numpy as np

from study.data import JOINT_COLUMNS, QUATERNION_COLUMNS, DemoWriter
from study.devices.fri.codec import DEFAULT_REMOTE_PORT, FriControl, FriQuality, FriState, MsrData
from study.devices.fri.errors import FriError
from study.geometry import quaternion_from_rotation
from study.devices.fri.remote import FriIntent, FriRemote, Measurement
from study.devices.scheduling import realtime_scheduling
from study.protocol import Protocol, load_protocol
from study.robot.kinematics import LWR4, chain_state

__all__ = ["ROBOT_DEMO_COLUMNS", "RobotDemoSummary", "record_robot_demo", "record_robot_demo_in_child"]

log = logging.getLogger(__name__)

ROBOT_DEMO_COLUMNS = (
    ("t_s", "x_mm", "y_mm", "z_mm") + QUATERNION_COLUMNS + ("valid", "frame") + JOINT_COLUMNS + ("device_time_s", "quality", "host_time_s")
)
SCRIPT_PHASE_FINISHED = 2  # $FRI_TO_INT[1] of the virtual KRC
_SWITCH_INTERVAL_S = 0.0002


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


def _stat_block(msr: MsrData) -> dict[str, float]:
    return {
        "answer_rate": float(msr.answer_rate),
        "latency_ms": float(msr.latency_s) * 1000.0,
        "jitter_ms": float(msr.jitter_s) * 1000.0,
        "miss_rate": float(msr.miss_rate),
        "miss_counter": int(msr.miss_counter),
    }


class _RowMaker:
    """One TSV row per measurement: tool tip and flange orientation by forward kinematics of the
    measured joints (eq. 12), in one pass of :func:`~study.robot.kinematics.chain_state` and the
    closed-form quaternion (this runs once per FRI cycle)."""

    def __init__(self, model: LWR4) -> None:
        self.model = model
        self.t0: float | None = None
        self.last_tip: tuple[float, float, float] | None = None
        self.length_mm = 0.0

    def row(self, m: Measurement) -> list[Any]:
        msr = m.msr
        q = msr.msr_jnt_pos
        st = chain_state(q, self.model.tool_length_m)
        x, y, z = (1000.0 * v for v in st.tip_m.tolist())
        quat = quaternion_from_rotation(st.flange_rotation.tolist())
        t = float(msr.timestamp_s)
        if self.t0 is None:
            self.t0 = t
        if self.last_tip is not None:
            lx, ly, lz = self.last_tip
            self.length_mm += sqrt((x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2)
        self.last_tip = (x, y, z)
        return [t - self.t0, x, y, z, *quat, 1, m.frame_number, *q.tolist(), t, int(msr.quality), m.host_time_s]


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
    realtime: bool = False,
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
        Gives the tool length for the forward kinematics (default: the paper's protocol).
    modality : str
        The protocol modality id written to the sidecar.
    mode : {"gravity_compensation", "monitor"}
        ``gravity_compensation`` performs the handshake to CMD in joint impedance with zero stiffness
        and records from the first CMD cycle; ``monitor`` records in MON without commanding.
    until_finished : bool
        Also stop when the virtual KRC reports that its scripted participant finished
        (``$FRI_TO_INT[1] == 2``); a real KRL program never sets it unless told to.
    close_krc : bool
        After recording, ask the KRL program to ``friClose`` (ends the virtual KRC's process).
    synthetic : bool
        Mark the demo as synthetic (the virtual KRC and a simulated participant).
    connect_timeout_s, packet_timeout_s, handshake_timeout_s : float
        How long to wait for the first packet, between packets while recording, and for CMD.
    extra_meta : dict, optional
        More sidecar keys.
    remote : FriRemote, optional
        An already open remote to use (it is left open); by default one is opened on ``port`` and closed.
    realtime : bool
        Run the FRI loop (and the file writer thread) under ``SCHED_FIFO`` while recording
        (:func:`~study.devices.scheduling.realtime_scheduling`); recommended at a 1 ms cycle.
    stop_event : threading.Event, optional
        The operator's stop: once it is set the recording ends cleanly (``stop_reason``
        ``"stopped by the operator"``) after the current cycle, and the KRC is taken out of command
        mode as after any other stop.  Set before the first CMD cycle, nothing is recorded but the
        sidecar (zero rows, clean stop).

    Returns
    -------
    RobotDemoSummary

    Raises
    ------
    FriTimeoutError
        If no KRC answers or the handshake to CMD does not complete (nothing is written then).
    """
    if mode not in ("gravity_compensation", "monitor"):
        raise ValueError(f"mode: expected 'gravity_compensation' or 'monitor', got {mode!r}")
    if seconds <= 0:
        raise ValueError(f"seconds: expected a positive duration, got {seconds}")
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    model = LWR4(proto.tool.shaft_length_mm / 1000.0)
    own = remote is None
    remote = remote or FriRemote(port)
    remote.open()
    # the writer thread inherits the policy: under SCHED_FIFO a normal-priority thread holding the
    # GIL could be preempted by other programs and stall the FRI loop (priority inversion)
    rt = realtime and realtime_scheduling(True)
    try:
        first = remote.wait_first(connect_timeout_s)
        if mode == "gravity_compensation":
            remote.intent = FriIntent.GRAVITY_COMPENSATION
            remote.pump_until(lambda m: m.state == FriState.CMD and m.control == FriControl.JNT_IMP, handshake_timeout_s, packet_timeout_s)
        else:
            remote.intent = FriIntent.MONITOR
        cycle_s = float(first.msr.desired_msr_sample_time_s) or 0.001
        meta = {
            "modality": modality,
            "source_device": f"kuka_lwr4plus (FRI 1.x over UDP {remote.host}:{remote.port})",
            "rate_hz": round(1.0 / cycle_s, 3),
            "frame": "base",
            "calibration": "none (tool tip by forward kinematics of the measured joints)",
            "synthetic": bool(synthetic),
            "tool_length_mm": proto.tool.shaft_length_mm,
            "fri_mode": mode,
        }
        meta.update(extra_meta or {})
        summary = _record(remote, out, meta, model, seconds, mode, until_finished, packet_timeout_s, stop_event)
        _leave_command_mode(remote, close_krc, packet_timeout_s)
        return summary
    finally:
        if rt:
            realtime_scheduling(False)
        if own:
            remote.close()


class _BackgroundWriter:
    """Owns the :class:`DemoWriter` on its own thread, so that file creation, flushes and the periodic
    fsync never delay an FRI answer.  Rows are queued in order; an I/O error stops the recording.

    Rows are handed to the thread in small batches (``batch_rows`` rows, or whatever is pending after
    ``max_delay_s``): waking a thread for every 1 ms row costs more than writing the row, and on a
    busy machine each wake-up is a chance for the writer to hold the interpreter lock while an FRI
    answer is due.  A kill loses the rows not yet handed over (at most ``max_delay_s`` of them) and
    those still queued.
    """

    _CLOSE = object()

    def __init__(self, out: str | Path, meta: dict[str, Any], *, batch_rows: int = 32, max_delay_s: float = 0.02) -> None:
        self.error: BaseException | None = None
        self.meta_out: dict[str, Any] | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._out, self._meta = out, meta
        self._pending: list[list[Any]] = []
        self._batch_rows = int(batch_rows)
        self._max_delay_s = float(max_delay_s)
        self._handed_at = time.monotonic()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fri-demo-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        writer = None
        try:
            writer = DemoWriter(self._out, ROBOT_DEMO_COLUMNS, self._meta)
        except BaseException as exc:  # noqa: BLE001 - handed to the recording loop
            self.error = exc
        finally:
            self._ready.set()
        while True:
            item = self._queue.get()
            if isinstance(item, tuple) and item and item[0] is self._CLOSE:
                if writer is not None:
                    _, clean, reason, extra = item
                    self.meta_out = writer.close(clean=clean, reason=reason, extra=extra)
                return
            if writer is None or self.error is not None:
                continue
            try:
                for row in item:
                    writer.write_row(row)
            except BaseException as exc:  # noqa: BLE001
                self.error = exc

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        self._ready.wait(timeout_s)
        if self.error is not None:
            raise self.error

    def put(self, row: list[Any]) -> None:
        """Queue one row (handed to the thread with the next batch)."""
        self._pending.append(row)
        if len(self._pending) >= self._batch_rows:
            self.hand_over()

    def hand_over(self, now: float | None = None) -> None:
        """Give the pending rows to the thread now (the recording loop calls it once per exchange)."""
        if self._pending:
            self._queue.put(self._pending)
            self._pending = []
        self._handed_at = time.monotonic() if now is None else now

    def tick(self, now: float) -> None:
        """Hand the pending rows over if the oldest has waited ``max_delay_s``."""
        if self._pending and now - self._handed_at >= self._max_delay_s:
            self.hand_over(now)

    def close(self, *, clean: bool, reason: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        self.hand_over()
        self._queue.put((self._CLOSE, clean, reason, extra))
        self._thread.join(timeout=30.0)
        if self.meta_out is None:
            raise FriError(f"{self._out}: the demo writer did not finish ({self.error or 'timed out'})")
        return self.meta_out


def _record(
    remote: FriRemote, out: str | Path, meta: dict[str, Any], model: LWR4, seconds: float, mode: str, until_finished: bool,
    packet_timeout_s: float, stop_event: threading.Event | None = None,
) -> RobotDemoSummary:
    summary = RobotDemoSummary(path=Path(out))
    maker = _RowMaker(model)
    start_stale = remote.counters.n_stale_dropped
    min_q = None
    last_msr: MsrData | None = None
    reason, clean = "stopped", True
    writer = _BackgroundWriter(out, meta)
    n_missing = 0
    last_frame: int | None = None
    switch = sys.getswitchinterval()
    sys.setswitchinterval(_SWITCH_INTERVAL_S)  # bound how long the writer thread can hold the GIL
    try:
        last_rx = time.monotonic()
        done = False
        while not done:
            if stop_event is not None and stop_event.is_set():
                reason = "stopped by the operator"
                break
            got = remote.exchange(min(0.05, packet_timeout_s))
            now = time.monotonic()
            if writer.error is not None:
                raise writer.error
            writer.tick(now)
            if not got:
                if now - last_rx > packet_timeout_s:
                    reason, clean = f"device lost: no FRI measurement for {packet_timeout_s:g} s (the KRC stopped sending)", False
                    break
                continue
            last_rx = now
            for m in got:
                msr = m.msr
                if mode == "gravity_compensation" and (msr.quality < FriQuality.OK or msr.state != FriState.CMD):
                    why = f"quality {FriQuality(msr.quality).name}" if msr.quality < FriQuality.OK else f"state {FriState(msr.state).name}"
                    reason, clean = f"device degraded: the KRC left gravity compensation ({why}) at frame {m.frame_number}", False
                    done = True
                    break
                writer.put(maker.row(m))
                if last_frame is not None:
                    n_missing += m.frame_number - last_frame - 1
                last_frame = m.frame_number
                last_msr = msr
                min_q = int(msr.quality) if min_q is None else min(min_q, int(msr.quality))
                if maker.t0 is not None and msr.timestamp_s - maker.t0 >= seconds:
                    done = True
                    break
                if until_finished and int(msr.krl_int[0]) == SCRIPT_PHASE_FINISHED:
                    reason = "stopped: the participant finished"
                    done = True
                    break
    except KeyboardInterrupt:
        writer.close(clean=False, reason="interrupted by the operator")
        raise
    except BaseException as exc:
        try:
            writer.close(clean=False, reason=f"{type(exc).__name__}: {exc}")
        except FriError:
            pass
        raise
    finally:
        sys.setswitchinterval(switch)
    summary.n_missing = n_missing
    summary.n_stale_dropped = remote.counters.n_stale_dropped - start_stale
    summary.min_quality = FriQuality(min_q).name if min_q is not None else ""
    summary.krc_stat = _stat_block(last_msr) if last_msr is not None else {}
    summary.length_mm = maker.length_mm
    fri = {
        "n_missing": summary.n_missing,
        "n_stale_dropped": summary.n_stale_dropped,
        "min_quality": summary.min_quality,
        "krc_stat_last": summary.krc_stat,
        "cycle_ms": float(last_msr.desired_msr_sample_time_s) * 1000.0 if last_msr is not None else None,
    }
    meta_out = writer.close(clean=clean, reason=reason, extra={"fri": fri})
    summary.n_rows = int(meta_out["n_rows"])
    summary.clean_stop = clean
    summary.stop_reason = reason
    if last_msr is not None and maker.t0 is not None:
        summary.duration_s = float(last_msr.timestamp_s) - maker.t0
    log.info("recorded %d rows to %s (%s)", summary.n_rows, summary.path, reason)
    return summary


def _leave_command_mode(remote: FriRemote, close_krc: bool, packet_timeout_s: float) -> None:
    """friStop (back to MON), then optionally friClose; a KRC that is gone is not an error here."""
    try:
        remote.intent = FriIntent.MONITOR
        remote.pump_until(lambda m: m.state != FriState.CMD, 2.0, packet_timeout_s)
        if close_krc:
            remote.intent = FriIntent.CLOSE
            remote.pump_until(lambda m: m.handshake == 30, 2.0, packet_timeout_s)
            # keep answering while the KRL program runs its last cycles, until it falls silent (no
            # packet for 4 cycles, at least 20 ms): the answers no longer matter to a closing KRC
            cycle_s = float(remote.last.msr.desired_msr_sample_time_s) if remote.last is not None else 0.01
            silence_s = max(0.02, 4.0 * cycle_s)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline and remote.exchange(silence_s):
                pass
    except FriError as exc:
        log.info("leaving command mode: %s", exc)


def record_robot_demo_in_child(out: str | Path, *, stop_event: threading.Event | None = None, realtime: bool = True,
                               **kwargs: Any) -> RobotDemoSummary:
    """:func:`record_robot_demo` in a process of its own (the operator console's M1 path).

    The FRI loop answers every cycle (1 ms) from a child (:func:`study.devices.child.run_in_child`),
    so the console's painting and plots cannot make an answer late; ``realtime`` asks for
    ``SCHED_FIFO`` there (normal scheduling with a warning where the OS refuses), and the sidecar's
    ``capture`` entry says which it got.  ``kwargs`` are :func:`record_robot_demo`'s (``remote``
    excepted) and must pickle.  A console that dies ends the recording as cut.

    Raises
    ------
    DeviceError
        The recorder failed (no KRC, a broken link before the first row) or its process died; the
        rows it wrote are kept, with the sidecar's ``clean_stop: false``.
    """
    from study.devices.child import run_in_child
    from study.errors import DeviceError

    if "remote" in kwargs:
        raise ValueError("record_robot_demo_in_child opens its own FriRemote in the child; do not pass remote")
    end = run_in_child(_record_robot_child, {"out": str(out), "realtime": realtime, **kwargs}, stop_event=stop_event,
                       name="fri-recorder")
    if end.result is None:
        raise DeviceError(f"{out}: the FRI recorder process failed: {end.error}")
    return end.result


def _record_robot_child(spec: dict[str, Any], link: Any) -> RobotDemoSummary:
    from study.devices.child import mark_cut

    out = spec.pop("out")
    rt = bool(spec.pop("realtime")) and realtime_scheduling(True)
    extra = {**(spec.pop("extra_meta", None) or {}), "capture": f"own process, {'SCHED_FIFO' if rt else 'normal scheduling'}"}
    summary = record_robot_demo(out, stop_event=link.stop, extra_meta=extra, **spec)
    if link.parent_gone:
        mark_cut(out)
        summary.clean_stop, summary.stop_reason = False, "interrupted: the console process is gone"
    return summary
