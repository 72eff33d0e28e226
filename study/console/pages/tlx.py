"""The NASA-TLX page: opens the questionnaire for the participant (a separate full-screen window), shows the result.

The stored questionnaire is read back and validated with :func:`study.questionnaires.read_tlx_record`.
"""

from __future__ import annotations

from typing import Any

from PySide6 import QtCore, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages._base import Page, fmt, title
from study.data import read_json
from study.errors import StudyError
from study.questionnaires import SUBSCALES, read_tlx_record
from study.session import EventKind, SessionState
from study.session.progress import last_record

__all__ = ["TlxPage"]


class TlxPage(Page):
    """Opens the NASA-TLX for the participant (a separate full-screen window) and shows the result."""

    form_opened = QtCore.Signal(object)

    def __init__(
        self, bridge: SessionBridge, *, full_screen: bool = True, parent: QtWidgets.QWidget | None = None
    ) -> None:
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
        layout.addWidget(title("NASA-TLX"))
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
        in_q = st is not None and st.state is SessionState.QUESTIONNAIRE
        step = st.step if st is not None else None
        idle = self.bridge.busy is None
        synthetic = runner is not None and runner.participant.synthetic
        self.open_button.setEnabled(in_q and idle)
        self.sim_button.setVisible(synthetic and self.bridge.tlx_answered_by_provider)
        self.sim_button.setEnabled(in_q and idle)
        if in_q and step is not None:
            self.info.setText(
                f"The participant now rates the workload of <b>{step.modality}</b>: six scales, then 15 pairwise "
                "comparisons (weighted TLX), in a separate full-screen window. No answer is pre-selected."
            )
        else:
            self.info.setText("The NASA-TLX follows the last repetition of each modality.")
        self._show_last()

    def _show_last(self) -> None:
        if self.bridge.runner is None:
            self.result.setRowCount(0)
            self.result_label.setText("")
            return
        last = last_record(self.bridge.log_records(), EventKind.TLX_SAVED)
        if last is None:
            self.result.setRowCount(0)
            self.result_label.setText("No questionnaire stored yet in this session.")
            return
        where = str(last["path"])
        try:
            scores = read_tlx_record(read_json(self.bridge.data_root / where), where=where)
        except StudyError as exc:
            self.result_label.setText(str(exc))
            return
        self.result_label.setText(
            f"Stored {where}: raw TLX {fmt(scores.raw, digits=1)}, weighted {fmt(scores.weighted, digits=1)} (0-100)"
        )
        items = list(scores.ratings)
        self.result.setRowCount(len(items))
        for r, k in enumerate(items):
            heading = next((x.title for x in SUBSCALES if x.id == k), k)
            weight = scores.weights[k] if scores.weights is not None else "-"
            adjusted = fmt(scores.adjusted[k]) if scores.adjusted is not None else fmt(None)
            for c, v in enumerate((f"{k} ({heading})", scores.ratings[k], weight, adjusted)):
                self.result.setItem(r, c, QtWidgets.QTableWidgetItem(str(v)))
        self.result.resizeColumnsToContents()
