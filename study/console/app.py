"""Build and run the console (``study console``).

:func:`build_console` wires the pieces: protocol, :class:`~study.console.rig.ConsoleRig`,
:class:`~study.console.bridge.SessionBridge` and :class:`~study.console.window.MainWindow`;
:func:`run_console` runs it until the operator closes it.  (The screenshot driver, which plays the
operator through a simulated participant, is test tooling: ``tools/console_screenshots.py``.)
"""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6 import QtCore, QtWidgets

from study.console.bridge import SessionBridge
from study.console.rig import ConsoleRig
from study.console.window import MainWindow
from study.protocol import Protocol, load_protocol
from study.recording import Clock

__all__ = ["build_console", "run_console"]

log = logging.getLogger(__name__)


def build_console(
    data_root: str | Path,
    protocol: Protocol,
    *,
    rig: ConsoleRig | None = None,
    rig_kind: str = "simulated",
    with_hologram: bool = True,
    full_screen_tlx: bool = True,
    follow_steps: bool = True,
) -> MainWindow:
    """Create the window (a QApplication must exist)."""
    rig = rig or ConsoleRig(protocol, kind=rig_kind)
    bridge = SessionBridge(
        data_root,
        protocol,
        rig.providers,
        rng_for=lambda pid: rig.study.rng("tlx-form", pid),
    )
    return MainWindow(
        bridge, rig, with_hologram=with_hologram, full_screen_tlx=full_screen_tlx, follow_steps=follow_steps
    )


def run_console(
    data: str | Path,
    protocol_path: str | Path | None = None,
    *,
    rig_kind: str = "simulated",
    with_hologram: bool = True,
    device_clock: str = "lockstep",
    replay_videos: bool = False,
) -> int:
    """Run the console until the operator closes it (``study console``)."""
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["study console"])
    protocol = load_protocol(protocol_path)
    rig = ConsoleRig(protocol, kind=rig_kind, device_clock=Clock(device_clock), replay_videos=replay_videos)
    window = build_console(data, protocol, rig=rig, with_hologram=with_hologram)
    window.show()
    if rig_kind == "simulated":
        QtCore.QTimer.singleShot(200, window.devices.start_simulators)
    QtCore.QTimer.singleShot(400, window.prompt_resume)
    try:
        return int(app.exec())
    finally:
        rig.stop()
