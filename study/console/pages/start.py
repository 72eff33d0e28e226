"""The Start page: the study folder and protocol; enrol or pick a participant; start or resume their session."""

from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages._base import Page, title
from study.errors import StudyError
from study.session import ParticipantRegistry, ProgressState, SessionProgress, SessionState, session_progress

__all__ = ["StartPage"]


class StartPage(Page):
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
        self.table.setHorizontalHeaderLabels(
            ["participant", "age", "sex", "hand", "consent", "order", "synthetic", "session"]
        )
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
        layout.addWidget(title("Start"))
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
        folder = QtWidgets.QFileDialog.getExistingDirectory(
            self, "Study folder (the data root holding participants.tsv)", str(self.bridge.data_root)
        )
        if folder:
            self.set_data_root(Path(folder))

    def set_data_root(self, root: Path) -> None:
        if self.bridge.state in (SessionState.RECORDING,):
            self._error("Study folder", "a demonstration is being recorded: stop it before changing the study folder")
            return
        self.bridge.close_session()
        self.bridge.data_root = Path(root)
        self.refresh()

    def progress(self, participant_id: str) -> SessionProgress:
        """How far the participant's session is (:func:`study.session.session_progress`)."""
        return session_progress(self.bridge.data_root, participant_id)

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
            cells = [
                p.participant_id,
                "n/a" if p.age is None else str(p.age),
                p.sex,
                p.handedness,
                "yes" if p.consent else "no",
                ",".join(p.modality_order),
                "yes" if p.synthetic else "no",
                self.progress(p.participant_id).text,
            ]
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
            st = self.bridge.status()
            state, step = (st.state.value, st.step_id) if st is not None else ("-", None)
            self.session_label.setText(
                f"Open session: <b>{runner.participant_id}</b>, state <b>{state}</b>, step {step or '-'}"
            )
        else:
            self.session_label.setText("No session open.")

    def _update_enrol(self) -> None:
        self.enrol_button.setEnabled(self.consent.isChecked())
        self.enrol_button.setToolTip(
            "" if self.consent.isChecked() else "tick the consent box first: no session starts without consent"
        )

    def _selection_changed(self) -> None:
        pid = self.selected_id()
        open_ = self.bridge.runner is not None and self.bridge.state not in (
            SessionState.COMPLETED,
            SessionState.ABORTED,
        )
        if pid is None:
            self.start_button.setEnabled(False)
            self.resume_button.setEnabled(False)
            return
        progress = self.progress(pid)
        p = next((x for x in self.registry.all() if x.participant_id == pid), None)
        consent = bool(p and p.consent)
        self.selected_label.setText(
            f"<b>{pid}</b>: modality order <b>{','.join(p.modality_order) if p else '?'}</b>; "
            f"session {progress.state.value}"
            + ("" if consent else " - <font color='#b00'>no consent recorded: no session step may run</font>")
        )
        self.start_button.setEnabled(consent and progress.state is ProgressState.NOT_STARTED and not open_)
        self.resume_button.setEnabled(consent and progress.resumable and not open_)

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
        progress = self.progress(pid)
        after_abort = progress.state is ProgressState.ABORTED
        if ask or after_abort:
            q = QtWidgets.QMessageBox.question(
                self,
                "Resume session",
                f"{pid} has an {progress.state.value} session ({progress.steps_done} "
                "steps done). Resume it at its first incomplete step?"
                + ("\nIt was aborted: resuming continues it anyway." if after_abort else ""),
            )
            if q != QtWidgets.QMessageBox.StandardButton.Yes:
                return
        try:
            found = self.bridge.open(pid, resume=True, after_abort=after_abort)
        except (StudyError, ValueError) as exc:
            self._error("Resume session", str(exc))
            return
        if found is not None:
            notes = [f"{p}: cut by the interruption, kept and flagged; recorded again" for p in found.interrupted]
            notes += [f"{p}: completed before the interruption, kept" for p in found.recovered]
            self.session_label.setText(
                "Resumed at " + str(found.first_step) + ("<br>" + "<br>".join(notes) if notes else "")
            )
        self.refresh()

    def interrupted(self) -> list[str]:
        """Participants whose session was interrupted (for the resume prompt at launch)."""
        try:
            return [
                p.participant_id
                for p in self.registry.all()
                if p.consent and self.progress(p.participant_id).state is ProgressState.INTERRUPTED
            ]
        except StudyError:
            return []
