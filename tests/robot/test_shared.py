"""Shared control (study.robot.shared): phase, hold/resume, blended adaptation, feasibility, undo, run files.

References: the plain reproduction (study.robot.control.reproduce) for an unadapted run, scipy's
CubicSpline for the desired trajectory, scipy's Mahalanobis distance, the file read back with pandas.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
from scipy.interpolate import CubicSpline
from scipy.spatial.distance import mahalanobis

from study.robot import OperatorEvent, SharedControl, SharedRun, read_run, reproduce, reproduce_shared, write_run
from study.robot.runfile import RUN_COLUMNS, SHARED_COLUMNS
from study.robot.shared import smoothstep5


@dataclass(frozen=True)
class Gaussian:
    t_s: np.ndarray
    mean_mm: np.ndarray
    cov_mm2: np.ndarray


def _gp_condition(trajectory, t_s, points_mm, sd_mm, correlation_time_s=None):
    """Reference conditioning (squared-exponential GP per axis, 5 mm prior sd, 0.5 s length scale)."""
    ell, s2 = 0.5, 25.0
    t, m = trajectory.t_s, trajectory.mean_mm
    tv = np.atleast_1d(np.asarray(t_s, dtype=float))
    sd = np.broadcast_to(np.asarray(sd_mm, dtype=float), tv.shape)

    def k(a, b):
        return s2 * np.exp(-((a[:, None] - b[None, :]) ** 2) / (2 * ell**2))

    mv = CubicSpline(t, m)(tv)
    gain = k(t, tv) @ np.linalg.inv(k(tv, tv) + np.diag(sd**2))
    return m + gain @ (np.atleast_2d(points_mm) - mv), trajectory.cov_mm2


def _conditioner():
    try:
        from study.learning.adapt import condition_on_via_points
    except ImportError:  # the adapt module not merged yet: the reference GP stands in
        return _gp_condition
    return condition_on_via_points


CONDITION = _conditioner()


@pytest.fixture(scope="module")
def setup(proto, robot):
    """A 6 s minimum-jerk stretch of the contour (starts and ends at rest), a 2 mm learned sd."""
    c = proto.contour.sample(400)[:160]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    tau = np.linspace(0.0, 1.0, 121)
    s = (10 * tau**3 - 15 * tau**4 + 6 * tau**5) * arc[-1]
    X = np.column_stack([np.interp(s, arc, c[:, k]) for k in range(3)])
    t = tau * 6.0
    cov = np.broadcast_to(np.diag([4.0, 4.0, 2.0]), (len(t), 3, 3)).copy()
    return Gaussian(t, X, cov), proto.rcm.point_mm, np.radians(proto.robot.home_deg)


def _run(setup, robot, events=(), **kw):
    traj, rcm, q0 = setup
    return reproduce_shared(traj, rcm, q0, robot=robot, events=events, conditioner=CONDITION, **kw)


@pytest.fixture(scope="module")
def plain(setup, robot):
    traj, rcm, q0 = setup
    return reproduce(traj.t_s, traj.mean_mm, rcm, q0, robot=robot)


@pytest.fixture(scope="module")
def unadapted(setup, robot):
    return _run(setup, robot)


def _offset(traj, phase, d):
    return tuple(CubicSpline(traj.t_s, traj.mean_mm)(phase) + np.asarray(d, dtype=float))


@pytest.fixture(scope="module")
def adapted(setup, robot):
    traj = setup[0]
    events = [
        OperatorEvent(0.8, "via_point", t_s=1.8, point_mm=_offset(traj, 1.8, [1.5, -1.0, 0.0]), sd_mm=0.5),
        OperatorEvent(2.2, "via_point", t_s=3.2, point_mm=_offset(traj, 3.2, [-1.0, 1.5, 0.5]), sd_mm=0.2),
        OperatorEvent(3.6, "via_point", t_s=4.6, point_mm=_offset(traj, 4.6, [0.0, -1.5, -0.5]), sd_mm=1.0),
    ]
    return _run(setup, robot, events)


def test_smoothstep_is_c2_with_unit_ramp():
    u = np.linspace(0, 1, 2001)
    s = np.array([smoothstep5(v)[0] for v in u])
    ds = np.array([smoothstep5(v)[1] for v in u])
    np.testing.assert_allclose(ds, np.gradient(s, u), atol=2e-3)
    assert smoothstep5(0.0) == (0.0, 0.0) and smoothstep5(1.0) == (1.0, 0.0) and smoothstep5(0.5)[0] == 0.5


def test_unadapted_run_is_the_plain_reproduction(unadapted, plain, setup):
    """Rate 1 and no input: the phase is the run time and the controller is reproduce()'s, step for step."""
    assert unadapted.completed and isinstance(unadapted, SharedRun)
    n = len(plain.t_s)
    assert len(unadapted.t_s) >= n
    np.testing.assert_allclose(unadapted.q[:n], plain.q, atol=1e-9)
    np.testing.assert_allclose(unadapted.desired_mm[:n], plain.desired_mm, atol=1e-9)
    np.testing.assert_allclose(unadapted.phase_s[:n], np.minimum(plain.t_s, setup[0].t_s[-1]), atol=1e-9)
    assert np.all(unadapted.rate == 1.0)
    np.testing.assert_allclose(unadapted.learned_mm, unadapted.desired_mm, atol=1e-9)


