"""RCM distance (eq. 17) and the RCM-constrained configuration solver, checked by forward kinematics."""

from __future__ import annotations

import re

import numpy as np
import pytest

from study.robot import RcmStatus, rcm_distance, solve_rcm_ik
from study.robot.rcm import line_distance_floats as _line_distance


def _point_line_distance(p, a, d):
    """Independent reference: |(p - a) - ((p - a).d) d| for unit d."""
    d = d / np.linalg.norm(d)
    v = p - a
    return np.linalg.norm(v - np.dot(v, d) * d)


def test_rcm_distance_hand_values():
    assert rcm_distance([0, 0, 0], [1, 0, 5], [0, 0, 1]) == pytest.approx(1.0)
    assert rcm_distance([0, 0, 0], [1, 0, 5], [0, 0, 7]) == pytest.approx(1.0)  # axis need not be unit
    assert rcm_distance([0, 0, 0], [3, 4, 0], [1, 0, 0]) == pytest.approx(4.0)
    assert rcm_distance([1, 1, 1], [1, 1, 9], [0, 0, -1]) == pytest.approx(0.0)


def test_rcm_distance_vectorised_against_reference():
    rng = np.random.default_rng(4)
    rcm = rng.normal(size=(50, 3))
    tip = rng.normal(size=(50, 3))
    axis = rng.normal(size=(50, 3))
    got = rcm_distance(rcm, tip, axis)
    assert got.shape == (50,)
    want = [_point_line_distance(r, t, a) for r, t, a in zip(rcm, tip, axis)]
    np.testing.assert_allclose(got, want, atol=1e-12)
    # one RCM against many samples broadcasts
    assert rcm_distance(rcm[0], tip, axis).shape == (50,)


