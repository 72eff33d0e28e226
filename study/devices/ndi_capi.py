"""The NDI Combined API (CAPI) wire format: CRC16, command and reply framing, TX and BX replies.

One codec serves both ends of the link: the CAPI simulator (:mod:`study.sim.capi`) builds replies
with it, and the tests, the fuzzing and the driver's own checks parse replies with it.  The real
client stays scikit-surgerynditracker on top of ndicapi; this module does not replace it, it
describes exactly what goes over the wire so that both sides can be checked against each other.

Framing (NDI Polaris/Vega API guide; PlusToolkit ndicapi):

* command: ``NAME:params`` + 4 upper-case hex digits of CRC16 over ``NAME:params`` + ``\\r``
  (a command written ``NAME params\\r`` carries no CRC);
* text reply: ``body`` + CRC16 of the body as 4 hex digits + ``\\r`` (the body may contain ``\\n``);
* error reply: ``ERRORxx`` + CRC + ``\\r``;
* binary BX reply: start sequence ``C4 A5``, u16 body length N, u16 CRC of the 4 header bytes, the
  body, u16 CRC of the body (little endian; N + 8 bytes in total).

The CRC is CRC-16/ARC (polynomial 0x8005 reflected = 0xA001, initial value 0, no final xor); it is
written by hand because it is twelve lines and the check values are known (``INIT:`` -> E3A5).
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from enum import IntEnum

from study.devices.base import CorruptFrameError
from study.errors import DeviceError

__all__ = [
    "BX_START",
    "PORT_ENABLED",
    "PORT_INITIALISED",
    "PORT_OUT_OF_VOLUME",
    "PORT_PARTIALLY_OUT_OF_VOLUME",
    "PORT_TOOL_IN_PORT",
    "CapiCommand",
    "CapiCrcError",
    "CapiDeviceErrorReply",
    "CapiError",
    "CapiReplyError",
    "CapiTruncatedError",
    "HandleReport",
    "HandleStatus",
    "TrackingReply",
    "build_bx_reply",
    "build_error_reply",
    "build_text_reply",
    "build_tx_reply",
    "crc16",
    "error_message",
    "frame_command",
    "parse_bx_reply",
    "parse_command",
    "parse_text_reply",
    "parse_tx_reply",
]

BX_START = b"\xc4\xa5"  # 0xA5C4 little endian
#: port status bits (TX/BX), NDI API guide
PORT_TOOL_IN_PORT = 0x01
PORT_INITIALISED = 0x10
PORT_ENABLED = 0x20
PORT_OUT_OF_VOLUME = 0x40
PORT_PARTIALLY_OUT_OF_VOLUME = 0x80

_CRC_TABLE = []
for _byte in range(256):
    _crc = _byte
    for _ in range(8):
        _crc = (_crc >> 1) ^ 0xA001 if _crc & 1 else _crc >> 1
    _CRC_TABLE.append(_crc)
del _byte, _crc


def crc16(data: bytes) -> int:
    """CRC-16/ARC of ``data`` as the CAPI computes it (``crc16(b"INIT:") == 0xE3A5``)."""
    crc = 0
    for b in data:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ b) & 0xFF]
    return crc


class CapiError(IntEnum):
    """CAPI error codes the simulator emits (``ERRORxx``), with ndicapi's names."""

    INVALID_COMMAND = 0x01
    TOO_LONG = 0x02
    TOO_SHORT = 0x03
    BAD_COMMAND_CRC = 0x04
    INCORRECT_PARAMETERS = 0x07
    INVALID_PORT_HANDLE = 0x08
    INVALID_PRIORITY = 0x09
    INVALID_MODE = 0x0C
    NO_TOOL = 0x0D
    PORT_NOT_INITIALISED = 0x0E
    PORT_NOT_ENABLED = 0x0F
    NOT_INITIALISED = 0x10
    PARAMETER_RANGE = 0x23
    HANDLE_NOT_ALLOCATED = 0x2B
    HANDLES_FULL = 0x2D


