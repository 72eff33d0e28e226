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
from study.data.layout import check_participant_id, read_registry
from study.errors import DataFormatError

COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "valid", "frame")


def _rows(n=50, seed=0):
    rng = np.random.default_rng(seed)
    rows = np.column_stack(
        [
            np.arange(n) * 0.05,
            rng.normal(-334, 10, n),
            rng.normal(523, 10, n),
            rng.normal(104, 2, n),
            rng.normal(size=(n, 4)),
            np.ones(n),
            np.arange(n) + 1000,
        ]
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
    [
        ("", "missing header"),
        ("t_s\tx_mm\ty_mm", "missing the required column"),
        ("t_s\tx_mm\ty_mm\tz_mm\tx_mm", "repeats the column"),
    ],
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
        "participant_id",
        "age",
        "sex",
        "handedness",
        "consent",
        "modality_order",
    ]


@pytest.mark.parametrize(
    "pid",
    [
        "Jane Doe",
        "01",
        "sub-",
        "sub-0 1",
        "sub-JohnSmith",  # a name
        "sub-JS01",  # initials
        "sub-19850312",  # a birth date
        "sub-120385",  # a birth date, day first
        "sub-1985",  # a birth year
        "sub-0312",  # a day and month
        "sub-1",  # one digit: ids are zero-padded, sub-01
        "sub-00",  # no participant number 0
        "sub-000",
        "sub-01\n",  # a trailing newline passes a `$` pattern
        "sub-\u0661\u0662",  # Arabic-Indic digits are digits to str.isdigit and \\d
        "sub-" + "1" * 300,  # the id that made enrol fail with "File name too long"
        "sub-01/../sub-02",
    ],
)
def test_participant_ids_are_pseudonyms(pid):
    with pytest.raises(DataFormatError, match="not a pseudonym"):
        Participant(pid, 30, "m", "right", True, ("M1", "M2"))


@pytest.mark.parametrize("pid", ["sub-01", "sub-09", "sub-10", "sub-99", "sub-100", "sub-001", "sub-999"])
def test_numbered_pseudonyms_are_accepted(pid):
    assert Participant(pid, 30, "m", "right", True, ("M1", "M2")).participant_id == pid


def test_the_error_shows_a_long_id_shortened():
    with pytest.raises(DataFormatError) as info:
        check_participant_id("sub-" + "a" * 300)
    assert len(str(info.value)) < 400 and "304 characters" in str(info.value)


def test_participants_bad_row(tmp_path):
    (tmp_path / "participants.tsv").write_text(
        "participant_id\tage\tsex\thandedness\tconsent\tmodality_order\tsynthetic\tenrolled_utc\n"
        "sub-01\tthirty\tm\tright\tyes\tM1,M2\tno\t\n"
    )
    with pytest.raises(DataFormatError, match=r"participants.tsv:2: age 'thirty'"):
        read_participants(tmp_path)


HEADER = "participant_id\tage\tsex\thandedness\tconsent\tmodality_order\tsynthetic\tenrolled_utc\n"


