"""Data layout v1: round trips, truncated files, bad headers, crash-safe sidecars."""

import json

import numpy as np
import pytest

from study.data import (
    DemoWriter,
    Participant,
    append_jsonl,
    demo_numbers,
    demo_path,
    read_demo,
    read_json,
    read_jsonl,
    read_participants,
    sidecar_path,
    write_demo,
    write_json_atomic,
    write_participants,
)
from study.errors import DataFormatError

COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "valid", "frame")


def _rows(n=50, seed=0):
    rng = np.random.default_rng(seed)
    rows = np.column_stack(
        [np.arange(n) * 0.05, rng.normal(-334, 10, n), rng.normal(523, 10, n), rng.normal(104, 2, n),
         rng.normal(size=(n, 4)), np.ones(n), np.arange(n) + 1000]
    )
    rows[7, 1:4] = np.nan
    rows[7, 8] = 0
    return rows


def test_demo_round_trip(tmp_path):
    rows = _rows()
    path = demo_path(tmp_path, "sub-01", "M2", 1)
    table = write_demo(path, COLUMNS, rows, {"modality": "M2", "rate_hz": 20.0, "synthetic": True})
    assert table.columns == COLUMNS
    np.testing.assert_allclose(table.data, rows, atol=5e-7, equal_nan=True)
    assert table.fault is None
    assert table.meta["clean_stop"] is True
    assert table.meta["n_rows"] == 50 and table.meta["n_invalid"] == 1
    assert table.meta["format_version"] == 1 and table.meta["modality"] == "M2"
    assert table.valid.sum() == 49 and not table.valid[7]
    assert demo_numbers(tmp_path, "sub-01", "M2") == [1]


def test_sidecar_says_unclean_until_closed(tmp_path):
    path = tmp_path / "demo-1.tsv"
    w = DemoWriter(path, COLUMNS[:4], {"modality": "M1"})
    w.write_row((0.0, 1.0, 2.0, 3.0))
    w.write_row({"t_s": 0.001, "x_mm": 1.1, "y_mm": 2.1, "z_mm": 3.1})
    # as a crashed recorder leaves it: rows on disk, sidecar says the stop was not clean
    mid = read_demo(path)
    assert len(mid.data) == 2 and mid.meta["clean_stop"] is False
    w.close(clean=False, reason="device lost: tracker stopped answering")
    end = read_demo(path)
    assert end.meta["clean_stop"] is False
    assert end.meta["stop_reason"].startswith("device lost")


def test_writer_never_overwrites(tmp_path):
    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.zeros((2, 4)))
    with pytest.raises(DataFormatError, match="never overwritten"):
        DemoWriter(path, COLUMNS[:4])


def test_truncated_file_keeps_rows_before_the_fault(tmp_path):
    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS, _rows(20))
    raw = path.read_bytes()
    cut = raw[: len(raw) - 9]  # cut inside the last row
    path.write_bytes(cut)
    table = read_demo(path)
    assert len(table.data) == 19
    assert table.fault.startswith(f"{path}:21: truncated last line")
    with pytest.raises(DataFormatError, match=r":21: truncated"):
        read_demo(path, strict=True)


def test_corrupt_cell_names_file_line_and_column(tmp_path):
    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.arange(40.0).reshape(10, 4))
    lines = path.read_text().splitlines(keepends=True)
    lines[5] = lines[5].replace(lines[5].split("\t")[2], "12,5")
    path.write_text("".join(lines))
    table = read_demo(path)
    assert len(table.data) == 4
    assert f"{path}:6: column 'y_mm' has the non-numeric value '12,5'" in table.fault


@pytest.mark.parametrize(
    ("header", "message"),
    [("", "missing header"), ("t_s\tx_mm\ty_mm", "missing the required column"), ("t_s\tx_mm\ty_mm\tz_mm\tx_mm", "repeats the column")],
)
def test_bad_header(tmp_path, header, message):
    path = tmp_path / "demo-1.tsv"
    path.write_text(header + "\n0\t1\t2\t3\n")
    with pytest.raises(DataFormatError, match=message):
        read_demo(path)


def test_missing_sidecar_is_reported_not_fatal(tmp_path):
    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.zeros((3, 4)))
    sidecar_path(path).unlink()
    table = read_demo(path)
    assert table.meta is None and "sidecar missing" in table.problems[0]


def test_participants_round_trip(tmp_path):
    people = [
        Participant("sub-01", 26, "m", "right", True, ("M1", "M2"), True, "2026-12-14T10:00:00+00:00"),
        Participant("sub-02", None, "f", "left", False, ("M2", "M1")),
    ]
    write_participants(tmp_path, people)
    assert read_participants(tmp_path) == people
    assert (tmp_path / "participants.tsv").read_text().splitlines()[0].split("\t")[:6] == [
        "participant_id", "age", "sex", "handedness", "consent", "modality_order"]


@pytest.mark.parametrize("pid", ["Jane Doe", "01", "sub-", "sub-0 1"])
def test_participant_ids_are_pseudonyms(pid):
    with pytest.raises(DataFormatError, match="sub-<letters and digits>"):
        Participant(pid, 30, "m", "right", True, ("M1", "M2"))


def test_participants_bad_row(tmp_path):
    (tmp_path / "participants.tsv").write_text(
        "participant_id\tage\tsex\thandedness\tconsent\tmodality_order\tsynthetic\tenrolled_utc\n"
        "sub-01\tthirty\tm\tright\tyes\tM1,M2\tno\t\n"
    )
    with pytest.raises(DataFormatError, match=r"participants.tsv:2: age 'thirty'"):
        read_participants(tmp_path)


def test_json_atomic_and_jsonl(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"x": np.array([1.0, 2.0]), "n": np.int64(3)})
    assert read_json(tmp_path / "a.json") == {"x": [1.0, 2.0], "n": 3}
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    log = tmp_path / "session.jsonl"
    for i in range(3):
        append_jsonl(log, {"event": "step", "i": i})
    with open(log, "a") as f:
        f.write('{"event": "cut')  # a record cut by a crash
    records, fault = read_jsonl(log)
    assert [r["i"] for r in records] == [0, 1, 2]
    assert fault.startswith(f"{log}:4:")
    (tmp_path / "bad.json").write_text("{\n oops")
    with pytest.raises(DataFormatError, match=r"bad.json: line 2"):
        read_json(tmp_path / "bad.json")
    json.loads((tmp_path / "a.json").read_text())
