"""`study reproduce --robot fri`: the checked run streamed to the virtual KRC over FRI, guarded."""

import json

import numpy as np

from study.cli import main as study_main
from study.data import JOINT_COLUMNS, read_demo
from study.protocol import load_protocol
from study.robot.kinematics import LWR4
from study.sim.krc.process import KrcProcess, free_udp_port


def _trajectory(path, proto, seconds=1.5):
    start = proto.contour.sample(200)[:12]  # the first ~9 mm of the contour
    t = np.linspace(0.0, seconds, len(start))
    with open(path, "w") as f:
        f.write("t_s\tx_mm\ty_mm\tz_mm\n")
        for ti, p in zip(t, start):
            f.write(f"{ti:.6f}\t{p[0]:.6f}\t{p[1]:.6f}\t{p[2]:.6f}\n")


def test_reproduce_streams_the_checked_run_to_the_virtual_krc(tmp_path, capsys):
    proto = load_protocol()
    traj = tmp_path / "line.tsv"
    _trajectory(traj, proto)
    port = free_udp_port()
    with KrcProcess(port, participant=False, lockstep=True, cycle_ms=1.0, max_seconds=60.0) as krc:
        code = study_main(
            [
                "reproduce",
                "--trajectory",
                str(traj),
                "--out",
                str(tmp_path / "rep"),
                "--no-replay",
                "--robot",
                "fri",
                "--fri-port",
                str(port),
            ]
        )
        report = krc.wait(10.0)
    out = capsys.readouterr().out
    assert code == 0, out
    record = json.loads((tmp_path / "rep" / "run-1-fri.json").read_text())
    run = read_demo(tmp_path / "rep" / "run-1.tsv")
    assert record["completed"] is True and record["target"] == "fri"
    # the record says which controller computed the joints and that the robot over FRI executed them
    assert record["controller"]["secondary"] == "priority"
    assert record["controller"]["equation"] == "task priority (Siciliano-Slotine)"
    model = record["execution_model"]
    assert model["target"] == "fri" and model["delay_cycles"] is None and model["servo_time_constant_s"] is None
    assert model["description"].startswith("the robot over FRI in joint position control")
    assert f"UDP {port}" in model["description"]
    assert json.loads((tmp_path / "rep" / "run-1.json").read_text())["execution_model"]["target"] == "simulation"
    assert record["n_commanded"] >= len(run.data)  # the approach ramp from the KRC's pose, then every sample
    # what the KRC measured while commanding stays on the RCM (eq. 17), as the simulation said
    assert record["max_measured_rcm_error_mm"] < proto.rcm.max_error_mm
    assert report is not None
    # the arm ended where the run ended: the KRC's last measured joints put the tip at the run's last tip
    q_end = np.array(record["q_measured_end_rad"])
    np.testing.assert_allclose(q_end, [run.column(c)[-1] for c in JOINT_COLUMNS], atol=1e-4)
    tip = LWR4(proto.tool.shaft_length_mm / 1000.0).tool_tip(q_end) * 1000.0
    np.testing.assert_allclose(tip, run.points_mm[-1], atol=0.1)


def test_reproduce_refuses_to_send_a_run_that_failed_its_check(tmp_path, capsys):
    proto = load_protocol()
    traj = tmp_path / "far.tsv"
    _trajectory(traj, proto)
    header, *rows = traj.read_text().splitlines()
    # a jump of 15 cm along y after 0.7 s: the controller cannot track it within the velocity limits
    shifted = []
    for r in rows:
        t, x, y, z = (float(v) for v in r.split("\t"))
        shifted.append(f"{t:.6f}\t{x:.6f}\t{y + (150.0 if t > 0.7 else 0.0):.6f}\t{z:.6f}")
    traj.write_text("\n".join([header, *shifted]) + "\n")
    code = study_main(
        [
            "reproduce",
            "--trajectory",
            str(traj),
            "--out",
            str(tmp_path / "rep"),
            "--no-replay",
            "--robot",
            "fri",
            "--fri-port",
            str(free_udp_port()),
        ]
    )
    out = capsys.readouterr().out
    assert code == 1
    assert "not sent to the robot" in out
    assert not (tmp_path / "rep" / "run-1-fri.json").exists()
