"""The session runner: a state machine over one participant's protocol steps.

Per participant (Fu et al., Sec. III-B): consent -> calibration checks -> for each modality, in the
participant's counterbalanced order, its repetitions followed by a NASA-TLX -> learning ->
reproduction.  The runner is a plain model (no Qt, no devices): it holds the state, accepts operator
actions, calls the stage providers (:mod:`study.session.providers`) for the work, writes every
transition and action to the session log (:mod:`study.session.log`) and notifies subscribers.  The
console and the CLI are views over it.

States and what moves between them::

    NOT_STARTED --start()/resume()--> first incomplete step's state
    CALIBRATION --advance()--> next step            (provider says accepted; else stays, repeat)
    READY --start_demo()--> RECORDING --stop_demo() / provider ends--> READY
    RECORDING --discard_demo(reason)--> READY       (demo kept on disk, flagged discarded)
    READY --discard_demo(reason)--> READY           (discards the last accepted demo of this step)
    READY --advance()--> next step                  (only once all repetitions are accepted)
    QUESTIONNAIRE --submit_tlx(form) / advance()--> next step
    LEARNING / REPRODUCTION --advance()--> next step
    REPRODUCTION (step shared:M3) --advance()--> next step   (runs every repetition left)
    any state but RECORDING --pause()--> PAUSED --unpause()--> the state it paused in
    any non-final state --abort(reason)--> ABORTED
    last step done --> COMPLETED

With the protocol's shared-control condition (``[shared_control] enabled = true``, issue #20) the
plan ends with ``shared:M3`` (state REPRODUCTION; the ``shared_control`` provider runs one
repetition per call, the runner calls it for each repetition left) and ``tlx:M3``; every operator
input of every run is logged as a ``shared_control`` record with its run time, then ``run_saved``.
A session killed during the condition resumes at its next repetition: a run whose sidecar was
written counts (``recovered``), a run cut before its sidecar keeps its number and is repeated.

Crash safety: a demo's sidecar is finalised on disk before ``demo_completed`` is logged, the log is
fsynced before the runner moves on, and tlx.json is written atomically before its step completes.
:meth:`SessionRunner.resume` rebuilds the state from the log and the files and continues at the
first incomplete step; a recording cut by a crash keeps its rows and its ``clean_stop: false``
sidecar (flagged ``interrupted``), and its repetition is recorded again under the next demo number.

Every recording the runner does not count (discarded by the operator, cut by an abort, failed,
interrupted) gets ``"discarded": true`` in its sidecar with the reason in ``stop_reason``, so a reader
that skips discarded demos sees exactly the accepted ones.  Nothing is ever deleted or overwritten.

Events are delivered to subscribers on the thread that caused them: a demo that ends by itself is
finalised on the provider's worker thread.  A Qt view must hop to its own thread (queued signal).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from study.data import (
    Participant,
    calibration_path,
    demo_path,
    modality_dir,
    next_demo_number,
    read_json,
    reproduction_dir,
    session_log_path,
    sidecar_path,
    tlx_path,
    write_json_atomic,
)
from study.data.demo import DemoSidecar, read_sidecar, update_sidecar, utc_now_iso
from study.errors import DataFormatError
from study.protocol import Protocol
from study.questionnaires import QuestionnaireError, TlxForm, read_tlx_record
from study.session.errors import ResumeError, SessionError, TransitionError
from study.session.log import SessionLog, read_session_log
from study.session.participants import ParticipantRegistry
from study.session.providers import (
    CalibrationRequest,
    DemoRequest,
    LearningRequest,
    ReproductionRequest,
    SharedControlRequest,
    SharedRunResult,
    StageProviders,
    TlxRequest,
)

__all__ = [
    "SHARED_CONTROL_ACTIONS",
    "shared_control_events",
    "DemoRecord",
    "EventKind",
    "ResumeReport",
    "SessionEvent",
    "SessionRunner",
    "SessionState",
    "SessionStatus",
    "Step",
    "StepKind",
    "StepStatus",
    "plan_steps",
]

log = logging.getLogger(__name__)

_JOIN_TIMEOUT_S = 30.0

#: the ``action`` of a ``shared_control`` log record (:meth:`SessionRunner.log_shared_control`)
SHARED_CONTROL_ACTIONS = ("via_point", "refused", "hold", "resume", "undo", "run_saved")


class StepKind(str, Enum):
    CALIBRATION = "calibration"
    DEMOS = "demos"
    TLX = "tlx"
    LEARNING = "learning"
    REPRODUCTION = "reproduction"
    SHARED = "shared"  # the shared-control condition's runs (issue #20)


class SessionState(str, Enum):
    """Where the session is."""

    NOT_STARTED = "not_started"
    CALIBRATION = "calibration"  # calibration checks to run
    READY = "ready"  # waiting for the operator to start the next demonstration
    RECORDING = "recording"  # a demonstration is being recorded
    QUESTIONNAIRE = "questionnaire"  # the NASA-TLX after a modality
    LEARNING = "learning"
    REPRODUCTION = "reproduction"
    PAUSED = "paused"
    COMPLETED = "completed"
    ABORTED = "aborted"


_STEP_STATE = {
    StepKind.CALIBRATION: SessionState.CALIBRATION,
    StepKind.DEMOS: SessionState.READY,
    StepKind.TLX: SessionState.QUESTIONNAIRE,
    StepKind.LEARNING: SessionState.LEARNING,
    StepKind.REPRODUCTION: SessionState.REPRODUCTION,
    StepKind.SHARED: SessionState.REPRODUCTION,
}
_STEP_STATES = frozenset(_STEP_STATE.values())
_FINAL = frozenset({SessionState.COMPLETED, SessionState.ABORTED})
#: the explicit transition table; anything else is a TransitionError
TRANSITIONS: dict[SessionState, frozenset[SessionState]] = {
    SessionState.NOT_STARTED: _STEP_STATES | _FINAL,
    SessionState.RECORDING: frozenset({SessionState.READY, SessionState.ABORTED} | _STEP_STATES),
    SessionState.PAUSED: _STEP_STATES | {SessionState.ABORTED},
    SessionState.COMPLETED: frozenset(),
    SessionState.ABORTED: frozenset(),
    **{s: _STEP_STATES | _FINAL | {SessionState.PAUSED} for s in _STEP_STATES},
}
TRANSITIONS[SessionState.READY] = TRANSITIONS[SessionState.READY] | {SessionState.RECORDING}


@dataclass(frozen=True)
class Step:
    """One step of the plan: a kind and, for per-modality steps, the modality id."""

    kind: StepKind
    modality: str | None = None

    @property
    def id(self) -> str:
        """``calibration``, ``demos:M2``, ``tlx:M2``, ``learning:M1``, ..."""
        return self.kind.value if self.modality is None else f"{self.kind.value}:{self.modality}"

    @classmethod
    def parse(cls, text: str) -> Step:
        kind, _, modality = text.partition(":")
        try:
            return cls(StepKind(kind), modality or None)
        except ValueError:
            raise DataFormatError(f"unknown session step {text!r}") from None


def plan_steps(protocol: Protocol, participant: Participant) -> tuple[Step, ...]:
    """The steps of one participant's session, in order (Sec. III-B)."""
    order = tuple(participant.modality_order)
    steps = [Step(StepKind.CALIBRATION)]
    for m in order:
        steps += [Step(StepKind.DEMOS, m), Step(StepKind.TLX, m)]
    steps += [Step(StepKind.LEARNING, m) for m in order]
    steps += [Step(StepKind.REPRODUCTION, m) for m in order]
    condition = protocol.shared_control
    if condition is not None:
        steps.append(Step(StepKind.SHARED, condition.id))
        if condition.tlx:
            steps.append(Step(StepKind.TLX, condition.id))
    return tuple(steps)


