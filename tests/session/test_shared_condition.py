"""The shared-control condition M3 in the session: its log records, its plan, and a simulated session."""

import json

import numpy as np
import pytest

from study.data import DemoWriter, read_json, session_log_path, tlx_path
from study.protocol import with_shared_control
from study.session import (
    ParticipantRegistry,
    SessionRunner,
    SessionState,
    StageProviders,
    TransitionError,
    read_session_log,
    run_headless,
)
from study.session.providers import SharedRunResult
from study.session.runner import SHARED_CONTROL_ACTIONS, EventKind
from study.sim.study import SimulatedStudy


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


# ---------------------------------------------------------------------------------- the step in the runner
class _Crash(BaseException):
    """Stands for a kill: not an Exception, so the runner does not catch it (its log is fsynced)."""


def _quick_recorder(request):
    meta = {**request.sidecar, "source_device": "test", "rate_hz": 100.0, "frame": "base", "calibration": "none"}
    with DemoWriter(request.path, ("t_s", "x_mm", "y_mm", "z_mm"), meta) as w:
        for i in range(5):
            w.write_row((0.01 * i, float(i), 0.0, 0.0))
    return {}


def _fake_learn(request):
    (request.out_dir / "gmr.tsv").write_text("t_s\tx_mm\n0\t0\n", encoding="utf-8")
    return {"gmr": "gmr.tsv"}


def _shared_object(k):
    """The sidecar's shared_control object of run k: one accepted via-point, one refused, a hold and an undo."""
    return {
        "condition": "M3",
        "via_points": [
            {
                "seq": 1,
                "added_at_s": 2.0 + k,
                "t_s": 4.0,
                "point_mm": [1.0, 2.0, float(k)],
                "sd_mm": 1.0,
                "source": "simulated_operator",
                "accepted": True,
                "reason": None,
                "undone_at_s": 6.5,
            },
            {
                "seq": 2,
                "added_at_s": 3.0,
                "t_s": 9.0,
                "point_mm": [0.0, 0.0, 900.0],
                "sd_mm": 1.0,
                "source": "simulated_operator",
                "accepted": False,
                "reason": "out of reach",
                "undone_at_s": None,
            },
        ],
        "holds": [
            {"at_s": 5.0, "action": "hold", "phase_s": 4.6, "source": "simulated_operator"},
            {"at_s": 6.0, "action": "resume", "phase_s": 4.6, "source": "simulated_operator"},
        ],
        "n_accepted": 1,
        "n_refused": 1,
    }


class FakeShared:
    """A shared_control provider writing a tiny run file and sidecar; ``crash_at`` (run number) kills it."""

    def __init__(self, crash_at=None, crash_after_sidecar=False):
        self.requests = []
        self.crash_at = crash_at
        self.crash_after_sidecar = crash_after_sidecar

    def __call__(self, request):
        self.requests.append(request)
        request.out_dir.mkdir(parents=True, exist_ok=True)
        request.run_path.write_text("t_s\tx_mm\n0.0\t1.0\n", encoding="utf-8")
        if request.run_number == self.crash_at and not self.crash_after_sidecar:
            raise _Crash  # cut before the sidecar
        obj = _shared_object(request.run_number)
        sidecar = {
            "kind": "reproduction",
            "modality": request.condition.id,
            "learned_from": "M2",
            "shared_control": obj,
        }
        request.run_path.with_suffix(".json").write_text(json.dumps(sidecar), encoding="utf-8")
        if request.run_number == self.crash_at:
            raise _Crash  # cut after the sidecar, before the runner logged it
        return SharedRunResult(path=request.run_path, shared_control=obj, summary={"e_tra_mm_mean": 0.5})


def _runner(root, protocol, shared, sim):
    providers = StageProviders(
        record_demo=_quick_recorder, answer_tlx=sim.answer_tlx, learn=_fake_learn, shared_control=shared, name="test"
    )
    return SessionRunner(root, protocol, "sub-01", providers, rng=np.random.default_rng(0))


@pytest.fixture
def m3_protocol(make_protocol, tmp_path):
    return with_shared_control(make_protocol(tmp_path, repetitions=1))


def _enrol(root, protocol):
    ParticipantRegistry(root, protocol).enrol(consent=True, synthetic=True, participant_id="sub-01")


def test_plan_has_the_condition_only_when_enabled(protocol, m3_protocol, root):
    _enrol(root, m3_protocol)
    sim = SimulatedStudy(m3_protocol, seed=1)
    with_m3 = [s.id for s in _runner(root, m3_protocol, None, sim).steps]
    plain = [s.id for s in SessionRunner(root, protocol, "sub-01", StageProviders()).steps]
    assert with_m3 == plain + ["shared:M3", "tlx:M3"]
    assert not any("M3" in s for s in plain)
    no_tlx = with_shared_control(protocol, tlx=False)
    assert [s.id for s in SessionRunner(root, no_tlx, "sub-01", StageProviders()).steps] == plain + ["shared:M3"]


