"""The Polaris driver on the real client: frames, statuses, dropped frames, errors with a checklist."""

from __future__ import annotations

import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from study.devices.base import FrameStatus, PoseSource
from study.devices.polaris import PolarisConfig, PolarisTracker, TrackerLostError, _pose_from_row
from study.errors import DeviceError
from study.geometry import matrix_from_quaternion
from study.protocol import load_protocol
from study.sim.capi import ScenarioConfig, TrackerScenario

pytestmark = pytest.mark.timeout(60)


def _config(sim, roms, rate_hz):
    if sim.transport == "tcp":
        return PolarisConfig(kind="vega", rom_files=roms, host="127.0.0.1", port=sim.port, rate_hz=rate_hz)
    return PolarisConfig(kind="polaris", rom_files=roms, serial_port=sim.pty_name, rate_hz=rate_hz)


def test_driver_frames_follow_the_scenario_with_statuses(simulator, roms):
    # out of volume and occluded episodes scripted on the simulator's clock, then normal tracking
    # every 0.6 s on the simulator's clock: 0.15 s out of volume, then 0.15 s occluded
    starts = np.arange(0.0, 60.0, 0.6)
    config = ScenarioConfig(
        model="vicra",
        rate_hz=40.0,
        seed=11,
        out_of_volume_s=tuple((t, t + 0.15) for t in starts),
        occlusions_s=tuple((t + 0.3, t + 0.45) for t in starts),
    )
    sim = simulator(config, "tcp")  # (the pty path is covered with the bare client in test_real_client)
    truth = TrackerScenario(config)
    tracker = PolarisTracker(_config(sim, roms, 40.0))
    assert isinstance(tracker, PoseSource)
    tracker.connect()
    statuses = set()
    expected = {FrameStatus.OK, FrameStatus.MISSING, FrameStatus.OUT_OF_VOLUME}
    try:
        last = None
        n_read = 0
        # read until every status was seen (at least 1.3 s of episodes), bounded by a frame count, not a clock
        while (statuses != expected or n_read < 52) and n_read < 2400:
            n_read += 1
            frames = tracker.read()
            assert [f.tool_id for f in frames] == ["probe", "reference"]
            k = frames[0].frame_number
            assert last is None or k > last
            last = k
            for f, s in zip(frames, truth.frame(k)):
                assert f.status is s.status
                statuses.add(f.status)
                if f.status is FrameStatus.OK:
                    np.testing.assert_allclose(f.pose_mm[:3, 3], s.pose_mm[:3, 3], atol=0.01)
                    np.testing.assert_allclose(f.pose_mm[:3, :3], s.pose_mm[:3, :3], atol=2e-4)
                else:
                    assert f.pose_mm is None and not f.ok
    finally:
        tracker.close()
        tracker.close()  # safe twice
    assert statuses == {FrameStatus.OK, FrameStatus.MISSING, FrameStatus.OUT_OF_VOLUME}


@pytest.mark.parametrize("transport", ["tcp", "pty"])
def test_a_frame_read_without_the_clients_smoothing_buffer_has_the_clients_values(simulator, roms, transport):
    # the driver reads each reply with the client's getters; the client's get_frame, on the same
    # reply buffer, is the reference (its one-sample smoothing buffer changes nothing)
    config = ScenarioConfig(
        model="vicra", rate_hz=20.0, seed=5, clock="lockstep", occlusions_s=tuple((t, t + 0.2) for t in (0.5, 1.5))
    )
    sim = simulator(config, transport)
    tracker = PolarisTracker(_config(sim, roms, 20.0))
    tracker.connect()
    n_missing = 0
    try:
        for _ in range(50):
            _, _, frames, tracking, quality = tracker._tracker.get_frame()
            numbers, rows, qualities = tracker._reply_values()
            assert numbers == [int(f) for f in frames]
            for row, reference, q, q_ref in zip(rows, tracking, qualities, quality):
                reference = np.asarray(reference, dtype=float).reshape(-1)
                if row is None:
                    n_missing += 1
                    assert np.isnan(reference).all() and np.isnan(q) and np.isnan(q_ref)
                else:
                    assert row == tuple(reference.tolist()) and q == q_ref
    finally:
        tracker.close()
    assert 0 < n_missing < 50


