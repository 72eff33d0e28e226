"""Study sessions: the participant registry, the protocol runner (a state machine), its log and resume.

The runner (:class:`SessionRunner`) is a plain model: operator actions in, events out, every
transition in ``sub-<id>/session.jsonl``.  The work of each step comes from stage providers
(:class:`StageProviders`): the lab's devices (:mod:`study.session.lab`) or the simulated rig's
(:class:`study.sim.study.SimulatedStudy`, plugged in from above).
See ``docs/session.md``.
"""

from study.session.autopilot import run_headless
from study.session.errors import ConsentError, ResumeError, SessionError, TransitionError
from study.session.log import SessionLog, read_session_log
from study.session.participants import ParticipantRegistry, balanced_latin_square
from study.session.providers import (
    CalibrationRequest,
    DemoRequest,
    LearningRequest,
    ReproductionRequest,
    StageProviders,
    TlxRequest,
)
from study.session.runner import TRANSITIONS, SessionEvent, SessionRunner, SessionState, Step, StepKind, plan_steps

__all__ = [
    "TRANSITIONS",
    "CalibrationRequest",
    "ConsentError",
    "DemoRequest",
    "LearningRequest",
    "ParticipantRegistry",
    "ReproductionRequest",
    "ResumeError",
    "SessionError",
    "SessionEvent",
    "SessionLog",
    "SessionRunner",
    "SessionState",
    "StageProviders",
    "Step",
    "StepKind",
    "TlxRequest",
    "TransitionError",
    "balanced_latin_square",
    "plan_steps",
    "read_session_log",
    "run_headless",
]
