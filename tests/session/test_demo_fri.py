"""`study demo`'s M1 demonstrations over the real FRI wire: the virtual KRC in lock-step, one KRL
session per demo, each row checked against forward kinematics of the joints it recorded."""

import threading

import numpy as np
import pytest

from study.cli import build_parser
from study.commands.demo import run_demo
from study.data import read_demo, read_json
from study.geometry import quaternion_from_matrix
from study.protocol import default_protocol_path, load_protocol
from study.robot.kinematics import LWR4
from study.session.participants import ParticipantRegistry
from study.session.providers import DemoRequest
from study.sim.krc.process import KrcServer, simulated_robot_demo
from study.sim.participant import ParticipantTraits
from study.sim.study import SimulatedStudy

JOINTS = [f"q{i}_rad" for i in range(1, 8)]


def _short_protocol(folder, repetitions=1):
    """The paper's protocol with one repetition per modality and the first third of the contour."""
    text = (
        default_protocol_path().read_text(encoding="utf-8").replace("repetitions = 6", f"repetitions = {repetitions}")
    )
    text = text.replace('"roms/', f'"{default_protocol_path().parent.as_posix()}/roms/')  # the copy lives elsewhere
    start = text.index("points_mm = [")
    end = text.index("\n]\n", start) + 2
    short = (
        "points_mm = [[-334.3, 544.8, 103.0], [-349.2, 545.0, 102.1], [-357.6, 534.7, 102.1], [-356.5, 523.5, 102.8]]"
    )
    path = folder / "short.toml"
    path.write_text(text[:start] + short + text[end:], encoding="utf-8")
    return load_protocol(path)


def _m1_request(root, proto, participant, k=1, stop=None):
    """The session's request for M1 demonstration ``k`` of ``participant`` (no calibration: M1 needs none)."""
    return DemoRequest(
        data_root=root,
        participant=participant,
        protocol=proto,
        modality=proto.modality("M1"),
        repetition=1,
        demo_number=k,
        path=root / participant.participant_id / "M1" / f"demo-{k}.tsv",
        stop_event=stop or threading.Event(),
        calibration_path=root / "none.json",
        sidecar={"participant_id": participant.participant_id, "modality": "M1", "repetition": 1},
    )


def _check_rows_are_forward_kinematics(table, tool_length_m):
    model = LWR4(tool_length_m)
    q = table.data[:, [table.columns.index(c) for c in JOINTS]]
    tips = np.array([model.tool_tip(qi) for qi in q]) * 1000.0
    # 6 decimals of rad in the file: up to ~1 um of tip position
    np.testing.assert_allclose(table.points_mm, tips, atol=5e-3)
    quat = table.data[:, [table.columns.index(c) for c in ("qw", "qx", "qy", "qz")]]
    ref = quaternion_from_matrix(np.array([model.flange_pose(qi)[:3, :3] for qi in q]))
    np.testing.assert_allclose(quat, ref, atol=1e-5)


@pytest.mark.timeout(120)
def test_demo_records_m1_over_fri_in_lockstep(tmp_path):
    proto = _short_protocol(tmp_path)
    root = run_demo(
        tmp_path / "out", 1, 7, proto, fri_cycle_ms=4.0, providers=lambda s: s.providers(learn=False, reproduce=False)
    )
    demos = sorted((root / "sub-01" / "M1").glob("demo-*.tsv"))
    assert len(demos) == 1
    table = read_demo(demos[0])
    meta = table.meta
    assert meta["clean_stop"] is True and meta["stop_reason"] == "stopped: the participant finished"
    assert (
        "FRI 1.x" in meta["source_device"]
        and "lock-step" in meta["source_device"]
        and "4 ms cycle" in meta["source_device"]
    )
    assert meta["rate_hz"] == pytest.approx(250.0) and meta["simulation"]["fri_cycle_ms"] == 4.0
    assert meta["simulation"]["protocol_fri_cycle_ms"] == proto.robot.fri_cycle_ms
    assert meta["synthetic"] is True and meta["participant_id"] == "sub-01" and meta["repetition"] == 1
    # t_s is the KRC's clock: one cycle per row (float32 time stamps on the wire)
    np.testing.assert_allclose(np.diff(table.t_s), 0.004, atol=2e-6)
    frames = table.data[:, table.columns.index("frame")]
    assert np.all(np.diff(frames) == 1)  # lock-step: no cycle lost
    assert table.t_s[-1] > 2.0 and meta["n_rows"] == len(table.t_s)
    _check_rows_are_forward_kinematics(table, proto.tool.shaft_length_mm / 1000.0)
    # the hand guided the tip along the short contour: it ends near the contour's last point
    assert np.linalg.norm(table.points_mm[-1] - proto.contour.points_mm[-1]) < 5.0
    # M2 is unchanged: the tracker path
    m2 = read_json(root / "sub-01" / "M2" / "demo-1.json")
    assert "FRI" not in m2["source_device"] and m2["clean_stop"] is True


