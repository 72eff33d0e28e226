"""The CAPI simulator: a simulated NDI Polaris answering the Combined API over TCP or a pseudo-terminal.

:class:`CapiDevice` is the device's command interpreter (transport-free): it answers the command
sequence scikit-surgerynditracker sends (INIT, COMM, GETINFO, PHSR, PHF, PHRQ, PVWR, PINIT, PENA,
VER, TSTART, TX, BX, TSTOP, BEEP) and ``ERRORxx`` for anything else, a bad CRC or a command that is
invalid in the current state.  Its frame counter runs on its own clock at the tracker's rate from
the simulator's epoch, or (``clock="lockstep"``) advances by one frame per TX/BX request; TX/BX
report the latest frame of the :class:`TrackerScenario` (:class:`SimulatorState` holds the clock
and the per-TSTART demonstration queue that all connections share).

:class:`CapiServer` runs one device per connection over TCP (the Vega path) or one device on a
pseudo-terminal (the serial path, a Vicra on USB).  It must run in its **own process**: ndicapi
never releases the GIL, so a simulator thread next to the real client would deadlock
(:func:`study.sim.capi.start_simulator` starts it as a child process).
"""

from __future__ import annotations

import logging
import os
import selectors
import socket
import time
import tty
from dataclasses import dataclass, field

from study.devices.base import FrameStatus
from study.devices.ndi_capi import (
    PORT_ENABLED,
    PORT_INITIALISED,
    PORT_OUT_OF_VOLUME,
    PORT_TOOL_IN_PORT,
    CapiDeviceErrorReply,
    CapiError,
    HandleReport,
    HandleStatus,
    build_bx_reply,
    build_error_reply,
    build_text_reply,
    build_tx_reply,
    parse_command,
)
from study.geometry import quaternion_from_matrix
from study.sim.capi.scenario import SessionDemo, ToolSample, TrackerScenario

__all__ = ["CapiDevice", "CapiServer", "SimulatorState"]

log = logging.getLogger(__name__)

_FIRST_HANDLE = 0x0A
_MAX_HANDLES = 9  # passive tools a Polaris Vicra tracks at once
_ROM_BYTES = 1024
#: how long a command without its carriage return may wait before it is taken as complete (the
#: serial probe of ndicapi writes only the first 10 bytes of its GETINFO command)
_PARTIAL_COMMAND_S = 0.03


class SimulatorState:
    """What every connection of one simulator shares: the frame clock and the per-TSTART demonstrations.

    ``clock="wall"``: frame k is measured at ``epoch_s + (k - first_frame) / rate_hz``;
    ``clock="lockstep"``: every TX/BX reply reports the next frame number (one frame per request), so
    the frame numbers stay consecutive however fast or slow the client polls.  With
    ``demo_mode="per_tstart"`` each ``TSTART:`` begins the next queued demonstration: on the lock-step
    clock at the next frame, on the wall clock with the first frame a TX/BX reply reports after it
    (the participant starts once the recording is under way), so a recording that starts at
    ``TSTART:`` holds the demonstration from its first sample either way.
    """

    def __init__(self, scenario: TrackerScenario, epoch_s: float | None = None) -> None:
        self.scenario = scenario
        self.epoch_s = time.monotonic() if epoch_s is None else epoch_s
        cfg = scenario.config
        self.lockstep = cfg.clock == "lockstep"
        self.per_tstart = cfg.demo_mode == "per_tstart"
        self.last_frame = cfg.first_frame - 1  # lock-step: the last frame number reported
        self.queue: list[SessionDemo] = cfg.queued_demos()
        self.n_started = 0
        self.current: tuple[int | None, SessionDemo | None] | None = None  # (start frame, demonstration)

    def current_frame(self, now_s: float | None = None) -> int:
        """The frame number of the latest frame the camera has measured."""
        cfg = self.scenario.config
        if self.lockstep:
            return max(self.last_frame, cfg.first_frame)
        now_s = time.monotonic() if now_s is None else now_s
        elapsed = max(0.0, now_s - self.epoch_s)
        return cfg.first_frame + int(elapsed * self.scenario.rate_hz)

    def next_frame(self) -> int:
        """The frame a TX/BX reply reports now (lock-step: advances the clock by one frame)."""
        if self.lockstep:
            self.last_frame += 1
            return self.last_frame
        return self.current_frame()

    def begin_demo(self) -> None:
        """At ``TSTART:`` (``per_tstart``): the next queued demonstration starts with the next frame."""
        if not self.per_tstart:
            return
        start = (self.last_frame + 1) if self.lockstep else None  # wall clock: set by the next reply (samples)
        demo = self.queue[self.n_started] if self.n_started < len(self.queue) else None
        if demo is None:
            log.info("CAPI: TSTART with no demonstration queued; the probe rests on the start dot")
        else:
            log.info(
                "CAPI: demonstration %d (seed %d, repetition %d) starts at frame %s",
                self.n_started + 1,
                demo.seed,
                demo.repetition,
                "of the next reply" if start is None else start,
            )
        self.n_started += 1
        self.current = (start, demo)

    def queue_demo(self, demo: SessionDemo) -> tuple[int, int]:
        """Append a demonstration; returns (its 1-based place in the queue, its number of frames)."""
        n = self.scenario.demo_track(demo).n_frames
        self.queue.append(demo)
        return len(self.queue), n

    def samples(self, frame_number: int) -> list[ToolSample]:
        """Every tool's sample for a frame."""
        if not self.per_tstart:
            return self.scenario.frame(frame_number)
        start, demo = self.current if self.current is not None else (self.scenario.config.first_frame, None)
        if start is None:  # the first reply after a wall-clock TSTART
            start = frame_number
            self.current = (start, demo)
        return self.scenario.demo_frame(frame_number, start, demo)


