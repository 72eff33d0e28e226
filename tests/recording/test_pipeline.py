"""The recording pipeline: one place counts what is written, whatever moment the recording is stopped at."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from study.ar.stage import ArStageSpec
from study.calibration.store import CalibrationSet
from study.data import read_demo
from study.protocol import load_protocol
from study.recording import Clock, Pipeline, PipelineSpec, Placement, PoseRows, TipRows, record
from study.sim.rig import SimulatedRig, stylus_pose_from_tip
from study.sim.sources import ReplaySource, frames_from_motion, rig_calibration


@pytest.fixture(scope="module")
def proto():
    return load_protocol()


@pytest.fixture(scope="module")
def rig():
    return SimulatedRig.default()


def contour_frames(proto, rig, n=240, first=500, missing_every=0):
    tips = proto.contour.sample(n)
    rcm = np.asarray(proto.rcm.point_mm)
    dirs = (rcm - tips) / np.linalg.norm(rcm - tips, axis=1, keepdims=True)
    missing = np.zeros(n, dtype=bool)
    if missing_every:
        missing[::missing_every] = True
    return (
        frames_from_motion(
            tips, dirs, lambda p, d: stylus_pose_from_tip(p, d, rig), first_frame=first, missing=missing
        ),
        tips,
        missing,
    )


def assert_counts_agree(result, path):
    """The file's rows, the sidecar's n_rows and the result's per-row lists are one count."""
    table = read_demo(path)
    side = table.meta
    n = len(table.data)
    assert side["n_rows"] == n == result.n_rows
    assert len(result.frame_numbers) == len(result.host_time_s) == len(result.written_s) == n
    np.testing.assert_array_equal(table.column("frame").astype(int), np.asarray(result.frame_numbers, dtype=int))
    if n > 1:
        assert np.all(np.diff(result.written_s) >= 0)
    return n


def test_tip_rows_on_the_lockstep_clock_are_the_frames_with_t_s_from_frame_numbers(tmp_path, proto, rig):
    frames, tips, missing = contour_frames(proto, rig, n=50, missing_every=7)
    tip_frames = []
    for i, (f,) in enumerate(frames):
        pose = None
        if f.ok:
            pose = np.eye(4)
            pose[:3, 3] = tips[i]
        tip_frames.append([type(f)(f.frame_number, 0.0, "tip", pose, 0.1, f.status)])
    pipeline = Pipeline(ReplaySource(tip_frames, 20.0, speed=None), TipRows(), clock=Clock.LOCKSTEP, tool_id="tip")
    result = pipeline.record(tmp_path / "demo-1.tsv", {"modality": "M1"})
    assert result.clean_stop and result.stop_reason == "stopped: the end of the replay (50 frames)"
    table = read_demo(tmp_path / "demo-1.tsv", strict=True)
    np.testing.assert_allclose(table.t_s, np.arange(50) / 20.0, atol=1e-12)
    np.testing.assert_array_equal(table.valid, ~missing)
    np.testing.assert_allclose(table.points_mm[~missing], tips[~missing], atol=1e-9)
    assert table.meta["n_invalid"] == missing.sum()
    assert assert_counts_agree(result, tmp_path / "demo-1.tsv") == 50


def test_pose_rows_apply_eq_1_and_a_frame_limit_ends_the_recording(tmp_path, proto, rig):
    frames, tips, missing = contour_frames(proto, rig, n=60, missing_every=10)
    cal = CalibrationSet(rig.tip_in_stylus_mm, rig.tracker2base, rig.tracker2headset, {})
    pipeline = Pipeline(ReplaySource(frames, 60.0, speed=None), PoseRows(cal), clock=Clock.LOCKSTEP)
    result = pipeline.record(tmp_path / "demo-1.tsv", {"modality": "M2"}, n_frames=25)
    assert result.stop_reason == "stopped: end of the demonstration"
    table = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert table.meta["frame"] == "base" and table.meta["point"] == "tip"
    ok = ~missing[:25]
    np.testing.assert_allclose(table.points_mm[ok], tips[:25][ok], atol=1e-6)  # eq. (1) against the ground truth
    assert table.meta["first_frame"] == 500 and table.meta["last_frame"] == 524 and table.meta["frames_dropped"] == 0
    assert assert_counts_agree(result, tmp_path / "demo-1.tsv") == 25


@pytest.mark.parametrize("seed", range(4))
def test_in_process_stops_at_any_moment_keep_file_sidecar_and_result_equal(tmp_path, proto, rig, seed):
    """Stop a wall-clock recording at random moments (before the first frame, between frames, mid-write)."""
    rng = np.random.default_rng(seed)
    frames, *_ = contour_frames(proto, rig, n=400)
    spec = ArStageSpec(proto, rig_calibration(rig))
    for k in range(6):
        stop = threading.Event()
        counted: list[int] = []
        limit = int(rng.integers(0, 40))

        def on_frame(frame, counted=counted, limit=limit, stop=stop):
            counted.append(frame.frame_number)
            if len(counted) >= limit:
                stop.set()  # from the stage thread: the stop lands between two rows

        if limit == 0:
            stop.set()  # before the source is even connected
        pipeline = Pipeline(ReplaySource(frames, 400.0), spec.build(on_frame=on_frame), clock=Clock.WALL)
        path = tmp_path / f"demo-{seed}-{k}.tsv"
        result = pipeline.record(path, {"modality": "M2"}, stop_event=stop)
        assert result.clean_stop
        assert_counts_agree(result, path)


@pytest.mark.slow
def test_capture_process_stopped_at_many_moments_reports_exactly_the_rows_of_its_file(tmp_path, proto, rig):
    """The child's per-row report, the sidecar's n_rows and the file agree however the stop falls
    (issue: one row off)."""
    frames, *_ = contour_frames(proto, rig, n=300)
    stage = ArStageSpec(proto, rig_calibration(rig))
    moments = [0, 1, 2, 5, 17, 60]  # frames forwarded to this process before the operator's stop
    rows = []
    for i, limit in enumerate(moments):
        stop = threading.Event()
        seen: list[int] = []
        if limit == 0:
            stop.set()  # right after start: before the child has connected

        def on_frame(frame, seen=seen, limit=limit, stop=stop):
            seen.append(frame.frame_number)
            if len(seen) >= limit:
                stop.set()

        spec = PipelineSpec(ReplaySource(frames, 120.0), stage, clock=Clock.WALL)
        path = tmp_path / f"demo-{i + 1}.tsv"
        result = record(
            spec,
            path,
            {"modality": "M2"},
            placement=Placement.CHILD,
            stop_event=stop,
            on_frame=on_frame,
            start_timeout_s=120.0,
        )
        assert result.error is None and result.exit_code == 0 and result.clean_stop
        assert result.sidecar["capture"].startswith("own process")
        rows.append(assert_counts_agree(result, path))
    assert rows[-1] >= moments[-1] - 1  # the child recorded at least the frames it had forwarded
