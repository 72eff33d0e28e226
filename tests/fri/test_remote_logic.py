"""What the remote answers, decided from a measurement (no socket): mirroring, handshake words, guards."""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from study.devices.base import PoseSource
from study.devices.fri import (
    CmdFlags,
    FriControl,
    FriIntent,
    FriQuality,
    FriRemote,
    FriRobot,
    FriState,
    FriTimeoutError,
    MsrData,
    pack_msr,
    unpack_cmd,
)
from study.robot.kinematics import LWR4
from study.sim.krc import KrcProcess


def _msr(state, quality, seq=7):
    m = MsrData(send_seq=seq, state=state, quality=quality)
    m.cmd_jnt_pos = np.linspace(0.1, 0.7, 7)
    m.cmd_jnt_pos_fri_offset = np.full(7, 0.01)
    m.msr_jnt_pos = np.linspace(-0.3, 0.3, 7)
    m.krl_int[15] = 20 if state == FriState.CMD else 10
    m.krl_real[3] = 4.5
    return m


@pytest.fixture
def remote():
    return FriRemote(0)


def test_monitor_mirrors_the_commanded_position_and_asks_to_stay(remote):
    c = remote._command_for(_msr(FriState.MON, FriQuality.PERFECT))
    assert c.refl_seq == 7 and c.handshake == 20 and c.cmd_flags == CmdFlags.JNTPOS
    np.testing.assert_allclose(c.jnt_pos, np.linspace(0.1, 0.7, 7) + 0.01)
    assert c.krl_real[3] == 4.5  # the KRL block is echoed (Stanford convention)


def test_joint_position_handshake_and_commanding(remote):
    target = np.full(7, 0.2)
    remote.intent = FriIntent.JOINT_POSITION
    remote.joint_target = lambda msr: target
    c = remote._command_for(_msr(FriState.MON, FriQuality.OK))
    assert c.handshake == 20  # the link is not PERFECT yet: wait in MON
    c = remote._command_for(_msr(FriState.MON, FriQuality.PERFECT))
    assert (c.control_scheme, c.handshake) == (10, 10)
    np.testing.assert_allclose(c.jnt_pos, np.linspace(0.1, 0.7, 7) + 0.01)  # not in CMD yet: mirror
    c = remote._command_for(_msr(FriState.CMD, FriQuality.PERFECT))
    np.testing.assert_allclose(c.jnt_pos, target)
    assert remote.counters.n_commanded == 1
    c = remote._command_for(_msr(FriState.CMD, FriQuality.BAD))  # quality below OK: stop commanding
    np.testing.assert_allclose(c.jnt_pos, np.linspace(0.1, 0.7, 7) + 0.01)
    assert remote.counters.n_commanded == 1


def test_gravity_compensation_is_zero_stiffness_joint_impedance(remote):
    remote.intent = FriIntent.GRAVITY_COMPENSATION
    c = remote._command_for(_msr(FriState.CMD, FriQuality.PERFECT))
    assert c.control_scheme == 30 and c.handshake == 10
    assert c.cmd_flags == CmdFlags.JNTPOS | CmdFlags.JNTSTIFF | CmdFlags.JNTDAMP
    np.testing.assert_array_equal(c.jnt_stiffness, 0.0)
    np.testing.assert_allclose(c.jnt_pos, np.linspace(-0.3, 0.3, 7))  # mirrors the measured position


def test_close_request_and_sequence_counter_wraps(remote):
    remote.intent = FriIntent.CLOSE
    remote._send_seq = 65535
    c = remote._command_for(_msr(FriState.MON, FriQuality.PERFECT))
    assert c.handshake == 30 and c.send_seq == 0


def test_exchange_needs_an_open_socket(remote):
    with pytest.raises(Exception, match="not open"):
        remote.exchange(0.0)


