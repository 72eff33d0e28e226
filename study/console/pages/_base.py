"""What the pages share: the base page over the bridge, the plot style and small formatting helpers."""

from __future__ import annotations

import logging
import math
from typing import Any

import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from study.console.bridge import SessionBridge
from study.session import SessionStatus

__all__ = ["CONTOUR_PEN", "DEMO_PEN", "GMR_PEN", "RUN_PEN", "TIP_PEN", "Page", "fmt", "plot", "title"]

log = logging.getLogger(__name__)

pg.setConfigOptions(antialias=True, background="w", foreground="k")

CONTOUR_PEN = pg.mkPen((150, 150, 150), width=2, style=QtCore.Qt.PenStyle.DashLine)
TIP_PEN = pg.mkPen((20, 90, 200), width=2)
GMR_PEN = pg.mkPen((190, 40, 160), width=3)
DEMO_PEN = pg.mkPen((120, 160, 220, 120), width=1)
RUN_PEN = pg.mkPen((230, 120, 20), width=2)


def title(text: str) -> QtWidgets.QLabel:
    """A page's heading."""
    return QtWidgets.QLabel(f"<h2>{text}</h2>")


def fmt(value: Any, unit: str = "", digits: int = 2) -> str:
    """A number for a label: ``digits`` decimals and the unit, ``-`` for None and non-finite values."""
    if value is None:
        return "-"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return "-"
    return f"{v:.{digits}f}{(' ' + unit) if unit else ''}"


def plot(heading: str, xlabel: str, ylabel: str) -> pg.PlotWidget:
    """A plot with labelled axes and a light grid."""
    w = pg.PlotWidget(title=heading)
    w.setLabel("bottom", xlabel)
    w.setLabel("left", ylabel)
    w.showGrid(x=True, y=True, alpha=0.25)
    w.setMinimumSize(260, 220)
    return w


class Page(QtWidgets.QWidget):
    """Base: holds the bridge, refreshes on every session event, job start and end."""

    def __init__(self, bridge: SessionBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.bridge = bridge
        bridge.event.connect(lambda _ev: self.refresh())
        bridge.runner_changed.connect(self.refresh)
        bridge.busy_changed.connect(lambda _job: self.refresh())

    def refresh(self) -> None:  # pragma: no cover - overridden
        pass

    def status(self) -> SessionStatus | None:
        return self.bridge.status()

    def _error(self, heading: str, message: str) -> None:
        log.warning("%s: %s", heading, message)
        box = QtWidgets.QMessageBox(QtWidgets.QMessageBox.Icon.Warning, heading, message, parent=self)
        box.setModal(False)
        box.show()
        self._last_box = box