@pytest.mark.timeout(60)
def test_model_demo_source_skips_the_device_protocol(tmp_path):
    proto = _short_protocol(tmp_path)
    root = run_demo(
        tmp_path / "out",
        1,
        7,
        proto,
        demo_source="model",
        providers=lambda s: s.providers(learn=False, reproduce=False),
    )
    meta = read_json(root / "sub-01" / "M1" / "demo-1.json")
    assert "no FRI link" in meta["source_device"] and meta["rate_hz"] == 1000.0 / proto.robot.fri_cycle_ms
    with pytest.raises(ValueError, match="demo_source: expected one of devices, model"):
        SimulatedStudy(proto, demo_source="bench")
    with pytest.raises(ValueError, match="1-10 ms"):
        SimulatedStudy(proto, fri_cycle_ms=0.5)


def test_demo_cli_flags():
    args = build_parser().parse_args(
        ["demo", "--demo-source", "model", "--fri-cycle-ms", "2.5", "--device-clock", "wall"]
    )
    assert (args.demo_source, args.fri_cycle_ms, args.device_clock) == ("model", 2.5, "wall")
    assert build_parser().parse_args(["demo"]).demo_source == "devices"
    assert build_parser().parse_args(["demo"]).device_clock == "lockstep"
    for bad in (["--fri-cycle-ms", "0.5"], ["--fri-cycle-ms", "fast"], ["--rig", "bench"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["demo", *bad])


@pytest.mark.timeout(60)
def test_one_server_serves_sessions_each_with_its_own_handshake(tmp_path):
    traits = ParticipantTraits()
    with KrcServer(cycle_ms=5.0) as server:
        reports = []
        for k in (1, 2):
            summary, report = simulated_robot_demo(
                tmp_path / f"demo-{k}.tsv",
                traits,
                seed=k,
                repetition=k,
                contour_fraction=0.1,
                fifo=False,
                server=server,
            )
            assert summary.clean_stop, summary.stop_reason
            reports.append(report)
        assert server.running and server.n_sessions == 2
    assert not server.running
    for report in reports:
        # every session: friOpen in MON, friStart into joint impedance, friStop, friClose
        assert [(t["from"], t["to"]) for t in report["transitions"]] == [("MON", "CMD"), ("CMD", "MON")]
        assert "JNT_IMP" in report["transitions"][0]["reason"] and report["closed"] and report["answer_rate"] == 1.0
    a, b = (read_demo(tmp_path / f"demo-{k}.tsv") for k in (1, 2))
    assert not np.allclose(a.points_mm[:50], b.points_mm[:50])  # different seeds, different people's motion


@pytest.mark.timeout(60)
def test_stop_event_ends_the_fri_recording_cleanly(tmp_path):
    proto = _short_protocol(tmp_path)
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, proto).enrol(consent=True, synthetic=True)
    stop = threading.Event()
    with SimulatedStudy(proto, seed=2, fri_cycle_ms=5.0) as sim:
        request = _m1_request(root, proto, p, stop=stop)
        stop.set()  # the operator stops before the first CMD cycle
        notes = sim.record_demo(request)
        table = read_demo(request.path)
        assert table.meta["clean_stop"] is True and table.meta["stop_reason"] == "stopped by the operator"
        assert notes["stopped_early"] is True and len(table.t_s) == 0
        # the KRC was taken back out of command mode and closed: the next session starts from MON;
        # this time the operator stops mid-demonstration
        stop2 = threading.Event()
        request2 = DemoRequest(
            **{**request.__dict__, "demo_number": 2, "path": request.path.with_name("demo-2.tsv"), "stop_event": stop2}
        )
        worker = threading.Thread(target=sim.record_demo, args=(request2,))
        worker.start()
        import time

        deadline = time.monotonic() + 120  # a bound for a recording that never starts
        while not (request2.path.exists() and request2.path.read_bytes().count(b"\n") > 200):
            assert time.monotonic() < deadline, "the recording never got going"
            time.sleep(0.01)
        stop2.set()
        worker.join(20)
        assert not worker.is_alive()
        stopped = read_demo(request2.path)
        assert stopped.meta["clean_stop"] is True and stopped.meta["stop_reason"] == "stopped by the operator"
        # it ends promptly after the stop (lock-step runs ahead only while the set is noticed), long before the end dot
        assert 200 <= len(stopped.t_s) < 1000
        _check_rows_are_forward_kinematics(stopped, proto.tool.shaft_length_mm / 1000.0)
    assert sim._krc is None  # close() stopped the study's KRC server


