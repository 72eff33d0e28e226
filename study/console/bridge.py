"""The console's link to the session model: runner events as Qt signals, long work off the GUI thread.

:class:`SessionBridge` holds one :class:`~study.session.SessionRunner` at a time.  The runner calls
its subscribers on whatever thread caused an event (a demonstration that ends by itself is finalised
on the provider's worker thread); the bridge re-emits each :class:`~study.session.SessionEvent`
through a Qt signal, which Qt queues to the GUI thread.  Operator actions that can take long
(calibration, learning, reproduction, stopping a recording) run on a :class:`QThreadPool` worker and
report back through :attr:`SessionBridge.job_finished` / :attr:`SessionBridge.job_failed`; each job
is a :class:`~study.console.jobs.Job` (its :class:`~study.console.jobs.JobKind` and step), so views
ask what runs by kind, not by name.  The bridge holds no study logic: every decision is the runner's
(or a session-layer model's, e.g. :class:`~study.session.send.RobotSend`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6 import QtCore

from study.console.jobs import Job, JobKind
from study.protocol import Protocol
from study.questionnaires import TlxForm
from study.session import ResumeReport, SessionRunner, SessionState, SessionStatus, StageProviders

__all__ = ["CalibrationReview", "Job", "JobKind", "SessionBridge"]

log = logging.getLogger(__name__)


class _JobSignals(QtCore.QObject):
    finished = QtCore.Signal(object, object)
    failed = QtCore.Signal(object, str)


class _Job(QtCore.QRunnable):
    def __init__(self, job: Job, fn: Callable[[], Any], signals: _JobSignals, done: threading.Event) -> None:
        super().__init__()
        self.job, self.fn, self.signals, self.done = job, fn, signals, done
        self.setAutoDelete(True)

    def run(self) -> None:  # noqa: D401 (Qt's name)
        try:
            out = self.fn()
        except Exception as exc:  # reported to the operator; the runner has logged what it must
            log.warning("%s failed: %s", self.job, exc)
            self.done.set()
            self.signals.failed.emit(self.job, f"{exc}")
            return
        self.done.set()
        self.signals.finished.emit(self.job, out)


class CalibrationReview(QtCore.QObject):
    """The operator's accept-or-redo of a calibration that passed the protocol's thresholds.

    :meth:`wrap` turns a ``calibrate`` provider into one that, once its results are within the
    thresholds, waits (on the worker thread) until the operator accepts or asks for a redo.  A redo
    is returned to the runner as ``accepted: False`` (the runner logs ``calibration_rejected`` and the
    step stays open); the decision is in the summary as ``operator``.  Results outside the thresholds
    go straight back to the runner (nothing to accept).

    Signals
    -------
    pending(dict)
        A summary waits for the operator's decision (delivered on the GUI thread).
    """

    pending = QtCore.Signal(object)

    def __init__(self, parent: QtCore.QObject | None = None) -> None:
        super().__init__(parent)
        self._decided = threading.Event()
        self._accept = False
        self.waiting: dict[str, Any] | None = None

    def wrap(self, calibrate: Callable[[Any], Any]) -> Callable[[Any], Any]:
        def reviewed(request: Any) -> dict[str, Any]:
            summary = dict(calibrate(request) or {})
            if summary.get("accepted", True) is False:
                return summary
            self._decided.clear()
            self.waiting = summary
            self.pending.emit(summary)
            self._decided.wait()
            self.waiting = None
            summary["operator"] = "accepted" if self._accept else "redo"
            if not self._accept:
                summary["accepted"] = False
            return summary

        return reviewed

    def decide(self, accept: bool) -> None:
        """The operator's decision (from the GUI thread)."""
        self._accept = bool(accept)
        self._decided.set()


