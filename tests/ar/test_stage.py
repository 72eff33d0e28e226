"""The AR stage in the recording pipeline on a replayed tracker stream: recording, verdicts, stream, a drop-out."""

from __future__ import annotations

import time

import numpy as np
import pyigtl
import pytest

from study.ar.feasibility import FeasibilityLimits, RcmEvaluator
from study.ar.server import HeadsetServer
from study.ar.stage import ArStage, _quaternion
from study.data import read_demo
from study.devices.base import FrameStatus, PoseFrame
from study.errors import DeviceError, StudyError
from study.geometry import matrix_from_quaternion, quaternion_from_matrix
from study.recording import Clock, Pipeline
from study.robot.kinematics import LWR4
from study.sim.rig import stylus_pose_from_tip
from study.sim.sources import ReplaySource, frames_from_motion, rig_calibration


def wall_pipeline(source, evaluator, headset_frames, server=None, **stage_kwargs):
    stage = ArStage(evaluator, headset_frames, server.publish if server is not None else None, **stage_kwargs)
    return Pipeline(source, stage, clock=Clock.WALL)


def scripted_stream(proto, rig, n_good=40):
    """Frames: n_good on the contour aimed at the RCM, 10 out of reach, 5 occluded, 10 on the contour again."""
    rcm = proto.rcm.point_mm
    good = proto.contour.sample(n_good + 10)
    far = np.repeat((rcm + [0.0, 700.0, -900.0])[None], 10, axis=0)
    gap = np.repeat(good[:1], 5, axis=0)
    tips = np.concatenate([good[:n_good], far, gap, good[n_good:]])
    dirs = (rcm - tips) / np.linalg.norm(rcm - tips, axis=1, keepdims=True)
    missing = np.zeros(len(tips), dtype=bool)
    missing[n_good + 10 : n_good + 15] = True
    expect = np.array([1] * n_good + [0] * 10 + [0] * 5 + [1] * 10)
    frames = frames_from_motion(
        tips, dirs, lambda p, d: stylus_pose_from_tip(p, d, rig), first_frame=100, missing=missing
    )
    return frames, tips, missing, expect


def test_recorded_m2_demo_carries_joints_and_feasibility(tmp_path, proto, rig, evaluator, headset_frames):
    frames, tips, missing, expect = scripted_stream(proto, rig)
    server = HeadsetServer(port=0).start()
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.port)
    try:
        loop = wall_pipeline(ReplaySource(frames, 60.0), evaluator, headset_frames, server, keep_latency=True)
        path = tmp_path / "sub-01" / "M2" / "demo-1.tsv"
        side = loop.record(
            path, {"modality": "M2", "source_device": "replay", "rate_hz": 60.0, "synthetic": True}
        ).sidecar
        state = client.wait_for_message("ArState", timeout=2.0)
        loop.stop()
    finally:
        client.stop()
        server.stop()
    assert side["clean_stop"] is True
    assert side["n_rows"] == len(frames)
    table = read_demo(path, strict=True)
    assert table.columns[:4] == ("t_s", "x_mm", "y_mm", "z_mm")
    np.testing.assert_array_equal(table.column("frame"), np.arange(100, 100 + len(frames)))
    np.testing.assert_allclose(table.t_s, np.arange(len(frames)) / 60.0, atol=1e-6)  # by the frame numbers
    valid = table.column("valid") > 0.5
    np.testing.assert_array_equal(valid, ~missing)
    np.testing.assert_allclose(table.points_mm[valid], tips[valid], atol=1e-5)  # eq. (1) vs ground truth
    feasible = table.column("feasible")
    solved = np.isfinite(feasible)
    # a frame that came while the stage was busy is recorded unsolved, and the sidecar counts it
    assert solved.sum() >= 1 and (~solved).sum() == side["feasibility"]["by_status"].get("not_evaluated", 0)
    np.testing.assert_array_equal(feasible[solved], expect[solved])
    # the recorded joints put the instrument tip on the recorded probe tip, for every feasible row
    robot = LWR4(tool_length_m=proto.tool.shaft_length_mm / 1000.0)
    q = np.column_stack([table.column(f"q{i}_rad") for i in range(1, 8)])
    for row in np.flatnonzero(feasible == 1):
        np.testing.assert_allclose(robot.tool_tip(q[row]) * 1000.0, table.points_mm[row], atol=0.01)
    assert np.all(np.isnan(q[missing]))
    assert side["feasibility"]["n_feasible"] == int(np.sum(feasible == 1))
    assert side["feasibility"]["fraction_feasible"] == pytest.approx(np.sum(feasible == 1) / np.sum(solved & valid))
    assert loop.stats.frames_received == len(frames)
    assert state is not None and state.string.split()[0] == "feasible"  # the last frames are on the contour


