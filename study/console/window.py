"""The console's main window: a page list (Start, Devices, Calibration, Demonstration, NASA-TLX,
Learning & reproduction, Session log) over one :class:`~study.console.bridge.SessionBridge`."""

from __future__ import annotations

import logging
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages import CalibrationPage, DemoPage, DevicesPage, LearningPage, LogPage, StartPage, TlxPage
from study.console.rig import ConsoleRig
from study.session import EventKind, SessionEvent, SessionState, StepKind

__all__ = ["MainWindow", "PAGES"]

log = logging.getLogger(__name__)

PAGES = ("Start", "Devices", "Calibration", "Demonstration", "NASA-TLX", "Learning & reproduction", "Session log")
_STEP_PAGE = {
    StepKind.CALIBRATION: "Calibration",
    StepKind.DEMOS: "Demonstration",
    StepKind.TLX: "NASA-TLX",
    StepKind.LEARNING: "Learning & reproduction",
    StepKind.REPRODUCTION: "Learning & reproduction",
    StepKind.SHARED: "Learning & reproduction",  # its Adjust mode
}


class MainWindow(QtWidgets.QMainWindow):
    """The operator's window.

    Parameters
    ----------
    bridge : SessionBridge
    rig : ConsoleRig
    with_hologram : bool
        Embed the 3D hologram view on the demonstration page (needs OpenGL).
    full_screen_tlx : bool
        Show the participant's NASA-TLX full-screen (False in tests).
    follow_steps : bool
        Switch to the page of each new step of the session.
    """

    def __init__(
        self,
        bridge: SessionBridge,
        rig: ConsoleRig,
        *,
        with_hologram: bool = True,
        full_screen_tlx: bool = True,
        follow_steps: bool = True,
    ) -> None:
        super().__init__()
        self.bridge = bridge
        self.rig = rig
        self.follow_steps = follow_steps
        self.setWindowTitle(f"Study console - {bridge.protocol.name}")
        self.start = StartPage(bridge)
        self.devices = DevicesPage(bridge, rig)
        self.calibration = CalibrationPage(bridge)
        self.demo = DemoPage(bridge, rig, with_hologram=with_hologram)
        self.tlx = TlxPage(bridge, full_screen=full_screen_tlx)
        self.learning = LearningPage(bridge, rig)
        self.log_page = LogPage(bridge)
        self.pages: dict[str, QtWidgets.QWidget] = dict(
            zip(PAGES, (self.start, self.devices, self.calibration, self.demo, self.tlx, self.learning, self.log_page))
        )
        self.nav = QtWidgets.QListWidget()
        self.nav.addItems(list(PAGES))
        self.nav.setFixedWidth(230)
        self.nav.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.nav.setFocusPolicy(QtCore.Qt.FocusPolicy.NoFocus)
        self.nav.setStyleSheet("QListWidget { font-size: 14px; } QListWidget::item { padding: 8px; }")
        self.stack = QtWidgets.QStackedWidget()
        for page in self.pages.values():
            self.stack.addWidget(page)
        self.nav.currentRowChanged.connect(self._page_changed)
        central = QtWidgets.QWidget()
        layout = QtWidgets.QHBoxLayout(central)
        layout.addWidget(self.nav)
        layout.addWidget(self.stack, 1)
        self.setCentralWidget(central)
        self.state_label = QtWidgets.QLabel()
        self.statusBar().addPermanentWidget(self.state_label)
        self.abort_action = QtGui.QAction("Abort session...", self)
        self.abort_action.triggered.connect(self._abort)
        self.pause_action = QtGui.QAction("Pause / continue", self)
        self.pause_action.triggered.connect(self._pause)
        bar = self.addToolBar("Session")
        bar.setMovable(False)
        bar.addAction(self.pause_action)
        bar.addAction(self.abort_action)
        bridge.event.connect(self._on_event)
        bridge.runner_changed.connect(self._update_state)
        bridge.busy_changed.connect(lambda _job: self._update_state())
        bridge.job_failed.connect(self._on_failed)
        self.nav.setCurrentRow(0)
        self.resize(1400, 860)
        self._update_state()

    def _page_changed(self, row: int) -> None:
        self.stack.setCurrentIndex(row)
        self.stack.currentWidget().setFocus()  # the demonstration page's space bar needs the focus inside it

    def show_page(self, name: str) -> None:
        self.nav.setCurrentRow(PAGES.index(name))

    @property
    def current_page(self) -> str:
        return PAGES[self.stack.currentIndex()]

    def prompt_resume(self) -> bool:
        """Offer to resume an interrupted session (at launch); True if one was resumed."""
        waiting = self.start.interrupted()
        if not waiting:
            return False
        pid = waiting[0]
        q = QtWidgets.QMessageBox.question(
            self,
            "Interrupted session",
            f"{pid} has an interrupted "
            f"session{' (and ' + str(len(waiting) - 1) + ' more)' if len(waiting) > 1 else ''}. Resume it "
            "now at its first incomplete step? Recordings cut by the interruption are kept and flagged.",
        )
        if q != QtWidgets.QMessageBox.StandardButton.Yes:
            return False
        self.start.select(pid)
        self.start._resume(ask=False)
        return self.bridge.runner is not None

    def _on_event(self, ev: SessionEvent) -> None:
        if ev.kind is EventKind.STEP_STARTED and self.follow_steps and ev.step is not None:
            self.show_page(_STEP_PAGE[ev.step.kind])
        self._update_state()

    def _on_failed(self, job: Any, message: str) -> None:
        self.statusBar().showMessage(f"{job}: {message}", 15000)

    def _update_state(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            self.state_label.setText("no session")
        else:
            st = self.bridge.status()
            busy = f" | working: {self.bridge.busy}" if self.bridge.busy is not None else ""
            if self.bridge.review.waiting is not None:
                busy = " | calibration results wait for Accept or Redo"
            state, step = (st.state.value, st.step_id) if st is not None else ("-", None)
            self.state_label.setText(f"{runner.participant_id} | {state} | {step or '-'}{busy}")
        self.abort_action.setEnabled(
            runner is not None and runner.state not in (SessionState.COMPLETED, SessionState.ABORTED)
        )

    def _pause(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            return
        if self.bridge.busy is not None:
            self.statusBar().showMessage(f"wait until '{self.bridge.busy}' has finished before pausing", 10000)
            return
        try:
            if runner.state is SessionState.PAUSED:
                self.bridge.unpause()
            else:
                self.bridge.pause("operator")
        except Exception as exc:
            self.statusBar().showMessage(str(exc), 10000)

    def _abort(self) -> None:
        reason, ok = QtWidgets.QInputDialog.getText(
            self, "Abort session", "Why is the session aborted? (written to the log)"
        )
        if ok and reason.strip():
            self.bridge.abort(reason.strip())

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802
        runner = self.bridge.runner
        if (
            runner is not None
            and runner.state is SessionState.RECORDING
            and self.isVisible()
            and not getattr(self, "_close_confirmed", False)
        ):
            q = QtWidgets.QMessageBox.question(
                self,
                "Close during a recording",
                "A demonstration is being recorded. Close anyway? The partial recording stays on disk, flagged, every "
                "completed demonstration is kept, and the session can be resumed later.",
            )
            if q != QtWidgets.QMessageBox.StandardButton.Yes:
                event.ignore()
                return
        done = self.bridge.shutdown()
        if done:
            log.warning("%s", done)
        if self.demo.hologram is not None:
            self.demo.hologram.disconnect_stream()
        self.rig.stop()
        super().closeEvent(event)
