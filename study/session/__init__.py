"""Study sessions: the participant registry, the protocol runner (a state machine), its log and resume.

The runner (:class:`SessionRunner`) is a plain model: operator actions in, events out, every
transition in ``sub-<id>/session.jsonl``.  The work of each step comes from stage providers
(:class:`StageProviders`): the lab's devices (:mod:`study.session.lab`) or the simulated rig's
(:class:`study.sim.study.SimulatedStudy`, plugged in from above).
See ``docs/session.md``.
"""

from study.session.autopilot import run_headless
from study.session.errors import ConsentError, ResumeError, SessionError, TransitionError
from study.session.log import SessionLog, format_record, read_session_log
from study.session.participants import ParticipantRegistry, balanced_latin_square
from study.session.progress import ProgressState, SessionProgress, progress_from_records, session_progress
from study.session.providers import (
    CalibrationRequest,
    DemoRequest,
    LearningRequest,
    ReproductionRequest,
    StageProviders,
    TlxRequest,
)
from study.session.review import CalibrationReport, CalibrationSection, review_calibration
from study.session.runner import (
    TRANSITIONS,
    DemoRecord,
    EventKind,
    ResumeReport,
    SessionEvent,
    SessionRunner,
    SessionState,
    SessionStatus,
    Step,
    StepKind,
    StepStatus,
    plan_steps,
)
from study.session.send import RobotSend, SendBlock, SendGate, SendPlan

__all__ = [
    "TRANSITIONS",
    "CalibrationReport",
    "CalibrationRequest",
    "CalibrationSection",
    "ConsentError",
    "DemoRecord",
    "DemoRequest",
    "EventKind",
    "LearningRequest",
    "ParticipantRegistry",
    "ProgressState",
    "ReproductionRequest",
    "ResumeError",
    "ResumeReport",
    "RobotSend",
    "SendBlock",
    "SendGate",
    "SendPlan",
    "SessionError",
    "SessionEvent",
    "SessionLog",
    "SessionProgress",
    "SessionRunner",
    "SessionState",
    "SessionStatus",
    "StageProviders",
    "Step",
    "StepKind",
    "StepStatus",
    "TlxRequest",
    "TransitionError",
    "balanced_latin_square",
    "format_record",
    "plan_steps",
    "progress_from_records",
    "read_session_log",
    "review_calibration",
    "run_headless",
    "session_progress",
]
