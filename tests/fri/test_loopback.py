"""End to end over UDP on 127.0.0.1: the virtual KRC process and the remote client.

MON -> CMD (gravity compensation) -> MON while a scripted participant guides the arm, then a replay
of the recorded joints in joint position control, then friClose.  Then each link fault: packet
loss, reordering, late answers and a KRC that stops sending.  Then datagrams from other senders.

The KRC runs on its lock-step clock: each cycle waits for the remote's answer (up to the KRC's
``lockstep_wait_s``: 0.25 s of wall time with injected faults, else 5 s), so a busy machine slows
the tests down but does not change what they check.  Real-time figures (answer rate, latency) are the benchmark's
(benchmarks/bench_fri.py).  Time-outs here are generous bounds for a failure, never a measurement.
"""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from study.data import read_demo
from study.devices.fri import (
    FriControl,
    FriQuality,
    FriRemote,
    FriState,
    FriTimeoutError,
    MsrData,
    native,
    pack_msr,
    rcm_error_function,
    stream_joint_trajectory,
)
from study.protocol import load_protocol
from study.recording.robot import ROBOT_DEMO_COLUMNS, record_robot_demo
from study.robot.kinematics import LWR4
from study.sim.krc import FaultConfig, KrcProcess
from study.sim.krc.options import build_script
from study.sim.participant import ParticipantTraits

pytestmark = pytest.mark.timeout(120)

CYCLE_MS = 4.0  # the KRC's simulated cycle
TRAITS = ParticipantTraits(speed_factor=3.0)
FRACTION = 0.06
# failure bounds, not measurements: a KRC process that starts slowly on a loaded machine is still waited for
PATIENT = {"connect_timeout_s": 60.0, "handshake_timeout_s": 60.0, "packet_timeout_s": 5.0}
LATE_S = 0.3  # "late" on the lock-step clock: after the KRC stopped waiting (0.25 s with injected faults)


@pytest.fixture(scope="module")
def proto():
    return load_protocol()


def _joints(tab):
    return tab.data[:, [tab.columns.index(f"q{i}_rad") for i in range(1, 8)]]


def _sent_joints_by_seq(packet_log):
    return {int(r[0]): r[5:12] for r in packet_log if r[2] == 1}


def _check_rows_match_krc(tab, packet_log):
    frames = tab.column("frame").astype(int)
    assert np.all(np.diff(frames) > 0), "frames must increase strictly (no stale or duplicated rows)"
    sent = _sent_joints_by_seq(packet_log)
    q = _joints(tab)
    ref = np.array([sent[f] for f in frames])  # every recorded frame is a packet the KRC really sent
    np.testing.assert_allclose(q, ref, atol=2e-6)  # float32 on the wire, 6 decimals in the file
    return frames


