"""FRI 1.x datagrams: ``tFriMsrData`` (KRC -> PC) and ``tFriCmdData`` (PC -> KRC).

The layouts are those of KUKA/DLR ``friComm.h`` (FRI_MAJOR_VERSION 1, rev 1.17): little-endian,
4-byte aligned, ``float32`` values, ``uint16`` sequence counters that wrap at 65535.  No Python
library speaks FRI 1.x (pyFRI and the ROS 2 stacks speak the iiwa's Sunrise FRI, another protocol),
so the structs are laid out here as numpy structured dtypes, :data:`MSR_DTYPE` and :data:`CMD_DTYPE`,
one field per ``friComm.h`` member at its byte offset (the table of ``docs/fri.md``).  As
:mod:`struct` formats the same layouts are:

* measurement: ``<4H16f16i2Hf2H3f4fI4H7f175f``, 916 bytes, datagram id ``0x2006``;
* command: ``<4H16f16i2HI58f``, 376 bytes, datagram id ``0x1005``.

Decoding is a :func:`numpy.frombuffer` view of the datagram and field access: the scalars come out
as Python numbers in one call, the ``float32`` arrays as one ``float64`` copy each region (so a
decoded packet never aliases the receive buffer).  Encoding fills a buffer through the same views;
:func:`pack_cmd_into` writes into a caller's preallocated buffer (the remote's answer path).
The bytes are those of the ``struct`` formats above (the tests check it against a ``struct`` codec).

Decoding rejects a datagram of the wrong size, with the wrong datagram id or with a ``packetSize``
field that disagrees, with :class:`~study.devices.fri.errors.FriPacketError`.  ``intf.state`` and
``intf.quality`` travel as ``uint16``; their ``INVALID`` value (-1) is ``0xFFFF`` on the wire.
Encoding rejects a field of the wrong shape or an integer out of range for its wire type with
``ValueError``, and a finite value too large for ``float32`` with ``OverflowError``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

import numpy as np

from study.devices.fri.errors import FriPacketError

__all__ = [
    "CMD_DATAGRAM_ID",
    "CMD_DTYPE",
    "CMD_FORMAT",
    "CMD_SIZE",
    "DEFAULT_REMOTE_PORT",
    "MSR_DATAGRAM_ID",
    "MSR_DTYPE",
    "MSR_FORMAT",
    "MSR_SIZE",
    "CmdData",
    "CmdFlags",
    "FriControl",
    "FriQuality",
    "FriState",
    "MsrData",
    "measurement_problem",
    "pack_cmd",
    "pack_cmd_into",
    "pack_msr",
    "seq_newer",
    "unpack_cmd",
    "unpack_msr",
]

DEFAULT_REMOTE_PORT = 49938  # FRI_DEFAULT_SERVER_PORT: the remote PC binds it
MSR_FORMAT = "<4H16f16i2Hf2H3f4fI4H7f175f"
CMD_FORMAT = "<4H16f16i2HI58f"
MSR_SIZE = 916
CMD_SIZE = 376
MSR_DATAGRAM_ID = 0x2006
CMD_DATAGRAM_ID = 0x1005
N_JOINTS = 7


def _layout(fields: list[tuple[str, str, int, int]], itemsize: int) -> np.dtype:
    """A structured dtype from (name, wire type, count, byte offset) rows; count 1 is a scalar."""
    return np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [f[1] if f[2] == 1 else (f[1], f[2]) for f in fields],
            "offsets": [f[3] for f in fields],
            "itemsize": itemsize,
        }
    )


# tFriMsrData, friComm.h member by member (name as in MsrData where there is one)
_MSR_FIELDS = [
    ("send_seq", "<u2", 1, 0),  # head.sendSeqCount
    ("refl_seq", "<u2", 1, 2),  # head.reflSeqCount
    ("packet_size", "<u2", 1, 4),  # head.packetSize
    ("datagram_id", "<u2", 1, 6),  # head.datagramId
    ("krl_real", "<f4", 16, 8),  # krl.realData
    ("krl_int", "<i4", 16, 72),  # krl.intData
    ("krl_bool", "<u2", 1, 136),  # krl.boolData
    ("krl_fill", "<u2", 1, 138),  # krl.fill
    ("timestamp_s", "<f4", 1, 140),  # intf.timestamp
    ("state", "<u2", 1, 144),  # intf.state
    ("quality", "<u2", 1, 146),  # intf.quality
    ("desired_msr_sample_time_s", "<f4", 1, 148),
    ("desired_cmd_sample_time_s", "<f4", 1, 152),
    ("safety_limits", "<f4", 1, 156),
    ("answer_rate", "<f4", 1, 160),  # intf.stat
    ("latency_s", "<f4", 1, 164),
    ("jitter_s", "<f4", 1, 168),
    ("miss_rate", "<f4", 1, 172),
    ("miss_counter", "<u4", 1, 176),
    ("power", "<u2", 1, 180),  # robot.*
    ("control", "<u2", 1, 182),
    ("error", "<u2", 1, 184),
    ("warning", "<u2", 1, 186),
    ("temperature", "<f4", 7, 188),
    ("msr_jnt_pos", "<f4", 7, 216),  # data.*
    ("msr_cart_pos", "<f4", 12, 244),
    ("cmd_jnt_pos", "<f4", 7, 292),
    ("cmd_jnt_pos_fri_offset", "<f4", 7, 320),
    ("cmd_cart_pos", "<f4", 12, 348),
    ("cmd_cart_pos_fri_offset", "<f4", 12, 396),
    ("msr_jnt_trq", "<f4", 7, 444),
    ("est_ext_jnt_trq", "<f4", 7, 472),
    ("est_ext_tcp_ft", "<f4", 6, 500),
    ("jacobian", "<f4", 42, 524),
    ("mass_matrix", "<f4", 49, 692),
    ("gravity", "<f4", 7, 888),
]
# tFriCmdData
_CMD_FIELDS = [
    ("send_seq", "<u2", 1, 0),
    ("refl_seq", "<u2", 1, 2),
    ("packet_size", "<u2", 1, 4),
    ("datagram_id", "<u2", 1, 6),
    ("krl_real", "<f4", 16, 8),
    ("krl_int", "<i4", 16, 72),
    ("krl_bool", "<u2", 1, 136),
    ("krl_fill", "<u2", 1, 138),
    ("cmd_flags", "<u4", 1, 140),
    ("jnt_pos", "<f4", 7, 144),
    ("cart_pos", "<f4", 12, 172),
    ("add_jnt_trq", "<f4", 7, 220),
    ("add_tcp_ft", "<f4", 6, 248),
    ("jnt_stiffness", "<f4", 7, 272),
    ("jnt_damping", "<f4", 7, 300),
    ("cart_stiffness", "<f4", 6, 328),
    ("cart_damping", "<f4", 6, 352),
]
#: the wire layout of ``tFriMsrData`` (916 bytes), one field per friComm.h member
MSR_DTYPE = _layout(_MSR_FIELDS, MSR_SIZE)
#: the wire layout of ``tFriCmdData`` (376 bytes)
CMD_DTYPE = _layout(_CMD_FIELDS, CMD_SIZE)
# the scalars alone (one ``tolist`` gives them all as Python numbers, in this order)
_MSR_SCALARS = _layout([f for f in _MSR_FIELDS if f[2] == 1], MSR_SIZE)
_CMD_SCALARS = _layout([f for f in _CMD_FIELDS if f[2] == 1], CMD_SIZE)


def _scalar_struct(fields: list[tuple[str, str, int, int]]) -> struct.Struct:
    """The scalars of a layout as one :class:`struct.Struct` (the arrays between them skipped as pad bytes):
    decoding reads them in one call, several times cheaper than a structured view's ``tolist``."""
    codes = {"<u2": "H", "<u4": "I", "<i4": "i", "<f4": "f"}
    fmt, at = "<", 0
    for _, wire, count, offset in fields:
        if count == 1:
            fmt += (f"{offset - at}x" if offset > at else "") + codes[wire]
            at = offset + 4 if codes[wire] in "Iif" else offset + 2
    return struct.Struct(fmt)


