"""The console's pages: thin views over the session bridge, the rig and the files in the data layout.

Each page reads the runner's state (the bridge's snapshot of ``runner.status()``) and the files the steps wrote, and turns
button presses into one bridge call; none decides anything about the study.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from study.console.bridge import SessionBridge
from study.console.devcheck import DeviceStatus, run_checks
from study.console.rig import ConsoleRig
from study.console.tail import DemoTail
from study.data import calibration_path, demo_numbers, demo_path, modality_dir, read_demo, reproduction_dir, sidecar_path
from study.data.jsonio import read_json
from study.errors import StudyError
from study.robot.kinematics import POSITION_LIMITS_RAD
from study.questionnaires import SUBSCALES
from study.session import ParticipantRegistry, SessionState, read_session_log

__all__ = ["CalibrationPage", "DemoPage", "DevicesPage", "LearningPage", "LogPage", "StartPage", "TlxPage"]

log = logging.getLogger(__name__)

pg.setConfigOptions(antialias=True, background="w", foreground="k")

CONTOUR_PEN = pg.mkPen((150, 150, 150), width=2, style=QtCore.Qt.PenStyle.DashLine)
TIP_PEN = pg.mkPen((20, 90, 200), width=2)
GMR_PEN = pg.mkPen((190, 40, 160), width=3)
DEMO_PEN = pg.mkPen((120, 160, 220, 120), width=1)
RUN_PEN = pg.mkPen((230, 120, 20), width=2)


def _title(text: str) -> QtWidgets.QLabel:
    lab = QtWidgets.QLabel(f"<h2>{text}</h2>")
    return lab


def _fmt(value: Any, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "-"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return "-"
    return f"{v:.{digits}f}{(' ' + unit) if unit else ''}"


def _plot(title: str, xlabel: str, ylabel: str) -> pg.PlotWidget:
    w = pg.PlotWidget(title=title)
    w.setLabel("bottom", xlabel)
    w.setLabel("left", ylabel)
    w.showGrid(x=True, y=True, alpha=0.25)
    w.setMinimumSize(260, 220)
    return w


class _Page(QtWidgets.QWidget):
    """Base: holds the bridge, refreshes on every session event."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.bridge = bridge
        bridge.event.connect(lambda _ev: self.refresh())
        bridge.runner_changed.connect(self.refresh)
        bridge.busy_changed.connect(lambda _name: self.refresh())

    def refresh(self) -> None:  # pragma: no cover - overridden
        pass

    def status(self) -> dict[str, Any] | None:
        return self.bridge.status()

    def _error(self, title: str, message: str) -> None:
        log.warning("%s: %s", title, message)
        box = QtWidgets.QMessageBox(QtWidgets.QMessageBox.Icon.Warning, title, message, parent=self)
        box.setModal(False)
        box.show()
        self._last_box = box


