"""How far a session is, from a session log written by hand (one JSON record per line)."""

from __future__ import annotations

import json

import pytest

from study.cli import main
from study.data import session_log_path
from study.session import ParticipantRegistry, ProgressState, SessionProgress, progress_from_records, session_progress


def _write_log(root, pid, events):
    path = session_log_path(root, pid)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        json.dumps({"format_version": 1, "seq": i + 1, "time_utc": "2026-01-01T00:00:00Z", "event": e, "step": "x"})
        for i, e in enumerate(events)
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


START = ["session_started", "consent_checked", "transition", "step_started"]


@pytest.mark.parametrize(
    ("events", "state", "done"),
    [
        (START, ProgressState.INTERRUPTED, 0),
        (START + ["step_completed", "step_started", "step_skipped", "step_started"], ProgressState.INTERRUPTED, 2),
        (START + ["step_completed", "session_aborted"], ProgressState.ABORTED, 1),
        (
            START + ["step_completed", "session_aborted", "session_resumed", "step_completed"],
            ProgressState.INTERRUPTED,
            2,
        ),
        (START + ["session_aborted", "session_resumed", "session_aborted"], ProgressState.ABORTED, 0),
        (START + ["step_completed"] * 9 + ["session_completed"], ProgressState.COMPLETED, 9),
        # a completed session stays completed whatever came before it
        (
            START + ["session_aborted", "session_resumed", "step_skipped", "session_completed"],
            ProgressState.COMPLETED,
            1,
        ),
    ],
)
def test_progress_from_a_written_log(root, events, state, done):
    _write_log(root, "sub-07", events)
    progress = session_progress(root, "sub-07")
    assert progress == SessionProgress(state, done)
    assert progress.resumable == (state in (ProgressState.INTERRUPTED, ProgressState.ABORTED))


def test_no_log_is_not_started_and_a_cut_line_is_skipped(root):
    assert session_progress(root, "sub-07") == SessionProgress(ProgressState.NOT_STARTED, 0)
    path = _write_log(root, "sub-07", START + ["step_completed"])
    with open(path, "a", encoding="utf-8") as f:
        f.write('{"format_version": 1, "seq": 6, "event": "session_comp')  # cut by a crash: not a completion
    assert session_progress(root, "sub-07") == SessionProgress(ProgressState.INTERRUPTED, 1)


def test_texts():
    assert SessionProgress(ProgressState.NOT_STARTED).text == "not started"
    assert SessionProgress(ProgressState.COMPLETED, 9).text == "completed"
    assert SessionProgress(ProgressState.INTERRUPTED, 3).text == "interrupted, 3 steps done"
    assert SessionProgress(ProgressState.ABORTED, 1).text == "aborted, 1 steps done"
    assert progress_from_records([]) == SessionProgress(ProgressState.INTERRUPTED, 0)  # a log exists but is empty


def test_study_participants_lists_the_same_progress(tmp_path, protocol, capsys):
    root = tmp_path / "participants"
    reg = ParticipantRegistry(root, protocol)
    for pid in ("sub-01", "sub-02", "sub-03", "sub-04"):
        reg.enrol(consent=True, synthetic=True, participant_id=pid)
    _write_log(root, "sub-02", START + ["step_completed", "step_completed"])
    _write_log(root, "sub-03", START + ["step_skipped", "session_aborted"])
    _write_log(root, "sub-04", START + ["session_completed"])
    assert main(["participants", "--root", str(root), "--protocol", str(protocol.path)]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["sub-01"].endswith("not started")
    assert rows["sub-02"].endswith("interrupted or running, 2 steps done")
    assert rows["sub-03"].endswith("aborted, 1 steps done")
    assert rows["sub-04"].endswith("completed")