# the same scalars, in the same order, as struct formats (what decoding reads)
_MSR_SCALARS_STRUCT = _scalar_struct(_MSR_FIELDS)
_CMD_SCALARS_STRUCT = _scalar_struct(_CMD_FIELDS)
# the float32 arrays after the scalars are contiguous: robot.temperature .. data.gravity, cmd.jntPos .. cartDamping
_MSR_BLOCK = (188, 182)  # (byte offset, number of float32)
_CMD_BLOCK = (144, 58)
_KRL_REAL = (8, 16)
_KRL_INT = (72, 16)
_I32_WORD = struct.Struct("<i")
_MSR_JNT_POS_BYTES = slice(MSR_DTYPE.fields["msr_jnt_pos"][1], MSR_DTYPE.fields["msr_jnt_pos"][1] + 4 * N_JOINTS)
assert MSR_DTYPE.itemsize == MSR_SIZE and CMD_DTYPE.itemsize == CMD_SIZE
assert sum(f[2] for f in _MSR_FIELDS if f[3] >= _MSR_BLOCK[0]) == _MSR_BLOCK[1]
assert sum(f[2] for f in _CMD_FIELDS if f[3] >= _CMD_BLOCK[0]) == _CMD_BLOCK[1]
_I32 = (-(2**31), 2**31 - 1)
_U32 = (0, 2**32 - 1)
#: finite values at or beyond this round to inf as float32 (FLT_MAX plus half an ulp, ties to even)
_F32_OVERFLOW = 3.4028235677973366e38


