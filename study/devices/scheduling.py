"""Real-time scheduling for the device loops that must answer within a cycle (FRI, tracker capture)."""

from __future__ import annotations

import logging
import os

__all__ = ["fifo_scheduling"]

log = logging.getLogger(__name__)


def fifo_scheduling(enabled: bool = True, priority: int = 20) -> bool:
    """Run the calling thread under ``SCHED_FIFO`` (as FRI remote PCs do), or back under ``SCHED_OTHER``.

    A device loop sleeps in ``select`` or ``recv`` almost all the time, so a real-time priority
    costs the machine little and keeps the answer inside the cycle when other programs load the CPU.
    Threads started afterwards inherit the policy.  Returns False (and logs why) where the OS does
    not allow it.
    """
    if not hasattr(os, "sched_setscheduler"):
        log.warning("real-time scheduling is not available on this OS; device loops may be late under load")
        return False
    try:
        if enabled:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, ValueError) as exc:
        log.warning(
            "cannot change the scheduling policy (%s); grant "
            "CAP_SYS_NICE or an rtprio limit for real-time device loops",
            exc,
        )
        return False
    return True
