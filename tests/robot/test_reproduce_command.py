"""``study reproduce`` and ``reproduce_for_participant``: files in the data layout, the forms, printed maxima."""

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


def test_reproduce_for_participant_writes_both_forms_paper_first(gmr_file, proto):
    """One learned trajectory, two runs: eq. (15) as printed (run-k), task priority (run-k+1), each
    sidecar naming its form and the simulated arm; the printed form keeps the RCM measurably worse."""
    out = gmr_file.parent.parent / "reproduction"
    summaries = reproduce_for_participant(
        gmr_file, out, proto, k=2, replay=True, gif_width=64, gif_height=48, gif_max_frames=4
    )
    assert [s["secondary"] for s in summaries] == ["paper", "priority"]
    for k, summary, form, equation in (
        (2, summaries[0], "paper", "eq. (15) as printed"),
        (3, summaries[1], "priority", "task priority (Siciliano-Slotine)"),
    ):
        assert summary["completed"] and summary["check"]["ok"]
        assert (out / f"run-{k}.tsv").exists() and (out / f"replay-{k}.gif").exists()
        side = read_json(out / f"run-{k}.json")
        assert side["source"] == "sub-01/M2/gmr.tsv"
        assert side["participant_id"] == "sub-01" and side["modality"] == "M2"
        assert side["replay"] == f"replay-{k}.gif" and side["replay_check"]["ok"] is True
        assert side["target"] == "simulation" and side["clean_stop"] is True
        assert side["controller"]["secondary"] == form and side["controller"]["equation"] == equation
        model = side["execution_model"]
        assert model["target"] == "simulation" and model["delay_cycles"] == 0 and model["servo_time_constant_s"] == 0
        run = read_run(out / f"run-{k}.tsv")
        assert run.settings.secondary == form
        assert run.e_tra_max_mm == pytest.approx(summary["e_tra_max_mm"], abs=1e-6)  # 100 Hz file, 1 kHz maxima close
    paper, prio = read_run(out / "run-2.tsv"), read_run(out / "run-3.tsv")
    np.testing.assert_allclose(paper.desired_mm, prio.desired_mm)  # the same X_d
    # measured on this X_d (the first 2.7 s of the contour at 10 mm/s mean): e_tra max 4.8e-3 mm with
    # both forms (the primary task is the same); e_rcm max 0.49 mm with eq. (15) as printed against
    # 5.8e-6 mm with task priority, a factor of about 8e4; the bounds below leave a factor of 2 to 80
    assert summaries[0]["e_tra_max_mm"] <= 0.1 and summaries[1]["e_tra_max_mm"] <= 0.1
    assert 0.2 < summaries[0]["e_rcm_max_mm"] < 1.0
    assert summaries[1]["e_rcm_max_mm"] < 1e-3
    assert summaries[0]["e_rcm_max_mm"] > 1000 * summaries[1]["e_rcm_max_mm"]


def test_reproduce_for_participant_refuses_an_unknown_form(gmr_file, proto):
    out = gmr_file.parent.parent / "reproduction"
    with pytest.raises(ValueError, match="forms: expected one or more of priority, paper, got"):
        reproduce_for_participant(gmr_file, out, proto, forms=("paper", "pid"), replay=False)
    with pytest.raises(ValueError, match="forms"):
        reproduce_for_participant(gmr_file, out, proto, forms=(), replay=False)
    assert not out.exists() or not any(out.iterdir())