def test_three_adaptations_are_accepted_continuous_and_pass_their_via_points(adapted, unadapted, setup):
    traj = setup[0]
    run = adapted
    assert run.completed, run.stopped_reason
    assert [v.accepted for v in run.via_points] == [True, True, True], [v.reason for v in run.via_points]
    assert run.e_rcm_max_mm <= 0.5 and run.max_velocity_ratio() < 1.0
    # the desired trajectory passes within max(0.1 mm, sd) of each via-point once blended
    for v in run.via_points:
        at = np.array([np.interp(v.t_s, run.phase_s, run.desired_mm[:, j]) for j in range(3)])
        assert np.linalg.norm(at - v.point_mm) <= max(0.1, v.sd_mm), v
        # and the run changed the trajectory there: the learned mean is farther off
        assert np.linalg.norm(CubicSpline(traj.t_s, traj.mean_mm)(v.t_s) - v.point_mm) > 1.0
    # position: no jump beyond what the phase advance gives (|dX| <= |Xdot_d| T up to O(T^2))
    T = run.settings.period_s
    step = np.linalg.norm(np.diff(run.desired_mm, axis=0), axis=1)
    speed = np.linalg.norm(np.diff(run.desired_mm, axis=0) / T, axis=1)
    vel = np.linalg.norm(np.gradient(run.desired_mm, T, axis=0), axis=1)
    assert np.all(step <= np.maximum(vel[:-1], vel[1:]) * T * 1.01 + 1e-6), float(np.max(step - vel[:-1] * T))
    assert speed.max() < 30.0
    # velocity: the largest step of the commanded joint velocity <= 3x the normal one, "normal" being the
    # largest step-to-step change of the SAME run outside the blend windows (phase in [phi0, phi0 + blend_s])
    dqd = np.max(np.abs(np.diff(run.qd, axis=0)), axis=1)
    in_blend = np.zeros(len(dqd), dtype=bool)
    for v in run.via_points:  # simulated: each change is picked up at the step of its request
        phi0 = np.interp(v.added_at_s, run.t_s, run.phase_s)
        in_blend |= (run.phase_s[:-1] >= phi0 - 1e-9) & (run.phase_s[:-1] <= phi0 + run.shared["blend_s"] + 1e-3)
    normal = dqd[~in_blend].max()
    assert dqd.max() <= 3.0 * normal, (dqd.max(), normal)
    # and the unadapted run's normal step is of the same order (the adaptation did not make it jerky)
    assert normal <= 10.0 * np.max(np.abs(np.diff(unadapted.qd, axis=0)))


def test_every_input_is_logged_with_its_run_time(adapted):
    ev = adapted.events
    assert [e["action"] for e in ev] == ["via_point"] * 3
    np.testing.assert_allclose([e["at_s"] for e in ev], [0.8, 2.2, 3.6], atol=1.5e-3)
    assert [e["seq"] for e in ev] == [1, 2, 3] and all(e["source"] == "script" for e in ev)
    assert adapted.shared["n_accepted"] == 3 and adapted.shared["n_refused"] == 0