def test_shared_step_runs_every_repetition_logs_the_inputs_and_the_tlx(m3_protocol, root):
    _enrol(root, m3_protocol)
    shared = FakeShared()
    runner = _runner(root, m3_protocol, shared, SimulatedStudy(m3_protocol, seed=1))
    runner.start()
    assert run_headless(runner) is SessionState.COMPLETED
    assert [(r.repetition, r.run_number) for r in shared.requests] == [(1, 1), (2, 2), (3, 3)]
    req = shared.requests[0]
    assert req.gmr_path == root / "sub-01" / "M2" / "gmr.tsv" and req.out_dir == root / "sub-01" / "M3"
    assert req.condition.learned_from == "M2" and req.condition.via_point_sd_mm == 1.0
    assert runner.shared_runs() == [root / "sub-01" / "M3" / f"run-{k}.tsv" for k in (1, 2, 3)]

    records, _ = read_session_log(session_log_path(root, "sub-01"))
    shared_recs = [r for r in records if r["event"] == "shared_control"]
    run1 = [(r["action"], r["at_s"]) for r in shared_recs if r["run"] == 1 and r["action"] != "run_saved"]
    # in run-time order: via-point at 3.0 (2 + k), refused at 3.0, hold 5.0, resume 6.0, undo 6.5
    assert run1 == [("via_point", 3.0), ("refused", 3.0), ("hold", 5.0), ("resume", 6.0), ("undo", 6.5)]
    refused = next(r for r in shared_recs if r["action"] == "refused")
    assert refused["reason"] == "out of reach" and refused["step"] == "shared:M3"
    saved = [r for r in shared_recs if r["action"] == "run_saved"]
    assert [(r["run"], r["repetition"], r["path"]) for r in saved] == [
        (k, k, f"sub-01/M3/run-{k}.tsv") for k in (1, 2, 3)
    ]
    assert saved[0]["n_accepted"] == 1 and saved[0]["n_refused"] == 1 and saved[0]["summary"]["e_tra_mm_mean"] == 0.5
    tlx = read_json(tlx_path(root, "sub-01", "M3"))
    assert tlx["modality"] == "M3" and 0 <= tlx["weighted"] <= 100
    done = {r["step"] for r in records if r["event"] == "step_completed"}
    assert {"shared:M3", "tlx:M3"} <= done


def test_shared_step_is_skipped_without_a_provider(m3_protocol, root):
    _enrol(root, m3_protocol)
    runner = _runner(root, m3_protocol, None, SimulatedStudy(m3_protocol, seed=1))
    runner.start()
    assert run_headless(runner) is SessionState.COMPLETED
    records, _ = read_session_log(session_log_path(root, "sub-01"))
    skipped = [r for r in records if r["event"] == "step_skipped" and r["step"] == "shared:M3"]
    assert skipped[0]["reason"] == "no shared-control provider in this setup"
    assert not (root / "sub-01" / "M3").exists() or not list((root / "sub-01" / "M3").glob("run-*.tsv"))


@pytest.mark.parametrize("after_sidecar", [False, True])
def test_kill_mid_condition_then_resume(m3_protocol, root, after_sidecar):
    _enrol(root, m3_protocol)
    sim = SimulatedStudy(m3_protocol, seed=1)
    runner = _runner(root, m3_protocol, FakeShared(crash_at=2, crash_after_sidecar=after_sidecar), sim)
    runner.start()
    with pytest.raises(_Crash):
        run_headless(runner)
    run1 = (root / "sub-01" / "M3" / "run-1.json").read_bytes()

    shared = FakeShared()
    again = _runner(root, m3_protocol, shared, sim)
    found = again.resume()
    assert found["first_step"] == "shared:M3"
    assert found["recovered"] == (["sub-01/M3/run-2.tsv"] if after_sidecar else [])
    assert run_headless(again) is SessionState.COMPLETED
    # the cut run keeps its number (never overwritten); the repetitions left get new numbers
    expected = [(3, 3)] if after_sidecar else [(2, 3), (3, 4)]
    assert [(r.repetition, r.run_number) for r in shared.requests] == expected
    assert (root / "sub-01" / "M3" / "run-1.json").read_bytes() == run1
    records, _ = read_session_log(session_log_path(root, "sub-01"))
    saved = [r for r in records if r["event"] == "shared_control" and r["action"] == "run_saved"]
    runs = [1, 2, 3] if after_sidecar else [1, 3, 4]
    assert [(r["run"], r["repetition"]) for r in saved] == list(zip(runs, [1, 2, 3], strict=True))
    if after_sidecar:
        assert saved[1]["recovered"] is True
        # its inputs were logged once, from its sidecar, on resume
        assert [r["action"] for r in records if r["event"] == "shared_control" and r["run"] == 2].count("hold") == 1
    assert again.shared_runs() == [root / "sub-01" / "M3" / f"run-{k}.tsv" for k in runs]
    assert (root / "sub-01" / "M3" / "tlx.json").exists()
