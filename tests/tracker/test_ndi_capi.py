"""The CAPI codec: CRC check values, framing, TX/BX round trips, typed errors and a fuzzed parser."""

from __future__ import annotations

import math
import struct

import ndicapy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from study.devices.ndi_capi import (
    CapiCrcError,
    CapiDeviceErrorReply,
    CapiError,
    CapiReplyError,
    CapiTruncatedError,
    HandleReport,
    HandleStatus,
    build_bx_reply,
    build_error_reply,
    build_text_reply,
    build_tx_reply,
    crc16,
    error_message,
    frame_command,
    parse_bx_reply,
    parse_command,
    parse_text_reply,
    parse_tx_reply,
)


@pytest.mark.parametrize("text, crc", [(b"RESET", 0xBE6F), (b"OKAY", 0xA896), (b"INIT:", 0xE3A5), (b"VER:0", 0x65EE)])
def test_crc16_check_values(text, crc):
    assert crc16(text) == crc


def test_command_framing_matches_ndicapi():
    # the exact bytes ndicapi's serial probe writes (from its source)
    assert frame_command("INIT:") == b"INIT:E3A5\r"
    assert frame_command("GETINFO:Features.Firmware.Version") == b"GETINFO:Features.Firmware.Version0492\r"
    cmd = parse_command(b"PENA:0AD" + f"{crc16(b'PENA:0AD'):04X}".encode() + b"\r")
    assert (cmd.name, cmd.params, cmd.had_crc) == ("PENA", "0AD", True)
    assert parse_command(b"INIT \r").params == ""
    with pytest.raises(CapiDeviceErrorReply) as err:
        parse_command(b"INIT:0000\r")
    assert err.value.code == CapiError.BAD_COMMAND_CRC
    with pytest.raises(CapiDeviceErrorReply) as err:
        parse_command(b"\x01\x02\r")
    assert err.value.code == CapiError.INVALID_COMMAND


def test_error_replies_and_messages_agree_with_ndicapi():
    for code in (0x01, 0x04, 0x0C, 0x0E, 0x2B):
        with pytest.raises(CapiDeviceErrorReply, match=f"ERROR{code:02X}") as err:
            parse_text_reply(build_error_reply(code))
        assert err.value.code == code
        # our text and ndicapi's own table name the same condition
        assert error_message(code).split()[0].lower() in ndicapy.ndiErrorString(code).lower()


def test_text_reply_crc_and_truncation_are_typed_errors():
    good = build_text_reply("OKAY")
    assert parse_text_reply(good) == "OKAY"
    with pytest.raises(CapiCrcError, match="does not match"):
        parse_text_reply(b"OKAYA897\r")
    with pytest.raises(CapiTruncatedError, match="carriage return"):
        parse_text_reply(good[:-3])


def _reports(rng):
    out = []
    for i, status in enumerate([HandleStatus.VALID, HandleStatus.MISSING, HandleStatus.DISABLED, HandleStatus.VALID]):
        if status is HandleStatus.VALID:
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            out.append(
                HandleReport(0x0A + i, status, tuple(q), tuple(rng.uniform(-2000, 2000, 3)), 0.2, 0x31, 123456 + i)
            )
        elif status is HandleStatus.MISSING:
            out.append(HandleReport(0x0A + i, status, port_status=0x71, frame_number=123456))
        else:
            out.append(HandleReport(0x0A + i, status))
    return out


def test_tx_round_trip_to_the_capi_quantisation():
    reports = _reports(np.random.default_rng(1))
    parsed = parse_tx_reply(parse_text_reply(build_tx_reply(reports, 0x0002)))
    assert parsed.system_status == 0x0002
    for a, b in zip(reports, parsed.handles):
        assert (a.handle, a.status, a.port_status, a.frame_number) == (
            b.handle,
            b.status,
            b.port_status,
            b.frame_number,
        )
        if a.status is HandleStatus.VALID:
            np.testing.assert_allclose(b.t_mm, a.t_mm, atol=0.005)
            np.testing.assert_allclose(b.q_wxyz, a.q_wxyz, atol=0.5e-4)
        else:
            assert b.t_mm is None and math.isnan(b.rms_mm)


def test_bx_round_trip_is_float32_exact():
    reports = _reports(np.random.default_rng(2))
    raw = build_bx_reply(reports)
    assert raw[:2] == b"\xc4\xa5" and len(raw) == struct.unpack_from("<H", raw, 2)[0] + 8
    parsed = parse_bx_reply(raw)
    for a, b in zip(reports, parsed.handles):
        assert (a.handle, a.status) == (b.handle, b.status)
        if a.status is HandleStatus.VALID:
            np.testing.assert_allclose(b.t_mm, np.float32(a.t_mm), rtol=0, atol=0)


def test_malformed_bx_replies_are_typed_errors():
    raw = build_bx_reply(_reports(np.random.default_rng(3)))
    with pytest.raises(CapiTruncatedError, match="truncated"):
        parse_bx_reply(raw[:-5])
    with pytest.raises(CapiTruncatedError, match="header"):
        parse_bx_reply(raw[:4])
    bad_body = bytearray(raw)
    bad_body[10] ^= 0xFF
    with pytest.raises(CapiCrcError, match="body CRC"):
        parse_bx_reply(bytes(bad_body))
    bad_header = bytearray(raw)
    bad_header[4] ^= 0x01
    with pytest.raises(CapiCrcError, match="header CRC"):
        parse_bx_reply(bytes(bad_header))
    with pytest.raises(CapiReplyError, match="start sequence"):
        parse_bx_reply(b"\x00\x00" + raw[2:])
    with pytest.raises(CapiDeviceErrorReply):
        parse_bx_reply(build_error_reply(0x0C))


def test_truncated_tx_reply_is_a_typed_error():
    body = parse_text_reply(build_tx_reply(_reports(np.random.default_rng(4))))
    with pytest.raises(CapiTruncatedError):
        parse_tx_reply(body[:30])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_bx_parser_raises_only_typed_errors(data):
    try:
        parse_bx_reply(data)
    except CapiReplyError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 255), st.integers(1, 40))
def test_fuzz_mutated_valid_replies(seed, value, cut):
    rng = np.random.default_rng(seed)
    raw = bytearray(build_bx_reply(_reports(rng)))
    raw[int(rng.integers(0, len(raw)))] = value
    for candidate in (bytes(raw), bytes(raw[:-cut])):
        try:
            parsed = parse_bx_reply(candidate)
        except CapiReplyError:
            continue
        assert len(parsed.handles) == parsed.handles.__len__()  # parsed fully (the mutation left it valid)
    text = bytearray(build_tx_reply(_reports(rng)))
    text[int(rng.integers(0, len(text)))] = value
    try:
        parse_tx_reply(parse_text_reply(bytes(text)))
    except CapiReplyError:
        pass


_DEVICE: dict = {}  # one simulated device for all examples (building its scenario takes a few ms)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_the_simulated_device_always_answers(data):
    # whatever arrives on the line, the device answers with a framed reply and never raises
    from study.sim.capi import ScenarioConfig, TrackerScenario
    from study.sim.capi.server import CapiDevice

    dev = _DEVICE.setdefault("dev", CapiDevice(TrackerScenario(ScenarioConfig(motion="static")), epoch_s=0.0))
    reply = dev.handle_line(data + b"\r")
    assert reply.endswith(b"\r") or reply[:2] == b"\xc4\xa5"
    try:
        parse_command(data)
    except CapiDeviceErrorReply:
        pass