def test_guided_demo_and_replay_through_mon_cmd_mon(tmp_path, proto):
    model = LWR4(proto.tool.shaft_length_mm / 1000)
    e_rcm = rcm_error_function(proto.rcm.point_mm, model.tool_length_m)
    with FriRemote(0) as remote:
        with KrcProcess(
            remote.port,
            cycle_ms=CYCLE_MS,
            traits=TRAITS,
            seed=5,
            contour_fraction=FRACTION,
            log_packets=True,
            max_seconds=40,
            lockstep=True,
        ) as krc:
            summary = record_robot_demo(
                tmp_path / "demo-1.tsv",
                seconds=30,
                until_finished=True,
                synthetic=True,
                remote=remote,
                **PATIENT,
            )
            assert summary.clean_stop, summary.stop_reason
            tab = read_demo(summary.path, strict=True)
            q = _joints(tab)
            replay = stream_joint_trajectory(
                q[::2],
                2 * CYCLE_MS / 1000,
                rcm_error_mm=e_rcm,
                max_rcm_error_mm=proto.rcm.max_error_mm,
                close_krc=True,
                remote=remote,
                **PATIENT,
            )
            report = krc.wait(30)
    # the demo file: layout, sidecar, and values that match the KRC's own log
    assert tab.columns == ROBOT_DEMO_COLUMNS and tab.meta["clean_stop"] and tab.meta["synthetic"]
    assert tab.meta["stop_reason"] == "stopped: the participant finished"
    assert tab.meta["fri"]["n_missing"] == summary.n_missing
    assert summary.n_rows == len(tab.data) > 100
    _check_rows_match_krc(tab, krc.packet_log)
    # tip = FK of the recorded joints with the protocol's tool (eq. 12), computed independently here
    tips = np.array([model.tool_tip(qi) for qi in q]) * 1000
    np.testing.assert_allclose(tab.points_mm, tips, atol=5e-3)
    # the arm went where the participant's hand wanted, through the port
    script = build_script(proto, TRAITS, seed=5, contour_fraction=FRACTION)
    assert np.linalg.norm(tab.points_mm[-1] - script.motion.tip_mm[-1]) < 1.0
    assert np.linalg.norm(tab.points_mm[0] - script.motion.tip_mm[0]) < 0.1
    assert summary.length_mm > 5.0
    assert max(e_rcm(qi) for qi in q[::10]) < 1.0
    # time stamps: the KRC's clock, one cycle apart, every cycle recorded
    np.testing.assert_allclose(np.diff(tab.column("device_time_s")), CYCLE_MS / 1000, atol=2e-6)
    # the replay: every commanded sample was reached one KRC cycle later, exactly (joint position control) --
    # except in a cycle whose answer the KRC itself counted as missed (it then holds the arm)
    assert replay.completed, replay.stop_reason
    assert replay.n_commanded > len(q) // 2
    np.testing.assert_allclose(np.diff(replay.t_s), CYCLE_MS / 1000, atol=2e-6)  # one log entry per KRC cycle
    reached = np.all(np.abs(replay.q_measured_rad[1:] - replay.q_commanded_rad[:-1]) <= 1e-6, axis=1)
    held = np.all(np.abs(replay.q_measured_rad[1:] - replay.q_measured_rad[:-1]) <= 1e-6, axis=1)
    assert np.all(reached | held)
    assert np.sum(~reached) <= report["miss_counter"]  # usually both 0 on the lock-step clock
    assert reached.sum() > 0.9 * len(reached)
    np.testing.assert_allclose(replay.q_commanded_rad[-1], q[::2][-1], atol=1e-7)
    assert replay.max_rcm_error_mm < 1.0
    # the KRC: MON -> CMD (JNT_IMP) -> MON -> CMD (POSITION) -> MON -> friClose
    steps = [(t["from"], t["to"], t["reason"].split(" ")[0]) for t in report["transitions"]]
    assert steps == [
        ("MON", "CMD", "friStart"),
        ("CMD", "MON", "friStop"),
        ("MON", "CMD", "friStart"),
        ("CMD", "MON", "friStop"),
    ]
    assert "JNT_IMP" in report["transitions"][0]["reason"] and "POSITION" in report["transitions"][2]["reason"]
    assert report["closed"] and report["n_cmd_bad"] == 0 and report["n_cmd_for_reordered"] == 0
    assert report["n_cmd_applied"] <= report["n_cmd_in_time"]


def _faulty_record(tmp_path, faults, seconds=20.0, packet_timeout_s=5.0):
    with FriRemote(0) as remote:
        with KrcProcess(
            remote.port,
            cycle_ms=CYCLE_MS,
            traits=TRAITS,
            seed=6,
            contour_fraction=0.15,
            faults=faults,
            log_packets=True,
            max_seconds=30,
            lockstep=True,
        ) as krc:
            summary = record_robot_demo(
                tmp_path / "demo-1.tsv",
                seconds=seconds,
                until_finished=True,
                synthetic=True,
                remote=remote,
                close_krc=True,
                **{**PATIENT, "packet_timeout_s": packet_timeout_s},
            )
            report = krc.wait(30)
    tab = read_demo(summary.path, strict=True)
    return summary, tab, report, krc.packet_log


def test_packet_loss_ends_the_recording_flagged_with_every_row_intact(tmp_path):
    summary, tab, report, log = _faulty_record(tmp_path, FaultConfig(drop_msr=0.10, start_after_s=0.9, seed=1))
    assert not summary.clean_stop and not tab.meta["clean_stop"]
    assert tab.meta["stop_reason"].startswith("device degraded: the KRC left gravity compensation")
    frames = _check_rows_match_krc(tab, log)
    # the gaps in the file are exactly the packets the KRC lost on the way
    lost = {int(r[0]) for r in log if r[2] == 0}
    missing = set(range(frames[0], frames[-1] + 1)) - set(frames)
    assert missing and missing <= lost
    assert tab.meta["fri"]["n_missing"] == len(missing) == summary.n_missing
    assert report["faults"]["n_msr_dropped"] > 0
    # the KRC dropped to MON because of the quality, and never applied a command below OK
    assert any("below OK" in t["reason"] for t in report["transitions"])
    assert report["min_quality_in_cmd"] in ("OK", "PERFECT")


