"""Shared control over FRI against the virtual KRC (lock-step clock, bounded): joint impedance with stiffness,
three adaptations mid-run, a refused one, the run file with its sidecar."""

from __future__ import annotations

import json
import queue

import numpy as np
import pandas as pd
import pytest
from scipy.interpolate import CubicSpline

from study.devices.fri.shared import run_shared_over_fri
from study.learning import GaussianTrajectory
from study.robot import OperatorEvent, SharedControl, reproduce_shared, write_run
from study.robot.runfile import RUN_COLUMNS, SHARED_COLUMNS
from study.sim.krc.process import KrcProcess, free_udp_port


@pytest.fixture(scope="module")
def setup(proto):
    """A 4 s minimum-jerk stretch of the contour, starting and ending at rest."""
    c = proto.contour.sample(400)[:100]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    tau = np.linspace(0.0, 1.0, 81)
    s = (10 * tau**3 - 15 * tau**4 + 6 * tau**5) * arc[-1]
    X = np.column_stack([np.interp(s, arc, c[:, k]) for k in range(3)])
    cov = np.broadcast_to(np.diag([4.0, 4.0, 2.0]), (len(tau), 3, 3)).copy()
    return GaussianTrajectory(tau * 4.0, X, cov), np.asarray(proto.rcm.point_mm), np.radians(proto.robot.home_deg)


def _offset(traj, phase, d):
    return tuple(CubicSpline(traj.t_s, traj.mean_mm)(phase) + np.asarray(d, dtype=float))


def _over_fri(setup, robot, proto, events=(), inputs=None, mode="joint_impedance"):
    traj, rcm, q0 = setup
    control = SharedControl(traj, rcm, q0, robot=robot)
    port = free_udp_port()
    with KrcProcess(port, participant=False, lockstep=True, cycle_ms=1.0, max_seconds=60.0) as krc:
        summary = run_shared_over_fri(
            control,
            port,
            events=events,
            inputs=inputs,
            control_mode=mode,
            max_rcm_error_mm=proto.rcm.max_error_mm,
            connect_timeout_s=30.0,  # the KRC process may start slowly on a loaded machine
        )
        krc.wait(10.0)
    return control, summary


def test_three_adaptations_over_fri_in_joint_impedance(setup, robot, proto, tmp_path):
    traj = setup[0]
    inputs: queue.Queue = queue.Queue()
    events = [
        OperatorEvent(0.4, "via_point", t_s=1.4, point_mm=_offset(traj, 1.4, [1.5, -1.0, 0.0]), sd_mm=0.5),
        OperatorEvent(1.4, "via_point", t_s=2.4, point_mm=_offset(traj, 2.4, [-1.0, 1.5, 0.5]), sd_mm=0.3),
        OperatorEvent(2.2, "via_point", t_s=3.2, point_mm=_offset(traj, 3.2, [0.0, -1.5, -0.5]), sd_mm=1.0),
        OperatorEvent(2.4, "via_point", t_s=3.5, point_mm=_offset(traj, 3.5, [300.0, 0.0, 0.0])),
        OperatorEvent(2.6, "hold"),
        OperatorEvent(3.4, "resume"),
    ]
    control, summary = _over_fri(setup, robot, proto, events, inputs)
    assert summary.completed, summary.stop_reason
    assert summary.control_mode == "joint_impedance"
    # the arm (as measured) kept the RCM
    assert summary.max_rcm_error_mm <= 0.5 and summary.e_rcm_measured_mm.max() <= 0.5
    accepted = [v.accepted for v in control.via_points]
    assert accepted == [True, True, True, False], [v.reason for v in control.via_points]
    assert "reach" in control.via_points[3].reason or "velocity" in control.via_points[3].reason
    # every input is logged, with its run time at or after the scripted time
    ev = summary.events
    assert [e["action"] for e in ev] == ["via_point"] * 3 + ["refused", "hold", "resume"]
    assert all(e["at_s"] >= s.at_s - 1e-9 for e, s in zip(ev, events, strict=True))
    # the hold: the phase stood still while the rate was 0, and so did the measured arm
    held = summary.rate == 0.0
    assert held.sum() > 100
    assert np.ptp(summary.phase_s[held]) <= 1e-12
    assert np.max(np.ptp(summary.q_measured_rad[np.flatnonzero(held)[5:]], axis=0)) < 1e-6
    # joint command continuous: the largest step of the commanded velocity <= 3x the normal one (the same
    # run's, outside the blend windows), and the measured joints follow the command
    dqd = np.max(np.abs(np.diff(summary.qd_rad_s, axis=0)), axis=1)
    in_blend = np.zeros(len(dqd), dtype=bool)
    assert len(control.blend_windows) == 3
    for _, phi0, length in control.blend_windows:
        in_blend |= (summary.phase_s[:-1] >= phi0 - 1e-9) & (summary.phase_s[:-1] <= phi0 + length + 1e-3)
    assert dqd.max() <= 3.0 * dqd[~in_blend].max()
    # the measured joints are the previous cycle's command (a cycle the KRC had no fresh answer for, it
    # holds: then they lag by one cycle more, never by more than two cycles' motion)
    lag = np.max(np.abs(summary.q_measured_rad[1:] - summary.q_commanded_rad[:-1]), axis=1)
    assert np.mean(lag <= 1e-6) >= 0.99  # the wire carries float32 joints
    assert lag.max() <= 2.0 * np.max(np.abs(summary.qd_rad_s)) * 0.001 + 1e-9
    # the executed desired passes within max(0.1 mm, sd) of each accepted via-point
    for v in control.via_points[:3]:
        at = [np.interp(v.t_s, summary.phase_s, summary.desired_mm[:, j]) for j in range(3)]
        assert np.linalg.norm(np.asarray(at) - v.point_mm) <= max(0.1, v.sd_mm)
    # the run file: the adaptations in the sidecar, the columns read by pandas
    run = summary.to_run(control)
    path = write_run(run, tmp_path / "M3" / "run-1.tsv", summary.run_meta(), decimate=5)
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["target"] == "fri" and side["execution_model"]["target"] == "fri"
    assert "joint impedance" in side["execution_model"]["description"]
    assert [v["accepted"] for v in side["shared_control"]["via_points"]] == accepted
    assert [h["action"] for h in side["shared_control"]["holds"]] == ["hold", "resume"]
    assert side["shared_control"]["n_refused"] == 1
    df = pd.read_csv(path, sep="\t", comment="#")
    assert tuple(df.columns) == RUN_COLUMNS + SHARED_COLUMNS
    assert df["e_rcm_mm"].max() <= 0.5


def test_a_refused_adaptation_leaves_the_run_on_the_old_trajectory(setup, robot, proto):
    traj, rcm, q0 = setup
    far = [OperatorEvent(0.5, "via_point", t_s=2.0, point_mm=_offset(traj, 2.0, [300.0, 0.0, 0.0]))]
    control, summary = _over_fri(setup, robot, proto, far, mode="joint_position")
    assert summary.completed, summary.stop_reason
    rec = control.via_points[0]
    assert not rec.accepted and rec.reason
    # the controller does not depend on timing: the commands are those of the unadapted simulated run
    sim = reproduce_shared(traj, rcm, q0, robot=robot)
    n = min(len(sim.q), len(summary.q_commanded_rad))
    assert n >= len(sim.q) - 1
    np.testing.assert_allclose(summary.q_commanded_rad[: n - 1], sim.q[1:n], atol=1e-12)
    np.testing.assert_allclose(summary.desired_mm[:n], sim.desired_mm[:n], atol=1e-12)
