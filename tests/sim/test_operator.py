"""The simulated operator of the shared-control condition: it corrects a bulge away from the contour, and
only there."""

import numpy as np
import pytest

from study.learning import GaussianTrajectory
from study.protocol import load_protocol
from study.robot.shared import reproduce_shared
from study.sim.operator import OPERATOR_SOURCE, SimulatedOperator, nearest_on_polyline, simulated_operator
from study.sim.scene_reproduce import settings_from_protocol

DURATION_S = 12.0
BULGE_AT_S = 6.0
BULGE_MM = 6.0
BULGE_SD_S = 0.4


@pytest.fixture(scope="module")
def proto():
    return load_protocol()


def _trajectory(proto, bulge_mm):
    """The contour at constant speed over DURATION_S with a bump of ``bulge_mm`` outwards (in x-y) at BULGE_AT_S."""
    t = np.linspace(0.0, DURATION_S, 241)
    path = proto.contour.sample(len(t))
    centre = path.mean(axis=0)
    out = path - centre
    out[:, 2] = 0.0
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    bump = bulge_mm * np.exp(-0.5 * ((t - BULGE_AT_S) / BULGE_SD_S) ** 2)
    cov = np.broadcast_to(np.eye(3) * 4.0, (len(t), 3, 3)).copy()
    return GaussianTrajectory(t, path + bump[:, None] * out, cov)


def _run(proto, trajectory, operator):
    return reproduce_shared(
        trajectory,
        proto.rcm.point_mm,
        np.radians(proto.robot.home_deg),
        operator=operator,
        settings=settings_from_protocol(proto, period_s=0.004),
    )


def test_nearest_on_polyline_against_hand_computation():
    poly = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    nearest, d = nearest_on_polyline(np.array([[4.0, 3.0, 0.0], [12.0, 5.0, 1.0], [-2.0, 0.0, 0.0]]), poly)
    np.testing.assert_allclose(nearest, [[4.0, 0.0, 0.0], [10.0, 5.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(d, [3.0, np.sqrt(5.0), 2.0])
    with pytest.raises(ValueError, match="polyline"):
        nearest_on_polyline(np.zeros((1, 3)), np.zeros((1, 3)))


def test_operator_corrects_the_bulge_and_nothing_else(proto):
    traj = _trajectory(proto, BULGE_MM)
    contour = proto.contour.sample(600)
    op = SimulatedOperator(contour, threshold_mm=2.0, sd_mm=0.5)
    # before: the learned mean is 6 mm off the contour at the bulge
    assert nearest_on_polyline(traj.mean_mm, contour)[1].max() == pytest.approx(BULGE_MM, abs=0.05)
    run = _run(proto, traj, op)
    assert run.stopped_reason is None
    vps = run.shared["via_points"]
    assert vps and all(v["accepted"] and v["source"] == OPERATOR_SOURCE for v in vps)
    assert len(vps) <= op.max_per_run
    # every via-point is on the contour, where the bulge is (it exceeds 2 mm for |t - 6| < 0.54 s)
    for v in vps:
        assert nearest_on_polyline(np.array([v["point_mm"]]), contour)[1][0] < 0.05
        assert abs(v["t_s"] - BULGE_AT_S) < 0.7
    # the desired position the controller tracked is much closer to the contour over the bulge, where the
    # learned mean was up to 6 mm off (one via-point per correlation time corrects fully only near itself)
    near = np.abs(run.phase_s - BULGE_AT_S) < 1.5
    assert nearest_on_polyline(run.learned_mm[near], contour)[1].max() > 5.9
    assert nearest_on_polyline(run.desired_mm[near], contour)[1].max() < 0.5 * BULGE_MM
    # within the threshold around each via-point, and within the via-point's tolerance at it
    for v in vps:
        around = np.abs(run.phase_s - v["t_s"]) < 0.2
        assert nearest_on_polyline(run.desired_mm[around], contour)[1].max() <= 2.0
    for v in vps:
        k = int(np.argmin(np.abs(run.phase_s - v["t_s"])))
        assert nearest_on_polyline(run.desired_mm[k][None], contour)[1][0] <= 0.5 + 0.05
    # far from the bulge the trajectory is untouched (beyond the correlation time, the conditioning's support)
    far = np.abs(run.phase_s - BULGE_AT_S) > 3.0
    assert np.abs(run.desired_mm[far] - run.learned_mm[far]).max() < 1e-3


def test_operator_adds_nothing_on_a_trajectory_on_the_contour(proto):
    traj = _trajectory(proto, 0.0)
    op = SimulatedOperator(proto.contour.sample(600), threshold_mm=2.0)
    run = _run(proto, traj, op)
    assert run.shared["via_points"] == [] and op.requests == []


def test_one_repetition_holds_about_a_second_and_resumes(proto):
    traj = _trajectory(proto, 0.0)
    rng = np.random.default_rng(4)
    op = simulated_operator(proto, traj, rng, repetition=2, hold_repetition=2)
    assert op.hold_at_phase_s is not None and 3.0 <= op.hold_at_phase_s <= 9.0
    run = _run(proto, traj, op)
    holds = run.shared["holds"]
    assert [h["action"] for h in holds] == ["hold", "resume"]
    assert holds[1]["at_s"] - holds[0]["at_s"] == pytest.approx(op.hold_s, abs=0.005)
    assert holds[0]["phase_s"] >= op.hold_at_phase_s
    # the phase stood still for a while: the run is longer than the trajectory by about the hold
    assert run.t_s[-1] - DURATION_S > 0.8 * op.hold_s
    other = simulated_operator(proto, traj, np.random.default_rng(4), repetition=1, hold_repetition=2)
    assert other.hold_at_phase_s is None


def test_operator_settings_are_checked():
    with pytest.raises(ValueError, match="threshold_mm must be a finite number > 0"):
        SimulatedOperator(np.zeros((3, 3)), threshold_mm=0.0)
    with pytest.raises(ValueError, match="contour_mm"):
        SimulatedOperator(np.zeros((3, 2)))


def test_each_run_draws_its_own_threshold_around_the_protocols(proto):
    from study.sim.operator import THRESHOLD_SPREAD

    traj = _trajectory(proto, 0.0)
    base = proto.shared_control.correction_threshold_mm if proto.shared_control else 1.5
    drawn = [simulated_operator(proto, traj, np.random.default_rng(seed)).threshold_mm for seed in range(20)]
    lo, hi = THRESHOLD_SPREAD
    assert all(lo * base <= d <= hi * base for d in drawn)
    assert len(set(drawn)) == len(drawn)  # repetitions differ
    again = simulated_operator(proto, traj, np.random.default_rng(3)).threshold_mm
    assert again == drawn[3]  # and the same seed draws the same run
    assert simulated_operator(proto, traj, np.random.default_rng(3), threshold_mm=0.7).threshold_mm == 0.7
