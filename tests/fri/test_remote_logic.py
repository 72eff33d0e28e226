"""What the remote answers, decided from a measurement (no socket): mirroring, handshake words, guards."""

from __future__ import annotations

import numpy as np
import pytest

from study.devices.base import PoseSource
from study.devices.fri import CmdFlags, FriIntent, FriQuality, FriRemote, FriRobot, FriState, MsrData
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
    robot = FriRobot(0, connect_timeout_s=5.0)
    assert isinstance(robot, PoseSource)
    robot.remote.open()
    with KrcProcess(robot.remote.port, cycle_ms=5.0, participant=False, max_seconds=10) as krc:
        robot.connect()
        frames = robot.read(1.0) + robot.read(1.0)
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
        with KrcProcess(remote.port, cycle_ms=5.0, participant=False, max_seconds=10) as krc:
            s = record_robot_demo(tmp_path / "demo-1.tsv", seconds=0.5, mode="monitor", remote=remote, close_krc=True)
            report = krc.wait(5)
    tab = read_demo(s.path, strict=True)
    assert s.clean_stop and tab.meta["fri_mode"] == "monitor"
    assert 80 <= len(tab.data) <= 110  # 0.5 s at 5 ms
    home = np.radians([-57.4, 40.0, 0.0, -70.0, 0.0, 70.0, 0.0])
    q = tab.data[:, [tab.columns.index(f"q{i}_rad") for i in range(1, 8)]]
    np.testing.assert_allclose(q, np.tile(home, (len(q), 1)), atol=1e-6)
    assert report["transitions"] == [] and report["n_cmd_applied"] == 0 and report["closed"]
    with pytest.raises(ValueError, match="mode: expected"):
        record_robot_demo(tmp_path / "demo-2.tsv", mode="torque")
