"""The per-frame verdict: probe tip through eq. (1), the RCM solve, and the probe's own shaft."""

from __future__ import annotations

import numpy as np
import pytest

from study.ar.feasibility import (
    FEASIBLE,
    PROBE_MISSING,
    PROBE_OFF_RCM,
    FeasibilityLimits,
    RcmEvaluator,
    probe_shaft_rcm_distance_mm,
)
from study.robot.kinematics import LWR4


def test_probe_shaft_distance_by_hand():
    tip = np.array([0.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    # RCM 100 mm up the shaft and 3 mm to the side: 3 mm
    assert probe_shaft_rcm_distance_mm(tip, up, [3.0, 0.0, 100.0]) == pytest.approx(3.0)
    # a 3-4-5 triangle off a tilted shaft
    d = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    rcm = 50.0 * d + 4.0 * np.array([1.0, 0.0, 0.0])
    assert probe_shaft_rcm_distance_mm(tip, d, rcm) == pytest.approx(4.0)
    # RCM behind the tip (probe points away from the port): distance to the tip
    assert probe_shaft_rcm_distance_mm(tip, up, [3.0, 0.0, -4.0]) == pytest.approx(5.0)


def test_tip_on_contour_aimed_at_rcm_is_feasible(proto, rig, evaluator, aim):
    rcm = proto.rcm.point_mm
    robot = LWR4(tool_length_m=proto.tool.shaft_length_mm / 1000.0)
    for tip in proto.contour.sample(8):
        f = evaluator.evaluate(aim(tip, rcm), frame_number=7)
        assert f.status == FEASIBLE, f.status
        assert f.feasible
        # eq. (1) against the ground truth the pose was built from
        np.testing.assert_allclose(f.tip_in_base_mm, tip, atol=1e-9)
        # the solved configuration, checked with forward kinematics (independent of the solver's report)
        np.testing.assert_allclose(robot.tool_tip(f.q_rad) * 1000.0, tip, atol=0.01)
        axis = robot.tool_axis(f.q_rad)
        tip_m = robot.tool_tip(f.q_rad)
        to_rcm = rcm / 1000.0 - tip_m
        assert np.linalg.norm(np.cross(to_rcm, axis)) * 1000.0 < 0.01  # shaft through the RCM
        assert f.insertion_depth_mm == pytest.approx(np.linalg.norm(tip - rcm), abs=0.01)
        assert f.probe_rcm_distance_mm < 1e-6


def test_probe_tilted_off_the_port_is_flagged(proto, evaluator, aim):
    rcm = proto.rcm.point_mm
    tip = proto.contour.sample(4)[1]
    depth = np.linalg.norm(rcm - tip)
    limit = proto.probe.max_shaft_rcm_distance_mm
    # tilt so that the shaft passes the RCM at depth * sin(tilt): just inside and just outside the limit
    inside = np.degrees(np.arcsin(0.8 * limit / depth))
    outside = np.degrees(np.arcsin(1.5 * limit / depth))
    f_in = evaluator.evaluate(aim(tip, rcm, inside))
    f_out = evaluator.evaluate(aim(tip, rcm, outside))
    assert f_in.status == FEASIBLE
    assert f_in.probe_rcm_distance_mm == pytest.approx(0.8 * limit, rel=1e-6)
    assert f_out.status == PROBE_OFF_RCM
    assert f_out.probe_rcm_distance_mm == pytest.approx(1.5 * limit, rel=1e-6)
    # the robot itself could still do it: its configuration is shown
    assert f_out.tip_error_mm < 0.01


def test_out_of_reach_and_too_deep(proto, evaluator, aim):
    rcm = proto.rcm.point_mm
    far = rcm + np.array([0.0, 0.0, -1500.0])  # 1.5 m below the port, along the shaft
    f = evaluator.evaluate(aim(far, rcm))
    assert not f.feasible
    assert f.status in ("out_of_reach", "insertion_depth")
    deep = rcm + np.array([0.0, 0.0, -250.0])  # beyond the 220 mm insertion limit
    f = evaluator.evaluate(aim(deep, rcm))
    assert f.status == "insertion_depth"


def test_missing_probe_keeps_last_configuration(proto, evaluator, aim):
    tip = proto.contour.sample(3)[0]
    f1 = evaluator.evaluate(aim(tip, proto.rcm.point_mm), frame_number=1)
    f2 = evaluator.evaluate(None, frame_number=2)
    assert f2.status == PROBE_MISSING and not f2.probe_visible
    np.testing.assert_array_equal(f2.q_rad, f1.q_rad)
    assert np.all(np.isnan(f2.tip_in_base_mm))


def test_warm_start_follows_the_previous_frame(proto, evaluator, aim):
    rcm = proto.rcm.point_mm
    pts = proto.contour.sample(40)
    qs = [evaluator.evaluate(aim(p, rcm)).q_rad for p in pts]
    # consecutive configurations stay close (no jumps between IK branches) when warm-started
    steps = np.max(np.abs(np.diff(qs, axis=0)), axis=1)
    assert np.max(steps) < np.radians(10.0)
    evaluator.reset()
    np.testing.assert_allclose(evaluator.q_prev, np.radians(proto.robot.home_deg))


def test_bad_calibration_is_refused(proto, rig):
    limits = FeasibilityLimits.from_protocol(proto)
    with pytest.raises(ValueError, match="tip_in_stylus_mm: expected 3 finite numbers"):
        RcmEvaluator(limits, rig.tracker2base, [1.0, 2.0])
    bad = rig.tracker2base.copy()
    bad[3, 3] = 2.0
    with pytest.raises(ValueError, match="tracker2base: expected the bottom row"):
        RcmEvaluator(limits, bad, rig.tip_in_stylus_mm)


def test_the_probe_shaft_distance_is_numpys_to_the_bit():
    rng = np.random.default_rng(21)
    for _ in range(5000):
        tip, shaft, rcm = rng.normal(size=(3, 3)) * [[200.0], [1.0], [200.0]]
        d = rcm - tip
        u = shaft / np.linalg.norm(shaft)
        s = float(d @ u)
        expected = float(np.linalg.norm(d)) if s <= 0.0 else float(np.linalg.norm(d - s * u))
        assert probe_shaft_rcm_distance_mm(tip, shaft, rcm) == expected
