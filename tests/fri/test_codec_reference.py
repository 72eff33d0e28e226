"""The numpy codec against the struct codec it replaced (``fri_struct_reference``): the same bytes for
random packets, the same fields decoded (bit for bit, NaN payloads included), the same error types
for malformed input; and the remote's in-place answer against ``pack_cmd(_command_for(msr))``."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from study.devices.fri import codec
from study.devices.fri.codec import CmdData, CmdFlags, FriQuality, FriState, MsrData
from study.devices.fri.errors import FriPacketError
from study.devices.fri.remote import FriIntent, FriRemote

N_RANDOM = 300


def _load_reference():
    path = Path(__file__).with_name("fri_struct_reference.py")
    spec = importlib.util.spec_from_file_location("fri_struct_reference", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)
    spec.loader.exec_module(module)
    return module


ref = _load_reference()


def _f32(rng: np.random.Generator, n: int) -> np.ndarray:
    """float32-representable values across the whole range: random bit patterns of finite float32."""
    bits = rng.integers(0, 2**32, size=n, dtype=np.uint64).astype(np.uint32)
    with np.errstate(invalid="ignore"):  # signalling NaNs among the patterns (replaced below)
        vals = bits.view(np.float32).astype(np.float64)
    return np.where(np.isfinite(vals), vals, rng.normal(size=n))


def _random_msr(rng: np.random.Generator) -> MsrData:
    m = MsrData(
        send_seq=int(rng.integers(0, 65536)),
        refl_seq=int(rng.integers(0, 65536)),
        krl_real=_f32(rng, 16),
        krl_int=rng.integers(-(2**31), 2**31, size=16),
        krl_bool=int(rng.integers(0, 65536)),
        timestamp_s=float(_f32(rng, 1)[0]),
        state=int(rng.choice([-1, 0, 1, 2])),
        quality=int(rng.choice([-1, 0, 1, 2, 3])),
        desired_msr_sample_time_s=float(rng.uniform(0, 0.1)),  # float64: rounded to float32 on the wire
        desired_cmd_sample_time_s=float(rng.normal()),
        safety_limits=float(rng.normal()),
        answer_rate=float(rng.uniform()),
        latency_s=float(rng.uniform()),
        jitter_s=float(rng.uniform()),
        miss_rate=float(rng.uniform()),
        miss_counter=int(rng.integers(0, 2**32)),
        power=int(rng.integers(0, 65536)),
        control=int(rng.integers(0, 4)),
        error=int(rng.integers(0, 65536)),
        warning=int(rng.integers(0, 65536)),
    )
    for name, shape in ref._MSR_FLOAT_FIELDS:
        setattr(m, name, rng.normal(size=shape) * 10.0 ** rng.integers(-3, 4))  # float64, not float32-exact
    return m


def _random_cmd(rng: np.random.Generator) -> CmdData:
    c = CmdData(
        send_seq=int(rng.integers(0, 2**20)),  # masked to 16 bits by both
        refl_seq=int(rng.integers(0, 65536)),
        krl_real=_f32(rng, 16),
        krl_int=rng.integers(-(2**31), 2**31, size=16),
        krl_bool=int(rng.integers(0, 65536)),
        cmd_flags=int(rng.integers(0, 2**32)),
    )
    for name, shape in ref._CMD_FLOAT_FIELDS:
        setattr(c, name, rng.normal(size=shape))
    return c


def _bits(value: object) -> object:
    """A field's exact content: float arrays and floats as their float64 bit patterns (NaN payloads too)."""
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        return (arr.dtype.str, arr.shape, arr.view(np.uint64).tolist() if arr.dtype == np.float64 else arr.tolist())
    if isinstance(value, float):
        return ("float", np.float64(value).view(np.uint64).item())
    return (type(value).__name__, int(value))


def _assert_same_fields(a: object, b: object) -> None:
    for f in dataclasses.fields(a):
        assert _bits(getattr(a, f.name)) == _bits(getattr(b, f.name)), f.name


def test_random_measurements_encode_to_the_struct_bytes():
    rng = np.random.default_rng(20)
    for _ in range(N_RANDOM):
        m = _random_msr(rng)
        assert codec.pack_msr(m) == ref.pack_msr(m)


def test_random_commands_encode_to_the_struct_bytes_also_into_a_buffer():
    rng = np.random.default_rng(21)
    out = bytearray(codec.CMD_SIZE)
    for _ in range(N_RANDOM):
        c = _random_cmd(rng)
        expected = ref.pack_cmd(c)
        assert codec.pack_cmd(c) == expected
        codec.pack_cmd_into(c, out)
        assert bytes(out) == expected


def _framed(rng: np.random.Generator, size: int, datagram_id: int) -> bytearray:
    """Random bytes with a valid header: every field, NaNs and signalling NaNs included, is arbitrary."""
    data = bytearray(rng.integers(0, 256, size=size, dtype=np.uint8).tobytes())
    data[4:8] = size.to_bytes(2, "little") + datagram_id.to_bytes(2, "little")
    return data


