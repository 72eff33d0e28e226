"""Crash safety: a real child process running a session is killed with SIGKILL in the middle of a
demonstration; resume keeps every completed demo byte for byte and flags the cut one."""

import os
import signal
import subprocess
import sys
import time

import pytest

from study.data import read_demo, read_json, session_log_path
from study.session import ParticipantRegistry, SessionRunner, SessionState, read_session_log, run_headless
from study.sim.study import SimulatedStudy


def _rows(path):
    try:
        return path.read_bytes().count(b"\n") - 1
    except FileNotFoundError:
        return -1


@pytest.mark.timeout(90)
def test_kill_9_mid_demo_then_resume(tmp_path, make_protocol, root):
    protocol = make_protocol(tmp_path, repetitions=3)
    ParticipantRegistry(root, protocol).enrol(consent=True, synthetic=True, age=27, sex="f", handedness="right")
    m1 = root / "sub-01" / "M1"
    # the child: `study run` with the simulated rig paced at 10x real time (an M1 demo takes ~2 s)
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
            str(protocol.path),
            "--time-scale",
            "10",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while _rows(m1 / "demo-2.tsv") < 500:  # demo 1 done, demo 2 well under way
            assert child.poll() is None, "the session process ended before it could be killed"
            assert time.monotonic() < deadline, "the session never reached its second demonstration"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)

    demo1 = (m1 / "demo-1.tsv").read_bytes(), (m1 / "demo-1.json").read_bytes()
    cut_rows = read_demo(m1 / "demo-2.tsv").data.shape[0]
    assert read_json(m1 / "demo-1.json")["clean_stop"] is True
    assert read_json(m1 / "demo-2.json")["clean_stop"] is False  # cut mid-recording
    assert cut_rows >= 500

    sim = SimulatedStudy(protocol, seed=0)
    runner = SessionRunner(
        root, protocol, "sub-01", sim.providers(learn=False, reproduce=False)
    )  # demos are what matters here
    found = runner.resume()
    assert found["interrupted"] == ["sub-01/M1/demo-2.tsv"] and found["first_step"] == "demos:M1"
    assert runner.state is SessionState.READY and runner.status()["accepted"]["M1"] == 1
    assert run_headless(runner) is SessionState.COMPLETED

    # the completed demo is untouched, the cut one keeps its rows and is flagged, its repetition re-recorded
    assert ((m1 / "demo-1.tsv").read_bytes(), (m1 / "demo-1.json").read_bytes()) == demo1
    cut = read_demo(m1 / "demo-2.tsv")
    assert cut.data.shape[0] >= cut_rows and cut.meta["clean_stop"] is False and cut.meta["interrupted"] is True
    assert cut.meta["discarded"] is True  # repeated, so learning and analysis skip it
    assert cut.meta["stop_reason"].startswith("interrupted")
    assert [p.name for p in runner.accepted_demos("M1")] == ["demo-1.tsv", "demo-3.tsv", "demo-4.tsv"]
    assert [read_json(m1 / f"demo-{k}.json")["repetition"] for k in (1, 3, 4)] == [1, 2, 3]
    records, faults = read_session_log(session_log_path(root, "sub-01"))
    events = [r["event"] for r in records]
    assert events.count("session_started") == 1 and events.count("session_resumed") == 1
    assert events[-1] == "session_completed" and "demo_interrupted" in events
    assert [r["seq"] for r in records] == list(range(1, len(records) + 1))
