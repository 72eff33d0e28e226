"""The shared-control condition M3 in the session: its log records, its plan, and a simulated session."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from study.commands.demo import run_demo
from study.data import DemoWriter, read_json, session_log_path, tlx_path
from study.protocol import load_protocol, with_shared_control
from study.robot.runfile import read_run_table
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
            "repetition": request.repetition,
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
    # a run the console's Adjust mode saved in the folder (no repetition in its sidecar) is not one of the step's
    console_run = root / "sub-01" / "M3" / "run-9.tsv"
    console_run.write_text("t_s\tx_mm\n0.0\t1.0\n", encoding="utf-8")
    console_run.with_suffix(".json").write_text(json.dumps({"shared_control": _shared_object(9)}), encoding="utf-8")

    shared = FakeShared()
    again = _runner(root, m3_protocol, shared, sim)
    found = again.resume()
    assert found["first_step"] == "shared:M3"
    assert found["recovered"] == (["sub-01/M3/run-2.tsv"] if after_sidecar else [])
    assert run_headless(again) is SessionState.COMPLETED
    # the cut run keeps its number (never overwritten); the repetitions left get new numbers
    expected = [(3, 10)] if after_sidecar else [(2, 10), (3, 11)]
    assert [(r.repetition, r.run_number) for r in shared.requests] == expected
    assert (root / "sub-01" / "M3" / "run-1.json").read_bytes() == run1
    records, _ = read_session_log(session_log_path(root, "sub-01"))
    saved = [r for r in records if r["event"] == "shared_control" and r["action"] == "run_saved"]
    runs = [1, 2, 10] if after_sidecar else [1, 10, 11]
    assert [(r["run"], r["repetition"]) for r in saved] == list(zip(runs, [1, 2, 3], strict=True))
    if after_sidecar:
        assert saved[1]["recovered"] is True
        # its inputs were logged once, from its sidecar, on resume
        assert [r["action"] for r in records if r["event"] == "shared_control" and r["run"] == 2].count("hold") == 1
    assert again.shared_runs() == [root / "sub-01" / "M3" / f"run-{k}.tsv" for k in runs]
    assert (root / "sub-01" / "M3" / "tlx.json").exists()


# ---------------------------------------------------------------------------------- the simulated study
@pytest.mark.timeout(300)
def test_simulated_session_with_the_condition_end_to_end(tmp_path, make_protocol):
    # a lower correction threshold than the protocol's 1.5 mm, so that the operator surely corrects
    proto = with_shared_control(make_protocol(tmp_path, repetitions=2), correction_threshold_mm=0.5)
    root = run_demo(
        tmp_path / "out", 1, 3, proto, demo_source="model", providers=lambda s: s.providers(reproduce=False)
    )
    sub = root / "sub-01"
    records, faults = read_session_log(sub / "session.jsonl")
    assert not faults and records[-1]["event"] == "session_completed"
    started = records[0]
    assert started["steps"][-2:] == ["shared:M3", "tlx:M3"] and started["shared_control"]["id"] == "M3"
    runs = sorted((sub / "M3").glob("run-*.tsv"))
    assert [p.name for p in runs] == ["run-1.tsv", "run-2.tsv", "run-3.tsv"]
    shared_recs = [r for r in records if r["event"] == "shared_control"]
    n_vp = 0
    for k, path in enumerate(runs, start=1):
        table = read_run_table(path)
        side = table.sidecar
        assert table.problems == () and side is not None
        meta = table.table.meta
        assert meta["synthetic"] is True and meta["modality"] == "M3" and meta["learned_from"] == "M2"
        assert meta["participant_id"] == "sub-01" and meta["repetition"] == k
        sc = meta["shared_control"]
        assert sc["condition"] == "M3" and sc["gmr"] == "sub-01/M2/gmr.tsv"
        for col in ("phase_s", "rate", "learned_x_mm", "learned_mahalanobis"):
            assert col in table.table.columns
        vps = sc["via_points"]
        assert all(v["source"] == "simulated_operator" for v in vps)
        n_vp += len(vps)
        # the log holds each via-point of the run with its run time, and the run_saved
        logged = [r for r in shared_recs if r["run"] == k and r["action"] in ("via_point", "refused")]
        assert [(r["seq"], r["at_s"]) for r in logged] == [(v["seq"], v["added_at_s"]) for v in vps]
        saved = [r for r in shared_recs if r["run"] == k and r["action"] == "run_saved"]
        assert len(saved) == 1 and saved[0]["path"] == f"sub-01/M3/run-{k}.tsv"
        # the e_rcm of the run stays tiny
        e_rcm = table.table.data[:, table.table.columns.index("e_rcm_mm")]
        assert e_rcm.max() < 0.5
        # and every adapted run passed the PyBullet check of the reproductions (limits, collisions, wall)
        check = side.replay_check
        assert check is not None and check["ok"] is True and check["n_checked"] > 0
        assert check["joint_limit_violations"] == [] and check["velocity_limit_violations"] == []
    assert n_vp >= 1  # the simulated operator corrected something
    holds = [r for r in shared_recs if r["action"] in ("hold", "resume")]
    assert [r["action"] for r in holds] == ["hold", "resume"]  # one repetition holds once
    assert 0.8 < holds[1]["at_s"] - holds[0]["at_s"] < 1.2
    tlx = read_json(sub / "M3" / "tlx.json")
    assert tlx["modality"] == "M3" and tlx["synthetic"] is True


@pytest.mark.timeout(120)
def test_without_the_condition_nothing_m3_appears(tmp_path, make_protocol):
    proto = make_protocol(tmp_path, repetitions=1)
    root = run_demo(
        tmp_path / "out",
        1,
        3,
        proto,
        demo_source="model",
        providers=lambda s: s.providers(calibrate=False, learn=False, reproduce=False),
    )
    sub = root / "sub-01"
    assert not (sub / "M3").exists()
    text = (sub / "session.jsonl").read_text(encoding="utf-8")
    assert "M3" not in text
    records, _ = read_session_log(sub / "session.jsonl")
    assert records[0]["shared_control"] is None
    assert not any(r["event"] == "shared_control" for r in records)


def test_demo_command_has_the_option():
    from study.cli import build_parser

    assert build_parser().parse_args(["demo", "--shared-control"]).shared_control is True
    assert build_parser().parse_args(["demo"]).shared_control is False


@pytest.mark.timeout(300)
def test_kill_9_mid_condition_then_resume(tmp_path, make_protocol, root):
    """A real child process running `study run` with the condition is killed with SIGKILL during its second
    run; resume keeps the first run byte for byte and runs the repetitions left."""
    base = make_protocol(tmp_path, repetitions=2)
    text = base.path.read_text(encoding="utf-8")
    old = "\nenabled = false\n"
    assert old in text
    path = tmp_path / "m3.toml"
    path.write_text(text.replace(old, "\nenabled = true\n").replace("repetitions = 3 ", "repetitions = 2 "), "utf-8")
    protocol = load_protocol(path)
    assert protocol.shared_control is not None and protocol.shared_control.repetitions == 2
    ParticipantRegistry(root, protocol).enrol(consent=True, synthetic=True, participant_id="sub-01")
    m3 = root / "sub-01" / "M3"
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "study",
            "run",
            "sub-01",
            "--root",
            str(root),
            "--protocol",
            str(path),
            "--time-scale",
            "100",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 240
        while not (m3 / "run-1.json").exists():  # the first run is written, the second is being computed
            assert child.poll() is None, "the session process ended before it could be killed"
            assert time.monotonic() < deadline, "the session never reached its first shared-control run"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    run1 = (m3 / "run-1.tsv").read_bytes(), (m3 / "run-1.json").read_bytes()
    assert not (m3 / "run-2.json").exists()

    sim = SimulatedStudy(protocol, seed=0)
    runner = SessionRunner(root, protocol, "sub-01", sim.providers(), rng=np.random.default_rng(0))
    found = runner.resume()
    assert found["first_step"] == "shared:M3"
    # run 1 counts whether the kill came before or after its run_saved was logged
    assert runner.shared_runs() == [m3 / "run-1.tsv"]
    assert run_headless(runner) is SessionState.COMPLETED
    assert ((m3 / "run-1.tsv").read_bytes(), (m3 / "run-1.json").read_bytes()) == run1
    assert sorted(p.name for p in m3.glob("run-*.tsv")) == ["run-1.tsv", "run-2.tsv"]
    records, faults = read_session_log(session_log_path(root, "sub-01"))
    saved = [r for r in records if r["event"] == "shared_control" and r["action"] == "run_saved"]
    assert [(r["run"], r["repetition"]) for r in saved] == [(1, 1), (2, 2)]
    assert read_json(m3 / "run-2.json")["repetition"] == 2
    assert (m3 / "tlx.json").exists() and records[-1]["event"] == "session_completed"