class DroppingSource:
    """A source whose cable is pulled after ``n`` frames."""

    def __init__(self, frames, n):
        self.inner = ReplaySource(frames, 200.0)
        self.n = n

    def connect(self):
        self.inner.connect()

    def read(self, timeout_s=1.0):
        if self.n == 0:
            raise DeviceError("Polaris stopped answering (simulated cable pull)")
        self.n -= 1
        return self.inner.read(timeout_s)

    def close(self):
        self.inner.close()


def test_tracker_drop_out_keeps_the_rows(tmp_path, proto, rig, evaluator, headset_frames):
    frames, *_ = scripted_stream(proto, rig)
    loop = wall_pipeline(DroppingSource(frames, 12), evaluator, headset_frames)
    path = tmp_path / "demo-1.tsv"
    result = loop.record(path, {"modality": "M2"}, duration_s=5.0)
    side = result.sidecar
    loop.stop()
    assert result.error is not None and "cable pull" in result.error
    assert side["clean_stop"] is False
    assert "device lost" in side["stop_reason"] and "cable pull" in side["stop_reason"]
    table = read_demo(path, strict=True)
    assert len(table.data) == 12
    assert isinstance(loop.error, DeviceError)


def test_only_one_recording_at_a_time(tmp_path, proto, rig, evaluator, headset_frames):
    frames, *_ = scripted_stream(proto, rig)
    loop = wall_pipeline(ReplaySource(frames, 60.0), evaluator, headset_frames)
    loop.open(tmp_path / "demo-1.tsv")
    with pytest.raises(StudyError, match="already recording to .*demo-1.tsv"):
        loop.open(tmp_path / "demo-2.tsv")
    result = loop.close_recording()
    assert result.n_rows == 0 and result.clean_stop is True
    assert loop.close_recording() is None


def test_replay_source_stamps_and_ends():
    f = PoseFrame(1, 0.0, "probe", np.eye(4), 0.1, FrameStatus.OK)
    src = ReplaySource([[f], [f]], 100.0)
    with pytest.raises(DeviceError, match="not connected"):
        src.read()
    src.connect()
    a, b = src.read()[0], src.read()[0]
    assert b.host_time_s - a.host_time_s >= 0.005  # paced at 100 Hz: never early (late only on a busy PC)
    with pytest.raises(DeviceError, match="the end of the replay"):
        src.read()


