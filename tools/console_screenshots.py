#!/usr/bin/env python3
"""Drive one simulated participant through the operator console with its own buttons, and save a PNG of every page.

Test and documentation tooling, not part of the product (``study`` never imports it)::

    xvfb-run -a .venv/bin/python tools/console_screenshots.py shots/

plays the operator through one synthetic participant (enrol, devices, calibration, M1 and M2
demonstrations, NASA-TLX, learning, reproduction; 2 repetitions per modality) and writes
``shots/NN-<page>.png`` (the data go to ``shots/participants`` unless ``--data`` says otherwise).
The 3D hologram needs OpenGL (a display or Xvfb); ``--no-hologram`` leaves it out.

The tests use :func:`drive_simulated_participant`, :func:`shortened_protocol` and :func:`wait_until`.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtWidgets

from study.console.app import build_console
from study.console.rig import ConsoleRig
from study.console.window import MainWindow
from study.errors import StudyError
from study.protocol import Protocol, default_protocol_path, load_protocol
from study.recording import Clock
from study.session import SessionState

__all__ = ["drive_simulated_participant", "main", "run_screenshots", "shortened_protocol", "wait_until"]

log = logging.getLogger("console_screenshots")


def shortened_protocol(
    protocol: Protocol, repetitions: int = 2, *, calibration_poses: tuple[int, int, int] | None = None
) -> Protocol:
    """The same protocol with fewer repetitions per modality (and optionally fewer calibration poses).

    For screenshots and tests only: a session started with it is planned with these repetitions and
    must be resumed with the same setting.
    """
    mods = tuple(dataclasses.replace(m, repetitions=min(m.repetitions, repetitions)) for m in protocol.modalities)
    cal = protocol.calibration
    if calibration_poses is not None:
        pivot, hand_eye, headset = calibration_poses
        cal = dataclasses.replace(cal, pivot_poses=pivot, hand_eye_poses=hand_eye, headset_points=headset)
    return dataclasses.replace(protocol, modalities=mods, calibration=cal)


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Process Qt events until ``condition()`` holds; StudyError naming ``what`` after ``timeout_s``."""
    app = QtWidgets.QApplication.instance()
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise StudyError(f"console: timed out after {timeout_s:.0f} s waiting for {what}")
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 50)
        time.sleep(0.01)


def _settle(seconds: float = 0.3) -> None:
    end = time.monotonic() + seconds
    app = QtWidgets.QApplication.instance()
    while time.monotonic() < end:
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 50)
        time.sleep(0.01)


def _click(button: QtWidgets.QAbstractButton, what: str, timeout_s: float = 30.0) -> None:
    """Wait until ``button`` is enabled (the views update from queued session events), then click it."""
    wait_until(button.isEnabled, timeout_s, f"the button '{button.text()}' ({what})")
    button.click()


def _shot(widget: QtWidgets.QWidget, out: Path | None, name: str, shots: list[Path]) -> None:
    if out is None:
        return
    _settle(0.4)
    path = out / f"{len(shots) + 1:02d}-{name}.png"
    if not widget.grab().save(str(path)):
        raise StudyError(f"{path}: could not write the screenshot")
    shots.append(path)
    log.info("screenshot %s", path)


