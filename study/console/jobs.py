"""What the console's worker runs: each job is a :class:`Job` with a :class:`JobKind` (no Qt here).

The pages ask "is the running job the calibration?" through :meth:`Job.advances` and friends, never
through the job's display name.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from study.session import Step, StepKind

__all__ = ["Job", "JobKind"]


class JobKind(Enum):
    """The operator actions that run on the console's worker thread (the value is the display name)."""

    ADVANCE = "advance"  # the current step's work: calibration, finishing demos, TLX, learning, reproduction
    STOP_DEMO = "stop demo"
    DISCARD_DEMO = "discard demo"
    ABORT = "abort"
    SEND_TO_ROBOT = "send to robot"


@dataclass(frozen=True)
class Job:
    """One job: its kind and, for :attr:`JobKind.ADVANCE`, the step it advances.

    ``str(job)`` is the name the operator sees (``advance calibration``, ``advance learning:M1``,
    ``stop demo``, ``send to robot``).
    """

    kind: JobKind
    step: Step | None = None

    @property
    def name(self) -> str:
        if self.kind is JobKind.ADVANCE and self.step is not None:
            return f"{self.kind.value} {self.step.id}"
        return self.kind.value

    def __str__(self) -> str:
        return self.name

    def advances(self, *kinds: StepKind) -> bool:
        """An :attr:`JobKind.ADVANCE` of a step of one of ``kinds``."""
        return self.kind is JobKind.ADVANCE and self.step is not None and self.step.kind in kinds

    @property
    def is_demo(self) -> bool:
        """About demonstrations: stopping or discarding one, or finishing a demonstrations step."""
        return self.kind in (JobKind.STOP_DEMO, JobKind.DISCARD_DEMO) or self.advances(StepKind.DEMOS)
