"""tree_differences: what two simulated studies of the same seed must agree on."""

import json
import shutil

from study.sim.compare import tree_differences


def _tree(root):
    (root / "sub-01" / "M1").mkdir(parents=True)
    (root / "participants.tsv").write_text("participant_id\tage\tenrolled_utc\nsub-01\t30\t2026-01-01T00:00:00\n")
    (root / "sub-01" / "M1" / "demo-1.tsv").write_text("t_s\tx_mm\thost_time_s\n0.0\t1.5\t100.25\n0.005\t1.6\t100.26\n")
    meta = {"first_frame": 1000, "start_time_utc": "2026-01-01T00:00:01", "fri": {"latency_ms": 0.2, "n_missing": 0}}
    meta["source_device"] = "polaris_vicra (CAPI over serial /dev/pts/3)"
    (root / "sub-01" / "M1" / "demo-1.json").write_text(json.dumps(meta))
    log = [{"event": "session_started", "time_utc": "a", "monotonic_s": 1.0, "steps": ["calibration"]}]
    (root / "sub-01" / "session.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    return root


def _edit(path, old, new):
    path.write_text(path.read_text().replace(old, new))


def test_wall_clock_fields_are_left_out_and_data_are_not(tmp_path):
    a = _tree(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    assert tree_differences(a, b) == []
    # when and where: enrolment time, host receive times, time stamps, latency, the pty's number
    _edit(b / "participants.tsv", "2026-01-01T00:00:00", "2026-12-20T19:00:00")
    _edit(b / "sub-01/M1/demo-1.tsv", "100.25", "999.5")
    _edit(b / "sub-01/M1/demo-1.json", '"latency_ms": 0.2', '"latency_ms": 0.7')
    _edit(b / "sub-01/M1/demo-1.json", "/dev/pts/3", "/dev/pts/11")
    _edit(b / "sub-01/session.jsonl", '"monotonic_s": 1.0', '"monotonic_s": 7.5')
    assert tree_differences(a, b) == []
    # a key one version adds: a difference unless named
    _edit(b / "sub-01/session.jsonl", '"event": "session_started"', '"event": "session_started", "extra": null')
    assert tree_differences(a, b) == ["sub-01/session.jsonl: record 1.extra only in the second"]
    assert tree_differences(a, b, also_skip=["extra"]) == []
    # data: a sample, a frame number, a count, a step, an extra file
    _edit(b / "sub-01/M1/demo-1.tsv", "\t1.6\t", "\t1.7\t")
    _edit(b / "sub-01/M1/demo-1.json", '"first_frame": 1000', '"first_frame": 1001')
    _edit(b / "sub-01/session.jsonl", '["calibration"]', '["calibration", "demos:M1"]')
    (b / "sub-01" / "M1" / "demo-2.tsv").write_text("t_s\n")
    assert tree_differences(a, b) == [
        f"sub-01/M1/demo-2.tsv: only in {b}",
        "sub-01/M1/demo-1.json: .first_frame: 1000 against 1001",
        "sub-01/M1/demo-1.tsv: row 2, column x_mm: ['1.6'] against ['1.7']",
        "sub-01/session.jsonl: record 1.extra only in the second",
    ]