def test_rcm_distance_rejects_bad_input():
    with pytest.raises(ValueError, match="non-zero"):
        rcm_distance([0, 0, 0], [1, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match=r"shape \(3,\) or \(n, 3\)"):
        rcm_distance([0, 0], [1, 0, 0], [0, 0, 1])


def _check_solution(res, target, rcm, robot, tol=1e-6):
    """Re-derive the errors from q with the foundation forward kinematics."""
    tip = robot.tool_tip(res.q)
    axis = robot.tool_axis(res.q)
    assert np.linalg.norm(tip - target) < tol
    assert _point_line_distance(rcm, tip, axis) < tol
    assert robot.within_limits(res.q)
    assert res.tip_error_m == pytest.approx(np.linalg.norm(tip - target), abs=1e-12)
    assert res.insertion_depth_m == pytest.approx(np.linalg.norm(target - rcm), abs=1e-6)


def test_contour_is_feasible_from_home_with_warm_starts(proto, robot):
    rcm = proto.rcm.point_mm / 1000.0
    contour = proto.contour.sample(120) / 1000.0
    q = np.radians(proto.robot.home_deg)
    first = solve_rcm_ik(contour[0], rcm, q, robot)
    assert first.status is RcmStatus.FEASIBLE and first.feasible and first.message == ""
    q = first.q
    for target in contour:
        res = solve_rcm_ik(target, rcm, q, robot)
        assert res.feasible, res.message
        _check_solution(res, target, rcm, robot)
        assert res.iterations <= 4  # warm start: a few Newton steps
        # about 1.5 mm between samples: the configuration moves by a fraction of a degree
        assert np.max(np.abs(res.q - q)) < np.radians(2.0)
        q = res.q


def test_recovers_a_known_configuration(robot):
    """A configuration built by hand: its tip and a point on its shaft become target and RCM."""
    q_true = np.radians([-50.0, 35.0, 10.0, -75.0, 5.0, 60.0, 20.0])
    tip = robot.tool_tip(q_true)
    rcm = tip - 0.12 * robot.tool_axis(q_true)
    res = solve_rcm_ik(tip, rcm, q_true + np.radians([4, -3, 5, 3, -4, 5, 0]), robot)
    assert res.feasible
    _check_solution(res, tip, rcm, robot)
    # warm-started from q_true itself, the answer is q_true (no motion in the free directions)
    res = solve_rcm_ik(tip, rcm, q_true, robot)
    np.testing.assert_allclose(res.q, q_true, atol=1e-9)
    assert res.iterations == 0


def test_deterministic(proto, robot):
    rcm = proto.rcm.point_mm / 1000.0
    target = proto.contour.points_mm[3] / 1000.0
    q0 = np.radians(proto.robot.home_deg)
    a = solve_rcm_ik(target, rcm, q0, robot)
    b = solve_rcm_ik(target, rcm, q0, robot)
    assert np.array_equal(a.q, b.q) and a.status == b.status


def test_singular_warm_start_still_solves(proto, robot):
    """The stretched arm (q = 0) is singular for the tip; damped steps leave it."""
    rcm = proto.rcm.point_mm / 1000.0
    target = proto.contour.points_mm[0] / 1000.0
    res = solve_rcm_ik(target, rcm, np.zeros(7), robot)
    assert np.all(np.isfinite(res.q))
    assert res.feasible, res.message
    _check_solution(res, target, rcm, robot)
    assert res.cold_start  # the warm start alone does not get out; the geometric seed does


@pytest.mark.parametrize(
    ("offset_m", "status", "match"),
    [
        ((0.0, 0.0, -0.010), RcmStatus.INSERTION_DEPTH, r"insertion depth 10\.0 mm is outside \[20, 220\] mm"),
        ((0.0, 0.0, -0.250), RcmStatus.INSERTION_DEPTH, r"insertion depth 250\.0 mm"),
        ((0.0, 0.0, -0.320), RcmStatus.INSERTION_DEPTH, r"320\.0 mm beyond the RCM; the shaft is 300 mm long"),
        ((0.0, 0.0, 0.050), RcmStatus.INSERTION_DEPTH, "outside the body"),
        ((1.5, -1.0, -0.1), RcmStatus.OUT_OF_REACH, r"the arm reaches 395-790 mm"),
    ],
)
def test_infeasible_targets_are_typed_results(proto, robot, offset_m, status, match):
    rcm = proto.rcm.point_mm / 1000.0
    res = solve_rcm_ik(rcm + np.array(offset_m), rcm, np.radians(proto.robot.home_deg), robot)
    assert res.status is status and not res.feasible
    assert res.status.value == status.value and isinstance(res.status, str)
    assert re.search(match, res.message), res.message
    assert res.q.shape == (7,) and np.all(np.isfinite(res.q))
    assert robot.within_limits(res.q)  # the display configuration never breaks a limit


def test_joint_limit_reported(proto, robot):
    rcm = proto.rcm.point_mm / 1000.0
    target = proto.contour.points_mm[0] / 1000.0
    # keep A2, A4, A6 within +-40 deg: the port is too far out for such a straight arm
    res = solve_rcm_ik(target, rcm, np.radians(proto.robot.home_deg), robot, q_limit_margin_rad=np.radians(80.0))
    assert res.status is RcmStatus.JOINT_LIMIT
    assert "the joint limit" in res.message
    assert np.all(np.abs(res.q) <= robot.position_limits_rad - np.radians(80.0) + 1e-12)


def test_bad_arguments_raise(robot):
    with pytest.raises(ValueError, match=r"q_prev must have shape \(7,\)"):
        solve_rcm_ik(np.zeros(3), np.ones(3), np.zeros(6), robot)
    with pytest.raises(ValueError, match="tip_target_m must be finite"):
        solve_rcm_ik(np.array([np.nan, 0, 0]), np.ones(3), np.zeros(7), robot)
    with pytest.raises(ValueError, match="depth_range_m"):
        solve_rcm_ik(np.zeros(3), np.ones(3), np.zeros(7), robot, depth_range_m=(0.2, 0.1))


def test_hand_computed_rcm_configuration(robot):
    """q = (0, 45, 0, -90, 0, 45, 0) deg: upper arm leaning 45 deg towards -x, forearm 45 deg down
    beyond it, shaft vertical.  By hand: wrist x = -(0.40 + 0.39)/sqrt(2), z = 0.3105 + 0.01/sqrt(2);
    the tip 0.378 m below the wrist; put the RCM 120 mm above the tip."""
    s = np.sqrt(0.5)
    tip = np.array([-(0.40 + 0.39) * s, 0.0, 0.3105 + 0.01 * s - 0.078 - 0.300])
    rcm = tip + [0.0, 0.0, 0.120]
    q_hand = np.radians([0.0, 45.0, 0.0, -90.0, 0.0, 45.0, 0.0])
    np.testing.assert_allclose(robot.tool_tip(q_hand), tip, atol=1e-12)
    res = solve_rcm_ik(tip, rcm, q_hand + np.radians([3.0, -4.0, 2.0, 5.0, -3.0, 4.0, 1.0]), robot)
    assert res.feasible
    np.testing.assert_allclose(robot.tool_tip(res.q), tip, atol=1e-7)
    np.testing.assert_allclose(robot.tool_axis(res.q), [0.0, 0.0, -1.0], atol=1e-6)
    assert res.insertion_depth_m == pytest.approx(0.120, abs=1e-7)
    np.testing.assert_allclose(solve_rcm_ik(tip, rcm, q_hand, robot).q, q_hand, atol=1e-12)


# --- one e_rcm (eq. (17)) and one shaft basis for every layer -------------------------------------------------


def test_rcm_offset_hand_values():
    from study.robot.rcm import rcm_offset

    # tip (3, 4, 12) on a shaft along z: the shaft point nearest the origin is (3, 4, 0), 12 behind the tip
    e, d = rcm_offset(np.zeros(3), np.array([3.0, 4.0, 12.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(e, [-3.0, -4.0, 0.0])
    assert d == pytest.approx(-12.0)
    assert np.linalg.norm(e) == pytest.approx(5.0) == rcm_distance([0, 0, 0], [3, 4, 12], [0, 0, 1])


def test_perpendicular_basis_hand_values_and_properties():
    from study.robot.rcm import perpendicular_basis

    np.testing.assert_allclose(perpendicular_basis(np.array([0.0, 0.0, 1.0])), [[0, 1, 0], [-1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(
        perpendicular_basis(np.array([1.0, 0.0, 0.0])), [[0, 0, 1], [0, -1, 0]], atol=1e-15
    )  # helper e_y
    rng = np.random.default_rng(17)
    for a in rng.normal(size=(200, 3)):
        a /= np.linalg.norm(a)
        u, w = perpendicular_basis(a)
        frame = np.array([u, w, a])
        np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(frame) == pytest.approx(1.0)  # (u, w, a) right-handed


def test_every_layer_computes_e_rcm_with_rcm_distance(proto, robot):
    """The FRI guard, the virtual KRC's arm and the analysis give the hand-made 4 mm of eq. (17)."""
    from analysis.metrics import rcm_error
    from study.devices.fri.stream import rcm_error_function
    from study.robot import chain_state
    from study.robot.rcm import perpendicular_basis
    from study.sim.krc.arm import shaft_rcm_error_m

    q = np.radians(proto.robot.home_deg)
    st = chain_state(q, robot.tool_length_m)
    u = perpendicular_basis(st.axis)[0]
    rcm_m = st.tip_m - 0.12 * st.axis + 0.004 * u  # 4 mm beside the shaft, 120 mm above the tip
    assert rcm_distance(rcm_m, st.tip_m, st.axis) == pytest.approx(0.004, abs=1e-12)
    assert rcm_error_function(rcm_m * 1000.0, robot.tool_length_m)(q) == pytest.approx(4.0, abs=1e-9)
    assert rcm_error(rcm_m * 1000.0, st.tip_m[None] * 1000.0, st.axis[None])[0] == pytest.approx(4.0, abs=1e-9)
    e, p_c = shaft_rcm_error_m(robot.flange_pose(q), rcm_m)
    np.testing.assert_allclose(e, 0.004 * u, atol=1e-12)
    np.testing.assert_allclose(p_c, st.tip_m - 0.12 * st.axis, atol=1e-12)


def test_the_solvers_float_rcm_distance_is_rcm_distance_to_the_bit():
    rng = np.random.default_rng(12)
    for _ in range(5000):
        rcm, tip, axis = rng.normal(size=(3, 3)) * rng.uniform(1e-3, 2.0, size=(3, 1))
        assert _line_distance(rcm.tolist(), tip.tolist(), axis.tolist()) == rcm_distance(rcm, tip, axis)