def test_replayed_simulated_participant_demo(tmp_path, proto, rig, evaluator, headset_frames):
    """The path `study demo` takes for M2: a simulated participant, every frame solved, streamed and recorded."""
    from study.sim.participant import ParticipantTraits, demonstrate
    from study.sim.sources import simulated_probe_frames

    rng = np.random.default_rng(5)
    motion = demonstrate(proto.contour.sample(300), proto.rcm.point_mm, ParticipantTraits(), "ar_assisted", rng)
    frames = simulated_probe_frames(motion, rig, proto.tracker.rate_hz, rng, noise_rms_mm=proto.tracker.noise_rms_mm)
    with HeadsetServer(port=0) as server:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.port)
        try:
            for _ in range(200):  # the client connects in its own thread
                if server.n_clients == 1:
                    break
                time.sleep(0.01)
            assert server.n_clients == 1
            stage = ArStage(evaluator, headset_frames, server.publish)
            loop = Pipeline(ReplaySource(frames, proto.tracker.rate_hz, speed=None), stage, clock=Clock.LOCKSTEP)
            side = loop.record(tmp_path / "demo-1.tsv", {"modality": "M2", "synthetic": True}).sidecar
            # the client reads in its own thread: take its messages in order until the newest frame's
            state, last = None, frames[-1][0].frame_number
            while (msg := client.wait_for_message("ArState", timeout=2.0)) is not None:
                state = msg
                if _frame_of(state) == last:
                    break
        finally:
            client.stop()
    table = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert len(table.data) == len(frames) == side["n_rows"]
    np.testing.assert_allclose(np.diff(table.t_s), 1.0 / proto.tracker.rate_hz, atol=1e-6)
    feasible = table.column("feasible")
    assert np.all(np.isfinite(feasible))  # every frame solved
    # the probe's wobble sometimes carries its shaft more than 10 mm off the port; most samples are feasible
    assert side["feasibility"]["fraction_feasible"] > 0.5
    t_true = np.arange(len(frames)) / proto.tracker.rate_hz
    tip_true, _ = motion.at(t_true)
    err = np.linalg.norm(table.points_mm - tip_true, axis=1)
    assert np.sqrt(np.mean(err**2)) == pytest.approx(proto.tracker.noise_rms_mm, rel=0.25)  # only the tracker noise
    assert state is not None and _frame_of(state) == frames[-1][0].frame_number


def _frame_of(state):
    return int(state.string.split("frame=")[1].split()[0])


class FlakySource:
    """Every third read is a corrupted reply (CRC error); ``always_bad`` makes every read one."""

    def __init__(self, frames, always_bad=False):
        self.inner = ReplaySource(frames, 200.0)
        self.n = 0
        self.always_bad = always_bad

    def connect(self):
        self.inner.connect()

    def read(self, timeout_s=1.0):
        from study.devices.ndi_capi import CapiCrcError

        self.n += 1
        if self.always_bad or self.n % 3 == 0:
            raise CapiCrcError("a reply failed its CRC check")
        return self.inner.read(timeout_s)

    def close(self):
        self.inner.close()


def test_crc_errors_cost_single_frames_only(tmp_path, proto, rig, evaluator, headset_frames):
    frames, *_ = scripted_stream(proto, rig)
    loop = wall_pipeline(FlakySource(frames[:30]), evaluator, headset_frames)
    side = loop.record(tmp_path / "demo-1.tsv", duration_s=5.0).sidecar
    loop.stop()
    assert loop.error is None and side["clean_stop"] is True
    assert side["n_rows"] == 30 and loop.stats.read_errors == 15  # reads 3, 6, ..., 45 of the 46

    loop = wall_pipeline(FlakySource(frames, always_bad=True), evaluator, headset_frames)
    side = loop.record(tmp_path / "demo-2.tsv", duration_s=5.0).sidecar
    loop.stop()
    assert side["clean_stop"] is False and "5 corrupted replies in a row" in side["stop_reason"]


def test_streaming_goes_on_between_recordings_until_the_operator_stops(tmp_path, proto, rig, evaluator, headset_frames):
    import threading

    frames, *_ = scripted_stream(proto, rig)
    loop = wall_pipeline(ReplaySource(frames * 3, 60.0), evaluator, headset_frames)
    loop.start()
    try:
        stop = threading.Event()
        n_before = loop.stats.frames_received
        timer = threading.Timer(0.5, stop.set)  # the operator presses stop after half a second
        timer.start()
        result = loop.record(tmp_path / "demo-1.tsv", {"participant_id": "sub-01", "modality": "M2"}, stop_event=stop)
        timer.join()
        assert loop.running  # streaming goes on between demonstrations
    finally:
        loop.stop()
    table = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert (
        table.clean_stop
        and table.meta["participant_id"] == "sub-01"
        and table.meta["stop_reason"] == "stopped by the operator"
    )
    assert len(table.data) == result.n_rows == len(result.frame_numbers) > 0
    assert loop.stats.frames_received > n_before
    with pytest.raises(StudyError, match="lock-step pipeline runs only inside record"):
        Pipeline(ReplaySource(frames, 60.0), ArStage(evaluator, headset_frames), clock=Clock.LOCKSTEP).start()


