"""Simulated procedures: the robot model, the Vicra volume, and the whole calibration.json round trip."""

from __future__ import annotations

import numpy as np
import pytest

from study.calibration import tip2base, tip_in_base
from study.calibration.store import load_calibration
from study.protocol import load_protocol
from study.robot.kinematics import LWR4, SOFT_LIMITS_RAD
from study.sim.calibration_procedures import (
    REFERENCE_MARKERS_MM,
    flange_poses_mm,
    in_vicra_volume,
    observe_tool,
    run_simulated_calibration,
    simulate_hand_eye,
)
from study.sim.rig import SimulatedRig, stylus_pose_from_tip

RIG = SimulatedRig.default()


def test_batch_forward_kinematics_matches_the_robot_model():
    q = np.random.default_rng(0).uniform(-SOFT_LIMITS_RAD, SOFT_LIMITS_RAD, size=(20, 7))
    robot = LWR4()
    expected = np.array([robot.flange_pose(qi) for qi in q])
    expected[:, :3, 3] *= 1000.0
    np.testing.assert_allclose(flange_poses_mm(q), expected, atol=1e-9)


def test_hand_eye_configurations_spread_in_the_box_inside_the_vicra_volume():
    d = simulate_hand_eye(np.random.default_rng(1), RIG, n_poses=50, n_validation=8)
    p = np.concatenate([d.tcp2base, d.validation_tcp2base])[:, :3, 3]
    center, half = np.array([-200.0, 450.0, 350.0]), np.array([300.0, 250.0, 250.0])
    assert np.all(np.abs(p - center) <= half + 1e-9)
    assert np.all(np.ptp(p, axis=0) > 0.6 * 2 * half)  # spread over most of the box
    ref_true = RIG.base2tracker @ d.tcp2base @ RIG.ref2tcp
    assert in_vicra_volume(ref_true[:, :3, 3]).all()
    for q, T in zip(d.q_rad, d.tcp2base):
        np.testing.assert_allclose(LWR4().flange_pose(q)[:3, 3] * 1000.0, T[:3, 3], atol=1e-9)
    # the tracker sees the true pose within the noise
    err = np.linalg.norm(d.ref2tracker[:, :3, 3] - ref_true[:, :3, 3], axis=1)
    assert 0.02 < np.sqrt(np.mean(err**2)) < 0.4


def test_observe_tool_without_noise_is_exact_and_noise_has_the_requested_rms():
    rng = np.random.default_rng(2)
    T = np.tile(np.eye(4), (400, 1, 1))
    T[:, :3, 3] = [0.0, 0.0, -900.0]
    np.testing.assert_allclose(observe_tool(T, REFERENCE_MARKERS_MM, 0.0, rng), T, atol=1e-9)
    obs = observe_tool(T, REFERENCE_MARKERS_MM, 0.25, rng)
    # the fitted sphere positions scatter with 0.25 mm RMS reduced by the fit's 6 dof: sqrt((3k-6)/3k)
    fitted = np.einsum("nij,kj->nki", obs[:, :3, :3], REFERENCE_MARKERS_MM) + obs[:, None, :3, 3]
    truth = REFERENCE_MARKERS_MM + [0.0, 0.0, -900.0]
    rms = np.sqrt(np.mean(np.sum((fitted - truth) ** 2, axis=2)))
    assert rms == pytest.approx(0.25 * np.sqrt(6 / 12), rel=0.1)


def test_run_simulated_calibration_writes_a_loadable_accepted_calibration(tmp_path):
    proto = load_protocol()
    path = tmp_path / "sub-01" / "calibration.json"
    # an exact robot model (no joint zero-offset errors): the chain must then match the rig's truth;
    # the default's kinematic error (the paper's 1.9 mm validation error) is tested in tests/sim
    summary = run_simulated_calibration(path, proto, np.random.default_rng(0), kinematic_error_deg=0.0)
    cal = load_calibration(path)
    assert set(cal.sections) == {"format_version", "pivot", "hand_eye", "headset"}
    assert all(summary[s]["accepted"] and summary[s]["synthetic"] for s in ("pivot", "hand_eye", "headset"))
    assert summary["pivot"]["n_poses"] == proto.calibration.pivot_poses
    assert summary["hand_eye"]["validation"]["n"] == proto.calibration.validation_positions
    assert np.linalg.norm(cal.tip_in_stylus_mm - RIG.tip_in_stylus_mm) < 0.2
    assert summary["hand_eye"]["truth_error"]["translation_mm"] < 0.5
    assert summary["headset"]["truth_error"]["rotation_deg"] < 1.0
    # eq. (1) through the stored calibration puts the probe tip where it really is
    true_tip = np.array([-334.3, 523.5, 104.8])
    stylus2tracker = stylus_pose_from_tip(true_tip, [0.2, 0.3, 0.93], RIG)
    tip = tip_in_base(cal.tracker2base, stylus2tracker, cal.tip_in_stylus_mm)
    assert np.linalg.norm(tip - true_tip) < 1.0
    np.testing.assert_allclose(tip2base(cal.tracker2base, stylus2tracker, cal.tip_in_stylus_mm)[:3, 3], tip, atol=1e-9)


def test_joint_offset_errors_raise_the_validation_error_to_the_papers_size():
    from study.calibration import eye_to_hand, validate_hand_eye

    medians = []
    for k in (0.0, 0.15):
        d = simulate_hand_eye(np.random.default_rng(7), RIG, kinematic_error_deg=k)
        r = eye_to_hand(d.tcp2base, d.ref2tracker)
        medians.append(
            validate_hand_eye(r.tracker2base, r.ref2tcp, d.validation_tcp2base, d.validation_ref2tracker).median_mm
        )
    assert medians[0] < 0.4
    assert 0.7 < medians[1] < 4.0