# ------------------------------------------------------------------------------------------- Start
class StartPage(_Page):
    """Study folder and protocol; enrol or pick a participant; start or resume their session."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        proto = bridge.protocol
        self.folder_label = QtWidgets.QLabel()
        self.folder_label.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.protocol_label = QtWidgets.QLabel(f"<b>{proto.name}</b> ({proto.path.name}): {proto.task}")
        self.protocol_label.setWordWrap(True)
        change = QtWidgets.QPushButton("Change study folder...")
        change.clicked.connect(self._choose_folder)

        self.table = QtWidgets.QTableWidget(0, 8)
        self.table.setHorizontalHeaderLabels(["participant", "age", "sex", "hand", "consent", "order", "synthetic", "session"])
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.verticalHeader().setVisible(False)
        self.table.itemSelectionChanged.connect(self._selection_changed)

        enrol = QtWidgets.QGroupBox("Enrol a participant (pseudonym only, never a name)")
        form = QtWidgets.QFormLayout(enrol)
        self.id_edit = QtWidgets.QLineEdit()
        self.id_edit.setPlaceholderText("default: the next sub-NN")
        self.age = QtWidgets.QSpinBox()
        self.age.setRange(0, 120)
        self.age.setSpecialValueText("n/a")
        self.sex = QtWidgets.QComboBox()
        self.sex.addItems(["n/a", "f", "m", "x"])
        self.hand = QtWidgets.QComboBox()
        self.hand.addItems(["n/a", "right", "left", "ambidextrous"])
        self.synthetic = QtWidgets.QCheckBox("simulated participant (synthetic data, simulated rig)")
        self.synthetic.setChecked(True)
        self.consent = QtWidgets.QCheckBox("informed consent given and signed")
        self.order_label = QtWidgets.QLabel()
        self.enrol_button = QtWidgets.QPushButton("Enrol")
        self.enrol_button.clicked.connect(self._enrol)
        self.consent.toggled.connect(lambda _c: self._update_enrol())
        form.addRow("pseudonym", self.id_edit)
        form.addRow("age (years)", self.age)
        form.addRow("sex", self.sex)
        form.addRow("handedness", self.hand)
        form.addRow("", self.synthetic)
        form.addRow("consent", self.consent)
        form.addRow("modality order", self.order_label)
        form.addRow("", self.enrol_button)

        self.selected_label = QtWidgets.QLabel("Pick a participant in the table.")
        self.selected_label.setWordWrap(True)
        self.start_button = QtWidgets.QPushButton("Start session")
        self.start_button.clicked.connect(self._start)
        self.resume_button = QtWidgets.QPushButton("Resume session")
        self.resume_button.clicked.connect(lambda: self._resume(ask=False))
        self.session_label = QtWidgets.QLabel()
        self.session_label.setWordWrap(True)

        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Start"))
        top = QtWidgets.QHBoxLayout()
        top.addWidget(QtWidgets.QLabel("Study folder:"))
        top.addWidget(self.folder_label, 1)
        top.addWidget(change)
        layout.addLayout(top)
        layout.addWidget(self.protocol_label)
        mid = QtWidgets.QHBoxLayout()
        left = QtWidgets.QVBoxLayout()
        left.addWidget(self.table, 1)
        left.addWidget(self.selected_label)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.start_button)
        row.addWidget(self.resume_button)
        row.addStretch(1)
        left.addLayout(row)
        left.addWidget(self.session_label)
        mid.addLayout(left, 3)
        mid.addWidget(enrol, 2)
        layout.addLayout(mid, 1)
        self.refresh()

    @property
    def registry(self) -> ParticipantRegistry:
        return ParticipantRegistry(self.bridge.data_root, self.bridge.protocol)

    def _choose_folder(self) -> None:
        folder = QtWidgets.QFileDialog.getExistingDirectory(self, "Study folder (the data root holding participants.tsv)", str(self.bridge.data_root))
        if folder:
            self.set_data_root(Path(folder))

    def set_data_root(self, root: Path) -> None:
        if self.bridge.state in (SessionState.RECORDING,):
            self._error("Study folder", "a demonstration is being recorded: stop it before changing the study folder")
            return
        self.bridge.close_session()
        self.bridge.data_root = Path(root)
        self.refresh()

    def progress(self, participant_id: str) -> tuple[str, int]:
        """``(text, steps done)`` of a participant's session log: not started, completed, aborted, interrupted."""
        from study.data import session_log_path

        path = session_log_path(self.bridge.data_root, participant_id)
        if not path.exists():
            return "not started", 0
        records, _ = read_session_log(path)
        events = [r["event"] for r in records]
        done = sum(1 for e in events if e in ("step_completed", "step_skipped"))
        if "session_completed" in events:
            return "completed", done
        last_abort = max((i for i, e in enumerate(events) if e == "session_aborted"), default=-1)
        last_resume = max((i for i, e in enumerate(events) if e == "session_resumed"), default=-1)
        return ("aborted" if last_abort > last_resume else "interrupted"), done

    def selected_id(self) -> str | None:
        rows = self.table.selectionModel().selectedRows()
        if not rows:
            return None
        return self.table.item(rows[0].row(), 0).text()

    def select(self, participant_id: str) -> None:
        for r in range(self.table.rowCount()):
            if self.table.item(r, 0).text() == participant_id:
                self.table.selectRow(r)
                return

    def refresh(self) -> None:
        self.folder_label.setText(str(self.bridge.data_root))
        try:
            people = self.registry.all()
            order = ",".join(self.registry.next_order(people))
        except StudyError as exc:
            people, order = [], "-"
            self.selected_label.setText(f"<font color='#b00'>{exc}</font>")
        keep = self.selected_id()
        self.table.blockSignals(True)
        self.table.setRowCount(len(people))
        for r, p in enumerate(people):
            text, done = self.progress(p.participant_id)
            cells = [p.participant_id, "n/a" if p.age is None else str(p.age), p.sex, p.handedness,
                     "yes" if p.consent else "no", ",".join(p.modality_order), "yes" if p.synthetic else "no",
                     text if text in ("not started", "completed") else f"{text}, {done} steps done"]
            for c, value in enumerate(cells):
                self.table.setItem(r, c, QtWidgets.QTableWidgetItem(value))
        self.table.resizeColumnsToContents()
        self.table.blockSignals(False)
        if keep:
            self.select(keep)
        self.order_label.setText(f"the next participant gets {order} (balanced Latin square)")
        self._update_enrol()
        self._selection_changed()
        runner = self.bridge.runner
        if runner is not None:
            st = self.bridge.status() or {}
            self.session_label.setText(f"Open session: <b>{runner.participant_id}</b>, state <b>{st['state']}</b>, step {st['step'] or '-'}")
        else:
            self.session_label.setText("No session open.")

    def _update_enrol(self) -> None:
        self.enrol_button.setEnabled(self.consent.isChecked())
        self.enrol_button.setToolTip("" if self.consent.isChecked() else "tick the consent box first: no session starts without consent")

    def _selection_changed(self) -> None:
        pid = self.selected_id()
        open_ = self.bridge.runner is not None and self.bridge.state not in (SessionState.COMPLETED, SessionState.ABORTED)
        if pid is None:
            self.start_button.setEnabled(False)
            self.resume_button.setEnabled(False)
            return
        text, done = self.progress(pid)
        p = next((x for x in self.registry.all() if x.participant_id == pid), None)
        consent = bool(p and p.consent)
        self.selected_label.setText(
            f"<b>{pid}</b>: modality order <b>{','.join(p.modality_order) if p else '?'}</b>; session {text}"
            + ("" if consent else " - <font color='#b00'>no consent recorded: no session step may run</font>")
        )
        self.start_button.setEnabled(consent and text == "not started" and not open_)
        self.resume_button.setEnabled(consent and text in ("interrupted", "aborted") and not open_)

    def _enrol(self) -> None:
        if not self.consent.isChecked():
            self._error("Enrol", "tick the consent box first: no session starts without informed consent")
            return
        try:
            p = self.registry.enrol(
                consent=True,
                age=self.age.value() or None,
                sex=self.sex.currentText(),
                handedness=self.hand.currentText(),
                participant_id=self.id_edit.text().strip() or None,
                synthetic=self.synthetic.isChecked(),
            )
        except StudyError as exc:
            self._error("Enrol", str(exc))
            return
        self.id_edit.clear()
        self.consent.setChecked(False)
        self.refresh()
        self.select(p.participant_id)

    def _start(self) -> None:
        pid = self.selected_id()
        if pid is None:
            return
        try:
            self.bridge.open(pid)
        except (StudyError, ValueError) as exc:
            self._error("Start session", str(exc))
        self.refresh()

    def _resume(self, *, ask: bool) -> None:
        pid = self.selected_id()
        if pid is None:
            return
        text, done = self.progress(pid)
        after_abort = text == "aborted"
        if ask or after_abort:
            q = QtWidgets.QMessageBox.question(
                self, "Resume session",
                f"{pid} has an {text} session ({done} steps done). Resume it at its first incomplete step?"
                + ("\nIt was aborted: resuming continues it anyway." if after_abort else ""),
            )
            if q != QtWidgets.QMessageBox.StandardButton.Yes:
                return
        try:
            found = self.bridge.open(pid, resume=True, after_abort=after_abort)
        except (StudyError, ValueError) as exc:
            self._error("Resume session", str(exc))
            return
        if found:
            notes = [f"{p}: cut by the interruption, kept and flagged; recorded again" for p in found.get("interrupted", [])]
            notes += [f"{p}: completed before the interruption, kept" for p in found.get("recovered", [])]
            self.session_label.setText("Resumed at " + str(found.get("first_step")) + ("<br>" + "<br>".join(notes) if notes else ""))
        self.refresh()

    def interrupted(self) -> list[str]:
        """Participants whose session was interrupted (for the resume prompt at launch)."""
        try:
            return [p.participant_id for p in self.registry.all() if self.progress(p.participant_id)[0] == "interrupted" and p.consent]
        except StudyError:
            return []