class FriState(IntEnum):
    """``FRI_STATE``: the interface state the KRC reports."""

    INVALID = -1
    OFF = 0
    MON = 1  # monitor: the KRC streams, commands are not applied
    CMD = 2  # command: the KRC applies the remote's commands


class FriQuality(IntEnum):
    """``FRI_QUALITY``: the KRC's judgement of the link; commanding needs at least OK."""

    INVALID = -1
    UNACCEPTABLE = 0
    BAD = 1
    OK = 2
    PERFECT = 3


class FriControl(IntEnum):
    """``FRI_CTRL``: the KRC's active control scheme."""

    OTHER = 0
    POSITION = 1
    CART_IMP = 2
    JNT_IMP = 3


class CmdFlags(IntFlag):
    """``cmd.cmdFlags``: which command fields the KRC should read."""

    NONE = 0
    JNTPOS = 0x0001
    JNTVEL = 0x0002  # not supported by FRI 1.x
    JNTTRQ = 0x0004
    JNTSTIFF = 0x0010
    JNTDAMP = 0x0020
    CARTPOS = 0x0100
    CARTVEL = 0x0200  # not supported by FRI 1.x
    TCPFT = 0x0400
    CARTSTIFF = 0x1000
    CARTDAMP = 0x2000


def _enum_to_wire(value: int) -> int:
    return int(value) & 0xFFFF  # -1 (INVALID) -> 0xFFFF


def seq_newer(a: int, b: int) -> bool:
    """True if u16 sequence counter ``a`` is newer than ``b`` (serial-number arithmetic, wraps at 65535)."""
    d = (int(a) - int(b)) & 0xFFFF
    return 0 < d < 0x8000


def _zeros(n: int) -> np.ndarray:
    return np.zeros(n)


def _array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got shape {arr.shape}")
    return arr


def _floats(obj: object, fields: tuple[tuple[str, tuple[int, ...]], ...]) -> np.ndarray:
    """The named array fields of ``obj``, each checked for its shape, as one flat float64 array (one
    concatenation instead of one conversion per field: the virtual KRC packs every cycle)."""
    parts = []
    for name, shape in fields:
        arr = np.asarray(getattr(obj, name), dtype=float)
        if arr.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got shape {arr.shape}")
        parts.append(arr if arr.ndim == 1 else arr.ravel())
    return np.concatenate(parts)


_F32_OVERFLOW_SQ = _F32_OVERFLOW * _F32_OVERFLOW


def _check_f32(what: str, values: np.ndarray) -> None:
    """OverflowError if a finite value would become inf as float32 (what ``struct``'s ``f`` refused)."""
    # one reduction: below the limit's square every |x| is below the limit (False for NaN and inf; numpy's
    # overflow warning here only comes with |x| > 1e154, which is refused below)
    if float(values @ values) < _F32_OVERFLOW_SQ:
        return
    big = np.abs(values) >= _F32_OVERFLOW
    if big.any() and np.isfinite(values[big]).any():
        raise OverflowError(f"{what}: a value is too large for float32 (|x| > 3.4e38); send a finite value in range")


def _check_f32_scalar(what: str, name: str, value: float) -> float:
    if abs(value) >= _F32_OVERFLOW and math.isfinite(value):
        raise OverflowError(f"{what}: {name} = {value} is too large for float32; send a finite value in range")
    return value


def _ints16(what: str, value: object) -> list[int]:
    """``krl_int`` as 16 Python ints: ValueError for another count or a value out of int32's range."""
    raw = np.asarray(value)
    if raw.dtype.kind in "iub":
        ints = raw.ravel().tolist()
    else:  # floats, objects: truncated one by one as int() does
        ints = [int(x) for x in raw.ravel().tolist()]
    if len(ints) != 16:
        raise ValueError(f"krl_int: expected 16 integers, got {len(ints)}")
    if min(ints) < _I32[0] or max(ints) > _I32[1]:
        raise ValueError(
            f"{what}: a field is out of range for its wire type (krl_int must lie in {_I32[0]}..{_I32[1]})"
        )
    return ints


def _u32(what: str, name: str, value: object) -> int:
    v = int(value)
    if not _U32[0] <= v <= _U32[1]:
        raise ValueError(f"{what}: a field is out of range for its wire type ({name} = {v}, expected 0..{_U32[1]})")
    return v