def test_the_pose_of_a_reported_row_is_scipys_to_the_bit():
    rng = np.random.default_rng(8)
    for k in range(2000):
        q = rng.normal(size=4)
        if k % 2:
            q = q.astype(np.float32).astype(float)  # as a BX reply carries it
        t = rng.normal(size=3) * 500.0
        pose = _pose_from_row((*q.tolist(), *t.tolist()))
        expected = np.eye(4)
        expected[:3, :3] = matrix_from_quaternion(q)
        expected[:3, 3] = t
        assert pose.tobytes() == expected.tobytes()
    with pytest.raises(ValueError, match="non-zero quaternion"):
        _pose_from_row((0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0))


def test_dropped_frames_are_counted_from_the_frame_number(simulator, roms):
    config = ScenarioConfig(model="vega", seed=2)
    sim = simulator(config)
    tracker = PolarisTracker(_config(sim, roms, 60.0))
    tracker.connect()
    try:
        first = tracker.read()[0].frame_number
        time.sleep(0.2)  # the host looks away for 12 frame periods
        second = tracker.read()[0].frame_number
    finally:
        tracker.close()
    assert second - first > 5
    assert tracker.frames_dropped == second - first - 1


def test_killed_simulator_is_a_lost_device(simulator, roms):
    sim = simulator(ScenarioConfig(model="vega"))
    tracker = PolarisTracker(_config(sim, roms, 60.0))
    tracker.connect()
    tracker.read()
    sim.kill()
    with pytest.raises(TrackerLostError, match="connection to the tracker is lost"):
        for _ in range(5):
            tracker.read()
    tracker.close()
    tracker.close()


def test_refused_tcp_connection_gives_a_checklist(roms):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tracker = PolarisTracker(PolarisConfig(kind="vega", rom_files=roms, port=port))
    with pytest.raises(DeviceError, match=r"(?s)cannot open a TCP connection.*switched on.*IP address.*port"):
        tracker.connect()


def test_missing_serial_port_gives_a_checklist(roms):
    tracker = PolarisTracker(PolarisConfig(kind="polaris", rom_files=roms, serial_port="/dev/ttyUSB-nothing-here"))
    with pytest.raises(DeviceError, match=r"(?s)does not exist.*cable.*switched on.*port name.*dialout"):
        tracker.connect()


def test_missing_rom_file_names_the_file(tmp_path, roms):
    missing = tmp_path / "probe.rom"
    tracker = PolarisTracker(PolarisConfig(kind="vega", rom_files=(missing, roms[1])))
    with pytest.raises(DeviceError, match="probe.rom"):
        tracker.connect()


def test_config_from_protocol_and_validation(roms):
    protocol = load_protocol()
    cfg = PolarisConfig.from_protocol(protocol, host="127.0.0.1", port=9000)
    assert cfg.kind == "vega" and cfg.port == 9000 and cfg.rate_hz == 20.0
    assert cfg.describe() == "polaris_vicra (CAPI over TCP 127.0.0.1:9000)"
    cfg = PolarisConfig.from_protocol(protocol, serial_port="/dev/ttyUSB0")
    assert cfg.client_configuration()["tracker type"] == "polaris"
    assert Path(cfg.client_configuration()["romfiles"][0]).name == "probe.rom"
    with pytest.raises(ValueError, match="serial_port"):
        PolarisConfig(kind="polaris", rom_files=roms)
    with pytest.raises(ValueError, match="'polaris' .serial. or 'vega'"):
        PolarisConfig(kind="aurora", rom_files=roms)


def test_a_tracker_that_stops_answering_times_out_instead_of_freezing(simulator, roms):
    # SIGSTOP: the connection stays open but no reply comes; the socket time-out turns it into an error
    sim = simulator(ScenarioConfig(model="vega"))
    tracker = PolarisTracker(
        PolarisConfig(kind="vega", rom_files=roms, port=sim.port, rate_hz=60.0, read_timeout_s=0.5)
    )
    tracker.connect()
    tracker.read()
    sim.process.send_signal(signal.SIGSTOP)
    try:
        with pytest.raises(TrackerLostError):  # (the module's 60 s time-out catches a freeze)
            tracker.read(timeout_s=2.0)
    finally:
        sim.process.send_signal(signal.SIGCONT)
        tracker.close()