def test_infeasible_adaptations_are_refused_and_the_run_stays_on_the_old_trajectory(setup, robot, unadapted):
    traj = setup[0]
    events = [
        OperatorEvent(1.0, "via_point", t_s=2.5, point_mm=_offset(traj, 2.5, [300.0, 0.0, 0.0])),
        OperatorEvent(1.5, "via_point", t_s=1.6, point_mm=_offset(traj, 1.6, [1.0, 0.0, 0.0])),  # too close
        OperatorEvent(2.0, "via_point", t_s=9.0, point_mm=_offset(traj, 5.9, [1.0, 0.0, 0.0])),  # beyond the end
        OperatorEvent(2.5, "via_point", t_s=4.0, point_mm=_offset(traj, 4.0, [0.0, 0.0, 150.0])),  # above the port
    ]
    run = _run(setup, robot, events)
    assert run.completed
    reasons = [v.reason for v in run.via_points]
    assert not any(v.accepted for v in run.via_points)
    assert "reach" in reasons[0] or "depth" in reasons[0] or "velocity" in reasons[0], reasons[0]
    assert "not at least 0.3 s ahead" in reasons[1]
    assert "outside the trajectory" in reasons[2]
    assert "velocity limit" in reasons[3], reasons[3]  # 150 mm up within the correlation time: too fast
    np.testing.assert_allclose(run.q, unadapted.q, atol=1e-12)
    assert [e["action"] for e in run.events] == ["refused"] * 4
    assert run.shared["n_refused"] == 4 and run.shared["n_accepted"] == 0


def test_an_adaptation_beyond_the_insertion_depth_is_refused(setup, robot):
    from study.robot import ControllerSettings

    traj, rcm, q0 = setup
    depth_now = np.linalg.norm(traj.mean_mm - rcm, axis=1).max()  # the learned path's deepest point (mm)
    settings = ControllerSettings(depth_range_m=(0.02, (depth_now + 3.0) / 1000.0))
    ctl = SharedControl(traj, rcm, q0, robot=robot, settings=settings, conditioner=CONDITION)
    # 8 mm along the shaft, deeper: slow enough for the joints, but beyond the depth range
    p = np.asarray(_offset(traj, 3.0, [0, 0, 0]))
    p = p + 8.0 * (p - rcm) / np.linalg.norm(p - rcm)
    rec = ctl.add_via_point(3.0, p, 0.2)
    assert not rec.accepted and "insertion depth range" in rec.reason, rec.reason
    np.testing.assert_allclose(ctl.adapted_mm, traj.mean_mm, atol=0)
    assert ctl.events()[-1]["action"] == "refused" and ctl.events()[-1]["reason"] == rec.reason


def test_hold_stops_the_phase_and_the_arm_then_resume_completes(setup, robot, unadapted):
    ramp = 0.3
    run = _run(setup, robot, [OperatorEvent(2.0, "hold"), OperatorEvent(3.5, "resume")], hold_ramp_s=ramp)
    assert run.completed
    held = (run.t_s >= 2.0 + ramp + 1e-3) & (run.t_s < 3.5)
    assert held.sum() > 1000
    assert np.ptp(run.phase_s[held]) <= 1e-12 and np.all(run.rate[held] == 0.0)
    assert np.max(np.ptp(run.tip_mm[held], axis=0)) < 1e-3  # the arm holds still (mm)
    assert np.max(np.abs(run.qd[held])) < 1e-3
    # the rate ramps down and up smoothly: its largest step is the smoothstep's peak slope x T / ramp
    assert np.max(np.abs(np.diff(run.rate))) <= 1.875 * run.settings.period_s / ramp + 1e-9
    # the phase was held for ~1.5 s less the ramps' share: the run is longer by the time lost
    lost = float(np.sum(1.0 - run.rate) * run.settings.period_s)
    assert len(run.t_s) * 1e-3 == pytest.approx(len(unadapted.t_s) * 1e-3 + lost, abs=0.02)
    assert [h["action"] for h in run.holds] == ["hold", "resume"]
    np.testing.assert_allclose([h["at_s"] for h in run.holds], [2.0, 3.5], atol=1.5e-3)


