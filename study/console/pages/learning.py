"""The Learning & reproduction page: GMR over the demos with its tube, the simulated reproduction (e_tra,
e_rcm), its replay, and *Send to robot...* (the *Review* mode); shared control of a simulated
reproduction (the *Adjust* mode, :mod:`study.console.pages.adjust`).

What is drawn comes from :mod:`study.session.review` (the learned trajectory and its tube, the newest
run of a modality, its replay video); whether and what is sent to the robot from
:class:`study.session.send.RobotSend`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from study.console.bridge import Job, JobKind, SessionBridge
from study.console.pages._base import CONTOUR_PEN, DEMO_PEN, GMR_PEN, RUN_PEN, Page, plot, title
from study.console.pages.adjust import AdjustPanel
from study.console.rig import ConsoleRig
from study.data import read_demo
from study.errors import StudyError
from study.robot.runfile import read_run
from study.session import SessionState, StepKind
from study.session.review import load_learned, newest_run, replay_video
from study.session.send import RobotSend, describe_stream

__all__ = ["LearningPage"]


class LearningPage(Page):
    """GMR over the demos with its tube, the simulated reproduction (e_tra, e_rcm), its replay, send to robot."""

    def __init__(self, bridge: SessionBridge, rig: ConsoleRig, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.rig = rig
        self.sender = RobotSend(bridge.protocol, rig)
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
        self.gmr_plot = plot("GMR: demos, X_d, 2-sigma tube (x-y)", "x (mm)", "y (mm)")
        self.gmr_plot.setAspectLocked(True)
        self.gmr_plot.addLegend(offset=(5, 5))
        self.err_plot = plot("Reproduction errors (eq. 17)", "t (s)", "error (mm, log scale)")
        self.err_plot.setLogMode(y=True)
        self.err_plot.addLegend(offset=(5, 5))
        self.rcm_line = pg.InfiniteLine(
            pos=np.log10(bridge.protocol.rcm.max_error_mm),
            angle=0,
            pen=pg.mkPen((200, 30, 30), width=1, style=QtCore.Qt.PenStyle.DashLine),
            label=f"e_rcm limit {bridge.protocol.rcm.max_error_mm:g} mm",
            labelOpts={"position": 0.8, "color": (200, 30, 30)},
        )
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

        self.review_button = QtWidgets.QPushButton("Review")
        self.adjust_button = QtWidgets.QPushButton("Adjust")
        self.modes = QtWidgets.QButtonGroup(self)
        for i, b in enumerate((self.review_button, self.adjust_button)):
            b.setCheckable(True)
            self.modes.addButton(b, i)
        self.review_button.setChecked(True)
        self.modes.idClicked.connect(self.set_mode)
        self.adjust = AdjustPanel(bridge)
        self._adjust_shown_for: str | None = None

        layout = QtWidgets.QVBoxLayout(self)
        head = QtWidgets.QHBoxLayout()
        head.addWidget(title("Learning and reproduction"), 1)
        head.addWidget(self.review_button)
        head.addWidget(self.adjust_button)
        layout.addLayout(head)
        layout.addWidget(self.info)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.run_button)
        row.addWidget(self.progress, 1)
        self.which_label = QtWidgets.QLabel("show modality:")
        row.addWidget(self.which_label)
        row.addWidget(self.which)
        layout.addLayout(row)
        review = QtWidgets.QWidget()
        layout_review = QtWidgets.QVBoxLayout(review)
        layout_review.setContentsMargins(0, 0, 0, 0)
        self.stack = QtWidgets.QStackedWidget()
        self.stack.addWidget(review)
        self.stack.addWidget(self.adjust)
        layout.addWidget(self.stack, 1)
        self.video = QtWidgets.QLabel()
        self.video.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.video.setVisible(False)
        self._movie: QtGui.QMovie | None = None
        plots = QtWidgets.QHBoxLayout()
        plots.addWidget(self.gmr_plot, 1)
        plots.addWidget(self.err_plot, 1)
        plots.addWidget(self.video)
        layout_review.addLayout(plots, 1)
        rep = QtWidgets.QHBoxLayout()
        rep.addWidget(self.play_button)
        rep.addWidget(self.slider, 1)
        rep.addWidget(self.replay_label)
        layout_review.addLayout(rep)
        send = QtWidgets.QHBoxLayout()
        send.addWidget(self.clear_box)
        send.addWidget(self.send_button)
        send.addWidget(self.send_label, 1)
        layout_review.addLayout(send)
        bridge.job_finished.connect(self._job_done)
        bridge.job_failed.connect(self._job_failed)
        self.refresh()

    @property
    def mode(self) -> str:
        """``"review"`` or ``"adjust"``."""
        return ("review", "adjust")[self.stack.currentIndex()]

    def set_mode(self, mode: int | str) -> None:
        """Show the Review (0, ``"review"``) or the Adjust (1, ``"adjust"``) mode.

        A shared-control run keeps running in the Review mode (it is the simulated arm's, not the view's).
        """
        i = ("review", "adjust").index(mode) if isinstance(mode, str) else int(mode)
        self.modes.button(i).setChecked(True)
        self.stack.setCurrentIndex(i)
        self.which.setVisible(i == 0)  # the Adjust mode has its own choice of modality
        self.which_label.setVisible(i == 0)

    def refresh(self) -> None:
        st = self.status()
        step = st.step if st is not None else None
        job = self.bridge.busy
        kinds = (StepKind.LEARNING, StepKind.REPRODUCTION, StepKind.SHARED)
        busy = job is not None and job.advances(*kinds)
        self.progress.setVisible(busy)
        runs_here = step is not None and step.kind in kinds
        self.run_button.setEnabled(runs_here and job is None)
        if runs_here:
            what = {
                StepKind.LEARNING: "Learn X_d by GMM/GMR (eqs. 6-11) from the accepted demos of",
                StepKind.REPRODUCTION: "Reproduce in simulation, under the RCM (eqs. 13-15), the trajectory"
                " learned from",
                StepKind.SHARED: "Run the shared-control condition (the simulated operator adjusts the reproduction;"
                " the Adjust mode lets you do it by hand) of",
            }[step.kind]
            self.run_button.setText(f"Run {step.kind.value} ({step.modality})")
            self.info.setText(f"{what} <b>{step.modality}</b>.")
            if step.kind is StepKind.SHARED:
                if self._adjust_shown_for != step.id:  # once per step: the operator may go back to Review
                    self._adjust_shown_for = step.id
                    self.set_mode("adjust")
            elif self.which.currentText() != step.modality:
                self.which.setCurrentText(step.modality)
        elif st is not None and st.state is SessionState.COMPLETED:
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

    def _job_done(self, job: Job, out: object) -> None:
        if job.kind is JobKind.SEND_TO_ROBOT:
            self.send_label.setText(describe_stream(out))
        elif job.advances(StepKind.LEARNING, StepKind.REPRODUCTION) and self.isVisible():
            self.load()

    def _job_failed(self, job: Job, message: str) -> None:
        if job.kind is JobKind.SEND_TO_ROBOT or job.advances(StepKind.LEARNING, StepKind.REPRODUCTION):
            self.info.setText(f"<font color='#b00'>{job}: {message}</font>")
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
            self.gmr_plot.plot(
                pts[:, 0], pts[:, 1], pen=DEMO_PEN, name="accepted demos" if i == 0 else None, connect="finite"
            )
        learned = load_learned(root, pid, m)
        if learned is not None:
            outline, mean = learned.tube_xy, learned.mean_mm
            self.gmr_plot.plot(
                outline[:, 0],
                outline[:, 1],
                pen=pg.mkPen((190, 40, 160, 160), width=1),
                fillLevel=None,
                brush=None,
                name="2-sigma tube (x-y)",
            )
            self.gmr_plot.plot(mean[:, 0], mean[:, 1], pen=GMR_PEN, name="GMR mean X_d")
        run_path = newest_run(root, pid, m)
        if run_path is not None:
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
            self.err_plot.plot(
                r.t_s,
                np.maximum(r.e_tra_mm, floor),
                pen=pg.mkPen((20, 90, 200), width=2),
                name=f"e_tra (max {np.nanmax(r.e_tra_mm):.3g} mm)",
            )
            self.err_plot.plot(
                r.t_s,
                np.maximum(r.e_rcm_mm, floor),
                pen=pg.mkPen((230, 120, 20), width=2),
                name=f"e_rcm (max {np.nanmax(r.e_rcm_mm):.3g} mm)",
            )
            self.replay_tip = self.gmr_plot.plot(
                [], [], pen=None, symbol="o", symbolBrush=(230, 120, 20), symbolSize=12
            )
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
        path = replay_video(self._run.meta, self._run_path) if self._run is not None else None
        if self._movie is not None:
            self._movie.stop()
            self._movie = None
        if path is None:
            self.video.setVisible(False)
            return
        self._movie = QtGui.QMovie(str(path))
        self.video.setMovie(self._movie)
        self.video.setToolTip(f"{path.name}: the reproduction replayed in the simulated scene")
        self.video.setVisible(True)
        self._movie.start()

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
        """Why "send to robot" is not allowed now (empty if it is): :meth:`study.session.send.RobotSend.gate`."""
        return self.sender.gate(self._run, busy=self.bridge.busy, workspace_clear=self.clear_box.isChecked()).message

    def _update_send(self) -> None:
        why = self.send_guard()
        self.send_button.setEnabled(not why)
        self.send_label.setText(why if why else "Ready: the trajectory passed the simulated checks.")

    def _send(self) -> None:
        why = self.send_guard()
        if why:
            self.send_label.setText(why)
            return
        plan = self.sender.plan(self._run, self._run_path)
        q = QtWidgets.QMessageBox.question(self, "Send to robot", plan.question())
        if q != QtWidgets.QMessageBox.StandardButton.Yes:
            return
        self.send_label.setText("Streaming to the robot...")
        self.bridge.run_job(Job(JobKind.SEND_TO_ROBOT), self.sender.job(plan))