def test_fri_robot_is_a_pose_source_reporting_the_flange():
    robot = FriRobot(0, connect_timeout_s=60.0)  # a bound for a KRC process that starts slowly, not a measurement
    assert isinstance(robot, PoseSource)
    robot.remote.open()
    with KrcProcess(robot.remote.port, cycle_ms=5.0, participant=False, max_seconds=10, lockstep=True) as krc:
        robot.connect()
        frames = robot.read(30.0) + robot.read(30.0)
        robot.close()
        krc.stop()
    assert frames and all(f.tool_id == "flange" and f.ok for f in frames)
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers)
    f = frames[-1]
    home = np.radians([-57.4, 40.0, 0.0, -70.0, 0.0, 70.0, 0.0])  # the protocol's home: no participant, no IK
    np.testing.assert_allclose(f.joints_rad, home, atol=1e-6)
    expected = LWR4().flange_pose(home)
    np.testing.assert_allclose(f.pose_mm[:3, 3], expected[:3, 3] * 1000, atol=1e-3)
    np.testing.assert_allclose(f.pose_mm[:3, :3], expected[:3, :3], atol=1e-6)
    assert f.device_time_s is not None and f.quality in (0, 1, 2, 3)


def test_monitor_mode_records_without_commanding(tmp_path):
    from study.data import read_demo
    from study.recording.robot import record_robot_demo

    with FriRemote(0) as remote:
        with KrcProcess(remote.port, cycle_ms=5.0, participant=False, max_seconds=10, lockstep=True) as krc:
            s = record_robot_demo(
                tmp_path / "demo-1.tsv",
                seconds=0.5,
                mode="monitor",
                remote=remote,
                close_krc=True,
                connect_timeout_s=60.0,
                packet_timeout_s=5.0,
            )
            report = krc.wait(30)
    tab = read_demo(s.path, strict=True)
    assert s.clean_stop and tab.meta["fri_mode"] == "monitor"
    # every KRC cycle until the first at 0.5 s of KRC time (float32 stamps: 0.5 may fall 1 ulp short)
    t = tab.column("t_s")
    np.testing.assert_allclose(np.diff(t), 0.005, atol=2e-6)
    assert 0.5 - 1e-3 < t[-1] < 0.505 + 1e-3 and len(t) == round(t[-1] / 0.005) + 1
    home = np.radians([-57.4, 40.0, 0.0, -70.0, 0.0, 70.0, 0.0])
    q = tab.data[:, [tab.columns.index(f"q{i}_rad") for i in range(1, 8)]]
    np.testing.assert_allclose(q, np.tile(home, (len(q), 1)), atol=1e-6)
    assert report["transitions"] == [] and report["n_cmd_applied"] == 0 and report["closed"]
    with pytest.raises(ValueError, match="mode: expected"):
        record_robot_demo(tmp_path / "demo-2.tsv", mode="torque")


# --- who may talk to the remote: the KRC it locked onto, nobody else (issue 17, defect 2) ----------------------
# "KRCs" and forgers here are plain UDP sockets on loopback sending hand-made packets before the remote reads
# them, so every case is decided by what is in the socket's queue, not by timing.


def _wire(seq, q=None, **fields):
    m = MsrData(
        send_seq=seq, state=fields.pop("state", FriState.MON), quality=fields.pop("quality", FriQuality.PERFECT)
    )
    m.desired_msr_sample_time_s = 0.005
    m.msr_jnt_pos = np.full(7, 0.25) if q is None else np.asarray(q, dtype=float)
    m.cmd_jnt_pos = m.msr_jnt_pos.copy()
    for k, v in fields.items():
        setattr(m, k, v)
    return pack_msr(m)


def _sender(host="127.0.0.1"):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    s.settimeout(2.0)
    return s


def _drain(remote, n_expected):
    """Exchange until ``n_expected`` datagrams were received (each was sent before the call)."""
    got = []
    for _ in range(50):
        if remote.counters.n_received >= n_expected:
            break
        got += remote.exchange(0.5)
    return got