# ----------------------------------------------------------------------------------------- Devices
class DevicesPage(_Page):
    """Status of the tracker, the robot and the headset stream; start the simulators."""

    checked = QtCore.Signal(object)

    def __init__(self, bridge: SessionBridge, rig: ConsoleRig, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.rig = rig
        self.results: dict[str, DeviceStatus] = {}
        self.rig_label = QtWidgets.QLabel()
        self.rig_label.setWordWrap(True)
        self.sim_button = QtWidgets.QPushButton("Start the simulators")
        self.sim_button.clicked.connect(self.start_simulators)
        self.check_button = QtWidgets.QPushButton("Check devices")
        self.check_button.clicked.connect(self.check)
        self.table = QtWidgets.QTableWidget(3, 7)
        self.table.setHorizontalHeaderLabels(["device", "connected", "rate", "dropped", "quality", "tools seen", "message"])
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.setWordWrap(True)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 0)
        self.progress.setVisible(False)
        self.checked.connect(self._show)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Devices"))
        layout.addWidget(self.rig_label)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.sim_button)
        row.addWidget(self.check_button)
        row.addWidget(self.progress, 1)
        row.addStretch(1)
        layout.addLayout(row)
        layout.addWidget(self.table, 1)
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(1000)
        self._timer.timeout.connect(self._headset_row)
        self._timer.start()
        self.refresh()

    def refresh(self) -> None:
        if self.rig.kind == "simulated":
            sims = []
            if self.rig.tracker_address:
                sims.append(f"tracker simulator (Polaris Vega, CAPI over TCP {self.rig.tracker_address[0]}:{self.rig.tracker_address[1]})")
            if self.rig.fri_port:
                sims.append(f"virtual KRC (FRI 1.x to UDP 127.0.0.1:{self.rig.fri_port})")
            self.rig_label.setText(
                "<b>Simulated rig</b> (settings: --rig simulated). "
                + ("Running: " + "; ".join(sims) + "." if sims else "The simulators are not running: press 'Start the simulators'.")
                + " Simulated participants' M2 demonstrations go through the live AR loop to the headset stream."
            )
        else:
            t = self.bridge.protocol.tracker
            self.rig_label.setText(
                f"<b>Lab devices</b> (settings: --rig real): tracker {t.type} at {t.serial_port or f'{t.host}:{t.port}'}, "
                f"robot FRI on UDP port {self.bridge.protocol.robot.fri_port}."
            )
        self.sim_button.setVisible(self.rig.kind == "simulated")
        running = self.rig.tracker_address is not None and self.rig.fri_port is not None
        self.sim_button.setText("Simulators running" if running else "Start the simulators")
        if running:
            self.sim_button.setEnabled(False)
        self._headset_row()
        for dev in ("tracker", "robot"):
            if dev not in self.results:
                self._row(DeviceStatus(dev, False, message="not checked yet: press 'Check devices'"))

    def start_simulators(self) -> None:
        self.sim_button.setEnabled(False)
        self.progress.setVisible(True)

        def work() -> dict[str, str]:
            out = self.rig.start_simulators()
            self.rig.start_headset()
            return out

        self._run_thread(work, lambda _out: self.check())

    def check(self) -> None:
        self.check_button.setEnabled(False)
        self.progress.setVisible(True)
        tracker, port = self.rig.tracker_address, self.rig.fri_port
        proto = str(self.bridge.protocol.path)

        rate = self.rig.tracker_rate_hz
        model = "polaris_vega" if self.rig.kind == "simulated" else None

        def work() -> list[DeviceStatus]:
            if self.rig.kind == "simulated" and self.rig.tracker_sim is not None:
                self.rig.start_simulators()  # restarts a simulator that ended (the virtual KRC ends when nobody answers it)
            out = run_checks(tracker, port, protocol=proto, tracker_rate_hz=rate, tracker_model=model)
            if tracker is None:
                out.append(DeviceStatus("tracker", False, message="no tracker: the simulator is not running (start the simulators) or none is configured"))
            if port is None:
                out.append(DeviceStatus("robot", False, message="no robot: the virtual KRC is not running (start the simulators) or none is configured"))
            return out

        self._run_thread(work, self.checked.emit)

    def _run_thread(self, work: Any, then: Any) -> None:
        """Run ``work`` on a plain thread (device checks must not wait behind session jobs)."""
        import threading

        sig = _ThreadResult(self)
        sig.done.connect(lambda out: (self._idle(), then(out)))
        sig.failed.connect(lambda msg: (self._idle(), self._error("Devices", msg)))

        def run() -> None:
            try:
                sig.done.emit(work())
            except Exception as exc:
                sig.failed.emit(str(exc))

        threading.Thread(target=run, name="device-check", daemon=True).start()
        self._pending = sig

    def _idle(self) -> None:
        self.progress.setVisible(False)
        self.check_button.setEnabled(True)
        self.sim_button.setEnabled(True)
        self.refresh()

    def _show(self, statuses: list[DeviceStatus]) -> None:
        for s in statuses:
            self.results[s.device] = s
            self._row(s)

    def _row(self, s: DeviceStatus) -> None:
        r = {"tracker": 0, "robot": 1, "headset": 2}[s.device]
        cells = [s.device + (f"\n{s.description}" if s.description else ""), "yes" if s.connected else "NO",
                 _fmt(s.rate_hz, "Hz", 1), str(s.dropped) if s.connected else "-", s.quality or "-", s.visibility or "-", s.message]
        for c, value in enumerate(cells):
            item = QtWidgets.QTableWidgetItem(value)
            if c == 1:
                item.setBackground(QtGui.QColor(190, 235, 190) if s.connected else QtGui.QColor(245, 190, 180))
            self.table.setItem(r, c, item)
        self.table.resizeColumnsToContents()
        self.table.resizeRowsToContents()

    def _headset_row(self) -> None:
        server = self.rig.server
        if server is None:
            s = DeviceStatus("headset", False, message="the headset stream is not running (it starts with the simulators or the first M2 demonstration)")
        else:
            st = server.stats()
            s = DeviceStatus(
                "headset", True, f"OpenIGTLink server {server.bind_address}:{server.port}", frames=st.frames_published,
                quality=f"{server.n_clients} client(s)", message=f"{st.frames_published} frames published",
            )
        self.results["headset"] = s
        self._row(s)


class _ThreadResult(QtCore.QObject):
    done = QtCore.Signal(object)
    failed = QtCore.Signal(str)


