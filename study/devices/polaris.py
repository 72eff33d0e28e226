"""The NDI Polaris driver: scikit-surgerynditracker's ``NDITracker`` behind the :class:`PoseSource` interface.

The same class talks to a Polaris Vicra/Spectra on a serial port (tracker type ``polaris``), to a
Polaris Vega over TCP (type ``vega``), and to the CAPI simulator on either transport
(:mod:`study.sim.capi`): the simulator speaks the real wire protocol, so nothing here knows which
it is.

What this class adds to the client:

* a checklist instead of a traceback when the connection fails (cable, power, port name,
  permissions, ROM paths, ``ping``), and an explicit TCP check before ndicapi, which does not report a
  refused connection itself;
* error checking after every frame: ``NDITracker.get_frame`` does not look at ndicapi's error code
  and would hand back the previous frame's values after a lost connection or a bad CRC;
* the port status of each tool (out of volume), read from ndicapi's reply buffer;
* each frame read with the client's own ndicapi calls (its capture command, frame-number and
  transform getters) but without its smoothing buffers, which with the buffer of one sample the
  driver configures return the reply's values unchanged and cost more than the reply itself;
* one :class:`~study.devices.base.PoseFrame` per tool and per *new* device frame, and dropped frames
  counted from gaps in the device frame number (NDI: "use the frame number, not the host clock");
* a receive time-out on the TCP socket so that a device that stops answering raises instead of
  blocking the interpreter (ndicapi holds the GIL while it waits).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import shutil
import socket
import sys
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.devices.base import FrameStatus, PoseFrame
from study.devices.ndi_capi import PORT_OUT_OF_VOLUME, CapiCrcError, CapiDeviceErrorReply
from study.errors import DeviceError
from study.geometry import matrix_from_quaternion
from study.protocol import Protocol

__all__ = ["PolarisConfig", "PolarisTracker", "TrackerLostError"]

log = logging.getLogger(__name__)

_NDI_BAD_CRC = 0x100
_PROBE_EVERY = 8
_WARMUP_FRAMES = 30  # frames after connecting during which polling starts half a period early
_KIND_NAMES = {"polaris": "polaris_vicra", "vega": "polaris_vega"}


def _pose_from_row(row: tuple[float, ...]) -> np.ndarray:
    """The 4x4 pose (mm) of a reported ``(qw, qx, qy, qz, x, y, z)``, the quaternion normalised.

    The arithmetic of :func:`~study.geometry.matrix_from_quaternion` (scipy's ``from_quat`` and
    ``as_matrix``) operation by operation in Python floats, so the pose is the same to the bit
    (``tests/tracker`` checks it) without scipy's per-call set-up, twice per frame.
    """
    w, x, y, z, tx, ty, tz = row
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n >= 1e-12:
        return _pose_from_row_scipy(row)  # raises ValueError, as before
    x, y, z, w = x / n, y / n, z / n, w / n
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array(
        [
            [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw), tx],
            [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw), ty],
            [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2, tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _pose_from_row_scipy(row: tuple[float, ...]) -> np.ndarray:
    """:func:`_pose_from_row` through scipy (which rejects a zero quaternion)."""
    pose = np.eye(4)
    pose[:3, :3] = matrix_from_quaternion(np.asarray(row[:4], dtype=float))
    pose[:3, 3] = row[4:7]
    return pose


class TrackerLostError(DeviceError):
    """The tracker stopped answering (connection closed, cable pulled, time-out)."""


@dataclass(frozen=True)
class PolarisConfig:
    """How to reach a Polaris and which tools to load.

    Attributes
    ----------
    kind : {"polaris", "vega"}
        ``polaris``: Vicra/Spectra on a serial port (``serial_port``); ``vega``: TCP (``host``, ``port``).
    rom_files : tuple of Path
        One NDI tool definition (.rom) per tool, in the order of ``tool_ids``.
    tool_ids : tuple of str
        Names of the tools, e.g. ``("probe", "reference")``.
    serial_port : str or None
        Serial device (``/dev/ttyUSB0``, ``COM3``, or the simulator's pty).
    host, port : str, int
        The Vega's address (default port 8765).
    rate_hz : float
        The tracker's frame rate (Vicra 20 Hz, Vega 60 Hz): the polling period and ``t_s`` follow it.
    read_timeout_s : float
        Socket receive time-out (TCP): a silent device raises :class:`TrackerLostError` after it.
    model : str
        For the record: ``polaris_vicra`` or ``polaris_vega``.
    paced : bool
        True (a real tracker): poll on the device's clock, just after each frame is due.  False:
        poll again as soon as a frame has been read, **for simulated devices on a simulated clock**
        (the CAPI simulator's ``clock="lockstep"``, which measures one frame per request); against a
        real tracker it would only poll in a busy loop.
    """

    kind: str
    rom_files: tuple[Path, ...]
    tool_ids: tuple[str, ...] = ("probe", "reference")
    serial_port: str | None = None
    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 20.0
    read_timeout_s: float = 2.0
    model: str = ""
    paced: bool = True

    def __post_init__(self) -> None:
        if self.kind not in _KIND_NAMES:
            raise ValueError(f"PolarisConfig.kind must be 'polaris' (serial) or 'vega' (TCP), got {self.kind!r}")
        if len(self.rom_files) != len(self.tool_ids):
            raise ValueError(
                f"PolarisConfig: {len(self.rom_files)} ROM files for {len(self.tool_ids)} tools {self.tool_ids}"
            )
        if self.kind == "polaris" and not self.serial_port:
            raise ValueError("PolarisConfig: a serial Polaris needs serial_port (e.g. /dev/ttyUSB0 or COM3)")
        if not 1.0 <= self.rate_hz <= 500.0:
            raise ValueError(f"PolarisConfig.rate_hz must be between 1 and 500 Hz, got {self.rate_hz}")

    @classmethod
    def from_protocol(
        cls,
        protocol: Protocol,
        *,
        serial_port: str | None = None,
        host: str | None = None,
        port: int | None = None,
        rate_hz: float | None = None,
    ) -> PolarisConfig:
        """The protocol's tracker section; a serial port selects the serial path, else TCP.

        The protocol's ``type`` names the model; the transport follows what is given: a serial
        port (argument or protocol) means serial, otherwise TCP to ``host:port``.
        """
        t = protocol.tracker
        serial_port = serial_port if serial_port is not None else (t.serial_port or None)
        kind = "polaris" if serial_port else "vega"
        return cls(
            kind=kind,
            rom_files=(Path(t.probe_rom), Path(t.reference_rom)),
            serial_port=serial_port,
            host=host or t.host,
            port=port or t.port,
            rate_hz=rate_hz or t.rate_hz,
            model=t.type,
        )

    def open(self) -> PolarisTracker:
        """The driver for this tracker, not yet connected (a recipe a capture process can build)."""
        return PolarisTracker(self)

    def describe(self) -> str:
        """``polaris_vicra (CAPI over serial /dev/ttyUSB0)`` or ``polaris_vega (CAPI over TCP 10.0.0.5:8765)``."""
        model = self.model or _KIND_NAMES[self.kind]
        where = f"serial {self.serial_port}" if self.kind == "polaris" else f"TCP {self.host}:{self.port}"
        return f"{model} (CAPI over {where})"

    def client_configuration(self) -> dict[str, Any]:
        """The configuration dictionary scikit-surgerynditracker expects."""
        cfg: dict[str, Any] = {
            "tracker type": self.kind,
            "romfiles": [str(p) for p in self.rom_files],
            "use quaternions": True,
        }
        if self.kind == "vega":
            cfg.update({"ip address": self.host, "port": int(self.port)})
        else:
            cfg["serial port"] = self.serial_port
        return cfg


_SERIAL_CHECKLIST = (
    "  1) Is the tracker's USB/serial cable plugged in at both ends?\n"
    "  2) Is the tracker switched on (power LED steady, not blinking an error)?\n"
    "  3) Is the port name right? (Linux: ls /dev/ttyUSB* /dev/ttyACM*; Windows: Device Manager > Ports)\n"
    "  4) May you open it? (Linux: add yourself to the 'dialout' group and log in again)\n"
    "  5) Is another program (NDI ToolBox, a second study session) holding the port?"
)
_NETWORK_CHECKLIST = (
    "  1) Is the tracker switched on and its network cable plugged in?\n"
    "  2) Is the IP address right, and can you ping it?\n"
    "  3) Is the port right (a Vega listens on 8765)?\n"
    "  4) Does a firewall between this PC and the tracker block the port?\n"
    "  5) For the simulator: is `study sim tracker` running on that port?"
)


def _checklist(config: PolarisConfig) -> str:
    return _SERIAL_CHECKLIST if config.kind == "polaris" else _NETWORK_CHECKLIST


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null (the client runs ``ping`` without redirecting it)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _socket_fds() -> set[int]:
    try:
        names = os.listdir("/proc/self/fd")
    except OSError:
        return set()
    out = set()
    for name in names:
        try:
            if os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                out.add(int(name))
        except OSError:
            continue
    return out


@dataclass
class _Stats:
    frames: int = 0
    dropped: int = 0
    crc_errors: int = 0
    polls: int = 0
    last_frame: int | None = None
    last_new_s: float = 0.0
    gaps: deque = field(default_factory=lambda: deque(maxlen=1000))  # (last seen, next seen) around each gap
    phase: deque = field(default_factory=lambda: deque(maxlen=120))  # t_observed - frame * period


class PolarisTracker:
    """A Polaris (or the CAPI simulator) as a :class:`~study.devices.base.PoseSource`.

    Parameters
    ----------
    config : PolarisConfig

    Examples
    --------
    >>> tracker = PolarisTracker(PolarisConfig.from_protocol(load_protocol(), serial_port="/dev/ttyUSB0"))
    >>> tracker.connect()
    >>> frames = tracker.read()          # one PoseFrame per tool for the next device frame
    >>> tracker.close()
    """

    def __init__(self, config: PolarisConfig) -> None:
        self.config = config
        self._tracker: Any = None
        self._device: Any = None
        self._handles: list[tuple[int, bytes, str]] = []  # (handle, handle byte, tool id)
        self._binary = True
        self._stats = _Stats()
        self._lost = False

    # ------------------------------------------------------------------ PoseSource
    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    @property
    def description(self) -> str:
        return self.config.describe()

    @property
    def tool_ids(self) -> tuple[str, ...]:
        return self.config.tool_ids

    @property
    def frames_dropped(self) -> int:
        """Device frames never seen (gaps in the frame number) since :meth:`connect`."""
        return self._stats.dropped

    @property
    def frames_read(self) -> int:
        return self._stats.frames

    @property
    def crc_errors(self) -> int:
        return self._stats.crc_errors

    @property
    def connected(self) -> bool:
        return self._tracker is not None

    def connect(self) -> None:
        """Open the tracker, load the ROM files, enable the tools and start tracking.

        Raises
        ------
        DeviceError
            With a checklist for the person at the rig (never a raw traceback).
        """
        if self._tracker is not None:
            return
        cfg = self.config
        missing = [str(p) for p in cfg.rom_files if not Path(p).is_file()]
        if missing:
            raise DeviceError(
                f"{cfg.describe()}: tool definition file(s) not found: {', '.join(missing)}. Check the ROM paths in "
                "the protocol's [tracker] section (probe_rom, reference_rom); they are relative to the protocol file."
            )
        if cfg.kind == "vega":
            if shutil.which("ping") is None:
                raise DeviceError(
                    f"{cfg.describe()}: the NDI client pings a network tracker before connecting, and `ping` is not "
                    "installed. Install it (Debian/Ubuntu: sudo apt install iputils-ping) and try again."
                )
            try:
                with socket.create_connection((cfg.host, cfg.port), timeout=3.0):
                    pass
            except OSError as exc:
                raise DeviceError(
                    f"{cfg.describe()}: cannot open a TCP connection "
                    f"({exc.strerror or exc}). Please check:\n{_checklist(cfg)}"
                ) from None
        elif not os.path.exists(str(cfg.serial_port)) and not str(cfg.serial_port).upper().startswith("COM"):
            raise DeviceError(
                f"{cfg.describe()}: serial port {cfg.serial_port} does not exist. Please check:\n{_checklist(cfg)}"
            )

        from sksurgerynditracker.nditracker import NDITracker  # the real client; imported here (it loads ndicapi)

        before = _socket_fds() if cfg.kind == "vega" else set()
        try:
            with _quiet_stdout():
                tracker = NDITracker(cfg.client_configuration())
                tracker.start_tracking()
        except (OSError, ValueError, KeyError) as exc:
            raise DeviceError(
                f"{cfg.describe()}: the tracker did not answer as expected ({exc}). Please check:\n{_checklist(cfg)}"
            ) from None
        self._tracker = tracker
        self._device = tracker._device  # ndicapi handle: needed for the error code and port status after each frame
        self._binary = tracker._capture_string.startswith("BX")
        handles, _ = tracker.get_tool_descriptions()
        self._handles = [(int(h), bytes([int(h)]), tool) for h, tool in zip(handles, cfg.tool_ids)]
        if cfg.kind == "vega":
            self._set_receive_timeout(_socket_fds() - before)
        self._stats = _Stats(last_new_s=time.monotonic())
        self._lost = False
        log.info(
            "%s: tracking %s with %s replies", cfg.describe(), ", ".join(cfg.tool_ids), "BX" if self._binary else "TX"
        )

    def restart_tracking(self) -> None:
        """Stop and start tracking again (``TSTOP:``, ``TSTART:``) on the open connection.

        Cheaper than :meth:`close` and :meth:`connect` (no INIT, no ROM upload).  The frame
        statistics start afresh.  The CAPI simulator's ``demo_mode="per_tstart"`` begins its next
        demonstration at the TSTART.

        Raises
        ------
        DeviceError
            Not connected, or the tracker did not accept the commands (the connection is then closed).
        """
        if self._tracker is None:
            raise DeviceError(f"{self.config.describe()}: restart_tracking() before connect()")
        try:
            self._tracker.stop_tracking()
            self._tracker.start_tracking()
        except (OSError, ValueError) as exc:  # the client closed its ndicapi handle on the error
            self._tracker = self._device = None
            raise DeviceError(
                f"{self.config.describe()}: the tracker did not restart tracking ({exc}); connect again"
            ) from None
        self._stats = _Stats(last_new_s=time.monotonic())

    def _set_receive_timeout(self, fds: set[int]) -> None:
        for fd in fds:
            try:
                s = socket.socket(fileno=fd)
            except OSError:
                continue
            try:
                seconds = int(self.config.read_timeout_s)
                micros = int((self.config.read_timeout_s - seconds) * 1e6)
                s.setsockopt(
                    socket.SOL_SOCKET, socket.SO_RCVTIMEO, np.array([seconds, micros], dtype=np.int64).tobytes()
                )
            except OSError as exc:
                log.debug("cannot set a receive time-out on fd %d: %s", fd, exc)
            finally:
                s.detach()

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        """Block until the next device frame and return one :class:`PoseFrame` per tool.

        Polls the tracker (TX/BX) and skips replies that repeat the last frame number.

        Raises
        ------
        TrackerLostError
            The connection broke or the device stopped answering (``timeout_s`` without a new frame).
        CapiCrcError
            A reply failed its CRC (the frame is lost; the next read may succeed).
        CapiDeviceErrorReply
            The tracker answered ``ERRORxx``.
        """
        if self._tracker is None:
            raise DeviceError(f"{self.config.describe()}: read() before connect()")
        period = 1.0 / self.config.rate_hz
        deadline = time.monotonic() + timeout_s
        # sleep until the next frame is due on the device's clock (estimated from the frame numbers),
        # then poll every millisecond until it is there (unpaced: poll at once, a simulated clock)
        due = self._next_due_s() - time.monotonic() if self.config.paced else 0.0
        if due > 0:
            time.sleep(min(due, timeout_s))
        while True:
            frames = self._poll()
            if frames is not None:
                return frames
            now = time.monotonic()
            if now >= deadline:
                raise TrackerLostError(
                    f"{self.config.describe()}: no new frame for {timeout_s:.1f} s (the frame number stays at "
                    f"{self._stats.last_frame}); is the tracker still tracking?"
                )
            time.sleep(min(max(period / 20.0, 0.0005), deadline - now))

    def _next_due_s(self) -> float:
        """Host time at which the frame after the last one is expected (device clock estimate)."""
        stats = self._stats
        if stats.last_frame is None or not stats.phase:
            return 0.0
        period = 1.0 / self.config.rate_hz
        # each observation bounds the device's frame-0 time from above; the minimum over the last
        # couple of seconds is the estimate (a window, so that a slow device clock is followed).
        # Every PROBE_EVERY-th frame polling starts 1.5 ms early: a poll that still finds the old
        # frame is what keeps the estimate honest (polling only at the estimate would never see a
        # frame earlier than it); the other frames are polled just after they are due, so that a
        # frame costs one poll (each wake-up has to win the GIL back from the rest of the program).
        # For the first frames after connecting, polling starts half a period early: the first
        # observations (the connection's own delays) can lie several milliseconds late, and the
        # 1.5 ms probes alone would take a second to pull the estimate back.
        if stats.frames < _WARMUP_FRAMES:
            offset = -0.5 * period
        else:
            offset = -0.0015 if (stats.last_frame + 1) % _PROBE_EVERY == 0 else 0.0003
        return min(stats.phase) + (stats.last_frame + 1) * period + offset

    def _poll(self) -> list[PoseFrame] | None:
        import ndicapy

        stats = self._stats
        stats.polls += 1
        try:
            frame_numbers, tracking, quality = self._get_frame(ndicapy)
            err = int(ndicapy.ndiGetError(self._device))
        except OSError as exc:  # ndicapy raises for a failed command ("Error 0x0105: ...")
            m = re.search(r"0x([0-9A-Fa-f]+)", str(exc))
            err = int(m.group(1), 16) if m else 0x105
            text = str(exc)
        else:
            text = ndicapy.ndiErrorString(err) if err else ""
        host_time = time.monotonic()
        if err:
            if err == _NDI_BAD_CRC:
                stats.crc_errors += 1
                raise CapiCrcError(
                    f"{self.config.describe()}: a reply failed its CRC check ({text}); that frame is lost"
                )
            if err < 0x100:
                raise CapiDeviceErrorReply(
                    err, f"{self.config.describe()}: the tracker answered ERROR{err:02X} ({text})"
                )
            self._lost = True
            raise TrackerLostError(f"{self.config.describe()}: {text}; the connection to the tracker is lost")
        numbers = [int(f) for f in frame_numbers if f is not None and not math.isnan(f)]
        if not numbers:
            return None
        frame = max(numbers)
        if stats.last_frame is not None and frame <= stats.last_frame:
            return None
        if stats.last_frame is not None and frame > stats.last_frame + 1:
            gap = frame - stats.last_frame - 1
            stats.dropped += gap
            stats.gaps.append((stats.last_frame, frame))
            log.warning(
                "%s: %d frame(s) dropped between %d and %d", self.config.describe(), gap, stats.last_frame, frame
            )
        stats.last_frame = frame
        stats.last_new_s = host_time
        stats.phase.append(host_time - frame / self.config.rate_hz)
        stats.frames += 1
        get_status = ndicapy.ndiGetBXPortStatus if self._binary else ndicapy.ndiGetTXPortStatus
        out = []
        for (handle, handle_byte, tool), row, q in zip(self._handles, tracking, quality):
            port_status = int(get_status(self._device, handle_byte))
            if row is None or not all(map(math.isfinite, row)):
                status, pose = FrameStatus.MISSING, None
            elif port_status & PORT_OUT_OF_VOLUME:
                status, pose = FrameStatus.OUT_OF_VOLUME, None
            else:
                pose = _pose_from_row(row)
                status = FrameStatus.OK
            out.append(
                PoseFrame(
                    frame_number=frame,
                    host_time_s=host_time,
                    tool_id=tool,
                    pose_mm=pose,
                    quality=float(q) if q is not None else math.nan,
                    status=status,
                )
            )
        return out

    def _get_frame(self, ndicapy: Any) -> tuple[list[Any], list[tuple[float, ...] | None], list[float]]:
        """One TX/BX round trip (the client's capture command), then :meth:`_reply_values`."""
        ndicapy.ndiCommand(self._device, self._tracker._capture_string)
        return self._reply_values()

    def _reply_values(self) -> tuple[list[Any], list[tuple[float, ...] | None], list[float]]:
        """Per tool of the last TX/BX reply: its frame number, ``(qw, qx, qy, qz, x, y, z)`` (None: not
        reported) and RMS error, as ``NDITracker.get_frame`` returns them.

        The client's own getters of the reply; its smoothing buffers are left out: the driver never
        configures a ``smoothing buffer``, so they hold one sample and hand its values back unchanged
        (``tests/tracker/test_polaris.py`` compares the two), at a cost of a millisecond per frame.
        """
        tracker, device = self._tracker, self._device
        frame_numbers, tracking, quality = [], [], []
        for _, handle_byte, _ in self._handles:
            frame_numbers.append(tracker._get_frame(device, handle_byte))
            reply = tracker._get_transform(device, handle_byte)
            if reply == "MISSING" or reply == "DISABLED":
                tracking.append(None)
                quality.append(math.nan)
            else:
                tracking.append(tuple(float(v) for v in reply[:7]))
                quality.append(float(reply[7]))
        return frame_numbers, tracking, quality

    def close(self) -> None:
        """Stop tracking and close the connection; safe to call twice and after a lost connection.

        After a lost connection the client's own ``stop_tracking`` would fail and free the ndicapi
        handle, and its ``close`` would then free it again; so a lost device is closed once, directly.
        """
        import ndicapy

        tracker, self._tracker = self._tracker, None
        device, self._device = self._device, None
        if tracker is None:
            return
        if self._lost:
            (ndicapy.ndiCloseNetwork if self.config.kind == "vega" else ndicapy.ndiClose)(device)
            return
        try:
            tracker.stop_tracking()
        except (OSError, ValueError) as exc:  # the client has already closed the ndicapi handle
            log.info("%s: TSTOP failed while closing (%s)", self.config.describe(), exc)
            return
        try:
            tracker.close()
        except (OSError, ValueError) as exc:
            log.info("%s: close failed (%s)", self.config.describe(), exc)

    def __enter__(self) -> PolarisTracker:
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
