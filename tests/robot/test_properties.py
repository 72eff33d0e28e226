"""Properties on random input: eq. (17) is rigid-motion invariant; the solver's answers hold under FK."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from study.robot import LWR4, rcm_distance, solve_rcm_ik

ROBOT = LWR4(0.3)
RCM = np.array([-0.3343, 0.5235, 0.2248])
HOME = np.radians([-57.4, 40.0, 0.0, -70.0, 0.0, 70.0, 0.0])
coord = st.floats(-1.0, 1.0, allow_nan=False)
vec = st.tuples(coord, coord, coord).map(np.array)


@settings(max_examples=40, deadline=None)
@given(rcm=vec, tip=vec, axis=vec.filter(lambda a: np.linalg.norm(a) > 1e-3), rotvec=vec, shift=vec)
def test_rcm_distance_is_invariant_under_rigid_motion(rcm, tip, axis, rotvec, shift):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    d = rcm_distance(rcm, tip, axis)
    moved = rcm_distance(R @ rcm + shift, R @ tip + shift, R @ axis)
    assert abs(d - moved) < 1e-9
    # the distance to the line does not depend on which point of the line is the "tip"
    assert abs(d - rcm_distance(rcm, tip + 0.37 * axis, axis)) < 1e-9


@settings(max_examples=25, deadline=None)
@given(
    dx=st.floats(-0.04, 0.04),
    dy=st.floats(-0.04, 0.04),
    depth=st.floats(0.06, 0.20),
)
def test_solver_answers_hold_under_forward_kinematics(dx, dy, depth):
    """Targets in a box below the port: answers checked with the foundation FK and an independent reach test."""
    target = RCM + np.array([dx, dy, -depth])
    res = solve_rcm_ik(target, RCM, HOME, ROBOT)
    tip = ROBOT.tool_tip(res.q)
    axis = ROBOT.tool_axis(res.q)
    assert ROBOT.within_limits(res.q)
    assert abs(res.tip_error_m - np.linalg.norm(tip - target)) < 1e-12
    assert abs(res.rcm_error_m - rcm_distance(RCM, tip, axis)) < 1e-12
    # independent reachability: with the shaft through the port, the wrist point (A6) sits on the shaft
    # line 78 mm + the tool above the tip; the shoulder (A2) can hold it only 395-790 mm away
    u = (RCM - target) / np.linalg.norm(RCM - target)
    wrist = target + u * (0.078 + ROBOT.tool_length_m)
    reach = np.linalg.norm(wrist - np.array([0.0, 0.0, 0.3105]))
    elbow_min = np.sqrt(0.4**2 + 0.39**2 - 2 * 0.4 * 0.39 * np.cos(np.radians(60.0)))
    if not elbow_min + 1e-3 < reach < 0.79 - 1e-3:
        if not res.feasible:
            assert res.status == "out_of_reach", res.message
        return
    if not res.feasible:  # in reach, but the joint limits (not in the reach test) may still forbid it
        assert res.status == "joint_limit", res.message
        assert np.any(np.abs(res.q) >= ROBOT.position_limits_rad - np.radians(1.0) - 1e-12), np.degrees(res.q)
        return
    assert res.feasible, res.message
    assert res.tip_error_m <= 1e-7 and res.rcm_error_m <= 1e-7
    assert abs(res.insertion_depth_m - np.linalg.norm(target - RCM)) < 1e-6


def test_a_target_beyond_the_wrist_limit_is_reported_as_the_limit():
    """Found by the property test above: in reach, but A6 would need more than its 120 deg.

    Walking the target there from a feasible neighbour in 1 mm steps takes A6 from 111.7 deg to its
    limit before the target is reached, so no answer within the limits exists; from the home pose
    the iteration stalls 0.7 deg short of the limit, which is the limit's doing, not a numerical failure.
    """
    res = solve_rcm_ik(RCM + np.array([0.0, -0.0390625, -0.0625]), RCM, HOME, ROBOT)
    assert not res.feasible and res.status == "joint_limit", res.message
    assert "A6" in res.message