def test_the_remote_locks_onto_the_first_krc_and_ignores_every_other_sender():
    with FriRemote(0) as remote, _sender() as krc, _sender() as forger:
        dest = ("127.0.0.1", remote.port)
        krc.sendto(_wire(100), dest)
        got = _drain(remote, 1)
        assert [m.frame_number for m in got] == [100] and remote.krc_address == krc.getsockname()
        # a forger sends well-formed packets far ahead of the KRC's counter (they would make the KRC's stale)
        for k in range(5):
            forger.sendto(_wire(30000 + k, q=np.full(7, 0.1)), dest)
        krc.sendto(_wire(101), dest)
        krc.sendto(_wire(102), dest)
        got = _drain(remote, 8)
        assert [m.frame_number for m in got] == [101, 102]
        assert all(np.allclose(m.msr.msr_jnt_pos, 0.25) for m in got)
        c = remote.counters
        assert (c.n_foreign, c.n_stale_dropped, c.n_fresh) == (5, 0, 3)
        # every answer went to the KRC, none to the forger
        answers = []
        krc.settimeout(0.5)
        try:
            while True:
                answers.append(unpack_cmd(krc.recv(2048)))
        except TimeoutError:
            pass
        assert [a.refl_seq for a in answers] == [100, 102] and c.n_answered == 2
        forger.setblocking(False)
        with pytest.raises(BlockingIOError):
            forger.recv(2048)


def test_a_garbage_datagram_before_the_krc_is_counted_and_ignored():
    rng = np.random.default_rng(17)
    with FriRemote(0) as remote, _sender() as krc, _sender() as noise:
        dest = ("127.0.0.1", remote.port)
        noise.sendto(rng.bytes(916), dest)  # right size, wrong datagram id
        body = bytearray(rng.bytes(916))
        body[4:8] = struct.pack("<2H", 916, 0x2006)  # right size and header, random body
        noise.sendto(bytes(body), dest)
        noise.sendto(_wire(9, timestamp_s=float("nan")), dest)  # well-formed but not a measurement (NaN time)
        krc.sendto(_wire(5), dest)
        got = _drain(remote, 4)
        assert [m.frame_number for m in got] == [5]
        assert remote.krc_address == krc.getsockname()  # garbage never becomes "the KRC"
        assert remote.counters.n_bad_packets == 3 and remote.counters.n_foreign == 0


def test_a_configured_krc_address_is_the_only_one_accepted():
    with FriRemote(0, krc_host="127.0.0.2") as remote, _sender("127.0.0.1") as other, _sender("127.0.0.2") as krc:
        dest = ("127.0.0.1", remote.port)
        other.sendto(_wire(1), dest)  # first, but not from the configured KRC
        krc.sendto(_wire(40), dest)
        got = _drain(remote, 2)
        assert [m.frame_number for m in got] == [40] and remote.krc_address == krc.getsockname()
        assert remote.counters.n_foreign == 1
    with pytest.raises(ValueError, match="krc_host: expected an IPv4 address"):
        FriRemote(0, krc_host="the-robot")


def test_a_silent_krc_names_the_ignored_senders_in_the_timeout():
    with FriRemote(0, krc_host="127.0.0.2") as remote, _sender() as other:
        other.sendto(_wire(1), ("127.0.0.1", remote.port))
        with pytest.raises(
            FriTimeoutError, match=r"1 datagram\(s\) from other senders .*127\.0\.0\.1:\d+.*robot\.krc_address"
        ):
            remote.wait_first(0.3)


def test_a_non_finite_joint_value_is_never_recorded_valid_nor_sent_back():
    from study.devices.fri.source import FriSource
    from study.recording.robot import RobotRows

    q_nan = np.full(7, 0.25)
    q_nan[3] = np.nan
    with FriRemote(0) as remote, _sender() as krc:
        dest = ("127.0.0.1", remote.port)
        remote.intent = FriIntent.GRAVITY_COMPENSATION
        krc.sendto(_wire(1, state=FriState.CMD, control=3), dest)
        got = _drain(remote, 1)
        krc.sendto(_wire(2, q=q_nan, state=FriState.CMD, control=3), dest)
        got += _drain(remote, 2)
        answers = [unpack_cmd(krc.recv(2048)) for _ in range(2)]
    assert [m.frame_number for m in got] == [1, 2]
    # the answer to the NaN measurement repeats the last finite position (zero stiffness: the hand moves the arm)
    np.testing.assert_allclose(answers[1].jnt_pos, np.full(7, 0.25), atol=1e-7)
    source = FriSource(remote=remote)
    frames = [source.frame_of(m) for m in got]
    rows = RobotRows(300.0).rows(frames)
    valid = [r.values[7] for r in rows]
    assert valid == [1, 0] and [r.tag for r in rows] == ["ok", "non_finite"]
    assert all(np.isnan(rows[1].values[:7])) and np.isnan(rows[1].values[12])  # pose and q4 NaN, flagged invalid
    expected_tip = LWR4(0.3).tool_tip(np.full(7, 0.25)) * 1000
    np.testing.assert_allclose(rows[0].values[:3], expected_tip, atol=1e-6)