def test_the_registry_reader_names_each_bad_row(tmp_path):
    """read_registry keeps the good rows and says, per line, what is wrong with the others."""
    rows = [
        "sub-01\t30\tm\tright\tyes\tM1,M2\tno\t2026-01-01T00:00:00+00:00",  # 2: good
        "sub-02\t31\tf\tright\tNo\tM2,M1\tno\t",  # 3: consent with a capital N
        "sub-03\t28x\tm\tright\tyes\tM1,M2\tno\t",  # 4: age
        "sub 04\t30\tm\tright\tyes\tM1,M2\tno\t",  # 5: id with a space
        "sub-05\t30\tm\tright\tyes\tM1,M2\tno",  # 6: a value missing
        "sub-06\t\uff12\uff18\tm\tright\tyes\tM1,M2\tno\t",  # 7: full-width digits, int() would take them
        "sub-07\t30\tm\tright\tyes\tM1,M2\tno\tyesterday",  # 8: not a time
        "sub-08\tn/a\tn/a\tn/a\tno\tM2,M1\tyes\t",  # 9: good
        "sub-008\t30\tm\tright\tyes\tM1,M2\tno\t",  # 10: the same number as sub-08
    ]
    (tmp_path / "participants.tsv").write_text(HEADER + "\n".join(rows) + "\n", encoding="utf-8")
    reg = read_registry(tmp_path)
    assert [p.participant_id for p in reg.participants] == ["sub-01"]
    got = {p.line: p.reason for p in reg.problems}
    assert sorted(got) == [3, 4, 5, 6, 7, 8, 9, 10]
    assert "consent must be yes or no" in got[3] and "'No'" in got[3]
    assert "age '28x' is not a whole number" in got[4]
    assert "not a pseudonym" in got[5]
    assert "expected 8 values, found 7" in got[6]
    assert "is not a whole number" in got[7]
    assert "enrolled_utc" in got[8]
    assert "number 8" in got[9] and "number 8" in got[10]
    assert reg.problem_for("sub-02").line == 3 and reg.problem_for("sub-99") is None
    with pytest.raises(DataFormatError, match=r"participants.tsv:3: consent must be yes or no"):
        read_participants(tmp_path)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"\x00\xff\xfe\x89PNG", "not UTF-8 text"),
        (
            HEADER.encode() + b"sub-" + b"1" * 5000 + b"\t30\tm\tright\tyes\tM1\tno\t\n",
            None,
        ),  # int() refuses 5000 digits
        (b"", "expected the header"),
        (
            HEADER.encode() + b"sub-01\t30\tm\tright\tyes\tM1,M2\tno\t" + b"x" * 200_000 + b"\n",
            r"participants.tsv:2: .*field",
        ),
    ],
)
def test_an_unreadable_registry_is_one_clear_error(tmp_path, content, match):
    (tmp_path / "participants.tsv").write_bytes(content)
    if match is None:  # readable, the row is the problem
        assert "5004 characters" in read_registry(tmp_path).problems[0].reason
        return
    with pytest.raises(DataFormatError, match=match):
        read_registry(tmp_path)


def test_a_registry_that_is_not_a_regular_file(tmp_path):
    import os

    (tmp_path / "participants.tsv").mkdir()
    with pytest.raises(DataFormatError, match="not a regular file"):
        read_participants(tmp_path)
    os.rmdir(tmp_path / "participants.tsv")
    os.mkfifo(tmp_path / "participants.tsv")  # would block an open() for reading
    with pytest.raises(DataFormatError, match="not a regular file"):
        read_participants(tmp_path)
    os.unlink(tmp_path / "participants.tsv")
    assert read_participants(tmp_path) == []  # no registry yet: nobody enrolled
    with pytest.raises(DataFormatError, match="participants.tsv is missing"):
        read_registry(tmp_path)


def test_a_registry_with_a_bom_and_crlf_reads(tmp_path):
    """A registry saved by a spreadsheet (UTF-8 BOM, CRLF line ends) is still the same registry."""
    text = HEADER + "sub-01\t30\tm\tright\tyes\tM1,M2\tno\t\n"
    (tmp_path / "participants.tsv").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    assert [p.participant_id for p in read_participants(tmp_path)] == ["sub-01"]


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


# --- the typed demo sidecar (DemoSidecar): one reader/writer pair --------------------------------------------


