"""The session log's one-line form and the typed resume report, against hand-written records."""

from __future__ import annotations

from study.session import ResumeReport, format_record
from study.session.log import short_value


def test_a_record_on_one_line():
    rec = {
        "format_version": 1,
        "seq": 17,
        "time_utc": "2026-03-04T10:11:12.345Z",
        "monotonic_s": 99.5,
        "event": "demo_completed",
        "modality": "M1",
        "demo": 3,
        "n_rows": 1200,
        "duration_s": 12.345678,
        "notes": {},
        "reason": "",
        "extra": None,
    }
    assert format_record(rec) == "  17 10:11:12 demo_completed     modality=M1, demo=3, n_rows=1200, duration_s=12.35"


def test_values_are_short():
    assert short_value(0.000123456) == "0.0001235" and short_value(True) == "True" and short_value(None) == "None"
    assert short_value([{"a": 1}] * 5) == "[5 items]"
    assert short_value([1.23456, "x"]) == "[1.235, x]"
    assert short_value({"median_mm": 1.23456, "n": 10}) == "{median_mm: 1.235, n: 10}"
    long = short_value("y" * 200)
    assert len(long) == 110 and long.endswith("...")
    assert short_value("y" * 200, width=20) == "y" * 17 + "..."


def test_resume_report_from_what_resume_found():
    found = {
        "interrupted": ["sub-01/M1/demo-2.tsv"],
        "recovered": ["sub-01/M1/tlx.json"],
        "faults": ["x:3: cut"],
        "first_step": "demos:M1",
    }
    report = ResumeReport.from_found(found)
    assert report == ResumeReport("demos:M1", ("sub-01/M1/demo-2.tsv",), ("sub-01/M1/tlx.json",), ("x:3: cut",))
    assert ResumeReport.from_found({}) == ResumeReport(None)