_ERROR_TEXT = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x05: "time-out on command execution",
    0x07: "incorrect number of command parameters",
    0x08: "invalid port handle selected",
    0x09: "invalid tracking priority selected (must be S, D or B)",
    0x0C: "command is invalid while in the current mode",
    0x0D: "no tool assigned to the selected port handle",
    0x0E: "selected port handle not initialised",
    0x0F: "selected port handle not enabled",
    0x10: "system not initialised",
    0x23: "command parameter out of range",
    0x2B: "requested handle has not been allocated",
    0x2C: "requested handle has become unoccupied",
    0x2D: "all handles have been allocated",
}


def error_message(code: int) -> str:
    """A readable text for a CAPI error code (``0x2B`` -> "requested handle has not been allocated")."""
    return _ERROR_TEXT.get(code, f"device error 0x{code:02X}")


class CapiReplyError(DeviceError):
    """A reply from the tracker that cannot be used (bad CRC, truncated, malformed, or ERRORxx)."""


class CapiCrcError(CapiReplyError, CorruptFrameError):
    """The CRC of a reply (or of a command, on the device side) does not match its content."""


class CapiTruncatedError(CapiReplyError):
    """A reply ended before the length its framing announces."""


class CapiDeviceErrorReply(CapiReplyError):
    """The device answered ``ERRORxx``; ``code`` is the CAPI error code."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


# ----------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class CapiCommand:
    """One parsed command: ``name`` (``"BX"``), ``params`` (``"0801"``), whether it had a CRC."""

    name: str
    params: str
    had_crc: bool


_NAME_RE = re.compile(rb"^[A-Z0-9]+")


def frame_command(text: str) -> bytes:
    """``"INIT:"`` -> ``b"INIT:E3A5\\r"`` (the CRC covers name, colon and parameters)."""
    raw = text.encode("ascii")
    if b":" in raw:
        return raw + f"{crc16(raw):04X}".encode() + b"\r"
    return raw + b"\r"


def parse_command(line: bytes) -> CapiCommand:
    """Parse one command line (with or without the trailing ``\\r``), checking its CRC.

    Raises
    ------
    CapiDeviceErrorReply
        ``code`` INVALID_COMMAND for a line that is not a command, BAD_COMMAND_CRC for a CRC
        mismatch (the device answers these with ``ERRORxx``).
    """
    line = line.rstrip(b"\r")
    m = _NAME_RE.match(line)
    if not m:
        raise CapiDeviceErrorReply(CapiError.INVALID_COMMAND, f"not a CAPI command: {line[:40]!r}")
    name = m.group(0).decode("ascii")
    rest = line[len(name) :]
    if rest.startswith(b":"):
        if len(rest) < 5:
            raise CapiDeviceErrorReply(CapiError.BAD_COMMAND_CRC, f"{name}: command without its CRC: {line[:40]!r}")
        body, crc_text = line[:-4], line[-4:]
        try:
            crc = int(crc_text.decode("ascii"), 16)
        except (UnicodeDecodeError, ValueError):
            raise CapiDeviceErrorReply(
                CapiError.BAD_COMMAND_CRC, f"{name}: CRC {crc_text!r} is not 4 hex digits"
            ) from None
        if crc16(body) != crc:
            raise CapiDeviceErrorReply(
                CapiError.BAD_COMMAND_CRC, f"{name}: CRC {crc:04X} does not match {crc16(body):04X}"
            )
        params = body[len(name) + 1 :]
        had_crc = True
    elif rest.startswith(b" ") or not rest:
        params = rest[1:]
        had_crc = False
    else:
        raise CapiDeviceErrorReply(CapiError.INVALID_COMMAND, f"not a CAPI command: {line[:40]!r}")
    try:
        return CapiCommand(name=name, params=params.decode("ascii"), had_crc=had_crc)
    except UnicodeDecodeError:
        raise CapiDeviceErrorReply(CapiError.INVALID_COMMAND, f"{name}: parameters are not ASCII") from None


# ----------------------------------------------------------------------------- text replies


def build_text_reply(body: str) -> bytes:
    """``"OKAY"`` -> ``b"OKAYA896\\r"``."""
    raw = body.encode("ascii")
    return raw + f"{crc16(raw):04X}".encode() + b"\r"


def build_error_reply(code: int) -> bytes:
    """``ERRORxx`` with its CRC."""
    return build_text_reply(f"ERROR{int(code):02X}")


def parse_text_reply(raw: bytes) -> str:
    """Check the CRC of a text reply and return its body; ``ERRORxx`` raises.

    Raises
    ------
    CapiTruncatedError
        No ``\\r`` terminator, or shorter than a CRC.
    CapiCrcError
        The CRC does not match the body.
    CapiDeviceErrorReply
        The body is ``ERRORxx``.
    """
    if not raw.endswith(b"\r"):
        raise CapiTruncatedError(f"text reply without its carriage return (cut after {len(raw)} bytes): {raw[:40]!r}")
    raw = raw[:-1]
    if len(raw) < 4:
        raise CapiTruncatedError(f"text reply of {len(raw)} bytes is shorter than its 4-digit CRC: {raw!r}")
    body, crc_text = raw[:-4], raw[-4:]
    try:
        crc = int(crc_text.decode("ascii"), 16)
        if not re.fullmatch(rb"[0-9A-Fa-f]{4}", crc_text):
            raise ValueError
    except (UnicodeDecodeError, ValueError):
        raise CapiCrcError(f"text reply CRC {crc_text!r} is not 4 hex digits") from None
    if crc16(body) != crc:
        raise CapiCrcError(f"text reply CRC {crc:04X} does not match its content ({crc16(body):04X}): {body[:40]!r}")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise CapiReplyError(f"text reply is not ASCII: {body[:40]!r}") from None
    if text.startswith("ERROR"):
        try:
            code = int(text[5:7], 16)
        except ValueError:
            raise CapiReplyError(f"malformed error reply {text!r}") from None
        raise CapiDeviceErrorReply(code, f"the tracker answered ERROR{code:02X}: {error_message(code)}")
    return text


# ----------------------------------------------------------------------------- tracking replies


class HandleStatus(IntEnum):
    """BX handle status byte."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


