"""The Devices page: the tracker, the robot and the headset stream; start the simulators, check the devices."""

from __future__ import annotations

import threading
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from study.console.bridge import SessionBridge
from study.console.devcheck import DeviceStatus, run_checks
from study.console.pages._base import Page, fmt, title
from study.console.rig import ConsoleRig

__all__ = ["DevicesPage"]


class DevicesPage(Page):
    """Status of the tracker, the robot and the headset stream; start the simulators."""

    checked = QtCore.Signal(object)

    def __init__(self, bridge: SessionBridge, rig: ConsoleRig, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(bridge, parent)
        self.rig = rig
        self.results: dict[str, DeviceStatus] = {}
        self.rig_label = QtWidgets.QLabel()
        self.rig_label.setWordWrap(True)
        self.sim_button = QtWidgets.QPushButton("Start the simulators")
        self.sim_button.clicked.connect(self.start_simulators)
        self.check_button = QtWidgets.QPushButton("Check devices")
        self.check_button.clicked.connect(self.check)
        self.table = QtWidgets.QTableWidget(3, 7)
        self.table.setHorizontalHeaderLabels(
            ["device", "connected", "rate", "dropped", "quality", "tools seen", "message"]
        )
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.setWordWrap(True)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 0)
        self.progress.setVisible(False)
        self.checked.connect(self._show)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(title("Devices"))
        layout.addWidget(self.rig_label)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.sim_button)
        row.addWidget(self.check_button)
        row.addWidget(self.progress, 1)
        row.addStretch(1)
        layout.addLayout(row)
        layout.addWidget(self.table, 1)
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(1000)
        self._timer.timeout.connect(self._headset_row)
        self._timer.start()
        self.refresh()

    def refresh(self) -> None:
        if self.rig.kind == "simulated":
            sims = []
            if self.rig.tracker_address:
                sims.append(
                    "tracker simulator (Polaris Vega, CAPI over TCP "
                    f"{self.rig.tracker_address[0]}:{self.rig.tracker_address[1]})"
                )
            if self.rig.fri_port:
                sims.append(f"virtual KRC (FRI 1.x to UDP 127.0.0.1:{self.rig.fri_port})")
            self.rig_label.setText(
                "<b>Simulated rig</b> (settings: --rig simulated). "
                + (
                    "Running: " + "; ".join(sims) + "."
                    if sims
                    else "The simulators are not running: press 'Start the simulators'."
                )
                + " Simulated participants' M2 demonstrations go through the live AR loop to the headset stream."
            )
        else:
            t = self.bridge.protocol.tracker
            self.rig_label.setText(
                f"<b>Lab devices</b> (settings: --rig real): tracker {t.type} at "
                f"{t.serial_port or f'{t.host}:{t.port}'}, robot FRI on UDP port {self.bridge.protocol.robot.fri_port}."
            )
        self.sim_button.setVisible(self.rig.kind == "simulated")
        running = self.rig.tracker_address is not None and self.rig.fri_port is not None
        self.sim_button.setText("Simulators running" if running else "Start the simulators")
        if running:
            self.sim_button.setEnabled(False)
        self._headset_row()
        for dev in ("tracker", "robot"):
            if dev not in self.results:
                self._row(DeviceStatus(dev, False, message="not checked yet: press 'Check devices'"))

    def start_simulators(self) -> None:
        self.sim_button.setEnabled(False)
        self.progress.setVisible(True)

        def work() -> dict[str, str]:
            out = self.rig.start_simulators()
            self.rig.start_headset()
            return out

        self._run_thread(work, lambda _out: self.check())

    def check(self) -> None:
        self.check_button.setEnabled(False)
        self.progress.setVisible(True)
        tracker, port = self.rig.tracker_address, self.rig.fri_port
        proto = str(self.bridge.protocol.path)

        rate = self.rig.tracker_rate_hz
        model = "polaris_vega" if self.rig.kind == "simulated" else None

        def work() -> list[DeviceStatus]:
            if self.rig.kind == "simulated" and self.rig.tracker_sim is not None:
                # restarts a simulator that ended (the virtual KRC ends when nobody answers it)
                self.rig.start_simulators()
            out = run_checks(tracker, port, protocol=proto, tracker_rate_hz=rate, tracker_model=model)
            if tracker is None:
                out.append(
                    DeviceStatus(
                        "tracker",
                        False,
                        message="no tracker: the simulator is not running (start the simulators) or none is configured",
                    )
                )
            if port is None:
                out.append(
                    DeviceStatus(
                        "robot",
                        False,
                        message="no robot: the virtual KRC is not running (start the simulators) or none is configured",
                    )
                )
            return out

        self._run_thread(work, self.checked.emit)

    def _run_thread(self, work: Any, then: Any) -> None:
        """Run ``work`` on a plain thread (device checks must not wait behind session jobs)."""
        sig = _ThreadResult(self)
        sig.done.connect(lambda out: (self._idle(), then(out)))
        sig.failed.connect(lambda msg: (self._idle(), self._error("Devices", msg)))

        def run() -> None:
            try:
                sig.done.emit(work())
            except Exception as exc:
                sig.failed.emit(str(exc))

        threading.Thread(target=run, name="device-check", daemon=True).start()
        self._pending = sig

    def _idle(self) -> None:
        self.progress.setVisible(False)
        self.check_button.setEnabled(True)
        self.sim_button.setEnabled(True)
        self.refresh()

    def _show(self, statuses: list[DeviceStatus]) -> None:
        for s in statuses:
            self.results[s.device] = s
            self._row(s)

    def _row(self, s: DeviceStatus) -> None:
        r = {"tracker": 0, "robot": 1, "headset": 2}[s.device]
        cells = [
            s.device + (f"\n{s.description}" if s.description else ""),
            "yes" if s.connected else "NO",
            fmt(s.rate_hz, "Hz", 1),
            str(s.dropped) if s.connected else "-",
            s.quality or "-",
            s.visibility or "-",
            s.message,
        ]
        for c, value in enumerate(cells):
            item = QtWidgets.QTableWidgetItem(value)
            if c == 1:
                item.setBackground(QtGui.QColor(190, 235, 190) if s.connected else QtGui.QColor(245, 190, 180))
            self.table.setItem(r, c, item)
        self.table.resizeColumnsToContents()
        self.table.resizeRowsToContents()

    def _headset_row(self) -> None:
        server = self.rig.server
        if server is None:
            s = DeviceStatus(
                "headset",
                False,
                message=(
                    "the headset stream is not running (it starts with the simulators or the first M2 demonstration)"
                ),
            )
        else:
            st = server.stats()
            s = DeviceStatus(
                "headset",
                True,
                f"OpenIGTLink server {server.bind_address}:{server.port}",
                frames=st.frames_published,
                quality=f"{server.n_clients} client(s)",
                message=f"{st.frames_published} frames published",
            )
        self.results["headset"] = s
        self._row(s)


class _ThreadResult(QtCore.QObject):
    done = QtCore.Signal(object)
    failed = QtCore.Signal(str)
