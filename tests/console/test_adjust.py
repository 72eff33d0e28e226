"""The Adjust mode of the Learning & reproduction page on real widgets: a shared-control reproduction of a
trajectory learned (in tmp_path) from synthetic demos along the protocol's contour, driven by a mouse drag
on the top view, Hold, Resume, Undo and a refused via-point; then the log records and the saved run.

References: the handle's drop position mapped back through the plot's own view transform (what the
mouse said), the learned trajectory on disk (the third coordinate and the phase of the grabbed sample),
the adapted mean before the drop (what Undo must give back), session.jsonl and the run files read back
(json, pandas).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from study.data import modality_dir, session_log_path
from study.learning import learn_trajectory
from study.learning.store import write_trajectory_tsv
from study.robot.runfile import read_run_sidecar
from study.session import ParticipantRegistry, SessionState


def _learned_from_synthetic_demos(protocol, path, duration_s=3.0, n_demos=4):
    """gmr.tsv learned from ``n_demos`` traces of the first part of the contour, each offset by < 1 mm."""
    rng = np.random.default_rng(7)
    along = protocol.contour.sample(400)[:160]
    demos = []
    for _ in range(n_demos):
        t = np.linspace(0.0, duration_s * rng.uniform(0.95, 1.05), len(along))
        offset = rng.normal(0.0, 0.4, 3)
        demos.append(np.column_stack([t, along + offset]))
    model = learn_trajectory(demos, n_components=3, rate_hz=50.0)
    write_trajectory_tsv(path, model)
    return model


def _drag(plot_widget, start_view, end_view):
    """Press, move (in 5 steps, button held) and release the left button on the plot's viewport.

    Returns where the dragged item must be (view coordinates): ``start_view`` moved by the view
    distance between the pixels pressed and released (the mouse works in whole pixels)."""
    vb = plot_widget.getPlotItem().vb
    view = plot_widget

    def to_widget(p):
        scene = vb.mapViewToScene(QtCore.QPointF(*p))
        return view.mapFromScene(scene)

    a, b = to_widget(start_view), to_widget(end_view)
    vp = view.viewport()
    left = QtCore.Qt.MouseButton.LeftButton
    none = QtCore.Qt.KeyboardModifier.NoModifier

    def send(kind, pos, buttons):
        local = QtCore.QPointF(pos)
        ev = QtGui.QMouseEvent(kind, local, vp.mapToGlobal(local), left, buttons, none)
        QtWidgets.QApplication.sendEvent(vp, ev)

    send(QtCore.QEvent.Type.MouseButtonPress, a, left)
    for s in np.linspace(0.2, 1.0, 5):
        p = QtCore.QPoint(round(a.x() + s * (b.x() - a.x())), round(a.y() + s * (b.y() - a.y())))
        send(QtCore.QEvent.Type.MouseMove, p, left)
    send(QtCore.QEvent.Type.MouseButtonRelease, b, QtCore.Qt.MouseButton.NoButton)
    pa, pb = vb.mapSceneToView(view.mapToScene(a)), vb.mapSceneToView(view.mapToScene(b))
    return np.array([start_view[0] + pb.x() - pa.x(), start_view[1] + pb.y() - pa.y()])


@pytest.fixture
def adjust(console, tmp_path, short_protocol, qtbot):
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, short_protocol).enrol(consent=True, synthetic=True)
    console.start.refresh()
    console.start.select(p.participant_id)
    console.start.start_button.click()
    bridge = console.bridge
    qtbot.waitUntil(lambda: bridge.status() is not None and bridge.status().state is SessionState.CALIBRATION)
    model = _learned_from_synthetic_demos(short_protocol, modality_dir(root, p.participant_id, "M2") / "gmr.tsv")
    console.show_page("Learning & reproduction")
    page = console.learning
    page.adjust_button.click()
    assert page.mode == "adjust"
    return page.adjust, model, root, p.participant_id


def _ticks(panel, n):
    for _ in range(n):
        panel.tick()


def test_adjust_drag_hold_resume_undo_logged_and_saved(adjust, qtbot):
    panel, model, root, pid = adjust
    assert panel.which.currentText() == "M2"  # no [shared_control] in the protocol: M2 by default
    panel.start_button.click()
    run = panel.run
    assert run is not None, panel.message.text()
    assert panel.timer.isActive()
    panel.timer.stop()  # the test ticks by hand
    c = run.control
    _ticks(panel, 10)
    assert c.phase_s == pytest.approx(10 * panel.steps_per_tick * panel._settings().period_s, rel=0.05)

    # -- a drag of a handle ahead of the phase on the top view
    view = panel.top
    visible = [(i, h) for i, h in zip(panel._handle_idx, view.handles) if h.isVisible()]
    idx, handle = visible[len(visible) // 2]
    assert model.t_s[idx] > c.phase_s + c.min_lead_s
    before = np.array(c.adapted_mm, copy=True)
    grab = (handle.pos().x(), handle.pos().y())
    np.testing.assert_allclose(grab, before[idx, :2], atol=1e-9)
    QtWidgets.QApplication.processEvents()  # lay the views out (their ranges) before mapping to pixels
    dropped = _drag(view.widget, grab, (grab[0] + 1.0, grab[1] + 3.0))
    assert len(c.via_points) == 1, "the drag did not reach the handle"
    rec = c.via_points[0]
    assert rec.accepted, rec.reason
    assert rec.source == "console" and rec.sd_mm == pytest.approx(1.0)
    assert rec.t_s == pytest.approx(model.t_s[idx], abs=1e-6)
    expected = np.array([dropped[0], dropped[1], before[idx, 2]])
    np.testing.assert_allclose(rec.point_mm, expected, atol=1e-6)
    assert np.linalg.norm(expected[:2] - before[idx, :2]) > 2.5  # the mouse really moved it ~3 mm
    after = np.array(c.adapted_mm)
    assert np.linalg.norm(after[idx] - expected) <= max(0.1, rec.sd_mm)
    assert panel.undo_button.isEnabled()
    _ticks(panel, 5)

    # -- hold: the phase ramps to a stop and stays; resume: it advances again
    panel.hold_button.click()
    assert c.held and panel.resume_button.isEnabled() and not panel.hold_button.isEnabled()
    ramp_ticks = int(np.ceil(2 * c.hold_ramp_s / (panel.steps_per_tick * panel._settings().period_s))) + 2
    _ticks(panel, ramp_ticks)
    held_at = c.phase_s
    _ticks(panel, 8)
    assert c.phase_s == held_at and c.rate == 0.0
    panel.resume_button.click()
    _ticks(panel, ramp_ticks)
    assert c.phase_s > held_at + 0.05

    # -- undo: the adapted mean is the one before the drop
    panel.undo_button.click()
    np.testing.assert_allclose(np.array(c.adapted_mm), before, atol=1e-9)
    assert c.via_points[0].undone_at_s is not None

    # -- a via-point far outside the workspace is refused and the page says why
    far = panel.drop_via_point(view, panel._handle_idx[-1], (before[-1, 0] + 900.0, before[-1, 1] + 900.0))
    assert far is not None and not far.accepted and far.reason
    assert "refused" in panel.message.text() and far.reason in panel.message.text()

    # -- run to the end: saved in sub-<id>/M3/run-1 and logged
    for _ in range(5000):
        if run.saved is not None:
            break
        panel.tick()
    assert run.saved == modality_dir(root, pid, "M3") / "run-1.tsv"
    assert not panel.timer.isActive() and panel.start_button.isEnabled()

    records = [json.loads(line) for line in session_log_path(root, pid).read_text().splitlines()]
    shared = [r for r in records if r["event"] == "shared_control"]
    assert [r["action"] for r in shared] == ["via_point", "hold", "resume", "undo", "refused", "run_saved"]
    assert all(r["condition"] == "M3" and r["run"] == 1 and r["operator"] == "console" for r in shared)
    times = [r["at_s"] for r in shared]
    assert times == sorted(times) and times[0] > 0.0
    assert shared[0]["seq"] == rec.seq and shared[0]["point_mm"] == pytest.approx(list(expected))
    assert shared[4]["reason"] == far.reason
    assert shared[-1]["path"] == f"{pid}/M3/run-1.tsv"

    side = read_run_sidecar(run.saved)
    meta = json.loads(run.saved.with_suffix(".json").read_text())
    assert side.recording.modality == "M3" and meta["learned_from"] == "M2"
    vias = meta["shared_control"]["via_points"]
    assert [v["accepted"] for v in vias] == [True, False]
    assert vias[0]["point_mm"] == pytest.approx(list(expected)) and vias[0]["undone_at_s"] is not None
    assert [h["action"] for h in meta["shared_control"]["holds"]] == ["hold", "resume"]
    table = pd.read_csv(run.saved, sep="\t")
    assert {"phase_s", "rate", "learned_mahalanobis"} <= set(table.columns)
    assert table["phase_s"].iloc[-1] == pytest.approx(model.t_s[-1], abs=0.02)


def test_adjust_without_a_learned_trajectory_says_so(console, tmp_path, short_protocol, qtbot):
    root = tmp_path / "participants"
    p = ParticipantRegistry(root, short_protocol).enrol(consent=True, synthetic=True)
    console.show_page("Learning & reproduction")
    panel = console.learning.adjust
    console.learning.set_mode("adjust")
    assert panel.start() is None and "No session" in panel.message.text()
    console.start.refresh()
    console.start.select(p.participant_id)
    console.start.start_button.click()
    qtbot.waitUntil(lambda: console.bridge.runner is not None)
    assert panel.start() is None and "no learned trajectory for M2" in panel.message.text()
    assert not panel.hold_button.isEnabled() and not panel.undo_button.isEnabled()


def test_the_shared_step_shows_the_adjust_mode_once(console, monkeypatch):
    from study.console import window
    from study.session import SessionStatus, Step, StepKind

    assert window._STEP_PAGE[StepKind.SHARED] == "Learning & reproduction"
    page = console.learning
    assert page.mode == "review"
    step = Step(StepKind.SHARED, "M3")
    status = SessionStatus("sub-01", SessionState.REPRODUCTION, None, step, {}, {}, {}, None)
    monkeypatch.setattr(console.bridge, "status", lambda: status)
    page.refresh()
    assert page.mode == "adjust" and page.run_button.text() == "Run shared (M3)"
    assert "shared-control condition" in page.info.text()
    page.review_button.click()
    page.refresh()  # the same step: the operator's choice of mode stands
    assert page.mode == "review"


def test_adjust_run_model_matches_reproduce_shared(tmp_path, short_protocol):
    """The console's stepping (AdjustRun, no window) gives the run study.robot.reproduce_shared gives for the
    same input at the same run time, and the file it writes reads back as that run."""
    from study.console.pages.adjust import AdjustRun, AdjustSource
    from study.learning import GaussianTrajectory
    from study.robot import LWR4, ControllerSettings, SharedControl, reproduce_shared
    from study.robot.runfile import read_run
    from study.robot.shared import OperatorEvent
    from study.session.review import load_learned

    root = tmp_path / "participants"
    gmr = modality_dir(root, "sub-01", "M2") / "gmr.tsv"
    _learned_from_synthetic_demos(short_protocol, gmr, duration_s=2.0)
    traj = GaussianTrajectory.from_tsv(gmr)
    settings = ControllerSettings()
    robot = LWR4(short_protocol.tool.shaft_length_mm / 1000.0)
    args = (traj, short_protocol.rcm.point_mm, np.radians(short_protocol.robot.home_deg))
    i = len(traj.t_s) * 3 // 4
    point = traj.mean_mm[i] + np.array([0.0, 1.5, 0.0])
    logged = []
    run = AdjustRun(
        SharedControl(*args, robot=robot, settings=settings),
        load_learned(root, "sub-01", "M2"),
        AdjustSource(root, "sub-01", "M2", "M3"),
        log_input=lambda action, **payload: logged.append((action, payload)),
    )
    assert run.advance(500) == 500
    assert run.add_via_point(traj.t_s[i], point).accepted
    while not run.done:
        run.advance(1000)
    path = run.save()
    ref = reproduce_shared(
        *args,
        robot=robot,
        settings=settings,
        events=[OperatorEvent(at_s=0.5, kind="via_point", t_s=float(traj.t_s[i]), point_mm=tuple(point), sd_mm=1.0)],
    )
    mine = run.shared_run()
    assert len(mine.t_s) == len(ref.t_s)
    for name in ("tip_mm", "desired_mm", "q", "phase_s", "e_rcm_mm", "learned_mahalanobis"):
        np.testing.assert_allclose(getattr(mine, name), getattr(ref, name), atol=1e-9, err_msg=name)
    assert [a for a, _ in logged] == ["via_point", "run_saved"]
    assert logged[0][1]["at_s"] == pytest.approx(0.5) and logged[0][1]["t_s"] == pytest.approx(traj.t_s[i])
    back = read_run(path)
    idx = np.r_[np.arange(0, len(mine.t_s), run.decimate), len(mine.t_s) - 1]
    idx = np.unique(idx)
    np.testing.assert_allclose(back.tip_mm, mine.tip_mm[idx], atol=1e-3)  # the TSV keeps 6 decimals
    np.testing.assert_allclose(back.phase_s, mine.phase_s[idx], atol=1e-6)