_MSR_FLOAT_FIELDS = (
    ("temperature", (7,)),
    ("msr_jnt_pos", (7,)),
    ("msr_cart_pos", (12,)),
    ("cmd_jnt_pos", (7,)),
    ("cmd_jnt_pos_fri_offset", (7,)),
    ("cmd_cart_pos", (12,)),
    ("cmd_cart_pos_fri_offset", (12,)),
    ("msr_jnt_trq", (7,)),
    ("est_ext_jnt_trq", (7,)),
    ("est_ext_tcp_ft", (6,)),
    ("jacobian", (6, 7)),
    ("mass_matrix", (7, 7)),
    ("gravity", (7,)),
)
_CMD_FLOAT_FIELDS = (
    ("jnt_pos", (7,)),
    ("cart_pos", (12,)),
    ("add_jnt_trq", (7,)),
    ("add_tcp_ft", (6,)),
    ("jnt_stiffness", (7,)),
    ("jnt_damping", (7,)),
    ("cart_stiffness", (6,)),
    ("cart_damping", (6,)),
)


@dataclass(eq=False)
class MsrData:
    """One measurement packet ``tFriMsrData`` (KRC -> remote PC).

    Joint values are radians (positions), N m (torques); Cartesian frames are 3x4 row-major in metres,
    the KRC's base frame; times are seconds.  Field names follow ``friComm.h`` in snake case.  A packet
    from :func:`unpack_msr` holds a copy of its datagram and decodes each array field when it is first
    read (then keeps it): the values are the same, the remote only pays for the fields it uses.

    Attributes
    ----------
    send_seq, refl_seq : int
        ``head.sendSeqCount`` (the KRC's counter) and ``head.reflSeqCount`` (the last command's counter).
    krl_real : ndarray, shape (16,)
        ``$FRI_TO_REA[1..16]``.
    krl_int : ndarray of int, shape (16,)
        ``$FRI_TO_INT[1..16]``; ``krl_int[15]`` is the handshake word (10 MON, 20 CMD, 30 closing).
    krl_bool : int
        ``$FRI_TO_BOOL[1..16]`` as 16 bits.
    timestamp_s : float
        ``intf.timestamp``.
    state, quality : int
        :class:`FriState` and :class:`FriQuality` values.
    answer_rate, latency_s, jitter_s, miss_rate : float
        ``intf.stat``: the KRC's view of the remote's answers.
    miss_counter : int
    power, control, error, warning : int
        ``robot.*``; ``power != 0`` means the drives are on; ``control`` is a :class:`FriControl`.
    temperature : ndarray, shape (7,)
    msr_jnt_pos : ndarray, shape (7,)
        Measured joint positions (rad).
    msr_cart_pos : ndarray, shape (12,)
        Measured TCP frame, 3x4 row-major (m).
    cmd_jnt_pos, cmd_jnt_pos_fri_offset : ndarray, shape (7,)
        The KRL-commanded joint position and the FRI offset on it (rad).
    cmd_cart_pos, cmd_cart_pos_fri_offset : ndarray, shape (12,)
    msr_jnt_trq, est_ext_jnt_trq : ndarray, shape (7,)
    est_ext_tcp_ft : ndarray, shape (6,)
        Estimated external TCP wrench, order Fx Fy Fz Tz Ty Tx.
    jacobian : ndarray, shape (6, 7)
        Rows X Y Z RZ RY RX.
    mass_matrix : ndarray, shape (7, 7)
    gravity : ndarray, shape (7,)
    """

    send_seq: int = 0
    refl_seq: int = 0
    krl_real: np.ndarray = field(default_factory=lambda: _zeros(16))
    krl_int: np.ndarray = field(default_factory=lambda: np.zeros(16, dtype=np.int64))
    krl_bool: int = 0
    timestamp_s: float = 0.0
    state: int = FriState.MON
    quality: int = FriQuality.PERFECT
    desired_msr_sample_time_s: float = 0.001
    desired_cmd_sample_time_s: float = 0.001
    safety_limits: float = 0.0
    answer_rate: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    miss_rate: float = 0.0
    miss_counter: int = 0
    power: int = 0
    control: int = FriControl.POSITION
    error: int = 0
    warning: int = 0
    temperature: np.ndarray = field(default_factory=lambda: _zeros(7))
    msr_jnt_pos: np.ndarray = field(default_factory=lambda: _zeros(7))
    msr_cart_pos: np.ndarray = field(default_factory=lambda: _zeros(12))
    cmd_jnt_pos: np.ndarray = field(default_factory=lambda: _zeros(7))
    cmd_jnt_pos_fri_offset: np.ndarray = field(default_factory=lambda: _zeros(7))
    cmd_cart_pos: np.ndarray = field(default_factory=lambda: _zeros(12))
    cmd_cart_pos_fri_offset: np.ndarray = field(default_factory=lambda: _zeros(12))
    msr_jnt_trq: np.ndarray = field(default_factory=lambda: _zeros(7))
    est_ext_jnt_trq: np.ndarray = field(default_factory=lambda: _zeros(7))
    est_ext_tcp_ft: np.ndarray = field(default_factory=lambda: _zeros(6))
    jacobian: np.ndarray = field(default_factory=lambda: np.zeros((6, 7)))
    mass_matrix: np.ndarray = field(default_factory=lambda: np.zeros((7, 7)))
    gravity: np.ndarray = field(default_factory=lambda: _zeros(7))

    def __getattr__(self, name: str) -> np.ndarray:
        # only for a decoded packet's array fields not read yet (unpack_msr leaves them in "_wire")
        return _decode_lazily(self, name, _MSR_ARRAYS)

    @property
    def handshake(self) -> int:
        """``$FRI_TO_INT[16]``: 10 monitor, 20 command, 30 closing (Stanford FRILibrary convention)."""
        return int(self.krl_int[15])

    @property
    def powered(self) -> bool:
        return self.power != 0

    def krl_int_value(self, i: int) -> int:
        """``krl_int[i]`` as a Python int (``0 <= i < 16``); a per-cycle check of one word reads it
        from the datagram rather than decoding all sixteen."""
        d = self.__dict__
        wire = d.get("_wire")
        if wire is None or "krl_int" in d or not 0 <= i < _KRL_INT[1]:
            return int(self.krl_int[i])
        value: int = _I32_WORD.unpack_from(wire, _KRL_INT[0] + 4 * i)[0]
        return value

    def msr_jnt_pos_values(self) -> list[float]:
        """``msr_jnt_pos`` as 7 Python floats (the same numbers); a per-cycle reader takes them from the
        datagram rather than through the array."""
        d = self.__dict__
        wire = d.get("_wire")
        if wire is None or "msr_jnt_pos" in d:
            values: list[float] = np.asarray(self.msr_jnt_pos, dtype=float).tolist()
            return values
        return memoryview(wire)[_MSR_JNT_POS_BYTES].cast("f").tolist()

    def commanded_jnt_pos(self) -> np.ndarray:
        """``cmdJntPos + cmdJntPosFriOffset`` (7,) rad: what the remote mirrors while monitoring."""
        return np.asarray(self.cmd_jnt_pos) + np.asarray(self.cmd_jnt_pos_fri_offset)

    def msr_frame(self) -> np.ndarray:
        """``msrCartPos`` as a (4, 4) transform (metres)."""
        T = np.eye(4)
        T[:3, :] = np.asarray(self.msr_cart_pos, dtype=float).reshape(3, 4)
        return T


