"""Missing devices give clear messages: the device check against nothing listening, and the lab rig
without its providers, on the console's pages."""

from __future__ import annotations

import socket

from study.console.app import build_console
from study.console.devcheck import run_checks
from study.console.rig import ConsoleRig
from study.session import ParticipantRegistry
from tools.console_screenshots import wait_until


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_missing_tracker_and_robot_are_reported_with_what_to_check():
    from study.sim.krc.process import free_udp_port

    tracker, robot = run_checks(("127.0.0.1", _free_tcp_port()), free_udp_port(), timeout_s=30)
    assert tracker.device == "tracker" and not tracker.connected
    assert "127.0.0.1" in tracker.message  # the driver's checklist names the address it tried
    assert robot.device == "robot" and not robot.connected
    assert "friOpen" in robot.message


def test_pages_say_what_is_missing(qtbot, tmp_path, short_protocol):
    rig = ConsoleRig(short_protocol, kind="lab", headset_port=0)
    window = build_console(
        tmp_path / "participants", short_protocol, rig=rig, with_hologram=False, full_screen_tlx=False
    )
    qtbot.addWidget(window)
    try:
        page = window.devices
        assert "Lab devices" in page.rig_label.text() and not page.sim_button.isVisibleTo(window)
        assert page.table.item(2, 1).text() == "NO" and "not running" in page.table.item(2, 6).text()
        # a participant on the lab rig without a calibration file: the calibration step says what to run
        p = ParticipantRegistry(tmp_path / "participants", short_protocol).enrol(consent=True, synthetic=False)
        window.start.refresh()
        window.start.select(p.participant_id)
        window.start.start_button.click()
        bridge = window.bridge
        assert bridge.runner is not None and bridge.runner.providers.name == "lab (console)"
        window.calibration.run_button.click()
        wait_until(lambda: not bridge.busy, 10, "the calibration check")
        wait_until(lambda: "study calibrate" in window.calibration.state_label.text(), 5, "the message")
        assert "Not accepted" in window.calibration.state_label.text()
        assert bridge.state.value == "calibration"  # the step stays open for a repeat
        assert not (tmp_path / "participants" / p.participant_id / "calibration.json").exists()
    finally:
        window._close_confirmed = True
        window.close()
        rig.stop()


def test_consent_is_required_to_enrol(qtbot, console):
    start = console.start
    assert not start.consent.isChecked() and not start.enrol_button.isEnabled()
    start.consent.setChecked(True)
    assert start.enrol_button.isEnabled()
    start.enrol_button.click()
    wait_until(lambda: start.table.rowCount() == 1, 5, "the new row")
    assert start.table.item(0, 4).text() == "yes" and not start.consent.isChecked()
    assert start.start_button.isEnabled() and not start.resume_button.isEnabled()
