"""What the headset receives for one frame: device names, frames, units, OpenIGTLink messages.

Every pose is sent as an OpenIGTLink TRANSFORM expressed in the headset world
frame {H}: ``X2headset = tracker2headset @ base2tracker @ X2base`` (eq. 5 for the registration; the
hand-eye ``tracker2base`` of eqs. 2-4).  The full list of device names, their frames and units is in
``docs/ar-stream.md``; :data:`DEVICE_NAMES` is the same list in code.  Translations are in metres
(Unity's unit, the default) or millimetres (the OpenIGTLink convention) by option; rotations are unit
free.  All messages of one frame carry the same timestamp, so a client can group them; the ``ArState``
STRING closes the frame and names its tracker frame number and units.

Header version 1 (the default, :data:`DEFAULT_HEADER_VERSION`) is what every OpenIGTLink client
decodes: the C++ library 1.x (and the HoloLens/Unity bridges built on its ``ReceiveClient``), 3D
Slicer, PLUS, pyigtl.  Version 2 (OpenIGTLink protocol v3), only when asked for, adds the 12-byte
extended header with the tracker frame number as message id, and metadata on every message:
``units`` (of the translations) and ``frame`` (the tracker frame number).  A 1.x client cannot read
version 2: it finds no message type and loses the framing.

pyigtl packs the messages of :func:`build_messages` (its ``PositionMessage`` is broken, so poses go
as TRANSFORM).  The live stream packs each frame with :func:`pack_frame` instead: the same bytes
(``tests/ar/test_messages.py`` compares them), written straight from one array of the frame's
transforms, without a pyigtl object per message (``docs/ar-stream.md``, Latency).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

from study.ar.feasibility import ArFrame
from study.geometry import check_transform, invert
from study.robot.kinematics import LWR4, arm_frames_mm

__all__ = [
    "DEVICE_NAMES",
    "DEFAULT_HEADER_VERSION",
    "HEADER_VERSIONS",
    "JOINT_DEVICES",
    "STATE_DEVICE",
    "UNITS",
    "HeadsetFrames",
    "build_messages",
    "format_state",
    "pack_frame",
    "pack_messages",
    "parse_state",
    "scene_transforms_mm",
]

#: OpenIGTLink header versions the stream can send; 1 is what every client decodes
HEADER_VERSIONS = (1, 2)
DEFAULT_HEADER_VERSION = 1
UNITS = {"m": 1e-3, "mm": 1.0}  # factor from mm
BASE_DEVICE = "RobotBase"
JOINT_DEVICES = tuple(f"RobotA{i}" for i in range(1, 8))
FLANGE_DEVICE = "RobotFlange"
INSTRUMENT_DEVICE = "Instrument"
PROBE_DEVICE = "ProbeTip"
RCM_DEVICE = "RcmPort"
STATE_DEVICE = "ArState"
#: TRANSFORM device names in the order they are sent, then the STRING
DEVICE_NAMES = (BASE_DEVICE, *JOINT_DEVICES, FLANGE_DEVICE, INSTRUMENT_DEVICE, PROBE_DEVICE, RCM_DEVICE, STATE_DEVICE)


@dataclass(frozen=True, eq=False)
class HeadsetFrames:
    """The fixed transforms of the stream: robot base and RCM in {H}.

    Parameters
    ----------
    tracker2base : ndarray, shape (4, 4)
        ^B_N T (mm).
    tracker2headset : ndarray, shape (4, 4)
        The headset registration (eq. 5), mm.
    rcm_mm : ndarray, shape (3,)
        The RCM point in {B}.
    """

    tracker2base: np.ndarray
    tracker2headset: np.ndarray
    rcm_mm: np.ndarray

    def __post_init__(self) -> None:
        check_transform(self.tracker2base, name="tracker2base")
        check_transform(self.tracker2headset, name="tracker2headset")

    @cached_property
    def base2headset(self) -> np.ndarray:
        """``tracker2headset @ base2tracker`` (4, 4), mm; computed once (read-only): the frames are fixed."""
        return _read_only(np.asarray(self.tracker2headset, dtype=float) @ invert(self.tracker2base))

    @cached_property
    def rcm2headset(self) -> np.ndarray:
        """The ``RcmPort`` pose (4, 4), mm: the RCM point with the axes of {B}; computed once (read-only)."""
        rcm2base = np.eye(4)
        rcm2base[:3, 3] = self.rcm_mm
        return _read_only(self.base2headset @ rcm2base)


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a``, made read-only: a cached pose handed to every frame must not be changed by one of them."""
    a.setflags(write=False)
    return a


