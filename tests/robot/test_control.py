"""The reproduction controller (eqs. 13-15): errors recomputed from q, limits, singularities."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from study.robot import LWR4, ControllerSettings, ReproductionError, chain_state, control_step, damped_pinv, reproduce
from study.robot.control import resample_desired


def _line_distance(p, a, d):
    v = p - a
    return np.linalg.norm(v - np.outer(np.einsum("ij,ij->i", v, d), np.ones(3)) * d, axis=1)


@pytest.fixture(scope="module")
def contour_run(proto, robot, trajectory):
    t, X = trajectory(proto, speed_mm_s=10.0)
    return t, X, reproduce(t, X, proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot)


def test_contour_meets_the_targets(contour_run, robot):
    t, X, run = contour_run
    k = len(run.t_s)
    assert k == int(np.ceil((t[-1] - t[0]) / 0.001)) + 1 and run.t_s[-1] >= t[-1]
    assert run.q.shape == (k, 7) and run.qd.shape == (k, 7) and run.tip_mm.shape == (k, 3)
    assert run.completed and not run.limit_events
    assert run.e_tra_max_mm <= 0.1
    assert run.e_rcm_max_mm <= 0.5
    assert run.max_velocity_ratio(robot) < 1.0 and not run.saturated.any()
    assert np.all(np.abs(run.q) <= robot.position_limits_rad)


def test_errors_recomputed_from_q_by_forward_kinematics(contour_run, proto, robot):
    t, X, run = contour_run
    idx = np.linspace(0, len(run.t_s) - 1, 60).astype(int)
    tips = np.array([robot.tool_tip(q) for q in run.q[idx]]) * 1000.0
    axes = np.array([robot.tool_axis(q) for q in run.q[idx]])
    np.testing.assert_allclose(tips, run.tip_mm[idx], atol=1e-9)
    e_rcm = _line_distance(np.broadcast_to(proto.rcm.point_mm, tips.shape), tips, axes)
    np.testing.assert_allclose(e_rcm, run.e_rcm_mm[idx], atol=1e-9)
    # the desired path is the input's not-a-knot cubic interpolant (peer: scipy's CubicSpline)
    inside = run.t_s <= t[-1]
    np.testing.assert_allclose(run.desired_mm[inside], CubicSpline(t, X)(run.t_s[inside]), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(run.tip_mm - run.desired_mm, axis=1), run.e_tra_mm, atol=1e-12)


def test_integration_is_consistent(contour_run):
    _, _, run = contour_run
    np.testing.assert_allclose(np.diff(run.q, axis=0), run.qd[:-1] * 0.001, atol=1e-12)


def test_start_is_the_manual_insertion(contour_run, proto):
    t, X, run = contour_run
    assert run.start.feasible
    np.testing.assert_allclose(run.q[0], run.start.q)
    assert np.linalg.norm(run.tip_mm[0] - X[0]) < 1e-4


def test_paper_form_keeps_the_rcm_less_well(proto, robot, trajectory):
    t, X = trajectory(proto, speed_mm_s=10.0, n=60)
    t, X = t[:25], X[:25]  # the first part of the contour is enough to see it
    q0 = np.radians(proto.robot.home_deg)
    prio = reproduce(t, X, proto.rcm.point_mm, q0, robot=robot)
    paper = reproduce(t, X, proto.rcm.point_mm, q0, robot=robot, settings=ControllerSettings(secondary="paper"))
    assert paper.e_tra_max_mm <= 0.1  # the primary task does not care
    assert paper.e_rcm_max_mm > 5 * prio.e_rcm_max_mm
    assert paper.e_rcm_max_mm < 5.0


def test_velocity_limits_hold_on_a_fast_trajectory(proto, robot, trajectory):
    t, X = trajectory(proto, speed_mm_s=600.0, n=80)
    run = reproduce(t, X, proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot)
    assert run.saturated.any()
    assert run.max_velocity_ratio(robot) <= 1.0 + 1e-12
    assert run.summary()["velocity_saturated_steps"] == int(run.saturated.sum())
    assert run.e_tra_max_mm > 0.5  # the arm cannot keep up, and says so through e_tra


def test_joint_limit_is_clamped_and_reported(proto, trajectory):
    start = reproduce(*trajectory(proto, n=20), proto.rcm.point_mm, np.radians(proto.robot.home_deg)).q[0]
    tight = LWR4(0.3)
    tight.position_limits_rad = LWR4.position_limits_rad.copy()
    tight.position_limits_rad[0] = abs(start[0]) + np.radians(1.0)  # A1 may turn 1 deg further
    # move the tip 40 mm sideways: A1 must turn more than 1 degree
    t = np.linspace(0.0, 4.0, 40)
    X = proto.contour.points_mm[0] + np.outer(np.sin(np.pi * t / 8.0), [0.0, -40.0, 0.0])
    run = reproduce(t, X, proto.rcm.point_mm, start, robot=tight)
    assert run.limit_events and run.limit_events[0].startswith("A1 reached its limit")
    assert np.all(np.abs(run.q) <= tight.position_limits_rad + 1e-12)
    assert run.summary()["joint_limit_events"] == run.limit_events


def test_singular_configuration_gives_bounded_commands(robot):
    q = np.zeros(7)  # stretched arm: the tip cannot move along the arm
    st = chain_state(q, robot.tool_length_m)
    J = st.tip_jacobian()
    assert np.linalg.svd(J, compute_uv=False)[-1] < 1e-12
    _, lam = damped_pinv(J, 0.04, 0.04)
    assert lam == pytest.approx(0.04)
    step = control_step(
        q, st.tip_m + [0.0, 0.0, 0.05], np.zeros(3), st.tip_m + [0.0, 0.0, 0.1], robot, ControllerSettings()
    )
    assert np.all(np.isfinite(step.qd))
    assert np.all(np.abs(step.qd) <= robot.velocity_limits_rad_s + 1e-12)


def test_out_of_reach_trajectory_stops_on_the_rcm_limit(proto, robot):
    """Drag the tip 420 mm sideways at 120 mm depth: A6 ends at its limit, e_rcm passes the maximum."""
    t = np.linspace(0.0, 3.0, 30)
    X = proto.contour.points_mm[0] + np.outer(t / 3.0, [300.0, -300.0, 0.0])
    settings = ControllerSettings(stop_rcm_error_m=proto.rcm.max_error_mm / 1000.0)
    run = reproduce(t, X, proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot, settings=settings)
    assert not run.completed
    assert "exceeded the maximum 5.00 mm" in run.stopped_reason
    assert any(e.startswith("A6 reached its limit 120 deg") for e in run.limit_events)
    assert run.e_rcm_mm[-1] > 5.0 and np.all(run.e_rcm_mm[:-1] <= 5.0)
    assert np.all(np.isfinite(run.q)) and run.max_velocity_ratio(robot) <= 1.0 + 1e-12


def test_infeasible_start_raises(proto, robot):
    t = np.array([0.0, 1.0])
    X = np.array([[1500.0, 0.0, 100.0], [1500.0, 1.0, 100.0]])
    with pytest.raises(ReproductionError, match="manual insertion impossible.*out_of_reach"):
        reproduce(t, X, proto.rcm.point_mm, np.zeros(7), robot=robot)


@pytest.mark.parametrize(
    ("t", "X", "match"),
    [
        ([0.0], [[0, 0, 0]], r"m >= 2"),
        ([0.0, 1.0], [[0, 0, 0]], r"expected shape \(2, 3\)"),
        ([0.0, 0.0], [[0, 0, 0], [1, 1, 1]], "increase strictly"),
        ([0.0, 1.0], [[0, 0, np.nan], [1, 1, 1]], "NaN"),
    ],
)
def test_bad_input(t, X, match):
    with pytest.raises(ReproductionError, match=match):
        reproduce(np.array(t), np.array(X, dtype=float), np.zeros(3), np.zeros(7))


def test_resampling_grid_and_velocity():
    t = np.linspace(0.0, 2.0, 21)
    X = np.column_stack([3.0 * t, t**2, np.zeros_like(t)]) * 1000.0
    tg, x, v = resample_desired(t, X, 0.001)
    assert len(tg) == 2001 and tg[-1] == pytest.approx(2.0)
    np.testing.assert_allclose(v[:, 0], 3.0, atol=1e-9)
    np.testing.assert_allclose(v[:, 1], 2 * tg, atol=1e-9)


def test_settings_validation():
    with pytest.raises(ValueError, match="secondary"):
        ControllerSettings(secondary="other")
    with pytest.raises(ValueError, match="stable discrete loop"):
        ControllerSettings(tip_gain_per_s=2000.0)


def test_damped_pinv_fast_paths_agree_with_the_general_one():
    from study.robot.control import _damped_pinv_2, _damped_pinv_3

    rng = np.random.default_rng(11)
    for scale in (1.0, 1e-2, 1e-5):
        for rows, fast in ((3, _damped_pinv_3), (2, _damped_pinv_2)):
            J = rng.normal(size=(rows, 7)) * 0.3
            U, S, Vt = np.linalg.svd(J, full_matrices=False)
            S[-1] *= scale
            J = (U * S) @ Vt
            a, lam_a = fast(J, 0.04, 0.04)
            b, lam_b = damped_pinv(J, 0.04, 0.04)
            np.testing.assert_allclose(a, b, atol=1e-10)
            assert lam_a == pytest.approx(lam_b, abs=1e-12)
            if scale == 1.0:  # no damping away from singularities: the exact pseudo-inverse of eq. (13)
                assert lam_a == 0.0
                np.testing.assert_allclose(a, np.linalg.pinv(J), atol=1e-10)


def test_control_period_is_honoured(proto, robot, trajectory):
    t, X = trajectory(proto, n=30)
    t, X = t[:4], X[:4]
    q0 = np.radians(proto.robot.home_deg)
    run = reproduce(t, X, proto.rcm.point_mm, q0, robot=robot, period_s=0.004)
    np.testing.assert_allclose(np.diff(run.t_s), 0.004, atol=1e-12)
    run = reproduce(t, X, proto.rcm.point_mm, q0, robot=robot, settings=ControllerSettings(period_s=0.002))
    np.testing.assert_allclose(np.diff(run.t_s), 0.002, atol=1e-12)
    assert run.e_tra_max_mm <= 0.1 and run.e_rcm_max_mm <= 0.5


def test_execution_model_lags_and_the_run_records_the_joints(proto, robot, trajectory):
    t, X = trajectory(proto, n=60)
    t, X = t[:20], X[:20]
    q0 = np.radians(proto.robot.home_deg)
    ideal = reproduce(t, X, proto.rcm.point_mm, q0, robot=robot)
    np.testing.assert_array_equal(ideal.q, ideal.q_cmd)
    lag = reproduce(
        t,
        X,
        proto.rcm.point_mm,
        q0,
        robot=robot,
        settings=ControllerSettings(execution_delay_cycles=2, servo_time_constant_s=0.005),
    )
    # the command is the same (the controller does not see the arm), the joints follow it late
    np.testing.assert_allclose(lag.q_cmd, ideal.q_cmd, atol=1e-12)
    assert np.max(np.abs(lag.q - lag.q_cmd)) > 1e-5
    # a pure delay of d cycles reproduces the command exactly d samples later
    delayed = reproduce(
        t, X, proto.rcm.point_mm, q0, robot=robot, settings=ControllerSettings(execution_delay_cycles=3)
    )
    np.testing.assert_allclose(delayed.q[3:], delayed.q_cmd[:-3], atol=1e-12)
    # errors are those of the executed joints: roughly speed x (delay + lag)
    assert ideal.e_tra_max_mm < lag.e_tra_max_mm < 0.5
    tips = np.array([robot.tool_tip(q) for q in lag.q[::50]]) * 1000.0
    np.testing.assert_allclose(tips, lag.tip_mm[::50], atol=1e-9)


def test_the_stop_checks_scalar_e_rcm_is_eq_17():
    """The per-step stop check's float form agrees with the vectorised e_rcm (and a hand case)."""
    from study.robot.rcm import line_distance_floats as _rcm_distance_point
    from study.robot.rcm import rcm_distance

    # hand case: the RCM 3 m off a shaft along x through the origin
    assert _rcm_distance_point(np.array([5.0, 3.0, 0.0]), np.zeros(3), np.array([2.0, 0.0, 0.0])) == 3.0
    rng = np.random.default_rng(4)
    rcm, tip, axis = rng.normal(size=(3, 200, 3))
    scalar = np.array([_rcm_distance_point(r, t, a) for r, t, a in zip(rcm, tip, axis, strict=True)])
    np.testing.assert_allclose(scalar, rcm_distance(rcm, tip, axis), rtol=1e-12, atol=0.0)