def test_cli_reproduce_prints_maxima(gmr_file, capsys):
    rc = main(["reproduce", "--gmr", str(gmr_file), "--no-replay"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "e_tra max" in out and "e_rcm max" in out and "replay check" in out and ": ok;" in out
    repro = gmr_file.parent.parent / "reproduction"
    assert (repro / "run-1.tsv").exists() and not (repro / "replay-1.gif").exists()
    assert "null-space term: task priority (Siciliano-Slotine)" in out
    assert read_json(repro / "run-1.json")["controller"]["secondary"] == "priority"
    # a second call takes the next run number; nothing is overwritten; the form is the one asked for
    assert main(["reproduce", "--gmr", str(gmr_file), "--no-replay", "--secondary", "paper"]) == 0
    assert "null-space term: eq. (15) as printed" in capsys.readouterr().out
    assert (repro / "run-2.tsv").exists()
    side = read_json(repro / "run-2.json")
    assert side["controller"]["secondary"] == "paper" and side["controller"]["equation"] == "eq. (15) as printed"
    assert side["execution_model"]["target"] == "simulation"


def test_cli_trajectory_needs_out(gmr_file, capsys):
    assert main(["reproduce", "--trajectory", str(gmr_file)]) == 3
    assert "--out is required" in capsys.readouterr().err


def test_cli_infeasible_start_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "far.tsv"
    write_demo(path, ("t_s", "x_mm", "y_mm", "z_mm"), np.array([[0.0, 1500.0, 0.0, 100.0], [1.0, 1500.0, 5.0, 100.0]]))
    assert main(["reproduce", "--trajectory", str(path), "--out", str(tmp_path / "r"), "--no-replay"]) == 3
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
    assert main(["reproduce", "--trajectory", str(path), "--out", str(tmp_path / "r")]) == 3
    assert "tracker frame" in capsys.readouterr().err


def _trajectory_with_gap(tmp_path, proto, trajectory, *, flag_invalid: bool):
    """A desired trajectory of 100 rows whose rows 20-79 are NaN (and valid = 0 with ``flag_invalid``)."""
    t, X = trajectory(proto, n=100)
    X = X.copy()
    X[20:80] = np.nan
    columns = ("t_s", "x_mm", "y_mm", "z_mm") + (("valid",) if flag_invalid else ())
    rows = np.column_stack([t, X] + ([np.isfinite(X[:, 0]).astype(float)] if flag_invalid else []))
    path = tmp_path / "gap.tsv"
    write_demo(path, columns, rows, {"synthetic": True})
    return path, t


@pytest.mark.parametrize("flag_invalid", [False, True])
def test_cli_a_gap_in_the_desired_trajectory_is_refused_not_interpolated(
    tmp_path, proto, trajectory, capsys, flag_invalid
):
    """Rows 20-79 NaN: no run is written (it would be X_d invented across the gap), the message says where."""
    path, t = _trajectory_with_gap(tmp_path, proto, trajectory, flag_invalid=flag_invalid)
    out = tmp_path / "r"
    assert main(["reproduce", "--trajectory", str(path), "--out", str(out), "--no-replay"]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "rows 20-79" in err and f"t_s {t[20]:.3f}-{t[79]:.3f} s" in err and "60 of 100" in err
    assert not (out / "run-1.tsv").exists() and not (out / "run-1.json").exists()


def test_a_time_gap_between_valid_samples_is_refused(proto):
    """The library refuses a gap itself: samples 0.01 s apart, then 0.6 s missing (the rows were dropped)."""
    from study.robot import ReproductionError, reproduce

    t = np.concatenate([np.arange(20) * 0.01, 0.8 + np.arange(20) * 0.01])
    X = np.column_stack([-330.0 + t, np.full_like(t, 540.0), np.full_like(t, 100.0)])
    with pytest.raises(ReproductionError, match=r"0\.61 s between samples 19 and 20"):
        reproduce(t, X, proto.rcm.point_mm, np.radians(proto.robot.home_deg))


def test_cli_robot_urdf(tmp_path, capsys):
    out = tmp_path / "lwr.urdf"
    assert main(["robot", "urdf", "--out", str(out), "--tool-length-mm", "250"]) == 0
    text = out.read_text(encoding="utf-8")
    assert '<joint name="lwr_a7" type="revolute">' in text and 'xyz="0 0 0.25"' in text
    assert "250 mm shaft" in capsys.readouterr().out
