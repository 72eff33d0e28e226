"""FRI 1.x codec: sizes, offsets against an independent layout, round trips, typed rejections, fuzzing."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from study.devices.fri.codec import (
    CMD_DATAGRAM_ID,
    CMD_SIZE,
    MSR_DATAGRAM_ID,
    MSR_SIZE,
    CmdData,
    CmdFlags,
    FriQuality,
    FriState,
    MsrData,
    pack_cmd,
    pack_msr,
    seq_newer,
    unpack_cmd,
    unpack_msr,
)
from study.devices.fri.errors import FriPacketError
from study.errors import StudyError

# The byte offsets of friComm.h (docs/fri.md), written out independently of the codec's struct format.
MSR_DTYPE = np.dtype(
    {
        "names": [
            "sendSeq",
            "reflSeq",
            "packetSize",
            "datagramId",
            "realData",
            "intData",
            "boolData",
            "fill",
            "timestamp",
            "state",
            "quality",
            "desiredMsrSampleTime",
            "desiredCmdSampleTime",
            "safetyLimits",
            "stat",
            "missCounter",
            "power",
            "control",
            "error",
            "warning",
            "temperature",
            "msrJntPos",
            "msrCartPos",
            "cmdJntPos",
            "cmdJntPosFriOffset",
            "cmdCartPos",
            "cmdCartPosFriOffset",
            "msrJntTrq",
            "estExtJntTrq",
            "estExtTcpFT",
            "jacobian",
            "massMatrix",
            "gravity",
        ],
        "formats": [
            "<u2",
            "<u2",
            "<u2",
            "<u2",
            ("<f4", 16),
            ("<i4", 16),
            "<u2",
            "<u2",
            "<f4",
            "<u2",
            "<u2",
            "<f4",
            "<f4",
            "<f4",
            ("<f4", 4),
            "<u4",
            "<u2",
            "<u2",
            "<u2",
            "<u2",
            ("<f4", 7),
            ("<f4", 7),
            ("<f4", 12),
            ("<f4", 7),
            ("<f4", 7),
            ("<f4", 12),
            ("<f4", 12),
            ("<f4", 7),
            ("<f4", 7),
            ("<f4", 6),
            ("<f4", 42),
            ("<f4", 49),
            ("<f4", 7),
        ],
        "offsets": [
            0,
            2,
            4,
            6,
            8,
            72,
            136,
            138,
            140,
            144,
            146,
            148,
            152,
            156,
            160,
            176,
            180,
            182,
            184,
            186,
            188,
            216,
            244,
            292,
            320,
            348,
            396,
            444,
            472,
            500,
            524,
            692,
            888,
        ],
        "itemsize": 916,
    }
)
CMD_DTYPE = np.dtype(
    {
        "names": [
            "sendSeq",
            "reflSeq",
            "packetSize",
            "datagramId",
            "realData",
            "intData",
            "boolData",
            "fill",
            "cmdFlags",
            "jntPos",
            "cartPos",
            "addJntTrq",
            "addTcpFT",
            "jntStiffness",
            "jntDamping",
            "cartStiffness",
            "cartDamping",
        ],
        "formats": [
            "<u2",
            "<u2",
            "<u2",
            "<u2",
            ("<f4", 16),
            ("<i4", 16),
            "<u2",
            "<u2",
            "<u4",
            ("<f4", 7),
            ("<f4", 12),
            ("<f4", 7),
            ("<f4", 6),
            ("<f4", 7),
            ("<f4", 7),
            ("<f4", 6),
            ("<f4", 6),
        ],
        "offsets": [0, 2, 4, 6, 8, 72, 136, 138, 140, 144, 172, 220, 248, 272, 300, 328, 352],
        "itemsize": 376,
    }
)


def _f32(rng, n):
    return rng.normal(size=n).astype(np.float32).astype(float)


def _random_msr(rng) -> MsrData:
    return MsrData(
        send_seq=int(rng.integers(0, 65536)),
        refl_seq=int(rng.integers(0, 65536)),
        krl_real=_f32(rng, 16),
        krl_int=rng.integers(-(2**31), 2**31, size=16),
        krl_bool=int(rng.integers(0, 65536)),
        timestamp_s=float(np.float32(12.5)),
        state=FriState.CMD,
        quality=FriQuality.INVALID,
        answer_rate=float(np.float32(0.99)),
        latency_s=float(np.float32(2e-4)),
        miss_counter=int(rng.integers(0, 2**32)),
        power=0x7F,
        control=3,
        temperature=_f32(rng, 7),
        msr_jnt_pos=_f32(rng, 7),
        msr_cart_pos=_f32(rng, 12),
        cmd_jnt_pos=_f32(rng, 7),
        cmd_jnt_pos_fri_offset=_f32(rng, 7),
        cmd_cart_pos=_f32(rng, 12),
        cmd_cart_pos_fri_offset=_f32(rng, 12),
        msr_jnt_trq=_f32(rng, 7),
        est_ext_jnt_trq=_f32(rng, 7),
        est_ext_tcp_ft=_f32(rng, 6),
        jacobian=_f32(rng, 42).reshape(6, 7),
        mass_matrix=_f32(rng, 49).reshape(7, 7),
        gravity=_f32(rng, 7),
    )


def test_sizes_match_the_reference_layout():
    assert MSR_DTYPE.itemsize == MSR_SIZE == 916 == struct.calcsize("<4H16f16i2Hf2H3f4fI4H7f175f")
    assert CMD_DTYPE.itemsize == CMD_SIZE == 376 == struct.calcsize("<4H16f16i2HI58f")


def test_measurement_fields_land_at_the_reference_offsets():
    m = _random_msr(np.random.default_rng(1))
    raw = np.frombuffer(pack_msr(m), dtype=MSR_DTYPE)[0]
    assert raw["packetSize"] == 916 and raw["datagramId"] == 0x2006
    assert raw["sendSeq"] == m.send_seq and raw["reflSeq"] == m.refl_seq
    assert raw["state"] == 2 and raw["quality"] == 0xFFFF  # INVALID (-1) travels as 0xFFFF
    assert raw["control"] == 3 and raw["power"] == 0x7F and raw["missCounter"] == m.miss_counter
    np.testing.assert_array_equal(raw["intData"], m.krl_int)
    np.testing.assert_array_equal(raw["msrJntPos"], m.msr_jnt_pos)
    np.testing.assert_array_equal(raw["cmdJntPosFriOffset"], m.cmd_jnt_pos_fri_offset)
    np.testing.assert_array_equal(raw["estExtTcpFT"], m.est_ext_tcp_ft)
    np.testing.assert_array_equal(raw["jacobian"].reshape(6, 7), m.jacobian)
    np.testing.assert_array_equal(raw["massMatrix"].reshape(7, 7), m.mass_matrix)
    np.testing.assert_array_equal(raw["gravity"], m.gravity)
    assert raw["stat"][0] == np.float32(0.99) and raw["timestamp"] == np.float32(12.5)


def test_measurement_decodes_a_packet_built_from_the_reference_layout():
    raw = np.zeros(1, dtype=MSR_DTYPE)
    raw["sendSeq"], raw["reflSeq"], raw["packetSize"], raw["datagramId"] = 65535, 7, 916, 0x2006
    raw["intData"][0, 15] = 20
    raw["state"], raw["quality"] = 2, 3
    raw["msrJntPos"] = np.arange(7) * 0.25
    raw["massMatrix"] = np.arange(49)
    m = unpack_msr(raw.tobytes())
    assert m.send_seq == 65535 and m.handshake == 20 and m.state == FriState.CMD and m.quality == FriQuality.PERFECT
    np.testing.assert_array_equal(m.msr_jnt_pos, np.arange(7) * 0.25)
    assert m.mass_matrix[6, 6] == 48 and m.mass_matrix[1, 0] == 7


def test_command_fields_land_at_the_reference_offsets():
    rng = np.random.default_rng(2)
    c = CmdData(
        send_seq=3,
        refl_seq=65535,
        krl_int=np.arange(16),
        cmd_flags=CmdFlags.JNTPOS | CmdFlags.JNTSTIFF,
        jnt_pos=_f32(rng, 7),
        jnt_stiffness=np.zeros(7),
        jnt_damping=np.full(7, np.float32(0.7)),
        cart_damping=_f32(rng, 6),
    )
    raw = np.frombuffer(pack_cmd(c), dtype=CMD_DTYPE)[0]
    assert raw["packetSize"] == 376 and raw["datagramId"] == 0x1005 and raw["reflSeq"] == 65535
    assert raw["cmdFlags"] == 0x0011
    np.testing.assert_array_equal(raw["jntPos"], c.jnt_pos)
    np.testing.assert_array_equal(raw["cartDamping"], c.cart_damping)
    np.testing.assert_array_equal(raw["jntDamping"], np.float32(0.7))
    d = unpack_cmd(pack_cmd(c))
    assert d.control_scheme == 14 and d.handshake == 15 and d.cmd_flags == 0x11


def test_round_trip_is_byte_exact():
    m = _random_msr(np.random.default_rng(3))
    b = pack_msr(m)
    assert pack_msr(unpack_msr(b)) == b
    c = CmdData(send_seq=9, jnt_pos=_f32(np.random.default_rng(4), 7))
    assert pack_cmd(unpack_cmd(pack_cmd(c))) == pack_cmd(c)


@pytest.mark.parametrize("n", [0, 8, 375, 915, 917, 2048])
def test_wrong_size_is_rejected(n):
    with pytest.raises(FriPacketError, match=rf"{n} bytes, expected 916"):
        unpack_msr(bytes(n))
    with pytest.raises(FriPacketError, match=rf"{n} bytes, expected 376"):
        unpack_cmd(bytes(n))


def test_wrong_datagram_id_and_packet_size_are_rejected():
    b = bytearray(pack_msr(MsrData()))
    struct.pack_into("<H", b, 6, CMD_DATAGRAM_ID)
    with pytest.raises(FriPacketError, match="datagram id 0x1005, expected 0x2006"):
        unpack_msr(bytes(b))
    b = bytearray(pack_msr(MsrData()))
    struct.pack_into("<H", b, 4, 900)
    with pytest.raises(FriPacketError, match="packetSize 900, expected 916"):
        unpack_msr(bytes(b))
    c = bytearray(pack_cmd(CmdData()))
    struct.pack_into("<H", c, 6, MSR_DATAGRAM_ID)
    with pytest.raises(FriPacketError, match="datagram id 0x2006"):
        unpack_cmd(bytes(c))
    # a measurement sent to the KRC's command decoder has the wrong size
    with pytest.raises(FriPacketError) as info:
        unpack_cmd(pack_msr(MsrData()))
    assert isinstance(info.value, StudyError) and isinstance(info.value, ValueError)


def test_pack_rejects_wrong_shapes_and_ranges():
    with pytest.raises(ValueError, match=r"jnt_pos: expected shape \(7,\)"):
        pack_cmd(CmdData(jnt_pos=np.zeros(6)))
    with pytest.raises(ValueError, match="krl_int: expected 16 integers"):
        pack_msr(MsrData(krl_int=np.zeros(15, dtype=int)))
    with pytest.raises(ValueError, match="out of range"):
        pack_msr(MsrData(krl_int=np.full(16, 2**40)))


def test_sequence_counter_wraps():
    assert seq_newer(0, 65535) and seq_newer(5, 65530) and seq_newer(2, 1)
    assert not seq_newer(65535, 0) and not seq_newer(1, 1) and not seq_newer(1, 2)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=1000))
def test_fuzz_random_datagrams_decode_or_raise_typed(data):
    for decode in (unpack_msr, unpack_cmd):
        try:
            decode(data)
        except FriPacketError:
            pass


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=MSR_SIZE - 8, max_size=MSR_SIZE - 8), st.integers(0, 65535), st.integers(0, 65535))
def test_fuzz_well_framed_measurements_round_trip(body, send, refl):
    data = struct.pack("<4H", send, refl, MSR_SIZE, MSR_DATAGRAM_ID) + body
    m = unpack_msr(data)
    again = unpack_msr(pack_msr(m))
    a = np.frombuffer(pack_msr(m), dtype=MSR_DTYPE)[0]
    b = np.frombuffer(pack_msr(again), dtype=MSR_DTYPE)[0]
    assert a.tobytes() == b.tobytes()  # re-encoding is stable (NaN payloads may be canonicalised once)
    assert m.send_seq == send and m.refl_seq == refl
    ref = np.frombuffer(data, dtype=MSR_DTYPE)[0]
    np.testing.assert_array_equal(m.krl_int, ref["intData"])
    with np.errstate(invalid="ignore"):  # signalling NaNs in random bytes
        np.testing.assert_array_equal(m.msr_jnt_pos, ref["msrJntPos"].astype(float))


finite32 = st.floats(-1e6, 1e6, width=32)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 65535),
    st.integers(0, 65535),
    st.integers(0, 0xFFFFFFFF),
    hnp.arrays(np.float64, 58, elements=finite32),
    hnp.arrays(np.int64, 16, elements=st.integers(-(2**31), 2**31 - 1)),
)
def test_fuzz_commands_round_trip_exactly(send, refl, flags, floats, ints):
    c = CmdData(
        send_seq=send,
        refl_seq=refl,
        cmd_flags=flags,
        krl_int=ints,
        jnt_pos=floats[:7],
        cart_pos=floats[7:19],
        add_jnt_trq=floats[19:26],
        add_tcp_ft=floats[26:32],
        jnt_stiffness=floats[32:39],
        jnt_damping=floats[39:46],
        cart_stiffness=floats[46:52],
        cart_damping=floats[52:58],
    )
    d = unpack_cmd(pack_cmd(c))
    assert (d.send_seq, d.refl_seq, d.cmd_flags) == (send, refl, flags)
    np.testing.assert_array_equal(d.krl_int, ints)
    np.testing.assert_array_equal(
        np.concatenate(
            [
                d.jnt_pos,
                d.cart_pos,
                d.add_jnt_trq,
                d.add_tcp_ft,
                d.jnt_stiffness,
                d.jnt_damping,
                d.cart_stiffness,
                d.cart_damping,
            ]
        ),
        floats,
    )
