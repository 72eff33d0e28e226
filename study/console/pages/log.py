"""The Session log page: ``session.jsonl``, one line per record (:func:`study.session.format_record`), as it grows."""

from __future__ import annotations

from PySide6 import QtGui, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages._base import Page, title
from study.session import SessionEvent, format_record

__all__ = ["LogPage"]


class LogPage(Page):
    """The session log, one line per record, as it grows."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.text = QtWidgets.QPlainTextEdit()
        self.text.setReadOnly(True)
        font = QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont)
        self.text.setFont(font)
        self.path_label = QtWidgets.QLabel()
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(title("Session log"))
        layout.addWidget(self.path_label)
        layout.addWidget(self.text, 1)
        bridge.event.connect(self._append)
        self._shown = -1
        self._last_seq = 0
        self.refresh()

    def refresh(self) -> None:
        runner = self.bridge.runner
        if runner is None:
            self.path_label.setText("No session open.")
            return
        self.path_label.setText(str(self.bridge.log_path))
        if self._shown != id(runner):
            records = self.bridge.log_records()
            self.text.setPlainText("\n".join(format_record(r) for r in records))
            self.text.moveCursor(QtGui.QTextCursor.MoveOperation.End)
            self._shown = id(runner)
            self._last_seq = max((int(r.get("seq", 0)) for r in records), default=0)

    def _append(self, ev: SessionEvent) -> None:
        if (
            self._shown == id(self.bridge.runner) and ev.seq > self._last_seq
        ):  # events queued before the page read the log
            self.text.appendPlainText(format_record(ev.record))  # appending keeps the view at the newest line
            self._last_seq = ev.seq