class EventKind(StrEnum):
    """The ``event`` of a session log record (a str: ``EventKind.STEP_STARTED == "step_started"``)."""

    SESSION_STARTED = "session_started"
    CONSENT_CHECKED = "consent_checked"
    SESSION_RESUMED = "session_resumed"
    SESSION_COMPLETED = "session_completed"
    SESSION_ABORTED = "session_aborted"
    TRANSITION = "transition"
    ACTION = "action"
    STEP_STARTED = "step_started"
    STEP_COMPLETED = "step_completed"
    STEP_SKIPPED = "step_skipped"
    STEP_FAILED = "step_failed"
    CALIBRATION_REJECTED = "calibration_rejected"
    DEMO_STARTED = "demo_started"
    DEMO_COMPLETED = "demo_completed"
    DEMO_DISCARDED = "demo_discarded"
    DEMO_FAILED = "demo_failed"
    DEMO_ABORTED = "demo_aborted"
    DEMO_INTERRUPTED = "demo_interrupted"
    DEMO_MISSING = "demo_missing"
    TLX_PRESENTED = "tlx_presented"
    TLX_SAVED = "tlx_saved"
    SHARED_CONTROL = "shared_control"

    @property
    def is_demo(self) -> bool:
        """A record about one demonstration (it carries modality, demo number and path)."""
        return self.value.startswith("demo_")


class StepStatus(StrEnum):
    """How far one step of the plan is."""

    PENDING = "pending"
    COMPLETED = "completed"
    SKIPPED = "skipped"


@dataclass(frozen=True)
class DemoRecord:
    """The typed content of a ``demo_*`` log record.

    Attributes
    ----------
    modality : str
    demo : int
        The demo number ``k`` (``demo-<k>.tsv``).
    repetition : int or None
    path : str
        The recording, relative to the data root.
    n_rows, n_invalid : int or None
        Rows and invalid rows (``demo_completed``, ``demo_discarded``).
    reason : str or None
        Why it was discarded or aborted.
    error : str or None
        Why it failed (``demo_failed``).
    """

    modality: str
    demo: int
    repetition: int | None
    path: str
    n_rows: int | None = None
    n_invalid: int | None = None
    reason: str | None = None
    error: str | None = None

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> DemoRecord:
        rep = record.get("repetition")

        def count(key: str) -> int | None:
            value = record.get(key)
            return None if value is None else int(value)

        return cls(
            modality=str(record["modality"]),
            demo=int(record["demo"]),
            repetition=None if rep is None else int(rep),
            path=str(record.get("path", "")),
            n_rows=count("n_rows"),
            n_invalid=count("n_invalid"),
            reason=record.get("reason"),
            error=record.get("error"),
        )


@dataclass(frozen=True)
class SessionEvent:
    """What subscribers receive: the log record of something that just happened.

    Attributes
    ----------
    kind : EventKind
        The record's ``event`` (``transition``, ``action``, ``demo_completed``, ...).
    state : SessionState
        The runner's state after it.
    step : Step or None
        The current step (for ``step_started``: the step that started).
    record : dict
        The full log record.
    """

    kind: EventKind
    state: SessionState
    step: Step | None
    record: dict[str, Any]

    @property
    def seq(self) -> int:
        """The record's sequence number in the log (0 if it has none)."""
        return int(self.record.get("seq", 0))

    @property
    def demo(self) -> DemoRecord | None:
        """The demonstration a ``demo_*`` record is about (None for other records)."""
        return DemoRecord.from_record(self.record) if self.kind.is_demo else None


@dataclass(frozen=True)
class SessionStatus:
    """A snapshot of the runner for views (:meth:`SessionRunner.snapshot`).

    Attributes
    ----------
    participant_id : str
    state : SessionState
    paused_from : SessionState or None
        The state a paused session returns to.
    step : Step or None
        The current step.
    steps : dict
        Step id -> :class:`StepStatus`, for every step of the plan, in order.
    accepted : dict
        Modality -> number of accepted demonstrations.
    repetitions : dict
        Modality -> repetitions the protocol asks for.
    recording : int or None
        The demo number being recorded.
    """

    participant_id: str
    state: SessionState
    paused_from: SessionState | None
    step: Step | None
    steps: dict[str, StepStatus]
    accepted: dict[str, int]
    repetitions: dict[str, int]
    recording: int | None

    @property
    def step_id(self) -> str | None:
        return self.step.id if self.step is not None else None

    def remaining(self, modality: str) -> int:
        """Repetitions of ``modality`` still to record (0 when all are accepted)."""
        return max(self.repetitions[modality] - self.accepted[modality], 0)

    def as_dict(self) -> dict[str, Any]:
        """The plain form :meth:`SessionRunner.status` returns (JSON-friendly)."""
        return {
            "participant_id": self.participant_id,
            "state": self.state.value,
            "paused_from": self.paused_from.value if self.paused_from else None,
            "step": self.step_id,
            "steps": {k: v.value for k, v in self.steps.items()},
            "accepted": dict(self.accepted),
            "repetitions": dict(self.repetitions),
            "recording": self.recording,
        }