def test_the_protocols_krc_address_is_an_ipv4_address_or_empty(tmp_path):
    import re

    from study.errors import ProtocolError
    from study.protocol import default_protocol_path, load_protocol

    text = default_protocol_path().read_text(encoding="utf-8")
    assert load_protocol().robot.krc_address == ""  # "": lock onto the first KRC that sends
    text = re.sub(r"(?m)^krc_address = .*\n", "", text)
    path = tmp_path / "protocol.toml"
    path.write_text(text, encoding="utf-8")
    assert load_protocol(path).robot.krc_address == ""  # absent: the same

    def with_address(value):
        path.write_text(text.replace("[robot]\n", f"[robot]\nkrc_address = {value}\n", 1), encoding="utf-8")
        return load_protocol(path)

    assert with_address('"192.168.0.20"').robot.krc_address == "192.168.0.20"
    assert with_address('""').robot.krc_address == ""
    for bad in ('"the-robot"', '"192.168.0.300"', "42"):
        with pytest.raises(ProtocolError, match=r"robot\.krc_address"):
            with_address(bad)


def test_a_non_finite_measurement_stops_a_replay():
    """A scripted KRC (a socket answering in lock-step: one measurement per command) in CMD, joint position
    control; its 20th measurement has a NaN joint: the replay stops there, its guards cannot judge it."""
    import threading

    from study.devices.fri import stream_joint_trajectory

    q0 = np.full(7, 0.25)
    q_nan = q0.copy()
    q_nan[5] = np.nan
    with FriRemote(0) as remote, _sender() as krc:
        dest = ("127.0.0.1", remote.port)

        def run_krc():
            for seq in range(1, 60):
                cmd_state = FriState.CMD if seq <= 20 else FriState.MON  # friStop right after
                q = q_nan if seq == 20 else q0
                packet = _wire(seq, q=q, state=cmd_state, control=FriControl.POSITION, timestamp_s=seq * 0.005)
                krc.sendto(packet, dest)
                try:
                    krc.recv(2048)  # the remote's answer starts the next cycle
                except TimeoutError:
                    return

        thread = threading.Thread(target=run_krc, daemon=True)
        thread.start()
        summary = stream_joint_trajectory(
            np.tile(q0, (100, 1)), 0.005, remote=remote, connect_timeout_s=30.0, packet_timeout_s=5.0
        )
        thread.join(10.0)
    assert not summary.completed
    assert summary.stop_reason == "stopped: the KRC sent a non-finite joint position at frame 20"


# --- CPU per cycle (issue 21): the rings exist and are filled, one sample per answered cycle ----------------------


def test_the_cpu_per_cycle_is_recorded_for_every_answered_cycle():
    from study.devices.fri.remote import CycleCpu

    n = 40
    with FriRemote(0) as remote, _sender() as krc:
        dest = ("127.0.0.1", remote.port)
        assert isinstance(remote.cpu, CycleCpu) and remote.cpu.summary()["n_answer"] == 0
        for seq in range(1, n + 1):
            krc.sendto(_wire(seq), dest)
            assert [m.frame_number for m in _drain(remote, seq)] == [seq]
            assert unpack_cmd(krc.recv(2048)).refl_seq == seq
        krc.sendto(_wire(5), dest)  # stale: received, not answered, no sample
        _drain(remote, n + 1)
        assert remote.exchange(0.0) == []  # going back to wait closes the last loop sample
        cpu, c = remote.cpu, remote.counters
        assert c.n_answered == n and c.n_stale_dropped == 1
        assert cpu.n_answer == n and cpu.n_loop == n
        answer, loop = cpu.last_answer_ns(), cpu.last_loop_ns()
        assert answer.dtype == np.int64 and len(answer) == len(loop) == n
        assert (answer > 0).all() and (loop >= answer).all()  # the loop holds the answer and what came after
        s = cpu.summary()
        assert s["n_answer"] == n and s["answer_us_median"] == pytest.approx(np.median(answer) / 1e3)
        assert s["answer_us_p99"] == pytest.approx(np.percentile(answer, 99) / 1e3)
        assert s["loop_us_max"] == pytest.approx(loop.max() / 1e3)