def test_reordered_measurements_are_recorded_in_order_and_never_answered(tmp_path):
    summary, tab, report, log = _faulty_record(
        tmp_path, FaultConfig(reorder_msr=0.02, start_after_s=0.9, seed=2), seconds=2.0
    )
    _check_rows_match_krc(tab, log)
    assert report["faults"]["n_msr_reordered"] > 0
    assert summary.n_stale_dropped > 0 and tab.meta["fri"]["n_stale_dropped"] == summary.n_stale_dropped
    assert report["n_cmd_for_reordered"] == 0  # no command ever echoed a measurement that arrived out of order


def test_late_answers_are_ignored_by_the_krc_and_end_the_recording(tmp_path):
    faults = FaultConfig(late_cmd_fraction=0.3, late_cmd_s=LATE_S, start_after_s=0.9, seed=3)
    summary, tab, report, log = _faulty_record(tmp_path, faults)
    assert report["faults"]["n_cmd_delayed"] > 0 and report["n_cmd_late_or_stale"] > 0
    assert report["n_cmd_applied"] <= report["n_cmd_in_time"]  # late commands never moved the arm
    assert any("below OK" in t["reason"] for t in report["transitions"])
    assert not summary.clean_stop and tab.meta["stop_reason"].startswith("device degraded")
    _check_rows_match_krc(tab, log)


def test_krc_that_stops_sending_ends_the_recording_as_device_lost(tmp_path):
    # the remote's packet time-out is what detects the silence here (a KRC that waits for every answer
    # never pauses that long otherwise)
    summary, tab, report, log = _faulty_record(tmp_path, FaultConfig(silent_after_s=1.2), packet_timeout_s=1.0)
    assert not summary.clean_stop
    assert tab.meta["stop_reason"].startswith("device lost: no FRI measurement")
    frames = _check_rows_match_krc(tab, log)
    last_sent = max(int(r[0]) for r in log if r[2] == 1)
    assert frames[-1] == last_sent  # intact up to the last packet the KRC sent
    assert report["faults"]["n_msr_suppressed"] > 0


def test_no_krc_is_a_timeout_with_a_checklist(tmp_path):
    with pytest.raises(FriTimeoutError, match="no FRI measurement packet .* Check: the KRC"):
        record_robot_demo(tmp_path / "demo-1.tsv", port=0, connect_timeout_s=0.3)
    demo = read_demo(tmp_path / "demo-1.tsv")  # the file the pipeline opened first: empty, flagged, never counted
    assert (
        len(demo.data) == 0
        and demo.meta["clean_stop"] is False
        and demo.meta["stop_reason"].startswith("device lost: no FRI measurement packet")
    )


# --- only the KRC is recorded (issue 17, defect 2): forged and garbage datagrams against the lock-step KRC ------


class ForgedAfter(FriRemote):
    """A remote into whose socket a second sender puts ``packets`` once ``after`` fresh measurements were
    received: the forged datagrams wait in the queue with the KRC's next measurement (no timing involved)."""

    def __init__(self, packets, after):
        super().__init__(0)
        self.packets, self.after = list(packets), after
        self.forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.forger.bind(("127.0.0.1", 0))

    def forge_if_due(self):
        if self.packets and self.counters.n_fresh >= self.after:
            for p in self.packets:
                self.forger.sendto(p, ("127.0.0.1", self.port))
            self.packets = []

    def exchange(self, timeout_s=0.1):  # the Python remote answers ...
        self.forge_if_due()
        return super().exchange(timeout_s)


@pytest.fixture
def forging(monkeypatch):
    """... or the native cycle does, and the recording takes its measurements with ``drain``: forge from there.
    (The native thread answers the KRC meanwhile, so the forged datagrams meet the KRC's in the queue too.)"""
    drain = native.NativeCycle.drain
    calls = {"drain": 0}

    def forging_drain(self, timeout_s):
        calls["drain"] += 1
        if isinstance(self.remote, ForgedAfter):
            self.remote.forge_if_due()
        return drain(self, timeout_s)

    monkeypatch.setattr(native.NativeCycle, "drain", forging_drain)
    return calls

    def close(self):
        self.forger.close()
        super().close()


def _forged(n, q, seq0=30000):
    out = []
    for k in range(n):
        m = MsrData(send_seq=seq0 + k, state=FriState.CMD, quality=FriQuality.PERFECT, control=FriControl.JNT_IMP)
        m.desired_msr_sample_time_s = CYCLE_MS / 1000
        m.krl_int[15] = 20
        m.msr_jnt_pos = np.full(7, q)
        out.append(pack_msr(m))
    return out