@dataclass
class _Handle:
    tool_index: int
    rom: bytearray = field(default_factory=lambda: bytearray(_ROM_BYTES))
    rom_written: bool = False
    initialised: bool = False
    enabled: bool = False
    priority: str = ""
    to_free: bool = False


class CapiDevice:
    """One simulated tracker's command interpreter.

    Parameters
    ----------
    scenario : TrackerScenario
        The poses it reports; tools are assigned to port handles in the order the client
        requests them (the first ROM is the probe, the second the reference, as the driver sends them).
    epoch_s : float
        ``time.monotonic()`` of the frame ``scenario.config.first_frame``.
    state : SimulatorState, optional
        The clock and demonstration queue shared with the simulator's other connections (a new
        one by default).
    """

    def __init__(
        self, scenario: TrackerScenario, epoch_s: float | None = None, state: SimulatorState | None = None
    ) -> None:
        self.scenario = scenario
        self.state = state if state is not None else SimulatorState(scenario, epoch_s)
        self.epoch_s = self.state.epoch_s
        self.model = scenario.config.tracker_model
        self.initialised = False
        self.tracking = False
        self.handles: dict[int, _Handle] = {}
        self.commands: list[str] = []  # names, in order (for logs and tests)
        self.tracking_replies = 0
        self._faults = {int(n): kind for kind, n in scenario.config.faults}

    # ------------------------------------------------------------------ clock
    def current_frame(self, now_s: float | None = None) -> int:
        """The frame number of the latest frame the camera has measured."""
        return self.state.current_frame(now_s)

    # ------------------------------------------------------------------ dispatch
    def handle_line(self, line: bytes) -> bytes:
        """Answer one command line (``\\r`` optional); never raises."""
        try:
            cmd = parse_command(line)
        except CapiDeviceErrorReply as exc:
            log.info("CAPI: %s", exc)
            return build_error_reply(exc.code)
        self.commands.append(cmd.name)
        method = getattr(self, f"_cmd_{cmd.name.lower()}", None)
        if method is None:
            log.info("CAPI: unsupported command %s", cmd.name)
            return build_error_reply(CapiError.INVALID_COMMAND)
        try:
            return method(cmd.params)
        except CapiDeviceErrorReply as exc:
            log.info("CAPI: %s %s: %s", cmd.name, cmd.params[:20], exc)
            return build_error_reply(exc.code)

    @staticmethod
    def _fail(code: CapiError, message: str) -> CapiDeviceErrorReply:
        return CapiDeviceErrorReply(code, message)

    def _okay(self) -> bytes:
        return build_text_reply("OKAY")

    def _require_init(self) -> None:
        if not self.initialised:
            raise self._fail(CapiError.NOT_INITIALISED, "system not initialised (send INIT: first)")

    def _handle(self, text: str) -> _Handle:
        try:
            h = int(text[:2], 16)
        except ValueError:
            raise self._fail(CapiError.INVALID_PORT_HANDLE, f"invalid port handle {text[:2]!r}") from None
        if h not in self.handles:
            raise self._fail(CapiError.HANDLE_NOT_ALLOCATED, f"handle {h:02X} not allocated")
        return self.handles[h]

    # ------------------------------------------------------------------ commands
    def _cmd_init(self, params: str) -> bytes:
        # INIT frees the port handles: the simulator serves one client at a time, and a serial client
        # that reconnects without a BREAK (ndicapi sends none) would otherwise find the last client's
        # handles still allocated and enabled, its own tools counted after them
        self.initialised = True
        self.tracking = False
        self.handles.clear()
        return self._okay()

    def _cmd_reset(self, params: str) -> bytes:
        self.initialised = False
        self.tracking = False
        self.handles.clear()
        return build_text_reply("RESET")

    def _cmd_comm(self, params: str) -> bytes:
        if len(params) != 5 or not params.isdigit() or params[0] > "7":
            raise self._fail(CapiError.INCORRECT_PARAMETERS, f"COMM parameters {params!r}")
        return self._okay()

    def _cmd_getinfo(self, params: str) -> bytes:
        # what a Polaris Vicra answers to GETINFO:Features.Firmware.Version
        return build_text_reply("Features.Firmware.Version=007.000.012;3;1;0;12;;Current firmware revision number")

    def _cmd_beep(self, params: str) -> bytes:
        if not params.isdigit() or not 1 <= int(params) <= 9:
            raise self._fail(CapiError.PARAMETER_RANGE, f"BEEP count {params!r} (1-9)")
        return build_text_reply("1")

    def _cmd_ver(self, params: str) -> bytes:
        self._require_init()
        if params not in ("0", "4", "5"):
            raise self._fail(CapiError.PARAMETER_RANGE, f"VER reply option {params!r}")
        text = (
            f"{self.model.name} Control Firmware\n"
            "NDI S/N: P9-SIM01\n"
            "Characterization Date: 01/01/26\n"
            f"Freeze Tag:{self.model.freeze_tag}\n"
            "Freeze Date: 01/01/26\n"
            "(C) Northern Digital Inc. (simulated: study.sim.capi)\n"
        )
        return build_text_reply(text)

    def _cmd_phsr(self, params: str) -> bytes:
        self._require_init()
        option = params or "00"
        selectors_ = {
            "00": lambda h: True,
            "01": lambda h: h.to_free,
            "02": lambda h: h.rom_written and not h.initialised,
            "03": lambda h: h.initialised and not h.enabled,
            "04": lambda h: h.enabled,
        }
        if option not in selectors_:
            raise self._fail(CapiError.PARAMETER_RANGE, f"PHSR reply option {option!r}")
        chosen = [(n, h) for n, h in sorted(self.handles.items()) if selectors_[option](h)]
        parts = [f"{len(chosen):02X}"]
        for n, h in chosen:
            parts.append(f"{n:02X}{self._port_bits(h):03X}")
        return build_text_reply("".join(parts))

    def _cmd_phf(self, params: str) -> bytes:
        self._require_init()
        h = self._handle(params)
        del self.handles[int(params[:2], 16)]
        del h
        return self._okay()

    def _cmd_phrq(self, params: str) -> bytes:
        self._require_init()
        if len(self.handles) >= _MAX_HANDLES:
            raise self._fail(CapiError.HANDLES_FULL, "all handles have been allocated")
        n = _FIRST_HANDLE
        while n in self.handles:
            n += 1
        self.handles[n] = _Handle(tool_index=len(self.handles))
        return build_text_reply(f"{n:02X}")

    def _cmd_pvwr(self, params: str) -> bytes:
        self._require_init()
        h = self._handle(params)
        try:
            address = int(params[2:6], 16)
            data = bytes.fromhex(params[6:])
        except ValueError:
            raise self._fail(CapiError.INCORRECT_PARAMETERS, "PVWR: address or data not hexadecimal") from None
        if len(data) != 64 or address % 64 or address + 64 > _ROM_BYTES:
            raise self._fail(CapiError.PARAMETER_RANGE, f"PVWR: {len(data)} bytes at address {address:04X}")
        h.rom[address : address + 64] = data
        h.rom_written = True
        return self._okay()

    def _cmd_pinit(self, params: str) -> bytes:
        self._require_init()
        h = self._handle(params)
        if not h.rom_written:
            raise self._fail(CapiError.NO_TOOL, "no tool definition (ROM) loaded for this handle")
        h.initialised = True
        return self._okay()

    def _cmd_pena(self, params: str) -> bytes:
        self._require_init()
        h = self._handle(params)
        if not h.initialised:
            raise self._fail(CapiError.PORT_NOT_INITIALISED, "port handle not initialised")
        priority = params[2:3]
        if priority not in ("S", "D", "B"):
            raise self._fail(CapiError.INVALID_PRIORITY, f"tracking priority {priority!r}")
        h.enabled = True
        h.priority = priority
        return self._okay()

    def _cmd_pdis(self, params: str) -> bytes:
        self._require_init()
        self._handle(params).enabled = False
        return self._okay()

    def _cmd_tstart(self, params: str) -> bytes:
        self._require_init()
        self.tracking = True
        self.state.begin_demo()
        return self._okay()

    def _cmd_tstop(self, params: str) -> bytes:
        self._require_init()
        self.tracking = False
        return self._okay()

    def _cmd_tx(self, params: str) -> bytes:
        return self._inject(build_tx_reply(self._reports(params), 0))

    def _cmd_bx(self, params: str) -> bytes:
        return self._inject(build_bx_reply(self._reports(params), 0))

    def _inject(self, reply: bytes) -> bytes:
        """Apply a scripted fault to the n-th tracking reply (scenario ``faults``)."""
        self.tracking_replies += 1
        kind = self._faults.get(self.tracking_replies)
        if kind == "bad_crc":
            log.info("CAPI: corrupting the CRC of tracking reply %d", self.tracking_replies)
            if reply.endswith(b"\r"):  # text: flip a CRC digit
                digit = reply[-2:-1]
                return reply[:-2] + (b"0" if digit != b"0" else b"1") + b"\r"
            return reply[:-1] + bytes([reply[-1] ^ 0xFF])
        if kind == "truncate":
            log.info("CAPI: truncating tracking reply %d", self.tracking_replies)
            return reply[: len(reply) // 2]
        return reply

    # ------------------------------------------------------------------ tracking data
    @staticmethod
    def _port_bits(h: _Handle) -> int:
        bits = PORT_TOOL_IN_PORT if h.rom_written else 0
        if h.initialised:
            bits |= PORT_INITIALISED
        if h.enabled:
            bits |= PORT_ENABLED
        return bits

    def _reports(self, params: str) -> list[HandleReport]:
        if not self.tracking:
            raise self._fail(CapiError.INVALID_MODE, "TX/BX outside tracking mode (send TSTART: first)")
        try:
            mode = int(params or "0001", 16)
        except ValueError:
            raise self._fail(CapiError.INCORRECT_PARAMETERS, f"reply option {params!r}") from None
        frame = self.state.next_frame()
        samples = self.state.samples(frame)
        not_normally_reported = bool(mode & 0x0800)
        out = []
        for n, h in sorted(self.handles.items()):
            if not h.enabled:
                out.append(HandleReport(n, HandleStatus.DISABLED))
                continue
            bits = self._port_bits(h)
            sample = samples[h.tool_index] if h.tool_index < len(samples) else None
            if sample is None or sample.pose_mm is None or sample.status is FrameStatus.MISSING:
                out.append(HandleReport(n, HandleStatus.MISSING, port_status=bits, frame_number=frame))
                continue
            if sample.status is FrameStatus.OUT_OF_VOLUME:
                bits |= PORT_OUT_OF_VOLUME
                if not not_normally_reported:
                    out.append(HandleReport(n, HandleStatus.MISSING, port_status=bits, frame_number=frame))
                    continue
            quat = (
                sample.quaternion if sample.quaternion is not None else quaternion_from_matrix(sample.pose_mm[:3, :3])
            )
            q = tuple(quat.tolist())
            t = tuple(sample.pose_mm[:3, 3].tolist())
            out.append(HandleReport(n, HandleStatus.VALID, q, t, float(sample.rms_mm), bits, frame))  # type: ignore[arg-type]
        return out


class CapiServer:
    """Serve :class:`CapiDevice` over TCP (``transport="tcp"``) or a pseudo-terminal (``"pty"``).

    Parameters
    ----------
    scenario : TrackerScenario
    transport : {"tcp", "pty"}
    host : str
        Bind address for TCP (loopback by default).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`open`).
    """

    def __init__(
        self, scenario: TrackerScenario, *, transport: str = "tcp", host: str = "127.0.0.1", port: int = 8765
    ) -> None:
        if transport not in ("tcp", "pty"):
            raise ValueError(f"transport must be 'tcp' or 'pty', got {transport!r}")
        self.scenario = scenario
        self.transport = transport
        self.host = host
        self.port = port
        self.pty_name: str | None = None
        self.epoch_s = time.monotonic()
        self.state = SimulatorState(scenario, self.epoch_s)
        self._parent_buffer = b""
        self._sel = selectors.DefaultSelector()
        self._listener: socket.socket | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._buffers: dict[int, bytearray] = {}
        self._partial_since: dict[int, float] = {}
        self._devices: dict[int, CapiDevice] = {}
        self._conns: dict[int, socket.socket] = {}
        self._running = False

    def open(self) -> None:
        """Bind the TCP port or create the pseudo-terminal (then :attr:`port` / :attr:`pty_name` are set)."""
        if self.transport == "tcp":
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.host, self.port))
            srv.listen(4)
            srv.setblocking(False)
            self.port = srv.getsockname()[1]
            self._listener = srv
            self._sel.register(srv, selectors.EVENT_READ, "accept")
        else:
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no CR/NL translation: the line must carry raw CAPI bytes
            self._master, self._slave = master, slave  # keep the slave open: no EIO between client sessions
            self.pty_name = os.ttyname(slave)
            os.set_blocking(master, False)
            self._buffers[master] = bytearray()
            self._devices[master] = CapiDevice(self.scenario, state=self.state)
            self._sel.register(master, selectors.EVENT_READ, "pty")

    def watch_parent(self, fd: int, reply_fd: int | None = None) -> None:
        """Shut down when ``fd`` (the read end of a pipe from the parent process) reaches end of file.

        :func:`study.sim.capi.start_simulator` passes the child's stdin: if the parent dies without
        stopping the simulator, the pipe closes and the simulator exits instead of lingering.  Lines
        ``{"demo": {"seed": s, "repetition": r, "traits": {...}}}`` on it queue a ``per_tstart``
        demonstration; each is answered on ``reply_fd`` with ``{"queued": n, "n_frames": m}`` (or
        ``{"error": ...}``).
        """
        self._reply_fd = reply_fd
        os.set_blocking(fd, False)
        self._sel.register(fd, selectors.EVENT_READ, "parent")

    def serve_forever(self, stop_after_s: float | None = None) -> None:
        """Answer commands until :meth:`shutdown` (or ``stop_after_s``, for tests)."""
        self._running = True
        deadline = None if stop_after_s is None else time.monotonic() + stop_after_s
        while self._running:
            timeout = 0.01 if self._partial_since else 0.5
            # the parent's demonstration requests first: a TSTART that follows one must find it queued
            for key, _ in sorted(self._sel.select(timeout), key=lambda ev: ev[0].data != "parent"):
                if key.data == "accept":
                    self._accept()
                elif key.data == "parent":
                    try:
                        data = os.read(key.fd, 4096)
                        gone = data == b""
                    except BlockingIOError:
                        data, gone = b"", False
                    except OSError:
                        data, gone = b"", True
                    if data:
                        self._parent_lines(data)
                    if gone:
                        log.info("CAPI: the parent process is gone; stopping")
                        self._running = False
                else:
                    self._read(key.fd if isinstance(key.fileobj, int) else key.fileobj.fileno())
            self._expire_partial()
            if deadline is not None and time.monotonic() > deadline:
                break

    def shutdown(self) -> None:
        self._running = False

    def _parent_lines(self, data: bytes) -> None:
        """Queue the demonstrations the parent asked for (one JSON line each) and acknowledge them."""
        import json

        self._parent_buffer += data
        while b"\n" in self._parent_buffer:
            line, self._parent_buffer = self._parent_buffer.split(b"\n", 1)
            if not line.strip():
                continue
            try:
                request = json.loads(line)
                place, n_frames = self.state.queue_demo(SessionDemo.from_dict(request["demo"]))
                reply = {"queued": place, "n_frames": n_frames}
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("CAPI: bad request from the parent process: %s", exc)
                reply = {"error": f"bad demonstration request {line[:120]!r}: {exc}"}
            if getattr(self, "_reply_fd", None) is not None:
                os.write(self._reply_fd, (json.dumps(reply) + "\n").encode("utf-8"))

    def close(self) -> None:
        for conn in list(self._conns.values()):
            conn.close()
        self._conns.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._sel.close()

    # ------------------------------------------------------------------ io
    def _accept(self) -> None:
        assert self._listener is not None
        try:
            conn, addr = self._listener.accept()
        except BlockingIOError:
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        fd = conn.fileno()
        self._conns[fd] = conn
        self._buffers[fd] = bytearray()
        self._devices[fd] = CapiDevice(self.scenario, state=self.state)
        self._sel.register(conn, selectors.EVENT_READ, "conn")
        log.info("CAPI: client connected from %s:%d", *addr)

    def _drop(self, fd: int) -> None:
        conn = self._conns.pop(fd, None)
        if conn is not None:
            self._sel.unregister(conn)
            conn.close()
            log.info("CAPI: client disconnected")
        self._buffers.pop(fd, None)
        self._devices.pop(fd, None)
        self._partial_since.pop(fd, None)

    def _read(self, fd: int) -> None:
        try:
            data = self._conns[fd].recv(4096) if fd in self._conns else os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b"" if fd in self._conns else None  # a pty master reads EIO while no client is open
        if data is None:
            return
        if not data:
            if fd in self._conns:
                self._drop(fd)
            return
        buf = self._buffers[fd]
        buf += data
        self._process(fd)

    def _process(self, fd: int) -> None:
        buf = self._buffers[fd]
        while True:
            if buf[:1] == b"\x00":  # a serial BREAK arrives as a NUL byte: reset
                del buf[:1]
                self._devices[fd] = CapiDevice(self.scenario, state=self.state)
                self._write(fd, build_text_reply("RESET"))
                continue
            end = buf.find(b"\r")
            if end < 0:
                break
            line = bytes(buf[: end + 1])
            del buf[: end + 1]
            self._write(fd, self._devices[fd].handle_line(line))
        if buf:
            self._partial_since.setdefault(fd, time.monotonic())
        else:
            self._partial_since.pop(fd, None)

    def _expire_partial(self) -> None:
        now = time.monotonic()
        for fd, since in list(self._partial_since.items()):
            if now - since < _PARTIAL_COMMAND_S:
                continue
            buf = self._buffers.get(fd)
            self._partial_since.pop(fd, None)
            if not buf:
                continue
            line = bytes(buf)
            buf.clear()
            if line.startswith(b"GETINFO:"):
                # ndicapi's serial probe sends only "GETINFO:Fe" (10 of its bytes): answer it like the device
                log.info("CAPI: answering the truncated probe command %r", line)
                self._write(fd, self._devices[fd]._cmd_getinfo(""))
            else:
                log.info("CAPI: dropping an incomplete command %r", line[:40])

    def _write(self, fd: int, data: bytes) -> None:
        if fd in self._conns:
            conn = self._conns[fd]
            try:
                conn.setblocking(True)
                conn.sendall(data)
                conn.setblocking(False)
            except OSError:
                self._drop(fd)
        else:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(fd, view)
                except BlockingIOError:
                    time.sleep(0.001)
                    continue
                except OSError:
                    return
                view = view[n:]
