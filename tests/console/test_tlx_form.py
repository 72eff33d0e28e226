"""The participant's NASA-TLX window: no preselected answer, mouse and keyboard, 15 comparisons, scoring.

The reference is the questionnaire model's own scoring (checked against the manual's worked example
in tests/questionnaires) and the positions clicked.
"""

from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore
from PySide6.QtTest import QTest

from study.console.tlx_form import TlxFormWidget
from study.questionnaires import SUBSCALES, TlxForm, score_tlx


@pytest.fixture
def form_window(qtbot):
    form = TlxForm("M2", variant="weighted", rng=np.random.default_rng(4))
    stored = []
    w = TlxFormWidget(form, lambda f: stored.append(f.to_record(completed_utc="2026-01-01T00:00:00+00:00")))
    qtbot.addWidget(w)
    w.resize(1200, 850)
    w.show()
    qtbot.waitExposed(w)
    return w, stored


def test_nothing_is_preselected_and_the_form_cannot_finish_early(form_window):
    w, stored = form_window
    assert all(s.value is None for s in w.scales.values())
    assert all(v is None for v in w.form.ratings.values())
    assert not w.next_button.isEnabled()
    assert "Still to rate" in w.ratings_status.text()
    w._finish()  # forcing it is refused by the model: nothing stored, the window says what is missing
    assert stored == []
    assert "rating MD (Mental Demand)" in w.ratings_status.text()


def test_mouse_and_keyboard_answers_are_scored(form_window, qtbot):
    w, stored = form_window
    keys = QtCore.Qt.Key
    # mouse: MD on the 70 tick, PD between the 20 and 25 ticks (the manual rounds up to 25)
    md, pd = w.scales["MD"], w.scales["PD"]
    QTest.mouseClick(md, QtCore.Qt.MouseButton.LeftButton, pos=QtCore.QPoint(round(md.mark_to_position(70)), 26))
    QTest.mouseClick(pd, QtCore.Qt.MouseButton.LeftButton, pos=QtCore.QPoint(int(pd.mark_to_position(22)), 26))
    assert w.form.ratings["MD"] == 70 and w.form.ratings["PD"] == 25
    # keyboard: the first arrow press places the mark in the middle, then one tick per press; Home/End
    td = w.scales["TD"]
    td.setFocus()
    QTest.keyClick(td, keys.Key_Right)
    assert w.form.ratings["TD"] == 50
    QTest.keyClick(td, keys.Key_Right)
    QTest.keyClick(td, keys.Key_Right)
    QTest.keyClick(td, keys.Key_Left)
    assert w.form.ratings["TD"] == 55
    QTest.keyClick(w.scales["PE"], keys.Key_Home)
    QTest.keyClick(w.scales["EF"], keys.Key_End)
    QTest.keyClick(w.scales["FR"], keys.Key_Left)  # first press: middle
    assert w.next_button.isEnabled()
    w.next_button.click()
    assert w.stack.currentIndex() == 1
    comps = w.form.comparisons
    assert len(comps) == 15
    assert "Comparison 1 of 15" in w.comparison_title.text()
    assert not w.left_button.isChecked() and not w.right_button.isChecked()  # no preselected choice
    chosen = {}
    for i, c in enumerate(comps):
        assert w.comparison_index == c.index
        if i % 3 == 0:
            QTest.keyClick(w, keys.Key_Left)
            chosen[c.index] = c.left
        elif i % 3 == 1:
            QTest.keyClick(w, keys.Key_Right)
            chosen[c.index] = c.right
        else:
            QTest.mouseClick(w.left_button, QtCore.Qt.MouseButton.LeftButton)
            chosen[c.index] = c.left
        if i == 6:  # go back one and see the answer given
            w.back_button.click()
            assert w.left_button.isChecked() or w.right_button.isChecked()
            w.show_comparison(i + 1)
    assert w.finish_button.isEnabled()
    w.finish_button.click()
    (rec,) = stored
    assert rec["ratings"] == {"MD": 70, "PD": 25, "TD": 55, "PE": 0, "EF": 100, "FR": 50}
    assert [c["chosen"] for c in rec["comparisons"]] == [chosen[i] for i in range(15)]
    weights = {s.id: sum(1 for v in chosen.values() if v == s.id) for s in SUBSCALES}
    ref = score_tlx(rec["ratings"], weights)
    assert rec["weights"] == weights
    assert rec["weighted"] == pytest.approx(ref.weighted)
    assert rec["raw"] == pytest.approx((70 + 25 + 55 + 0 + 100 + 50) / 6)
    assert not w.isVisible()
