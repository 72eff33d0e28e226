"""The one recording pipeline: pose source -> per-frame stage -> crash-safe writer.

Every demonstration, of either modality, on the lab's devices or the simulated rig, is recorded by
:class:`Pipeline` (``docs/recording.md`` draws it with every caller)::

    source (PoseSource)            stage (Stage)                         writer
    -------------------            -------------                         ------
    Polaris / CAPI driver   --->   PoseRows: the tip by eq. (1)   --->   DemoWriter: demo-<k>.tsv,
    FRI remote, LSL inlet          ArStage: RCM solve, verdict,          sidecar first with
    a replay (study.sim)           headset stream, M2 columns            clean_stop false, rows flushed

* **Clock policy** (:class:`Clock`).  ``WALL``: the device keeps its own time (a real tracker, a
  simulator on its wall clock, a paced replay).  A capture thread reads the source and queues every
  frame, so capture never waits for the stage or the disk; a stage thread hands each batch to the
  stage (the AR stage solves the newest frame and records the older ones unsolved) and writes every
  row.  ``LOCKSTEP``: the device measures one frame per request (a simulator's lock-step clock, an
  unpaced replay).  Read, stage and write take turns in the calling thread, so every frame is solved
  and a demonstration records as fast as the processes go.
* **Process placement** (:mod:`study.recording.placement`): in this process, or in a child process
  of its own so that nothing else the console does can cost a frame.
* **One place counts what is written**: a :class:`Recording` writes each row and, in the same step,
  its frame number, reception time and write time, so the file's rows, the sidecar's ``n_rows`` and
  the result's per-row lists are equal by construction.

A source that fails ends the recording with ``clean_stop: false`` and the reason; every row written
before is kept.  A reply that fails its integrity check (:class:`~study.devices.base.CorruptFrameError`)
costs only that frame; :data:`MAX_CONSECUTIVE_BAD_REPLIES` in a row count as a lost device.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from study.data import DemoWriter, read_json, sidecar_path
from study.devices.base import CorruptFrameError, DeviceDegraded, FrameStatus, PoseFrame, PoseSource, SourceExhausted
from study.errors import DataFormatError, DeviceError, StudyError

__all__ = [
    "MAX_CONSECUTIVE_BAD_REPLIES",
    "CaptureStats",
    "Clock",
    "Pipeline",
    "Recording",
    "RecordingResult",
    "Row",
    "Stage",
]

log = logging.getLogger(__name__)

#: corrupted device replies in a row after which the device counts as lost
MAX_CONSECUTIVE_BAD_REPLIES = 5


class Clock(str, Enum):
    """Whose clock paces a recording (one word for it everywhere: code, CLI, sidecars, docs)."""

    WALL = "wall"
    """The device runs on its own clock; a capture thread never lets a frame wait."""
    LOCKSTEP = "lockstep"
    """The device measures one frame per request (a simulated clock); one thread reads, stages, writes."""


@dataclass(frozen=True)
class Row:
    """One row a stage makes for one frame: the values after ``t_s``, and a tag the sidecar counts."""

    values: Sequence[Any]
    tag: str = "ok"


class Stage(Protocol):
    """Per-frame work between the source and the writer, and the columns it writes.

    ``columns`` are the file's columns after ``t_s`` (which the pipeline computes from the device
    clock).  :meth:`rows` is called with every batch of frames, oldest first, whether or not a
    recording is open (a stage may stream); it returns one :class:`Row` per frame.
    """

    columns: tuple[str, ...]

    def meta(self) -> dict[str, Any]:
        """Sidecar entries known when a recording opens (frame, point, ...)."""
        ...

    def rows(self, batch: Sequence[PoseFrame]) -> list[Row]:
        """One row per frame of ``batch``."""
        ...

    def sidecar(self, tags: Counter[str], capture: Mapping[str, Any]) -> dict[str, Any]:
        """Sidecar entries when a recording closes, from its rows' tags and the capture's facts."""
        ...


@dataclass
class CaptureStats:
    """Counters of a pipeline since it was made (streaming included)."""

    frames_received: int = 0
    frames_staged: int = 0
    batches: int = 0
    read_errors: int = 0


@dataclass
class RecordingResult:
    """How one recording ended; what it wrote is in the file and its sidecar.

    Attributes
    ----------
    path : Path
    sidecar : dict
        The sidecar as the recording closed it (as on disk if the recorder died).
    error : str or None
        ``"TypeName: message"`` of what ended it early (a lost device); None after a clean end.
    stats : dict
        The pipeline's counters, the source's (``frames_dropped``, ``crc_errors`` where it counts
        them) and placement facts (``scheduling``).
    frame_numbers, host_time_s, written_s : list
        Per written row: the device frame number, the host's reception time and the time the row
        had been written and flushed (``time.monotonic()``).
    exit_code : int or None
        The child's exit code when the recording ran in a child process.
    duration_s : float
        From the first to the last row, by the file's ``t_s``.
    """

    path: Path
    sidecar: dict[str, Any]
    error: str | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    frame_numbers: list[int] = field(default_factory=list)
    host_time_s: list[float] = field(default_factory=list)
    written_s: list[float] = field(default_factory=list)
    exit_code: int | None = None
    duration_s: float = 0.0

    @property
    def n_rows(self) -> int:
        return int(self.sidecar.get("n_rows") or 0)

    @property
    def n_invalid(self) -> int:
        return int(self.sidecar.get("n_invalid") or 0)

    @property
    def clean_stop(self) -> bool:
        return bool(self.sidecar.get("clean_stop"))

    @property
    def stop_reason(self) -> str:
        return str(self.sidecar.get("stop_reason") or "")

    @property
    def frames_dropped(self) -> int:
        """Device frames between the first and the last row that never arrived."""
        return frames_missing_between(self.frame_numbers)


class Recording:
    """One open ``demo-<k>.tsv``: the only place rows are written and counted.

    Parameters
    ----------
    path : path-like
        The new file (never overwritten).
    stage : Stage
    meta : dict, optional
        Sidecar entries; the stage's :meth:`Stage.meta` and ``rate_hz`` are added unless given.
    rate_hz : float, optional
        The device rate: ``t_s = (frame - first_frame) / rate_hz`` (NDI's advice).  Without it,
        ``t_s`` follows the device's time stamps (FRI), else the host's reception times.
    n_frames : int, optional
        The recording's length in device frames: frames ``n_frames`` or more past the first row's
        are not written, and :attr:`complete` is set once the last frame of the span has arrived.
    duration_s : float, optional
        The recording's length in device time (for sources stamped by the device, without a rate):
        the first row at or past it is the last one written.
    stop_event : threading.Event, optional
        The operator's stop: once it is set no further row is written (a frame the capture thread
        read after the stop is not recorded).
    """

    def __init__(
        self,
        path: str | Path,
        stage: Stage,
        meta: Mapping[str, Any] | None = None,
        *,
        rate_hz: float | None = None,
        n_frames: int | None = None,
        duration_s: float | None = None,
        stop_event: threading.Event | None = None,
    ) -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
        if n_frames is not None and n_frames < 1:
            raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
        self.stage = stage
        self.rate_hz = rate_hz
        self.n_frames = n_frames
        self.duration_s = duration_s
        self.stop_event = stop_event
        full = {**stage.meta(), **dict(meta or {})}
        if rate_hz is not None:
            full.setdefault("rate_hz", float(rate_hz))
        self.writer = DemoWriter(path, ("t_s", *stage.columns), full)
        self.path = self.writer.path
        self.complete = threading.Event()
        self.tags: Counter[str] = Counter()
        self.frame_numbers: list[int] = []
        self.host_time_s: list[float] = []
        self.written_s: list[float] = []
        self.last_t_s: float | None = None
        self._first: PoseFrame | None = None
        self._lock = threading.Lock()

    def _t_s(self, f: PoseFrame) -> float:
        first = self._first
        assert first is not None
        if self.rate_hz is not None:
            return (f.frame_number - first.frame_number) / self.rate_hz
        if f.device_time_s is not None and first.device_time_s is not None:
            return f.device_time_s - first.device_time_s
        return f.host_time_s - first.host_time_s

    def write(self, frames: Sequence[PoseFrame], rows: Sequence[Row]) -> None:
        """Write the rows of these frames (in order), counting each as it is written."""
        with self._lock:
            if self.writer.closed or (self.stop_event is not None and self.stop_event.is_set()):
                return
            for f, row in zip(frames, rows):
                if self.duration_s is not None and self.last_t_s is not None and self.last_t_s >= self.duration_s:
                    break
                if self._first is None:
                    self._first = f
                if self.n_frames is not None:
                    past = f.frame_number - self._first.frame_number
                    if past >= self.n_frames - 1:
                        self.complete.set()
                    if past >= self.n_frames:
                        continue
                t = self._t_s(f)
                self.writer.write_row((t, *row.values))
                self.frame_numbers.append(int(f.frame_number))
                self.host_time_s.append(float(f.host_time_s))
                self.written_s.append(time.monotonic())
                self.tags[row.tag] += 1
                self.last_t_s = t
                if self.duration_s is not None and t >= self.duration_s:
                    self.complete.set()

    def close(
        self, *, clean: bool = True, reason: str = "stopped", capture: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Close the file and finalise the sidecar (with the stage's entries); safe to call twice."""
        with self._lock:
            if self.writer.closed:
                return self.writer.meta
            facts = {**dict(capture or {}), **self._facts()}
            return self.writer.close(clean=clean, reason=reason, extra=self.stage.sidecar(self.tags, facts))

    def _facts(self) -> dict[str, Any]:
        nums = self.frame_numbers
        dropped = frames_missing_between(nums)
        lat = [(w - h) * 1e3 for w, h in zip(self.written_s, self.host_time_s)]
        p50, p99 = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99))) if lat else (None, None)
        return {
            "frames_dropped": int(dropped),
            "first_frame": nums[0] if nums else None,
            "last_frame": nums[-1] if nums else None,
            "last_t_s": self.last_t_s,
            "receive_to_disk_ms": {"p50": p50, "p99": p99},
        }

    def add_meta(self, entries: Mapping[str, Any]) -> None:
        """Add sidecar entries known only once the device is connected (before the first row)."""
        with self._lock:
            self.writer.add_meta(dict(entries))

    @property
    def closed(self) -> bool:
        return self.writer.closed

    def result(self, error: str | None = None, stats: Mapping[str, Any] | None = None) -> RecordingResult:
        return RecordingResult(
            self.path,
            dict(self.writer.meta),
            error,
            dict(stats or {}),
            list(self.frame_numbers),
            list(self.host_time_s),
            list(self.written_s),
            duration_s=float(self.last_t_s or 0.0),
        )


