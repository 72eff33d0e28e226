"""`study sim robot` and `study record robot`."""

from __future__ import annotations

import json

import pytest

from study.cli import main
from study.data import read_demo
from study.sim.krc import KrcProcess, free_udp_port
from study.sim.participant import ParticipantTraits

pytestmark = pytest.mark.timeout(60)


def test_sim_robot_without_a_remote_never_leaves_monitor(tmp_path, capsys):
    report = tmp_path / "krc.json"
    code = main(["sim", "robot", "--port", str(free_udp_port()), "--krc-port", "0", "--cycle-ms", "5", "--seconds", "0.5",
                 "--no-participant", "--report", str(report)])
    assert code == 0
    r = json.loads(report.read_text())
    assert 80 <= r["n_cycles"] <= 110  # 0.5 s at 5 ms
    assert r["n_answered_in_time"] == 0 and r["answer_rate"] == 0.0
    assert r["quality_last"] == "UNACCEPTABLE" and r["transitions"] == []
    assert r["miss_counter"] == r["n_cycles"]
    assert "virtual KRC stopped" in capsys.readouterr().out


def test_sim_robot_rejects_a_bad_cycle(capsys):
    assert main(["sim", "robot", "--cycle-ms", "20", "--seconds", "0.1", "--no-participant"]) == 2
    assert "1-10 ms cycle" in capsys.readouterr().err


def test_record_robot_writes_a_demo(tmp_path, capsys):
    port = free_udp_port()
    out = tmp_path / "sub-01" / "M1" / "demo-1.tsv"
    with KrcProcess(port, cycle_ms=4.0, traits=ParticipantTraits(speed_factor=3.0), contour_fraction=0.04, max_seconds=30, realtime=True) as krc:
        code = main(["record", "robot", "--port", str(port), "--seconds", "20", "--out", str(out), "--until-finished",
                     "--close-krc", "--synthetic", "--realtime"])
        krc.wait(10)
    assert code == 0
    tab = read_demo(out, strict=True)
    assert tab.clean_stop and tab.meta["synthetic"] and tab.meta["source_device"].startswith("kuka_lwr4plus (FRI 1.x")
    assert len(tab.data) == tab.meta["n_rows"] > 50
    assert f"{len(tab.data)} rows" in capsys.readouterr().out


def test_record_robot_without_a_krc_is_a_clear_error(tmp_path, capsys):
    code = main(["record", "robot", "--port", str(free_udp_port()), "--out", str(tmp_path / "demo-1.tsv"), "--connect-timeout", "0.3"])
    assert code == 2
    assert "no FRI measurement packet" in capsys.readouterr().err
