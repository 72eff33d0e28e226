"""The M2 live loop in a process of its own, so that nothing else the console does can cost a tracker frame.

A Polaris keeps only its newest frame: a host that does not poll within one frame period (16.7 ms at
the Vega's 60 Hz) loses that frame for good.  In the console's process the capture thread competes
for the interpreter lock with Qt painting, pyqtgraph plots, the session runner and the tail readers,
and ndicapy holds the lock while it waits for the tracker's reply; a busy moment there is a lost
frame.  Here the tracker, the RCM solver and the recorder run in a child process, where only the
operating system's scheduler stands between a frame and the disk::

    console process                                  capture process (spawned per demonstration)
    ---------------                                  ----------------------------------------------
    LiveLoopProcess.record(path, meta, stop) ------> PolarisTracker -> LiveLoop (capture + solver
      stop event  -------------------------------->    threads) -> M2Recorder: demo-<k>.tsv
      HeadsetServer.publish(frame bytes) <---------- newest solved frame, packed OpenIGTLink bytes
      .latest (the newest ArFrame)       <---------- (a sender thread keeps only the newest, so a
      returns the sidecar                <----------  busy console never slows the child)

The recording is the child's: :class:`~study.ar.recorder.M2Recorder` writes and flushes every row as
it is solved, and the sidecar exists with ``clean_stop: false`` from the first row on.  The child
ending any way (tracker lost, killed, crashed) therefore loses at most the frame in flight; the parent
reports how it ended, and the rows on disk are the demonstration up to that moment.

The child is started with :func:`study.devices.child.run_in_child` (the ``spawn`` method: a fork of
a process running Qt threads is not safe), so starting it costs the imports, about a second, before
the tracker is connected.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from study.ar.feasibility import ArFrame
from study.ar.live import ArCalibration
from study.devices.child import ChildLink
from study.protocol import Protocol

__all__ = ["CaptureResult", "LiveLoopProcess"]


@dataclass
class CaptureResult:
    """How one recording in the capture process ended.

    Attributes
    ----------
    sidecar : dict
        The recording's sidecar as the child closed it (or as it was on disk if the child died).
    error : str or None
        Why the tracker or the loop stopped early (``"TrackerLostError: ..."``); None for a clean stop.
    exit_code : int or None
        The child's exit code (0 after a normal end; negative: killed by that signal).
    stats : dict
        The live loop's counters (``frames_received``, ``frames_solved``, ``frames_feasible``,
        ``frames_missing``, ``read_errors``), the tracker's (``frames_dropped``, ``crc_errors``) and
        ``realtime`` (whether the child got ``SCHED_FIFO``).
    written_s : list of float
        ``time.monotonic()`` after each row was written and flushed (only with ``keep_timing``).
    """

    sidecar: dict[str, Any]
    error: str | None
    exit_code: int | None
    stats: dict[str, Any] = field(default_factory=dict)
    written_s: list[float] = field(default_factory=list)


class LiveLoopProcess:
    """Record M2 demonstrations with the live AR loop running in a child process.

    Parameters
    ----------
    config : PolarisConfig
        The tracker (``PolarisConfig.from_protocol`` for the lab, or the CAPI simulator's address).
    protocol : Protocol
        RCM, limits, headset units.
    calibration : ArCalibration
        The participant's transforms (eq. 1 and the headset registration).
    server : HeadsetServer, optional
        The console's OpenIGTLink server: every frame the child solves is published to it.
    on_frame : callable, optional
        Called in the recording thread with each newest :class:`ArFrame` the child sends.
    realtime : bool
        Run the child under ``SCHED_FIFO`` (:func:`~study.devices.scheduling.realtime_scheduling`;
        needs CAP_SYS_NICE or an rtprio limit, falls back to normal scheduling with a warning).  The
        sidecar's ``capture`` entry says which it got.  The child sleeps in the tracker's socket
        almost all the time, so the priority costs the rest of the machine little; it keeps the
        child's polls on time while the console (or its BLAS threads) keeps the cores busy.
    keep_timing : bool
        Return each row's write time (:attr:`CaptureResult.written_s`; benchmarks).
    start_timeout_s : float
        How long the child may take to start and connect before it counts as hung.
    """

    def __init__(
        self,
        config: Any,
        protocol: Protocol,
        calibration: ArCalibration,
        server: Any | None = None,
        *,
        on_frame: Callable[[ArFrame], None] | None = None,
        realtime: bool = True,
        keep_timing: bool = False,
        start_timeout_s: float = 60.0,
    ) -> None:
        self.config = config
        self.protocol = protocol
        self.calibration = calibration
        self.server = server
        self.on_frame = on_frame
        self.realtime = realtime
        self.keep_timing = keep_timing
        self.start_timeout_s = float(start_timeout_s)
        self.latest: ArFrame | None = None
        self.frames_forwarded = 0
        self.pid: int | None = None
        self.started = threading.Event()  # set once the child has connected the tracker

    def record(
        self,
        path: str | Path,
        meta: dict[str, Any] | None = None,
        *,
        stop_event: threading.Event | None = None,
        duration_s: float | None = None,
        n_frames: int | None = None,
    ) -> CaptureResult:
        """Record one demonstration to ``path`` until ``stop_event`` is set, ``duration_s`` passes, ``n_frames``
        device frames are recorded or the tracker stops.

        Blocks the calling thread (the session runner's demo thread) while the child records.  The
        child's end is always reported in the result, never raised: a result with ``error`` set is a
        recording that ended early (``clean_stop: false``), a child that died without closing the
        recording has ``exit_code`` != 0 and the sidecar from disk.
        """
        from study.devices.child import run_in_child

        path = Path(path)
        spec = {
            "config": self.config,
            "protocol": self.protocol,
            "calibration": self.calibration,
            "path": str(path),
            "meta": dict(meta or {}),
            "duration_s": duration_s,
            "n_frames": n_frames,
            "stream": self.server is not None,
            "realtime": self.realtime,
            "keep_timing": self.keep_timing,
        }
        self.started.clear()
        end = run_in_child(
            _capture_child, spec, stop_event=stop_event, on_message=lambda m: self._forward(*m[1:]), started=self.started,
            start_timeout_s=self.start_timeout_s, name="m2-capture", on_pid=lambda pid: setattr(self, "pid", pid),
        )
        if end.result is not None:
            done = end.result
            return CaptureResult(done["sidecar"], done["error"], end.exit_code, done["stats"], done["written_s"])
        return CaptureResult(_sidecar_on_disk(path), f"{end.error}; the rows written up to then are kept", end.exit_code)

    def _forward(self, data: bytes | None, frame: ArFrame) -> None:
        if data is not None and self.server is not None:
            self.server.publish(data)
        self.latest = frame
        self.frames_forwarded += 1
        if self.on_frame is not None:
            self.on_frame(frame)


def _sidecar_on_disk(path: Path) -> dict[str, Any]:
    from study.data import read_json, sidecar_path
    from study.errors import DataFormatError

    try:
        return dict(read_json(sidecar_path(path)))
    except DataFormatError:
        return {}


# -- the capture process ---------------------------------------------------------------------------
class _NewestFrameSender:
    """The child's side of the stream: the solver hands over each solved frame, a thread sends the newest.

    Stands in for the :class:`~study.ar.server.HeadsetServer` of an in-process loop (``publish``),
    so the loop is the same code; a parent that is slow to read only makes older frames be skipped.
    """

    def __init__(self, link: ChildLink, stream: bool) -> None:
        self._link = link
        self._stream = stream
        self._data: bytes | None = None
        self._slot: tuple[bytes | None, ArFrame] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="m2-to-console", daemon=True)
        self._thread.start()

    def publish(self, data: bytes) -> int:  # the LiveLoop's server interface
        self._data = data
        return 0

    def on_frame(self, frame: ArFrame) -> None:
        with self._lock:
            self._slot = (self._data if self._stream else None, frame)
            self._data = None
        self._wake.set()

    def _run(self) -> None:
        while not self._closed:
            self._wake.wait(0.2)
            self._wake.clear()
            with self._lock:
                slot, self._slot = self._slot, None
            if slot is not None:
                self._link.send(("frame", *slot))

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        self._thread.join(2.0)


def _capture_child(spec: dict[str, Any], link: ChildLink) -> dict[str, Any]:
    """The capture process: connect, record, report."""
    from study.ar.live import finish_live_recording, live_loop_for, open_live_recording
    from study.devices.polaris import PolarisTracker
    from study.devices.scheduling import realtime_scheduling

    realtime = bool(spec["realtime"]) and realtime_scheduling(True)
    meta = {**spec["meta"], "capture": f"own process, {'SCHED_FIFO' if realtime else 'normal scheduling'}"}
    sender = _NewestFrameSender(link, spec["stream"])
    tracker = PolarisTracker(spec["config"])
    loop = live_loop_for(tracker, spec["protocol"], spec["calibration"], sender, on_frame=sender.on_frame)  # type: ignore[arg-type]
    # a console that dies leaves a cut recording: `study resume` must not count it
    link.on_parent_gone = lambda: loop.stop_recording(clean=False, reason="interrupted: the console process is gone")
    written: list[float] = []
    sidecar: dict[str, Any] = {}
    error: str | None = None
    try:
        recorder = open_live_recording(loop, spec["path"], meta, n_frames=spec["n_frames"])
        if spec["keep_timing"]:
            recorder.written_s = written
        link.started()
        sidecar = finish_live_recording(loop, spec["path"], stop_event=link.stop, duration_s=spec["duration_s"])
    except BaseException as exc:  # noqa: BLE001 - every end is reported to the parent
        error = f"{type(exc).__name__}: {exc}"
        sidecar = loop.stop_recording(clean=False, reason=f"failed: {error}") or _sidecar_on_disk(Path(spec["path"]))
    finally:
        loop.stop()
        sender.close()
    if error is None and loop.error is not None:
        error = f"{type(loop.error).__name__}: {loop.error}"
    stats = {
        "frames_received": loop.stats.frames_received,
        "frames_solved": loop.stats.frames_solved,
        "frames_feasible": loop.stats.frames_feasible,
        "frames_missing": loop.stats.frames_missing,
        "read_errors": loop.stats.read_errors,
        "frames_dropped": tracker.frames_dropped,
        "crc_errors": tracker.crc_errors,
        "realtime": realtime,
    }
    return {"sidecar": sidecar, "error": error, "stats": stats, "written_s": written}