def test_sidecar_round_trip_keeps_keys_values_and_order(tmp_path):
    from study.data import DemoSidecar, read_sidecar

    path = tmp_path / "M2" / "demo-3.tsv"
    meta = {
        "participant_id": "sub-01",
        "modality": "M2",
        "repetition": 2,
        "synthetic": True,
        "source_device": "polaris_vicra (sim)",
        "rate_hz": 20,
        "frame": "base",
        "calibration": "sub-01/calibration.json",
        "point": "tip",
        "simulation": {"seed": 4},
    }
    w = DemoWriter(path, COLUMNS[:4] + ("valid",), meta)
    opened = read_json(sidecar_path(path))
    # the keys the writer has always written, in the order it has always written them
    assert list(opened) == ["format_version", *meta, "columns", "start_time_utc", "clean_stop", "n_rows", "n_invalid"]
    assert (
        opened["n_rows"] is None
        and opened["n_invalid"] is None
        and opened["rate_hz"] == 20
        and isinstance(opened["rate_hz"], int)
    )
    side = read_sidecar(path)
    assert side.to_json() == opened and list(side.to_json()) == list(opened)
    assert (side.clean_stop, side.n_rows, side.modality, side.repetition, side.rate_hz) == (False, None, "M2", 2, 20)
    assert side.extra == {"point": "tip", "simulation": {"seed": 4}}
    w.write_row((0.0, 1.0, 2.0, 3.0, 1))
    w.write_row((0.05, float("nan"), float("nan"), float("nan"), 0))
    closed_meta = w.close(reason="stopped", extra={"discarded": True})
    on_disk = read_json(sidecar_path(path))
    assert closed_meta == on_disk
    assert list(on_disk) == list(opened) + ["stop_reason", "end_time_utc", "discarded"]
    back = read_sidecar(path)
    assert back.to_json() == on_disk and list(back.to_json()) == list(on_disk)
    assert (back.clean_stop, back.n_rows, back.n_invalid, back.stop_reason, back.discarded) == (
        True,
        2,
        1,
        "stopped",
        True,
    )
    assert w.sidecar == back
    # a record built in code writes the documented keys that are set, in the documented order
    made = DemoSidecar(
        format_version=1, columns=("t_s", "x_mm", "y_mm", "z_mm"), clean_stop=True, n_rows=0, modality="M1"
    )
    assert list(made.to_json()) == ["format_version", "modality", "columns", "clean_stop", "n_rows"]
    assert DemoSidecar.from_json(made.to_json(), "x.json") == made
    table = read_demo(path)
    assert table.sidecar == back and table.clean_stop and table.problems == ()


@pytest.mark.parametrize("key", ["format_version", "columns", "clean_stop", "n_rows"])
def test_sidecar_missing_required_key_names_file_and_key(tmp_path, key):
    from study.data import read_sidecar

    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.zeros((2, 4)), {"modality": "M1"})
    meta = read_json(sidecar_path(path))
    del meta[key]
    write_json_atomic(sidecar_path(path), meta)
    with pytest.raises(
        DataFormatError, match=rf"demo-1\.json: key '{key}' is missing; it is required in format version 1"
    ):
        read_sidecar(path)
    # read_demo keeps the rows and says what is wrong with the sidecar
    table = read_demo(path)
    assert len(table.data) == 2 and table.sidecar is None and table.meta == meta
    assert any(f"key '{key}' is missing" in p for p in table.problems)


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("rate_hz", "fast", "a number"),
        ("clean_stop", "yes", "true or false"),
        ("n_rows", 2.5, "a whole number"),
        ("modality", 2, "a string"),
        ("columns", "t_s x_mm", "the list of column names"),
        ("format_version", 2, None),
    ],
)
def test_sidecar_wrong_type_names_file_and_key(tmp_path, key, value, expected):
    from study.data import read_sidecar

    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.zeros((1, 4)), {"modality": "M1", "rate_hz": 20.0})
    meta = read_json(sidecar_path(path))
    meta[key] = value
    write_json_atomic(sidecar_path(path), meta)
    match = (
        r"demo-1\.json: format_version 2, this reader knows 1"
        if expected is None
        else rf"demo-1\.json: key '{key}' is .*, expected {expected}"
    )
    with pytest.raises(DataFormatError, match=match):
        read_sidecar(path)


def test_writer_rejects_a_documented_key_of_the_wrong_type(tmp_path):
    with pytest.raises(DataFormatError, match=r"demo-1\.json: key 'repetition' is 'two', expected a whole number"):
        DemoWriter(tmp_path / "demo-1.tsv", COLUMNS[:4], {"repetition": "two"})
    assert not (tmp_path / "demo-1.tsv").exists()