class SessionBridge(QtCore.QObject):
    """Qt-side holder of the current session.

    Parameters
    ----------
    data_root : path-like
        The study's data root.
    protocol : Protocol
    providers_for : callable
        ``providers_for(participant) -> StageProviders``: the setup's stage providers (simulated
        rig or lab devices) for that participant.
    rng_for : callable, optional
        ``rng_for(participant_id) -> numpy.random.Generator`` for the NASA-TLX presentation order.

    Signals
    -------
    event(SessionEvent)
        Every record the runner logs, on the GUI thread.
    busy_changed(Job or None)
        The job that started, or None when none runs.
    job_finished(Job, object), job_failed(Job, str)
        A worker job's result or its error message.
    runner_changed()
        A session was opened or closed.
    """

    event = QtCore.Signal(object)
    busy_changed = QtCore.Signal(object)
    job_finished = QtCore.Signal(object, object)
    job_failed = QtCore.Signal(object, str)
    runner_changed = QtCore.Signal()

    def __init__(
        self,
        data_root: str | Path,
        protocol: Protocol,
        providers_for: Callable[[Any], StageProviders],
        rng_for: Callable[[str], Any] | None = None,
        parent: QtCore.QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.data_root = Path(data_root)
        self.protocol = protocol
        self.providers_for = providers_for
        self.rng_for = rng_for
        self.runner: SessionRunner | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self._pool = QtCore.QThreadPool(self)
        self._pool.setMaxThreadCount(1)  # one operator action at a time, in order
        self._signals = _JobSignals(self)
        self._signals.finished.connect(self._on_finished)
        self._signals.failed.connect(self._on_failed)
        self._busy: Job | None = None
        self._job_done = threading.Event()
        self._job_done.set()
        self._status: SessionStatus | None = None
        self._relay = _Relay(self)
        self._relay.event.connect(self._on_relay)
        self.review = CalibrationReview(self)

    # -- session -----------------------------------------------------------------------------
    @property
    def busy(self) -> Job | None:
        """The running job, None if none (``str(job)`` is its name)."""
        return self._busy

    @property
    def state(self) -> SessionState | None:
        return self.runner.state if self.runner is not None else None

    def open(self, participant_id: str, *, resume: bool = False, after_abort: bool = False) -> ResumeReport | None:
        """Open ``participant_id``'s session and start it (or resume it); returns what resume found.

        Raises whatever the runner raises (ConsentError, SessionError, ResumeError) for the view to show.
        """
        self.close_session()
        person = self._registry_get(participant_id)
        rng = self.rng_for(participant_id) if self.rng_for is not None else None
        providers = self.providers_for(person)
        if providers.calibrate is not None:
            providers.calibrate = self.review.wrap(providers.calibrate)
        runner = SessionRunner(self.data_root, self.protocol, person.participant_id, providers, rng=rng)
        # the runner calls this on the thread of the event, holding its lock: take the snapshot there
        self._unsubscribe = runner.subscribe(lambda ev: self._relay.event.emit((ev, runner.snapshot())))
        self.runner = runner
        self._status = runner.snapshot()
        try:
            found = runner.resume(after_abort=after_abort) if resume else runner.start()
        except Exception:
            self.close_session()
            raise
        self._status = runner.snapshot()
        self.runner_changed.emit()
        return ResumeReport.from_found(found) if found is not None else None

    def status(self) -> SessionStatus | None:
        """The runner's status as of its last event (never waits for the runner's lock).

        The runner holds its lock while a step's provider works (calibration, learning, ...), so the
        GUI thread reads this snapshot, taken by the runner's own thread with every event.
        """
        return self._status if self.runner is not None else None

    def _on_relay(self, payload: tuple[Any, SessionStatus]) -> None:
        ev, snapshot = payload
        if self.runner is not None:
            self._status = snapshot
        self.event.emit(ev)

    def _registry_get(self, participant_id: str) -> Any:
        from study.session import ParticipantRegistry

        return ParticipantRegistry(self.data_root, self.protocol).get(participant_id)

    def close_session(self) -> None:
        """Forget the current runner (its log stays; nothing is stopped here, see :meth:`shutdown`)."""
        if self._unsubscribe is not None:
            self._unsubscribe()
        self._unsubscribe = None
        if self.runner is not None:
            self.runner = None
            self._status = None
            self.runner_changed.emit()

    def _need(self) -> SessionRunner:
        if self.runner is None:
            raise RuntimeError("no session is open: enrol or pick a participant on the Start page")
        return self.runner

    def log_records(self) -> list[dict[str, Any]]:
        """The open session's log records so far ([] without a session)."""
        return self.runner.log.records() if self.runner is not None else []

    @property
    def log_path(self) -> Path | None:
        return self.runner.log.path if self.runner is not None else None

    @property
    def tlx_answered_by_provider(self) -> bool:
        """The session's providers can answer the NASA-TLX (a simulated participant), not only the form."""
        return self.runner is not None and self.runner.providers.answer_tlx is not None

    # -- jobs --------------------------------------------------------------------------------
    def run_job(self, job: Job, fn: Callable[[], Any]) -> bool:
        """Run ``fn`` on the worker thread; False (and nothing runs) if another job is running."""
        if self._busy is not None:
            self.job_failed.emit(job, f"wait until '{self._busy}' has finished")
            return False
        self._busy = job
        self._job_done.clear()
        self.busy_changed.emit(job)
        self._pool.start(_Job(job, fn, self._signals, self._job_done))
        return True

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Block until the running job has returned (used on close and in tests)."""
        return self._job_done.wait(timeout_s)

    def _on_finished(self, job: Job, out: object) -> None:
        self._busy = None
        self.busy_changed.emit(None)
        self.job_finished.emit(job, out)

    def _on_failed(self, job: Job, message: str) -> None:
        self._busy = None
        self.busy_changed.emit(None)
        self.job_failed.emit(job, message)

    # -- operator actions (each is one runner call) --------------------------------------------
    def advance(self) -> bool:
        """Do the current step's work (calibration, learning, reproduction, finish demos) off the GUI thread."""
        runner = self._need()
        return self.run_job(Job(JobKind.ADVANCE, runner.step), runner.advance)

    def start_demo(self) -> Any:
        """Start the next repetition (returns the DemoRequest); the recorder runs on its own thread."""
        return self._need().start_demo()

    def stop_demo(self) -> bool:
        return self.run_job(Job(JobKind.STOP_DEMO), self._need().stop_demo)

    def discard_demo(self, reason: str) -> bool:
        runner = self._need()
        return self.run_job(Job(JobKind.DISCARD_DEMO), lambda: runner.discard_demo(reason))

    def toggle_recording(self) -> None:
        """Space bar: start in READY, stop in RECORDING, nothing otherwise."""
        if self.runner is None or self._busy is not None:
            return
        if self.runner.state is SessionState.READY:
            status = self.status()
            step = self.runner.step
            if status is not None and step is not None and step.modality and status.remaining(step.modality) > 0:
                self.start_demo()
        elif self.runner.state is SessionState.RECORDING:
            self.stop_demo()

    def tlx_form(self) -> TlxForm:
        return self._need().tlx_form()

    def submit_tlx(self, form: TlxForm) -> dict[str, Any]:
        return self._need().submit_tlx(form)

    def pause(self, reason: str = "") -> None:
        self._need().pause(reason)

    def unpause(self) -> None:
        self._need().unpause()

    def abort(self, reason: str) -> bool:
        runner = self._need()
        return self.run_job(Job(JobKind.ABORT), lambda: runner.abort(reason))

    def shutdown(self, reason: str = "the console was closed during the recording") -> str | None:
        """End a running recording before the window closes: it is kept on disk and flagged discarded.

        The session itself is left as it is (its log says where it stood), so it can be resumed.
        Returns what was done, for the log view, or None if nothing was running.
        """
        if self.review.waiting is not None:
            self.review.decide(False)  # a calibration waiting for the operator is not accepted
        self.wait_idle(60.0)
        runner = self.runner
        done = None
        if runner is not None and runner.state is SessionState.RECORDING:
            k = runner.discard_demo(reason)
            done = f"demo {k} stopped and flagged: {reason}"
            log.warning("%s: %s", runner.participant_id, done)
        self.close_session()
        return done


class _Relay(QtCore.QObject):
    """Carries runner events (with the status snapshot) from any thread to the GUI thread (a queued signal)."""

    event = QtCore.Signal(object)
