"""The live M2 loop: tracker frame -> RCM configuration -> feasibility -> headset stream (and recording).

Two threads, so that capture never waits for anything:

* **capture** reads the tracker (:class:`~study.devices.base.PoseSource`) and puts each frame on a
  queue; it does nothing else.
* **solver** drains the queue, solves the newest frame (:class:`~study.ar.feasibility.RcmEvaluator`),
  packs it (:mod:`study.ar.messages`) and publishes it to the :class:`~study.ar.server.HeadsetServer`,
  which drops stale frames per client rather than queueing them.  While a recording is open every
  frame is written, in order: the newest solved, any older ones that arrived while the solver was
  busy with position only (``feasible`` = nan), so nothing measured is ever lost.

A tracker that drops out ends the loop: an open recording is closed with ``clean_stop: false`` and
the reason, and :attr:`LiveLoop.error` holds the error.  A single reply that fails its CRC costs only
that frame (counted in ``stats.read_errors``); five in a row count as a lost tracker.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study.ar.feasibility import ArFrame, FeasibilityLimits, RcmEvaluator
from study.ar.messages import HeadsetFrames, build_messages, pack_messages, scene_transforms_mm
from study.ar.recorder import M2Recorder
from study.ar.server import HeadsetServer
from study.devices.base import FrameStatus, PoseFrame, PoseSource
from study.devices.ndi_capi import CapiCrcError
from study.errors import DeviceError, StudyError
from study.protocol import Protocol

__all__ = [
    "ArCalibration",
    "ArStream",
    "LiveLoop",
    "LiveStats",
    "ReplaySource",
    "SourceExhausted",
    "finish_live_recording",
    "frames_from_motion",
    "live_loop_for",
    "m2_demo_provider",
    "open_live_recording",
    "record_stepped",
    "replay_demo",
    "run_live_demo",
]

log = logging.getLogger(__name__)

#: corrupted tracker replies in a row after which the tracker counts as lost
MAX_CONSECUTIVE_BAD_REPLIES = 5


class SourceExhausted(DeviceError):
    """A finite source (a replay) has no more frames: the loop ends cleanly."""


@dataclass
class LiveStats:
    """Counters and timings of a live loop.

    ``latency_s`` holds, for each published frame, tracker reception -> frame handed to the sockets
    (solve, message building and the non-blocking send included), seconds.
    """

    frames_received: int = 0
    frames_solved: int = 0
    frames_skipped: int = 0
    frames_feasible: int = 0
    frames_missing: int = 0
    read_errors: int = 0
    latency_s: list[float] | None = None


class LiveLoop:
    """Run the M2 loop on a pose source in background threads.

    Parameters
    ----------
    source : PoseSource or None
        The tracker (Polaris driver, or any source returning probe frames).  The loop calls
        ``connect`` in :meth:`start` and ``close`` in :meth:`stop`.  None for a loop that is only
        driven by :func:`replay_demo`.
    evaluator : RcmEvaluator
        Calibration, RCM and solver.
    frames : HeadsetFrames
        ``tracker2base``, ``tracker2headset`` and the RCM, for the stream.
    server : HeadsetServer, optional
        Where frames go (started by the caller); None runs the loop without a stream.
    units : {"m", "mm"}
        Translation unit on the wire.
    probe_tool : str
        The ``tool_id`` of the probe in the source's frames.
    on_frame : callable, optional
        Called in the solver thread with every solved :class:`ArFrame` (keep it short).
    keep_latency : bool
        Keep every frame's latency in :attr:`stats` (benchmarks and tests).
    """

    def __init__(
        self,
        source: PoseSource | None,
        evaluator: RcmEvaluator,
        frames: HeadsetFrames,
        server: HeadsetServer | None = None,
        *,
        units: str = "m",
        probe_tool: str = "probe",
        on_frame: Callable[[ArFrame], None] | None = None,
        keep_latency: bool = False,
        read_timeout_s: float = 1.0,
    ) -> None:
        if units not in ("m", "mm"):
            raise ValueError(f"units: expected 'm' or 'mm', got {units!r}")
        self.source = source
        self.evaluator = evaluator
        self.frames = frames
        self.server = server
        self.units = units
        self.probe_tool = probe_tool
        self.on_frame = on_frame
        self.read_timeout_s = read_timeout_s
        self.stats = LiveStats(latency_s=[] if keep_latency else None)
        self.error: BaseException | None = None
        self.latest: ArFrame | None = None
        self._queue: queue.SimpleQueue[tuple[int, float, PoseFrame | None] | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._capture_done = threading.Event()
        self._rec_lock = threading.Lock()
        self._recorder: M2Recorder | None = None
        self._threads: list[threading.Thread] = []
        self._wall_minus_mono = time.time() - time.monotonic()

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> LiveLoop:
        """Connect the source and start both threads (raises DeviceError if the source cannot connect)."""
        if self._threads:
            return self
        if self.source is None:
            raise StudyError("this live loop has no tracker source; give it one (or drive it with replay_demo)")
        self.source.connect()
        self._stop.clear()
        self._capture_done.clear()
        self._threads = [
            threading.Thread(target=self._capture, name="ar-capture", daemon=True),
            threading.Thread(target=self._solve, name="ar-solver", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop both threads, close an open recording cleanly and close the source; safe to call twice."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
        self._threads = []
        self.stop_recording()
        if self.source is None:
            return
        try:
            self.source.close()
        except Exception as exc:  # closing must not hide what happened before
            log.warning("closing the tracker failed: %s", exc)

    @property
    def running(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the source ends or fails (True) or the timeout passes (False)."""
        if not self._capture_done.wait(timeout_s):
            return False
        for t in self._threads:
            t.join(timeout_s)
        return True

    def __enter__(self) -> LiveLoop:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- recording -------------------------------------------------------------------------------
    def start_recording(self, path: str | Path, meta: dict[str, Any] | None = None, *, rate_hz: float | None = None,
                        n_frames: int | None = None) -> M2Recorder:
        """Record every following frame to a new ``demo-<k>.tsv`` (while streaming goes on).

        ``t_s`` follows the device frame numbers at ``rate_hz`` (default: the source's ``rate_hz``,
        else the sidecar's); ``n_frames`` limits the recording to that many device frames from the
        first; see :class:`~study.ar.recorder.M2Recorder`.
        """
        with self._rec_lock:
            if self._recorder is not None:
                raise StudyError(f"already recording to {self._recorder.path}; stop that recording first")
            rate = rate_hz or getattr(self.source, "rate_hz", None) or (meta or {}).get("rate_hz")
            self._recorder = M2Recorder(path, meta, rate_hz=float(rate) if rate else None, n_frames=n_frames)
            return self._recorder

    def stop_recording(self, *, clean: bool = True, reason: str = "stopped") -> dict[str, Any] | None:
        """Close the open recording (if any) and return its sidecar."""
        with self._rec_lock:
            rec, self._recorder = self._recorder, None
        if rec is None:
            return None
        return rec.close(clean=clean, reason=reason)

    # -- threads ---------------------------------------------------------------------------------
    def _read(self, consecutive_bad: int) -> tuple[list[PoseFrame] | None, int]:
        """One read of the source, and the count of corrupted replies in a row.

        A reply that fails its CRC costs only that frame (None, counted in ``stats.read_errors``);
        :data:`MAX_CONSECUTIVE_BAD_REPLIES` in a row count as a lost tracker (DeviceError).
        """
        assert self.source is not None
        try:
            return self.source.read(self.read_timeout_s), 0
        except CapiCrcError as exc:
            consecutive_bad += 1
            self.stats.read_errors += 1
            if consecutive_bad >= MAX_CONSECUTIVE_BAD_REPLIES:
                raise DeviceError(f"{consecutive_bad} corrupted tracker replies in a row (last: {exc})") from exc
            log.warning("tracker frame lost: %s", exc)
            return None, consecutive_bad

    def _probe_of(self, frames: list[PoseFrame]) -> PoseFrame | None:
        for f in frames:
            if f.tool_id == self.probe_tool:
                return f
        return None

    def _capture(self) -> None:
        consecutive_bad = 0
        try:
            while not self._stop.is_set():
                frames, consecutive_bad = self._read(consecutive_bad)
                if frames is None:
                    continue
                probe = self._probe_of(frames)
                if probe is None:
                    if not frames:
                        continue
                    first = frames[0]
                    self._queue.put((first.frame_number, first.host_time_s, None))
                else:
                    self._queue.put((probe.frame_number, probe.host_time_s, probe))
        except SourceExhausted as exc:
            log.info("tracker source ended: %s", exc)
        except BaseException as exc:  # the device dropped out: end the loop, keep what was recorded
            self.error = exc
            log.error("tracker lost: %s", exc)
        finally:
            self._capture_done.set()
            self._queue.put(None)

    def _solve(self) -> None:
        end = False
        while not end:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                if self._stop.is_set():
                    break
                continue
            batch = [item]
            while True:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if None in batch:
                end = True
                batch = [b for b in batch if b is not None]
            if self._stop.is_set() and not batch:
                break
            if not batch:
                continue
            try:
                self._handle(batch)
            except BaseException as exc:
                self.error = exc
                log.exception("live AR loop failed")
                self._stop.set()
                break
        if self.error is not None:
            self.stop_recording(clean=False, reason=f"device lost: {self.error}")

    def _handle(self, batch: list[tuple[int, float, PoseFrame | None]]) -> None:
        self.stats.frames_received += len(batch)
        self.stats.frames_skipped += len(batch) - 1  # older frames that piled up: recorded, not solved
        number, host_time, probe = batch[-1]
        ok = probe is not None and probe.status is FrameStatus.OK and probe.pose_mm is not None
        frame = self.evaluator.evaluate(
            probe.pose_mm if ok else None,  # type: ignore[union-attr]
            frame_number=number,
            host_time_s=host_time,
            quality=probe.quality if probe is not None else float("nan"),
        )
        self.stats.frames_solved += 1
        if frame.feasible:
            self.stats.frames_feasible += 1
        if not frame.probe_visible:
            self.stats.frames_missing += 1
        if self.server is not None:
            transforms = scene_transforms_mm(frame, self.evaluator.robot, self.frames)
            data = pack_messages(build_messages(frame, transforms, units=self.units, timestamp=host_time + self._wall_minus_mono))
            self.server.publish(data)
        if self.stats.latency_s is not None:
            self.stats.latency_s.append(time.monotonic() - host_time)
        self.latest = frame
        # under the lock, so that an operator's stop never closes the file between two rows of a batch
        with self._rec_lock:
            rec = self._recorder
            if rec is not None:
                for n, t, p in batch[:-1]:
                    rec.write(self._unsolved(n, t, p), evaluated=False)
                rec.write(frame)
        if self.on_frame is not None:
            self.on_frame(frame)

    def _unsolved(self, number: int, host_time: float, probe: PoseFrame | None) -> ArFrame:
        ev = self.evaluator
        if probe is None or not probe.ok:
            return ev.evaluate(None, frame_number=number, host_time_s=host_time)
        pose = np.asarray(probe.pose_mm, dtype=float)
        s2b = ev.tracker2base @ pose
        tip = (s2b @ np.append(ev.tip_in_stylus_mm, 1.0))[:3]
        nan = float("nan")
        return ArFrame(number, host_time, True, s2b, tip, np.full(7, np.nan), "not_evaluated", nan, nan, nan, nan, 0.0, probe.quality)


