"""``study ar-stream`` (the live M2 loop and the headset's OpenIGTLink server) and ``study hologram``.

The calibration comes from ``--calibration calibration.json`` or, when asked for with ``--simulated``
(or implied by ``--tracker sim``, the simulated rig), from the simulated rig's ground truth; with a
real tracker and neither the command stops with exit code 3.  Whatever rests on a simulated tracker or
calibration (a ``calibration.json`` with ``"synthetic": true`` sections included) is said so on one
line and its ``--record`` sidecar is marked ``"synthetic": true``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from study.commands import args as types
from study.errors import StudyError
from study.protocol import default_protocol_path, load_protocol

if TYPE_CHECKING:
    from study.ar import ArCalibration

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add ``ar-stream`` and ``hologram``."""
    p = sub.add_parser(
        "ar-stream",
        help="stream the robot's RCM configuration for the probe to the headset (OpenIGTLink), headless",
        description=(
            "Read the tracked probe, solve the RCM-constrained robot configuration for every frame and "
            "serve it to the headset as OpenIGTLink TRANSFORM messages in the headset frame "
            "(device names and units: docs/ar-stream.md). Runs until Ctrl-C or --duration."
        ),
    )
    p.add_argument(
        "--tracker",
        type=types.tracker_address,
        required=True,
        metavar="HOST:PORT|SERIAL|sim",
        help="a Polaris Vega (or the CAPI simulator) at HOST:PORT, a serial Polaris (e.g. /dev/ttyUSB0), "
        "or 'sim' to start the tracker simulator here",
    )
    p.add_argument(
        "--port", type=types.port_or_zero, default=None, help="OpenIGTLink port (default: the protocol's, 18944)"
    )
    p.add_argument("--bind", default=None, help="address to listen on (default: the protocol's, 127.0.0.1)")
    p.add_argument(
        "--units",
        choices=("m", "mm"),
        default=None,
        help="translation unit on the wire (default: the protocol's [headset] units, m in the shipped protocol: what "
        "Unity/HoloLens apps expect; 3D Slicer and PLUS use millimetres, so give mm for them)",
    )
    p.add_argument(
        "--header-version",
        type=int,
        choices=(1, 2),
        default=None,
        help="OpenIGTLink header version (default: the protocol's [headset] header_version, 1): 1 is read by every "
        "client (OpenIGTLink C++ 1.x, 3D Slicer, PLUS, pyigtl); 2 adds the extended header with the frame number "
        "as message id and metadata, for clients that expect it (a 1.x client cannot read it)",
    )
    cal = p.add_mutually_exclusive_group()
    cal.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="calibration.json (pivot, hand-eye and headset sections)",
    )
    cal.add_argument(
        "--simulated",
        action="store_true",
        help="use the simulated rig's ground-truth calibration (implied by --tracker sim); "
        "the recording is marked synthetic",
    )
    p.add_argument(
        "--rate-hz",
        type=types.positive_float,
        default=None,
        help="tracker frame rate (default: the protocol's; for 'sim' the model's)",
    )
    p.add_argument(
        "--duration",
        type=types.positive_seconds,
        default=None,
        help="stop after this many seconds (default: run until Ctrl-C)",
    )
    p.add_argument(
        "--record", type=types.output_file, default=None, help="also record an M2 demo TSV (a new demo-<k>.tsv)"
    )
    p.add_argument(
        "--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)"
    )
    p.set_defaults(func=_run_stream)

    h = sub.add_parser(
        "hologram",
        help="desktop hologram: an OpenIGTLink client drawing the robot, RCM and probe in 3D",
        description="Connect to an ar-stream server and draw what the headset shows (needs a display or Xvfb).",
    )
    h.add_argument("--host", default="127.0.0.1", help="the ar-stream server (default 127.0.0.1)")
    h.add_argument("--port", type=types.port, default=18944, help="its OpenIGTLink port (default 18944)")
    h.add_argument(
        "--gmr", type=types.existing_file, default=None, help="a learned gmr.tsv to draw with its +-2 sigma tube"
    )
    h.add_argument(
        "--screenshot", type=types.output_file, default=None, help="save a PNG after --after seconds and quit"
    )
    h.add_argument(
        "--after", type=types.non_negative_seconds, default=3.0, help="seconds before the screenshot (default 3)"
    )
    h.set_defaults(func=_run_hologram)


def _parse_tracker(text: str) -> tuple[str, str | None, int | None]:
    """``sim`` | ``HOST:PORT`` | a serial device -> (kind, host or serial port, tcp port)."""
    if text == "sim":
        return "sim", None, None
    host, sep, port = text.rpartition(":")
    if sep and host and port.isdigit():
        if not 1 <= int(port) <= 65535:
            raise StudyError(f"--tracker {text}: the port must be 1..65535")
        return "tcp", host, int(port)
    if text.startswith(("/dev/", "COM")):
        return "serial", text, None
    raise StudyError(
        f"--tracker {text!r}: expected HOST:PORT (a Vega or the simulator), "
        "a serial device (/dev/ttyUSB0, COM3) or 'sim'"
    )


