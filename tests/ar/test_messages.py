"""Headset messages: poses in {H} recomputed independently, and the bytes checked against the spec.

The wire check parses the packed bytes with ``struct`` following the OpenIGTLink header, the v3
extended header and metadata, and the TRANSFORM/STRING body layouts, and recomputes the CRC64
(ECMA-182) bit by bit, independently of pyigtl, which packed them.  Both header versions are then
decoded by pyigtl's own unpacker and by our receiver (:class:`HologramScene`).  The C++ library's
view of the same stream is in ``test_igtl_cpp.py``.
"""

from __future__ import annotations

import struct
import time

import numpy as np
import pyigtl
import pytest

from study.ar.messages import (
    DEFAULT_HEADER_VERSION,
    DEVICE_NAMES,
    build_messages,
    format_state,
    pack_frame,
    pack_messages,
    parse_state,
    scene_transforms_mm,
)
from study.ar.receiver import HologramScene

POLY = 0x42F0E1EBA9EA3693


def crc64_ecma(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) if crc & (1 << 63) else (crc << 1)
            crc &= 0xFFFFFFFFFFFFFFFF
    return crc


def parse_metadata(header: bytes, body: bytes) -> dict[str, str]:
    """The v3 metadata: u16 count, then per entry u16 key size, u16 encoding, u32 value size; keys and values follow."""
    (count,) = struct.unpack(">H", header[:2])
    assert len(header) == 2 + 8 * count
    out, off = {}, 0
    for k in range(count):
        key_size, encoding, value_size = struct.unpack(">HHI", header[2 + 8 * k : 10 + 8 * k])
        assert encoding == 3  # US-ASCII
        key = body[off : off + key_size].decode("ascii")
        out[key] = body[off + key_size : off + key_size + value_size].decode("ascii")
        off += key_size + value_size
    assert off == len(body)
    return out


def parse_wire(data: bytes):
    """Split a byte stream into (header dict, content bytes) per the OpenIGTLink spec: version 1 (header and
    content) and version 2 (protocol v3: extended header, content, metadata header, metadata)."""
    out = []
    off = 0
    while off < len(data):
        version, mtype, device, sec, frac, size, crc = struct.unpack(">H12s20sIIQQ", data[off : off + 58])
        body = data[off + 58 : off + 58 + size]
        assert len(body) == size
        assert crc64_ecma(body) == crc
        msg = dict(
            version=version,
            type=mtype.rstrip(b"\0").decode(),
            device=device.rstrip(b"\0").decode(),
            time=sec + frac / 2**32,
        )
        if version == 1:
            msg.update(ext_size=0, msg_id=None, metadata=None, content=body)
        else:
            assert version == 2
            ext_size, meta_header, meta_size, msg_id = struct.unpack(">HHII", body[:12])
            end = size - meta_header - meta_size
            metadata = parse_metadata(body[end : end + meta_header], body[end + meta_header :])
            msg.update(ext_size=ext_size, msg_id=msg_id, metadata=metadata, content=body[ext_size:end])
        out.append(msg)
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


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize(("units", "scale"), [("m", 1e-3), ("mm", 1.0)])
def test_wire_bytes_follow_the_spec(evaluator, headset_frames, feasible_frame, units, scale, version):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    data = pack_messages(
        build_messages(feasible_frame, tr, units=units, timestamp=1_700_000_000.25, header_version=version)
    )
    msgs = parse_wire(data)
    assert [m["device"] for m in msgs] == list(DEVICE_NAMES)
    assert all(m["version"] == version for m in msgs)
    if version == 1:  # the plain header: no extended header, no metadata, the content is the whole body
        assert all(m["ext_size"] == 0 and m["metadata"] is None for m in msgs)
    else:  # the extended header with the frame number as message id, and the metadata
        assert all(m["ext_size"] == 12 and m["msg_id"] == 4242 for m in msgs)
        assert all(m["metadata"] == {"units": units, "frame": "4242"} for m in msgs)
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


def _probe_cases(proto, evaluator, aim, n: int):
    """``n`` frames of every kind: on the contour, tilted off the port, out of reach, and the probe missing;
    frame numbers up to past 2**32 (the v2 message id wraps)."""
    rcm = proto.rcm.point_mm
    far = rcm + np.array([0.0, 0.0, -1500.0])
    out = []
    for k, tip in enumerate(proto.contour.sample(n)):
        pose = {0: None, 1: aim(tip, rcm, 30.0), 2: aim(far, rcm)}.get(k % 6, aim(tip, rcm))
        out.append(evaluator.evaluate(pose, frame_number=k * 2**28 + 7, host_time_s=float(k)))
    return out


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("units", ["m", "mm"])
def test_pack_frame_sends_the_bytes_pyigtl_packs(proto, evaluator, headset_frames, aim, version, units):
    """The stream's own packer against pyigtl's messages packed by pyigtl, byte for byte, over frames of every
    status and timestamps on, just after and just before a whole second."""
    frames = _probe_cases(proto, evaluator, aim, 48)
    assert {"feasible", "probe_off_rcm", "probe_missing"} <= {f.status for f in frames}
    assert {"out_of_reach", "insertion_depth"} & {f.status for f in frames}
    assert max(f.frame_number for f in frames) > 2**32
    rng = np.random.default_rng(21)
    stamps = [1_700_000_000.0, 1_700_000_000.000000001, 1_700_000_000.999999999]
    stamps += list(1_700_000_000.0 + rng.random(len(frames) - len(stamps)) * 1e6)
    for f, stamp in zip(frames, stamps):
        tr = scene_transforms_mm(f, evaluator.robot, headset_frames)
        expect = pack_messages(build_messages(f, tr, units=units, timestamp=stamp, header_version=version))
        assert pack_frame(f, tr, units=units, timestamp=stamp, header_version=version) == expect


