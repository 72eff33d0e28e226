"""Where a recording runs: the one place that decides in this process or in a process of its own.

A Polaris keeps only its newest frame, and a KRC expects an answer within its FRI cycle: a host that
is not scheduled on time loses a frame.  In the operator console's process a recording thread
competes for the interpreter lock with Qt painting, plots and the session runner (and ndicapy holds
the lock while it waits for the tracker).  :func:`record` therefore takes a picklable
:class:`PipelineSpec` and runs the same :class:`~study.recording.pipeline.Pipeline` either here
(``Placement.IN_PROCESS``: the command line, the simulated study on a lock-step clock) or in a child
(``Placement.CHILD``: the console; :func:`study.devices.child.run_in_child`)::

    console process                                   capture process (spawned per demonstration)
    ---------------                                   --------------------------------------------
    record(spec, path, CHILD, stop) ----------------> spec.build(): source -> stage -> writer
      stop event  --------------------------------->    demo-<k>.tsv (the child's file)
      publish(frame bytes), on_frame(frame) <-------- the newest staged frame (older ones skipped)
      RecordingResult  <----------------------------- how it ended, per-row frame numbers and times

The file is the child's: it ending any way (device lost, killed, crashed) loses at most the frame in
flight, and the parent reports how it ended.  A console that dies makes the child close the
recording as cut (``clean_stop: false``), so ``study resume`` records the repetition again.

**Scheduling** (:class:`Scheduling`, one word for it everywhere): ``FIFO`` runs the recording under
``SCHED_FIFO`` where the OS allows it (normal scheduling with a warning where not); the sidecar's
``capture`` entry says which it got.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Protocol

from study.devices.base import PoseSource
from study.devices.child import ChildLink, run_in_child
from study.devices.scheduling import fifo_scheduling
from study.recording.pipeline import Clock, Pipeline, RecordingResult, Stage, _sidecar_on_disk

__all__ = ["PipelineSpec", "Placement", "Scheduling", "SourceSpec", "StageSpec", "record"]

log = logging.getLogger(__name__)


class Placement(str, Enum):
    """Which process runs a recording."""

    IN_PROCESS = "in_process"
    CHILD = "child"


class Scheduling(str, Enum):
    """The recording's scheduling policy."""

    NORMAL = "normal"
    FIFO = "fifo"


class SourceSpec(Protocol):
    """A picklable recipe for a pose source (:class:`~study.devices.polaris.PolarisConfig`, ...)."""

    def open(self) -> PoseSource:
        """The source, not yet connected."""
        ...


class StageSpec(Protocol):
    """A picklable recipe for a stage (:class:`~study.ar.stage.ArStageSpec`, :class:`PoseRowsSpec`)."""

    def build(
        self, publish: Callable[[bytes], Any] | None = None, on_frame: Callable[[Any], None] | None = None
    ) -> Stage: ...


@dataclass(frozen=True, eq=False)
class PipelineSpec:
    """Everything needed to build a :class:`Pipeline` in any process.

    Parameters
    ----------
    source : SourceSpec or PoseSource
        A recipe (needed for ``Placement.CHILD``) or, in this process, an open source object.
    stage : StageSpec or Stage
        Likewise.
    clock : Clock
    tool_id : str
    read_timeout_s : float
    close_source : bool
        Close the source at the end (False: the caller keeps its connection).
    """

    source: Any
    stage: Any
    clock: Clock = Clock.WALL
    tool_id: str = "probe"
    read_timeout_s: float = 1.0
    close_source: bool = True

    def build(
        self, publish: Callable[[bytes], Any] | None = None, on_frame: Callable[[Any], None] | None = None
    ) -> Pipeline:
        source = (
            self.source.open() if hasattr(self.source, "open") and not hasattr(self.source, "read") else self.source
        )
        stage = self.stage.build(publish, on_frame) if hasattr(self.stage, "build") else self.stage
        return Pipeline(
            source,
            stage,
            clock=self.clock,
            tool_id=self.tool_id,
            read_timeout_s=self.read_timeout_s,
            close_source=self.close_source,
        )