def _resolve_calibration(args: argparse.Namespace, tracker_kind: str, model: str) -> tuple[ArCalibration, bool]:
    """The calibration to stream with and whether it is simulated; a real rig without one is an error."""
    from study.ar import ArCalibration
    from study.calibration.store import load_calibration
    from study.sim.capi.scenario import rig_for_model
    from study.sim.sources import rig_calibration

    if args.calibration is not None:
        calibration = ArCalibration.from_file(args.calibration)
        simulated = sorted(
            k
            for k, v in load_calibration(args.calibration).sections.items()
            if isinstance(v, dict) and v.get("synthetic") is True
        )
        if simulated:
            print(
                f"{args.calibration}: the {', '.join(simulated)} section(s) come from the simulated rig (synthetic); "
                "a recording is marked synthetic"
            )
        return calibration, bool(simulated)
    if not args.simulated and tracker_kind != "sim":
        raise StudyError(
            "no calibration: give --calibration FILE (the participant's calibration.json from `study calibrate`) "
            "or --simulated (the simulated rig's ground truth, e.g. with `study sim tracker`)"
        )
    print(
        f"simulated calibration: the simulated rig's ground truth (Polaris {model.title()} placement); "
        "a recording is marked synthetic"
    )
    return rig_calibration(rig_for_model(model)), True


def _run_stream(args: argparse.Namespace) -> int:
    from study.ar import ArStream
    from study.devices.polaris import PolarisConfig, PolarisTracker

    proto = load_protocol(args.protocol)
    kind, where, tcp_port = _parse_tracker(args.tracker)
    # the simulated rig of the protocol's tracker model (the simulators place the camera per model)
    model = "vega" if proto.tracker.type == "polaris_vega" else "vicra"
    # before any device: a missing or incomplete calibration fails at once
    calibration, simulated_calibration = _resolve_calibration(args, kind, model)
    sim = None
    if kind == "sim":
        from study.sim.capi import ScenarioConfig, start_simulator

        sim = start_simulator(ScenarioConfig(model=model, rate_hz=args.rate_hz, protocol=str(proto.path)), port=0)
        kind, where, tcp_port = "tcp", "127.0.0.1", sim.port
        rate = sim.scenario.frame_rate_hz
        print(
            f"tracker simulator ({sim.scenario.tracker_model.name} at {rate:g} Hz, CAPI over TCP) "
            f"started on 127.0.0.1:{sim.port}"
        )
    else:
        rate = args.rate_hz or proto.tracker.rate_hz
    try:
        if kind == "tcp":
            config = PolarisConfig.from_protocol(proto, host=where, port=tcp_port, rate_hz=rate)
        else:
            config = PolarisConfig.from_protocol(proto, serial_port=where, rate_hz=rate)
        units = args.units or proto.headset.units
        header_version = args.header_version or proto.headset.header_version
        stream = ArStream(
            PolarisTracker(config),
            proto,
            calibration,
            port=args.port,
            bind_address=args.bind,
            units=units,
            header_version=header_version,
        )
        stream.start()
        side = None
        try:
            with _ctrl_c_stops():  # before the message that says so
                print(
                    f"streaming {config.describe()} to OpenIGTLink {stream.server.bind_address}:{stream.port} "
                    f"(units {units}, header version {header_version}); Ctrl-C stops"
                )
                if args.record is not None:
                    stream.open_recording(
                        args.record,
                        {"source_device": config.describe(), "synthetic": sim is not None or simulated_calibration},
                    )
                    print(f"recording to {args.record}")
                _report_until_done(stream, args.duration)
        except KeyboardInterrupt:
            print("stopping")
        finally:
            if args.record is not None:
                result = stream.close_recording()
                side = result.sidecar if result is not None else None
            stream.stop()
        if side is not None:
            f = side.get("feasibility", {})
            print(
                f"recorded {side['n_rows']} rows to {args.record}; "
                f"feasible {f.get('n_feasible')} of {f.get('n_evaluated')} solved"
            )
        if stream.pipeline.error is not None:
            raise StudyError(f"the tracker stopped: {stream.pipeline.error}")
    finally:
        if sim is not None:
            sim.stop()
    return 0


@contextlib.contextmanager
def _ctrl_c_stops() -> Iterator[None]:
    """Ctrl-C (SIGINT) stops the stream whatever this process inherited: a background job of a
    non-interactive shell, or a process started by one, begins with SIGINT ignored, and then the
    operator's (or a supervising program's) Ctrl-C would never reach it.  Only in the main thread
    (where Python runs signal handlers); the previous disposition is restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if previous is not None:  # None: a handler not set from Python, which cannot be put back
            signal.signal(signal.SIGINT, previous)


def _report_until_done(stream, duration_s: float | None) -> None:
    start = time.monotonic()
    last = 0
    while stream.pipeline.running:
        if duration_s is not None and time.monotonic() - start >= duration_s:
            return
        time.sleep(0.2)
        now = int(time.monotonic() - start)
        if now != last:
            last = now
            st = stream.stage.stats
            latest = stream.stage.latest.status if stream.stage.latest is not None else "-"
            pct = 100.0 * st.frames_feasible / st.frames_solved if st.frames_solved else 0.0
            print(
                f"t={now:4d} s  frames {stream.pipeline.stats.frames_received}  feasible {pct:5.1f} %  "
                f"clients {stream.server.n_clients}  now: {latest}",
                flush=True,
            )


def _run_hologram(args: argparse.Namespace) -> int:
    from study.console.hologram import main

    return main(args.host, args.port, gmr=args.gmr, screenshot=args.screenshot, after_s=args.after)
