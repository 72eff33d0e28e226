"""LWR 4+ model: the one-pass chain against the foundation frames, numerical Jacobians, hand values."""

from __future__ import annotations

import numpy as np
import pytest

from study.robot import LWR4, chain_state
from study.robot.kinematics import WRIST_TO_FLANGE_M, arm_frames_mm, chain_floats, tip_and_wrist_jacobians

L = 0.3


@pytest.fixture(scope="module")
def robot() -> LWR4:
    return LWR4(L)


def _random_qs(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n, 7)) * LWR4.position_limits_rad


def test_chain_state_matches_link_frames(robot):
    for q in _random_qs(25):
        lf = robot.link_frames(q)
        st = chain_state(q, L)
        np.testing.assert_allclose(st.joint_positions_m, lf.joint_positions_m, atol=1e-12)
        np.testing.assert_allclose(st.joint_axes, lf.joint_axes_in_base, atol=1e-12)
        np.testing.assert_allclose(st.flange_rotation, lf.flange2base[:3, :3], atol=1e-12)
        np.testing.assert_allclose(st.tip_m, robot.tool_tip(q), atol=1e-12)
        np.testing.assert_allclose(st.axis, robot.tool_axis(q), atol=1e-12)
        np.testing.assert_allclose(st.wrist_m, robot.wrist_point(q), atol=1e-12)


def test_hand_computed_configurations(robot):
    # A2 at +90 deg about -y: the whole arm lies horizontal along -x at shoulder height
    q = np.radians([0, 90, 0, 0, 0, 0, 0])
    reach = 0.20 + 0.20 + 0.20 + 0.19 + 0.078 + L
    np.testing.assert_allclose(robot.tool_tip(q), [-reach, 0.0, 0.3105], atol=1e-12)
    np.testing.assert_allclose(robot.tool_axis(q), [-1.0, 0.0, 0.0], atol=1e-12)
    # A4 at +90 deg about +y: upper arm vertical, forearm along +x from the elbow at 0.7105 m
    q = np.radians([0, 0, 0, 90, 0, 0, 0])
    np.testing.assert_allclose(robot.tool_tip(q), [0.39 + 0.078 + L, 0.0, 0.7105], atol=1e-12)
    np.testing.assert_allclose(robot.wrist_point(q), [0.39, 0.0, 0.7105], atol=1e-12)
    # A1 turns that by 90 deg about +z: forearm along +y
    q = np.radians([90, 0, 0, 90, 0, 0, 0])
    np.testing.assert_allclose(robot.tool_tip(q), [0.0, 0.39 + 0.078 + L, 0.7105], atol=1e-12)


def test_wrist_flange_tip_on_one_line(robot):
    for q in _random_qs(10, seed=2):
        st = chain_state(q, L)
        np.testing.assert_allclose(st.tip_m - robot.wrist_to_tip_m * st.axis, st.wrist_m, atol=1e-12)
    assert robot.wrist_to_tip_m == pytest.approx(L + WRIST_TO_FLANGE_M)


def _numerical(f, q, h=1e-6):
    cols = []
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        cols.append((f(q + dq) - f(q - dq)) / (2 * h))
    return np.column_stack(cols)


def test_jacobians_against_numerical_differentiation(robot):
    for q in _random_qs(8, seed=3):
        st = chain_state(q, L)
        np.testing.assert_allclose(st.tip_jacobian(), _numerical(robot.tool_tip, q), atol=1e-8)
        np.testing.assert_allclose(st.wrist_jacobian(), _numerical(robot.wrist_point, q), atol=1e-8)
        np.testing.assert_allclose(robot.jacobian(q)[:3], _numerical(robot.tool_tip, q), atol=1e-8)
        # d(axis)/dq_i = omega_i x axis with omega_i the joint axis column
        w = st.rotation_jacobian()
        d_axis = np.cross(w.T, st.axis).T
        np.testing.assert_allclose(d_axis, _numerical(robot.tool_axis, q), atol=1e-8)


def test_state_validates_q(robot):
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        robot.state(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        robot.state(np.full(7, np.nan))


def test_the_controllers_jacobian_pair_from_floats_against_numerical_differentiation(robot):
    """chain_floats and tip_and_wrist_jacobians (the reproduction loop's kinematics) against the frames."""
    for q in _random_qs(8, seed=5):
        positions, axes, rotation, tip, axis = chain_floats(q.tolist(), L)
        lf = robot.link_frames(q)
        np.testing.assert_allclose(np.reshape(positions, (7, 3)), lf.joint_positions_m, atol=1e-12)
        np.testing.assert_allclose(np.reshape(axes, (7, 3)), lf.joint_axes_in_base, atol=1e-12)
        np.testing.assert_allclose(np.reshape(rotation, (3, 3)), lf.flange2base[:3, :3], atol=1e-12)
        np.testing.assert_allclose(tip, robot.tool_tip(q), atol=1e-12)
        np.testing.assert_allclose(axis, robot.tool_axis(q), atol=1e-12)
        J, Jw = tip_and_wrist_jacobians(positions, axes, axis, robot.wrist_to_tip_m)
        np.testing.assert_allclose(J, _numerical(robot.tool_tip, q), atol=1e-8)
        np.testing.assert_allclose(Jw, _numerical(robot.wrist_point, q), atol=1e-8)


def test_arm_frames_mm_match_link_frames(robot):
    for q in _random_qs(25, seed=3):
        lf = robot.link_frames(q)
        frames = arm_frames_mm(q.tolist(), L)
        assert frames.shape == (9, 4, 4)
        expected = np.concatenate([lf.joint2base, lf.flange2base[None], lf.flange2base[None]])
        expected[:, :3, 3] *= 1000.0
        expected[8, :3, 3] = robot.tool_tip(q) * 1000.0
        np.testing.assert_allclose(frames[:, :3, :3], expected[:, :3, :3], rtol=0, atol=1e-14)
        np.testing.assert_allclose(frames[:, :3, 3], expected[:, :3, 3], rtol=0, atol=1e-11)  # mm
        np.testing.assert_array_equal(frames[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (9, 1)))
