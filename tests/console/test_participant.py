"""A whole simulated participant through the console's own buttons, then the files it wrote.

References are independent of the widgets: the data layout on disk (read with the layout's own
readers), the session log, the protocol's counts, and the NASA-TLX scoring recomputed from the
stored answers.
"""

from __future__ import annotations

import numpy as np
import pytest

from study.calibration.store import load_calibration
from study.data import read_demo, read_json, read_participants
from study.questionnaires import read_tlx_record
from study.robot.runfile import read_run
from study.session import SessionState, read_session_log
from tools.console_screenshots import drive_simulated_participant


@pytest.mark.timeout(120)
def test_whole_participant_through_the_console(console, short_protocol, tmp_path):
    w = console
    drive_simulated_participant(w, out=None, timeout_s=60)
    root = tmp_path / "participants"
    bridge = w.bridge
    assert bridge.state is SessionState.COMPLETED

    # registry: one synthetic participant with consent and a counterbalanced order
    (p,) = read_participants(root)
    assert p.consent and p.synthetic and p.age == 27 and p.sex == "f" and p.handedness == "right"
    assert sorted(p.modality_order) == ["M1", "M2"]
    sub = root / p.participant_id

    # the devices panel checked the simulators with the real drivers
    assert w.devices.results["tracker"].connected, w.devices.results["tracker"].message
    assert w.devices.results["robot"].connected, w.devices.results["robot"].message
    assert w.devices.results["tracker"].rate_hz > 20.0  # the simulated Vega runs at 60 Hz
    assert "probe" in w.devices.results["tracker"].visibility

    # calibration within the thresholds, and shown as accepted
    cal = load_calibration(sub / "calibration.json")
    assert cal.tracker2base is not None and cal.tip_in_stylus_mm is not None and cal.tracker2headset is not None
    raw = read_json(sub / "calibration.json")
    assert all(raw[k]["accepted"] for k in ("pivot", "hand_eye", "headset"))
    assert w.calibration.table.rowCount() == 3
    assert [w.calibration.table.item(r, 4).text() for r in range(3)] == ["yes"] * 3

    # demos: exactly the protocol's repetitions accepted per modality, each a clean recording
    records, faults = read_session_log(sub / "session.jsonl")
    assert not faults
    events = [r["event"] for r in records]
    for m in short_protocol.modalities:
        accepted = [r for r in records if r["event"] == "demo_completed" and r["modality"] == m.id]
        assert len(accepted) == m.repetitions == 2
        for r in accepted:
            table = read_demo(root / r["path"], strict=True)
            assert table.clean_stop and not table.meta.get("discarded")
            assert table.columns[:4] == ("t_s", "x_mm", "y_mm", "z_mm")
            assert len(table.data) == r["n_rows"] > 100
            # the simulated participant traced the contour: every valid sample near it
            contour = short_protocol.contour.sample(2000)
            pts = table.points_mm[table.valid]
            d = np.min(np.linalg.norm(pts[:, None, :] - contour[None, ::4, :], axis=2), axis=1)
            assert np.median(d) < 5.0

    # NASA-TLX: the first answered on the form by mouse clicks, the second by the simulated person
    first, second = p.modality_order
    rec = read_json(sub / first / "tlx.json")
    scores = read_tlx_record(rec)
    # the form was clicked half-way after the 35, 60, 20, 45, 70 and 15 ticks: the manual rounds up
    assert rec["ratings"] == {"MD": 40, "PD": 65, "TD": 25, "PE": 50, "EF": 75, "FR": 20}
    assert sum(rec["weights"].values()) == 15 and len(rec["comparisons"]) == 15
    assert scores.raw == pytest.approx(sum(rec["ratings"].values()) / 6)
    read_tlx_record(read_json(sub / second / "tlx.json"))
    assert w.tlx.result.rowCount() == 6

    # learning and reproduction of both modalities
    for m in ("M1", "M2"):
        assert (sub / m / "gmr.tsv").exists() and (sub / m / "gmr-model.json").exists()
    runs = sorted((sub / "reproduction").glob("run-*.tsv"))
    assert len(runs) == 4  # per modality: eq. (15) as printed, then task priority
    for path in runs:
        run = read_run(path)
        assert run.meta["completed"] is True
        assert np.nanmax(run.e_rcm_mm) < short_protocol.rcm.max_error_mm
    assert events[-1] == "session_completed"

    # the learning page drew the GMR, the run and its errors; the replay moves the tool
    page = w.learning
    names = [item.name() for item in page.gmr_plot.getPlotItem().listDataItems() if item.name()]
    assert {"GMR mean X_d", "simulated reproduction X_r", "accepted demos"} <= set(names)
    page.slider.setValue(0)
    x0 = page.replay_tip.getData()[0][0]
    page.slider.setValue(page.slider.maximum())
    assert page.replay_tip.getData()[0][0] != x0
    np.testing.assert_allclose(page.replay_tip.getData()[0][0], page._run.tip_mm[-1, 0])
    # send to robot stays locked until the operator confirms the workspace is clear
    page.clear_box.setChecked(False)
    assert not page.send_button.isEnabled() and "workspace is clear" in page.send_label.text()

    # the log view shows every record
    assert w.log_page.text.document().blockCount() == len(read_session_log(sub / "session.jsonl")[0])
