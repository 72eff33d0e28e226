"""Drive a session to its end without an operator, with its providers (``study demo``, ``study run``).

The autopilot plays the operator: it starts each demonstration and waits for the provider to end
it (a simulated person stops at the end dot), reviews it (an optional ``review`` callable may
discard it with a reason, and the repetition is then recorded again), and advances through
calibration, questionnaires, learning and reproduction.  A step that keeps failing aborts the
session with the reason, keeping everything recorded so far.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

from study.data import read_json, sidecar_path
from study.errors import DataFormatError
from study.session.errors import SessionError
from study.session.providers import DemoRequest
from study.session.runner import SessionRunner, SessionState

__all__ = ["run_headless"]

log = logging.getLogger(__name__)

Review = Callable[[DemoRequest, Mapping[str, Any]], "str | None"]


def run_headless(
    runner: SessionRunner, *, review: Review | None = None, max_failures: int = 3, demo_timeout_s: float | None = 600.0
) -> SessionState:
    """Run ``runner`` (already started or resumed) until it is COMPLETED or ABORTED.

    Parameters
    ----------
    runner : SessionRunner
        In any state but NOT_STARTED.
    review : callable, optional
        ``review(request, sidecar) -> reason or None``; a reason discards the demo just recorded.
    max_failures : int
        Consecutive failures within one step (a demo that fails or is discarded, a rejected
        calibration, a provider error) after which the session is aborted.
    demo_timeout_s : float, optional
        Longest a demonstration may take before the autopilot stops it.

    Returns
    -------
    SessionState
        COMPLETED or ABORTED.
    """
    if runner.state is SessionState.NOT_STARTED:
        raise SessionError("run_headless needs a started or resumed session (call start() or resume() first)")
    failures = 0
    last_step = None
    while runner.state not in (SessionState.COMPLETED, SessionState.ABORTED):
        step = runner.step
        if step != last_step:
            failures, last_step = 0, step
        if failures >= max_failures:
            runner.abort(f"{step.id if step else 'session'} failed {failures} times in a row (see the session log)")
            break
        state = runner.state
        if state is SessionState.PAUSED:
            runner.unpause()
        elif state is SessionState.READY:
            status = runner.status()
            modality = step.modality if step else None
            if modality and status["accepted"][modality] < status["repetitions"][modality]:
                before = status["accepted"][modality]
                request = runner.start_demo()
                if not runner.wait_demo(demo_timeout_s):
                    runner.stop_demo()
                if runner.status()["accepted"][modality] <= before:
                    failures += 1
                    continue
                if review is not None:
                    try:
                        meta = read_json(sidecar_path(request.path))
                    except DataFormatError:
                        meta = {}
                    reason = review(request, meta)
                    if reason:
                        runner.discard_demo(reason)
                        failures += 1
                        continue
                failures = 0
            else:
                runner.advance()
        elif state is SessionState.RECORDING:
            runner.wait_demo(demo_timeout_s)
        else:
            before_steps = runner.status()["steps"]
            try:
                runner.advance()
            except SessionError as exc:
                log.warning("%s", exc)
                failures += 1
                continue
            if runner.status()["steps"] == before_steps and runner.state is state:
                failures += 1  # e.g. a rejected calibration: repeat it
    return runner.state
