"""The NASA-TLX form for the participant: a view over :class:`study.questionnaires.TlxForm`.

Part 1 shows the six rating scales with their titles, questions, end points and the manual's
definitions (the wording lives in :mod:`study.questionnaires.tlx`, unchanged); each scale is a line
with 21 tick marks and no mark until the participant places one (mouse click or drag; keyboard:
arrow keys move by one tick, Home/End go to the ends, the first key press places the mark in the
middle).  Part 2 presents the 15 pairwise comparisons one at a time in the form's random order and
placement (mouse, or the Left/Right keys).  Every answer is written to the form model at once; the
"Finish" button submits through the session (which validates and stores ``tlx.json``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from PySide6 import QtCore, QtGui, QtWidgets

from study.questionnaires import SUBSCALES, QuestionnaireError, TlxForm
from study.questionnaires.tlx import TICK, subscale

__all__ = ["TickScale", "TlxFormWidget"]

log = logging.getLogger(__name__)

_N_TICKS = 100 // TICK + 1  # 21
#: a click this close (pixels) to a tick scores that tick
TICK_SNAP_PX = 2.0


class TickScale(QtWidgets.QWidget):
    """One rating line: 21 ticks, 0 (left) to 100 (right); no mark until the participant places one.

    Signals
    -------
    marked(float)
        A raw mark position on the 0-100 scale (the form scores it to a tick).
    """

    marked = QtCore.Signal(float)

    def __init__(self, low: str, high: str, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.low, self.high = low, high
        self.value: int | None = None
        self.setFocusPolicy(QtCore.Qt.FocusPolicy.StrongFocus)
        self.setMinimumSize(420, 64)
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Expanding, QtWidgets.QSizePolicy.Policy.Fixed)
        self.setCursor(QtCore.Qt.CursorShape.PointingHandCursor)

    def _geometry(self) -> tuple[float, float, float]:
        margin = 24.0
        return margin, self.width() - margin, 26.0  # x0, x1, line y

    def set_value(self, value: int | None) -> None:
        self.value = value
        self.update()

    def position_to_mark(self, x: float) -> float:
        """The mark (0-100) at pixel ``x``; within ``TICK_SNAP_PX`` of a tick it is that tick exactly.

        A click can only land on whole pixels, so a click meant for a tick is rarely exactly on it;
        only a mark clearly between two ticks is left for the form to round up (the manual's rule).
        """
        x0, x1, _ = self._geometry()
        mark = min(max((x - x0) / (x1 - x0) * 100.0, 0.0), 100.0)
        nearest = round(mark / TICK) * TICK
        if abs(self.mark_to_position(nearest) - x) <= TICK_SNAP_PX:
            return float(nearest)
        return mark

    def mark_to_position(self, mark: float) -> float:
        x0, x1, _ = self._geometry()
        return x0 + (x1 - x0) * mark / 100.0

    def mousePressEvent(self, event: QtGui.QMouseEvent) -> None:  # noqa: N802
        self.setFocus()
        self.marked.emit(self.position_to_mark(event.position().x()))

    def mouseMoveEvent(self, event: QtGui.QMouseEvent) -> None:  # noqa: N802
        if event.buttons() & QtCore.Qt.MouseButton.LeftButton:
            self.marked.emit(self.position_to_mark(event.position().x()))

    def keyPressEvent(self, event: QtGui.QKeyEvent) -> None:  # noqa: N802
        key = event.key()
        Key = QtCore.Qt.Key
        if key in (Key.Key_Left, Key.Key_Right, Key.Key_Minus, Key.Key_Plus):
            if self.value is None:
                self.marked.emit(50.0)
            else:
                step = -TICK if key in (Key.Key_Left, Key.Key_Minus) else TICK
                self.marked.emit(float(min(max(self.value + step, 0), 100)))
        elif key == Key.Key_Home:
            self.marked.emit(0.0)
        elif key == Key.Key_End:
            self.marked.emit(100.0)
        else:
            super().keyPressEvent(event)

    def paintEvent(self, event: QtGui.QPaintEvent) -> None:  # noqa: N802
        p = QtGui.QPainter(self)
        p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        x0, x1, y = self._geometry()
        pal = self.palette()
        fg = pal.color(QtGui.QPalette.ColorRole.WindowText)
        if self.hasFocus():
            p.setPen(QtGui.QPen(pal.color(QtGui.QPalette.ColorRole.Highlight), 1, QtCore.Qt.PenStyle.DashLine))
            p.drawRect(self.rect().adjusted(1, 1, -2, -2))
        p.setPen(QtGui.QPen(fg, 2))
        p.drawLine(QtCore.QPointF(x0, y), QtCore.QPointF(x1, y))
        for i in range(_N_TICKS):
            x = x0 + (x1 - x0) * i / (_N_TICKS - 1)
            h = 12.0 if i == (_N_TICKS - 1) // 2 else 8.0
            p.drawLine(QtCore.QPointF(x, y - h), QtCore.QPointF(x, y))
        font = p.font()
        font.setBold(True)
        p.setFont(font)
        p.drawText(QtCore.QRectF(x0 - 20, y + 6, 120, 24), QtCore.Qt.AlignmentFlag.AlignLeft, self.low)
        p.drawText(QtCore.QRectF(x1 - 100, y + 6, 120, 24), QtCore.Qt.AlignmentFlag.AlignRight, self.high)
        if self.value is not None:
            x = self.mark_to_position(self.value)
            p.setPen(QtGui.QPen(QtGui.QColor(200, 30, 30), 4))
            p.drawLine(QtCore.QPointF(x, y - 16), QtCore.QPointF(x, y + 6))
        p.end()


class TlxFormWidget(QtWidgets.QWidget):
    """The participant's NASA-TLX window (ratings, then the pairwise comparisons).

    Parameters
    ----------
    form : TlxForm
        The model (from the session runner); answers are written to it as they are given.
    submit : callable
        ``submit(form)``: stores the completed form (the session's ``submit_tlx``); an error it
        raises is shown and the form stays open.
    """

    submitted = QtCore.Signal()

    def __init__(
        self, form: TlxForm, submit: Callable[[TlxForm], object], parent: QtWidgets.QWidget | None = None
    ) -> None:
        super().__init__(parent)
        self.form = form
        self._submit = submit
        self.setWindowTitle(f"NASA-TLX - {form.modality}")
        self.setStyleSheet("QLabel { font-size: 15px; } QPushButton { font-size: 15px; }")
        self.stack = QtWidgets.QStackedWidget()
        self.scales: dict[str, TickScale] = {}
        self.comparison_index = 0

        # part 1: ratings
        ratings = QtWidgets.QWidget()
        rl = QtWidgets.QVBoxLayout(ratings)
        intro = QtWidgets.QLabel(
            f"<b>Rate the task you just did ({form.modality}).</b> For each scale, click on the line at the point "
            "that best matches your experience. The definitions are below each question."
        )
        intro.setWordWrap(True)
        rl.addWidget(intro)
        grid = QtWidgets.QGridLayout()
        for row, s in enumerate(SUBSCALES):
            title = QtWidgets.QLabel(f"<b>{s.title}</b><br>{s.question}")
            title.setWordWrap(True)
            definition = QtWidgets.QLabel(s.definition)
            definition.setWordWrap(True)
            definition.setStyleSheet("QLabel { color: #404040; font-size: 13px; }")
            scale = TickScale(s.low_anchor, s.high_anchor)
            scale.setObjectName(f"scale_{s.id}")
            scale.setAccessibleName(f"{s.title} rating")
            scale.marked.connect(lambda mark, item=s.id: self._rate(item, mark))
            self.scales[s.id] = scale
            left = QtWidgets.QVBoxLayout()
            left.addWidget(title)
            left.addWidget(definition)
            grid.addLayout(left, row, 0)
            grid.addWidget(scale, row, 1)
        grid.setVerticalSpacing(22)
        grid.setHorizontalSpacing(24)
        grid.setColumnStretch(0, 2)
        grid.setColumnStretch(1, 3)
        rl.addLayout(grid)
        rl.addStretch(1)
        self.ratings_status = QtWidgets.QLabel()
        self.next_button = QtWidgets.QPushButton(
            "Continue to the comparisons" if form.variant == "weighted" else "Finish"
        )
        self.next_button.clicked.connect(self._after_ratings)
        bottom = QtWidgets.QHBoxLayout()
        bottom.addWidget(self.ratings_status, 1)
        bottom.addWidget(self.next_button)
        rl.addLayout(bottom)
        self.stack.addWidget(ratings)

        # part 2: comparisons
        comp = QtWidgets.QWidget()
        cl = QtWidgets.QVBoxLayout(comp)
        self.comparison_title = QtWidgets.QLabel()
        self.comparison_title.setStyleSheet("QLabel { font-size: 18px; }")
        self.comparison_title.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        cl.addWidget(self.comparison_title)
        question = QtWidgets.QLabel(
            "Which of the two contributed <b>more</b> to the workload of the task you just did?"
        )
        question.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        question.setWordWrap(True)
        cl.addWidget(question)
        pair = QtWidgets.QHBoxLayout()
        self.left_button = QtWidgets.QPushButton()
        self.right_button = QtWidgets.QPushButton()
        for side, b in (("left", self.left_button), ("right", self.right_button)):
            b.setCheckable(True)
            b.setMinimumSize(320, 140)
            b.setMaximumHeight(240)
            b.setSizePolicy(QtWidgets.QSizePolicy.Policy.Expanding, QtWidgets.QSizePolicy.Policy.Preferred)
            b.setStyleSheet(
                "QPushButton { font-size: 28px; font-weight: bold; } QPushButton:checked { background: #9cc4f0; }"
            )
            b.clicked.connect(lambda _=False, side=side: self._choose(side))
            pair.addWidget(b)
        cl.addStretch(1)
        cl.addLayout(pair)
        self.left_definition = QtWidgets.QLabel()
        self.right_definition = QtWidgets.QLabel()
        defs = QtWidgets.QHBoxLayout()
        for lab in (self.left_definition, self.right_definition):
            lab.setWordWrap(True)
            lab.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop)
            lab.setStyleSheet("QLabel { font-size: 15px; }")
            defs.addWidget(lab)
        cl.addLayout(defs)
        cl.addStretch(1)
        nav = QtWidgets.QHBoxLayout()
        self.back_button = QtWidgets.QPushButton("Back")
        self.back_button.clicked.connect(self._back)
        self.comparison_status = QtWidgets.QLabel()
        self.finish_button = QtWidgets.QPushButton("Finish")
        self.finish_button.clicked.connect(self._finish)
        nav.addWidget(self.back_button)
        nav.addWidget(self.comparison_status, 1)
        nav.addWidget(self.finish_button)
        cl.addLayout(nav)
        self.stack.addWidget(comp)

        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(self.stack)
        self._refresh_ratings()

    # -- ratings -----------------------------------------------------------------------------
    def _rate(self, item: str, mark: float) -> None:
        score = self.form.set_rating(item, mark, snap=True)
        self.scales[item].set_value(score)
        self._refresh_ratings()

    def _refresh_ratings(self) -> None:
        missing = [s.title for s in SUBSCALES if self.form.ratings[s.id] is None]
        self.ratings_status.setText("All six scales rated." if not missing else f"Still to rate: {', '.join(missing)}")
        self.next_button.setEnabled(not missing)

    def _after_ratings(self) -> None:
        if self.form.variant == "weighted":
            self.stack.setCurrentIndex(1)
            self.show_comparison(0)
        else:
            self._finish()

    # -- comparisons -------------------------------------------------------------------------
    def show_comparison(self, index: int) -> None:
        comps = self.form.comparisons
        self.comparison_index = max(0, min(index, len(comps) - 1))
        c = comps[self.comparison_index]
        left, right = subscale(c.left), subscale(c.right)
        self.comparison_title.setText(f"<b>Comparison {self.comparison_index + 1} of {len(comps)}</b>")
        self.left_button.setText(left.title)
        self.right_button.setText(right.title)
        self.left_button.setChecked(c.chosen == c.left)
        self.right_button.setChecked(c.chosen == c.right)
        self.left_definition.setText(f"<b>{left.title}</b>: {left.definition}")
        self.right_definition.setText(f"<b>{right.title}</b>: {right.definition}")
        self.back_button.setEnabled(self.comparison_index > 0)
        n_done = sum(1 for x in comps if x.chosen is not None)
        self.comparison_status.setText(f"{n_done} of {len(comps)} answered  (keys: Left / Right to choose)")
        self.finish_button.setEnabled(self.form.is_complete)

    def _choose(self, side: str) -> None:
        c = self.form.comparisons[self.comparison_index]
        self.form.choose(self.comparison_index, c.left if side == "left" else c.right)
        nxt = next(
            (x.index for x in self.form.comparisons if x.chosen is None and x.index > self.comparison_index), None
        )
        if nxt is None:
            nxt = next((x.index for x in self.form.comparisons if x.chosen is None), self.comparison_index)
        self.show_comparison(nxt)

    def _back(self) -> None:
        self.show_comparison(self.comparison_index - 1)

    def _say(self, text: str) -> None:
        """Show a message in the window (no modal dialog in front of the participant)."""
        label = self.ratings_status if self.stack.currentIndex() == 0 else self.comparison_status
        label.setText(f"<font color='#b00'>{text}</font>")

    def keyPressEvent(self, event: QtGui.QKeyEvent) -> None:  # noqa: N802
        if self.stack.currentIndex() == 1 and event.key() in (QtCore.Qt.Key.Key_Left, QtCore.Qt.Key.Key_Right):
            self._choose("left" if event.key() == QtCore.Qt.Key.Key_Left else "right")
            return
        if self.stack.currentIndex() == 1 and event.key() == QtCore.Qt.Key.Key_Backspace:
            self._back()
            return
        super().keyPressEvent(event)

    # -- submit ------------------------------------------------------------------------------
    def _finish(self) -> None:
        try:
            self._submit(self.form)
        except QuestionnaireError as exc:
            self._say(f"Not finished yet: {exc}")
            return
        except Exception as exc:  # the session refused it (wrong state); keep the answers on screen
            log.error("NASA-TLX could not be stored: %s", exc)
            self._say(
                f"The answers could not be stored ({exc}); they are still on the form - please call the experimenter."
            )
            return
        self.submitted.emit()
        self.close()
