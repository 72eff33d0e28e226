"""Reproduction run files: round trip, decimation, never overwritten, readable errors."""

from __future__ import annotations

import numpy as np
import pytest

from study.errors import DataFormatError
from study.robot import RUN_COLUMNS, read_run, reproduce, run_path, write_run


@pytest.fixture(scope="module")
def short_run(proto, robot, trajectory):
    t, X = trajectory(proto, n=30)
    return reproduce(t[:10], X[:10], proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot)


def test_round_trip(tmp_path, short_run):
    path = write_run(short_run, run_path(tmp_path / "reproduction", 1), {"source": "sub-01/M2/gmr.tsv"})
    assert path.name == "run-1.tsv" and path.with_suffix(".json").exists()
    back = read_run(path)
    header = path.read_text(encoding="utf-8").split("\n", 1)[0].split("\t")
    assert tuple(header) == RUN_COLUMNS
    np.testing.assert_allclose(back.t_s, short_run.t_s, atol=1e-6)
    np.testing.assert_allclose(back.q, short_run.q, atol=1e-6)
    np.testing.assert_allclose(back.qd, short_run.qd, atol=1e-6)
    np.testing.assert_allclose(back.tip_mm, short_run.tip_mm, atol=1e-6)
    np.testing.assert_allclose(back.desired_mm, short_run.desired_mm, atol=1e-6)
    np.testing.assert_allclose(back.e_rcm_mm, short_run.e_rcm_mm, atol=1e-6)
    np.testing.assert_allclose(back.rcm_mm, short_run.rcm_mm)
    assert back.meta["source"] == "sub-01/M2/gmr.tsv"
    assert back.meta["target"] == "simulation" and back.meta["clean_stop"] is True
    assert back.meta["e_rcm_max_mm"] == pytest.approx(short_run.e_rcm_max_mm)
    assert back.settings == short_run.settings
    assert back.tool_length_m == pytest.approx(short_run.tool_length_m)


def test_decimation_keeps_full_rate_maxima(tmp_path, short_run):
    path = write_run(short_run, tmp_path / "run-2.tsv", decimate=10)
    back = read_run(path)
    n = len(short_run.t_s)
    assert len(back.t_s) == len(range(0, n, 10)) + (0 if (n - 1) % 10 == 0 else 1)
    assert back.t_s[-1] == pytest.approx(short_run.t_s[-1])
    assert back.meta["e_tra_max_mm"] == pytest.approx(short_run.e_tra_max_mm)
    assert back.meta["record_period_s"] == pytest.approx(0.01)


def test_never_overwrites(tmp_path, short_run):
    path = write_run(short_run, tmp_path / "run-1.tsv")
    before = path.read_bytes()
    with pytest.raises(DataFormatError, match="already exists"):
        write_run(short_run, path)
    assert path.read_bytes() == before


def test_reading_a_demo_is_a_clear_error(tmp_path):
    demo = tmp_path / "demo-1.tsv"
    demo.write_text("t_s\tx_mm\ty_mm\tz_mm\n0\t1\t2\t3\n", encoding="utf-8")
    with pytest.raises(DataFormatError, match="not a reproduction run: missing column"):
        read_run(demo)


def test_run_sidecar_round_trip(tmp_path, short_run):
    from study.data import read_json
    from study.robot.runfile import RUN_REQUIRED_KEYS, read_run_sidecar, read_run_table

    meta = {
        "source": "sub-01/M2/gmr.tsv",
        "participant_id": "sub-01",
        "modality": "M2",
        "synthetic": True,
        "protocol": "paper",
    }
    path = write_run(short_run, run_path(tmp_path / "reproduction", 1), meta, decimate=3)
    on_disk = read_json(path.with_suffix(".json"))
    side = read_run_sidecar(path)
    assert side.to_json() == on_disk and list(side.to_json()) == list(on_disk)  # same keys, values and order
    assert side.target == "simulation" and side.kind == "reproduction" and side.source == "sub-01/M2/gmr.tsv"
    np.testing.assert_allclose(side.rcm_mm, short_run.rcm_mm)
    assert side.decimate == 3 and side.e_rcm_max_mm == pytest.approx(short_run.e_rcm_max_mm)
    assert (
        side.recording.modality == "M2"
        and side.recording.clean_stop
        and side.recording.n_rows == len(read_run(path).t_s)
    )
    assert side.recording.extra["protocol"] == "paper" and "start_q_rad" in side.recording.extra
    assert set(RUN_REQUIRED_KEYS) <= set(on_disk)
    table = read_run_table(path)
    assert table.sidecar == side and table.problems == ()


def test_run_sidecar_missing_key_is_a_clear_error(tmp_path, short_run):
    from study.data import read_json, write_json_atomic
    from study.robot.runfile import read_run_sidecar, read_run_table

    path = write_run(short_run, tmp_path / "run-1.tsv")
    side = read_json(path.with_suffix(".json"))
    del side["rcm_mm"]
    write_json_atomic(path.with_suffix(".json"), side)
    with pytest.raises(DataFormatError, match=r"run-1\.json: key 'rcm_mm' is missing"):
        read_run_sidecar(path)
    table = read_run_table(path)  # the rows stay usable; the problem is reported
    assert table.sidecar is None and any("key 'rcm_mm' is missing" in p for p in table.problems)
    assert np.isnan(read_run(path).rcm_mm).all()