@dataclass(eq=False)
class CmdData:
    """One command packet ``tFriCmdData`` (remote PC -> KRC); from :func:`unpack_cmd`, its arrays are
    decoded when first read, like :class:`MsrData`'s.

    Attributes
    ----------
    send_seq : int
        The remote's own counter.
    refl_seq : int
        Must echo the ``send_seq`` of the measurement being answered.
    krl_real : ndarray, shape (16,)
        ``$FRI_FRM_REA[1..16]``.
    krl_int : ndarray of int, shape (16,)
        ``$FRI_FRM_INT[1..16]``: ``krl_int[14]`` the requested control scheme (10 joint position,
        20 Cartesian impedance, 30 joint impedance), ``krl_int[15]`` the handshake request (10 start
        commanding, 20 stop, 30 close).
    krl_bool : int
    cmd_flags : CmdFlags
    jnt_pos : ndarray, shape (7,)
        Commanded joint positions (rad).
    cart_pos : ndarray, shape (12,)
    add_jnt_trq : ndarray, shape (7,)
    add_tcp_ft : ndarray, shape (6,)
    jnt_stiffness, jnt_damping : ndarray, shape (7,)
        Joint impedance (N m/rad; damping as a ratio 0..1).
    cart_stiffness, cart_damping : ndarray, shape (6,)
    """

    send_seq: int = 0
    refl_seq: int = 0
    krl_real: np.ndarray = field(default_factory=lambda: _zeros(16))
    krl_int: np.ndarray = field(default_factory=lambda: np.zeros(16, dtype=np.int64))
    krl_bool: int = 0
    cmd_flags: int = CmdFlags.NONE
    jnt_pos: np.ndarray = field(default_factory=lambda: _zeros(7))
    cart_pos: np.ndarray = field(default_factory=lambda: _zeros(12))
    add_jnt_trq: np.ndarray = field(default_factory=lambda: _zeros(7))
    add_tcp_ft: np.ndarray = field(default_factory=lambda: _zeros(6))
    jnt_stiffness: np.ndarray = field(default_factory=lambda: _zeros(7))
    jnt_damping: np.ndarray = field(default_factory=lambda: _zeros(7))
    cart_stiffness: np.ndarray = field(default_factory=lambda: _zeros(6))
    cart_damping: np.ndarray = field(default_factory=lambda: _zeros(6))

    def __getattr__(self, name: str) -> np.ndarray:
        # only for a decoded packet's array fields not read yet (unpack_cmd leaves them in "_wire")
        return _decode_lazily(self, name, _CMD_ARRAYS)

    def values(self, name: str) -> tuple[float, ...] | tuple[int, ...]:
        """The array field ``name`` as Python numbers (float, or int for ``krl_int``), flattened.

        Of a decoded packet whose field was not read yet, straight from the datagram without making the
        array (the virtual KRC reads a few fields of every command); the same numbers as the array's.
        """
        fields = self.__dict__
        if name in fields or "_wire" not in fields:
            dtype = np.int64 if _CMD_ARRAYS[name][2] == "i" else np.float64
            return tuple(np.asarray(getattr(self, name), dtype=dtype).ravel().tolist())
        return _CMD_VALUES[name].unpack_from(fields["_wire"], _CMD_ARRAYS[name][0])

    @property
    def handshake(self) -> int:
        """``$FRI_FRM_INT[16]``: the remote's request (10 command, 20 stop, 30/40 close)."""
        return int(self.krl_int[15])

    @property
    def control_scheme(self) -> int:
        """``$FRI_FRM_INT[15]``: 10 joint position, 20 Cartesian impedance, 30 joint impedance."""
        return int(self.krl_int[14])


