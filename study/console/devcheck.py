"""Device checks for the console's Devices panel: connect with the real driver, read briefly, report.

Each check opens the device with the same driver the recorders use (the Polaris driver on
scikit-surgerynditracker for the tracker, the FRI remote for the robot), reads for a short time and
returns a :class:`DeviceStatus`: connected, frame rate, dropped frames, quality and which tools are
seen.  A device that cannot be reached gives ``connected=False`` and the driver's own message (its
checklist of what to verify).

The checks run in a child process (``python -m study.console.devcheck``, one JSON line on stdout):
ndicapi holds the interpreter lock while it waits for the tracker, which would freeze the console's
window if the check ran on one of its threads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["DeviceStatus", "check_robot", "check_tracker", "run_checks"]

log = logging.getLogger(__name__)


@dataclass
class DeviceStatus:
    """The state of one device as the panel shows it.

    Attributes
    ----------
    device : str
        ``tracker``, ``robot`` or ``headset``.
    connected : bool
    description : str
        Which device and link (``polaris_vega (CAPI over TCP 127.0.0.1:8765)``).
    rate_hz : float
        Frames per second measured during the check (NaN if none).
    frames, dropped : int
        Frames read and frames missing from the device's counter during the check.
    quality : str
        Tracker: RMS marker error per tool (mm); robot: the FRI quality; headset: clients.
    visibility : str
        Tracker: per tool, the fraction of frames in which it was seen.
    message : str
        What went wrong and what to check, if anything.
    """

    device: str
    connected: bool
    description: str = ""
    rate_hz: float = math.nan
    frames: int = 0
    dropped: int = 0
    quality: str = ""
    visibility: str = ""
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def check_tracker(
    host: str,
    port: int,
    *,
    protocol: str | None = None,
    rate_hz: float | None = None,
    model: str | None = None,
    seconds: float = 1.0,
) -> DeviceStatus:
    """Connect to a Polaris over CAPI/TCP (or the simulator), read for ``seconds`` and report.

    ``rate_hz`` and ``model`` override the protocol's tracker (the simulator runs as a Vega at 60 Hz).
    """
    from study.devices.polaris import PolarisConfig, PolarisTracker
    from study.protocol import load_protocol

    proto = load_protocol(protocol)
    config = PolarisConfig.from_protocol(proto, host=host, port=port, rate_hz=rate_hz)
    if model:
        config = dataclasses.replace(config, model=model)
    status = DeviceStatus("tracker", False, config.describe())
    tracker = PolarisTracker(config)
    try:
        tracker.connect()
    except Exception as exc:
        status.message = f"{exc}"
        return status
    seen: dict[str, int] = {}
    rms: dict[str, list[float]] = {}
    n = 0
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            frames = tracker.read(1.0)
            n += 1
            for f in frames:
                seen.setdefault(f.tool_id, 0)
                if f.ok:
                    seen[f.tool_id] += 1
                    rms.setdefault(f.tool_id, []).append(f.quality)
        status.connected = True
        status.rate_hz = n / max(time.monotonic() - t0, 1e-9)
        status.frames = n
        status.dropped = int(tracker.frames_dropped)
        status.visibility = ", ".join(f"{tool} {100.0 * k / max(n, 1):.0f} %" for tool, k in seen.items())
        status.quality = (
            ", ".join(f"{tool} {sum(v) / len(v):.2f} mm RMS" for tool, v in rms.items() if v) or "no tool seen"
        )
        if not any(seen.values()):
            status.message = (
                "connected, but no tool is visible: check the ROM files and that the markers face the camera"
            )
    except Exception as exc:
        status.message = f"connected, then lost: {exc}"
    finally:
        tracker.close()
    return status


def check_robot(port: int, *, seconds: float = 0.5, connect_timeout_s: float = 2.0) -> DeviceStatus:
    """Bind the FRI remote port, wait for the KRC's measurement packets and report (monitor mode only)."""
    from study.devices.fri.codec import FriQuality
    from study.devices.fri.remote import FriRemote

    status = DeviceStatus("robot", False, f"kuka_lwr4plus (FRI 1.x, remote UDP 127.0.0.1:{port})")
    remote = FriRemote(port)
    try:
        remote.open()
        first = remote.wait_first(connect_timeout_s)
    except Exception as exc:
        remote.close()
        status.message = (
            f"{exc}. Check that the KRL program has called friOpen towards this PC and port {port}, "
            "and that nothing else has bound the port"
        )
        return status
    try:
        n = 0
        t0 = time.monotonic()
        last = first
        while time.monotonic() - t0 < seconds:
            got = remote.exchange(0.1)
            n += len(got)
            if got:
                last = got[-1]
        c = remote.counters
        status.connected = True
        status.rate_hz = n / max(time.monotonic() - t0, 1e-9)
        status.frames = n
        status.dropped = int(c.n_missing)
        try:
            status.quality = FriQuality(int(last.msr.quality)).name
        except ValueError:
            status.quality = str(last.msr.quality)
        status.extra = {"joints_rad": [float(v) for v in last.msr.msr_jnt_pos]}
    finally:
        remote.close()
    return status


def run_checks(
    tracker: tuple[str, int] | None,
    robot_port: int | None,
    *,
    protocol: str | None = None,
    tracker_rate_hz: float | None = None,
    tracker_model: str | None = None,
    timeout_s: float = 20.0,
) -> list[DeviceStatus]:
    """Run the tracker and robot checks in a child process; returns one status per device asked for."""
    cmd = [sys.executable, "-m", "study.console.devcheck"]
    if tracker is not None:
        cmd += ["--tracker", f"{tracker[0]}:{tracker[1]}"]
        if tracker_rate_hz:
            cmd += ["--tracker-rate", repr(float(tracker_rate_hz))]
        if tracker_model:
            cmd += ["--tracker-model", tracker_model]
    if robot_port is not None:
        cmd += ["--robot-port", str(robot_port)]
    if protocol:
        cmd += ["--protocol", str(protocol)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return [
            DeviceStatus(d, False, message=f"the device check did not finish within {timeout_s:.0f} s")
            for d in _asked(tracker, robot_port)
        ]
    line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    try:
        rows = json.loads(line)
    except json.JSONDecodeError:
        err = out.stderr.strip()[-400:]
        return [
            DeviceStatus(d, False, message=f"the device check failed: {err or 'no output'}")
            for d in _asked(tracker, robot_port)
        ]
    return [DeviceStatus(**r) for r in rows]


def _asked(tracker: Any, robot_port: Any) -> list[str]:
    return [d for d, v in (("tracker", tracker), ("robot", robot_port)) if v is not None]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m study.console.devcheck", description="check the tracker and the robot link"
    )
    parser.add_argument("--tracker", default=None, metavar="HOST:PORT")
    parser.add_argument("--tracker-rate", type=float, default=None)
    parser.add_argument("--tracker-model", default=None)
    parser.add_argument("--robot-port", type=int, default=None)
    parser.add_argument("--protocol", default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    out = []
    if args.tracker:
        host, _, port = args.tracker.rpartition(":")
        out.append(
            check_tracker(host, int(port), protocol=args.protocol, rate_hz=args.tracker_rate, model=args.tracker_model)
        )
    if args.robot_port is not None:
        out.append(check_robot(args.robot_port))
    sys.stdout.write(json.dumps([asdict(s) for s in out], default=str) + "\n")  # machine-readable, for the console
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