class ReplaySource:
    """A :class:`PoseSource` that plays back a sequence of tracker frames at a fixed rate.

    Each frame is re-stamped with the host's monotonic time when it is handed out, as a driver would
    stamp reception.  After the last frame :meth:`read` raises :class:`SourceExhausted`.  Used for
    simulated demonstrations without the tracker simulator, and in tests.

    Parameters
    ----------
    frames : sequence of list of PoseFrame
        One list (one record per tool) per tracker frame.
    rate_hz : float
        Playback rate.
    """

    def __init__(self, frames: Sequence[list[PoseFrame]], rate_hz: float, *, name: str = "replay") -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
        self._frames = list(frames)
        self.rate_hz = float(rate_hz)
        self.name = name
        self._i = 0
        self._next_t: float | None = None
        self._open = False

    @property
    def connected(self) -> bool:
        return self._open

    @property
    def description(self) -> str:
        return f"{self.name} ({len(self._frames)} frames at {self.rate_hz:g} Hz)"

    def connect(self) -> None:
        self._open = True
        self._next_t = time.monotonic()

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        if not self._open:
            raise DeviceError(f"{self.name}: not connected; call connect() first")
        if self._i >= len(self._frames):
            raise SourceExhausted(f"{self.name}: all {len(self._frames)} frames played")
        assert self._next_t is not None
        delay = self._next_t - time.monotonic()
        if delay > timeout_s:
            raise DeviceError(f"{self.name}: no frame within {timeout_s} s")
        if delay > 0:
            time.sleep(delay)
        self._next_t += 1.0 / self.rate_hz
        now = time.monotonic()
        out = [
            PoseFrame(f.frame_number, now, f.tool_id, f.pose_mm, f.quality, f.status, f.device_time_s, f.joints_rad)
            for f in self._frames[self._i]
        ]
        self._i += 1
        return out

    def close(self) -> None:
        self._open = False


