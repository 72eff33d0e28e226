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
