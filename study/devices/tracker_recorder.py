"""Record a demonstration from a tracked probe to the data layout, crash-safe, as frames arrive.

Each new device frame becomes one row of ``demo-<k>.tsv`` (``docs/data-format.md``)::

    t_s x_mm y_mm z_mm qw qx qy qz valid frame quality host_time_s [extra columns ...]

* ``x y z``: the probe tip in the robot base {B} through the chain of eq. (1),
  ``tip2base = tracker2base @ stylus2tracker @ tip2stylus`` (:func:`study.calibration.chain.tip_in_base`),
  when the calibration has both the pivot and the eye-to-hand result; otherwise in the tracker frame
  {N} (the tip if the pivot is known, else the marker origin), and the sidecar says ``"frame": "tracker"``;
* ``qw qx qy qz``: the probe marker's orientation in the same frame;
* ``valid`` 0 for a MISSING / OUT_OF_VOLUME frame, whose position is ``nan`` (never interpolated);
* ``t_s`` from the device frame number (``(frame - first) / rate_hz``, NDI's advice), ``host_time_s``
  the host's monotonic clock at reception.

Crash safety comes from :class:`study.data.DemoWriter`: the sidecar exists with ``clean_stop: false``
before the first row, and every row is flushed as it is written, so a kill -9 loses at most the row
being written; a device that drops out closes the file with ``stop_reason: "device lost: ..."``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.calibration.chain import tip_in_base
from study.calibration.store import CalibrationSet, load_calibration
from study.data.demo import DemoWriter
from study.devices.base import PoseFrame, PoseSource
from study.devices.ndi_capi import CapiCrcError
from study.errors import DataFormatError, DeviceError
from study.geometry import quaternion_from_matrix

__all__ = ["TRACKER_COLUMNS", "RecordingSummary", "TrackerRecorder", "TrackerRowMaker", "record_tracker_demo", "resolve_calibration"]

log = logging.getLogger(__name__)

TRACKER_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "valid", "frame", "quality", "host_time_s")

#: a callback that adds columns to a row: ``extra(probe_frame, all_frames) -> {column: value}``
ExtraColumns = Callable[[PoseFrame, Sequence[PoseFrame]], Mapping[str, Any]]


@dataclass(frozen=True, eq=False)
class RecordingSummary:
    """What a recording did.

    Attributes
    ----------
    path : Path
    n_rows, n_invalid : int
    frames_dropped : int
        Device frames never received (gaps in the frame number).
    crc_errors : int
    clean_stop : bool
    stop_reason : str
    frame : {"base", "tracker"}
    duration_s : float
        From the first to the last row, by the device frame numbers.
    frame_numbers : ndarray, shape (n_rows,)
    written_s : ndarray, shape (n_rows,)
        ``time.monotonic()`` when each row had been written and flushed.
    receive_to_disk_ms : ndarray, shape (n_rows,)
        From reception of the frame on the host to the row being flushed.
    """

    path: Path
    n_rows: int
    n_invalid: int
    frames_dropped: int
    crc_errors: int
    clean_stop: bool
    stop_reason: str
    frame: str
    duration_s: float
    frame_numbers: np.ndarray = field(repr=False)
    written_s: np.ndarray = field(repr=False)
    receive_to_disk_ms: np.ndarray = field(repr=False)

    def latency_percentiles_ms(self) -> tuple[float, float]:
        """(p50, p99) of reception-to-disk latency, ms."""
        if not len(self.receive_to_disk_ms):
            return (math.nan, math.nan)
        p50, p99 = np.percentile(self.receive_to_disk_ms, [50, 99])
        return float(p50), float(p99)


def resolve_calibration(calibration: CalibrationSet | str | Path | None) -> tuple[CalibrationSet | None, str]:
    """Load a calibration (a path, a loaded set or None) and say which file it came from."""
    if calibration is None:
        return None, "none"
    if isinstance(calibration, CalibrationSet):
        return calibration, "given"
    return load_calibration(calibration), str(calibration)


class TrackerRowMaker:
    """Turns probe frames into demo rows (eq. 1 when calibrated); shared by the live and offline recorders.

    Parameters
    ----------
    calibration : CalibrationSet or None
    rate_hz : float
        The device rate: ``t_s = (frame - first_frame) / rate_hz``.
    """

    def __init__(self, calibration: CalibrationSet | None, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        cal = calibration
        self.tip = None if cal is None else cal.tip_in_stylus_mm
        self.tracker2base = None if cal is None else cal.tracker2base
        self.frame = "base" if (self.tip is not None and self.tracker2base is not None) else "tracker"
        self.point = "tip" if self.tip is not None else "marker origin"
        self.first_frame: int | None = None

    def row(self, f: PoseFrame) -> dict[str, Any]:
        """The row (by column name) for one probe frame; invalid frames give ``nan`` positions."""
        if self.first_frame is None:
            self.first_frame = f.frame_number
        t_s = (f.frame_number - self.first_frame) / self.rate_hz
        row: dict[str, Any] = {"t_s": t_s, "frame": f.frame_number, "host_time_s": f.host_time_s, "quality": f.quality}
        if not f.ok:
            row.update(x_mm=math.nan, y_mm=math.nan, z_mm=math.nan, qw=math.nan, qx=math.nan, qy=math.nan, qz=math.nan, valid=0)
            return row
        pose = np.asarray(f.pose_mm)
        to_frame = self.tracker2base if self.frame == "base" else np.eye(4)
        if self.tip is not None:
            p = tip_in_base(to_frame, pose, self.tip)
        else:
            p = pose[:3, 3]
        q = quaternion_from_matrix(to_frame[:3, :3] @ pose[:3, :3])
        row.update(x_mm=p[0], y_mm=p[1], z_mm=p[2], qw=q[0], qx=q[1], qy=q[2], qz=q[3], valid=1)
        return row


def record_tracker_demo(
    source: PoseSource,
    path: str | Path,
    *,
    seconds: float | None = None,
    stop_event: threading.Event | None = None,
    calibration: CalibrationSet | str | Path | None = None,
    meta: Mapping[str, Any] | None = None,
    tool_id: str = "probe",
    extra_columns: Sequence[str] = (),
    extra: ExtraColumns | None = None,
    on_frames: Callable[[list[PoseFrame]], None] | None = None,
    read_timeout_s: float = 1.0,
    max_consecutive_crc_errors: int = 5,
    close_source: bool = True,
) -> RecordingSummary:
    """Record the probe from ``source`` into ``path`` (``demo-<k>.tsv``) until ``seconds`` or ``stop_event``.

    Parameters
    ----------
    source : PoseSource
        A :class:`~study.devices.polaris.PolarisTracker`, an LSL inlet source, ...; connected here if
        it has a ``connected`` attribute that is False.
    path : path-like
        The TSV to create (never overwritten).
    seconds : float, optional
        Duration by the device clock (frame numbers); None records until ``stop_event`` is set.
    stop_event : threading.Event, optional
    calibration : CalibrationSet or path or None
        ``calibration.json``; None (``--no-calibration``, or none stored yet) records in the tracker frame.
    meta : mapping
        Sidecar entries (``modality``, ``synthetic``, ``calibration`` as a path relative to the data root, ...).
    tool_id : str
        Which tool's frames become rows.
    extra_columns, extra :
        Further columns and the callback that fills them for each row (e.g. the M2 live loop's
        ``q1_rad .. q7_rad`` and ``feasible``); a value it does not give is ``nan``.
    on_frames : callable, optional
        Called with every frame's records after its row is written (an LSL outlet's ``push``).
    read_timeout_s : float
        A source silent this long counts as lost.
    max_consecutive_crc_errors : int
        Replies failing their CRC are counted and skipped; this many in a row end the recording.
    close_source : bool
        Close the source at the end.

    Returns
    -------
    RecordingSummary
        Also when the device was lost (``clean_stop`` False, ``stop_reason`` "device lost: ...").
    """
    if seconds is None and stop_event is None:
        raise ValueError("record_tracker_demo: give seconds or a stop_event (or both)")
    if seconds is not None and not seconds > 0:
        raise ValueError(f"record_tracker_demo: seconds must be > 0, got {seconds}")
    clash = set(extra_columns) & set(TRACKER_COLUMNS)
    if clash:
        raise ValueError(f"record_tracker_demo: extra columns {sorted(clash)} repeat the tracker's own columns")
    cal, cal_name = resolve_calibration(calibration)
    if getattr(source, "connected", True) is False:
        source.connect()  # an LSL source learns its rate from the stream here
    rate_hz = float(getattr(source, "rate_hz", math.nan))
    if not rate_hz > 0:
        raise ValueError("record_tracker_demo: the source has no rate_hz; it is needed for t_s")
    maker = TrackerRowMaker(cal, rate_hz)
    sidecar: dict[str, Any] = {
        "source_device": getattr(source, "description", type(source).__name__),
        "rate_hz": rate_hz,
        "frame": maker.frame,
        "point": maker.point,
        "tool": tool_id,
        "calibration": cal_name,
        "synthetic": False,
    }
    if maker.frame == "tracker":
        sidecar["frame_note"] = (
            "positions are in the tracker frame {N}: "
            + ("no calibration was used" if cal is None else "the calibration lacks the pivot (tip) or the eye-to-hand (tracker2base) result")
        )
    sidecar.update(meta or {})
    columns = TRACKER_COLUMNS + tuple(extra_columns)
    writer = DemoWriter(path, columns, sidecar)
    frames_seen: list[int] = []
    written: list[float] = []
    latency: list[float] = []
    crc_errors = consecutive_crc = 0
    first_frame = last_frame = None
    reason, clean = "stopped", True
    # a reader thread polls the device so that a slow write (the writer's periodic fsync, a busy disk)
    # never makes the recorder miss a device frame; the queue is normally empty
    inbox: queue.Queue = queue.Queue()
    halt = threading.Event()
    reader = threading.Thread(target=_read_into, args=(source, inbox, halt, read_timeout_s), name="tracker-reader", daemon=True)
    reader.start()
    try:
        while True:
            if stop_event is not None and stop_event.is_set():
                break
            try:
                item = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            if isinstance(item, CapiCrcError):
                crc_errors += 1
                consecutive_crc += 1
                log.warning("%s", item)
                if consecutive_crc >= max_consecutive_crc_errors:
                    reason, clean = f"device lost: {consecutive_crc} replies in a row failed their CRC ({item})", False
                    break
                continue
            if isinstance(item, DeviceError):
                reason, clean = f"device lost: {item}", False
                break
            if isinstance(item, BaseException):
                raise item
            frames = item
            consecutive_crc = 0
            probe = next((f for f in frames if f.tool_id == tool_id), None)
            if probe is None:
                raise DeviceError(f"{sidecar['source_device']}: no tool {tool_id!r} in the frame (tools: {[f.tool_id for f in frames]})")
            if seconds is not None and first_frame is not None and (probe.frame_number - first_frame) / rate_hz >= seconds:
                break
            row = maker.row(probe)
            if extra is not None:
                added = dict(extra(probe, frames))
                unknown = set(added) - set(extra_columns)
                if unknown:
                    raise DataFormatError(f"{path}: the extra-columns callback gave {sorted(unknown)}, not declared in extra_columns")
                row.update(added)
            writer.write_row(row)
            done = time.monotonic()
            if first_frame is None:
                first_frame = probe.frame_number
            last_frame = probe.frame_number
            frames_seen.append(probe.frame_number)
            written.append(done)
            latency.append((done - probe.host_time_s) * 1e3)
            if on_frames is not None:
                on_frames(frames)
            if seconds is not None and (probe.frame_number - first_frame + 1) / rate_hz >= seconds - 1e-9:
                break  # the next frame would start after the requested duration
    except KeyboardInterrupt:
        reason = "stopped (interrupted by the operator)"
    except BaseException as exc:
        writer.close(clean=False, reason=f"{type(exc).__name__}: {exc}")
        _stop_reader(reader, halt, read_timeout_s)
        if close_source:
            _close_quietly(source)
        raise
    _stop_reader(reader, halt, read_timeout_s)
    dropped = 0  # device frames missing between the first and the last row
    if frames_seen:
        gaps = np.diff(np.asarray(frames_seen))
        dropped = int(np.sum(gaps[gaps > 1] - 1))
    lat = np.asarray(latency)
    p50, p99 = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99))) if len(lat) else (None, None)
    meta_out = writer.close(
        clean=clean,
        reason=reason,
        extra={
            "frames_dropped": dropped,
            "crc_errors": crc_errors,
            "first_frame": first_frame,
            "last_frame": last_frame,
            "receive_to_disk_ms": {"p50": p50, "p99": p99},
        },
    )
    if close_source:
        _close_quietly(source)
    if not clean:
        log.warning("%s: recording cut: %s (%d rows kept)", path, reason, writer.n_rows)
    duration = 0.0 if first_frame is None or last_frame is None else (last_frame - first_frame) / rate_hz
    return RecordingSummary(
        path=Path(path),
        n_rows=int(meta_out["n_rows"]),
        n_invalid=int(meta_out["n_invalid"]),
        frames_dropped=dropped,
        crc_errors=crc_errors,
        clean_stop=clean,
        stop_reason=reason,
        frame=maker.frame,
        duration_s=duration,
        frame_numbers=np.asarray(frames_seen, dtype=np.int64),
        written_s=np.asarray(written),
        receive_to_disk_ms=lat,
    )


def _read_into(source: PoseSource, inbox: queue.Queue, halt: threading.Event, timeout_s: float) -> None:
    """Reader thread: device frames (or the error that ended reading) into ``inbox``."""
    while not halt.is_set():
        try:
            inbox.put(source.read(timeout_s))
        except CapiCrcError as exc:
            inbox.put(exc)
        except BaseException as exc:
            inbox.put(exc)
            return


def _stop_reader(reader: threading.Thread, halt: threading.Event, timeout_s: float) -> None:
    halt.set()
    reader.join(timeout_s + 2.0)  # the source must not be closed while a read is in flight
    if reader.is_alive():
        log.warning("the tracker reader thread did not stop within %.1f s", timeout_s + 2.0)


def _close_quietly(source: PoseSource) -> None:
    try:
        source.close()
    except (DeviceError, OSError) as exc:
        log.info("closing the source: %s", exc)


class TrackerRecorder:
    """:func:`record_tracker_demo` in a background thread, for the session runner and the console.

    ``start()`` returns at once; ``stop()`` ends the recording cleanly and returns the summary.
    The source must not be read by anyone else meanwhile (subscribe with ``on_frames`` instead).
    """

    def __init__(self, source: PoseSource, path: str | Path, **kwargs: Any) -> None:
        self._stop = threading.Event()
        self._kwargs = dict(kwargs, stop_event=self._stop)
        self._source = source
        self._path = path
        self._thread: threading.Thread | None = None
        self.summary: RecordingSummary | None = None
        self.error: BaseException | None = None

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("TrackerRecorder.start() called twice")
        self._thread = threading.Thread(target=self._run, name="tracker-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.summary = record_tracker_demo(self._source, self._path, **self._kwargs)
        except BaseException as exc:  # reported by stop()
            self.error = exc

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout_s: float = 5.0) -> RecordingSummary:
        """Stop and return the summary (re-raises what ended the recording abnormally)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self.error is not None:
            raise self.error
        if self.summary is None:
            raise DeviceError(f"{self._path}: the recorder did not stop within {timeout_s} s")
        return self.summary