def test_numbering_of_demos_and_runs(tmp_path):
    from study.data import demo_files, next_demo_number, numbered_files

    folder = tmp_path / "sub-01" / "M1"
    assert demo_files(folder) == [] and next_demo_number(tmp_path, "sub-01", "M1") == 1
    names = ("demo-10.tsv", "demo-2.tsv", "demo-02.tsv", "demo-0.tsv", "demo-1-old.tsv", "demo-x.tsv", "demo-3.json")
    for name in (*names, "run-1.tsv"):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text("t_s\tx_mm\ty_mm\tz_mm\n", encoding="utf-8")
    assert demo_files(folder) == [(2, folder / "demo-2.tsv"), (10, folder / "demo-10.tsv")]
    assert demo_numbers(tmp_path, "sub-01", "M1") == [2, 10]
    assert next_demo_number(tmp_path, "sub-01", "M1") == 11
    assert next_demo_number(tmp_path, "sub-01", "M1", used={12}) == 13  # handed out, not yet on disk
    assert numbered_files(folder, "run") == [(1, folder / "run-1.tsv")]


def test_update_sidecar_keeps_the_other_keys_and_checks_the_change(tmp_path):
    from study.data import read_sidecar, update_sidecar

    path = tmp_path / "demo-1.tsv"
    write_demo(path, COLUMNS[:4], np.zeros((2, 4)), {"modality": "M1", "device_note": "x"})
    before = read_json(sidecar_path(path))
    after = update_sidecar(path, discarded=True, stop_reason="discarded: tremor")
    on_disk = read_json(sidecar_path(path))
    assert list(on_disk) == list(before) + ["discarded"] and on_disk["stop_reason"] == "discarded: tremor"
    assert {k: v for k, v in on_disk.items() if k not in ("discarded", "stop_reason")} == {
        k: v for k, v in before.items() if k != "stop_reason"
    }
    assert after == read_sidecar(path) and after.discarded is True
    with pytest.raises(DataFormatError, match=r"demo-1\.json: key 'interrupted' is 'yes', expected true or false"):
        update_sidecar(path, interrupted="yes")
    assert read_json(sidecar_path(path)) == on_disk  # nothing written


def _cell_as_documented(value):
    """docs/data-format.md: integers and flags as integers, every other number with 6 decimals, NaN as nan."""
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    return "nan" if v != v else f"{v:.6f}"


def test_rows_of_every_cell_type_are_written_as_documented(tmp_path):
    rng = np.random.default_rng(5)
    specials = [np.nan, -np.nan, np.inf, -np.inf, -0.0, 0.0, 5e-7, 1.5e-6, -2.5e-6, 1e300, -1e-300, 123456789.1234565]

    def a_float():
        return float(rng.choice(specials)) if rng.uniform() < 0.3 else float(rng.normal() * 10.0 ** rng.integers(-8, 9))

    makers = [
        a_float,
        lambda: np.float64(rng.normal() * 1e3),
        lambda: np.float32(rng.normal()),
        lambda: int(rng.integers(-(2**40), 2**40)),
        lambda: bool(rng.integers(0, 2)),
        lambda: np.int64(rng.integers(-(2**62), 2**62)),
        lambda: np.int32(rng.integers(-(2**31), 2**31)),
        lambda: np.bool_(rng.integers(0, 2)),
        lambda: np.uint16(rng.integers(0, 2**16)),
    ]
    columns = ("t_s", "x_mm", "y_mm", "z_mm", "a", "b", "c")
    rows = []
    for k in range(400):
        # mostly rows of one type combination (the writer keeps a template per combination), some mixed
        kinds = [0, 0, 3, 0, 4, 5, 1] if k % 2 else rng.integers(0, len(makers), len(columns))
        rows.append(tuple(makers[kind]() for kind in kinds))
    path = tmp_path / "demo-1.tsv"
    with DemoWriter(path, columns) as w:
        for i, row in enumerate(rows):
            w.write_row(row if i % 3 else list(row))
        w.write_row({"t_s": 1.0, "x_mm": 2, "y_mm": True})  # a dict row: missing cells are nan
    lines = path.read_text(encoding="utf-8").split("\n")
    assert lines[0] == "\t".join(columns) and lines[-1] == ""
    expected = ["\t".join(_cell_as_documented(v) for v in row) for row in rows]
    assert lines[1:-2] == expected
    assert lines[-2] == "1.000000\t2\t1\tnan\tnan\tnan\tnan"