# ------------------------------------------------------------------------------------- Calibration
class CalibrationPage(_Page):
    """Run the pivot, eye-to-hand and headset registration steps; results against the thresholds."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        cal = bridge.protocol.calibration
        self.steps_label = QtWidgets.QLabel(
            f"1. <b>Pivot</b> calibration of the probe ({cal.pivot_poses} poses; accept RMS &le; {cal.accept_pivot_rms_mm} mm)<br>"
            f"2. <b>Eye-to-hand</b> (AX = XB, eqs. 3-4; {cal.hand_eye_poses} robot poses, {cal.validation_positions} validation "
            f"positions; accept median &le; {cal.accept_hand_eye_median_mm} mm)<br>"
            f"3. <b>Headset</b> registration (eq. 5; {cal.headset_points} points; accept FRE &le; {cal.accept_headset_fre_mm} mm)"
        )
        self.run_button = QtWidgets.QPushButton("Run calibration")
        self.run_button.clicked.connect(self._run)
        self.accept_button = QtWidgets.QPushButton("Accept")
        self.redo_button = QtWidgets.QPushButton("Redo")
        self.accept_button.clicked.connect(lambda: self._decide(True))
        self.redo_button.clicked.connect(lambda: self._decide(False))
        bridge.review.pending.connect(lambda _summary: self.refresh())
        bridge.review.pending.connect(lambda _summary: bridge.busy_changed.emit(bridge.busy))  # the status bar too
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 0)
        self.progress.setVisible(False)
        self.state_label = QtWidgets.QLabel()
        self.state_label.setWordWrap(True)
        self.table = QtWidgets.QTableWidget(0, 5)
        self.table.setHorizontalHeaderLabels(["step", "result", "error", "threshold", "accepted"])
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.horizontalHeader().setStretchLastSection(True)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Calibration"))
        layout.addWidget(self.steps_label)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.run_button)
        row.addWidget(self.accept_button)
        row.addWidget(self.redo_button)
        row.addWidget(self.progress, 1)
        layout.addLayout(row)
        layout.addWidget(self.state_label)
        layout.addWidget(self.table, 1)
        self.refresh()

    def _run(self) -> None:
        self.bridge.advance()

    def _decide(self, accept: bool) -> None:
        if self.bridge.review.waiting is not None:
            self.bridge.review.decide(accept)
        self.refresh()

    def refresh(self) -> None:
        st = self.status()
        waiting = self.bridge.review.waiting is not None
        busy = self.bridge.busy.startswith("advance calibration") and not waiting
        self.progress.setVisible(busy)
        self.accept_button.setEnabled(waiting)
        self.redo_button.setEnabled(waiting)
        in_cal = st is not None and st["state"] == SessionState.CALIBRATION.value
        self.run_button.setEnabled(in_cal and not self.bridge.busy)
        if st is None:
            self.state_label.setText("No session open: start one on the Start page.")
            self.table.setRowCount(0)
            return
        done = st["steps"].get("calibration")
        rejected = self._last_rejection()
        if waiting:
            self.state_label.setText("<b>Within the protocol's thresholds.</b> Look at the results below: <b>Accept</b> them, or <b>Redo</b> the calibration.")
        elif busy:
            self.state_label.setText("Running the calibration procedures...")
        elif done == "completed":
            self.state_label.setText("<font color='#070'><b>Accepted</b></font>: every step is within the protocol's thresholds; the session moved on.")
        elif done == "skipped":
            self.state_label.setText("Calibration was skipped in this setup (no calibration provider).")
        elif rejected:
            self.run_button.setText("Redo calibration")
            self.state_label.setText(f"<font color='#b00'><b>Not accepted</b></font>: {rejected}. Check the setup and redo it.")
        else:
            self.state_label.setText("Press 'Run calibration' to record and solve the three steps.")
        self._fill_table()

    def _last_rejection(self) -> str:
        runner = self.bridge.runner
        if runner is None:
            return ""
        recs = [r for r in runner.log.records() if r["event"] in ("calibration_rejected", "step_completed", "step_failed")]
        if not recs:
            return ""
        last = recs[-1]
        if last["event"] == "calibration_rejected":
            summary = last.get("summary", {})
            if summary.get("operator") == "redo":
                return "the operator asked for a redo"
            bad = [k for k, v in (summary.get("sections") or {}).items() if not v.get("accepted")]
            return "outside the thresholds: " + ", ".join(bad) if bad else "rejected"
        if last["event"] == "step_failed" and last.get("step") == "calibration":
            return last.get("error", "failed")
        return ""

    def _fill_table(self) -> None:
        runner = self.bridge.runner
        path = calibration_path(self.bridge.data_root, runner.participant_id) if runner else None
        self.table.setRowCount(0)
        if path is None or not path.exists():
            return
        try:
            cal = read_json(path)
        except StudyError as exc:
            self.state_label.setText(str(exc))
            return
        rows = []
        if "pivot" in cal:
            p = cal["pivot"]
            rows.append(("pivot", f"tip in stylus {np.round(p.get('tip_in_stylus_mm', []), 2).tolist()} mm",
                         f"RMS {_fmt(p.get('rms_mm'), 'mm', 3)}, max {_fmt(p.get('max_mm'), 'mm', 3)}", f"{_fmt(p.get('threshold_mm'), 'mm')}", p.get("accepted")))
        if "hand_eye" in cal:
            h = cal["hand_eye"]
            v = h.get("validation", {})
            rows.append(("eye-to-hand", f"{h.get('method', '')}, {h.get('n_poses')} poses, residual {_fmt(h.get('residual_rms_mm'), 'mm')}",
                         f"validation median {_fmt(v.get('median_mm'), 'mm')} +- {_fmt(v.get('sd_mm'), 'mm')} (n={v.get('n')})",
                         f"{_fmt(h.get('threshold_mm'), 'mm')}", h.get("accepted")))
        if "headset" in cal:
            s = cal["headset"]
            rows.append(("headset", f"{s.get('n_points')} points", f"FRE {_fmt(s.get('fre_mm'), 'mm')}, TRE {_fmt(s.get('tre_mm'), 'mm')}",
                         f"{_fmt(s.get('threshold_mm', self.bridge.protocol.calibration.accept_headset_fre_mm), 'mm')}", s.get("accepted")))
        self.table.setRowCount(len(rows))
        for r, row in enumerate(rows):
            for c, value in enumerate(row):
                text = ("yes" if value else "NO") if c == 4 else str(value)
                item = QtWidgets.QTableWidgetItem(text)
                if c == 4:
                    item.setBackground(QtGui.QColor(190, 235, 190) if value else QtGui.QColor(245, 190, 180))
                self.table.setItem(r, c, item)
        self.table.resizeColumnsToContents()


# ----------------------------------------------------------------------------------- Demonstration
class DemoPage(_Page):
    """The current modality and repetition, start/stop/discard, the live tool tip over the contour."""

    def __init__(self, bridge: SessionBridge, rig: ConsoleRig, *, with_hologram: bool = True, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.rig = rig
        self.tail: DemoTail | None = None
        self.header = QtWidgets.QLabel()
        self.header.setWordWrap(True)
        self.start_button = QtWidgets.QPushButton("Start (space)")
        self.stop_button = QtWidgets.QPushButton("Stop (space)")
        self.discard_button = QtWidgets.QPushButton("Discard...")
        self.next_button = QtWidgets.QPushButton("Demonstrations done: continue")
        for b in (self.start_button, self.stop_button, self.discard_button, self.next_button):
            b.setFocusPolicy(QtCore.Qt.FocusPolicy.NoFocus)  # space belongs to start/stop
        self.start_button.clicked.connect(self._start)
        self.stop_button.clicked.connect(self.bridge.stop_demo)
        self.discard_button.clicked.connect(self._discard)
        self.next_button.clicked.connect(self.bridge.advance)
        self.live_label = QtWidgets.QLabel()
        self.live_label.setStyleSheet("QLabel { font-size: 14px; }")
        self.feasible_label = QtWidgets.QLabel()
        self.feasible_label.setStyleSheet("QLabel { font-size: 14px; font-weight: bold; padding: 4px; }")
        self.message = QtWidgets.QLabel()
        self.message.setWordWrap(True)

        contour = bridge.protocol.contour.sample(400)
        rcm = bridge.protocol.rcm.point_mm
        self.top = _plot("Top view (x-y in {B})", "x (mm)", "y (mm)")
        self.side = _plot("Side view (x-z in {B})", "x (mm)", "z (mm)")
        self.top.setAspectLocked(True)
        self.top.addLegend(offset=(5, 5))
        self.top.plot(contour[:, 0], contour[:, 1], pen=CONTOUR_PEN, name="reference contour")
        self.side.plot(contour[:, 0], contour[:, 2], pen=CONTOUR_PEN)
        self.top.plot([contour[0, 0]], [contour[0, 1]], pen=None, symbol="o", symbolBrush=(220, 30, 30), symbolSize=11, name="start")
        self.top.plot([contour[-1, 0]], [contour[-1, 1]], pen=None, symbol="o", symbolBrush=(255, 255, 255), symbolPen="k", symbolSize=11, name="end")
        self.side.plot([rcm[0]], [rcm[2]], pen=None, symbol="t", symbolBrush=(240, 190, 20), symbolSize=13)
        label = pg.TextItem("RCM port", color=(150, 110, 0), anchor=(0, 0.5))
        label.setPos(rcm[0] + 4, rcm[2])
        self.side.addItem(label)
        self.top_curve = self.top.plot([], [], pen=TIP_PEN, name="tool tip", connect="finite")
        self.side_curve = self.side.plot([], [], pen=TIP_PEN, connect="finite")
        self.top_dot = self.top.plot([], [], pen=None, symbol="o", symbolBrush=(20, 90, 200), symbolSize=9)
        self.side_dot = self.side.plot([], [], pen=None, symbol="o", symbolBrush=(20, 90, 200), symbolSize=9)
        pad = 25.0
        self.top.setRange(xRange=(contour[:, 0].min() - pad, contour[:, 0].max() + pad), yRange=(contour[:, 1].min() - pad, contour[:, 1].max() + pad))
        self.side.setRange(xRange=(contour[:, 0].min() - pad, contour[:, 0].max() + pad), yRange=(contour[:, 2].min() - 30, rcm[2] + 20))

        # M1: joints against their limits
        self.joints = pg.PlotWidget(title="Joint positions / limits (M1)")
        self.joints.setMinimumSize(220, 200)
        self.joints.setXRange(-1.05, 1.05)
        self.joints.setYRange(0.3, 7.7)
        self.joints.setLabel("bottom", "q / limit")
        self.joints.getAxis("left").setTicks([[(i + 1, f"q{i + 1}") for i in range(7)]])
        self.joint_bars = pg.BarGraphItem(x0=np.zeros(7), y=np.arange(1, 8), height=0.6, width=np.zeros(7), brush=(90, 150, 90))
        self.joints.addItem(self.joint_bars)
        for x in (-1.0, 1.0):
            self.joints.addLine(x=x, pen=pg.mkPen((200, 30, 30), width=2))
        self.joints_note = QtWidgets.QLabel()
        self.joints_note.setWordWrap(True)
        self.joints_note.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop | QtCore.Qt.AlignmentFlag.AlignLeft)
        self.joints_note.setStyleSheet("QLabel { color: #404040; padding: 6px; }")

        # M2: the hologram
        self.hologram = None
        self.hologram_note = QtWidgets.QLabel()
        self.hologram_note.setWordWrap(True)
        if with_hologram:
            try:
                from study.console.hologram import HologramWidget
                from study.ar.receiver import HologramScene

                self.hologram = HologramWidget(HologramScene(bridge.protocol.probe.shaft_length_mm))
                self.hologram.setMinimumSize(320, 260)
            except Exception as exc:  # no OpenGL (e.g. offscreen): the 2D views remain
                log.warning("hologram view not available: %s", exc)
                self.hologram_note.setText(f"3D hologram view not available here ({exc}); the 2D views show the tool tip.")
        else:
            self.hologram_note.setText("3D hologram view switched off (no OpenGL here); the 2D views show the tool tip.")

        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Demonstration"))
        layout.addWidget(self.header)
        row = QtWidgets.QHBoxLayout()
        for b in (self.start_button, self.stop_button, self.discard_button, self.next_button):
            row.addWidget(b)
        row.addStretch(1)
        layout.addLayout(row)
        info = QtWidgets.QHBoxLayout()
        info.addWidget(self.live_label, 1)
        info.addWidget(self.feasible_label)
        layout.addLayout(info)
        layout.addWidget(self.message)
        plots = QtWidgets.QGridLayout()
        plots.addWidget(self.top, 0, 0)
        plots.addWidget(self.side, 0, 1)
        self.m1_box = QtWidgets.QWidget()
        m1 = QtWidgets.QVBoxLayout(self.m1_box)
        m1.setContentsMargins(0, 0, 0, 0)
        m1.addWidget(self.joints, 1)
        m1.addWidget(self.joints_note)
        self.m2_box = QtWidgets.QWidget()
        m2 = QtWidgets.QVBoxLayout(self.m2_box)
        m2.setContentsMargins(0, 0, 0, 0)
        if self.hologram is not None:
            m2.addWidget(self.hologram, 1)
        m2.addWidget(self.hologram_note)
        plots.addWidget(self.m1_box, 0, 2)
        plots.addWidget(self.m2_box, 0, 2)
        plots.setColumnStretch(0, 3)
        plots.setColumnStretch(1, 3)
        plots.setColumnStretch(2, 3)
        layout.addLayout(plots, 1)

        self.setFocusPolicy(QtCore.Qt.FocusPolicy.StrongFocus)
        self.shortcut = QtGui.QShortcut(QtGui.QKeySequence(QtCore.Qt.Key.Key_Space), self)
        self.shortcut.setContext(QtCore.Qt.ShortcutContext.WidgetWithChildrenShortcut)
        self.shortcut.activated.connect(self.bridge.toggle_recording)
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(100)
        self._timer.timeout.connect(self.poll)
        self._timer.start()
        bridge.event.connect(self._on_event)
        bridge.job_failed.connect(lambda name, msg: self.message.setText(f"<font color='#b00'>{name}: {msg}</font>") if "demo" in name else None)
        self.refresh()

    def _modality(self) -> Any:
        runner = self.bridge.runner
        step = runner.step if runner is not None else None
        if step is None or step.modality is None:
            return None
        return self.bridge.protocol.modality(step.modality)

    def _start(self) -> None:
        try:
            self.bridge.start_demo()
        except StudyError as exc:
            self.message.setText(f"<font color='#b00'>{exc}</font>")

    def _discard(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            return
        reason, ok = QtWidgets.QInputDialog.getText(self, "Discard demonstration", "Why is this demonstration discarded? (kept on disk, flagged)")
        if ok and reason.strip():
            self.bridge.discard_demo(reason.strip())
        elif ok:
            self.message.setText("<font color='#b00'>A discard needs a reason; nothing was discarded.</font>")

    def clear_live(self) -> None:
        """Empty the live view (a new demonstration step starts with a clean plot)."""
        self.tail = None
        for item in (self.top_curve, self.side_curve, self.top_dot, self.side_dot):
            item.setData([], [])
        self.live_label.setText("")
        self.message.setText("")
        self.feasible_label.setText("RCM configuration: no frame yet")
        self.feasible_label.setStyleSheet("QLabel { font-size: 14px; font-weight: bold; padding: 4px; background: #dddddd; }")

    def _on_event(self, ev: Any) -> None:
        kind, r = ev.kind, ev.record
        if kind == "step_started" and str(r.get("step", "")).startswith("demos:"):
            self.clear_live()
        elif kind == "demo_started":
            self.tail = DemoTail(self.bridge.data_root / r["path"])
            self.message.setText(f"Recording demo {r['demo']} (repetition {r['repetition']}) to {r['path']}")
            if self.hologram is not None and self.rig.server is not None and "tracker" in self.bridge.protocol.modality(r["modality"]).devices:
                if self.hologram.client is None:
                    self.hologram.connect_to("127.0.0.1", self.rig.server.port)
        elif kind == "demo_completed":
            self.message.setText(f"Demo {r['demo']} accepted as repetition {r['repetition']}: {r.get('n_rows')} rows, {r.get('n_invalid')} invalid.")
        elif kind == "demo_discarded":
            self.message.setText(f"Demo {r['demo']} discarded ({r.get('reason')}); it stays on disk, flagged. The repetition is recorded again.")
        elif kind == "demo_failed":
            self.message.setText(f"<font color='#b00'><b>Demo {r['demo']} failed</b>: {r.get('error')}. The rows recorded so far are on disk "
                                 "(flagged); completed demos are kept. Check the device, then start the repetition again.</font>")

    def poll(self) -> None:
        if self.tail is None:
            return
        recording = self.bridge.state is SessionState.RECORDING
        s = self.tail.poll()
        pts = self.tail.points_mm
        if len(pts):
            self.top_curve.setData(pts[:, 0], pts[:, 1])
            self.side_curve.setData(pts[:, 0], pts[:, 2])
            last = pts[np.all(np.isfinite(pts), axis=1)]
            if len(last):
                self.top_dot.setData([last[-1, 0]], [last[-1, 1]])
                self.side_dot.setData([last[-1, 0]], [last[-1, 2]])
        valid = "-" if not math.isfinite(s.valid_fraction) else f"{100 * s.valid_fraction:.0f} %"
        rate = _fmt(s.rate_hz, "Hz", 0) if recording else "stopped"
        self.live_label.setText(f"rate {rate} | valid (last second) {valid} | rows {s.n_rows} ({s.n_invalid} invalid) | t {_fmt(s.elapsed_s, 's', 1)}")
        modality = self._modality()
        if modality is not None and "tracker" in modality.devices:
            live = self.rig.live.latest if self.rig.live is not None else None
            status = live.status if (live is not None and recording) else None
            if status is None and math.isfinite(s.feasible):
                status = "feasible" if s.feasible > 0.5 else "infeasible"
            colour = "#9be59b" if status == "feasible" else ("#dddddd" if status in (None, "probe_missing") else "#f4a9a0")
            self.feasible_label.setText(f"RCM configuration: {status or 'no frame yet'}")
            self.feasible_label.setStyleSheet(f"QLabel {{ font-size: 14px; font-weight: bold; padding: 4px; background: {colour}; }}")
        if s.joints_rad is not None:
            frac = np.clip(s.joints_rad / POSITION_LIMITS_RAD, -1.2, 1.2)
            brushes = [pg.mkBrush(220, 60, 40) if abs(f) > 0.9 else pg.mkBrush(90, 150, 90) for f in frac]
            self.joint_bars.setOpts(x0=np.minimum(frac, 0), width=np.abs(frac), brushes=brushes)
            self.joints.setVisible(True)
            self.joints_note.setText("Bars: joint position over its limit (red beyond 90 %).")
        elif modality is not None and "robot" in modality.devices:
            self.joints.setVisible(False)
            self.joints_note.setText("Joint positions against their limits appear here when the recorder writes joint columns "
                                     "(the FRI recorder does); this recorder writes the tip only.")

    def refresh(self) -> None:
        st = self.status()
        modality = self._modality()
        busy = bool(self.bridge.busy)
        state = st["state"] if st else None
        if st is None or modality is None:
            self.header.setText("No demonstration step now." + (f" Session state: {state}, step {st['step']}." if st else " Open a session on the Start page."))
            for b in (self.start_button, self.stop_button, self.discard_button, self.next_button):
                b.setEnabled(False)
            self.m1_box.setVisible(False)
            self.m2_box.setVisible(False)
            self.feasible_label.setVisible(False)
            return
        n, reps = st["accepted"][modality.id], st["repetitions"][modality.id]
        recording = state == SessionState.RECORDING.value
        if state == SessionState.PAUSED.value:
            now = f"{n} of {reps} accepted - <b>paused</b> (continue with Pause / continue in the toolbar)"
        elif recording:
            now = f"repetition <b>{n + 1} of {reps}</b> - <font color=#b00><b>RECORDING</b></font>"
        elif n < reps:
            now = f"{n} of {reps} accepted - next: repetition <b>{n + 1}</b> (press Start or space)"
        else:
            now = f"all <b>{reps}</b> repetitions accepted - continue to the questionnaire"
        self.header.setText(f"<span style='font-size:16px'><b>{modality.id}</b> ({modality.name}): {now}</span><br>{modality.description}")
        self.start_button.setEnabled(state == SessionState.READY.value and n < reps and not busy)
        self.stop_button.setEnabled(recording and not busy)
        self.discard_button.setEnabled((recording or (state == SessionState.READY.value and n > 0)) and not busy)
        self.next_button.setEnabled(state == SessionState.READY.value and n >= reps and not busy)
        m2 = "tracker" in modality.devices
        self.m2_box.setVisible(m2)
        self.m1_box.setVisible(not m2)
        self.feasible_label.setVisible(m2)


# --------------------------------------------------------------------------------------------- TLX
class TlxPage(_Page):
    """Opens the NASA-TLX for the participant (a separate full-screen window) and shows the result."""

    form_opened = QtCore.Signal(object)

    def __init__(self, bridge: SessionBridge, *, full_screen: bool = True, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.full_screen = full_screen
        self.window: Any = None
        self.info = QtWidgets.QLabel()
        self.info.setWordWrap(True)
        self.open_button = QtWidgets.QPushButton("Open the NASA-TLX for the participant")
        self.open_button.clicked.connect(self.open_form)
        self.sim_button = QtWidgets.QPushButton("Let the simulated participant answer")
        self.sim_button.clicked.connect(self.bridge.advance)
        self.result = QtWidgets.QTableWidget(0, 4)
        self.result.setHorizontalHeaderLabels(["subscale", "rating", "weight", "adjusted"])
        self.result.verticalHeader().setVisible(False)
        self.result.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.result_label = QtWidgets.QLabel()
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("NASA-TLX"))
        layout.addWidget(self.info)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.open_button)
        row.addWidget(self.sim_button)
        row.addStretch(1)
        layout.addLayout(row)
        layout.addWidget(self.result_label)
        layout.addWidget(self.result, 1)
        self.refresh()

    def open_form(self) -> Any:
        from study.console.tlx_form import TlxFormWidget

        try:
            form = self.bridge.tlx_form()
        except StudyError as exc:
            self._error("NASA-TLX", str(exc))
            return None
        self.window = TlxFormWidget(form, self.bridge.submit_tlx)
        self.window.submitted.connect(self.refresh)
        if self.full_screen:
            self.window.showFullScreen()
        else:
            self.window.resize(1100, 800)
            self.window.show()
        self.form_opened.emit(self.window)
        return self.window

    def refresh(self) -> None:
        st = self.status()
        runner = self.bridge.runner
        in_q = st is not None and st["state"] == SessionState.QUESTIONNAIRE.value
        step = runner.step if runner is not None else None
        synthetic = runner is not None and runner.participant.synthetic
        self.open_button.setEnabled(in_q and not self.bridge.busy)
        self.sim_button.setVisible(synthetic and runner.providers.answer_tlx is not None)
        self.sim_button.setEnabled(in_q and not self.bridge.busy)
        if in_q and step is not None:
            self.info.setText(f"The participant now rates the workload of <b>{step.modality}</b>: six scales, then 15 pairwise comparisons "
                              "(weighted TLX), in a separate full-screen window. No answer is pre-selected.")
        else:
            self.info.setText("The NASA-TLX follows the last repetition of each modality.")
        self._show_last()

    def _show_last(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            self.result.setRowCount(0)
            self.result_label.setText("")
            return
        saved = [r for r in runner.log.records() if r["event"] == "tlx_saved"]
        if not saved:
            self.result.setRowCount(0)
            self.result_label.setText("No questionnaire stored yet in this session.")
            return
        last = saved[-1]
        try:
            rec = read_json(self.bridge.data_root / last["path"])
        except StudyError as exc:
            self.result_label.setText(str(exc))
            return
        self.result_label.setText(f"Stored {last['path']}: raw TLX {_fmt(rec.get('raw'), digits=1)}, weighted {_fmt(rec.get('weighted'), digits=1)} (0-100)")
        items = list(rec["ratings"])
        self.result.setRowCount(len(items))
        for r, k in enumerate(items):
            title = next((x.title for x in SUBSCALES if x.id == k), k)
            for c, v in enumerate((f"{k} ({title})", rec["ratings"][k], (rec.get("weights") or {}).get(k, "-"), _fmt((rec.get("adjusted") or {}).get(k)))):
                self.result.setItem(r, c, QtWidgets.QTableWidgetItem(str(v)))
        self.result.resizeColumnsToContents()


# ----------------------------------------------------------------------------- Learning & reproduction
class LearningPage(_Page):
    """GMR over the demos with its tube, the simulated reproduction (e_tra, e_rcm), its replay, send to robot."""

    def __init__(self, bridge: SessionBridge, rig: ConsoleRig, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.rig = rig
        self.info = QtWidgets.QLabel()
        self.info.setWordWrap(True)
        self.run_button = QtWidgets.QPushButton("Run this step")
        self.run_button.clicked.connect(self.bridge.advance)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 0)
        self.progress.setVisible(False)
        self.which = QtWidgets.QComboBox()
        self.which.addItems(list(bridge.protocol.modality_ids))
        self.which.currentTextChanged.connect(lambda _t: self.load())
        self.gmr_plot = _plot("GMR: demos, X_d, 2-sigma tube (x-y)", "x (mm)", "y (mm)")
        self.gmr_plot.setAspectLocked(True)
        self.gmr_plot.addLegend(offset=(5, 5))
        self.err_plot = _plot("Reproduction errors (eq. 17)", "t (s)", "error (mm, log scale)")
        self.err_plot.setLogMode(y=True)
        self.err_plot.addLegend(offset=(5, 5))
        self.rcm_line = pg.InfiniteLine(pos=np.log10(bridge.protocol.rcm.max_error_mm), angle=0,
                                        pen=pg.mkPen((200, 30, 30), width=1, style=QtCore.Qt.PenStyle.DashLine),
                                        label=f"e_rcm limit {bridge.protocol.rcm.max_error_mm:g} mm", labelOpts={"position": 0.8, "color": (200, 30, 30)})
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slider.valueChanged.connect(self._replay_at)
        self.play_button = QtWidgets.QPushButton("Play replay")
        self.play_button.clicked.connect(self._toggle_play)
        self.replay_label = QtWidgets.QLabel()
        self.clear_box = QtWidgets.QCheckBox("workspace clear, operator at the emergency stop")
        self.send_button = QtWidgets.QPushButton("Send to robot...")
        self.send_button.clicked.connect(self._send)
        self.clear_box.toggled.connect(lambda _c: self._update_send())
        self.send_label = QtWidgets.QLabel()
        self.send_label.setWordWrap(True)
        self._run: Any = None
        self._run_path: Path | None = None
        self._play = QtCore.QTimer(self)
        self._play.setInterval(40)
        self._play.timeout.connect(self._advance_replay)

        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Learning and reproduction"))
        layout.addWidget(self.info)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.run_button)
        row.addWidget(self.progress, 1)
        row.addWidget(QtWidgets.QLabel("show modality:"))
        row.addWidget(self.which)
        layout.addLayout(row)
        self.video = QtWidgets.QLabel()
        self.video.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.video.setVisible(False)
        self._movie: QtGui.QMovie | None = None
        plots = QtWidgets.QHBoxLayout()
        plots.addWidget(self.gmr_plot, 1)
        plots.addWidget(self.err_plot, 1)
        plots.addWidget(self.video)
        layout.addLayout(plots, 1)
        rep = QtWidgets.QHBoxLayout()
        rep.addWidget(self.play_button)
        rep.addWidget(self.slider, 1)
        rep.addWidget(self.replay_label)
        layout.addLayout(rep)
        send = QtWidgets.QHBoxLayout()
        send.addWidget(self.clear_box)
        send.addWidget(self.send_button)
        send.addWidget(self.send_label, 1)
        layout.addLayout(send)
        bridge.job_finished.connect(self._job_done)
        bridge.job_failed.connect(self._job_failed)
        self.refresh()

    def refresh(self) -> None:
        st = self.status()
        runner = self.bridge.runner
        step = runner.step if runner is not None else None
        kind = step.kind.value if step is not None else None
        busy = self.bridge.busy.startswith(("advance learning", "advance reproduction"))
        self.progress.setVisible(busy)
        self.run_button.setEnabled(kind in ("learning", "reproduction") and not self.bridge.busy)
        if step is not None and kind in ("learning", "reproduction"):
            what = "Learn X_d by GMM/GMR (eqs. 6-11) from the accepted demos of" if kind == "learning" else "Reproduce in simulation, under the RCM (eqs. 13-15), the trajectory learned from"
            self.run_button.setText(f"Run {kind} ({step.modality})")
            self.info.setText(f"{what} <b>{step.modality}</b>.")
            if self.which.currentText() != step.modality:
                self.which.setCurrentText(step.modality)
        elif st is not None and st["state"] == SessionState.COMPLETED.value:
            self.run_button.setText("Run this step")
            self.info.setText("The session is complete. Choose a modality to look at its result.")
        else:
            self.run_button.setText("Run this step")
            self.info.setText("Learning and reproduction follow the questionnaires.")
        if not busy and self.isVisible():  # reading the demos is not free: only for the page on screen
            self.load()

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802
        super().showEvent(event)
        self.load()

    def _job_done(self, name: str, _out: object) -> None:
        if name.startswith(("advance learning", "advance reproduction")) and self.isVisible():
            self.load()

    def _job_failed(self, name: str, message: str) -> None:
        if name.startswith(("advance learning", "advance reproduction", "send to robot")):
            self.info.setText(f"<font color='#b00'>{name}: {message}</font>")
            self.send_label.setText("")

    def load(self) -> None:
        """Draw what the files of the shown modality hold."""
        runner = self.bridge.runner
        self.gmr_plot.clear()
        self.err_plot.clear()
        self.err_plot.addItem(self.rcm_line)
        self._run = None
        if runner is None:
            self._update_send()
            return
        m = self.which.currentText()
        root, pid = self.bridge.data_root, runner.participant_id
        contour = self.bridge.protocol.contour.sample(300)
        self.gmr_plot.plot(contour[:, 0], contour[:, 1], pen=CONTOUR_PEN, name="reference contour")
        for i, path in enumerate(runner.accepted_demos(m)):
            try:
                pts = read_demo(path).points_mm[::20]
            except StudyError:
                continue
            self.gmr_plot.plot(pts[:, 0], pts[:, 1], pen=DEMO_PEN, name="accepted demos" if i == 0 else None, connect="finite")
        gmr = modality_dir(root, pid, m) / "gmr.tsv"
        if gmr.exists():
            from study.learning.store import read_trajectory_tsv

            t, mean, cov = read_trajectory_tsv(gmr)
            outline = _tube_xy(mean, cov)
            self.gmr_plot.plot(outline[:, 0], outline[:, 1], pen=pg.mkPen((190, 40, 160, 160), width=1), fillLevel=None,
                               brush=None, name="2-sigma tube (x-y)")
            self.gmr_plot.plot(mean[:, 0], mean[:, 1], pen=GMR_PEN, name="GMR mean X_d")
        run_path = self._run_for(m)
        if run_path is not None:
            from study.robot.runfile import read_run

            try:
                self._run = read_run(run_path)
                self._run_path = run_path
            except StudyError as exc:
                self.info.setText(str(exc))
        self._show_video()
        if self._run is not None:
            r = self._run
            self.gmr_plot.plot(r.tip_mm[:, 0], r.tip_mm[:, 1], pen=RUN_PEN, name="simulated reproduction X_r")
            floor = 1e-6  # log scale: exact zeros are drawn at 1 nm
            self.err_plot.plot(r.t_s, np.maximum(r.e_tra_mm, floor), pen=pg.mkPen((20, 90, 200), width=2),
                               name=f"e_tra (max {np.nanmax(r.e_tra_mm):.3g} mm)")
            self.err_plot.plot(r.t_s, np.maximum(r.e_rcm_mm, floor), pen=pg.mkPen((230, 120, 20), width=2),
                               name=f"e_rcm (max {np.nanmax(r.e_rcm_mm):.3g} mm)")
            self.replay_tip = self.gmr_plot.plot([], [], pen=None, symbol="o", symbolBrush=(230, 120, 20), symbolSize=12)
            self.replay_shaft = self.gmr_plot.plot([], [], pen=pg.mkPen((60, 60, 60), width=3))
            self.err_plot.enableAutoRange()
            self.gmr_plot.enableAutoRange()
            self.slider.setRange(0, len(r.t_s) - 1)
            self.slider.setEnabled(True)
            self.play_button.setEnabled(True)
            self._replay_at(self.slider.value())
        else:
            self.slider.setEnabled(False)
            self.play_button.setEnabled(False)
            self.replay_label.setText("no reproduction yet")
        self._update_send()

    def _show_video(self) -> None:
        """The run's offscreen PyBullet replay (``replay-<k>.gif``), if the reproduction rendered one."""
        replay = (self._run.meta or {}).get("replay") if self._run is not None else None
        path = self._run_path.parent / replay if replay and self._run_path is not None else None
        if self._movie is not None:
            self._movie.stop()
            self._movie = None
        if path is None or not path.exists():
            self.video.setVisible(False)
            return
        self._movie = QtGui.QMovie(str(path))
        self.video.setMovie(self._movie)
        self.video.setToolTip(f"{path.name}: the reproduction replayed in the simulated scene")
        self.video.setVisible(True)
        self._movie.start()

    def _run_for(self, modality: str) -> Path | None:
        """The newest reproduction run of ``modality`` (from the runs' sidecars)."""
        folder = reproduction_dir(self.bridge.data_root, self.bridge.runner.participant_id)
        best = None
        for side in sorted(folder.glob("run-*.json"), key=lambda p: int(p.stem.split("-")[1]) if p.stem.split("-")[1].isdigit() else 0):
            try:
                meta = read_json(side)
            except StudyError:
                continue
            if meta.get("modality") == modality:
                best = side.with_suffix(".tsv")
        return best

    def _replay_at(self, i: int) -> None:
        r = self._run
        if r is None or not len(r.t_s):
            return
        i = int(min(max(i, 0), len(r.t_s) - 1))
        tip = r.tip_mm[i]
        back = tip + r.axis[i] * -80.0 if np.all(np.isfinite(r.axis[i])) else tip
        self.replay_tip.setData([tip[0]], [tip[1]])
        self.replay_shaft.setData([tip[0], back[0]], [tip[1], back[1]])
        self.replay_label.setText(f"t {r.t_s[i]:.2f} s  e_tra {r.e_tra_mm[i]:.2g} mm  e_rcm {r.e_rcm_mm[i]:.2g} mm")

    def _toggle_play(self) -> None:
        if self._play.isActive():
            self._play.stop()
            self.play_button.setText("Play replay")
        else:
            self._play.start()
            self.play_button.setText("Pause replay")

    def _advance_replay(self) -> None:
        if self._run is None:
            self._play.stop()
            return
        step = max(1, len(self._run.t_s) // 250)
        nxt = self.slider.value() + step
        if nxt > self.slider.maximum():
            self._toggle_play()
            return
        self.slider.setValue(nxt)

    def send_guard(self) -> str:
        """Why "send to robot" is not allowed now (empty if it is)."""
        r = self._run
        proto = self.bridge.protocol
        if r is None:
            return "no simulated reproduction of this modality yet"
        if (r.meta or {}).get("stopped_reason") or not bool((r.meta or {}).get("completed", True)):
            return f"the simulated reproduction did not complete ({(r.meta or {}).get('stopped_reason')})"
        e_rcm = float(np.nanmax(r.e_rcm_mm))
        if not e_rcm <= proto.rcm.max_error_mm:
            return f"the simulated e_rcm reached {e_rcm:.2f} mm, above the protocol's {proto.rcm.max_error_mm} mm"
        if self.rig.kind == "real" and self.rig.fri_port is None:
            return "no robot configured (the protocol's robot.fri_port)"
        if self.bridge.busy:
            return f"wait until '{self.bridge.busy}' has finished"
        if not self.clear_box.isChecked():
            return "confirm that the workspace is clear and someone is at the emergency stop"
        return ""

    def _update_send(self) -> None:
        why = self.send_guard()
        self.send_button.setEnabled(not why)
        self.send_label.setText(why if why else "Ready: the trajectory passed the simulated checks.")

    def _send(self) -> None:
        why = self.send_guard()
        if why:
            self.send_label.setText(why)
            return
        r = self._run
        q = QtWidgets.QMessageBox.question(
            self, "Send to robot",
            f"Stream the reproduction {self._run_path.name if self._run_path else ''} ({r.t_s[-1]:.1f} s) to the robot "
            f"({'the virtual KRC' if self.rig.kind == 'simulated' else 'FRI UDP port ' + str(self.rig.fri_port)}) in joint position "
            f"control? It stops if e_rcm exceeds {self.bridge.protocol.rcm.max_error_mm} mm.",
        )
        if q != QtWidgets.QMessageBox.StandardButton.Yes:
            return
        from study.devices.fri.stream import rcm_error_function, stream_joint_trajectory

        proto = self.bridge.protocol
        q_rad = np.asarray(r.q, dtype=float)
        period = float(np.median(np.diff(r.t_s))) if len(r.t_s) > 1 else proto.robot.control_period_ms / 1000.0
        err = rcm_error_function(proto.rcm.point_mm, proto.tool.shaft_length_mm / 1000.0)
        rig = self.rig

        def work() -> Any:
            port = rig.robot_port_for_use()
            return stream_joint_trajectory(q_rad, period, port, rcm_error_mm=err, max_rcm_error_mm=proto.rcm.max_error_mm)

        self.send_label.setText("Streaming to the robot...")
        self.bridge.job_finished.connect(self._sent)
        self.bridge.run_job("send to robot", work)

    def _sent(self, name: str, summary: Any) -> None:
        if name != "send to robot":
            return
        self.bridge.job_finished.disconnect(self._sent)
        self.send_label.setText(
            f"Robot: {'completed' if summary.completed else 'stopped'} ({summary.stop_reason}); {summary.n_commanded} samples commanded, "
            f"max measured e_rcm {_fmt(summary.max_rcm_error_mm, 'mm')}"
        )


def _tube_xy(mean: np.ndarray, cov: np.ndarray, k: float = 2.0) -> np.ndarray:
    """Closed outline (x-y) of the mean +- k sigma across the path, for drawing; shape (2m + 1, 2)."""
    d = np.gradient(mean[:, :2], axis=0)
    n = np.column_stack([-d[:, 1], d[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    var = np.einsum("ni,nij,nj->n", n, cov[:, :2, :2], n)
    off = n * (k * np.sqrt(np.maximum(var, 0.0)))[:, None]
    left, right = mean[:, :2] + off, mean[:, :2] - off
    return np.vstack([left, right[::-1], left[:1]])


# --------------------------------------------------------------------------------------------- Log
class LogPage(_Page):
    """The session log, one line per record, as it grows."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.text = QtWidgets.QPlainTextEdit()
        self.text.setReadOnly(True)
        font = QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont)
        self.text.setFont(font)
        self.path_label = QtWidgets.QLabel()
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(_title("Session log"))
        layout.addWidget(self.path_label)
        layout.addWidget(self.text, 1)
        bridge.event.connect(self._append)
        self._shown = -1
        self._last_seq = 0
        self.refresh()

    @staticmethod
    def value(v: Any, width: int = 110) -> str:
        """A log value, short: numbers to 4 significant digits, long lists counted, nested records cut."""
        if isinstance(v, bool) or v is None:
            return str(v)
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, list):
            if len(v) > 4 and all(isinstance(x, dict) for x in v):
                return f"[{len(v)} items]"
            text = "[" + ", ".join(LogPage.value(x, 40) for x in v) + "]"
        elif isinstance(v, dict):
            text = "{" + ", ".join(f"{k}: {LogPage.value(x, 60)}" for k, x in v.items()) + "}"
        else:
            text = str(v)
        return text if len(text) <= width else text[: width - 3] + "..."

    @staticmethod
    def line(r: dict[str, Any]) -> str:
        skip = {"format_version", "seq", "time_utc", "monotonic_s", "event"}
        rest = ", ".join(f"{k}={LogPage.value(v)}" for k, v in r.items() if k not in skip and v not in (None, "", [], {}))
        return f"{r.get('seq', ''):>4} {str(r.get('time_utc', ''))[11:19]} {r.get('event', ''):<18} {rest}"

    def refresh(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            self.path_label.setText("No session open.")
            return
        self.path_label.setText(str(runner.log.path))
        records = runner.log.records()
        if self._shown != id(runner):
            self.text.setPlainText("\n".join(self.line(r) for r in records))
            self.text.moveCursor(QtGui.QTextCursor.MoveOperation.End)
            self._shown = id(runner)
            self._last_seq = max((int(r.get("seq", 0)) for r in records), default=0)

    def _append(self, ev: Any) -> None:
        seq = int(ev.record.get("seq", 0))
        if self._shown == id(self.bridge.runner) and seq > self._last_seq:  # events queued before the page read the log
            self.text.appendPlainText(self.line(ev.record))  # appending keeps the view at the newest line
            self._last_seq = seq
