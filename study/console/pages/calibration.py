"""The Calibration page: run the pivot, eye-to-hand and headset steps; their results against the thresholds.

The results and the verdicts come from :mod:`study.session.review` (``calibration.json`` read and
checked against the protocol); the accept-or-redo of results within the thresholds is the bridge's
:class:`~study.console.bridge.CalibrationReview`.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtGui, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages._base import Page, fmt, title
from study.data import calibration_path
from study.errors import StudyError
from study.session import SessionState, StepKind, StepStatus
from study.session.review import (
    HandEyeReview,
    HeadsetReview,
    PivotReview,
    SectionReview,
    calibration_rejection,
    review_calibration,
)

__all__ = ["CalibrationPage"]


class CalibrationPage(Page):
    """Run the pivot, eye-to-hand and headset registration steps; results against the thresholds."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        cal = bridge.protocol.calibration
        self.steps_label = QtWidgets.QLabel(
            f"1. <b>Pivot</b> calibration of the probe ({cal.pivot_poses} poses; "
            f"accept RMS &le; {cal.accept_pivot_rms_mm} mm)<br>"
            f"2. <b>Eye-to-hand</b> (AX = XB, eqs. 3-4; {cal.hand_eye_poses} robot poses, "
            f"{cal.validation_positions} validation positions; "
            f"accept median &le; {cal.accept_hand_eye_median_mm} mm)<br>"
            f"3. <b>Headset</b> registration (eq. 5; {cal.headset_points} points; "
            f"accept FRE &le; {cal.accept_headset_fre_mm} mm)"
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
        layout.addWidget(title("Calibration"))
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
        job = self.bridge.busy
        busy = job is not None and job.advances(StepKind.CALIBRATION) and not waiting
        self.progress.setVisible(busy)
        self.accept_button.setEnabled(waiting)
        self.redo_button.setEnabled(waiting)
        in_cal = st is not None and st.state is SessionState.CALIBRATION
        self.run_button.setEnabled(in_cal and job is None)
        if st is None:
            self.state_label.setText("No session open: start one on the Start page.")
            self.table.setRowCount(0)
            return
        done = st.steps.get(StepKind.CALIBRATION.value)
        rejected = calibration_rejection(self.bridge.log_records())
        if waiting:
            self.state_label.setText(
                "<b>Within the protocol's thresholds.</b> Look at the results "
                "below: <b>Accept</b> them, or <b>Redo</b> the calibration."
            )
        elif busy:
            self.state_label.setText("Running the calibration procedures...")
        elif done is StepStatus.COMPLETED:
            self.state_label.setText(
                "<font color='#070'><b>Accepted</b></font>: every step is "
                "within the protocol's thresholds; the session moved on."
            )
        elif done is StepStatus.SKIPPED:
            self.state_label.setText("Calibration was skipped in this setup (no calibration provider).")
        elif rejected:
            self.run_button.setText("Redo calibration")
            self.state_label.setText(
                f"<font color='#b00'><b>Not accepted</b></font>: {rejected}. Check the setup and redo it."
            )
        else:
            self.state_label.setText("Press 'Run calibration' to record and solve the three steps.")
        self._fill_table()

    def _fill_table(self) -> None:
        runner = self.bridge.runner
        self.table.setRowCount(0)
        if runner is None:
            return
        try:
            report = review_calibration(
                calibration_path(self.bridge.data_root, runner.participant_id), self.bridge.protocol
            )
        except StudyError as exc:
            self.state_label.setText(str(exc))
            return
        if report is None:
            return
        rows = [_row(s) for s in report.present]
        self.table.setRowCount(len(rows))
        for r, row in enumerate(rows):
            for c, value in enumerate(row):
                text = ("yes" if value else "NO") if c == 4 else str(value)
                item = QtWidgets.QTableWidgetItem(text)
                if c == 4:
                    item.setBackground(QtGui.QColor(190, 235, 190) if value else QtGui.QColor(245, 190, 180))
                self.table.setItem(r, c, item)
        self.table.resizeColumnsToContents()


def _row(s: SectionReview) -> tuple[str, str, str, str, bool | None]:
    """The table row of one section: step, result, error, threshold (as the procedure stored it), accepted."""
    if isinstance(s, PivotReview):
        return (
            s.section.label,
            f"tip in stylus {np.round(s.tip_in_stylus_mm, 2).tolist()} mm",
            f"RMS {fmt(s.rms_mm, 'mm', 3)}, max {fmt(s.max_mm, 'mm', 3)}",
            fmt(s.recorded_threshold_mm, "mm"),
            s.recorded_accepted,
        )
    if isinstance(s, HandEyeReview):
        return (
            s.section.label,
            f"{s.method}, {s.n_poses} poses, residual {fmt(s.residual_rms_mm, 'mm')}",
            f"validation median {fmt(s.validation_median_mm, 'mm')} "
            f"+- {fmt(s.validation_sd_mm, 'mm')} (n={s.validation_n})",
            fmt(s.recorded_threshold_mm, "mm"),
            s.recorded_accepted,
        )
    assert isinstance(s, HeadsetReview)
    threshold = s.recorded_threshold_mm if s.recorded_threshold_mm is not None else s.threshold_mm
    return (
        s.section.label,
        f"{s.n_points} points",
        f"FRE {fmt(s.fre_mm, 'mm')}, TRE {fmt(s.tre_mm, 'mm')}",
        fmt(threshold, "mm"),
        s.recorded_accepted,
    )