def test_random_datagrams_decode_field_by_field_as_struct_did():
    rng = np.random.default_rng(22)
    for k in range(N_RANDOM):
        data = _framed(rng, codec.MSR_SIZE, codec.MSR_DATAGRAM_ID)
        if k % 3 == 0:  # signalling NaNs (exponent all ones, quiet bit clear) in the arrays
            arr = np.frombuffer(data, "<u4", 182, 188).copy()
            arr[rng.integers(0, 182, 5)] = 0x7F800001
            data[188:916] = arr.tobytes()
        _assert_same_fields(codec.unpack_msr(bytes(data)), ref.unpack_msr(bytes(data)))
        cmd = _framed(rng, codec.CMD_SIZE, codec.CMD_DATAGRAM_ID)
        _assert_same_fields(codec.unpack_cmd(bytes(cmd)), ref.unpack_cmd(bytes(cmd)))


def test_decoded_packets_do_not_alias_a_reused_buffer_and_reencode_identically():
    rng = np.random.default_rng(23)
    m = _random_msr(rng)
    buf = bytearray(ref.pack_msr(m))
    got = codec.unpack_msr(memoryview(buf))
    expected = ref.unpack_msr(bytes(buf))
    buf[:] = bytes(len(buf))  # the receive buffer reused before any array was read
    _assert_same_fields(got, expected)
    assert codec.pack_msr(got) == ref.pack_msr(expected)
    got.krl_int[15] = 30  # a decoded array is the packet's own, and stays so
    assert got.handshake == 30


@pytest.mark.parametrize("n", [0, 4, 8, 375, 377, 915, 917, 2048])
def test_malformed_sizes_are_rejected_alike(n):
    for new, old in ((codec.unpack_msr, ref.unpack_msr), (codec.unpack_cmd, ref.unpack_cmd)):
        with pytest.raises(FriPacketError) as a:
            new(bytes(n))
        with pytest.raises(FriPacketError) as b:
            old(bytes(n))
        assert str(a.value) == str(b.value)


def test_wrong_ids_and_types_are_rejected_alike():
    good_m, good_c = ref.pack_msr(MsrData()), ref.pack_cmd(CmdData())
    cases = [
        (codec.unpack_msr, ref.unpack_msr, good_m[:6] + (0x1005).to_bytes(2, "little") + good_m[8:]),
        (codec.unpack_msr, ref.unpack_msr, good_m[:4] + (900).to_bytes(2, "little") + good_m[6:]),
        (codec.unpack_cmd, ref.unpack_cmd, good_c[:6] + (0x2006).to_bytes(2, "little") + good_c[8:]),
        (codec.unpack_cmd, ref.unpack_cmd, good_m),
        (codec.unpack_msr, ref.unpack_msr, "not bytes"),
    ]
    for new, old, data in cases:
        with pytest.raises(FriPacketError) as a:
            new(data)
        with pytest.raises(FriPacketError) as b:
            old(data)
        assert str(a.value) == str(b.value)


def _error(fn, arg):
    try:
        fn(arg)
    except Exception as exc:  # noqa: BLE001 - the type is what is compared
        return type(exc)
    return None


@pytest.mark.parametrize(
    "change",
    [
        {"jnt_pos": np.zeros(6)},
        {"krl_real": np.zeros(17)},
        {"krl_int": np.zeros(15, dtype=int)},
        {"krl_int": np.full(16, 2**40)},
        {"krl_int": np.full(16, -(2**31) - 1)},
        {"krl_int": np.full(16, 2.7)},  # truncated by both
        {"cmd_flags": -1},
        {"cmd_flags": 2**32},
        {"jnt_pos": np.full(7, 1e39)},
        {"jnt_pos": np.full(7, np.inf)},  # inf and NaN travel
        {"cart_damping": np.full(6, np.nan)},
        {"krl_real": np.full(16, -1e300)},
    ],
)
@pytest.mark.filterwarnings("ignore:overflow encountered")  # numpy's note on 1e300 before the OverflowError
def test_bad_commands_fail_with_the_same_error_type(change):
    c = dataclasses.replace(CmdData(), **change)
    assert _error(codec.pack_cmd, c) == _error(ref.pack_cmd, c)
    if _error(ref.pack_cmd, c) is None:
        assert codec.pack_cmd(c) == ref.pack_cmd(c)


