"""``study reproduce`` and ``reproduce_for_participant``: files in the data layout, printed maxima."""

from __future__ import annotations

import numpy as np
import pytest

from study.cli import main
from study.data import read_json, write_demo
from study.robot import read_run
from study.sim.scene_reproduce import reproduce_for_participant

GMR_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "z_mm",
    "cov_xx_mm2",
    "cov_xy_mm2",
    "cov_xz_mm2",
    "cov_yy_mm2",
    "cov_yz_mm2",
    "cov_zz_mm2",
)


@pytest.fixture()
def gmr_file(tmp_path, proto, trajectory):
    t, X = trajectory(proto, n=60)
    t, X = t[:12], X[:12]  # about 2.4 s of the contour keeps the test short
    rows = np.column_stack([t, X, np.full((len(t), 6), 0.1)])
    path = tmp_path / "participants" / "sub-01" / "M2" / "gmr.tsv"
    write_demo(path, GMR_COLUMNS, rows, {"synthetic": True, "modality": "M2"})
    return path


def test_reproduce_for_participant_writes_the_layout(gmr_file, proto):
    out = gmr_file.parent.parent / "reproduction"
    summary = reproduce_for_participant(
        gmr_file, out, proto, k=2, replay=True, gif_width=64, gif_height=48, gif_max_frames=4
    )
    assert summary["completed"] and summary["check"]["ok"]
    assert summary["e_tra_max_mm"] <= 0.1 and summary["e_rcm_max_mm"] <= 0.5
    assert (out / "run-2.tsv").exists() and (out / "replay-2.gif").exists()
    side = read_json(out / "run-2.json")
    assert side["source"] == "sub-01/M2/gmr.tsv"
    assert side["participant_id"] == "sub-01" and side["modality"] == "M2"
    assert side["replay"] == "replay-2.gif" and side["replay_check"]["ok"] is True
    assert side["target"] == "simulation" and side["clean_stop"] is True
    run = read_run(out / "run-2.tsv")
    assert run.e_tra_max_mm == pytest.approx(summary["e_tra_max_mm"], abs=1e-6)  # 100 Hz file, 1 kHz maxima close


def test_cli_reproduce_prints_maxima(gmr_file, capsys):
    rc = main(["reproduce", "--gmr", str(gmr_file), "--no-replay"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "e_tra max" in out and "e_rcm max" in out and "replay check" in out and ": ok;" in out
    repro = gmr_file.parent.parent / "reproduction"
    assert (repro / "run-1.tsv").exists() and not (repro / "replay-1.gif").exists()
    # a second call takes the next run number; nothing is overwritten
    assert main(["reproduce", "--gmr", str(gmr_file), "--no-replay"]) == 0
    assert (repro / "run-2.tsv").exists()


def test_cli_trajectory_needs_out(gmr_file, capsys):
    assert main(["reproduce", "--trajectory", str(gmr_file)]) == 2
    assert "--out is required" in capsys.readouterr().err


def test_cli_infeasible_start_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "far.tsv"
    write_demo(path, ("t_s", "x_mm", "y_mm", "z_mm"), np.array([[0.0, 1500.0, 0.0, 100.0], [1.0, 1500.0, 5.0, 100.0]]))
    assert main(["reproduce", "--trajectory", str(path), "--out", str(tmp_path / "r"), "--no-replay"]) == 2
    err = capsys.readouterr().err
    assert "manual insertion impossible" in err and "out_of_reach" in err
    assert not (tmp_path / "r" / "run-1.tsv").exists()


def test_cli_tracker_frame_is_refused(tmp_path, capsys):
    path = tmp_path / "demo-1.tsv"
    write_demo(
        path,
        ("t_s", "x_mm", "y_mm", "z_mm"),
        np.array([[0.0, 1.0, 2.0, 3.0], [1.0, 1.0, 2.0, 4.0]]),
        {"frame": "tracker"},
    )
    assert main(["reproduce", "--trajectory", str(path), "--out", str(tmp_path / "r")]) == 2
    assert "tracker frame" in capsys.readouterr().err


def test_cli_robot_urdf(tmp_path, capsys):
    out = tmp_path / "lwr.urdf"
    assert main(["robot", "urdf", "--out", str(out), "--tool-length-mm", "250"]) == 0
    text = out.read_text(encoding="utf-8")
    assert '<joint name="lwr_a7" type="revolute">' in text and 'xyz="0 0 0.25"' in text
    assert "250 mm shaft" in capsys.readouterr().out
