"""The OpenIGTLink server: several clients at once, reconnects, stalled clients and their eviction, bind errors.

Loopback only.  Eviction is driven by an injected clock, so no assertion depends on how fast this
machine runs; the waits below are bounds on events (frames received, the server's counters).
"""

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

    def pump_until(self, cond, timeout_s: float = 10.0) -> bool:
        """Read until ``cond()`` holds (True) or ``timeout_s`` passed (False)."""
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                return False
            self.pump(0.01)
        return True

    def read_to_eof(self, timeout_s: float = 10.0) -> bool:
        """Read everything the server left in the socket; True if the server closed the connection."""
        self.sock.settimeout(timeout_s)
        try:
            while self.sock.recv(1 << 16):
                pass
        except ConnectionResetError:
            return True
        except socket.timeout:
            return False
        return True

    def close(self) -> None:
        self.sock.close()


class FakeClock:
    """The server's clock, set by the test."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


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


def test_stalled_client_costs_the_others_nothing():
    """While one client never reads, a reading client gets every frame, in order, whole, and nothing is
    queued for the stalled one beyond the newest frame.  The server's clock stands still, so the stalled
    client is not evicted meanwhile.  How long a publish takes is measured in benchmarks/bench_ar.py."""
    with HeadsetServer(port=0, clock=FakeClock()) as server:
        stalled = RawClient(server.port, rcvbuf=4096)  # connects, never reads
        reader = RawClient(server.port)
        assert wait_until(lambda: server.n_clients == 2)
        n = 150
        for i in range(1, n + 1):
            # ~50 kB per frame: the stalled socket fills at once; a publish that waited for it would
            # never return, and the reader would not get frame i (the test's time-out fails it)
            server.publish(frame_bytes(i, pad=400))
            assert reader.pump_until(lambda i=i: len(reader.ids) >= i), f"the reader did not get frame {i}"
        by_addr = {c.address: c for c in server.stats().clients}
        stalled_stats = by_addr[f"127.0.0.1:{stalled.sock.getsockname()[1]}"]
        reader_stats = by_addr[f"127.0.0.1:{reader.sock.getsockname()[1]}"]
        assert reader.ids == list(range(1, n + 1))  # every frame, in order, never torn
        assert reader_stats.frames_dropped == 0 and reader_stats.frames_sent == n
        assert stalled_stats.frames_dropped > n // 2  # stale frames were dropped, not queued
        assert stalled_stats.frames_sent + stalled_stats.frames_dropped <= n
        assert stalled_stats.undrained_since_s is not None and server.stats().evicted_stalled == 0
        stalled.close()
        reader.close()


def _fill_until_undrained(server: HeadsetServer, first_id: int) -> int:
    """Publish ~50 kB frames until every client has a frame stuck on its socket; the last frame id."""
    i = first_id
    while not all(c.undrained_since_s is not None for c in server.stats().clients):
        server.publish(frame_bytes(i, pad=400))
        assert i < first_id + 500, "the clients' sockets never filled"
        i += 1
    return i - 1


def test_clients_that_never_read_are_dropped_and_a_new_client_is_served():
    """Eight connections that never read hold every slot; a ninth waits.  Once they have not drained
    their sockets for the stall time-out, they are dropped and the ninth gets the latest frame at once
    (on the server's clock, at the instant of the eviction)."""
    clock = FakeClock()
    with HeadsetServer(port=0, max_clients=8, stall_timeout_s=2.0, clock=clock) as server:
        stalled = [RawClient(server.port, rcvbuf=4096) for _ in range(8)]
        assert wait_until(lambda: server.n_clients == 8)
        last = _fill_until_undrained(server, 1)
        newcomer = RawClient(server.port)
        clock.now = 1.999  # not yet
        assert server.publish(frame_bytes(last + 1, pad=400)) == 8
        stats = server.stats()
        assert stats.evicted_stalled == 0 and stats.connections == 8  # the newcomer waits for a slot
        clock.now = 2.0
        assert server.publish(frame_bytes(last + 2)) == 0  # all eight dropped before the frame went out
        assert server.stats().evicted_stalled == 8
        assert newcomer.pump_until(lambda: len(newcomer.ids) >= 1), "the new client got nothing"
        assert newcomer.ids == [last + 2]  # the latest frame, whole
        stats = server.stats()
        assert stats.connections == 9 and stats.disconnections == 8 and server.n_clients == 1
        assert stats.clients[0].frames_sent == 1 and stats.clients[0].undrained_since_s is None
        for s in stalled:
            assert s.read_to_eof(), "the server did not close a stalled connection"
            s.close()
        newcomer.close()


def test_stalled_clients_are_dropped_without_publishing_too():
    """The serve loop itself evicts (a paused stream must not leave the slots held)."""
    clock = FakeClock()
    with HeadsetServer(port=0, max_clients=2, stall_timeout_s=0.5, clock=clock) as server:
        stalled = [RawClient(server.port, rcvbuf=4096) for _ in range(2)]
        assert wait_until(lambda: server.n_clients == 2)
        _fill_until_undrained(server, 1)
        newcomer = RawClient(server.port)
        clock.now = 0.5
        assert wait_until(lambda: server.stats().evicted_stalled == 2, timeout_s=10.0)
        assert newcomer.pump_until(lambda: len(newcomer.ids) >= 1)
        for s in (*stalled, newcomer):
            s.close()


def test_a_client_that_drains_late_is_kept():
    """The rule is 'has not drained for N s', not 'was slow once': a client that catches up in time stays."""
    clock = FakeClock()
    with HeadsetServer(port=0, stall_timeout_s=2.0, clock=clock) as server:
        slow = RawClient(server.port, rcvbuf=4096)
        assert wait_until(lambda: server.n_clients == 1)
        last = _fill_until_undrained(server, 1)
        clock.now = 1.5
        assert slow.pump_until(lambda: last in slow.ids)  # it reads everything: the server finishes its frame
        assert wait_until(lambda: server.stats().clients[0].undrained_since_s is None)
        clock.now = 3.0  # 3 s after the frame got stuck, but it drained at 1.5 s
        server.publish(frame_bytes(last + 1))
        assert server.stats().evicted_stalled == 0
        assert slow.pump_until(lambda: last + 1 in slow.ids)
        slow.close()


def test_late_client_gets_the_latest_frame_at_once(server):
    server.publish(frame_bytes(7))
    server.publish(frame_bytes(8))
    late = RawClient(server.port)
    late.pump(0.3)
    assert late.ids == [8]
    late.close()


def test_a_frame_published_as_its_packer_is_packed_only_for_a_client(server):
    packed = []

    def packer(frame_id):
        def pack():
            packed.append(frame_id)
            return frame_bytes(frame_id)

        return pack

    server.publish(packer(7))
    server.publish(packer(8))
    assert packed == [] and server.stats().frames_published == 2  # nobody watches: nothing packed
    late = RawClient(server.port)
    assert late.pump_until(lambda: late.ids == [8])  # the latest frame, packed when the client came
    assert wait_until(lambda: server.n_clients == 1)
    server.publish(packer(9))  # with a client: packed at once
    assert late.pump_until(lambda: late.ids == [8, 9])
    assert packed == [8, 9]
    late.close()


def test_port_in_use_gives_a_clear_error(server):
    other = HeadsetServer(port=server.port)
    with pytest.raises(DeviceError, match=rf"cannot listen on 127.0.0.1:{server.port}.*pass another --port"):
        other.start()


def test_publish_validates_and_stop_is_idempotent():
    s = HeadsetServer(port=0).start()
    with pytest.raises(ValueError, match="at least one message"):
        s.publish(b"")
    client = RawClient(s.port)
    assert wait_until(lambda: s.n_clients == 1)
    with pytest.raises(ValueError, match="packed to nothing"):
        s.publish(lambda: b"")
    client.close()
    s.stop()
    s.stop()
    with pytest.raises(ValueError, match="port: expected 0..65535"):
        HeadsetServer(port=70000)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="stall_timeout_s: expected a positive number of seconds"):
            HeadsetServer(port=0, stall_timeout_s=bad)


def test_bind_address_not_on_this_pc():
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): never an address of this machine, nothing is sent
    with pytest.raises(DeviceError, match=r"cannot listen on 192.0.2.1:0 .*protocol \[headset\] bind_address"):
        HeadsetServer(port=0, bind_address="192.0.2.1").start()
