"""The M1 stage's rows: forward kinematics of the measured joints, the same numbers from any frame."""

from __future__ import annotations

import math

import numpy as np

from study.devices.base import FrameStatus, PoseFrame
from study.devices.fri.codec import FriQuality, FriState, MsrData, pack_msr, unpack_msr
from study.devices.fri.remote import Measurement
from study.devices.fri.source import FriFrame
from study.geometry import quaternion_from_matrix
from study.recording.robot import NON_FINITE_TAG, RobotRows
from study.robot.kinematics import LWR4

TOOL_MM = 212.5


def _joints(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.uniform(-2.0, 2.0, size=(n, 7)).astype(np.float32).astype(np.float64)  # as the wire carries them
    q[5, 2] = np.nan
    q[9, 6] = np.inf
    return q


def _fri_frame(k: int, q: np.ndarray) -> FriFrame:
    m = MsrData(send_seq=k, state=FriState.CMD, quality=FriQuality.OK, timestamp_s=0.005 * k)
    m.desired_msr_sample_time_s = 0.005
    m.msr_jnt_pos = q
    return FriFrame.of(Measurement(unpack_msr(pack_msr(m)), 1000 + k, 50.0 + 0.005 * k))


def _device_time_s(k: int) -> float:
    return float(np.float32(0.005 * k))  # the KRC's time stamp is a float32 on the wire


def _pose_frame(k: int, q: np.ndarray) -> PoseFrame:
    return PoseFrame(1000 + k, 50.0 + 0.005 * k, "flange", None, 2.0, FrameStatus.OK, _device_time_s(k), q.copy())


def _expected(k: int, q: np.ndarray, robot: LWR4) -> tuple[tuple[float, ...], str]:
    """The row by the arm model's 4x4 frames (an independent chain) and the quaternion of a matrix."""
    tail = (1000 + k, *q.tolist(), _device_time_s(k), 2, 50.0 + 0.005 * k)
    if not np.isfinite(q).all():
        return (*(math.nan,) * 7, 0, *tail), NON_FINITE_TAG
    tip = robot.tool_tip(q) * 1000.0
    quat = quaternion_from_matrix(robot.flange_pose(q)[:3, :3])
    return (*tip.tolist(), *np.asarray(quat).tolist(), 1, *tail), "ok"


def test_rows_of_fri_frames_and_of_plain_frames_are_the_same_and_the_arm_models(tmp_path):
    rng = np.random.default_rng(7)
    joints = _joints(rng, 40)
    robot = LWR4(TOOL_MM / 1000.0)
    from_fri, from_plain = RobotRows(TOOL_MM), RobotRows(TOOL_MM)
    rows_fri = from_fri.rows([_fri_frame(k, q) for k, q in enumerate(joints)])
    rows_plain = [from_plain.rows([_pose_frame(k, q)])[0] for k, q in enumerate(joints)]
    for k, q in enumerate(joints):
        values, tag = _expected(k, q, robot)
        for row in (rows_fri[k], rows_plain[k]):
            assert row.tag == tag
            assert len(row.values) == len(RobotRows.columns)
            np.testing.assert_allclose(np.array(row.values, dtype=float), values, rtol=0, atol=1e-9, equal_nan=True)
        # one stage, whatever the frame: the very same numbers
        assert np.array(rows_fri[k].values).tobytes() == np.array(rows_plain[k].values).tobytes()
    tips = np.array([r.values[:3] for r in rows_fri if r.tag == "ok"])
    path = float(np.linalg.norm(np.diff(tips, axis=0), axis=1).sum())
    assert math.isclose(from_fri.stats.tool_path_mm, path, rel_tol=1e-12)
    assert from_fri.stats.tool_path_mm == from_plain.stats.tool_path_mm


def test_joints_whose_sum_overflows_are_finite_and_the_row_valid():
    q = np.array([1.7e308, 1.7e308, 0.0, 0.0, 0.0, 0.0, 0.0])  # no arm reaches there; the check still says finite
    (row,) = RobotRows(TOOL_MM).rows([_pose_frame(0, q)])
    assert row.tag == "ok" and row.values[7] == 1