def drive_simulated_participant(
    window: MainWindow, out: Path | None = None, *, timeout_s: float = 300.0, tlx_by_hand: bool = True
) -> list[Path]:
    """Play the operator through one synthetic participant with the window's buttons.

    Parameters
    ----------
    window : MainWindow
        A console on the simulated rig.
    out : Path, optional
        Folder for one PNG per page (``NN-<page>.png``); None takes no screenshots.
    timeout_s : float
        Longest wait for any one step.
    tlx_by_hand : bool
        Fill the first questionnaire on the form (as a participant would); later ones are answered
        by the simulated participant.

    Returns
    -------
    list of Path
        The screenshots written.
    """
    shots: list[Path] = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    w = window
    bridge = w.bridge
    # Start: enrol
    w.show_page("Start")
    w.start.synthetic.setChecked(True)
    w.start.age.setValue(27)
    w.start.sex.setCurrentText("f")
    w.start.hand.setCurrentText("right")
    w.start.consent.setChecked(True)
    _click(w.start.enrol_button, "enrol")
    pid = w.start.selected_id()
    if pid is None:
        raise StudyError("console: enrolment did not select the new participant")
    _shot(w, out, "start", shots)
    # Devices
    w.show_page("Devices")
    w.devices.start_simulators()
    wait_until(
        lambda: "tracker" in w.devices.results and w.devices.check_button.isEnabled(), timeout_s, "the device check"
    )
    _shot(w, out, "devices", shots)
    # session
    w.show_page("Start")
    _click(w.start.start_button, "start the session")
    if bridge.runner is None:
        raise StudyError("console: the session did not start")
    wait_until(lambda: bridge.state is SessionState.CALIBRATION, 10, "the calibration step")
    _click(w.calibration.run_button, "calibration")
    wait_until(w.calibration.accept_button.isEnabled, timeout_s, "the calibration results")
    w.show_page("Calibration")
    _shot(w, out, "calibration", shots)
    w.calibration.accept_button.click()
    wait_until(lambda: not bridge.busy and bridge.state is not SessionState.CALIBRATION, timeout_s, "the calibration")
    answered_by_hand = False
    shot_modalities: set[str] = set()
    while bridge.state in (SessionState.READY, SessionState.QUESTIONNAIRE):
        step = bridge.runner.step
        if bridge.state is SessionState.READY:
            st = bridge.runner.status()  # the operator looks at the runner itself (no job holds its lock here)
            if st["accepted"][step.modality] < st["repetitions"][step.modality]:
                w.show_page("Demonstration")
                _click(w.demo.start_button, "start a demonstration")
                wait_until(lambda: bridge.state is SessionState.RECORDING, 10, "the recording to start")
                if (
                    step.modality not in shot_modalities
                    and "tracker" in bridge.protocol.modality(step.modality).devices
                ):
                    # let the live view and the hologram fill: 4 s of rows (a loaded machine starts the capture late)
                    if out is not None:
                        rate = bridge.protocol.tracker.rate_hz
                        wait_until(
                            lambda: (
                                bridge.state is not SessionState.RECORDING
                                or (w.demo.tail is not None and w.demo.tail.n_rows >= 4.0 * rate)
                            ),
                            timeout_s,
                            "the live view to fill",
                        )
                        _settle(0.5)
                    _shot(w, out, f"demonstration-{step.modality}-live", shots)
                    shot_modalities.add(step.modality)
                wait_until(
                    lambda: bridge.state is not SessionState.RECORDING and not bridge.busy,
                    timeout_s,
                    "the demonstration to end",
                )
                if step.modality not in shot_modalities:
                    _settle(0.5)
                    _shot(w, out, f"demonstration-{step.modality}", shots)
                    shot_modalities.add(step.modality)
            else:
                _click(w.demo.next_button, "finish the demonstrations")
                wait_until(lambda: not bridge.busy, timeout_s, "the demonstrations step to finish")
                _settle(0.1)
        else:
            w.show_page("NASA-TLX")
            if tlx_by_hand and not answered_by_hand:
                form_window = w.tlx.open_form()
                form_window.resize(1280, 860)
                _fill_ratings(form_window)
                _shot(form_window, out, "tlx-ratings", shots)
                _click(form_window.next_button, "to the comparisons")
                comps = form_window.form.comparisons
                for c in comps[: len(comps) // 2]:
                    form_window.left_button.click() if c.index % 2 == 0 else form_window.right_button.click()
                _shot(form_window, out, "tlx-comparisons", shots)
                while not form_window.form.is_complete:
                    form_window.left_button.click()
                _click(form_window.finish_button, "finish the questionnaire")
                answered_by_hand = True
                _settle(0.2)
                w.show_page("NASA-TLX")
                _shot(w, out, "tlx-stored", shots)
            else:
                _click(w.tlx.sim_button, "simulated questionnaire")
                wait_until(lambda: not bridge.busy, timeout_s, "the simulated questionnaire")
    failures: list[str] = []
    bridge.job_failed.connect(lambda name, message: failures.append(f"{name}: {message}"))
    attempts: dict[str, int] = {}
    while bridge.state in (SessionState.LEARNING, SessionState.REPRODUCTION):
        step_id = bridge.runner.step.id
        attempts[step_id] = attempts.get(step_id, 0) + 1
        if attempts[step_id] > 3:  # an operator would stop retrying and look at the data
            raise StudyError(
                f"console: {step_id} failed three times; last: {failures[-1] if failures else 'no message'}"
            )
        w.show_page("Learning & reproduction")
        _click(w.learning.run_button, "learning / reproduction")
        wait_until(lambda: not bridge.busy, timeout_s, "learning / reproduction")
        _settle(0.1)
    if bridge.state is not SessionState.COMPLETED:
        raise StudyError(
            f"console: the session ended {bridge.state.value if bridge.state else 'closed'}; see the session log"
        )
    w.show_page("Learning & reproduction")
    first = bridge.runner.participant.modality_order[0]
    w.learning.which.setCurrentText(first)
    w.learning.slider.setValue(w.learning.slider.maximum() // 2)
    w.learning.clear_box.setChecked(True)
    _shot(w, out, f"learning-{first}", shots)
    w.show_page("Session log")
    _shot(w, out, "session-log", shots)
    return shots


def _fill_ratings(form_window: Any) -> None:
    """Mark each scale with a click, as a participant would (positions spread over the scale)."""
    from PySide6.QtTest import QTest

    for i, scale in enumerate(form_window.scales.values()):
        x = round(
            scale.mark_to_position([35, 60, 20, 45, 70, 15][i % 6] + 2.5)
        )  # between two ticks: scored as the higher
        QTest.mouseClick(
            scale, QtCore.Qt.MouseButton.LeftButton, QtCore.Qt.KeyboardModifier.NoModifier, QtCore.QPoint(x, 26)
        )


def run_screenshots(
    out: str | Path,
    protocol_path: str | Path | None = None,
    *,
    data: str | Path | None = None,
    with_hologram: bool = True,
    device_clock: str = "lockstep",
    replay_videos: bool = False,
) -> list[Path]:
    """Drive one simulated participant through every page (2 repetitions per modality) and save PNGs.

    The data go to ``data`` (default ``<out>/participants``); the simulators run on free loopback
    ports and are stopped at the end.
    """
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["study console"])
    out = Path(out)
    data_root = Path(data) if data is not None else out / "participants"
    protocol = shortened_protocol(load_protocol(protocol_path), 2)
    rig = ConsoleRig(
        protocol,
        kind="simulated",
        time_scale=None,
        headset_port=0,
        device_clock=Clock(device_clock),
        replay_videos=replay_videos,
    )
    window = build_console(data_root, protocol, rig=rig, full_screen_tlx=False, with_hologram=with_hologram)
    window.resize(1440, 900)
    window.show()
    try:
        return drive_simulated_participant(window, out)
    finally:
        window._close_confirmed = True
        window.close()
        rig.stop()
        app.processEvents()


def main(argv: list[str] | None = None) -> int:
    """``console_screenshots.py DIR [--data DIR] [--protocol FILE] [--no-hologram]
    [--device-clock lockstep|wall] [--replay-videos]``."""
    p = argparse.ArgumentParser(prog="console_screenshots.py", description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="folder for the PNGs (NN-<page>.png)")
    p.add_argument(
        "--data", type=Path, default=None, help="study folder for the session's data (default OUT/participants)"
    )
    p.add_argument(
        "--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)"
    )
    p.add_argument("--no-hologram", action="store_true", help="leave out the 3D hologram view (no OpenGL available)")
    p.add_argument(
        "--device-clock",
        choices=("lockstep", "wall"),
        default="lockstep",
        help="wall: simulated M1 demos from the virtual KRC over FRI in real time",
    )
    p.add_argument(
        "--replay-videos",
        action="store_true",
        help="render each reproduction's PyBullet replay (shown on the learning page)",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    shots = run_screenshots(
        args.out,
        args.protocol,
        data=args.data,
        with_hologram=not args.no_hologram,
        device_clock=args.device_clock,
        replay_videos=args.replay_videos,
    )
    for path in shots:
        print(path)
    print(f"{len(shots)} screenshots written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