def frames_from_motion(
    tip_in_base_mm: np.ndarray,
    shaft_dir_in_base: np.ndarray,
    stylus_pose: Callable[[np.ndarray, np.ndarray], np.ndarray],
    *,
    first_frame: int = 1,
    quality_mm: float = 0.1,
    missing: np.ndarray | None = None,
) -> list[list[PoseFrame]]:
    """Probe frames for a sampled motion (e.g. a simulated participant resampled at the tracker rate).

    Parameters
    ----------
    tip_in_base_mm, shaft_dir_in_base : ndarray, shape (n, 3)
    stylus_pose : callable
        ``(tips (n, 3), dirs (n, 3)) -> stylus2tracker (n, 4, 4)``, e.g.
        ``lambda p, d: stylus_pose_from_tip(p, d, rig)``.
    missing : ndarray of bool, shape (n,), optional
        Frames in which the probe is occluded.
    """
    poses = np.asarray(stylus_pose(np.asarray(tip_in_base_mm, float), np.asarray(shaft_dir_in_base, float)))
    n = len(poses)
    missing = np.zeros(n, dtype=bool) if missing is None else np.asarray(missing, dtype=bool)
    out = []
    for i in range(n):
        if missing[i]:
            f = PoseFrame(first_frame + i, 0.0, "probe", None, float("nan"), FrameStatus.MISSING)
        else:
            f = PoseFrame(first_frame + i, 0.0, "probe", poses[i], quality_mm, FrameStatus.OK)
        out.append([f])
    return out