def scene_transforms_mm(frame: ArFrame, robot: LWR4, frames: HeadsetFrames) -> dict[str, np.ndarray]:
    """Every pose of one frame in {H}, millimetres, keyed by device name (the STRING excluded).

    ``ProbeTip`` is left out when the probe is not visible; the robot is drawn at ``frame.q_rad``
    (the last solved configuration in that case).

    Returns
    -------
    dict of str to ndarray, shape (4, 4)
    """
    base2h = frames.base2headset
    arm_h = base2h @ arm_frames_mm(frame.q_rad.tolist(), robot.tool_length_m)  # A1..A7, flange, instrument
    out: dict[str, np.ndarray] = {BASE_DEVICE: base2h}
    for name, T in zip(JOINT_DEVICES, arm_h):
        out[name] = T
    out[FLANGE_DEVICE] = arm_h[7]
    out[INSTRUMENT_DEVICE] = arm_h[8]
    if frame.probe_visible:
        tip2base = np.array(frame.stylus2base_mm, dtype=float)
        tip2base[:3, 3] = frame.tip_in_base_mm
        out[PROBE_DEVICE] = base2h @ tip2base
    out[RCM_DEVICE] = frames.rcm2headset
    return out


def _num(value: float, digits: int = 3) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.{digits}f}"


def format_state(frame: ArFrame, units: str) -> str:
    """The ``ArState`` STRING: the verdict first, then ``key=value`` fields separated by spaces.

    Example: ``feasible frame=1203 units=m tip_err_mm=0.012 rcm_err_mm=0.004 depth_mm=121.5
    probe_rcm_mm=2.1``.
    """
    return (
        f"{frame.status} frame={frame.frame_number} units={units} "
        f"tip_err_mm={_num(frame.tip_error_mm)} rcm_err_mm={_num(frame.rcm_error_mm)} "
        f"depth_mm={_num(frame.insertion_depth_mm, 1)} probe_rcm_mm={_num(frame.probe_rcm_distance_mm, 1)}"
    )


def parse_state(text: str) -> dict[str, str]:
    """Inverse of :func:`format_state`: ``{"status": ..., "frame": ..., "units": ..., ...}``.

    Raises
    ------
    ValueError
        If the text is empty or a field is not ``key=value``.
    """
    parts = text.split()
    if not parts:
        raise ValueError("ArState: empty string, expected '<status> key=value ...'")
    out = {"status": parts[0]}
    for p in parts[1:]:
        key, sep, value = p.partition("=")
        if not sep or not key:
            raise ValueError(f"ArState: field {p!r} is not key=value (in {text!r})")
        out[key] = value
    return out


def _check_options(units: str, header_version: int) -> None:
    """Raise ValueError for a unit or a header version the stream cannot send."""
    if units not in UNITS:
        raise ValueError(f"units: expected 'm' or 'mm', got {units!r}")
    if header_version not in HEADER_VERSIONS or isinstance(header_version, bool):
        raise ValueError(
            f"header_version: expected 1 (every OpenIGTLink client) or 2 (extended header), got {header_version!r}"
        )


def build_messages(
    frame: ArFrame,
    transforms_mm: Mapping[str, np.ndarray],
    *,
    units: str = "m",
    timestamp: float | None = None,
    header_version: int = DEFAULT_HEADER_VERSION,
) -> list[pyigtl.MessageBase]:
    """The OpenIGTLink messages of one frame: one TRANSFORM per device, then the ``ArState`` STRING.

    Parameters
    ----------
    frame : ArFrame
    transforms_mm : mapping of str to ndarray, shape (4, 4)
        From :func:`scene_transforms_mm`.
    units : {"m", "mm"}
        Unit of the translations on the wire.
    timestamp : float, optional
        Seconds since 1970 (UTC) for every message; default now.
    header_version : {1, 2}
        1: the 58-byte header only.  2: also the extended header (message id = tracker frame number)
        and the metadata ``units`` and ``frame``.
    """
    _check_options(units, header_version)
    scale = UNITS[units]
    ts = timestamp if timestamp is not None else time.time()
    msg_id = int(frame.frame_number) & 0xFFFFFFFF
    metadata = {"units": units, "frame": str(int(frame.frame_number))}
    out: list[pyigtl.MessageBase] = []
    for name in DEVICE_NAMES[:-1]:
        if name not in transforms_mm:
            continue
        T = np.array(transforms_mm[name], dtype=float)
        T[:3, 3] *= scale
        out.append(pyigtl.TransformMessage(T, timestamp=ts, device_name=name))
    out.append(pyigtl.StringMessage(format_state(frame, units), timestamp=ts, device_name=STATE_DEVICE))
    if header_version == 2:
        for msg in out:
            msg.header_version = 2
            msg.message_id = msg_id
            msg.metadata = dict(metadata)
    return out


