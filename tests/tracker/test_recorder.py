"""Tracker recordings end to end: simulator process -> real client -> driver -> recording pipeline -> demo TSV."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from study.calibration.store import save_calibration_section
from study.data import read_demo
from study.devices.base import FrameStatus
from study.devices.polaris import PolarisConfig, PolarisTracker
from study.geometry import quaternion_from_matrix
from study.recording import TRACKER_COLUMNS, Clock, Pipeline, PoseRows, Row, resolve_calibration
from study.sim.capi import ScenarioConfig, TrackerScenario

pytestmark = pytest.mark.timeout(60)
RATE = 40.0


def _tracker(sim, roms, **kw):
    return PolarisTracker(PolarisConfig(kind="vega", rom_files=roms, port=sim.port, rate_hz=RATE, **kw))


def record_tracker_demo(
    source, path, *, seconds=None, calibration=None, meta=None, read_timeout_s=1.0, stop_event=None
):
    """The probe recording the way `study record tracker` builds it: the pipeline with the eq. (1) rows."""
    cal, name = resolve_calibration(calibration)
    pipeline = Pipeline(source, PoseRows(cal), clock=Clock.WALL, read_timeout_s=read_timeout_s)
    return pipeline.record(path, {"calibration": name, **(meta or {})}, duration_s=seconds, stop_event=stop_event)


def _calibration(tmp_path: Path, truth: TrackerScenario) -> Path:
    path = tmp_path / "calibration.json"
    save_calibration_section(path, "pivot", {"tip_in_stylus_mm": truth.rig.tip_in_stylus_mm.tolist()})
    save_calibration_section(path, "hand_eye", {"tracker2base": truth.rig.tracker2base.tolist()})
    return path


def test_calibrated_recording_is_the_tip_in_base_with_occlusion_invalid(simulator, roms, tmp_path):
    # occluded 0.2 s of every 0.5 s, wherever the recording falls on the simulator's clock
    config = ScenarioConfig(
        model="vicra", rate_hz=RATE, seed=21, occlusions_s=tuple((t, t + 0.2) for t in np.arange(0.0, 60.0, 0.5))
    )
    truth = TrackerScenario(config)
    sim = simulator(config)
    summary = record_tracker_demo(
        _tracker(sim, roms),
        tmp_path / "demo-1.tsv",
        seconds=1.0,
        calibration=_calibration(tmp_path, truth),
        meta={"modality": "M2", "synthetic": True},
    )
    demo = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert demo.columns == TRACKER_COLUMNS
    assert demo.meta["clean_stop"] is True and demo.meta["frame"] == "base" and demo.meta["modality"] == "M2"
    frames = demo.column("frame").astype(int)
    # 1 s at 40 Hz: 40 device frames (fewer rows only if the host missed frames, which are counted)
    assert summary.n_rows == len(demo.data) == frames[-1] - frames[0] + 1 - summary.frames_dropped
    assert 30 <= frames[-1] - frames[0] <= 39
    np.testing.assert_allclose(demo.column("t_s"), (frames - frames[0]) / RATE)
    rig = truth.rig
    n_missing = 0
    for row, k in zip(demo.data, frames):
        probe = truth.frame(int(k))[0]
        if probe.status is FrameStatus.MISSING:
            n_missing += 1
            assert row[TRACKER_COLUMNS.index("valid")] == 0 and np.all(np.isnan(row[1:8]))  # never interpolated
            continue
        # independent chain: tracker2base @ stylus2tracker @ [tip, 1]
        expected = (rig.tracker2base @ probe.pose_mm @ np.append(rig.tip_in_stylus_mm, 1.0))[:3]
        np.testing.assert_allclose(row[1:4], expected, atol=0.01)
        q = quaternion_from_matrix(rig.tracker2base[:3, :3] @ probe.pose_mm[:3, :3])
        np.testing.assert_allclose(row[4:8], q, atol=1e-5)
        # and the true tip (before noise) within the simulated measurement noise
        assert np.linalg.norm(row[1:4] - truth.true_tip_in_base(int(k))) < 1.5
    assert demo.meta["n_invalid"] == n_missing == int(np.sum(demo.column("valid") == 0))
    assert 0 < n_missing < len(demo.data)


def test_without_calibration_records_the_marker_in_the_tracker_frame(simulator, roms, tmp_path):
    config = ScenarioConfig(model="vicra", rate_hz=RATE, seed=22)
    truth = TrackerScenario(config)
    sim = simulator(config)
    record_tracker_demo(_tracker(sim, roms), tmp_path / "demo-1.tsv", seconds=0.5, calibration=None)
    demo = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert demo.meta["frame"] == "tracker" and demo.meta["calibration"] == "none"
    assert "tracker frame" in demo.meta["frame_note"]
    for row in demo.data:
        pose = truth.frame(int(row[TRACKER_COLUMNS.index("frame")]))[0].pose_mm
        np.testing.assert_allclose(row[1:4], pose[:3, 3], atol=0.01)


def test_disconnect_mid_recording_keeps_the_rows_and_flags_the_sidecar(simulator, roms, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE))
    killer = threading.Timer(0.6, sim.kill)
    tracker = _tracker(sim, roms)
    tracker.connect()
    killer.start()
    try:
        summary = record_tracker_demo(tracker, tmp_path / "demo-1.tsv", seconds=10.0, read_timeout_s=1.0)
    finally:
        killer.join()
    assert not summary.clean_stop and summary.stop_reason.startswith("device lost:")
    demo = read_demo(tmp_path / "demo-1.tsv", strict=True)  # every row up to the drop is intact
    assert demo.meta["clean_stop"] is False and demo.meta["stop_reason"].startswith("device lost:")
    assert len(demo.data) == summary.n_rows == demo.meta["n_rows"] >= 10
    assert np.all(np.diff(demo.column("frame")) >= 1)


def test_kill_9_of_the_recorder_keeps_the_rows_before_the_kill(simulator, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE))
    out = tmp_path / "demo-1.tsv"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "study",
            "record",
            "tracker",
            "--host",
            "127.0.0.1",
            "--port",
            str(sim.port),
            "--rate",
            str(RATE),
            "--seconds",
            "30",
            "--out",
            str(out),
            "--no-calibration",
            "--synthetic",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        deadline = time.monotonic() + 120  # a bound for a recorder that never starts
        while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 21):
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    demo = read_demo(out)
    assert len(demo.data) >= 20
    assert demo.fault is None or "truncated last line" in demo.fault
    assert demo.meta["clean_stop"] is False  # the sidecar written before the first row says so
    assert demo.meta["frame"] == "tracker" and demo.meta["synthetic"] is True
    assert np.all(np.diff(demo.column("frame")) >= 1)


def test_a_reply_with_a_bad_crc_is_counted_and_skipped(simulator, roms, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE, faults=(("bad_crc", 8),)))
    summary = record_tracker_demo(_tracker(sim, roms), tmp_path / "demo-1.tsv", seconds=0.6)
    assert summary.sidecar["crc_errors"] == 1 and summary.clean_stop
    assert read_demo(tmp_path / "demo-1.tsv").meta["crc_errors"] == 1


def test_a_truncated_reply_ends_the_recording_as_a_lost_device(simulator, roms, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE, faults=(("truncate", 8),)))
    summary = record_tracker_demo(_tracker(sim, roms, read_timeout_s=0.3), tmp_path / "demo-1.tsv", seconds=5.0)
    assert not summary.clean_stop and "device lost" in summary.stop_reason
    demo = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert 1 <= len(demo.data) <= 8 and demo.meta["clean_stop"] is False


class JointStage(PoseRows):
    """A stage with one more column (the extension point of the pipeline), and one that breaks the layout."""

    columns = (*PoseRows.columns, "q1_rad")

    def __init__(self, broken=False):
        super().__init__(None)
        self.broken = broken

    def rows(self, batch):
        return [
            Row((*r.values, f.frame_number * 0.5) + ((1.0,) if self.broken else ()), r.tag)
            for f, r in zip(batch, super().rows(batch))
        ]


def _stop_after_rows(path: Path, rows: int, stop: threading.Event, bound_s: float = 60.0) -> None:
    """Set ``stop`` once ``path`` holds ``rows`` data rows (on a busy machine the first frames come
    late, so a fixed recording time may see none), or after ``bound_s`` so that a hang still ends."""
    end = time.monotonic() + bound_s
    while time.monotonic() < end:
        try:
            if path.read_bytes().count(b"\n") - 1 >= rows:
                break
        except FileNotFoundError:
            pass
        time.sleep(0.02)
    stop.set()


def test_a_stage_adds_columns_and_a_broken_stage_leaves_a_flagged_file(simulator, roms, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE))
    stop = threading.Event()
    pipeline = Pipeline(_tracker(sim, roms), JointStage(), clock=Clock.WALL)
    watcher = threading.Thread(target=_stop_after_rows, args=(tmp_path / "demo-1.tsv", 5, stop), daemon=True)
    watcher.start()
    result = pipeline.record(tmp_path / "demo-1.tsv", stop_event=stop)
    demo = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert demo.columns[-1] == "q1_rad" and result.clean_stop and len(demo.data) == result.n_rows > 0
    np.testing.assert_allclose(demo.column("q1_rad"), demo.column("frame") * 0.5)
    pipeline = Pipeline(_tracker(sim, roms), JointStage(broken=True), clock=Clock.WALL)
    result = pipeline.record(tmp_path / "demo-2.tsv", duration_s=30.0)  # the first frame ends it
    assert result.error is not None and "header has 13 columns" in result.error
    # the failed recording is kept and flagged, not deleted
    assert read_demo(tmp_path / "demo-2.tsv").meta["clean_stop"] is False


def test_recorder_argument_validation(roms):
    tracker = PolarisTracker(PolarisConfig(kind="vega", rom_files=roms))
    with pytest.raises(ValueError, match="duration_s: expected > 0"):
        record_tracker_demo(tracker, "x.tsv", seconds=-1.0)
    assert not math.isnan(tracker.rate_hz)


def test_offline_synthesis_matches_the_live_rows(simulator, roms, tmp_path):
    from study.sim.capi.offline import synthesize_tracker_demo

    config = ScenarioConfig(model="vicra", rate_hz=RATE, seed=23)
    truth = TrackerScenario(config)
    calibration = _calibration(tmp_path, truth)
    sim = simulator(config)
    record_tracker_demo(_tracker(sim, roms), tmp_path / "live.tsv", seconds=0.5, calibration=calibration)
    live = read_demo(tmp_path / "live.tsv", strict=True)
    frames = live.column("frame").astype(int)
    synthesize_tracker_demo(truth, tmp_path / "offline.tsv", frames, calibration=calibration, meta={"modality": "M2"})
    offline = read_demo(tmp_path / "offline.tsv", strict=True)
    assert offline.meta["synthetic"] is True and offline.meta["frame"] == "base"
    cols = [TRACKER_COLUMNS.index(c) for c in ("t_s", "x_mm", "y_mm", "z_mm", "valid", "frame")]
    np.testing.assert_allclose(offline.data[:, cols], live.data[:, cols], atol=0.01)
    demo = truth.demo_frames(1)
    assert len(demo) > 5 * RATE and demo.start == config.first_frame + round(config.rest_s * RATE)


def test_ctrl_c_of_the_recorder_ends_the_recording_cleanly(simulator, tmp_path):
    sim = simulator(ScenarioConfig(model="vicra", rate_hz=RATE))
    out = tmp_path / "demo-1.tsv"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    args = ["--host", "127.0.0.1", "--port", str(sim.port), "--rate", str(RATE), "--out", str(out), "--no-calibration"]
    proc = subprocess.Popen([sys.executable, "-m", "study", "record", "tracker", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    try:
        deadline = time.monotonic() + 120  # a bound for a recorder that never starts
        while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 11):
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    demo = read_demo(out, strict=True)
    assert demo.meta["clean_stop"] is True and demo.meta["stop_reason"] == "stopped (interrupted by the operator)"
    assert len(demo.data) == demo.meta["n_rows"] >= 10