@dataclass(frozen=True, eq=False)
class HandleReport:
    """What a TX/BX reply says about one port handle.

    Attributes
    ----------
    handle : int
    status : HandleStatus
    q_wxyz : tuple of 4 float, or None
        Rotation quaternion (scalar first); None when missing or disabled.
    t_mm : tuple of 3 float, or None
        Translation in mm.
    rms_mm : float
        RMS marker fit error (mm); NaN when missing or disabled.
    port_status : int
        Port status bits (``PORT_*``); 0 when disabled.
    frame_number : int
        The device frame counter; 0 when disabled.
    """

    handle: int
    status: HandleStatus
    q_wxyz: tuple[float, float, float, float] | None = None
    t_mm: tuple[float, float, float] | None = None
    rms_mm: float = math.nan
    port_status: int = 0
    frame_number: int = 0


@dataclass(frozen=True, eq=False)
class TrackingReply:
    """A parsed TX or BX reply: one report per handle and the system status."""

    handles: tuple[HandleReport, ...]
    system_status: int

    def by_handle(self, handle: int) -> HandleReport:
        for h in self.handles:
            if h.handle == handle:
                return h
        raise KeyError(f"handle {handle:02X} is not in the reply")


def _signed_field(value: float, scale: float, digits: int, what: str) -> str:
    n = int(round(value / scale))
    limit = 10**digits - 1
    if abs(n) > limit:
        raise ValueError(f"{what} {value} does not fit the TX field (limit {limit * scale})")
    return f"{'+' if n >= 0 else '-'}{abs(n):0{digits}d}"


