"""``study ar-stream`` end to end (the tracker simulator started by the command) and its argument checks."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from study.cli import main
from study.data import read_demo


@pytest.mark.parametrize(
    ("tracker", "message"),
    [
        ("foo", "expected HOST:PORT"),
        ("127.0.0.1:70000", "the port must be 1..65535"),
    ],
)
def test_bad_tracker_argument(tracker, message, capsys):
    assert main(["ar-stream", "--tracker", tracker]) == 2
    assert message in capsys.readouterr().err


def test_missing_calibration_section_names_the_step(tmp_path, capsys):
    cal = tmp_path / "calibration.json"
    cal.write_text('{"format_version": 1, "pivot": {"tip_in_stylus_mm": [0, 0, -150]}}', encoding="utf-8")
    assert main(["ar-stream", "--tracker", "127.0.0.1:9", "--calibration", str(cal)]) == 2
    err = capsys.readouterr().err
    assert "`study calibrate hand-eye`" in err and "`study calibrate headset`" in err


@pytest.mark.timeout(60)
def test_ar_stream_with_the_simulator_records_a_demo(tmp_path):
    out = tmp_path / "demo-1.tsv"
    cmd = [sys.executable, "-m", "study", "ar-stream", "--tracker", "sim", "--rate-hz", "60", "--port", "0", "--duration", "2",
           "--record", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=50)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "streaming" in run.stdout and "recorded" in run.stdout
    table = read_demo(out, strict=True)
    assert table.clean_stop
    assert len(table.data) >= 60  # 2 s of a 60 Hz Vega, with slack
    assert np.all(np.diff(table.column("frame")) >= 1)
    assert table.meta["feasibility"]["n_evaluated"] > 0