def _check_size(data: object, size: int, what: str) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FriPacketError(f"{what}: expected bytes, got {type(data).__name__}")
    n = len(data)
    if n != size:
        raise FriPacketError(
            f"{what}: datagram of {n} bytes, expected {size}; the peer does not speak FRI 1.x "
            "(check that the KRC runs FRI 1.x and that nothing else sends to this port)"
        )


def _check_ids(packet_size: int, dgram: int, size: int, datagram_id: int, what: str) -> None:
    if dgram != datagram_id:
        raise FriPacketError(f"{what}: datagram id 0x{dgram:04x}, expected 0x{datagram_id:04x}")
    if packet_size != size:
        raise FriPacketError(f"{what}: header packetSize {packet_size}, expected {size}")


_new = object.__new__


def _f64(mv: memoryview, offset: int, count: int) -> np.ndarray:
    """``count`` float32 at ``offset`` as a new float64 array.  Through Python floats (C's float -> double, as
    ``struct`` did): numpy's own cast would warn on a signalling NaN, which noise may hold and a KRC never."""
    return np.array(mv[offset : offset + 4 * count].cast("f").tolist(), dtype=np.float64)


def _i64(mv: memoryview, offset: int, count: int) -> np.ndarray:
    return np.array(mv[offset : offset + 4 * count].cast("i").tolist(), dtype=np.int64)


# the array fields of a decoded measurement, decoded from its datagram when first read: name -> (offset, count, shape)
#: (first byte, end byte, memoryview format, 2-D shape or None) of an array field in its datagram
_LazyArray = tuple[int, int, str, tuple[int, int] | None]


def _lazy_arrays(fields: list[tuple[str, str, int, int]]) -> dict[str, _LazyArray]:
    """name -> (first byte, end byte, memoryview format, 2-D shape or None) of each array field."""
    shapes = {42: (6, 7), 49: (7, 7)}
    return {
        name: (offset, offset + 4 * count, "i" if wire == "<i4" else "f", shapes.get(count))
        for name, wire, count, offset in fields
        if count > 1
    }


def _decode_lazily(packet: object, name: str, arrays: dict[str, _LazyArray]) -> np.ndarray:
    """The array field ``name`` of a decoded packet, converted from its datagram on first read and kept."""
    try:
        wire = packet.__dict__["_wire"]
        start, end, code, shape = arrays[name]
    except KeyError:
        raise AttributeError(f"{type(packet).__name__!r} object has no attribute {name!r}") from None
    # through Python numbers (C's float -> double, as struct did): numpy's cast would warn on a
    # signalling NaN, which noise may hold and a KRC never sends
    value = np.array(memoryview(wire)[start:end].cast(code).tolist(), dtype=np.int64 if code == "i" else np.float64)
    if shape is not None:
        value = value.reshape(shape)
    packet.__dict__[name] = value
    return value


_MSR_ARRAYS = _lazy_arrays(_MSR_FIELDS)
_CMD_ARRAYS = _lazy_arrays(_CMD_FIELDS)
# CmdData.values: struct's "f" widens float32 to float as the memoryview cast of _decode_lazily does
_CMD_VALUES = {
    name: struct.Struct(f"<{(end - start) // 4}{code}") for name, (start, end, code, _) in _CMD_ARRAYS.items()
}