def build_tx_reply(handles: list[HandleReport] | tuple[HandleReport, ...], system_status: int = 0) -> bytes:
    """The TX reply (mode 0x0001: transforms and status), CRC and ``\\r`` included.

    Quaternion components are written to 1e-4, translations to 0.01 mm and the RMS error to 1e-4 mm
    (the CAPI's quantisation).
    """
    parts = [f"{len(handles):02X}"]
    for h in handles:
        parts.append(f"{h.handle:02X}")
        if h.status is HandleStatus.DISABLED:
            parts.append("DISABLED")
        elif h.status is HandleStatus.MISSING or h.q_wxyz is None or h.t_mm is None:
            parts.append("MISSING")
        else:
            q = "".join(_signed_field(v, 1e-4, 5, "quaternion component") for v in h.q_wxyz)
            t = "".join(_signed_field(v, 1e-2, 6, "translation (mm)") for v in h.t_mm)
            e = _signed_field(0.0 if math.isnan(h.rms_mm) else h.rms_mm, 1e-4, 5, "RMS error (mm)")
            parts.append(q + t + e)
        if h.status is not HandleStatus.DISABLED:
            parts.append(f"{h.port_status:08X}{h.frame_number & 0xFFFFFFFF:08X}")
        parts.append("\n")
    parts.append(f"{system_status:04X}")
    return build_text_reply("".join(parts))


def _parse_signed(text: str, scale: float, what: str) -> float:
    if len(text) < 2 or text[0] not in "+-" or not text[1:].isdigit():
        raise CapiReplyError(f"TX reply: {what} field {text!r} is not a sign followed by digits")
    return int(text) * scale


def parse_tx_reply(body: str) -> TrackingReply:
    """Parse the body of a TX reply (mode 0x0001; CRC already checked by :func:`parse_text_reply`).

    Raises
    ------
    CapiTruncatedError, CapiReplyError
        A field is cut short or malformed.
    """
    pos = 0

    def take(n: int, what: str) -> str:
        nonlocal pos
        if pos + n > len(body):
            raise CapiTruncatedError(
                f"TX reply cut short in {what} (needs {n} characters at offset {pos}, has {len(body) - pos})"
            )
        out = body[pos : pos + n]
        pos += n
        return out

    def hex_field(n: int, what: str) -> int:
        text = take(n, what)
        if not re.fullmatch(r"[0-9A-Fa-f]+", text):
            raise CapiReplyError(f"TX reply: {what} {text!r} is not hexadecimal")
        return int(text, 16)

    count = hex_field(2, "handle count")
    reports = []
    for _ in range(count):
        handle = hex_field(2, "port handle")
        rest = body[pos:]
        if rest.startswith("UNOCCUPIED"):
            take(10, "UNOCCUPIED")
            if body[pos : pos + 1] == "\n":
                take(1, "line end")
            continue
        if rest.startswith("DISABLED"):
            take(8, "DISABLED")
            reports.append(HandleReport(handle, HandleStatus.DISABLED))
        else:
            if rest.startswith("MISSING"):
                take(7, "MISSING")
                status, q, t, rms = HandleStatus.MISSING, None, None, math.nan
            else:
                field = take(51, "transform")
                q = tuple(_parse_signed(field[6 * i : 6 * i + 6], 1e-4, "quaternion") for i in range(4))
                t = tuple(_parse_signed(field[24 + 7 * i : 31 + 7 * i], 1e-2, "translation") for i in range(3))
                rms = _parse_signed(field[45:51], 1e-4, "RMS error")
                status = HandleStatus.VALID
            port_status = hex_field(8, "port status")
            frame = hex_field(8, "frame number")
            reports.append(HandleReport(handle, status, q, t, rms, port_status, frame))  # type: ignore[arg-type]
        if body[pos : pos + 1] == "\n":
            take(1, "line end")
    system_status = hex_field(4, "system status")
    if pos != len(body):
        raise CapiReplyError(f"TX reply has {len(body) - pos} unexpected trailing characters: {body[pos : pos + 20]!r}")
    return TrackingReply(tuple(reports), system_status)


_F8 = struct.Struct("<8f")
_U32x2 = struct.Struct("<II")