def test_pack_frame_stamps_now_by_default(evaluator, headset_frames, feasible_frame):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    before = time.time()
    msgs = parse_wire(pack_frame(feasible_frame, tr))
    after = time.time()
    assert [m["device"] for m in msgs] == list(DEVICE_NAMES)
    assert len({m["time"] for m in msgs}) == 1  # one timestamp for the whole frame
    assert before - 1e-6 <= msgs[0]["time"] <= after + 1e-6


def test_the_fixed_poses_are_computed_once_and_cannot_be_changed(rig, evaluator, headset_frames, feasible_frame):
    first = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    base2headset = rig.tracker2headset @ np.linalg.inv(rig.tracker2base)  # independent inverse
    np.testing.assert_allclose(first["RobotBase"], base2headset, atol=1e-9)
    for name in ("RobotBase", "RcmPort"):
        with pytest.raises(ValueError, match="read-only"):
            first[name][0, 3] += 1.0
    again = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    assert again["RobotBase"] is first["RobotBase"] and again["RcmPort"] is first["RcmPort"]
    a1 = again["RobotA1"].copy()
    first["RobotA1"][0, 3] += 1.0  # the per-frame poses are the caller's own
    np.testing.assert_array_equal(again["RobotA1"], a1)


def test_version_1_is_the_default():
    assert DEFAULT_HEADER_VERSION == 1


def _unpack_with_pyigtl(data: bytes) -> list[pyigtl.MessageBase]:
    """pyigtl's own receive path (comm.py): parse the header, create the message by type, unpack the body."""
    out, off = [], 0
    while off < len(data):
        fields = pyigtl.MessageBase.parse_header(data[off : off + 58])
        body = data[off + 58 : off + 58 + fields["body_size"]]
        msg = pyigtl.MessageBase.create_message(fields["message_type"])
        msg.unpack(fields, body)
        out.append(msg)
        off += 58 + fields["body_size"]
    return out


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("units", ["m", "mm"])
def test_pyigtl_and_our_receiver_decode_both_versions(evaluator, headset_frames, feasible_frame, version, units):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    data = pack_messages(build_messages(feasible_frame, tr, units=units, header_version=version))
    received = _unpack_with_pyigtl(data)
    assert [m.device_name for m in received] == list(DEVICE_NAMES)
    assert all(m.header_version == version for m in received)
    assert all(m.message_id == (4242 if version == 2 else 0) for m in received)
    assert all(m.metadata == ({"units": units, "frame": "4242"} if version == 2 else {}) for m in received)
    assert received[-1].string == format_state(feasible_frame, units)
    scene = HologramScene()
    assert scene.update(received)
    assert scene.units == units and scene.status == "feasible"
    for name, T in tr.items():  # back in mm, float32 on the wire
        got = scene.pose_mm(name)
        np.testing.assert_allclose(got[:3, :3], T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(got[:3, 3], T[:3, 3], atol=1e-3)


def test_receiver_takes_the_units_from_v2_metadata_before_the_first_state(evaluator, headset_frames, feasible_frame):
    tr = scene_transforms_mm(feasible_frame, evaluator.robot, headset_frames)
    transforms = _unpack_with_pyigtl(pack_messages(build_messages(feasible_frame, tr, units="mm", header_version=2)))
    scene = HologramScene()
    scene.update(transforms[:-1])  # no ArState yet
    np.testing.assert_allclose(scene.pose_mm("RcmPort")[:3, 3], tr["RcmPort"][:3, 3], atol=1e-3)
    v1 = _unpack_with_pyigtl(pack_messages(build_messages(feasible_frame, tr, units="mm", header_version=1)))
    scene = HologramScene()
    scene.update(v1[:-1])  # version 1 says the unit only in ArState: metres until it arrives
    np.testing.assert_allclose(scene.pose_mm("RcmPort")[:3, 3], tr["RcmPort"][:3, 3] * 1000.0, rtol=1e-6)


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
    with pytest.raises(ValueError, match=r"header_version: expected 1 \(every OpenIGTLink client\) or 2"):
        build_messages(feasible_frame, tr, header_version=3)
    for bad in ({"units": "cm"}, {"header_version": 3}, {"header_version": True}):
        with pytest.raises(ValueError, match=f"{next(iter(bad))}: expected"):
            pack_frame(feasible_frame, tr, **bad)
    with pytest.raises(ValueError, match="empty string"):
        parse_state("  ")
    with pytest.raises(ValueError, match="is not key=value"):
        parse_state("feasible frame")