def unpack_msr(data: bytes | bytearray | memoryview) -> MsrData:
    """Decode a 916-byte ``tFriMsrData`` datagram (the result owns its arrays: the buffer may be reused).

    Raises
    ------
    FriPacketError
        On a wrong size, datagram id or ``packetSize`` field.
    """
    _check_size(data, MSR_SIZE, "FRI measurement packet")
    (
        send_seq,
        refl_seq,
        packet_size,
        datagram_id,
        krl_bool,
        _,
        timestamp_s,
        state,
        quality,
        msr_time,
        cmd_time,
        safety,
        answer_rate,
        latency,
        jitter,
        miss_rate,
        miss_counter,
        power,
        control,
        error,
        warning,
    ) = _MSR_SCALARS_STRUCT.unpack_from(data)
    _check_ids(packet_size, datagram_id, MSR_SIZE, MSR_DATAGRAM_ID, "FRI measurement packet")
    m = _new(MsrData)
    m.__dict__ = {
        "_wire": bytes(data),  # the arrays are decoded from it when first read (MsrData.__getattr__)
        "send_seq": send_seq,
        "refl_seq": refl_seq,
        "krl_bool": krl_bool,
        "timestamp_s": timestamp_s,
        "state": -1 if state == 0xFFFF else state,
        "quality": -1 if quality == 0xFFFF else quality,
        "desired_msr_sample_time_s": msr_time,
        "desired_cmd_sample_time_s": cmd_time,
        "safety_limits": safety,
        "answer_rate": answer_rate,
        "latency_s": latency,
        "jitter_s": jitter,
        "miss_rate": miss_rate,
        "miss_counter": miss_counter,
        "power": power,
        "control": control,
        "error": error,
        "warning": warning,
    }
    return m


_STATES = frozenset(int(v) for v in FriState)
_QUALITIES = frozenset(int(v) for v in FriQuality)
_CONTROLS = frozenset(int(v) for v in FriControl)
MAX_SAMPLE_TIME_S = 0.1 + 1e-6  # friOpen takes 1-100 ms


def measurement_problem(m: MsrData) -> str | None:
    """Why a decoded ``tFriMsrData`` cannot be a KRC's measurement, or None if it can.

    A datagram with the right size and header may still be noise: the interface state, quality and
    control scheme must be values of their enums, the time stamp finite and the sample time that of
    a ``friOpen`` (0-100 ms).  Joint values are not judged here: a measurement whose joints are not
    finite is the KRC's and is recorded as invalid.
    """
    if m.state not in _STATES:
        return f"interface state {m.state} is not an FRI_STATE"
    if m.quality not in _QUALITIES:
        return f"quality {m.quality} is not an FRI_QUALITY"
    if m.control not in _CONTROLS:
        return f"control scheme {m.control} is not an FRI_CTRL"
    if not math.isfinite(m.timestamp_s):
        return f"time stamp {m.timestamp_s} is not finite"
    if not 0.0 < m.desired_msr_sample_time_s <= MAX_SAMPLE_TIME_S:  # False for NaN too
        return f"sample time {m.desired_msr_sample_time_s} s is not a friOpen cycle (0-100 ms)"
    return None


_MSR_BLOCK_FIELDS = _MSR_FLOAT_FIELDS  # robot.temperature .. data.gravity, in wire order


def _check_f32_scalars(what: str, names: tuple[str, ...], values: list[float]) -> None:
    if all(-_F32_OVERFLOW < v < _F32_OVERFLOW for v in values):  # False for NaN and inf: the precise test
        return
    for name, v in zip(names, values, strict=True):
        _check_f32_scalar(what, name, v)