@pytest.mark.parametrize(
    "change",
    [
        {"msr_jnt_pos": np.zeros(8)},
        {"jacobian": np.zeros((7, 6))},
        {"krl_int": np.zeros(17, dtype=int)},
        {"krl_int": np.full(16, 2**31)},
        {"miss_counter": -1},
        {"miss_counter": 2**32},
        {"timestamp_s": 1e39},
        {"mass_matrix": np.full((7, 7), -4e38)},
        {"timestamp_s": float("nan"), "latency_s": float("inf")},
        {"state": -1, "quality": -1},
    ],
)
@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_bad_measurements_fail_with_the_same_error_type(change):
    m = dataclasses.replace(MsrData(), **change)
    assert _error(codec.pack_msr, m) == _error(ref.pack_msr, m)
    if _error(ref.pack_msr, m) is None:
        assert codec.pack_msr(m) == ref.pack_msr(m)


# --- the remote's answer, encoded in place, against the CmdData path -----------------------------------------


def _measurement(rng: np.random.Generator, k: int) -> MsrData:
    m = _random_msr(rng)
    m.send_seq = k & 0xFFFF
    m.state = int(rng.choice([FriState.MON, FriState.CMD, FriState.CMD]))
    m.quality = int(rng.choice([FriQuality.BAD, FriQuality.OK, FriQuality.PERFECT, FriQuality.PERFECT]))
    m.msr_jnt_pos = rng.uniform(-2, 2, 7)
    m.cmd_jnt_pos, m.cmd_jnt_pos_fri_offset = rng.uniform(-2, 2, 7), rng.uniform(-0.1, 0.1, 7)
    if k % 7 == 3:  # non-finite joints: the last finite position is sent (or none before any)
        m.msr_jnt_pos[k % 7] = np.nan
        m.cmd_jnt_pos[2] = np.inf
    if k % 11 == 5:  # NaN and huge REALs in $FRI_TO_REA go the float path
        m.krl_real[3], m.krl_real[4] = np.nan, 3e38
    return m


@pytest.mark.parametrize("intent", list(FriIntent))
def test_the_in_place_answer_is_the_struct_packing_of_the_decided_command(intent):
    rng = np.random.default_rng(24)
    fast, slow = FriRemote(0), FriRemote(0)  # never opened: the same decisions, two encodings
    targets = rng.uniform(-1, 1, (200, 7))
    targets[17, 3] = np.nan
    for r in (fast, slow):
        r.intent = intent
        it = iter(targets)
        r.joint_target = lambda msr, it=it: None if msr.send_seq % 5 == 0 else next(it)
    first_finite_seen = False
    for k in range(1, 150):
        wire = ref.pack_msr(_measurement(rng, k))
        if k == 1:  # the first measurement non-finite: no position at all
            bad = ref.unpack_msr(wire)
            bad.msr_jnt_pos[0] = bad.cmd_jnt_pos[0] = np.nan
            wire = ref.pack_msr(bad)
        if k % 13 == 0:  # a signalling NaN in $FRI_TO_REA: quieted as the float path does
            wire = wire[:8] + (0x7F800001).to_bytes(4, "little") + wire[12:]
        fast._encode_answer(codec.unpack_msr(wire))
        expected = ref.pack_cmd(slow._command_for(codec.unpack_msr(wire)))
        assert bytes(fast._tx) == expected, k
        first_finite_seen |= slow._last_pos is not None
    assert fast.counters == slow.counters and fast._send_seq == slow._send_seq == 149
    assert first_finite_seen
    flags = ref.unpack_cmd(bytes(fast._tx)).cmd_flags
    assert flags & CmdFlags.JNTPOS


def test_one_krl_int_word_and_the_joints_read_from_the_datagram_are_the_decoded_values():
    rng = np.random.default_rng(24)
    for k in range(N_RANDOM):
        data = _framed(rng, codec.MSR_SIZE, codec.MSR_DATAGRAM_ID)
        if k % 3 == 0:  # signalling NaNs among the joints
            data[216:220] = (0x7F800001).to_bytes(4, "little")
        expected = ref.unpack_msr(bytes(data))
        words = [codec.unpack_msr(bytes(data)).krl_int_value(i) for i in range(16)]
        assert words == [int(v) for v in expected.krl_int]
        joints = codec.unpack_msr(bytes(data)).msr_jnt_pos_values()
        assert _bits(np.array(joints)) == _bits(expected.msr_jnt_pos)
    # once the array is decoded (and perhaps changed), and on a packet made in code: the array's values
    got = codec.unpack_msr(ref.pack_msr(_random_msr(rng)))
    got.krl_int[0] = 2
    got.msr_jnt_pos[6] = 0.5
    assert got.krl_int_value(0) == 2 and got.msr_jnt_pos_values()[6] == 0.5
    made = MsrData(krl_int=np.arange(16), msr_jnt_pos=np.linspace(-1.0, 1.0, 7))
    assert [made.krl_int_value(i) for i in range(16)] == list(range(16))
    assert made.msr_jnt_pos_values() == np.linspace(-1.0, 1.0, 7).tolist()
    with pytest.raises(IndexError):
        got.krl_int_value(16)