def test_a_solver_that_falls_behind_skips_solves_but_records_every_frame(
    tmp_path, proto, rig, evaluator, headset_frames
):
    import time as _time

    frames, tips, missing, _ = scripted_stream(proto, rig)
    # a slow consumer (20 ms per solved frame) behind a 200 Hz source: frames pile up between solves
    loop = wall_pipeline(ReplaySource(frames, 200.0), evaluator, headset_frames, on_frame=lambda f: _time.sleep(0.02))
    side = loop.record(tmp_path / "demo-1.tsv", {"modality": "M2"}).sidecar
    loop.stop()
    table = read_demo(tmp_path / "demo-1.tsv", strict=True)
    assert side["clean_stop"] and len(table.data) == len(frames)  # nothing measured was lost
    np.testing.assert_array_equal(table.column("frame"), np.arange(100, 100 + len(frames)))
    valid = table.column("valid") > 0.5
    np.testing.assert_allclose(table.points_mm[valid], tips[valid], atol=1e-5)
    not_solved = np.isnan(table.column("feasible"))
    assert loop.stage.stats.frames_skipped == not_solved.sum() > len(frames) // 2
    assert side["feasibility"]["by_status"]["not_evaluated"] == not_solved.sum()


def test_ar_stream_service_streams_and_records(tmp_path, proto, rig):
    from study.ar.stream import ArStream

    frames, *_ = scripted_stream(proto, rig)
    with ArStream(ReplaySource(frames * 4, 60.0), proto, rig_calibration(rig), port=0) as stream:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", stream.port)
        try:
            side = stream.record(tmp_path / "demo-1.tsv", {"modality": "M2"}, duration_s=0.5).sidecar
            msg = client.wait_for_message("RobotBase", timeout=2.0)
        finally:
            client.stop()
    assert side["clean_stop"] and side["calibration"] == "ground truth (simulated)"
    assert msg is not None
    base2headset = rig.tracker2headset @ np.linalg.inv(rig.tracker2base)
    np.testing.assert_allclose(
        np.array(msg.matrix)[:3, 3] * 1000.0, base2headset[:3, 3], atol=0.05
    )  # metres on the wire
    assert not stream.pipeline.running and stream.server.n_clients == 0
    assert side["n_rows"] == 30  # 0.5 s of tracker time at 60 Hz


def test_the_rows_quaternion_is_scipys_to_the_bit():
    rng = np.random.default_rng(4)
    half_turns = [np.diag(d) for d in ([1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0])]
    rotations = [np.eye(3), *half_turns] + [
        matrix_from_quaternion(rng.normal(size=4)) @ matrix_from_quaternion(rng.normal(size=4)) for _ in range(3000)
    ]
    for R in rotations:
        pose = np.eye(4)
        pose[:3, :3] = R
        assert np.array(_quaternion(pose)).tobytes() == quaternion_from_matrix(R).tobytes()
    skewed = np.eye(4)
    skewed[:3, :3] = rotations[5] * 1.001  # scipy orthogonalises it first: so must the row
    np.testing.assert_array_equal(_quaternion(skewed), quaternion_from_matrix(skewed[:3, :3]))


def test_a_lazily_packed_frame_is_the_eagerly_packed_one(proto, rig, headset_frames):
    frames, _, _, _ = scripted_stream(proto, rig, n_good=10)
    eager, lazy = [], []
    stages = [
        ArStage(RcmEvaluator(FeasibilityLimits.from_protocol(proto), rig.tracker2base, rig.tip_in_stylus_mm),
                headset_frames, out.append, pack_lazily=out is lazy)
        for out in (eager, lazy)
    ]  # fmt: skip
    for stage in stages:
        stage._wall_minus_mono = 1.7e9  # the same time stamps for both
        for read in frames:
            stage.rows(read)
    assert len(eager) == len(lazy) == len(frames)
    assert all(isinstance(b, bytes) for b in eager) and all(callable(pack) for pack in lazy)
    assert [pack() for pack in lazy] == eager
