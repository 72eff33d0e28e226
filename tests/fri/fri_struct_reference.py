"""The FRI 1.x codec as it was written with :mod:`struct` (before the numpy layouts), kept as the
independent reference the tests compare the production codec against: same formats, same checks.

Not imported by the platform; ``benchmarks/bench_fri.py`` times it as the baseline.
"""

from __future__ import annotations

import struct

import numpy as np

from study.devices.fri.codec import CmdData, MsrData
from study.devices.fri.errors import FriPacketError

MSR_FORMAT = "<4H16f16i2Hf2H3f4fI4H7f175f"
CMD_FORMAT = "<4H16f16i2HI58f"
MSR_SIZE, CMD_SIZE = 916, 376
MSR_DATAGRAM_ID, CMD_DATAGRAM_ID = 0x2006, 0x1005
_MSR = struct.Struct(MSR_FORMAT)
_CMD = struct.Struct(CMD_FORMAT)
assert _MSR.size == MSR_SIZE and _CMD.size == CMD_SIZE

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


def _enum_to_wire(value: int) -> int:
    return int(value) & 0xFFFF


def _enum_from_wire(value: int) -> int:
    return -1 if value == 0xFFFF else int(value)


def _array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got shape {arr.shape}")
    return arr


def _vec(name: str, value: np.ndarray, shape: tuple[int, ...]) -> list[float]:
    return _array(name, value, shape).ravel().tolist()


def _floats(obj: object, fields) -> list[float]:
    return np.concatenate([_array(name, getattr(obj, name), shape).ravel() for name, shape in fields]).tolist()


def _check_header(data, size: int, datagram_id: int, what: str) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FriPacketError(f"{what}: expected bytes, got {type(data).__name__}")
    n = len(data)
    if n != size:
        raise FriPacketError(
            f"{what}: datagram of {n} bytes, expected {size}; the peer does not speak FRI 1.x "
            "(check that the KRC runs FRI 1.x and that nothing else sends to this port)"
        )
    packet_size, dgram = struct.unpack_from("<2H", data, 4)
    if dgram != datagram_id:
        raise FriPacketError(f"{what}: datagram id 0x{dgram:04x}, expected 0x{datagram_id:04x}")
    if packet_size != size:
        raise FriPacketError(f"{what}: header packetSize {packet_size}, expected {size}")


def unpack_msr(data) -> MsrData:
    _check_header(data, MSR_SIZE, MSR_DATAGRAM_ID, "FRI measurement packet")
    v = _MSR.unpack(data)
    f = np.array(v[60:235], dtype=float)
    return MsrData(
        send_seq=v[0],
        refl_seq=v[1],
        krl_real=np.array(v[4:20], dtype=float),
        krl_int=np.array(v[20:36], dtype=np.int64),
        krl_bool=v[36],
        timestamp_s=v[38],
        state=_enum_from_wire(v[39]),
        quality=_enum_from_wire(v[40]),
        desired_msr_sample_time_s=v[41],
        desired_cmd_sample_time_s=v[42],
        safety_limits=v[43],
        answer_rate=v[44],
        latency_s=v[45],
        jitter_s=v[46],
        miss_rate=v[47],
        miss_counter=v[48],
        power=v[49],
        control=v[50],
        error=v[51],
        warning=v[52],
        temperature=np.array(v[53:60], dtype=float),
        msr_jnt_pos=f[0:7],
        msr_cart_pos=f[7:19],
        cmd_jnt_pos=f[19:26],
        cmd_jnt_pos_fri_offset=f[26:33],
        cmd_cart_pos=f[33:45],
        cmd_cart_pos_fri_offset=f[45:57],
        msr_jnt_trq=f[57:64],
        est_ext_jnt_trq=f[64:71],
        est_ext_tcp_ft=f[71:77],
        jacobian=f[77:119].reshape(6, 7),
        mass_matrix=f[119:168].reshape(7, 7),
        gravity=f[168:175],
    )


def pack_msr(m: MsrData) -> bytes:
    try:
        values = (
            [m.send_seq & 0xFFFF, m.refl_seq & 0xFFFF, MSR_SIZE, MSR_DATAGRAM_ID]
            + _vec("krl_real", m.krl_real, (16,))
            + [int(x) for x in np.asarray(m.krl_int).ravel()]
            + [int(m.krl_bool) & 0xFFFF, 0, float(m.timestamp_s), _enum_to_wire(m.state), _enum_to_wire(m.quality)]
            + [float(m.desired_msr_sample_time_s), float(m.desired_cmd_sample_time_s), float(m.safety_limits)]
            + [float(m.answer_rate), float(m.latency_s), float(m.jitter_s), float(m.miss_rate), int(m.miss_counter)]
            + [int(m.power) & 0xFFFF, int(m.control) & 0xFFFF, int(m.error) & 0xFFFF, int(m.warning) & 0xFFFF]
            + _floats(m, _MSR_FLOAT_FIELDS)
        )
        if len(np.asarray(m.krl_int).ravel()) != 16:
            raise ValueError(f"krl_int: expected 16 integers, got {len(np.asarray(m.krl_int).ravel())}")
        return _MSR.pack(*values)
    except struct.error as exc:
        raise ValueError(f"FRI measurement packet: a field is out of range for its wire type ({exc})") from None


def unpack_cmd(data) -> CmdData:
    _check_header(data, CMD_SIZE, CMD_DATAGRAM_ID, "FRI command packet")
    v = _CMD.unpack(data)
    f = np.array(v[39:97], dtype=float)
    return CmdData(
        send_seq=v[0],
        refl_seq=v[1],
        krl_real=np.array(v[4:20], dtype=float),
        krl_int=np.array(v[20:36], dtype=np.int64),
        krl_bool=v[36],
        cmd_flags=v[38],
        jnt_pos=f[0:7],
        cart_pos=f[7:19],
        add_jnt_trq=f[19:26],
        add_tcp_ft=f[26:32],
        jnt_stiffness=f[32:39],
        jnt_damping=f[39:46],
        cart_stiffness=f[46:52],
        cart_damping=f[52:58],
    )


def pack_cmd(c: CmdData) -> bytes:
    krl_int = [int(x) for x in np.asarray(c.krl_int).ravel()]
    if len(krl_int) != 16:
        raise ValueError(f"krl_int: expected 16 integers, got {len(krl_int)}")
    try:
        values = (
            [c.send_seq & 0xFFFF, c.refl_seq & 0xFFFF, CMD_SIZE, CMD_DATAGRAM_ID]
            + _vec("krl_real", c.krl_real, (16,))
            + krl_int
            + [int(c.krl_bool) & 0xFFFF, 0, int(c.cmd_flags)]
            + _floats(c, _CMD_FLOAT_FIELDS)
        )
        return _CMD.pack(*values)
    except struct.error as exc:
        raise ValueError(f"FRI command packet: a field is out of range for its wire type ({exc})") from None