def test_undo_restores_the_previous_adapted_mean_after_its_blend(setup, robot):
    traj, rcm, q0 = setup
    ctl = SharedControl(traj, rcm, q0, robot=robot, conditioner=CONDITION)
    for _ in range(500):
        ctl.step()
    first = ctl.add_via_point(1.5, _offset(traj, 1.5, [1.0, 1.0, 0.0]), 0.5)
    before_second = ctl.adapted_mm.copy()
    for _ in range(200):
        ctl.step()
    second = ctl.add_via_point(2.0, _offset(traj, 2.0, [-1.0, 0.5, 0.0]), 0.5)
    assert first.accepted and second.accepted
    assert np.max(np.abs(ctl.adapted_mm - before_second)) > 0.1
    for _ in range(100):
        ctl.step()
    undone = ctl.undo(source="console")
    assert undone is second and undone.undone_at_s == pytest.approx(0.8, abs=1e-9)
    phi_undo = ctl.phase_s
    for _ in range(400):  # past the blend (0.3 s of phase)
        ctl.step()
    np.testing.assert_allclose(ctl.adapted_mm, before_second, atol=1e-9)
    ahead = np.linspace(phi_undo + 0.31, traj.t_s[-1], 50)
    ref = CubicSpline(traj.t_s, before_second)(ahead)
    np.testing.assert_allclose([ctl.desired_mm(p) for p in ahead], ref, atol=1e-9)
    # undo again: back to the learned mean; a third undo has nothing left
    assert ctl.undo() is first
    for _ in range(400):
        ctl.step()
    np.testing.assert_allclose(ctl.adapted_mm, traj.mean_mm, atol=1e-9)
    assert ctl.undo() is None
    assert [e["action"] for e in ctl.events()] == ["via_point", "via_point", "undo", "undo", "undo"]


def test_the_blend_is_continuous_at_its_start_and_exact_at_its_end(setup, robot):
    traj, rcm, q0 = setup
    ctl = SharedControl(traj, rcm, q0, robot=robot, conditioner=CONDITION)
    for _ in range(1000):
        ctl.step()
    x_before = ctl.desired_mm()
    rec = ctl.add_via_point(1.8, _offset(traj, 1.8, [2.0, 0.0, 0.0]), 0.5)
    assert rec.accepted
    s = ctl.step()  # the blend starts here with weight 0: the same desired position as before
    np.testing.assert_allclose(s.desired_mm, x_before, atol=1e-12)
    for _ in range(310):
        ctl.step()
    ahead = np.linspace(ctl.phase_s, traj.t_s[-1], 40)
    np.testing.assert_allclose(
        [ctl.desired_mm(p) for p in ahead], CubicSpline(traj.t_s, ctl.adapted_mm)(ahead), atol=1e-9
    )


def test_learned_mahalanobis_matches_scipy(adapted, setup):
    traj = setup[0]
    idx = np.linspace(0, len(adapted.t_s) - 1, 25).astype(int)
    for i in idx:
        mu = CubicSpline(traj.t_s, traj.mean_mm)(min(adapted.phase_s[i], traj.t_s[-1]))
        np.testing.assert_allclose(adapted.learned_mm[i], mu, atol=1e-9)
        vi = np.linalg.inv(traj.cov_mm2[0])
        assert adapted.learned_mahalanobis[i] == pytest.approx(mahalanobis(adapted.tip_mm[i], mu, vi), rel=1e-9)


def test_run_file_round_trip(adapted, tmp_path):
    path = write_run(adapted, tmp_path / "M3" / "run-1.tsv", {"participant_id": "sub-01"}, decimate=10)
    df = pd.read_csv(path, sep="\t", comment="#")
    assert tuple(df.columns) == RUN_COLUMNS + SHARED_COLUMNS
    np.testing.assert_allclose(df["phase_s"], adapted.phase_s[::10][: len(df)], atol=1e-6)
    np.testing.assert_allclose(df["learned_mahalanobis"], adapted.learned_mahalanobis[::10][: len(df)], atol=1e-6)
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["modality"] == "M3" and side["learned_from"] == "M2"
    sc = side["shared_control"]
    assert sc["n_accepted"] == 3 and sc["blend_s"] == 0.3 and sc["min_lead_s"] == 0.3
    assert [v["seq"] for v in sc["via_points"]] == [1, 2, 3]
    np.testing.assert_allclose(sc["via_points"][1]["point_mm"], adapted.via_points[1].point_mm)
    back = read_run(path)
    assert isinstance(back, SharedRun)
    assert [v.t_s for v in back.via_points] == [v.t_s for v in adapted.via_points]
    assert back.via_points[0].accepted and back.shared["n_refused"] == 0
    np.testing.assert_allclose(back.learned_mm, adapted.learned_mm[::10][: len(df)], atol=1e-6)


