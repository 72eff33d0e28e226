"""The OpenIGTLink server: several clients at once, reconnects, stalled clients, bind errors (loopback)."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pyigtl
import pytest

from study.ar.server import HeadsetServer
from study.errors import DeviceError


def frame_bytes(frame_id: int, pad: int = 0) -> bytes:
    """A frame as the AR stage sends it: TRANSFORM(s) and a STRING, message id = frame number."""
    msgs = []
    for k in range(1 + pad):
        t = pyigtl.TransformMessage(np.eye(4), device_name=f"RobotA{k % 7 + 1}")
        t.header_version = 2
        t.message_id = frame_id
        msgs.append(t)
    s = pyigtl.StringMessage(f"feasible frame={frame_id}", device_name="ArState")
    s.header_version = 2
    s.message_id = frame_id
    msgs.append(s)
    return b"".join(m.pack() for m in msgs)


class RawClient:
    """A plain-socket OpenIGTLink reader: splits the stream into messages by the header's body size."""

    def __init__(self, port: int, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.buf = b""
        self.ids: list[int] = []  # message ids of the ArState messages received, in order

    def pump(self, duration_s: float = 0.05) -> None:
        end = time.monotonic() + duration_s
        while (remaining := end - time.monotonic()) > 0:
            self.sock.settimeout(max(remaining, 1e-4))
            try:
                chunk = self.sock.recv(1 << 16)
            except socket.timeout:
                continue
            if not chunk:
                break
            self.buf += chunk
            while len(self.buf) >= 58:
                _, mtype, device, _, _, size, _ = struct.unpack(">H12s20sIIQQ", self.buf[:58])
                if len(self.buf) < 58 + size:
                    break
                body = self.buf[58 : 58 + size]
                self.buf = self.buf[58 + size :]
                if device.rstrip(b"\0") == b"ArState":
                    self.ids.append(struct.unpack(">I", body[8:12])[0])

    def close(self) -> None:
        self.sock.close()


def wait_until(cond, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def server():
    s = HeadsetServer(port=0).start()
    yield s
    s.stop()


def test_two_pyigtl_clients_at_once(server):
    clients = [pyigtl.OpenIGTLinkClient("127.0.0.1", server.port) for _ in range(2)]
    try:
        assert wait_until(lambda: server.n_clients == 2)
        got = [None, None]
        for i in range(1, 40):
            server.publish(frame_bytes(i))
            time.sleep(0.005)
        for k, c in enumerate(clients):
            msg = c.wait_for_message("ArState", timeout=2.0)
            got[k] = msg
        assert all(m is not None for m in got)
        assert all(m.string.startswith("feasible frame=") for m in got)
        assert all(m.header_version == 2 for m in got)
    finally:
        for c in clients:
            c.stop()


def test_reconnecting_client_does_not_disturb_the_others(server):
    steady = RawClient(server.port)
    assert wait_until(lambda: server.n_clients == 1)
    publish_s = []
    flaky = None
    for i in range(1, 201):
        if i % 40 == 1:  # connect / disconnect a second client every 40 frames
            if flaky is None:
                flaky = RawClient(server.port)
            else:
                flaky.close()
                flaky = None
        t0 = time.perf_counter()
        server.publish(frame_bytes(i))
        publish_s.append(time.perf_counter() - t0)
        steady.pump(0.002)
    steady.pump(0.2)
    assert flaky is not None
    flaky.close()
    # the steady client saw every frame, in order (it keeps up, so nothing is dropped for it)
    assert steady.ids == list(range(1, 201))
    assert len(publish_s) == 200  # every publish returned while clients came and went (timings: bench_ar)
    assert wait_until(lambda: server.stats().disconnections == 3)
    assert server.stats().connections == 4  # the steady client and three flaky connections
    assert server.n_clients == 1
    steady.close()


def test_stalled_client_costs_the_others_nothing(server):
    stalled = RawClient(server.port, rcvbuf=4096)  # connects, never reads
    reader = RawClient(server.port)
    assert wait_until(lambda: server.n_clients == 2)
    n = 150
    for i in range(1, n + 1):
        # ~50 kB per frame: the stalled socket fills at once; a publish that waited for it would never
        # return (the test's time-out fails it); how long a publish takes is measured in benchmarks/bench_ar.py
        server.publish(frame_bytes(i, pad=400))
        reader.pump(0.003)
    reader.pump(0.3)
    stats = server.stats()
    by_addr = {c.address: c for c in stats.clients}
    stalled_stats = by_addr[f"127.0.0.1:{stalled.sock.getsockname()[1]}"]
    reader_stats = by_addr[f"127.0.0.1:{reader.sock.getsockname()[1]}"]
    assert stalled_stats.frames_dropped > n // 2  # stale frames were dropped, not queued
    assert reader.ids[-1] == n  # the reader got the newest frame
    assert reader.ids == sorted(reader.ids)  # in order, never torn
    assert reader_stats.frames_sent >= len(reader.ids)
    stalled.close()
    reader.close()


def test_late_client_gets_the_latest_frame_at_once(server):
    server.publish(frame_bytes(7))
    server.publish(frame_bytes(8))
    late = RawClient(server.port)
    late.pump(0.3)
    assert late.ids == [8]
    late.close()


def test_port_in_use_gives_a_clear_error(server):
    other = HeadsetServer(port=server.port)
    with pytest.raises(DeviceError, match=rf"cannot listen on 127.0.0.1:{server.port}.*pass another --port"):
        other.start()


def test_publish_validates_and_stop_is_idempotent():
    s = HeadsetServer(port=0).start()
    with pytest.raises(ValueError, match="at least one message"):
        s.publish(b"")
    s.stop()
    s.stop()
    with pytest.raises(ValueError, match="port: expected 0..65535"):
        HeadsetServer(port=70000)


def test_bind_address_not_on_this_pc():
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): never an address of this machine, nothing is sent
    with pytest.raises(DeviceError, match=r"cannot listen on 192.0.2.1:0 .*protocol \[headset\] bind_address"):
        HeadsetServer(port=0, bind_address="192.0.2.1").start()