def test_write_run_checks_the_run_keys(tmp_path, short_run):
    with pytest.raises(DataFormatError, match=r"run-1\.json: key 'source' is 3, expected a string"):
        write_run(short_run, tmp_path / "run-1.tsv", {"source": 3})
    assert not (tmp_path / "run-1.tsv").exists()


def test_run_numbering(tmp_path, short_run):
    from study.robot.runfile import next_run_number, run_files

    folder = tmp_path / "reproduction"
    assert next_run_number(folder) == 1 and run_files(folder) == []
    write_run(short_run, run_path(folder, 1))
    write_run(short_run, run_path(folder, 3))
    (folder / "run-3-fri.json").write_text("{}", encoding="utf-8")
    assert [k for k, _ in run_files(folder)] == [1, 3] and next_run_number(folder) == 4


def test_update_run_sidecar(tmp_path, short_run):
    from study.data import read_json
    from study.robot.runfile import update_run_sidecar

    path = write_run(short_run, tmp_path / "run-1.tsv")
    before = read_json(path.with_suffix(".json"))
    side = update_run_sidecar(path, replay_check={"ok": True}, replay="replay-1.gif")
    on_disk = read_json(path.with_suffix(".json"))
    assert on_disk == {**before, "replay_check": {"ok": True}, "replay": "replay-1.gif"} and list(on_disk)[
        : len(before)
    ] == list(before)
    assert side.replay == "replay-1.gif" and side.replay_check == {"ok": True}
    with pytest.raises(DataFormatError, match=r"run-1\.json: key 'replay' is 5, expected a string"):
        update_run_sidecar(path, replay=5)


# the LWR 4+ datasheet joint-velocity limits A1..A7 (deg/s), typed here from the datasheet, not the model
DATASHEET_VELOCITY_DEG_S = (110.0, 110.0, 128.0, 128.0, 204.0, 184.0, 184.0)


def test_sidecar_states_the_controller_form_and_the_execution_model(tmp_path, proto, robot, trajectory):
    """What went into the run comes back from the sidecar: the form, its equation, the gains, the
    simulated arm's delay, servo lag and the joint rates the controller holds the command to."""
    from study.robot import ControllerSettings
    from study.robot.runfile import read_run_sidecar

    t, X = trajectory(proto, n=30)
    settings = ControllerSettings(
        secondary="paper", execution_delay_cycles=2, servo_time_constant_s=0.005, velocity_scale=0.5
    )
    run = reproduce(t[:6], X[:6], proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot, settings=settings)
    side = read_run_sidecar(write_run(run, tmp_path / "run-1.tsv"))
    assert side.controller_form() == "paper"
    assert side.controller["equation"] == "eq. (15) as printed"
    assert side.controller["tip_gain_per_s"] == 60.0 and side.controller["rcm_gain_per_s"] == 60.0
    model = side.execution_model
    assert model["target"] == "simulation" and model["period_s"] == 0.001
    assert model["delay_cycles"] == 2 and model["servo_time_constant_s"] == 0.005
    np.testing.assert_allclose(model["joint_velocity_limits_rad_s"], 0.5 * np.radians(DATASHEET_VELOCITY_DEG_S))
    assert model["joint_position_limits"].startswith("the command is clamped")
    assert "FRI latency and packet loss" in model["not_modelled"]
    text = side.execution_description()
    assert "2 control period(s) (2 ms) late" in text and "servo lag of 5 ms" in text and "50 % of the datasheet" in text
    assert read_run(tmp_path / "run-1.tsv").settings == settings  # the added words do not disturb the settings

    exact = reproduce(t[:6], X[:6], proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot)
    side = read_run_sidecar(write_run(exact, tmp_path / "run-2.tsv"))
    assert side.controller_form() == "priority"
    assert side.controller["equation"] == "task priority (Siciliano-Slotine)"
    assert side.execution_model["delay_cycles"] == 0 and side.execution_model["servo_time_constant_s"] == 0.0
    assert "exactly (no delay, no servo lag)" in side.execution_description()
    assert "100 % of the datasheet" in side.execution_description()


def test_controller_form_and_execution_model_read_defensively(tmp_path, short_run):
    """An older sidecar without the facts gives None; a malformed one a DataFormatError naming the key."""
    from study.data import read_json, write_json_atomic
    from study.robot.runfile import read_run_sidecar

    path = write_run(short_run, tmp_path / "run-1.tsv")
    side_path = path.with_suffix(".json")
    original = read_json(side_path)
    old = {k: v for k, v in original.items() if k != "execution_model"}
    old["controller"] = {k: v for k, v in original["controller"].items() if k not in ("secondary", "equation")}
    write_json_atomic(side_path, old)
    side = read_run_sidecar(path)
    assert side.controller_form() is None and side.execution_description() is None
    write_json_atomic(side_path, {k: v for k, v in old.items() if k != "controller"})
    assert read_run_sidecar(path).controller_form() is None

    bad = {**original, "controller": {**original["controller"], "secondary": "pid"}}
    bad["execution_model"] = {**original["execution_model"], "description": 3}
    write_json_atomic(side_path, bad)
    side = read_run_sidecar(path)
    with pytest.raises(DataFormatError, match=r"run-1\.json: key 'controller\.secondary' is 'pid', expected one of"):
        side.controller_form()
    with pytest.raises(DataFormatError, match=r"run-1\.json: key 'execution_model\.description' is 3, expected a str"):
        side.execution_description()
    write_json_atomic(side_path, {**original, "execution_model": "exact"})
    with pytest.raises(DataFormatError, match="execution_model"):
        read_run_sidecar(path)