_MSR_F32_SCALARS = (
    "timestamp_s",
    "desired_msr_sample_time_s",
    "desired_cmd_sample_time_s",
    "safety_limits",
    "answer_rate",
    "latency_s",
    "jitter_s",
    "miss_rate",
)
# float32 indices of the arrays in a whole-datagram float32 view
_F32_KRL_REAL = slice(_KRL_REAL[0] // 4, _KRL_REAL[0] // 4 + _KRL_REAL[1])
_I32_KRL_INT = slice(_KRL_INT[0] // 4, _KRL_INT[0] // 4 + _KRL_INT[1])
_F32_MSR_BLOCK = slice(_MSR_BLOCK[0] // 4, _MSR_BLOCK[0] // 4 + _MSR_BLOCK[1])
_F32_CMD_BLOCK = slice(_CMD_BLOCK[0] // 4, _CMD_BLOCK[0] // 4 + _CMD_BLOCK[1])
_MSR_PACK_FIELDS = (("krl_real", (16,)), *_MSR_BLOCK_FIELDS)
_CMD_PACK_FIELDS = (("krl_real", (16,)), *_CMD_FLOAT_FIELDS)


def pack_msr(m: MsrData) -> bytes:
    """Encode a :class:`MsrData` as the 916-byte datagram (``packetSize`` and id are filled in).

    Raises ValueError for a field of the wrong shape or an integer out of its wire range, OverflowError
    for a finite value too large for float32.
    """
    what = "FRI measurement packet"
    floats = _floats(m, _MSR_PACK_FIELDS)  # $FRI_TO_REA, then robot.temperature .. data.gravity
    krl_int = _ints16(what, m.krl_int)
    f32_scalars = [float(getattr(m, name)) for name in _MSR_F32_SCALARS]
    _check_f32_scalars(what, _MSR_F32_SCALARS, f32_scalars)
    _check_f32(what, floats)
    out = bytearray(MSR_SIZE)
    np.frombuffer(out, _MSR_SCALARS, 1)[0] = (
        m.send_seq & 0xFFFF,
        m.refl_seq & 0xFFFF,
        MSR_SIZE,
        MSR_DATAGRAM_ID,
        int(m.krl_bool) & 0xFFFF,
        0,
        f32_scalars[0],
        _enum_to_wire(m.state),
        _enum_to_wire(m.quality),
        *f32_scalars[1:],
        _u32(what, "miss_counter", m.miss_counter),
        int(m.power) & 0xFFFF,
        int(m.control) & 0xFFFF,
        int(m.error) & 0xFFFF,
        int(m.warning) & 0xFFFF,
    )
    f32 = np.frombuffer(out, "<f4")
    f32[_F32_KRL_REAL] = floats[:16]
    f32[_F32_MSR_BLOCK] = floats[16:]
    f32.view("<i4")[_I32_KRL_INT] = krl_int
    return bytes(out)


def unpack_cmd(data: bytes | bytearray | memoryview) -> CmdData:
    """Decode a 376-byte ``tFriCmdData`` datagram (the result owns its arrays).

    Raises
    ------
    FriPacketError
        On a wrong size, datagram id or ``packetSize`` field.
    """
    _check_size(data, CMD_SIZE, "FRI command packet")
    send_seq, refl_seq, packet_size, datagram_id, krl_bool, _, cmd_flags = _CMD_SCALARS_STRUCT.unpack_from(data)
    _check_ids(packet_size, datagram_id, CMD_SIZE, CMD_DATAGRAM_ID, "FRI command packet")
    c = _new(CmdData)
    c.__dict__ = {
        "_wire": bytes(data),  # the arrays are decoded from it when first read (CmdData.__getattr__)
        "send_seq": send_seq,
        "refl_seq": refl_seq,
        "krl_bool": krl_bool,
        "cmd_flags": cmd_flags,
    }
    return c


def pack_cmd_into(c: CmdData, out: bytearray | memoryview | np.ndarray) -> None:
    """Encode a :class:`CmdData` into ``out``, a writable buffer of exactly 376 bytes (no allocation of
    the datagram; ``pack_cmd`` is this into a fresh buffer).  Errors as :func:`pack_cmd`."""
    what = "FRI command packet"
    krl_int = _ints16(what, c.krl_int)
    floats = _floats(c, _CMD_PACK_FIELDS)  # $FRI_FRM_REA, then jntPos .. cartDamping
    flags = _u32(what, "cmd_flags", c.cmd_flags)
    _check_f32(what, floats)
    f32 = np.frombuffer(out, "<f4")
    if f32.nbytes != CMD_SIZE:
        raise ValueError(f"{what}: the output buffer has {f32.nbytes} bytes, expected {CMD_SIZE}")
    np.frombuffer(out, _CMD_SCALARS, 1)[0] = (
        c.send_seq & 0xFFFF,
        c.refl_seq & 0xFFFF,
        CMD_SIZE,
        CMD_DATAGRAM_ID,
        int(c.krl_bool) & 0xFFFF,
        0,
        flags,
    )
    f32[_F32_KRL_REAL] = floats[:16]
    f32[_F32_CMD_BLOCK] = floats[16:]
    f32.view("<i4")[_I32_KRL_INT] = krl_int


def pack_cmd(c: CmdData) -> bytes:
    """Encode a :class:`CmdData` as the 376-byte datagram (``packetSize`` and id are filled in).

    Raises ValueError for a field of the wrong shape or an integer out of its wire range, OverflowError
    for a finite value too large for float32.
    """
    out = bytearray(CMD_SIZE)
    pack_cmd_into(c, out)
    return bytes(out)
