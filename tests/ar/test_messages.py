"""Headset messages: poses in {H} recomputed independently, and the bytes checked against the spec.

The wire check parses the packed bytes with ``struct`` following the OpenIGTLink header and
TRANSFORM/STRING body layouts, and recomputes the CRC64 (ECMA-182) bit by bit, independently of
pyigtl, which packed them.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from study.ar.messages import (
    DEVICE_NAMES,
    build_messages,
    format_state,
    pack_messages,
    parse_state,
    scene_transforms_mm,
)

POLY = 0x42F0E1EBA9EA3693


def crc64_ecma(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) if crc & (1 << 63) else (crc << 1)
            crc &= 0xFFFFFFFFFFFFFFFF
    return crc


def parse_wire(data: bytes):
    """Split a byte stream into (header dict, content bytes) per the OpenIGTLink v3 spec."""
    out = []
    off = 0
    while off < len(data):
        version, mtype, device, sec, frac, size, crc = struct.unpack(">H12s20sIIQQ", data[off : off + 58])
        body = data[off + 58 : off + 58 + size]
        assert len(body) == size
        assert crc64_ecma(body) == crc
        ext_size, meta_header, meta_size, msg_id = struct.unpack(">HHII", body[:12])
        content = body[ext_size : size - meta_header - meta_size]
        out.append(
            dict(
                version=version,
                type=mtype.rstrip(b"\0").decode(),
                device=device.rstrip(b"\0").decode(),
                time=sec + frac / 2**32,
                ext_size=ext_size,
                msg_id=msg_id,
                content=content,
            )
        )
        off += 58 + size
    return out


def decode_transform(content: bytes) -> np.ndarray:
    v = struct.unpack(">12f", content)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    return T


@pytest.fixture
def feasible_frame(proto, evaluator, aim):
    tip = proto.contour.sample(5)[2]
    return evaluator.evaluate(aim(tip, proto.rcm.point_mm), frame_number=4242, host_time_s=10.0)


def test_scene_transforms_in_headset_frame(proto, rig, evaluator, headset_frames, feasible_frame):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    assert tuple(tr) == DEVICE_NAMES[:-1]
    base2headset = rig.tracker2headset @ np.linalg.inv(rig.tracker2base)  # independent inverse
    np.testing.assert_allclose(tr["RobotBase"], base2headset, atol=1e-9)
    # the probe tip and the instrument tip coincide in {H} for a feasible frame
    tip_h = (base2headset @ np.append(feasible_frame.tip_in_base_mm, 1.0))[:3]
    np.testing.assert_allclose(tr["ProbeTip"][:3, 3], tip_h, atol=0.01)
    np.testing.assert_allclose(tr["Instrument"][:3, 3], tip_h, atol=0.01)
    rcm_h = (base2headset @ np.append(proto.rcm.point_mm, 1.0))[:3]
    np.testing.assert_allclose(tr["RcmPort"][:3, 3], rcm_h, atol=1e-9)
    # the instrument shaft (flange -> tip) passes through the RCM
    a, b = tr["RobotFlange"][:3, 3], tr["Instrument"][:3, 3]
    u = (b - a) / np.linalg.norm(b - a)
    assert np.linalg.norm(np.cross(rcm_h - a, u)) < 0.01
    assert np.linalg.norm(b - a) == pytest.approx(proto.tool.shaft_length_mm, abs=1e-6)
    # the first joint sits 110 mm above the base along the base z axis
    np.testing.assert_allclose(tr["RobotA1"][:3, 3], (base2headset @ [0, 0, 110.0, 1])[:3], atol=1e-9)


@pytest.mark.parametrize(("units", "scale"), [("m", 1e-3), ("mm", 1.0)])
def test_wire_bytes_follow_the_spec(evaluator, headset_frames, feasible_frame, units, scale):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    data = pack_messages(build_messages(feasible_frame, tr, units=units, timestamp=1_700_000_000.25))
    msgs = parse_wire(data)
    assert [m["device"] for m in msgs] == list(DEVICE_NAMES)
    assert all(m["version"] == 2 and m["ext_size"] == 12 for m in msgs)
    assert all(m["msg_id"] == 4242 for m in msgs)
    assert all(m["time"] == pytest.approx(1_700_000_000.25, abs=1e-6) for m in msgs)
    for m in msgs[:-1]:
        assert m["type"] == "TRANSFORM" and len(m["content"]) == 48
        T = decode_transform(m["content"])
        expect = tr[m["device"]].copy()
        expect[:3, 3] *= scale
        np.testing.assert_allclose(T[:3, :3], expect[:3, :3], atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(T[:3, 3], expect[:3, 3], rtol=1e-6, atol=1e-5 * scale)
    state = msgs[-1]
    assert state["type"] == "STRING"
    encoding, length = struct.unpack(">HH", state["content"][:4])
    assert encoding == 3  # US-ASCII
    text = state["content"][4 : 4 + length].decode("ascii")
    assert text == format_state(feasible_frame, units)
    fields = parse_state(text)
    assert fields["status"] == "feasible" and fields["frame"] == "4242" and fields["units"] == units


def test_missing_probe_sends_no_probe_tip(evaluator, headset_frames):
    f = evaluator.evaluate(None, frame_number=3)
    tr = scene_transforms_mm(f, evaluator.robot, headset_frames)
    assert "ProbeTip" not in tr and "RcmPort" in tr
    msgs = parse_wire(pack_messages(build_messages(f, tr)))
    assert msgs[-1]["device"] == "ArState"
    assert b"probe_missing" in msgs[-1]["content"]


def test_validation_messages(evaluator, headset_frames, feasible_frame):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    with pytest.raises(ValueError, match="units: expected 'm' or 'mm', got 'cm'"):
        build_messages(feasible_frame, tr, units="cm")
    with pytest.raises(ValueError, match="empty string"):
        parse_state("  ")
    with pytest.raises(ValueError, match="is not key=value"):
        parse_state("feasible frame")