def run_live_demo(
    loop: LiveLoop,
    path: str | Path,
    meta: dict[str, Any] | None = None,
    *,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
) -> dict[str, Any]:
    """Record one M2 demonstration while streaming, and return its sidecar.

    Starts ``loop`` if needed, records until ``duration_s`` has passed, ``stop_event`` is set (the
    operator pressed stop: the session runner's ``DemoRequest.stop_event``) or the source ends (a
    replay of a simulated participant), then closes the recording; the loop keeps streaming if it is
    still running.  A tracker that dropped out leaves the recording with ``clean_stop: false``.
    The two halves are :func:`open_live_recording` and :func:`finish_live_recording`.
    """
    open_live_recording(loop, path, meta)
    return finish_live_recording(loop, path, duration_s=duration_s, stop_event=stop_event)


def open_live_recording(loop: LiveLoop, path: str | Path, meta: dict[str, Any] | None = None, *,
                        n_frames: int | None = None) -> M2Recorder:
    """Open ``path`` for recording and start ``loop`` if it is not running; returns the recorder.

    The file is opened first, so the very first tracker frame is in it; a source that cannot connect
    leaves the file with ``clean_stop: false`` and the reason, and raises.  ``n_frames``: the
    demonstration's length in device frames (the recording then ends by itself).
    """
    if loop.running:
        return loop.start_recording(path, meta, n_frames=n_frames)
    rec = loop.start_recording(path, meta, n_frames=n_frames)
    try:
        loop.start()
    except BaseException as exc:
        loop.stop_recording(clean=False, reason=f"device lost: {exc}")
        raise
    return rec