@pytest.mark.timeout(60)
def test_a_krc_that_dies_mid_demo_leaves_a_cut_recording_and_the_next_demo_a_fresh_krc(tmp_path):
    import os
    import signal
    import time

    proto = _short_protocol(tmp_path)
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, proto).enrol(consent=True, synthetic=True)

    with SimulatedStudy(proto, seed=3, fri_cycle_ms=1.0) as sim:
        first = _m1_request(root, proto, p, 1)
        outcome = {}
        worker = threading.Thread(target=lambda: outcome.setdefault("result", _record_or_error(sim, first)))
        worker.start()
        deadline = time.monotonic() + 120  # a bound for a recording that never starts
        while not (first.path.exists() and first.path.read_bytes().count(b"\n") > 300):
            assert time.monotonic() < deadline, "the recording never got going"
            time.sleep(0.01)
        server = sim._krc
        os.kill(server.proc.pid, signal.SIGKILL)  # the KRC dies mid-demonstration
        worker.join(30)
        assert not worker.is_alive()
        # the provider raises (no session report came), so the runner flags the demo and records it again
        assert "virtual KRC server ended without a report" in str(outcome["result"])
        cut = read_demo(first.path)
        assert cut.meta["clean_stop"] is False and cut.meta["stop_reason"].startswith("device lost")
        assert len(cut.t_s) >= 300 and np.all(
            np.diff(cut.data[:, cut.columns.index("frame")]) == 1
        )  # the rows before the cut kept
        _check_rows_are_forward_kinematics(cut, proto.tool.shaft_length_mm / 1000.0)
        second = _m1_request(root, proto, p, 2)
        sim.record_demo(second)  # a fresh KRC server for the next demonstration
        assert sim._krc is not server and read_demo(second.path).meta["clean_stop"] is True


def _record_or_error(sim, request):
    try:
        return sim.record_demo(request)
    except Exception as exc:  # the runner flags a demo whose provider raised
        return exc


@pytest.mark.timeout(120)
def test_devices_started_ahead_serve_the_study_and_stop_with_it(tmp_path):
    proto = _short_protocol(tmp_path)
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, proto).enrol(consent=True, synthetic=True)
    request = _m1_request(root, proto, p)
    with SimulatedStudy(proto, seed=3) as sim:
        sim.start_devices()
        krc = sim._krc
        assert krc is not None and krc.running and krc.n_sessions == 0  # before any demonstration asked
        for t in [t for t in threading.enumerate() if t.name == "tracker-simulator-start"]:
            t.join(60)  # a bound for a slow start on a loaded machine
        tracker = sim._m2
        assert tracker is not None and tracker.sim is not None and tracker.sim.alive()
        krc_process, tracker_process = krc.proc, tracker.sim.process
        sim.record_demo(request)
        assert sim._krc is krc and krc.n_sessions == 1  # the first demonstration used the KRC started ahead
        assert sim._m2_session() is tracker  # and the M2 demonstrations will use this one
    # the study's end stops both processes
    assert krc_process.poll() is not None and tracker_process.poll() is not None
    assert sim._krc is None and sim._m2 is None
    assert read_demo(request.path).meta["clean_stop"] is True


@pytest.mark.timeout(60)
def test_a_tracker_simulator_that_cannot_start_ahead_is_reported_by_the_first_m2_demo(tmp_path, caplog):
    from dataclasses import replace

    proto = _short_protocol(tmp_path)
    proto = replace(proto, tracker=replace(proto.tracker, type="optotrak"))  # no CAPI model of this tracker
    with SimulatedStudy(proto, seed=3) as sim, caplog.at_level("INFO", logger="study.sim.study"):
        sim.start_devices()
        with pytest.raises(ValueError, match="protocol tracker type 'optotrak': the CAPI simulator knows"):
            sim._m2_session()  # what the first M2 demonstration calls: the error is its own, not lost
        for t in [t for t in threading.enumerate() if t.name == "tracker-simulator-start"]:
            t.join(10)
        assert sim._m2 is None
    assert any("did not start ahead of the first M2 demonstration" in r.getMessage() for r in caplog.records)


@pytest.mark.timeout(180)
def test_study_demo_writes_the_report_its_workers_started_ahead_as_one_process_would(tmp_path, capsys):
    from analysis.report import build_report
    from analysis.workers import Workers
    from study.cli import main as study_main

    proto = _short_protocol(tmp_path, repetitions=2)  # (learning needs two demonstrations)
    out = tmp_path / "study"
    argv = ["demo", "--participants", "1", "--seed", "5", "--out", str(out), "--protocol", str(proto.path)]
    assert study_main(argv) == 0
    assert "study report written to" in capsys.readouterr().out
    with Workers(1) as here:  # the same report, every part of it made in this process
        build_report(out / "participants", tmp_path / "here", workers=here)
    tables = sorted(p.name for p in (tmp_path / "here").glob("*.csv"))
    assert "metrics.csv" in tables and "stats.csv" in tables
    for name in tables + sorted(p.name for p in (tmp_path / "here").glob("*.png")):
        assert (out / "report" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name