def pack_messages(messages: list[pyigtl.MessageBase]) -> bytes:
    """The wire bytes of a list of messages, concatenated (one frame is sent as one block)."""
    return b"".join(m.pack() for m in messages)


#: the OpenIGTLink header after its first 34 bytes (version, type, device name): timestamp, body size, CRC64
_HEADER_TAIL = struct.Struct(">IIQQ")
_EXTENDED_HEADER = struct.Struct(">HHII")
_EXTENDED_HEADER_SIZE = 12
_IANA_US_ASCII = 3
#: the metadata header of version 2 (keys ``units`` and ``frame``): entry count, then per entry key size,
#: encoding and value size; the value sizes are filled in per frame
_METADATA_HEADER = struct.Struct(">HHHIHHI")


def _header_head(header_version: int, message_type: str, device_name: str) -> bytes:
    """The constant first 34 bytes of a message's header: version, type and device name."""
    return struct.pack(">H12s20s", header_version, message_type.encode("ascii"), device_name.encode("ascii"))


_HEADS = {
    (v, name): _header_head(v, "STRING" if name == STATE_DEVICE else "TRANSFORM", name)
    for v in HEADER_VERSIONS
    for name in DEVICE_NAMES
}


def _igtl_fraction(nanoseconds: int) -> int:
    """Nanoseconds as the 32-bit fraction of a second of the OpenIGTLink timestamp.

    The reference library's ``igtl_nanosec_to_frac`` (bit by bit, with its rounding of the halved
    base), as pyigtl computes it, so the bytes equal those of :func:`pack_messages`.
    """
    base = 1_000_000_000
    mask = 0x80000000
    frac = 0
    while mask:
        base = (base + 1) >> 1
        if nanoseconds >= base:
            frac |= mask
            nanoseconds -= base
        mask >>= 1
    return frac


def pack_frame(
    frame: ArFrame,
    transforms_mm: Mapping[str, np.ndarray],
    *,
    units: str = "m",
    timestamp: float | None = None,
    header_version: int = DEFAULT_HEADER_VERSION,
) -> bytes:
    """The wire bytes of one frame: ``pack_messages(build_messages(frame, transforms_mm, ...))``, byte for byte.

    Same parameters as :func:`build_messages`.  The translations are scaled in float64 and every
    TRANSFORM body is converted to big-endian float32 in one array operation; the header fields that
    do not change (version, type, device name) are prepared once per device.
    """
    _check_options(units, header_version)
    ts = timestamp if timestamp is not None else time.time()
    seconds = int(ts)
    fraction = _igtl_fraction(int((ts - seconds) * 10**9))
    names = [name for name in DEVICE_NAMES[:-1] if name in transforms_mm]
    poses = np.array([transforms_mm[name] for name in names], dtype=float).reshape(-1, 4, 4)
    poses[:, :3, 3] *= UNITS[units]
    # R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ: the top three rows, column by column
    bodies = np.ascontiguousarray(poses[:, :3, :].transpose(0, 2, 1), dtype=">f4").tobytes()
    text = format_state(frame, units).encode("ascii")
    contents = [bodies[48 * i : 48 * (i + 1)] for i in range(len(names))]
    contents.append(struct.pack(">HH", _IANA_US_ASCII, len(text)) + text)
    names.append(STATE_DEVICE)
    if header_version == 2:
        frame_number = int(frame.frame_number)
        number = str(frame_number).encode("ascii")
        unit = units.encode("ascii")
        meta = _METADATA_HEADER.pack(2, 5, _IANA_US_ASCII, len(unit), 5, _IANA_US_ASCII, len(number))
        meta += b"units" + unit + b"frame" + number
        ext = _EXTENDED_HEADER.pack(
            _EXTENDED_HEADER_SIZE,
            _METADATA_HEADER.size,
            len(meta) - _METADATA_HEADER.size,
            frame_number & 0xFFFFFFFF,
        )
        contents = [ext + c + meta for c in contents]
    out = []
    for name, body in zip(names, contents):
        out.append(_HEADS[header_version, name])
        out.append(_HEADER_TAIL.pack(seconds, fraction, len(body), CRC64(body)))
        out.append(body)
    return b"".join(out)
