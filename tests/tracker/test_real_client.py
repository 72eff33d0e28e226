"""Acceptance: the unmodified scikit-surgerynditracker client reads the scripted poses from the simulator.

The simulator runs in its own process; the client connects over TCP (tracker type "vega", TX replies
because the simulated Vega reports the freeze tag " Polaris Vega 008") and over a pseudo-terminal
(type "polaris", BX replies for a Vicra).  Every pose the client returns is compared with an
independent recomputation of the scenario for the frame number the client reports, to the CAPI's
quantisation (0.01 mm, 1e-4 for quaternion components in TX).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from sksurgerynditracker.nditracker import NDITracker

from study.devices.base import FrameStatus
from study.geometry import quaternion_from_matrix
from study.sim.capi import ScenarioConfig, TrackerScenario

pytestmark = pytest.mark.timeout(60)


def _read_and_compare(tracker: NDITracker, truth: TrackerScenario, n_frames: int, q_tol: float) -> dict[str, int]:
    seen: dict[str, int] = {"ok": 0, "missing": 0}
    last = None
    deadline = time.monotonic() + 10.0
    while seen["ok"] + seen["missing"] < n_frames and time.monotonic() < deadline:
        handles, _, frames, tracking, quality = tracker.get_frame()
        frame = int(frames[0])
        assert int(frames[1]) == frame
        if frame == last:
            time.sleep(0.005)
            continue
        last = frame
        for row, q, sample in zip(tracking, quality, truth.frame(frame)):
            row = np.asarray(row).reshape(-1)
            if sample.status is FrameStatus.MISSING:
                assert np.all(np.isnan(row)) and np.isnan(q)
                seen["missing"] += 1
                continue
            expected_q = quaternion_from_matrix(sample.pose_mm[:3, :3])
            np.testing.assert_allclose(row[4:7], sample.pose_mm[:3, 3], atol=0.01, rtol=0)
            np.testing.assert_allclose(row[:4], expected_q, atol=q_tol, rtol=0)
            assert q == pytest.approx(sample.rms_mm, abs=1e-4)
            seen["ok"] += 1
    return seen


def test_real_client_over_tcp_reads_the_scripted_poses(simulator, roms):
    config = ScenarioConfig(model="vega", seed=3)
    sim = simulator(config, "tcp")
    tracker = NDITracker(
        {
            "tracker type": "vega",
            "ip address": "127.0.0.1",
            "port": sim.port,
            "romfiles": [str(p) for p in roms],
            "use quaternions": True,
        }
    )
    try:
        assert tracker._capture_string == "TX:0801"  # the Vega freeze tag selects TX
        tracker.start_tracking()
        seen = _read_and_compare(tracker, TrackerScenario(config), 40, q_tol=0.6e-4)
    finally:
        tracker.close()
    assert seen["ok"] == 40


def _serial_client(sim, roms) -> NDITracker:
    return NDITracker(
        {
            "tracker type": "polaris",
            "serial port": sim.pty_name,
            "romfiles": [str(p) for p in roms],
            "use quaternions": True,
        }
    )


def test_real_client_over_pty_reads_the_scripted_poses(simulator, roms):
    config = ScenarioConfig(model="vicra", seed=4)
    sim = simulator(config, "pty")
    tracker = _serial_client(sim, roms)
    try:
        assert tracker._capture_string == "BX:0801"  # a Vicra answers BX
        tracker.start_tracking()
        seen = _read_and_compare(tracker, TrackerScenario(config), 20, q_tol=1e-6)
    finally:
        tracker.close()
    assert seen["ok"] == 20


def test_a_second_serial_client_reads_both_tools_again(simulator, roms):
    # ndicapi sends no BREAK, so the second client finds the device as the first left it: its INIT
    # must free the old handles, or its own tools count after them and read as MISSING
    config = ScenarioConfig(model="vicra", seed=4)
    sim = simulator(config, "pty")
    for _ in range(2):
        tracker = _serial_client(sim, roms)
        try:
            tracker.start_tracking()
            seen = _read_and_compare(tracker, TrackerScenario(config), 6, q_tol=1e-6)
        finally:
            tracker.close()
        assert seen["ok"] == 6


def test_simulator_reports_occlusion_as_missing_to_the_real_client(simulator, roms):
    # the probe is occluded for the first 30 s of the simulator's clock: the client sees MISSING
    config = ScenarioConfig(model="vega", seed=5, occlusions_s=((0.0, 30.0),))
    sim = simulator(config, "tcp")
    tracker = NDITracker(
        {
            "tracker type": "vega",
            "ip address": "127.0.0.1",
            "port": sim.port,
            "romfiles": [str(p) for p in roms],
            "use quaternions": True,
        }
    )
    try:
        tracker.start_tracking()
        seen = _read_and_compare(tracker, TrackerScenario(config), 20, q_tol=0.6e-4)
    finally:
        tracker.close()
    assert seen["missing"] == seen["ok"] == 10  # probe missing in every frame, reference seen in every frame