def build_bx_reply(handles: list[HandleReport] | tuple[HandleReport, ...], system_status: int = 0) -> bytes:
    """The binary BX reply (mode 0x0001) for ``handles``: header, body and both CRCs."""
    body = bytearray([len(handles)])
    for h in handles:
        status = h.status
        if status is HandleStatus.VALID and (h.q_wxyz is None or h.t_mm is None):
            status = HandleStatus.MISSING
        body += bytes([h.handle & 0xFF, int(status)])
        if status is HandleStatus.DISABLED:
            continue
        if status is HandleStatus.VALID:
            body += _F8.pack(*h.q_wxyz, *h.t_mm, 0.0 if math.isnan(h.rms_mm) else h.rms_mm)  # type: ignore[misc]
        body += _U32x2.pack(h.port_status & 0xFFFFFFFF, h.frame_number & 0xFFFFFFFF)
    body += struct.pack("<H", system_status & 0xFFFF)
    header = BX_START + struct.pack("<H", len(body))
    return header + struct.pack("<H", crc16(header)) + bytes(body) + struct.pack("<H", crc16(bytes(body)))


def parse_bx_reply(raw: bytes) -> TrackingReply:
    """Parse a whole binary BX reply (mode 0x0001), checking the start sequence, length and CRCs.

    An ``ERRORxx`` text reply in place of the binary one raises :class:`CapiDeviceErrorReply`.

    Raises
    ------
    CapiTruncatedError
        Fewer bytes than the header announces, or a handle record cut short.
    CapiCrcError
        Header or body CRC mismatch.
    CapiReplyError
        Wrong start sequence, an unknown handle status, or trailing bytes.
    """
    if raw.startswith(b"ERROR"):
        parse_text_reply(raw)  # raises the device error (or a CRC / truncation error)
        raise CapiReplyError(f"BX: unexpected text reply {raw[:40]!r}")
    if len(raw) < 6:
        raise CapiTruncatedError(f"BX reply of {len(raw)} bytes is shorter than its 6-byte header")
    if raw[:2] != BX_START:
        raise CapiReplyError(f"BX reply starts with {raw[:2].hex()} instead of the start sequence c4a5")
    (length,) = struct.unpack_from("<H", raw, 2)
    (header_crc,) = struct.unpack_from("<H", raw, 4)
    if crc16(raw[:4]) != header_crc:
        raise CapiCrcError(f"BX header CRC {header_crc:04X} does not match {crc16(raw[:4]):04X}")
    if len(raw) < length + 8:
        raise CapiTruncatedError(f"BX reply announces {length + 8} bytes but has {len(raw)} (truncated)")
    if len(raw) > length + 8:
        raise CapiReplyError(f"BX reply announces {length + 8} bytes but has {len(raw)} (trailing bytes)")
    body = raw[6 : 6 + length]
    (body_crc,) = struct.unpack_from("<H", raw, 6 + length)
    if crc16(body) != body_crc:
        raise CapiCrcError(f"BX body CRC {body_crc:04X} does not match {crc16(body):04X}")
    pos = 0

    def need(n: int, what: str) -> None:
        if pos + n > len(body):
            raise CapiTruncatedError(
                f"BX body cut short in {what} (needs {n} bytes at offset {pos}, has {len(body) - pos})"
            )

    need(1, "handle count")
    count = body[0]
    pos = 1
    reports = []
    for _ in range(count):
        need(2, "handle and status")
        handle, status_byte = body[pos], body[pos + 1]
        pos += 2
        try:
            status = HandleStatus(status_byte)
        except ValueError:
            raise CapiReplyError(f"BX: handle {handle:02X} has the unknown status byte 0x{status_byte:02X}") from None
        if status is HandleStatus.DISABLED:
            reports.append(HandleReport(handle, status))
            continue
        q = t = None
        rms = math.nan
        if status is HandleStatus.VALID:
            need(_F8.size, "transform")
            values = _F8.unpack_from(body, pos)
            pos += _F8.size
            q, t, rms = tuple(values[:4]), tuple(values[4:7]), values[7]
        need(_U32x2.size, "port status and frame number")
        port_status, frame = _U32x2.unpack_from(body, pos)
        pos += _U32x2.size
        reports.append(HandleReport(handle, status, q, t, rms, port_status, frame))  # type: ignore[arg-type]
    need(2, "system status")
    (system_status,) = struct.unpack_from("<H", body, pos)
    pos += 2
    if pos != len(body):
        raise CapiReplyError(f"BX body has {len(body) - pos} unexpected trailing bytes")
    return TrackingReply(tuple(reports), system_status)