def test_the_eigenvalue_bound_never_skips_a_damping():
    """damped_pinv skips the eigenvalue solver only where the solver would not damp (3-row J near the threshold)."""
    from study.robot.control import _surely_above

    rng = np.random.default_rng(12)
    t2 = 0.04 * 0.04
    skipped = 0
    for _ in range(2000):
        J = rng.normal(size=(3, rng.choice([5, 7]))) * 0.3
        U, S, Vt = np.linalg.svd(J, full_matrices=False)
        S[-1] = 0.04 * rng.uniform(0.5, 2.0)  # sigma_min around the threshold
        J = (U * S) @ Vt
        G = J @ J.T
        if _surely_above(G, t2):
            skipped += 1
            assert np.linalg.eigvalsh(G)[0] >= t2
        s_min = np.linalg.svd(J, compute_uv=False)[-1]
        lam_ref = np.sqrt(max(0.0, 1.0 - s_min**2 / t2)) * 0.04
        _, lam = damped_pinv(J, 0.04, 0.04)
        assert lam == pytest.approx(lam_ref, abs=1e-9)
    assert skipped > 100  # the bound does decide cases, not only defer them


def test_the_reproduction_loop_commands_what_control_step_commands(proto, robot, trajectory):
    """The loop's float path gives control_step's command, to the bit, at every recorded configuration."""
    t, X = trajectory(proto, n=40)
    t, X = t[:15], X[:15]
    for secondary in ("priority", "paper"):
        settings = ControllerSettings(secondary=secondary)
        run = reproduce(t, X, proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot, settings=settings)
        _, xd, vd = resample_desired(t, X, settings.period_s)
        rcm = np.asarray(proto.rcm.point_mm) / 1000.0
        for k in np.linspace(0, len(run.t_s) - 1, 12).astype(int):
            step = control_step(run.q_cmd[k], xd[k], vd[k], rcm, robot, settings)
            np.testing.assert_array_equal(step.qd, run.qd[k])
            np.testing.assert_array_equal(step.state.tip_m * 1000.0, run.tip_mm[k])


def test_damped_pinv_inverts_as_np_linalg_inv_to_the_bit():
    """The direct LAPACK inversion gives np.linalg.inv's bits, damped or not; singular input still raises."""
    rng = np.random.default_rng(11)
    for i in range(3000):
        rows = 2 + i % 2
        J = rng.normal(scale=10.0 ** rng.uniform(-3, 0), size=(rows, 7))
        if i % 3 == 0:  # near-singular: two rows almost parallel, so the damping is on
            J[1] = J[0] + rng.normal(scale=1e-4, size=7)
        J_pinv, lam = damped_pinv(J, 0.04, 0.04)
        JJt = J @ J.T
        sigma2_min = max(float(np.linalg.eigvalsh(JJt)[0]), 0.0)
        t2 = 0.04 * 0.04
        if sigma2_min < t2:
            JJt = JJt + (1.0 - sigma2_min / t2) * 0.04 * 0.04 * np.eye(rows)
        assert J_pinv.tobytes() == (J.T @ np.linalg.inv(JJt)).tobytes()
    with pytest.raises(np.linalg.LinAlgError):
        damped_pinv(np.zeros((3, 7)), 0.0, 0.04)  # no threshold, no damping: a singular J J^T
