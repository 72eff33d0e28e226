"""``study ar-stream`` end to end (the tracker simulator started by the command) and its argument checks."""

from __future__ import annotations

import json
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
    with pytest.raises(SystemExit) as info:  # a usage error: found when the command line is parsed
        main(["ar-stream", "--tracker", tracker])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_missing_calibration_section_names_the_step(tmp_path, capsys):
    cal = tmp_path / "calibration.json"
    cal.write_text('{"format_version": 1, "pivot": {"tip_in_stylus_mm": [0, 0, -150]}}', encoding="utf-8")
    assert main(["ar-stream", "--tracker", "127.0.0.1:9", "--calibration", str(cal)]) == 3
    err = capsys.readouterr().err
    assert "`study calibrate hand-eye`" in err and "`study calibrate headset`" in err


@pytest.mark.timeout(60)
def test_ar_stream_with_the_simulator_records_a_demo(tmp_path):
    out = tmp_path / "demo-1.tsv"
    cmd = [
        sys.executable,
        "-m",
        "study",
        "ar-stream",
        "--tracker",
        "sim",
        "--rate-hz",
        "60",
        "--port",
        "0",
        "--duration",
        "2",
        "--record",
        str(out),
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=50)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "streaming" in run.stdout and "recorded" in run.stdout
    assert "simulated calibration" in run.stdout  # --tracker sim: the simulated rig's ground truth, said so
    table = read_demo(out, strict=True)
    assert table.meta["synthetic"] is True
    assert table.clean_stop
    assert len(table.data) >= 60  # 2 s of a 60 Hz Vega, with slack
    assert np.all(np.diff(table.column("frame")) >= 1)
    assert table.meta["feasibility"]["n_evaluated"] > 0


@pytest.mark.parametrize("tracker", ["127.0.0.1:9", "/dev/ttyUSB9"])
def test_real_tracker_without_calibration_is_an_error(tracker, capsys):
    """A lab user who forgets --calibration is told what to give, before any device is touched."""
    assert main(["ar-stream", "--tracker", tracker]) == 3
    captured = capsys.readouterr()
    assert "--calibration FILE" in captured.err and "--simulated" in captured.err
    assert "streaming" not in captured.out and "simulated calibration" not in captured.out


def test_calibration_and_simulated_are_exclusive(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["ar-stream", "--tracker", "127.0.0.1:9", "--calibration", str(tmp_path / "c.json"), "--simulated"])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tcp_simulator():
    from study.sim.capi import ScenarioConfig, start_simulator

    with start_simulator(ScenarioConfig(model="vicra", motion="static"), port=0) as sim:
        yield sim


@pytest.mark.timeout(90)
@pytest.mark.parametrize("source", ["simulated", "synthetic-file", "real-file"])
def test_recording_over_tcp_is_marked_synthetic_with_a_simulated_calibration(tmp_path, capsys, tcp_simulator, source):
    """A tracker at HOST:PORT (here the CAPI simulator started elsewhere) with --simulated, or with a
    calibration.json whose sections are synthetic, records a sidecar marked synthetic; a calibration
    from recorded poses does not."""
    cal = tmp_path / "calibration.json"
    if source == "simulated":
        cal_args = ["--simulated"]
    else:
        assert main(["calibrate", "all", "--simulated", "--out", str(cal)]) == 0
        if source == "real-file":  # as if each section came from recorded poses
            data = json.loads(cal.read_text(encoding="utf-8"))
            for key in ("pivot", "hand_eye", "headset"):
                data[key]["synthetic"] = False
            cal.write_text(json.dumps(data), encoding="utf-8")
        cal_args = ["--calibration", str(cal)]
    capsys.readouterr()
    out = tmp_path / "demo-1.tsv"
    argv = [
        "ar-stream",
        "--tracker",
        f"127.0.0.1:{tcp_simulator.port}",
        *cal_args,
        "--port",
        "0",
        "--duration",
        "1.5",
        "--record",
        str(out),
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    table = read_demo(out, strict=True)
    assert len(table.data) > 0
    if source == "real-file":
        assert table.meta["synthetic"] is False
        assert "synthetic" not in text
    else:
        assert table.meta["synthetic"] is True
        assert ("simulated calibration" if source == "simulated" else "come from the simulated rig (synthetic)") in text


@pytest.mark.timeout(200)
def test_ctrl_c_stops_a_stream_started_with_sigint_ignored(tmp_path):
    """A background job of a non-interactive shell (and everything it starts) begins with SIGINT
    ignored; ``study ar-stream`` still stops on Ctrl-C, cleanly (exit 0, "stopping")."""
    import os
    import signal
    import time
    from pathlib import Path

    launcher = (
        "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
        "os.execv(sys.executable, [sys.executable, '-m', 'study', 'ar-stream', '--tracker', 'sim', "
        "'--port', '0', '--duration', '120'])"
    )
    root = Path(__file__).resolve().parents[2]
    path = f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
    with open(tmp_path / "stderr.txt", "w+", encoding="utf-8") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", launcher], stdout=subprocess.PIPE, stderr=err, text=True, env=env
        )
        try:
            lines = []
            assert proc.stdout is not None
            for line in proc.stdout:  # bounded by the test's timeout
                lines.append(line)
                if "Ctrl-C stops" in line:
                    break
            assert any("Ctrl-C stops" in line for line in lines), "".join(lines)
            status = Path(f"/proc/{proc.pid}/status")
            if status.exists():  # Linux: the command has caught SIGINT although it started with it ignored
                caught = int(
                    next(ln for ln in status.read_text().splitlines() if ln.startswith("SigCgt")).split()[1], 16
                )
                assert caught & (1 << (signal.SIGINT - 1))
            started = time.monotonic()
            proc.send_signal(signal.SIGINT)
            rest, _ = proc.communicate(timeout=120)  # a bound for a hang, not a speed requirement
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err.seek(0)
        assert proc.returncode == 0, err.read()[-4000:]
    assert "stopping" in rest
    assert time.monotonic() - started < 120