def record(
    spec: PipelineSpec,
    path: str | Path,
    meta: Mapping[str, Any] | None = None,
    *,
    placement: Placement = Placement.IN_PROCESS,
    scheduling: Scheduling = Scheduling.NORMAL,
    stop_event: threading.Event | None = None,
    n_frames: int | None = None,
    duration_s: float | None = None,
    publish: Callable[[bytes], Any] | None = None,
    on_frame: Callable[[Any], None] | None = None,
    started: threading.Event | None = None,
    start_timeout_s: float = 60.0,
    on_pid: Callable[[int], None] | None = None,
) -> RecordingResult:
    """Record one demonstration with the pipeline ``spec`` describes, here or in a child process.

    Parameters
    ----------
    spec : PipelineSpec
    path : path-like
        The new ``demo-<k>.tsv``.
    meta : mapping, optional
        Sidecar entries.
    placement : Placement
    scheduling : Scheduling
    stop_event : threading.Event, optional
        The operator's stop.
    n_frames, duration_s : optional
        The demonstration's length (device frames, device time); see :meth:`Pipeline.record`.
    publish, on_frame : callable, optional
        Where the stage's packed messages and solved frames go (in the child: the newest of them,
        sent back to this process).
    started : threading.Event, optional
        Set once the source is connected.
    start_timeout_s : float
        ``CHILD``: how long the child may take to start and connect before it counts as hung.
    on_pid : callable, optional
        ``CHILD``: called with the child's process id.

    Returns
    -------
    RecordingResult
        In a child, every end is reported here, never raised: ``error`` set for a recording that
        ended early, ``exit_code`` != 0 with the sidecar from disk for a child that died.

    Raises
    ------
    DeviceError
        ``IN_PROCESS``: the source could not connect (the file is left flagged).
    """
    placement, scheduling = Placement(placement), Scheduling(scheduling)
    if placement is Placement.IN_PROCESS:
        return _record_here(
            spec,
            path,
            meta,
            scheduling=scheduling,
            stop_event=stop_event,
            n_frames=n_frames,
            duration_s=duration_s,
            publish=publish,
            on_frame=on_frame,
            on_started=started.set if started is not None else None,
            capture="this process",
        )
    child_spec = {
        "spec": spec,
        "path": str(path),
        "meta": dict(meta or {}),
        "n_frames": n_frames,
        "duration_s": duration_s,
        "stream": publish is not None,
        "scheduling": scheduling.value,
    }

    def forward(message: tuple[Any, ...]) -> None:
        _, data, frame = message
        if data is not None and publish is not None:
            publish(data)
        if on_frame is not None and frame is not None:
            on_frame(frame)

    end = run_in_child(
        _capture_child,
        child_spec,
        stop_event=stop_event,
        on_message=forward,
        started=started,
        start_timeout_s=start_timeout_s,
        name="capture",
        on_pid=on_pid,
    )
    if isinstance(end.result, RecordingResult):
        end.result.exit_code = end.exit_code
        return end.result
    return RecordingResult(
        Path(path),
        _sidecar_on_disk(Path(path)),
        f"{end.error}; the rows written up to then are kept",
        exit_code=end.exit_code,
    )


def _record_here(
    spec: PipelineSpec,
    path: str | Path,
    meta: Mapping[str, Any] | None,
    *,
    scheduling: Scheduling,
    stop_event: threading.Event | None,
    n_frames: int | None,
    duration_s: float | None,
    publish: Callable[[bytes], Any] | None,
    on_frame: Callable[[Any], None] | None,
    on_started: Callable[[], None] | None,
    capture: str,
    on_pipeline: Callable[[Pipeline], None] | None = None,
) -> RecordingResult:
    fifo = scheduling is Scheduling.FIFO and fifo_scheduling(True)
    try:
        pipeline = spec.build(publish, on_frame)
        if on_pipeline is not None:
            on_pipeline(pipeline)
        full = dict(meta or {})
        if scheduling is Scheduling.FIFO or capture != "this process":
            full["capture"] = f"{capture}, {'SCHED_FIFO' if fifo else 'normal scheduling'}"
        result = pipeline.record(
            path, full, stop_event=stop_event, n_frames=n_frames, duration_s=duration_s, on_started=on_started
        )
        result.stats["scheduling"] = "SCHED_FIFO" if fifo else "normal"
        return result
    finally:
        if fifo:
            fifo_scheduling(False)


class _NewestFrameSender:
    """The child's side of the stream: the stage hands over each staged frame, a thread sends the newest.

    A parent that is slow to read only makes older frames be skipped; the recording never waits.
    """

    def __init__(self, link: ChildLink, stream: bool) -> None:
        self._link = link
        self._stream = stream
        self._data: bytes | None = None
        self._slot: tuple[bytes | None, Any] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="to-console", daemon=True)
        self._thread.start()

    def publish(self, data: bytes) -> None:
        self._data = data

    def on_frame(self, frame: Any) -> None:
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


def _capture_child(child: dict[str, Any], link: ChildLink) -> RecordingResult:
    """The capture process: build the pipeline, record, report."""
    sender = _NewestFrameSender(link, child["stream"])
    holder: list[Pipeline] = []

    def cut() -> None:  # a console that dies leaves a cut recording: `study resume` must not count it
        if holder:
            holder[0].close_recording(clean=False, reason="interrupted: the console process is gone")

    link.on_parent_gone = cut
    path = Path(child["path"])
    try:
        return _record_here(
            child["spec"],
            path,
            child["meta"],
            scheduling=Scheduling(child["scheduling"]),
            stop_event=link.stop,
            n_frames=child["n_frames"],
            duration_s=child["duration_s"],
            publish=sender.publish,
            on_frame=sender.on_frame,
            on_started=link.started,
            capture="own process",
            on_pipeline=holder.append,
        )
    except BaseException as exc:  # noqa: BLE001 - every end is reported to the parent
        return RecordingResult(path, _sidecar_on_disk(path), f"{type(exc).__name__}: {exc}")
    finally:
        sender.close()