def finish_live_recording(
    loop: LiveLoop,
    path: str | Path,
    *,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
) -> dict[str, Any]:
    """Record until ``duration_s``, ``stop_event``, the recording's ``n_frames`` or the end of the source; return the sidecar."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    rec = loop._recorder
    reason = "stopped"
    while stop_event is None or not stop_event.is_set():
        if loop.wait(0.05):
            reason = "stopped: end of the tracker stream"
            break
        if rec is not None and rec.complete.is_set():
            reason = "stopped: end of the demonstration"
            break
        if deadline is not None and time.monotonic() >= deadline:
            break
    if loop.error is not None:
        side = loop.stop_recording(clean=False, reason=f"device lost: {loop.error}")
    else:
        side = loop.stop_recording(reason=reason)
    if side is None:  # closed meanwhile: by the solver thread after a device loss, or as cut (the console went away)
        from study.data import read_json, sidecar_path

        side = read_json(sidecar_path(path))
    return side


def replay_demo(
    loop: LiveLoop,
    frames: Sequence[list[PoseFrame]],
    path: str | Path,
    meta: dict[str, Any] | None = None,
    *,
    rate_hz: float,
) -> dict[str, Any]:
    """Record a demonstration from pre-sampled tracker frames, every frame solved, as fast as it goes.

    The same per-frame path as the live loop (solve, verdict, stream if the loop has a server,
    record) run in the calling thread without pacing: for the simulated study, where waiting in real
    time for every demonstration would take hours.  ``t_s`` follows the nominal ``rate_hz``.
    Returns the sidecar.
    """
    if rate_hz <= 0:
        raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
    if loop.running:
        raise StudyError("replay_demo: the loop is running live; stop it first (a replay drives it frame by frame)")
    loop.start_recording(path, meta, rate_hz=rate_hz)
    try:
        for i, tools in enumerate(frames):
            probe = loop._probe_of(tools)
            number = probe.frame_number if probe is not None else (tools[0].frame_number if tools else i)
            loop._handle([(number, i / rate_hz, probe)])
    except BaseException as exc:
        loop.stop_recording(clean=False, reason=f"failed: {exc}")
        raise
    side = loop.stop_recording(reason="stopped: end of the simulated demonstration")
    assert side is not None
    return side


def record_stepped(
    loop: LiveLoop,
    path: str | Path,
    meta: dict[str, Any] | None = None,
    *,
    n_frames: int | None = None,
    stop_event: threading.Event | None = None,
    rate_hz: float | None = None,
) -> dict[str, Any]:
    """Record one demonstration from the loop's own source, frame by frame in the calling thread.

    For a source on a **simulated clock** (the CAPI simulator's lock-step clock with the unpaced
    driver): each device frame is read, then solved, streamed (if the loop has a server) and
    recorded before the next is requested, so every frame is solved and the demonstration records
    as fast as the two processes go.  The per-frame path is the live loop's own (the capture and
    solver threads of :meth:`LiveLoop.start` are for a tracker on real time, where capture must never
    wait).  The source is connected here if it is not.

    Parameters
    ----------
    loop : LiveLoop
        Not started (``loop.running`` False), with a source.
    path : path-like
        The new ``demo-<k>.tsv``.
    meta : dict, optional
        Sidecar entries.
    n_frames : int, optional
        Stop once the rows span this many device frames (by frame number); None: until ``stop_event``.
    stop_event : threading.Event, optional
        The operator's stop.
    rate_hz : float, optional
        For ``t_s`` (default: the source's rate).

    Returns
    -------
    dict
        The sidecar.  A source that is lost mid-demo leaves the rows up to the loss with
        ``clean_stop: false`` and ``stop_reason: "device lost: ..."``; the error is then in
        ``loop.error`` (the caller decides whether to raise).
    """
    if n_frames is None and stop_event is None:
        raise ValueError("record_stepped: give n_frames or a stop_event (or both)")
    if n_frames is not None and n_frames < 1:
        raise ValueError(f"record_stepped: n_frames must be >= 1, got {n_frames}")
    if loop.running:
        raise StudyError("record_stepped: the loop is running live in its threads; stop it first")
    source = loop.source
    if source is None:
        raise StudyError("record_stepped: the loop has no tracker source")
    loop.error = None
    rec = loop.start_recording(path, meta, rate_hz=rate_hz)
    try:
        if getattr(source, "connected", True) is False:
            source.connect()
        first: int | None = None
        bad = 0
        while stop_event is None or not stop_event.is_set():
            frames, bad = loop._read(bad)
            if not frames:  # a corrupted reply (that frame is lost, the link is not), or nothing
                continue
            probe = loop._probe_of(frames)
            number = frames[0].frame_number if probe is None else probe.frame_number
            if first is None:
                first = number
            if n_frames is not None and number - first >= n_frames:
                break  # (a frame after a lost one may already lie beyond the end)
            loop._handle([(number, frames[0].host_time_s if probe is None else probe.host_time_s, probe)])
            if n_frames is not None and number - first + 1 >= n_frames:
                break
    except (DeviceError, OSError) as exc:
        loop.error = exc
        log.error("tracker lost during the recording: %s", exc)
        side = loop.stop_recording(clean=False, reason=f"device lost: {exc}")
        return side if side is not None else {}
    except BaseException as exc:
        loop.stop_recording(clean=False, reason=f"{type(exc).__name__}: {exc}")
        raise
    stopped = stop_event is not None and stop_event.is_set()
    side = loop.stop_recording(reason="stopped by the operator" if stopped else "stopped: end of the demonstration")
    assert side is not None and rec.closed
    return side


@dataclass(frozen=True, eq=False)
class ArCalibration:
    """The three calibrated transforms the live loop needs (mm).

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
            raise StudyError(f"{path}: the live AR stream needs the pivot, hand-eye and headset calibrations; run {todo} first")
        return cls(cal.tracker2base, cal.tip_in_stylus_mm, cal.tracker2headset, str(path))  # type: ignore[arg-type]

    @classmethod
    def from_rig(cls, rig: Any) -> ArCalibration:
        """The ground truth of a simulated rig (:class:`study.sim.rig.SimulatedRig`)."""
        return cls(rig.tracker2base, rig.tip_in_stylus_mm, rig.tracker2headset, "ground truth (simulated)")


def live_loop_for(
    source: PoseSource | None,
    proto: Protocol,
    calibration: ArCalibration,
    server: HeadsetServer | None = None,
    *,
    units: str | None = None,
    **kwargs: Any,
) -> LiveLoop:
    """A :class:`LiveLoop` with the protocol's RCM, limits and headset units and the given calibration."""
    evaluator = RcmEvaluator(FeasibilityLimits.from_protocol(proto), calibration.tracker2base, calibration.tip_in_stylus_mm)
    frames = HeadsetFrames(calibration.tracker2base, calibration.tracker2headset, proto.rcm.point_mm)
    return LiveLoop(source, evaluator, frames, server, units=units or proto.headset.units, **kwargs)


def m2_demo_provider(loop: LiveLoop, extra_meta: dict[str, Any] | None = None) -> Callable[[Any], dict[str, Any]]:
    """A ``record_demo`` provider for the session runner (``study.session.providers``) on a live loop.

    The returned callable takes a demo request (``path``, ``sidecar``, ``stop_event``), records
    while the loop streams until the operator stops, and returns notes for the session log.
    """

    def record(request: Any) -> dict[str, Any]:
        meta = {"modality": "M2", **(extra_meta or {}), **dict(getattr(request, "sidecar", {}) or {})}
        side = run_live_demo(loop, request.path, meta, stop_event=request.stop_event)
        if loop.error is not None:
            raise DeviceError(f"the tracker stopped during the demo: {loop.error}")
        return {"feasibility": side.get("feasibility"), "n_rows": side.get("n_rows")}

    return record


class ArStream:
    """The whole M2 path as one service: tracker, live loop and headset server (``study ar-stream``, the console).

    Parameters
    ----------
    source : PoseSource
        The tracker.
    proto : Protocol
        RCM, limits, tool, and the ``[headset]`` defaults (port, bind address, units).
    calibration : ArCalibration
    port, bind_address, units : optional
        Override the protocol's ``[headset]`` settings (port 0 picks a free port).

    Examples
    --------
    >>> stream = ArStream(tracker, proto, ArCalibration.from_file("sub-01/calibration.json")).start()
    >>> side = stream.record("sub-01/M2/demo-1.tsv", {"modality": "M2"}, stop_event=stop)
    >>> stream.stop()
    """

    def __init__(
        self,
        source: PoseSource,
        proto: Protocol,
        calibration: ArCalibration,
        *,
        port: int | None = None,
        bind_address: str | None = None,
        units: str | None = None,
        **loop_kwargs: Any,
    ) -> None:
        self.server = HeadsetServer(
            proto.headset.igtl_port if port is None else port, bind_address or proto.headset.bind_address
        )
        self.loop = live_loop_for(source, proto, calibration, self.server, units=units, **loop_kwargs)
        self.calibration = calibration

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> ArStream:
        """Listen, connect the tracker and start streaming (raises DeviceError with what to check)."""
        self.server.start()
        try:
            self.loop.start()
        except BaseException:
            self.server.stop()
            raise
        return self

    def record(
        self,
        path: str | Path,
        meta: dict[str, Any] | None = None,
        *,
        stop_event: threading.Event | None = None,
        duration_s: float | None = None,
    ) -> dict[str, Any]:
        """Record one M2 demo while streaming (:func:`run_live_demo`); returns its sidecar."""
        meta = {"calibration": self.calibration.source, **(meta or {})}
        return run_live_demo(self.loop, path, meta, stop_event=stop_event, duration_s=duration_s)

    def stop(self) -> None:
        """Close an open recording, the tracker and the server; safe to call twice."""
        try:
            self.loop.stop()
        finally:
            self.server.stop()

    def __enter__(self) -> ArStream:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