def test_bad_input_is_refused_with_a_message(setup, robot):
    traj, rcm, q0 = setup
    with pytest.raises(ValueError, match="min_lead_s must be >= blend_s"):
        SharedControl(traj, rcm, q0, robot=robot, min_lead_s=0.1, blend_s=0.3)
    with pytest.raises(ValueError, match="kind must be one of"):
        OperatorEvent(1.0, "jump")
    with pytest.raises(ValueError, match="needs t_s"):
        OperatorEvent(1.0, "via_point")
    ctl = SharedControl(traj, rcm, q0, robot=robot, conditioner=CONDITION)
    rec = ctl.add_via_point(2.0, [1.0, float("nan"), 2.0])
    assert not rec.accepted and "3 finite numbers" in rec.reason
    rec = ctl.add_via_point(2.0, _offset(traj, 2.0, [0, 0, 0]), sd_mm=-1.0)
    assert not rec.accepted and "sd_mm" in rec.reason


def test_cli_reproduce_shared_control_on_the_simulated_arm(setup, tmp_path, capsys):
    from study.cli import main as study_main

    traj = setup[0]
    gmr = tmp_path / "sub-01" / "M2" / "gmr.tsv"
    gmr.parent.mkdir(parents=True)
    with open(gmr, "w") as f:
        f.write("t_s\tx_mm\ty_mm\tz_mm\tcov_xx_mm2\tcov_xy_mm2\tcov_xz_mm2\tcov_yy_mm2\tcov_yz_mm2\tcov_zz_mm2\n")
        for t, p, c in zip(traj.t_s, traj.mean_mm, traj.cov_mm2, strict=True):
            cells = [t, *p, c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]]
            f.write("\t".join(f"{v:.6f}" for v in cells) + "\n")
    near = ",".join(f"{v:.3f}" for v in _offset(traj, 3.0, [1.0, -1.0, 0.0]))
    far = ",".join(f"{v:.3f}" for v in _offset(traj, 4.5, [300.0, 0.0, 0.0]))
    code = study_main(
        [
            "reproduce",
            "--gmr",
            str(gmr),
            "--shared-control",
            "--via-point",
            f"3.0:{near}:0.5",
            "--via-point",
            f"4.5:{far}",
            "--hold-at",
            "1.0",
            "--resume-at",
            "1.5",
            "--no-replay",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "via-point 1 at phase 3 s (asked at 2.000 s): accepted" in out
    assert "via-point 2 at phase 4.5 s (asked at 3.500 s): REFUSED: " in out
    assert "hold at 1.000 s" in out and "resume at 1.500 s" in out
    path = tmp_path / "sub-01" / "M3" / "run-1.tsv"
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["shared_control"]["gmr"] == "sub-01/M2/gmr.tsv" and side["learned_from"] == "M2"
    assert [v["accepted"] for v in side["shared_control"]["via_points"]] == [True, False]
    assert [h["action"] for h in side["shared_control"]["holds"]] == ["hold", "resume"]
    # the PyBullet check of every reproduction ran on the adapted run (the reproduction's own reader)
    assert side["replay_check"]["ok"] is True and side["replay_check"]["n_checked"] > 0
    assert "replay check (" in out and "): ok;" in out
    assert study_main(["reproduce", "--gmr", str(gmr), "--via-point", f"3.0:{near}"]) != 0
    captured = capsys.readouterr()
    assert "need --shared-control" in captured.out + captured.err


def test_cli_via_point_syntax_is_checked():
    import argparse

    from study.commands.reproduce import _via_point

    assert _via_point("7:1,2,3:0.5") == (7.0, (1.0, 2.0, 3.0), 0.5)
    assert _via_point("7:1,2,3") == (7.0, (1.0, 2.0, 3.0), None)
    for bad in ("7:1,2", "x:1,2,3", "7:1,2,3:-1", "7"):
        with pytest.raises(argparse.ArgumentTypeError, match="PHASE_S:X,Y,Z"):
            _via_point(bad)


def test_an_operator_callable_is_called_every_step_and_may_adapt(setup, robot):
    traj = setup[0]
    calls = []

    def operator(control):
        calls.append(control.t_s)
        if abs(control.t_s - 1.0) < 5e-4:
            control.add_via_point(2.0, _offset(traj, 2.0, [1.0, 0.0, 0.0]), 0.5, source="simulated_operator")

    run = _run(setup, robot, operator=operator)
    assert run.completed and len(calls) == len(run.t_s)
    np.testing.assert_allclose(calls, run.t_s, atol=1e-12)
    (v,) = run.via_points
    assert v.accepted and v.source == "simulated_operator" and v.added_at_s == pytest.approx(1.0, abs=5e-4)
    at = [np.interp(2.0, run.phase_s, run.desired_mm[:, j]) for j in range(3)]
    assert np.linalg.norm(np.asarray(at) - v.point_mm) <= 0.5
