"""The Demonstration page: the current modality and repetition, start/stop/discard, the live tool tip over the contour.

The live view follows the growing ``demo-<k>.tsv`` (:class:`~study.console.tail.DemoTail`); in M2 the
RCM verdict comes from the AR stage (the rig's recorder), in M1 the joints from the recorder's
joint columns.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from study.console.bridge import Job, SessionBridge
from study.console.pages._base import CONTOUR_PEN, TIP_PEN, Page, fmt, plot, title
from study.console.rig import ConsoleRig
from study.console.tail import DemoTail
from study.errors import StudyError
from study.robot.kinematics import POSITION_LIMITS_RAD
from study.session import EventKind, SessionEvent, SessionState, StepKind

__all__ = ["DemoPage"]

log = logging.getLogger(__name__)


class DemoPage(Page):
    """The current modality and repetition, start/stop/discard, the live tool tip over the contour."""

    def __init__(
        self,
        bridge: SessionBridge,
        rig: ConsoleRig,
        *,
        with_hologram: bool = True,
        parent: QtWidgets.QWidget | None = None,
    ) -> None:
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
        self.top = plot("Top view (x-y in {B})", "x (mm)", "y (mm)")
        self.side = plot("Side view (x-z in {B})", "x (mm)", "z (mm)")
        self.top.setAspectLocked(True)
        self.top.addLegend(offset=(5, 5))
        self.top.plot(contour[:, 0], contour[:, 1], pen=CONTOUR_PEN, name="reference contour")
        self.side.plot(contour[:, 0], contour[:, 2], pen=CONTOUR_PEN)
        self.top.plot(
            [contour[0, 0]],
            [contour[0, 1]],
            pen=None,
            symbol="o",
            symbolBrush=(220, 30, 30),
            symbolSize=11,
            name="start",
        )
        self.top.plot(
            [contour[-1, 0]],
            [contour[-1, 1]],
            pen=None,
            symbol="o",
            symbolBrush=(255, 255, 255),
            symbolPen="k",
            symbolSize=11,
            name="end",
        )
        self.side.plot([rcm[0]], [rcm[2]], pen=None, symbol="t", symbolBrush=(240, 190, 20), symbolSize=13)
        label = pg.TextItem("RCM port", color=(150, 110, 0), anchor=(0, 0.5))
        label.setPos(rcm[0] + 4, rcm[2])
        self.side.addItem(label)
        self.top_curve = self.top.plot([], [], pen=TIP_PEN, name="tool tip", connect="finite")
        self.side_curve = self.side.plot([], [], pen=TIP_PEN, connect="finite")
        self.top_dot = self.top.plot([], [], pen=None, symbol="o", symbolBrush=(20, 90, 200), symbolSize=9)
        self.side_dot = self.side.plot([], [], pen=None, symbol="o", symbolBrush=(20, 90, 200), symbolSize=9)
        pad = 25.0
        self.top.setRange(
            xRange=(contour[:, 0].min() - pad, contour[:, 0].max() + pad),
            yRange=(contour[:, 1].min() - pad, contour[:, 1].max() + pad),
        )
        self.side.setRange(
            xRange=(contour[:, 0].min() - pad, contour[:, 0].max() + pad),
            yRange=(contour[:, 2].min() - 30, rcm[2] + 20),
        )

        # M1: joints against their limits
        self.joints = pg.PlotWidget(title="Joint positions / limits (M1)")
        self.joints.setMinimumSize(220, 200)
        self.joints.setXRange(-1.05, 1.05)
        self.joints.setYRange(0.3, 7.7)
        self.joints.setLabel("bottom", "q / limit")
        self.joints.getAxis("left").setTicks([[(i + 1, f"q{i + 1}") for i in range(7)]])
        self.joint_bars = pg.BarGraphItem(
            x0=np.zeros(7), y=np.arange(1, 8), height=0.6, width=np.zeros(7), brush=(90, 150, 90)
        )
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
                from study.ar.receiver import HologramScene
                from study.console.hologram import HologramWidget

                self.hologram = HologramWidget(HologramScene(bridge.protocol.probe.shaft_length_mm))
                self.hologram.setMinimumSize(320, 260)
            except Exception as exc:  # no OpenGL (e.g. offscreen): the 2D views remain
                log.warning("hologram view not available: %s", exc)
                self.hologram_note.setText(
                    f"3D hologram view not available here ({exc}); the 2D views show the tool tip."
                )
        else:
            self.hologram_note.setText(
                "3D hologram view switched off (no OpenGL here); the 2D views show the tool tip."
            )

        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(title("Demonstration"))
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
        bridge.job_failed.connect(self._job_failed)
        self.refresh()

    def _job_failed(self, job: Job, message: str) -> None:
        if job.is_demo:
            self.message.setText(f"<font color='#b00'>{job}: {message}</font>")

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
        reason, ok = QtWidgets.QInputDialog.getText(
            self, "Discard demonstration", "Why is this demonstration discarded? (kept on disk, flagged)"
        )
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
        self.feasible_label.setStyleSheet(
            "QLabel { font-size: 14px; font-weight: bold; padding: 4px; background: #dddddd; }"
        )

    def _on_event(self, ev: SessionEvent) -> None:
        if ev.kind is EventKind.STEP_STARTED and ev.step is not None and ev.step.kind is StepKind.DEMOS:
            self.clear_live()
            return
        d = ev.demo
        if d is None:
            return
        if ev.kind is EventKind.DEMO_STARTED:
            self.tail = DemoTail(self.bridge.data_root / d.path)
            self.message.setText(f"Recording demo {d.demo} (repetition {d.repetition}) to {d.path}")
            if (
                self.hologram is not None
                and self.rig.server is not None
                and "tracker" in self.bridge.protocol.modality(d.modality).devices
            ):
                if self.hologram.client is None:
                    self.hologram.connect_to("127.0.0.1", self.rig.server.port)
        elif ev.kind is EventKind.DEMO_COMPLETED:
            self.message.setText(
                f"Demo {d.demo} accepted as repetition {d.repetition}: {d.n_rows} rows, {d.n_invalid} invalid."
            )
        elif ev.kind is EventKind.DEMO_DISCARDED:
            self.message.setText(
                f"Demo {d.demo} discarded ({d.reason}); it stays on disk, flagged. The repetition is recorded again."
            )
        elif ev.kind is EventKind.DEMO_FAILED:
            self.message.setText(
                f"<font color='#b00'><b>Demo {d.demo} failed</b>: {d.error}. The rows recorded so far are on disk "
                "(flagged); completed demos are kept. Check the device, then start the repetition again.</font>"
            )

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
        rate = fmt(s.rate_hz, "Hz", 0) if recording else "stopped"
        self.live_label.setText(
            f"rate {rate} | valid (last second) {valid} | rows {s.n_rows} "
            f"({s.n_invalid} invalid) | t {fmt(s.elapsed_s, 's', 1)}"
        )
        modality = self._modality()
        if modality is not None and "tracker" in modality.devices:
            live = self.rig.live.latest if self.rig.live is not None else None
            status = live.status if (live is not None and recording) else None
            if status is None and math.isfinite(s.feasible):
                status = "feasible" if s.feasible > 0.5 else "infeasible"
            colour = (
                "#9be59b" if status == "feasible" else ("#dddddd" if status in (None, "probe_missing") else "#f4a9a0")
            )
            self.feasible_label.setText(f"RCM configuration: {status or 'no frame yet'}")
            self.feasible_label.setStyleSheet(
                f"QLabel {{ font-size: 14px; font-weight: bold; padding: 4px; background: {colour}; }}"
            )
        if s.joints_rad is not None:
            frac = np.clip(s.joints_rad / POSITION_LIMITS_RAD, -1.2, 1.2)
            brushes = [pg.mkBrush(220, 60, 40) if abs(f) > 0.9 else pg.mkBrush(90, 150, 90) for f in frac]
            self.joint_bars.setOpts(x0=np.minimum(frac, 0), width=np.abs(frac), brushes=brushes)
            self.joints.setVisible(True)
            self.joints_note.setText("Bars: joint position over its limit (red beyond 90 %).")
        elif modality is not None and "robot" in modality.devices:
            self.joints.setVisible(False)
            self.joints_note.setText(
                "Joint positions against their limits appear here when the recorder writes joint columns "
                "(the FRI recorder does); this recorder writes the tip only."
            )

    def refresh(self) -> None:
        st = self.status()
        modality = self._modality()
        busy = self.bridge.busy is not None
        state = st.state if st else None
        if st is None or modality is None:
            self.header.setText(
                "No demonstration step now."
                + (
                    f" Session state: {st.state.value}, step {st.step_id}."
                    if st
                    else " Open a session on the Start page."
                )
            )
            for b in (self.start_button, self.stop_button, self.discard_button, self.next_button):
                b.setEnabled(False)
            self.m1_box.setVisible(False)
            self.m2_box.setVisible(False)
            self.feasible_label.setVisible(False)
            return
        n, reps = st.accepted[modality.id], st.repetitions[modality.id]
        recording = state is SessionState.RECORDING
        if state is SessionState.PAUSED:
            now = f"{n} of {reps} accepted - <b>paused</b> (continue with Pause / continue in the toolbar)"
        elif recording:
            now = f"repetition <b>{n + 1} of {reps}</b> - <font color=#b00><b>RECORDING</b></font>"
        elif n < reps:
            now = f"{n} of {reps} accepted - next: repetition <b>{n + 1}</b> (press Start or space)"
        else:
            now = f"all <b>{reps}</b> repetitions accepted - continue to the questionnaire"
        self.header.setText(
            f"<span style='font-size:16px'><b>{modality.id}</b> "
            f"({modality.name}): {now}</span><br>{modality.description}"
        )
        ready = state is SessionState.READY
        self.start_button.setEnabled(ready and n < reps and not busy)
        self.stop_button.setEnabled(recording and not busy)
        self.discard_button.setEnabled((recording or (ready and n > 0)) and not busy)
        self.next_button.setEnabled(ready and n >= reps and not busy)
        m2 = "tracker" in modality.devices
        self.m2_box.setVisible(m2)
        self.m1_box.setVisible(not m2)
        self.feasible_label.setVisible(m2)