def _lockstep_record(tmp_path, remote, **kw):
    with remote:
        with KrcProcess(
            remote.port,
            cycle_ms=CYCLE_MS,
            traits=TRAITS,
            seed=5,
            contour_fraction=FRACTION,
            log_packets=True,
            max_seconds=40,
            lockstep=True,
        ) as krc:
            summary = record_robot_demo(
                tmp_path / "demo-1.tsv",
                seconds=30,
                until_finished=True,
                synthetic=True,
                remote=remote,
                close_krc=True,
                **PATIENT,
                **kw,
            )
            report = krc.wait(30)
    return summary, read_demo(summary.path, strict=True), report, krc


@pytest.mark.parametrize("answering", ["native", "python"])
@pytest.mark.parametrize("q_forged", [0.1, np.nan], ids=["well-formed", "nan"])
def test_forged_measurements_from_another_socket_are_counted_and_never_recorded(
    tmp_path, q_forged, answering, forging, monkeypatch
):
    monkeypatch.setenv("STUDY_FRI_NATIVE", "1" if answering == "native" else "0")
    remote = ForgedAfter(_forged(40, q_forged), after=150)
    forger = remote.forger.getsockname()
    summary, tab, report, krc = _lockstep_record(tmp_path, remote)
    log = krc.packet_log
    assert summary.clean_stop and tab.meta["stop_reason"] == "stopped: the participant finished"
    frames = _check_rows_match_krc(tab, log)  # every row is a packet the KRC sent, joints equal
    # no KRC packet was lost to the forger: the rows are every KRC cycle from the first row to the end of the demo
    assert frames.tolist() == list(range(frames[0], frames[-1] + 1))
    assert summary.n_stale_dropped == 0 and summary.n_missing == 0
    assert tab.meta["fri"]["n_foreign"] == 40 and tab.meta["fri"]["n_bad_packets"] == 0
    assert np.all(tab.column("valid") == 1) and np.all(np.isfinite(_joints(tab)))
    assert tab.meta["n_invalid"] == 0
    assert tab.meta["fri"]["krc_address"] == f"127.0.0.1:{krc.krc_port}" != f"{forger[0]}:{forger[1]}"
    assert (forging["drain"] > 100) == (answering == "native")  # the recording read what answered


def test_a_garbage_datagram_before_the_krc_starts_is_counted_and_the_recording_goes_on(tmp_path):
    rng = np.random.default_rng(3)
    remote = FriRemote(0)
    remote.open()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as noise:
        body = bytearray(rng.bytes(916))
        body[4:8] = struct.pack("<2H", 916, 0x2006)  # the right size and header, a random body
        noise.sendto(bytes(body), ("127.0.0.1", remote.port))
        noise.sendto(rng.bytes(916), ("127.0.0.1", remote.port))
        summary, tab, report, krc = _lockstep_record(tmp_path, remote)
    assert summary.clean_stop, summary.stop_reason
    frames = _check_rows_match_krc(tab, krc.packet_log)
    assert frames.tolist() == list(range(frames[0], frames[-1] + 1))
    assert tab.meta["fri"]["n_bad_packets"] == 2 and tab.meta["fri"]["n_foreign"] == 0


def test_a_configured_krc_address_refuses_a_krc_elsewhere_with_a_clear_error(tmp_path, proto):
    import dataclasses

    elsewhere = dataclasses.replace(proto, robot=dataclasses.replace(proto.robot, krc_address="127.0.0.2"))
    with (
        FriRemote(0, krc_host="127.0.0.2") as remote,
        KrcProcess(remote.port, cycle_ms=CYCLE_MS, participant=False, lockstep=True) as krc,
    ):
        for _ in range(120):  # until the KRC process has started sending (however long its start takes)
            if remote.exchange(0.5) or remote.counters.n_foreign:
                break
        assert remote.counters.n_foreign > 0 and remote.counters.n_fresh == 0
        with pytest.raises(
            FriTimeoutError, match=rf"datagram\(s\) from other senders \(127\.0\.0\.1:{krc.krc_port}\) ignored"
        ):
            record_robot_demo(tmp_path / "demo-1.tsv", protocol=elsewhere, remote=remote, connect_timeout_s=0.5)
        assert remote.counters.n_fresh == remote.counters.n_answered == 0