def frames_missing_between(frame_numbers: Sequence[int]) -> int:
    """Device frames between the first and the last of ``frame_numbers`` that never arrived (gaps)."""
    return int(sum(b - a - 1 for a, b in zip(frame_numbers, frame_numbers[1:]) if b - a > 1))


def _missing(first: PoseFrame, tool_id: str) -> PoseFrame:
    return PoseFrame(
        first.frame_number, first.host_time_s, tool_id, None, math.nan, FrameStatus.MISSING, first.device_time_s
    )


class Pipeline:
    """Record (and stream) from a pose source through a stage into demo files.

    Parameters
    ----------
    source : PoseSource
        The device driver or a replay.  It is connected when the pipeline starts (or when a
        lock-step recording begins) unless its ``connected`` attribute is already True.
    stage : Stage
    clock : Clock
        ``WALL`` (threads; :meth:`start` streams between recordings) or ``LOCKSTEP`` (one frame per
        request, in the calling thread of :meth:`record`).
    tool_id : str
        The tool whose frames become rows (``"probe"``; ``"flange"`` for the robot); a device frame
        without it is recorded as that tool MISSING.
    rate_hz : float, optional
        For ``t_s`` (default: the source's ``rate_hz`` attribute, if it has one).
    read_timeout_s : float
        A source silent this long counts as lost.
    close_source : bool
        Close the source when the pipeline stops (False: the caller keeps the connection, e.g. one
        simulator connection for a whole study).
    on_read : callable, optional
        Called in the capture thread with every read's frames, all tools (an LSL outlet's ``push``).
    """

    def __init__(
        self,
        source: PoseSource,
        stage: Stage,
        *,
        clock: Clock = Clock.WALL,
        tool_id: str = "probe",
        rate_hz: float | None = None,
        read_timeout_s: float = 1.0,
        close_source: bool = True,
        on_read: Callable[[list[PoseFrame]], None] | None = None,
    ) -> None:
        self.source = source
        self.stage = stage
        self.clock = Clock(clock)
        self.tool_id = tool_id
        rate = rate_hz if rate_hz is not None else getattr(source, "rate_hz", None)
        self.rate_hz = float(rate) if isinstance(rate, (int, float)) and rate > 0 else None
        self.read_timeout_s = float(read_timeout_s)
        self.close_source = close_source
        self.on_read = on_read
        self.stats = CaptureStats()
        self.error: BaseException | None = None
        self._recording: Recording | None = None
        self._rec_lock = threading.Lock()
        self._queue: queue.SimpleQueue[list[PoseFrame] | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._ended = threading.Event()
        self._threads: list[threading.Thread] = []
        self._bad_in_a_row = 0
        self._exhausted: SourceExhausted | None = None

    # -- the source ------------------------------------------------------------------------------
    def _connect(self) -> None:
        if getattr(self.source, "connected", False) is not True:
            self.source.connect()
        connected_meta = getattr(self.source, "connected_meta", None)
        with self._rec_lock:
            rec = self._recording
        if rec is not None and callable(connected_meta):
            rec.add_meta(connected_meta())

    def _close_source(self) -> None:
        if not self.close_source:
            return
        try:
            self.source.close()
        except Exception as exc:  # closing must not hide what happened before
            log.warning("closing the source: %s", exc)

    def _read(self) -> list[PoseFrame] | None:
        """The frames of the tool of one read (usually one; None for a corrupted reply)."""
        try:
            frames = self.source.read(self.read_timeout_s)
        except CorruptFrameError as exc:
            self._bad_in_a_row += 1
            self.stats.read_errors += 1
            if self._bad_in_a_row >= MAX_CONSECUTIVE_BAD_REPLIES:
                raise DeviceError(f"{self._bad_in_a_row} corrupted replies in a row (last: {exc})") from exc
            log.warning("frame lost: %s", exc)
            return None
        self._bad_in_a_row = 0
        if not frames:
            return []
        if self.on_read is not None:
            self.on_read(frames)
        mine = [f for f in frames if f.tool_id == self.tool_id]
        return mine if mine else [_missing(frames[0], self.tool_id)]

    def _stage(self, batch: list[PoseFrame]) -> None:
        self.stats.frames_received += len(batch)
        self.stats.batches += 1
        rows = self.stage.rows(batch)
        self.stats.frames_staged += len(rows)
        # under the lock, so that an operator's stop never closes the file between two rows of a batch
        with self._rec_lock:
            if self._recording is not None:
                self._recording.write(batch, rows)

    # -- recordings ------------------------------------------------------------------------------
    def open(
        self,
        path: str | Path,
        meta: Mapping[str, Any] | None = None,
        *,
        n_frames: int | None = None,
        duration_s: float | None = None,
        stop_event: threading.Event | None = None,
    ) -> Recording:
        """Open a recording: every following frame is written to ``path`` until :meth:`close_recording`
        (or until ``stop_event`` is set)."""
        with self._rec_lock:
            if self._recording is not None:
                raise StudyError(f"already recording to {self._recording.path}; stop that recording first")
            full = dict(meta or {})
            full.setdefault("source_device", getattr(self.source, "description", type(self.source).__name__))
            connected_meta = getattr(self.source, "connected_meta", None)
            if getattr(self.source, "connected", False) is True and callable(connected_meta):
                full = {**connected_meta(), **full}
            self._recording = Recording(
                path,
                self.stage,
                full,
                rate_hz=self.rate_hz,
                n_frames=n_frames,
                duration_s=duration_s,
                stop_event=stop_event,
            )
            return self._recording

    def close_recording(self, *, clean: bool = True, reason: str = "stopped") -> RecordingResult | None:
        """Close the open recording (if any) and return how it ended."""
        with self._rec_lock:
            rec, self._recording = self._recording, None
        if rec is None:
            return None
        rec.close(clean=clean, reason=reason, capture=self._capture_facts())
        return rec.result(None if clean else reason, self.stats_dict())

    def _capture_facts(self) -> dict[str, Any]:
        """What the capture knows for the sidecar: CRC errors, and the source's own entries (FRI's link statistics)."""
        facts: dict[str, Any] = {"crc_errors": int(getattr(self.source, "crc_errors", self.stats.read_errors))}
        source_facts = getattr(self.source, "sidecar_facts", None)
        if callable(source_facts):
            facts.update(source_facts())
        return facts

    def stats_dict(self) -> dict[str, Any]:
        """The pipeline's counters and the source's own (frames it saw dropped, CRC errors)."""
        out: dict[str, Any] = dict(vars(self.stats))
        for name in ("frames_dropped", "crc_errors"):
            value = getattr(self.source, name, None)
            if isinstance(value, int):
                out[name] = value
        stage_stats = getattr(self.stage, "stats", None)
        if stage_stats is not None:
            out.update(vars(stage_stats))
        return out

    def record(
        self,
        path: str | Path,
        meta: Mapping[str, Any] | None = None,
        *,
        stop_event: threading.Event | None = None,
        n_frames: int | None = None,
        duration_s: float | None = None,
        on_started: Callable[[], None] | None = None,
    ) -> RecordingResult:
        """Record one demonstration to ``path`` and return how it ended.

        Ends when ``stop_event`` is set (the operator's stop: ``"stopped by the operator"``), when
        ``n_frames`` device frames are spanned or ``duration_s`` of device time has passed
        (``"stopped: end of the demonstration"``), when a finite source ends, or when the device is
        lost (``clean_stop: false``, ``"device lost: ..."``; :attr:`RecordingResult.error` says why).
        The file is opened before the source is connected, so the first frame is in it and a device
        that cannot connect leaves a flagged empty file (and raises its :class:`DeviceError`).
        ``on_started`` is called once the source is connected and frames are being recorded.

        Raises
        ------
        DeviceError
            The source could not connect.
        ValueError
            A non-positive ``duration_s``.
        """
        if duration_s is not None:
            if not duration_s > 0:
                raise ValueError(f"duration_s: expected > 0, got {duration_s}")
            if self.rate_hz is not None:
                span = max(1, math.ceil(duration_s * self.rate_hz - 1e-9))
                n_frames = span if n_frames is None else min(n_frames, span)
        rec = self.open(
            path,
            meta,
            n_frames=n_frames,
            duration_s=duration_s if self.rate_hz is None else None,
            stop_event=stop_event,
        )
        try:
            if self.clock is Clock.LOCKSTEP:
                return self._record_lockstep(rec, stop_event, on_started)
            return self._record_wall(rec, stop_event, on_started)
        except BaseException as exc:
            self.close_recording(clean=False, reason=f"failed: {type(exc).__name__}: {exc}")
            raise

    def _record_lockstep(
        self, rec: Recording, stop_event: threading.Event | None, on_started: Callable[[], None] | None
    ) -> RecordingResult:
        try:
            self._connect()
        except BaseException as exc:
            self.close_recording(clean=False, reason=f"device lost: {exc}")
            raise
        if on_started is not None:
            on_started()
        self.error = None
        reason = "stopped: end of the demonstration"
        try:
            while True:
                if stop_event is not None and stop_event.is_set():
                    reason = "stopped by the operator"
                    break
                batch = self._read()
                if batch:
                    self._stage(batch)
                if rec.complete.is_set():
                    break
        except SourceExhausted as exc:
            log.info("source ended: %s", exc)
            reason = f"stopped: {exc}"
        except (DeviceError, OSError) as exc:
            self.error = exc
            log.error("device lost during the recording: %s", exc)
            result = self.close_recording(clean=False, reason=_fault_reason(exc))
            assert result is not None
            result.error = f"{type(exc).__name__}: {exc}"
            return result
        finally:
            if self.close_source:
                self._close_source()
        result = self.close_recording(reason=reason)
        assert result is not None
        return result

    # -- wall clock: capture and stage threads ---------------------------------------------------
    def start(self) -> Pipeline:
        """Connect the source and start the capture and stage threads (``Clock.WALL``); streams until :meth:`stop`."""
        if self.clock is not Clock.WALL:
            raise StudyError("a lock-step pipeline runs only inside record(); it has no threads to start")
        if self._threads:
            return self
        self._connect()
        self.error = None
        self._exhausted = None
        self._stop.clear()
        self._ended.clear()
        self._threads = [
            threading.Thread(target=self._capture, name="capture", daemon=True),
            threading.Thread(target=self._stage_loop, name="stage", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    @property
    def running(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the source ends or fails (True) or the timeout passes (False)."""
        if not self._ended.wait(timeout_s):
            return False
        for t in self._threads:
            t.join(timeout_s)
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads, close an open recording cleanly and close the source; safe to call twice."""
        self._stop_threads(timeout_s)
        self.close_recording()
        self._close_source()

    def _stop_threads(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
        self._threads = []

    def __enter__(self) -> Pipeline:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _capture(self) -> None:
        try:
            while not self._stop.is_set():
                batch = self._read()
                if batch:
                    self._queue.put(batch)
        except SourceExhausted as exc:
            log.info("source ended: %s", exc)
            self._exhausted = exc
        except BaseException as exc:  # the device dropped out: end the loop, keep what was recorded
            self.error = exc
            log.error("device lost: %s", exc)
        finally:
            self._ended.set()
            self._queue.put(None)

    def _stage_loop(self) -> None:
        end = False
        while not end:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                if self._stop.is_set():
                    break
                continue
            batch: list[PoseFrame] = []
            while True:
                if item is None:
                    end = True
                else:
                    batch.extend(item)
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if not batch:
                continue
            try:
                self._stage(batch)
            except BaseException as exc:
                self.error = exc
                log.exception("the recording stage failed")
                self._stop.set()
                self.close_recording(clean=False, reason=f"failed: {type(exc).__name__}: {exc}")
                break
        if self.error is not None:
            self.close_recording(clean=False, reason=_fault_reason(self.error))

    def _record_wall(
        self, rec: Recording, stop_event: threading.Event | None, on_started: Callable[[], None] | None
    ) -> RecordingResult:
        streaming = self.running
        if not streaming:
            try:
                self.start()
            except BaseException as exc:
                self.close_recording(clean=False, reason=f"device lost: {exc}")
                raise
        if on_started is not None:
            on_started()
        reason = "stopped by the operator"
        try:
            while stop_event is None or not stop_event.is_set():
                if self.wait(0.05):
                    ended = self._exhausted
                    reason = f"stopped: {ended}" if ended is not None else "stopped: the source ended"
                    break
                if rec.complete.is_set():
                    reason = "stopped: end of the demonstration"
                    break
        except KeyboardInterrupt:  # Ctrl-C at the command line is the operator's stop
            reason = "stopped (interrupted by the operator)"
        if not streaming:
            self._stop_threads()  # every frame already queued is written first
        error = self.error
        if error is not None:
            result = self.close_recording(clean=False, reason=_fault_reason(error))
        else:
            result = self.close_recording(reason=reason)
        if not streaming:
            self._close_source()
        if result is None:  # closed meanwhile: by the stage thread after a device loss, or as cut elsewhere
            result = rec.result(None, self.stats_dict())
            result.sidecar = _sidecar_on_disk(rec.path)
        if error is not None:
            result.error = f"{type(error).__name__}: {error}"
        return result


def _fault_reason(exc: BaseException) -> str:
    """The ``stop_reason`` of a recording a fault ended: ``device degraded: ...`` or ``device lost: ...``."""
    return f"device degraded: {exc}" if isinstance(exc, DeviceDegraded) else f"device lost: {exc}"


def _sidecar_on_disk(path: Path) -> dict[str, Any]:
    try:
        return dict(read_json(sidecar_path(path)))
    except DataFormatError:
        return {}
