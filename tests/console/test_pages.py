"""The pages show what the session layer's models say: jobs by kind, the Start page's progress column from
hand-written logs, the calibration table from a hand-written calibration.json, the log view's lines."""

from __future__ import annotations

import json

from study.console.jobs import Job, JobKind
from study.data import calibration_path, session_log_path
from study.session import ParticipantRegistry, SessionState, Step, StepKind, format_record


def test_jobs_by_kind():
    cal = Job(JobKind.ADVANCE, Step(StepKind.CALIBRATION))
    learn = Job(JobKind.ADVANCE, Step(StepKind.LEARNING, "M2"))
    demos = Job(JobKind.ADVANCE, Step(StepKind.DEMOS, "M1"))
    assert [str(j) for j in (cal, learn, demos, Job(JobKind.STOP_DEMO), Job(JobKind.SEND_TO_ROBOT))] == [
        "advance calibration",
        "advance learning:M2",
        "advance demos:M1",
        "stop demo",
        "send to robot",
    ]
    assert cal.advances(StepKind.CALIBRATION) and not cal.advances(StepKind.LEARNING, StepKind.REPRODUCTION)
    assert learn.advances(StepKind.LEARNING, StepKind.REPRODUCTION)
    assert not Job(JobKind.ABORT).advances(StepKind.CALIBRATION)
    assert demos.is_demo and Job(JobKind.STOP_DEMO).is_demo and Job(JobKind.DISCARD_DEMO).is_demo
    assert not (cal.is_demo or Job(JobKind.SEND_TO_ROBOT).is_demo or Job(JobKind.ABORT).is_demo)


def _log(root, pid, events):
    path = session_log_path(root, pid)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "".join(json.dumps({"format_version": 1, "seq": i + 1, "event": e}) + "\n" for i, e in enumerate(events))
    )


def test_start_page_progress_column_and_buttons(console, tmp_path, short_protocol):
    root = tmp_path / "participants"
    reg = ParticipantRegistry(root, short_protocol)
    for pid in ("sub-01", "sub-02", "sub-03", "sub-04"):
        reg.enrol(consent=True, synthetic=True, participant_id=pid)
    _log(root, "sub-02", ["session_started", "step_completed", "step_skipped"])
    _log(root, "sub-03", ["session_started", "step_completed", "session_aborted"])
    _log(root, "sub-04", ["session_started", "session_completed"])
    page = console.start
    page.refresh()
    column = {page.table.item(r, 0).text(): page.table.item(r, 7).text() for r in range(page.table.rowCount())}
    assert column == {
        "sub-01": "not started",
        "sub-02": "interrupted, 2 steps done",
        "sub-03": "aborted, 1 steps done",
        "sub-04": "completed",
    }
    expected = {"sub-01": (True, False), "sub-02": (False, True), "sub-03": (False, True), "sub-04": (False, False)}
    for pid, (start, resume) in expected.items():
        page.select(pid)
        assert (page.start_button.isEnabled(), page.resume_button.isEnabled()) == (start, resume), pid
    assert page.interrupted() == ["sub-02"]


def test_calibration_table_from_the_file(console, tmp_path, short_protocol, qtbot):
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, short_protocol).enrol(consent=True, synthetic=True)
    console.start.refresh()
    console.start.select(p.participant_id)
    console.start.start_button.click()
    bridge, page = console.bridge, console.calibration
    qtbot.waitUntil(lambda: bridge.status() is not None and bridge.status().state is SessionState.CALIBRATION)
    assert page.table.rowCount() == 0 and "Press 'Run calibration'" in page.state_label.text()
    eye = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    calibration_path(root, p.participant_id).write_text(
        json.dumps(
            {
                "format_version": 1,
                "pivot": {
                    "tip_in_stylus_mm": [1.234, -5.0, 160.126],
                    "rms_mm": 0.3,
                    "max_mm": 0.71,
                    "threshold_mm": 0.5,
                    "accepted": True,
                },
                "headset": {"tracker2headset": eye, "n_points": 8, "fre_mm": 6.25, "tre_mm": 3.3, "accepted": False},
            }
        )
    )
    page.refresh()
    rows = [[page.table.item(r, c).text() for c in range(5)] for r in range(page.table.rowCount())]
    assert rows == [
        ["pivot", "tip in stylus [1.23, -5.0, 160.13] mm", "RMS 0.300 mm, max 0.710 mm", "0.50 mm", "yes"],
        ["headset", "8 points", "FRE 6.25 mm, TRE 3.30 mm", "5.00 mm", "NO"],  # no stored threshold: the protocol's
    ]


def test_log_page_lines(console, tmp_path, short_protocol, qtbot):
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, short_protocol).enrol(consent=True, synthetic=True)
    console.start.refresh()
    console.start.select(p.participant_id)
    console.start.start_button.click()
    bridge = console.bridge
    records = bridge.log_records()
    qtbot.waitUntil(lambda: console.log_page.text.document().blockCount() == len(records))
    assert console.log_page.text.toPlainText().split("\n") == [format_record(r) for r in records]
    assert records[0]["event"] == "session_started" and console.log_page.path_label.text() == str(
        session_log_path(root, p.participant_id)
    )