def test_the_cpu_ring_keeps_the_newest_samples_in_order():
    from study.devices.fri.remote import CycleCpu

    ring = CycleCpu(capacity=8)
    for k in range(1, 20):
        ring.answer_ns[ring.n_answer & ring._mask] = k
        ring.n_answer += 1
    assert ring.last_answer_ns().tolist() == list(range(12, 20))
    assert ring.summary()["answer_us_max"] == pytest.approx(19 / 1e3)
    with pytest.raises(ValueError, match="power of two"):
        CycleCpu(capacity=10)


def test_a_cycle_continued_in_another_thread_gives_no_loop_sample():
    import threading

    with FriRemote(0) as remote, _sender() as krc:
        krc.sendto(_wire(1), ("127.0.0.1", remote.port))
        _drain(remote, 1)
        worker = threading.Thread(target=lambda: remote.exchange(0.0))
        worker.start()
        worker.join(10.0)
        assert remote.cpu.n_answer == 1 and remote.cpu.n_loop == 0


def test_the_krc_is_answered_between_connect_and_the_first_read():
    """Whoever connects the source still writes the sidecar and starts threads before it reads: the
    measurements of that time are answered at once (nobody reads yet) and the first read returns them all."""
    from study.devices.fri.source import FriSource

    with FriRemote(0) as remote, _sender() as krc:
        dest = ("127.0.0.1", remote.port)
        source = FriSource(remote=remote, mode="monitor")
        krc.sendto(_wire(1), dest)
        source.connect()
        assert unpack_cmd(krc.recv(2048)).refl_seq == 1  # the first measurement, answered by connect
        answered = []
        for seq in range(2, 6):
            krc.sendto(_wire(seq, q=np.full(7, 0.1 * seq)), dest)
            answered.append(unpack_cmd(krc.recv(2048)).refl_seq)
        frames = source.read(1.0)
        krc.sendto(_wire(6), dest)  # and from the first read on, read() answers
        assert [f.frame_number for f in source.read(1.0)] == [6]
        assert unpack_cmd(krc.recv(2048)).refl_seq == 6
    assert answered == [2, 3, 4, 5]
    assert [f.frame_number for f in frames] == [2, 3, 4, 5]
    np.testing.assert_allclose([f.joints_rad for f in frames], [np.full(7, 0.1 * s) for s in range(2, 6)], atol=1e-7)


def test_a_fri_frame_decodes_to_the_eager_frame():
    """FriFrame decodes the joints when first read: the same values and status as a frame made at once."""
    import dataclasses

    from study.devices.base import FrameStatus, PoseFrame
    from study.devices.fri.codec import unpack_msr
    from study.devices.fri.remote import Measurement
    from study.devices.fri.source import FriFrame

    q = np.array([0.1, -0.2, 0.3, np.nan, 0.5, 1e-8, -3.0])
    for joints, status in ((np.where(np.isnan(q), 0.4, q), FrameStatus.OK), (q, FrameStatus.MISSING)):
        msr = unpack_msr(_wire(9, q=joints, state=FriState.CMD, timestamp_s=2.5))
        frame = FriFrame.of(Measurement(msr, 70009, 12.0))
        expected_q = np.array(joints, dtype=np.float32).astype(np.float64)
        eager = PoseFrame(70009, 12.0, "flange", None, 3.0, status, 2.5, expected_q)
        assert isinstance(frame, PoseFrame) and frame.status is status
        for f in dataclasses.fields(PoseFrame):
            got, want = getattr(frame, f.name), getattr(eager, f.name)
            if f.name == "joints_rad":
                np.testing.assert_array_equal(got, want)
                assert got.dtype == np.float64
            else:
                assert got == want and type(got) is type(want), f.name