@dataclass(frozen=True)
class ResumeReport:
    """What :meth:`SessionRunner.resume` found, typed (the runner returns it as a dict).

    Attributes
    ----------
    first_step : str or None
        The step the session continues at.
    interrupted : tuple of str
        Recordings cut by the interruption (kept, flagged, recorded again).
    recovered : tuple of str
        Recordings (and questionnaires) completed before the interruption, kept.
    faults : tuple of str
        Session log lines that were cut or corrupt (skipped).
    """

    first_step: str | None
    interrupted: tuple[str, ...] = ()
    recovered: tuple[str, ...] = ()
    faults: tuple[str, ...] = ()

    @classmethod
    def from_found(cls, found: Mapping[str, Any]) -> ResumeReport:
        return cls(
            first_step=found.get("first_step"),
            interrupted=tuple(found.get("interrupted", ())),
            recovered=tuple(found.get("recovered", ())),
            faults=tuple(found.get("faults", ())),
        )


@dataclass(eq=False)
class _Recording:
    request: DemoRequest
    thread: threading.Thread | None = None
    intent: str | None = None  # None (provider ends), "stop", "discard", "abort"
    reason: str = ""
    done: threading.Event = field(default_factory=threading.Event)


class SessionRunner:
    """One participant's session.

    Parameters
    ----------
    data_root : path-like
        The study's data root (holds ``participants.tsv``).
    protocol : Protocol
    participant_id : str
        An enrolled participant (``sub-<id>``).
    providers : StageProviders
        Who does each step's work (simulated rig, lab devices).
    rng : numpy.random.Generator, optional
        Randomises the NASA-TLX comparisons.
    """

    def __init__(
        self,
        data_root: str | Path,
        protocol: Protocol,
        participant_id: str,
        providers: StageProviders,
        *,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.data_root = Path(data_root)
        self.protocol = protocol
        self.registry = ParticipantRegistry(self.data_root, protocol)
        self.participant = self.registry.get(participant_id)
        self.registry.check_order(self.participant)
        self.providers = providers
        self.rng = rng if rng is not None else np.random.default_rng()
        self.steps: tuple[Step, ...] = plan_steps(protocol, self.participant)
        self.log = SessionLog(session_log_path(self.data_root, participant_id))
        self._lock = threading.RLock()
        self._state = SessionState.NOT_STARTED
        self._paused_from: SessionState | None = None
        self._index = 0
        self._done: dict[str, str] = {}  # step id -> "completed" | "skipped"
        self._accepted: dict[str, list[tuple[int, int]]] = {m: [] for m in protocol.modality_ids}  # (demo, repetition)
        self._used_numbers: dict[str, set[int]] = {m: set() for m in protocol.modality_ids}
        self._recording: _Recording | None = None
        self._form: TlxForm | None = None
        self._listeners: list[Callable[[SessionEvent], None]] = []
        self._shared_runs: list[tuple[int, int]] = []  # (run number, repetition) saved
        self._used_runs: set[int] = set()

    # ------------------------------------------------------------------------------ read-only
    @property
    def participant_id(self) -> str:
        return self.participant.participant_id

    @property
    def state(self) -> SessionState:
        return self._state

    @property
    def step(self) -> Step | None:
        """The current step (None before start and after the end)."""
        if self._state in _FINAL or self._state is SessionState.NOT_STARTED or self._index >= len(self.steps):
            return None
        return self.steps[self._index]

    def accepted_demos(self, modality: str) -> list[Path]:
        """Paths of the accepted demos of ``modality`` (clean stop, not discarded), in order."""
        return [demo_path(self.data_root, self.participant_id, modality, k) for k, _ in self._accepted[modality]]

    def snapshot(self) -> SessionStatus:
        """A typed snapshot for views: state, current step, per-step status, accepted demo counts."""
        with self._lock:
            return SessionStatus(
                participant_id=self.participant_id,
                state=self._state,
                paused_from=self._paused_from,
                step=self.step,
                steps={s.id: StepStatus(self._done.get(s.id, "pending")) for s in self.steps},
                accepted={m: len(v) for m, v in self._accepted.items()},
                repetitions={m.id: m.repetitions for m in self.protocol.modalities},
                recording=self._recording.request.demo_number if self._recording else None,
            )

    def status(self) -> dict[str, Any]:
        """The snapshot as a plain dict (:meth:`SessionStatus.as_dict`)."""
        return self.snapshot().as_dict()

    def subscribe(self, callback: Callable[[SessionEvent], None]) -> Callable[[], None]:
        """Call ``callback(event)`` after every logged record; returns an unsubscribe function."""
        self._listeners.append(callback)

        def unsubscribe() -> None:
            if callback in self._listeners:
                self._listeners.remove(callback)

        return unsubscribe

    def log_shared_control(self, action: str, **payload: Any) -> dict[str, Any]:
        """Append a ``shared_control`` record to the session log (fsynced) and notify subscribers.

        For the operator inputs of a shared-control reproduction (the console's Adjust mode, the
        simulated operator of the ``shared`` step) and for each saved run.  Allowed in any state of
        a session that has been started (the log exists), so that the console can log an
        exploratory run outside the ``shared`` step.

        Parameters
        ----------
        action : str
            One of :data:`SHARED_CONTROL_ACTIONS`: ``via_point`` (an accepted via-point),
            ``refused`` (a via-point the controller refused; say why in ``reason``), ``hold``,
            ``resume``, ``undo``, ``run_saved`` (a run file written; give its ``path``).
        **payload
            JSON-ready keys of the record; by convention ``at_s`` (run time, s), ``phase_s``,
            ``t_s``, ``point_mm``, ``sd_mm``, ``seq``, ``source``, ``reason``, ``run``, ``path``.
            numpy arrays and scalars are converted to lists and numbers.  ``condition`` defaults
            to the protocol's shared-control condition id (``"M3"`` without one).

        Returns
        -------
        dict
            The record as written.

        Raises
        ------
        ValueError
            For an unknown action.
        TransitionError
            If the session has no log yet (start or resume it first).
        """
        if action not in SHARED_CONTROL_ACTIONS:
            raise ValueError(
                f"unknown shared-control action {action!r}; expected one of {', '.join(SHARED_CONTROL_ACTIONS)}"
            )
        with self._lock:
            if not self.log.exists:
                raise TransitionError(
                    f"{self.participant_id}: the session has not started (no {self.log.path.name}); "
                    "start() or resume() it before logging shared-control inputs"
                )
            step = self.step
            condition = self.protocol.shared_control.id if self.protocol.shared_control is not None else "M3"
            fields = {"condition": condition, **{k: _jsonable(v) for k, v in payload.items()}}
            return self._record(
                "shared_control",
                action=action,
                state=self._state.value,
                step=step.id if step else None,
                **fields,
            )

    # ------------------------------------------------------------------------------ internals
    def _record(self, event: str, **payload: Any) -> dict[str, Any]:
        rec = self.log.append(event, **payload)
        ev = SessionEvent(EventKind(event), self._state, self.step, rec)
        for cb in list(self._listeners):
            try:
                cb(ev)
            except Exception:  # a view must never break the model
                log.exception("session event listener %r failed on %s", cb, event)
        return rec

    def _transition(self, to: SessionState, cause: str) -> None:
        frm = self._state
        if to not in TRANSITIONS[frm]:
            raise TransitionError(f"{self.participant_id}: no transition from {frm.value} to {to.value} ({cause})")
        self._state = to
        step = self.step
        self._record(
            "transition", **{"from": frm.value, "to": to.value, "step": step.id if step else None, "cause": cause}
        )

    def _require(self, action: str, *states: SessionState) -> None:
        if self._state not in states:
            allowed = ", ".join(s.value for s in states)
            hint = ""
            if self._state is SessionState.PAUSED:
                hint = "; the session is paused: unpause() first"
            elif self._state is SessionState.RECORDING:
                hint = "; a demonstration is being recorded: stop or discard it first"
            elif self._state in _FINAL:
                hint = f"; the session is {self._state.value}"
            raise TransitionError(
                f"{self.participant_id}: {action} is not possible in "
                f"state {self._state.value} (only in {allowed}){hint}"
            )

    def _action(self, action: str, **payload: Any) -> None:
        step = self.step
        self._record("action", action=action, state=self._state.value, step=step.id if step else None, **payload)

    def _rel(self, path: Path) -> str:
        try:
            return path.relative_to(self.data_root).as_posix()
        except ValueError:
            return str(path)

    def _enter(self, start: int, cause: str) -> None:
        """Enter the first step at or after ``start`` that is not done."""
        i = start
        while i < len(self.steps) and self.steps[i].id in self._done:
            i += 1
        self._index = i
        if i >= len(self.steps):
            self._transition(SessionState.COMPLETED, cause)
            self._record("session_completed", participant_id=self.participant_id)
            return
        step = self.steps[i]
        self._form = None
        self._transition(_STEP_STATE[step.kind], cause)
        self._record("step_started", step=step.id)

    def _complete_step(self, status: str = "completed", **payload: Any) -> None:
        step = self.steps[self._index]
        self._done[step.id] = status
        self._record("step_completed" if status == "completed" else "step_skipped", step=step.id, **payload)
        self._enter(self._index + 1, f"{step.id} {status}")

    def _modality(self) -> Any:
        """The current step's modality (the shared-control condition as a Modality for its steps)."""
        step = self.step
        assert step is not None and step.modality is not None
        condition = self.protocol.shared_control
        if condition is not None and step.modality == condition.id:
            return condition.as_modality()
        return self.protocol.modality(step.modality)

    def shared_runs(self) -> list[Path]:
        """Paths of the saved runs of the shared-control condition, in order (empty without one)."""
        condition = self.protocol.shared_control
        if condition is None:
            return []
        folder = modality_dir(self.data_root, self.participant_id, condition.id)
        return [folder / f"run-{k}.tsv" for k, _ in self._shared_runs]

    # ------------------------------------------------------------------------------ start / resume
    def start(self) -> None:
        """Begin a new session: checks consent, logs the plan and enters the first step.

        Raises
        ------
        ConsentError
            If the participant has not consented.
        SessionError
            If the participant already has a session log (continue it with :meth:`resume`).
        """
        with self._lock:
            self._require("start", SessionState.NOT_STARTED)
            self.participant = self.registry.require_consent(self.participant_id)
            if self.log.exists:
                raise SessionError(
                    f"{self.participant_id} already has a session log ({self.log.path}); continue it with "
                    f"`study resume {self.participant_id}` instead of starting over"
                )
            self._record(
                "session_started",
                participant_id=self.participant_id,
                protocol=self.protocol.name,
                protocol_file=self.protocol.path.name,
                modality_order=list(self.participant.modality_order),
                steps=[s.id for s in self.steps],
                providers=self.providers.name,
                synthetic=self.participant.synthetic,
                shared_control=asdict(self.protocol.shared_control) if self.protocol.shared_control else None,
            )
            self._record("consent_checked", consent=True)
            self._enter(0, "start")

    def resume(self, *, after_abort: bool = False) -> dict[str, Any]:
        """Continue an interrupted session at its first incomplete step.

        Rebuilds what is done from the log and the files: completed steps, accepted demos (each
        checked on disk), recordings cut by a crash (flagged ``interrupted`` in their sidecar and
        repeated under a new demo number), a TLX saved just before a crash.

        Parameters
        ----------
        after_abort : bool
            Allow continuing a session the operator aborted.

        Returns
        -------
        dict
            What was found: ``first_step``, ``interrupted`` and ``recovered`` demo paths, ``faults``.

        Raises
        ------
        ResumeError
            No session log, a complete session, an aborted one (without ``after_abort``), or a plan
            that no longer matches the protocol.
        ConsentError
            If consent has been withdrawn.
        """
        with self._lock:
            self._require("resume", SessionState.NOT_STARTED)
            self.participant = self.registry.require_consent(self.participant_id)
            if not self.log.exists:
                raise ResumeError(
                    f"{self.participant_id} has no session log at {self.log.path}: "
                    f"start the session with `study run {self.participant_id}`"
                )
            records, faults = read_session_log(self.log.path)
            started = next((r for r in records if r["event"] == "session_started"), None)
            if started is None:
                raise ResumeError(
                    f"{self.log.path}: no session_started record; the log is not a session log this runner wrote"
                )
            planned = [s.id for s in self.steps]
            if started.get("steps") != planned:
                raise ResumeError(
                    f"{self.log.path}: the session was planned as {started.get('steps')} but the protocol "
                    f"and participant now give {planned}; resume with the protocol the session started with"
                )
            if any(r["event"] == "session_completed" for r in records):
                raise ResumeError(
                    f"{self.participant_id}: the session is already complete ({self.log.path}); nothing to resume"
                )
            last_abort = next(
                (r for r in reversed(records) if r["event"] in ("session_aborted", "session_resumed")), None
            )
            if last_abort is not None and last_abort["event"] == "session_aborted" and not after_abort:
                raise ResumeError(
                    f"{self.participant_id}: the session was aborted ({last_abort.get('reason', 'no reason given')}); "
                    "pass after_abort=True (`study resume --after-abort`) to continue it anyway"
                )
            found = self._replay(records)
            found["faults"] = faults
            self._record("session_resumed", **found, providers=self.providers.name)
            self._enter(0, "resume")
            found["first_step"] = self.step.id if self.step else None
            return found

    def _replay(self, records: list[dict[str, Any]]) -> dict[str, Any]:
        """Rebuild the done steps and the accepted demos from the log; flag cut recordings."""
        open_demos: dict[tuple[str, int], dict[str, Any]] = {}
        for r in records:
            ev = r["event"]
            if ev in ("step_completed", "step_skipped"):
                self._done[r["step"]] = "completed" if ev == "step_completed" else "skipped"
            elif ev == "demo_started":
                key = (r["modality"], int(r["demo"]))
                self._used_numbers[r["modality"]].add(int(r["demo"]))
                open_demos[key] = r
            elif ev == "demo_completed":
                open_demos.pop((r["modality"], int(r["demo"])), None)
                self._accepted[r["modality"]].append((int(r["demo"]), int(r["repetition"])))
            elif ev in ("demo_discarded", "demo_failed", "demo_aborted", "demo_interrupted"):
                key = (r["modality"], int(r["demo"]))
                open_demos.pop(key, None)
                self._accepted[r["modality"]] = [a for a in self._accepted[r["modality"]] if a[0] != key[1]]
            elif ev == "demo_missing":
                self._accepted[r["modality"]] = [a for a in self._accepted[r["modality"]] if a[0] != int(r["demo"])]
            elif ev == "shared_control" and _is_count(r.get("run")):
                self._used_runs.add(int(r["run"]))
                shared_step = self.protocol.shared_control and Step(StepKind.SHARED, self.protocol.shared_control.id).id
                if r.get("action") == "run_saved" and r.get("step") == shared_step and _is_count(r.get("repetition")):
                    self._shared_runs.append((int(r["run"]), int(r["repetition"])))
        # every accepted demo must still be on disk with its clean sidecar
        for modality, accepted in self._accepted.items():
            keep = []
            for k, rep in accepted:
                path = demo_path(self.data_root, self.participant_id, modality, k)
                meta = self._sidecar(path)
                if path.exists() and meta is not None and meta.clean_stop is True:
                    keep.append((k, rep))
                else:
                    log.error(
                        "%s: accepted demo is missing or no longer clean on disk; it will be recorded again", path
                    )
                    self._record("demo_missing", modality=modality, demo=k, repetition=rep, path=self._rel(path))
            self._accepted[modality] = [(k, i + 1) for i, (k, _) in enumerate(keep)]
        interrupted, recovered = [], []
        for (modality, k), started in sorted(open_demos.items()):
            path = demo_path(self.data_root, self.participant_id, modality, k)
            meta = self._sidecar(path)
            step_id = Step(StepKind.DEMOS, modality).id
            reps = self.protocol.modality(modality).repetitions
            if (
                meta is not None
                and meta.clean_stop is True
                and step_id not in self._done
                and len(self._accepted[modality]) < reps
            ):
                # the recording was closed cleanly, the crash came before the log said so
                rep = len(self._accepted[modality]) + 1
                self._accept(modality, k, rep, path, meta, recovered=True)
                recovered.append(self._rel(path))
                continue
            if meta is not None:
                self._update_sidecar(
                    path,
                    clean_stop=False,
                    discarded=True,
                    interrupted=True,
                    stop_reason="interrupted: the session ended during the recording (found on resume)",
                )
            self._record(
                "demo_interrupted",
                modality=modality,
                demo=k,
                repetition=started.get("repetition"),
                path=self._rel(path),
                rows_on_disk=_count_rows(path),
                sidecar=meta is not None,
            )
            interrupted.append(self._rel(path))
        recovered += self._replay_shared_runs(records)
        # a TLX saved just before a crash counts if it validates
        for step in self.steps:
            if step.kind is StepKind.TLX and step.id not in self._done:
                path = tlx_path(self.data_root, self.participant_id, step.modality or "")
                if path.exists():
                    try:
                        read_tlx_record(read_json(path), where=str(path))
                    except (QuestionnaireError, DataFormatError) as exc:
                        log.warning("%s is not a complete questionnaire (%s); it will be asked again", path, exc)
                        continue
                    self._done[step.id] = "completed"
                    self._record("step_completed", step=step.id, recovered=True, path=self._rel(path))
                    recovered.append(self._rel(path))
        return {"interrupted": interrupted, "recovered": recovered}

    def _replay_shared_runs(self, records: list[dict[str, Any]]) -> list[str]:
        """Shared-control runs written before a crash but not logged as saved: count them if complete."""
        condition = self.protocol.shared_control
        if condition is None or Step(StepKind.SHARED, condition.id).id in self._done:
            return []
        out_dir = modality_dir(self.data_root, self.participant_id, condition.id)
        saved = {k for k, _ in self._shared_runs}
        logged = {int(r["run"]) for r in records if r["event"] == "shared_control" and _is_count(r.get("run"))}
        recovered = []
        for path in sorted(out_dir.glob("run-*.tsv"), key=lambda p: int(p.stem[4:]) if p.stem[4:].isdigit() else 0):
            if not path.stem[4:].isdigit():
                continue
            k = int(path.stem[4:])
            self._used_runs.add(k)
            if k in saved or len(self._shared_runs) >= condition.repetitions:
                continue
            try:
                side = read_json(path.with_suffix(".json"))
            except DataFormatError:
                side = {}
            shared = side.get("shared_control")
            if not isinstance(shared, Mapping):
                log.warning("%s was cut before its sidecar was written; the repetition is run again", path)
                continue
            if side.get("repetition") is None:  # not a run of this step (the console's Adjust mode): keep its number
                continue
            repetition = len(self._shared_runs) + 1
            if k in logged:  # its inputs were logged before the crash: only the run_saved is missing
                shared = {key: v for key, v in shared.items() if key not in ("via_points", "holds")}
            self._save_shared_run(k, repetition, path, shared, {}, recovered=True)
            recovered.append(self._rel(path))
        return recovered

    # ------------------------------------------------------------------------------ sidecars
    @staticmethod
    def _sidecar(path: Path) -> DemoSidecar | None:
        if not sidecar_path(path).exists():
            return None
        try:
            return read_sidecar(path)
        except DataFormatError as exc:
            log.warning("%s", exc)
            return None

    def _update_sidecar(self, path: Path, **changes: Any) -> None:
        if self._sidecar(path) is None:
            return
        update_sidecar(path, **changes)

    # ------------------------------------------------------------------------------ demonstrations
    def _next_demo_number(self, modality: str) -> int:
        return next_demo_number(self.data_root, self.participant_id, modality, used=self._used_numbers[modality])

    def start_demo(self) -> DemoRequest:
        """Start recording the next repetition (READY -> RECORDING); returns the request.

        The ``record_demo`` provider runs in a worker thread until :meth:`stop_demo`,
        :meth:`discard_demo` or :meth:`abort`, or until it ends by itself (:meth:`wait_demo`).
        """
        with self._lock:
            self._require("start_demo", SessionState.READY)
            modality = self._modality()
            accepted = self._accepted[modality.id]
            if len(accepted) >= modality.repetitions:
                raise TransitionError(
                    f"{self.participant_id}: all {modality.repetitions} repetitions of {modality.id} are recorded; "
                    "discard one to repeat it, or advance() to the questionnaire"
                )
            if self.providers.record_demo is None:
                raise SessionError(f"no demonstration provider is configured for this session ({self.providers.name})")
            repetition = len(accepted) + 1
            k = self._next_demo_number(modality.id)
            path = demo_path(self.data_root, self.participant_id, modality.id, k)
            request = DemoRequest(
                data_root=self.data_root,
                participant=self.participant,
                protocol=self.protocol,
                modality=modality,
                repetition=repetition,
                demo_number=k,
                path=path,
                stop_event=threading.Event(),
                calibration_path=calibration_path(self.data_root, self.participant_id),
                sidecar={
                    "participant_id": self.participant_id,
                    "modality": modality.id,
                    "repetition": repetition,
                    "synthetic": self.participant.synthetic,
                },
            )
            self._used_numbers[modality.id].add(k)
            self._action("start_demo", demo=k)
            self._record("demo_started", modality=modality.id, demo=k, repetition=repetition, path=self._rel(path))
            rec = _Recording(request)
            self._recording = rec
            self._transition(SessionState.RECORDING, f"demo {k} started")
            rec.thread = threading.Thread(
                target=self._run_provider,
                args=(rec,),
                name=f"demo-{self.participant_id}-{modality.id}-{k}",
                daemon=True,
            )
            rec.thread.start()
            return request

    def _run_provider(self, rec: _Recording) -> None:
        notes: Mapping[str, Any] | None = None
        error: BaseException | None = None
        try:
            assert self.providers.record_demo is not None
            notes = self.providers.record_demo(rec.request)
        except BaseException as exc:  # the runner must survive any provider failure
            error = exc
            log.exception("demonstration provider failed for %s", rec.request.path)
        try:
            self._finish_demo(rec, notes, error)
        finally:
            rec.done.set()

    def _finish_demo(self, rec: _Recording, notes: Mapping[str, Any] | None, error: BaseException | None) -> None:
        with self._lock:
            req = rec.request
            modality = req.modality.id
            meta = self._sidecar(req.path)
            base = {
                "modality": modality,
                "demo": req.demo_number,
                "repetition": req.repetition,
                "path": self._rel(req.path),
            }
            self._recording = None
            if rec.intent == "abort":
                self._update_sidecar(req.path, clean_stop=False, discarded=True, stop_reason=f"aborted: {rec.reason}")
                self._record("demo_aborted", **base, reason=rec.reason)
                return  # abort() makes the transition
            if error is not None or meta is None or meta.clean_stop is not True:
                why = (
                    f"{type(error).__name__}: {error}"
                    if error is not None
                    else ("the provider wrote no sidecar" if meta is None else "the recording did not stop cleanly")
                )
                self._update_sidecar(req.path, clean_stop=False, discarded=True, stop_reason=f"failed: {why}")
                self._record("demo_failed", **base, error=why)
                self._transition(SessionState.READY, f"demo {req.demo_number} failed")
                return
            if rec.intent == "discard":
                self._update_sidecar(req.path, discarded=True, stop_reason=f"discarded: {rec.reason}")
                self._record("demo_discarded", **base, reason=rec.reason, n_rows=meta.n_rows)
                self._transition(SessionState.READY, f"demo {req.demo_number} discarded")
                return
            self._accept(
                modality,
                req.demo_number,
                req.repetition,
                req.path,
                meta,
                notes=dict(notes or {}),
                stopped_by="operator" if rec.intent == "stop" else "recording end",
            )
            self._transition(SessionState.READY, f"demo {req.demo_number} completed")

    def _accept(self, modality: str, k: int, rep: int, path: Path, meta: DemoSidecar, **extra: Any) -> None:
        if meta.repetition != rep:
            self._update_sidecar(path, repetition=rep)
        self._accepted[modality].append((k, rep))
        self._record(
            "demo_completed",
            modality=modality,
            demo=k,
            repetition=rep,
            path=self._rel(path),
            n_rows=meta.n_rows,
            n_invalid=meta.n_invalid,
            **extra,
        )

    def _end_recording(self, rec: _Recording, intent: str, reason: str, timeout_s: float) -> bool:
        """Ask the provider to end ``rec`` and wait (without the lock) until it is finalised.

        Returns False if the recording had already ended by itself before the request (so the
        intent did not apply to it).
        """
        with self._lock:
            applies = self._recording is rec
            if applies:
                rec.intent, rec.reason = intent, reason
                rec.request.stop_event.set()
        if not rec.done.wait(timeout_s):
            raise SessionError(
                f"{rec.request.path}: the demonstration provider did not stop within {timeout_s:.0f} s "
                "of the stop request; check the device connection (the rows recorded so far are on disk)"
            )
        return applies

    def stop_demo(self, timeout_s: float = _JOIN_TIMEOUT_S) -> None:
        """Stop the recording (RECORDING -> READY); the demo is accepted if it stopped cleanly."""
        with self._lock:
            self._require("stop_demo", SessionState.RECORDING)
            rec = self._recording
            assert rec is not None
            self._action("stop_demo", demo=rec.request.demo_number)
        self._end_recording(rec, "stop", "", timeout_s)

    def wait_demo(self, timeout_s: float | None = None) -> bool:
        """Wait for a recording that ends by itself; True once it is finalised (or none is running)."""
        rec = self._recording
        if rec is None:
            return True
        return rec.done.wait(timeout_s)

    def discard_demo(self, reason: str, timeout_s: float = _JOIN_TIMEOUT_S) -> int:
        """Discard a demonstration, which is then repeated; returns its demo number.

        In RECORDING it stops and discards the current recording; in READY it discards the last
        accepted demo of the current modality.  The files stay on disk, the sidecar says
        ``"discarded": true`` and ``"stop_reason": "discarded: <reason>"``.

        Raises
        ------
        ValueError
            If ``reason`` is empty (a discard must say why).
        TransitionError
            Outside RECORDING and READY, or in READY with no accepted demo in this step.
        """
        if not isinstance(reason, str) or not reason.strip():
            raise ValueError(
                "discard_demo needs a reason (e.g. 'participant lost the contour'); "
                "it is written to the log and the sidecar"
            )
        reason = reason.strip()
        with self._lock:
            self._require("discard_demo", SessionState.RECORDING, SessionState.READY)
            rec = self._recording if self._state is SessionState.RECORDING else None
            if rec is not None:
                k = rec.request.demo_number
                self._action("discard_demo", demo=k, reason=reason)
            else:
                modality = self._modality()
                if not self._accepted[modality.id]:
                    raise TransitionError(f"{self.participant_id}: no demonstration of {modality.id} to discard yet")
                k, rep = self._accepted[modality.id].pop()
                path = demo_path(self.data_root, self.participant_id, modality.id, k)
                self._action("discard_demo", demo=k, reason=reason)
                self._update_sidecar(path, discarded=True, stop_reason=f"discarded: {reason}")
                self._record(
                    "demo_discarded", modality=modality.id, demo=k, repetition=rep, path=self._rel(path), reason=reason
                )
        if rec is not None and not self._end_recording(rec, "discard", reason, timeout_s):
            # it ended by itself just before the request and was accepted: discard it now
            with self._lock:
                if self._state is SessionState.READY:
                    return self.discard_demo(reason, timeout_s)
        return k

    # ------------------------------------------------------------------------------ other steps
    def advance(self) -> None:
        """Do the current step's work with its provider and move on.

        CALIBRATION, LEARNING, REPRODUCTION: run the provider (skipped and logged if there is none).
        READY: complete the demonstrations once every repetition is accepted.  QUESTIONNAIRE: have
        the ``answer_tlx`` provider fill the form, then :meth:`submit_tlx` it.
        """
        with self._lock:
            self._require("advance", *_STEP_STATES)
            step = self.step
            assert step is not None
            if step.kind is StepKind.DEMOS:
                modality = self._modality()
                n = len(self._accepted[modality.id])
                if n < modality.repetitions:
                    raise TransitionError(
                        f"{self.participant_id}: {n} of {modality.repetitions} repetitions of {modality.id} recorded; "
                        "record the rest (start_demo) before moving on"
                    )
                self._complete_step(demos=[self._rel(p) for p in self.accepted_demos(modality.id)])
            elif step.kind is StepKind.TLX:
                if self.providers.answer_tlx is None:
                    raise TransitionError(
                        "the NASA-TLX is answered on the form in this setup: "
                        "take tlx_form(), fill it in and submit_tlx(form)"
                    )
                form = self.tlx_form()
                self.providers.answer_tlx(TlxRequest(self.participant, self.protocol, self._modality(), form))
                self.submit_tlx(form)
            elif step.kind is StepKind.CALIBRATION:
                self._run_calibration()
            elif step.kind is StepKind.LEARNING:
                self._run_learning()
            elif step.kind is StepKind.SHARED:
                self._run_shared_control()
            else:
                self._run_reproduction()

    def _invoke(self, name: str, provider: Callable[[Any], Any], request: Any) -> Any:
        step = self.step
        try:
            return provider(request)
        except Exception as exc:
            self._record("step_failed", step=step.id if step else None, error=f"{type(exc).__name__}: {exc}")
            raise SessionError(
                f"{self.participant_id}: {name} failed: {exc} (the step can be repeated with advance(), or aborted)"
            ) from exc

    def _call(self, name: str, provider: Callable[[Any], Any], request: Any) -> Mapping[str, Any]:
        return dict(self._invoke(name, provider, request) or {})

    def _run_calibration(self) -> None:
        if self.providers.calibrate is None:
            self._complete_step("skipped", reason="no calibration provider in this setup")
            return
        path = calibration_path(self.data_root, self.participant_id)
        summary = self._call(
            "calibration",
            self.providers.calibrate,
            CalibrationRequest(self.data_root, self.participant, self.protocol, path),
        )
        if summary.get("accepted", True) is False:
            self._record("calibration_rejected", summary=summary)
            return  # stays in CALIBRATION: repeat with advance()
        self._complete_step(summary=summary, path=self._rel(path))

    def _run_learning(self) -> None:
        modality = self._modality()
        if self.providers.learn is None:
            self._complete_step("skipped", reason="no learning provider in this setup")
            return
        request = LearningRequest(
            self.data_root,
            self.participant,
            self.protocol,
            modality,
            tuple(self.accepted_demos(modality.id)),
            modality_dir(self.data_root, self.participant_id, modality.id),
        )
        self._complete_step(outputs=self._call("learning", self.providers.learn, request))

    def _run_reproduction(self) -> None:
        modality = self._modality()
        gmr = modality_dir(self.data_root, self.participant_id, modality.id) / "gmr.tsv"
        if self.providers.reproduce is None:
            self._complete_step("skipped", reason="no reproduction provider in this setup")
            return
        if not gmr.exists():
            self._complete_step("skipped", reason=f"no learned trajectory {self._rel(gmr)}")
            return
        request = ReproductionRequest(
            self.data_root,
            self.participant,
            self.protocol,
            modality,
            gmr,
            reproduction_dir(self.data_root, self.participant_id),
        )
        self._complete_step(outputs=self._call("reproduction", self.providers.reproduce, request))

    def _run_shared_control(self) -> None:
        """Run the repetitions of the shared-control condition still to do, one provider call each."""
        condition = self.protocol.shared_control
        assert condition is not None
        gmr = modality_dir(self.data_root, self.participant_id, condition.learned_from) / "gmr.tsv"
        if self.providers.shared_control is None:
            self._complete_step("skipped", reason="no shared-control provider in this setup")
            return
        if not gmr.exists():
            self._complete_step("skipped", reason=f"no learned trajectory {self._rel(gmr)}")
            return
        out_dir = modality_dir(self.data_root, self.participant_id, condition.id)
        while len(self._shared_runs) < condition.repetitions:
            repetition = len(self._shared_runs) + 1
            k = self._next_run_number(out_dir)
            request = SharedControlRequest(
                data_root=self.data_root,
                participant=self.participant,
                protocol=self.protocol,
                condition=condition,
                gmr_path=gmr,
                out_dir=out_dir,
                repetition=repetition,
                run_number=k,
                run_path=out_dir / f"run-{k}.tsv",
            )
            self._used_runs.add(k)
            result = self._invoke("shared-control run", self.providers.shared_control, request)
            if not isinstance(result, SharedRunResult):
                raise SessionError(
                    f"the shared_control provider returned {type(result).__name__}, not a SharedRunResult "
                    "(study.session.providers)"
                )
            self._save_shared_run(k, repetition, result.path, result.shared_control, dict(result.summary))
        self._complete_step(runs=[self._rel(p) for p in self.shared_runs()])

    def _next_run_number(self, out_dir: Path) -> int:
        on_disk = {int(p.stem[4:]) for p in out_dir.glob("run-*.tsv") if p.stem[4:].isdigit()}
        return max(on_disk | self._used_runs, default=0) + 1

    def _save_shared_run(
        self, k: int, repetition: int, path: Path, shared: Mapping[str, Any], summary: dict[str, Any], **extra: Any
    ) -> None:
        """Log the operator inputs of run ``k`` (from its sidecar's shared_control object), then run_saved."""
        for event in shared_control_events(shared):
            self.log_shared_control(event.pop("action"), run=k, repetition=repetition, **event)
        self._shared_runs.append((k, repetition))
        self.log_shared_control(
            "run_saved",
            run=k,
            repetition=repetition,
            path=self._rel(Path(path)),
            learned_from=self.protocol.shared_control.learned_from if self.protocol.shared_control else None,
            n_accepted=shared.get("n_accepted"),
            n_refused=shared.get("n_refused"),
            summary=summary,
            **extra,
        )

    def tlx_form(self) -> TlxForm:
        """The NASA-TLX form of the current QUESTIONNAIRE step (the same object until submitted)."""
        with self._lock:
            self._require("tlx_form", SessionState.QUESTIONNAIRE)
            if self._form is None:
                self._form = TlxForm(self._modality().id, variant=self.protocol.tlx, rng=self.rng)
                self._record(
                    "tlx_presented",
                    modality=self._form.modality,
                    variant=self._form.variant,
                    comparisons=[c.as_dict() for c in self._form.comparisons],
                )
            return self._form

    def submit_tlx(self, form: TlxForm) -> dict[str, Any]:
        """Validate and store the completed NASA-TLX (``tlx.json``), then move on.

        Raises
        ------
        QuestionnaireError
            Naming the unanswered items; nothing is stored and the step stays open.
        """
        with self._lock:
            self._require("submit_tlx", SessionState.QUESTIONNAIRE)
            modality = self._modality()
            if form.modality != modality.id:
                raise QuestionnaireError(
                    f"this form is for {form.modality}, the questionnaire now is for {modality.id}"
                )
            record = form.to_record(
                completed_utc=utc_now_iso(),
                synthetic=self.participant.synthetic,
                extra={"participant_id": self.participant_id},
            )
            path = tlx_path(self.data_root, self.participant_id, modality.id)
            write_json_atomic(path, record)
            self._record(
                "tlx_saved", modality=modality.id, path=self._rel(path), raw=record["raw"], weighted=record["weighted"]
            )
            self._complete_step(path=self._rel(path))
            return record

    # ------------------------------------------------------------------------------ pause / abort
    def pause(self, reason: str = "") -> None:
        """Pause between actions (not during a recording: stop or discard it first)."""
        with self._lock:
            self._require("pause", *_STEP_STATES)
            self._action("pause", reason=reason)
            self._paused_from = self._state
            self._transition(SessionState.PAUSED, f"paused{': ' + reason if reason else ''}")

    def unpause(self) -> None:
        """Return to the state the session was paused in."""
        with self._lock:
            self._require("unpause", SessionState.PAUSED)
            self._action("unpause")
            to, self._paused_from = self._paused_from, None
            assert to is not None
            self._transition(to, "unpaused")

    def abort(self, reason: str, timeout_s: float = _JOIN_TIMEOUT_S) -> None:
        """Abort the session (participant withdraws, device failure); a running recording is cut and flagged.

        Everything recorded so far stays on disk; the session can be continued later only with
        ``resume(after_abort=True)``.
        """
        if not isinstance(reason, str) or not reason.strip():
            raise ValueError("abort needs a reason (it is written to the session log)")
        with self._lock:
            if self._state in _FINAL or self._state is SessionState.NOT_STARTED:
                raise TransitionError(f"{self.participant_id}: abort is not possible in state {self._state.value}")
            self._action("abort", reason=reason)
            rec = self._recording if self._state is SessionState.RECORDING else None
        if rec is not None:
            self._end_recording(rec, "abort", reason, timeout_s)
        with self._lock:
            self._paused_from = None
            self._transition(SessionState.ABORTED, f"aborted: {reason}")
            self._record("session_aborted", reason=reason)


def shared_control_events(shared: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The operator inputs of one shared-control run as log payloads, in run-time order.

    Parameters
    ----------
    shared : mapping
        A run sidecar's ``shared_control`` object (docs/data-format.md): ``via_points`` (each with
        ``added_at_s``, ``accepted``, ``undone_at_s``, ...) and ``holds`` (each with ``at_s`` and
        ``action`` hold/resume).

    Returns
    -------
    list of dict
        ``{"action": "via_point" | "refused" | "undo" | "hold" | "resume", "at_s": run time, ...}``.
    """
    events: list[dict[str, Any]] = []
    for vp in shared.get("via_points", ()):
        common = {k: vp.get(k) for k in ("seq", "t_s", "point_mm", "sd_mm", "source")}
        action = "via_point" if vp.get("accepted") else "refused"
        events.append({"action": action, "at_s": vp.get("added_at_s"), **common, "reason": vp.get("reason")})
        if vp.get("undone_at_s") is not None:
            events.append({"action": "undo", "at_s": vp["undone_at_s"], "seq": vp.get("seq")})
    for hold in shared.get("holds", ()):
        action = str(hold.get("action", "hold"))
        if action not in ("hold", "resume"):
            raise DataFormatError(f"shared_control.holds: unknown action {action!r} (expected hold or resume)")
        events.append(
            {
                "action": action,
                "at_s": hold.get("at_s"),
                **{k: v for k, v in hold.items() if k not in ("action", "at_s")},
            }
        )
    events.sort(key=lambda e: float("inf") if e["at_s"] is None else float(e["at_s"]))
    return events


def _is_count(value: Any) -> bool:
    """A run or repetition number as a log record holds it (an int >= 1, not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars (also inside lists, tuples and dicts) made plain."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return value.as_posix()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _count_rows(path: Path) -> int:
    """Complete data rows of a (possibly cut) TSV, 0 if it does not exist."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return 0
    return max(data.count(b"\n") - 1, 0)
