"""The shared-control condition M3 in the session: its log records, its plan, and a simulated session."""

import json

import numpy as np
import pytest

from study.data import session_log_path
from study.session import ParticipantRegistry, SessionRunner, StageProviders, TransitionError, read_session_log
from study.session.runner import SHARED_CONTROL_ACTIONS, EventKind


@pytest.fixture
def started(protocol, root):
    ParticipantRegistry(root, protocol).enrol(consent=True, synthetic=True, participant_id="sub-01")
    runner = SessionRunner(root, protocol, "sub-01", StageProviders(name="test"), rng=np.random.default_rng(0))
    return runner


def test_log_shared_control_appends_a_typed_record(started, root):
    runner = started
    with pytest.raises(TransitionError, match="has not started"):
        runner.log_shared_control("hold", at_s=1.0)
    assert not session_log_path(root, "sub-01").exists()  # nothing written before the session exists
    runner.start()
    seen = []
    runner.subscribe(seen.append)
    rec = runner.log_shared_control(
        "via_point", at_s=np.float64(5.25), t_s=7.0, point_mm=np.array([1.0, 2.0, 3.5]), sd_mm=1.0, source="console"
    )
    runner.log_shared_control("hold", at_s=6.0, phase_s=6.5)
    with pytest.raises(ValueError, match="unknown shared-control action 'jump'.*via_point, refused"):
        runner.log_shared_control("jump")
    records, faults = read_session_log(session_log_path(root, "sub-01"))
    assert faults == []
    shared = [r for r in records if r["event"] == "shared_control"]
    assert [r["action"] for r in shared] == ["via_point", "hold"]
    assert shared[0] == rec
    assert shared[0]["point_mm"] == [1.0, 2.0, 3.5] and shared[0]["at_s"] == 5.25
    assert shared[0]["condition"] == "M3" and shared[0]["step"] == "calibration" and shared[0]["state"] == "calibration"
    assert shared[1]["phase_s"] == 6.5
    # the line is plain JSON, and subscribers got the typed event
    line = session_log_path(root, "sub-01").read_text(encoding="utf-8").splitlines()[-1]
    assert json.loads(line)["action"] == "hold"
    assert [e.kind for e in seen] == [EventKind.SHARED_CONTROL, EventKind.SHARED_CONTROL]
    assert set(SHARED_CONTROL_ACTIONS) == {"via_point", "refused", "hold", "resume", "undo", "run_saved"}
