"""Tracker frame -> TRANSFORMs on the wire, at 60 Hz, RCM solve included (target: p99 <= 2 ms under load).

A replayed probe stream (the protocol's contour, the probe aimed at the RCM, on the simulated rig)
runs through the live loop; a plain-socket OpenIGTLink client on loopback, in a process of its own,
notes the arrival of each frame's last message (``ArState``), and the latency is arrival minus the
host time at which the tracker frame was received.  The same frames are then sent through pyigtl's
own ``OpenIGTLinkServer`` (the peer library) with the same solve and the same packed messages.  The
solve and the message building are timed on their own as well, and the CPU time the sending thread
spends per frame (solve + pack + send) next to its wall time: on a machine whose cores are shared,
the difference is time spent waiting for a core, not work.

The issue's target is under load: two CPU-bound processes (``while True: pass``, one per core of a
two-core PC), started and killed by the benchmark, while the stream runs at 60 Hz.  Those rows are
run under normal scheduling and with the stream's threads under ``SCHED_FIFO`` (where the OS allows
it; the threads of this process that the server and the pipeline start inherit it from the thread
that starts them), and count the frames lost: frames the source handed out that never arrived at the
client, arrived out of order, or arrived twice.  The client itself stays under normal scheduling (it
stands for the headset, a machine of its own).  pyigtl's server is run under the same load and
scheduling as the target row.

Run: ``python benchmarks/bench_ar.py`` (30 s per idle path, the target's loaded run 10 min, the other
loaded runs 2 min) or ``--quick`` (5 s idle, 60 s for the target's run, 20 s for the others).
"""

from __future__ import annotations

import contextlib
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from study.ar.feasibility import FeasibilityLimits, RcmEvaluator
from study.ar.messages import HeadsetFrames, build_messages, pack_frame, pack_messages, scene_transforms_mm
from study.ar.server import HeadsetServer
from study.ar.stage import ArStage
from study.devices.scheduling import fifo_scheduling
from study.protocol import load_protocol
from study.recording import Clock, Pipeline
from study.sim.rig import SimulatedRig, stylus_pose_from_tip
from study.sim.sources import ReplaySource, frames_from_motion

RATE_HZ = 60.0
TARGET_P99_MS = 2.0
#: one CPU-bound process per core of the issue's two-core PC
N_BUSY_PROCESSES = 2


def client_main(port: int) -> None:
    """The receiving end, in its own process (as a headset is): note when each frame's ``ArState`` arrived.

    Prints one ``frame arrival_s`` line per ``ArState`` received, in the order received
    (``time.monotonic()``, which Linux shares between processes), when the server closes the
    connection.
    """
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    print("connected", flush=True)
    arrivals: list[tuple[int, float]] = []
    buf = b""
    while True:
        try:
            chunk = sock.recv(1 << 16)
        except OSError:
            break
        if not chunk:
            break
        now = time.monotonic()
        buf += chunk
        while len(buf) >= 58:
            _, _, device, _, _, size, _ = struct.unpack(">H12s20sIIQQ", buf[:58])
            if len(buf) < 58 + size:
                break
            if device.rstrip(b"\0") == b"ArState":  # "... frame=<n> ...", in either header version
                text = buf[58 : 58 + size]
                start = text.index(b"frame=") + 6
                arrivals.append((int(text[start : text.index(b" ", start)]), now))
            buf = buf[58 + size :]
    sock.close()
    sys.stdout.write("".join(f"{k} {v!r}\n" for k, v in arrivals))


class ArrivalClock:
    """Starts :func:`client_main` in a child process and collects its arrivals."""

    def __init__(self, port: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--client", str(port)], stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != "connected":
            self.proc.kill()
            raise RuntimeError(f"benchmark client did not connect: {line!r}")

    def collect(self) -> list[tuple[int, float]]:
        """After the server closed: ``(frame, arrival_s)`` in the order received (the child exits on EOF)."""
        out, _ = self.proc.communicate(timeout=60)
        return [(int(k), float(v)) for k, v in (line.split() for line in out.splitlines())]


@dataclass
class Delivery:
    """What one path delivered to the client process.

    ``never`` counts the frames the source handed out that never arrived, ``out_of_order`` those
    that arrived after a later frame, ``duplicated`` the repeated arrivals; each is a lost frame.
    ``unsolved``, of ``never``: frames the stage did not solve because a newer one was already
    waiting (it was late by a frame period), rather than frames lost on the way.
    """

    sent_ms: np.ndarray
    at_client_ms: np.ndarray
    n_source: int
    never: int
    out_of_order: int
    duplicated: int
    unsolved: int
    #: thread CPU time of the stage from a batch's arrival to its frame handed to the sockets (ours only)
    cpu_ms: np.ndarray

    @property
    def lost(self) -> int:
        return self.never + self.out_of_order + self.duplicated

    def loss_text(self) -> str:
        return (
            f"{self.lost} of {self.n_source} (never arrived {self.never}, of them not solved {self.unsolved};"
            f" out of order {self.out_of_order}, twice {self.duplicated})"
        )


def _delivery(frames, received: dict[int, float], arrivals: list[tuple[int, float]], sent_ms, cpu_ms) -> Delivery:
    """Latency to the client (first arrival of each frame) and the frames lost, from the client's arrival list."""
    first: dict[int, float] = {}
    out_of_order = duplicated = 0
    newest = -1
    for k, t in arrivals:
        if k in first:
            duplicated += 1
            continue
        first[k] = t
        if k < newest:
            out_of_order += 1
        newest = max(newest, k)
    source = {fr[0].frame_number for fr in frames}
    at_client = np.array([first[k] - received[k] for k in received if k in first]) * 1000.0
    never = len(source - first.keys())
    unsolved = len(source - received.keys())
    sent, cpu = np.asarray(sent_ms, dtype=float), np.asarray(cpu_ms, dtype=float)
    return Delivery(sent, at_client, len(source), never, out_of_order, duplicated, unsolved, cpu)


@contextlib.contextmanager
def busy_machine(n: int) -> Iterator[None]:
    """``n`` CPU-bound processes (``while True: pass``) for the duration of the block; none if ``n`` is 0."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5 if procs else 0.0)  # let them reach their loops before the stream starts
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


@contextlib.contextmanager
def scheduling(fifo: bool) -> Iterator[bool]:
    """Threads started in the block run under ``SCHED_FIFO`` if ``fifo`` (and the OS allows it); yields whether."""
    got = fifo and fifo_scheduling(True)
    try:
        yield got
    finally:
        if got:
            fifo_scheduling(False)


def _stream(proto, rig, n_frames: int):
    rcm = proto.rcm.point_mm
    loop_pts = proto.contour.sample(300)
    idx = np.arange(n_frames) % len(loop_pts)
    tips = loop_pts[idx]
    dirs = (rcm - tips) / np.linalg.norm(rcm - tips, axis=1, keepdims=True)
    return frames_from_motion(tips, dirs, lambda p, d: stylus_pose_from_tip(p, d, rig))


def _evaluator(proto, rig):
    return RcmEvaluator(FeasibilityLimits.from_protocol(proto), rig.tracker2base, rig.tip_in_stylus_mm)


class TimedStage(ArStage):
    """The AR stage, noting per frame the thread CPU time from the batch's arrival to the frame handed to the sockets.

    Next to the wall time of the same span it tells work from waiting for a core.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.cpu_ms: list[float] = []
        self._cpu0 = 0.0
        send = self.publish
        assert send is not None

        def publish(data: bytes) -> None:
            send(data)
            self.cpu_ms.append((time.thread_time() - self._cpu0) * 1000.0)

        self.publish = publish

    def rows(self, batch):
        self._cpu0 = time.thread_time()
        return super().rows(batch)


def _wait_for_clients(server, n: int) -> None:
    while server.n_clients < n:
        time.sleep(0.001)


def run_ours(proto, rig, frames, headset, *, fifo: bool = False) -> Delivery:
    """The live loop (pipeline + ``ArStage`` + ``HeadsetServer``), its threads under ``SCHED_FIFO`` if ``fifo``."""
    received: dict[int, float] = {}
    server = HeadsetServer(port=0)
    with scheduling(fifo):
        server.start()
    try:
        clock = ArrivalClock(server.port)  # started outside the block: the client keeps normal scheduling
        _wait_for_clients(server, 1)
        stage = TimedStage(
            _evaluator(proto, rig),
            headset,
            server.publish,
            keep_latency=True,
            on_frame=lambda f: received.__setitem__(f.frame_number, f.host_time_s),
        )
        loop = Pipeline(ReplaySource(frames, RATE_HZ), stage, clock=Clock.WALL)
        with scheduling(fifo):
            loop.start()
        loop.wait(len(frames) / RATE_HZ + 10.0)
        loop.stop()
        time.sleep(0.1)
    finally:
        server.stop()
    return _delivery(frames, received, clock.collect(), np.array(stage.stats.latency_s) * 1000.0, stage.cpu_ms)


def run_pyigtl(proto, rig, frames, headset, *, fifo: bool = False) -> Delivery:
    """The peer: the same solve and messages through ``pyigtl.OpenIGTLinkServer``."""
    import pyigtl

    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with scheduling(fifo):
        server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    clock = ArrivalClock(port)
    while not server.is_connected():
        time.sleep(0.001)
    ev = _evaluator(proto, rig)
    received: dict[int, float] = {}
    source = ReplaySource(frames, RATE_HZ)
    source.connect()
    with scheduling(fifo):  # this thread solves and queues the messages: it runs under the policy too
        try:
            for _ in range(len(frames)):
                probe_frame = source.read()[0]
                f = ev.evaluate(
                    probe_frame.pose_mm, frame_number=probe_frame.frame_number, host_time_s=probe_frame.host_time_s
                )
                for m in build_messages(f, scene_transforms_mm(f, ev.robot, headset)):
                    server.send_message(m, wait=False)
                received[f.frame_number] = f.host_time_s
            time.sleep(0.2)
        finally:
            server.stop()
    return _delivery(frames, received, clock.collect(), [], [])


def time_cpu(proto, rig, frames, headset, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Solve + pack + send to a connected client process, paced at 60 Hz: (wall ms, thread CPU ms) per frame.

    The CPU time of the sending thread is what the machine has to provide per frame; wall time
    above it is time the thread waited for a core (a loaded machine) rather than work.
    """
    ev = _evaluator(proto, rig)
    wall, cpu = [], []
    with HeadsetServer(port=0) as server:
        clock = ArrivalClock(server.port)
        _wait_for_clients(server, 1)
        next_t = time.monotonic()
        for fr in frames[:n]:
            next_t += 1.0 / RATE_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))
            t0, c0 = time.perf_counter(), time.thread_time()
            f = ev.evaluate(fr[0].pose_mm, frame_number=fr[0].frame_number)
            server.publish(pack_frame(f, scene_transforms_mm(f, ev.robot, headset)))
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    clock.collect()
    return np.array(wall) * 1000.0, np.array(cpu) * 1000.0


def time_publish_with_a_stalled_client(proto, rig, frames, headset, n: int) -> np.ndarray:
    """``publish`` wall time (ms) while one client never reads and another reads: it must not wait for either."""
    ev = _evaluator(proto, rig)
    blocks = []
    for fr in frames[:n]:
        f = ev.evaluate(fr[0].pose_mm, frame_number=fr[0].frame_number)
        blocks.append(pack_frame(f, scene_transforms_mm(f, ev.robot, headset)))
    out = []
    with HeadsetServer(port=0, stall_timeout_s=3600.0) as server:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", server.port))
        clock = ArrivalClock(server.port)
        _wait_for_clients(server, 2)
        next_t = time.monotonic()
        for block in blocks:
            next_t += 1.0 / RATE_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))
            t0 = time.perf_counter()
            server.publish(block)
            out.append(time.perf_counter() - t0)
        stalled.close()
    clock.collect()
    return np.array(out) * 1000.0


def time_parts(proto, rig, frames, headset, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thread CPU time (ms) per frame of the solve, of the scene + :func:`pack_frame`, and of the same
    messages as pyigtl objects packed by pyigtl (``build_messages`` + ``pack_messages``), interleaved."""
    ev = _evaluator(proto, rig)
    solve, ours, peer = [], [], []
    for fr in frames[:n]:
        t0 = time.thread_time_ns()
        f = ev.evaluate(fr[0].pose_mm, frame_number=fr[0].frame_number)
        t1 = time.thread_time_ns()
        pack_frame(f, scene_transforms_mm(f, ev.robot, headset), timestamp=1.0)
        t2 = time.thread_time_ns()
        pack_messages(build_messages(f, scene_transforms_mm(f, ev.robot, headset), timestamp=1.0))
        t3 = time.thread_time_ns()
        solve.append(t1 - t0)
        ours.append(t2 - t1)
        peer.append(t3 - t2)
    return np.array(solve) / 1e6, np.array(ours) / 1e6, np.array(peer) / 1e6


def _row(name: str, ms: np.ndarray, n: int, target: str = "") -> str:
    if len(ms) == 0:
        return f"{name:<56} {n:>7} {'-':>8} {'-':>8} {'-':>8}  {target}"
    p50, p99, mx = np.percentile(ms, 50), np.percentile(ms, 99), np.max(ms)
    return f"{name:<56} {len(ms):>7} {p50:8.3f} {p99:8.3f} {mx:8.3f}  {target}"


def _fifo_allowed() -> bool:
    return fifo_scheduling(True) and fifo_scheduling(False)


def _p99(ms: np.ndarray) -> float:
    return float(np.percentile(ms, 99)) if len(ms) else float("nan")


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main(quick: bool = False) -> None:
    proto = load_protocol()
    rig = SimulatedRig.default()
    headset = HeadsetFrames(rig.tracker2base, rig.tracker2headset, proto.rcm.point_mm)
    idle_s, target_s, busy_s = (5.0, 60.0, 20.0) if quick else (30.0, 600.0, 120.0)
    frames = _stream(proto, rig, int(idle_s * RATE_HZ))
    solve, build, build_peer = time_parts(proto, rig, frames, headset, min(len(frames), 600))
    wall, cpu = time_cpu(proto, rig, frames, headset, min(len(frames), 600))
    stalled = time_publish_with_a_stalled_client(proto, rig, frames, headset, min(len(frames), 600))
    ours = run_ours(proto, rig, frames, headset)
    peer = run_pyigtl(proto, rig, frames, headset)
    fifo = _fifo_allowed()
    busy_frames = _stream(proto, rig, int(busy_s * RATE_HZ))
    target_frames = _stream(proto, rig, int(target_s * RATE_HZ))
    with busy_machine(N_BUSY_PROCESSES):
        busy_normal = run_ours(proto, rig, busy_frames, headset)
        busy_target = run_ours(proto, rig, target_frames, headset, fifo=fifo)
        busy_peer = run_pyigtl(proto, rig, busy_frames, headset, fifo=fifo)
    policy = "SCHED_FIFO" if fifo else "normal scheduling (SCHED_FIFO not allowed here)"
    hogs = f"{N_BUSY_PROCESSES} CPU hogs"

    target = f"p99 <= {TARGET_P99_MS} ms"
    wire, at_client = "frame -> on the wire: study.ar", "frame -> at the client process: study.ar"
    wire_cpu = "  of which CPU time of the stage thread (solve .. send)"
    at_peer = "frame -> at the client process: pyigtl server"
    print(f"AR stream latency at {RATE_HZ:.0f} Hz over loopback, ms")
    print(f"{'path':<56} {'frames':>7} {'p50':>8} {'p99':>8} {'max':>8}  target")
    print(f"-- idle machine (no load of ours), {idle_s:.0f} s per path")
    print(_row("RCM solve (warm-started), CPU time", solve, len(solve)))
    print(_row("scene + pack_frame 12 TRANSFORM + 1 STRING (v1), CPU", build, len(build)))
    print(_row("the same as pyigtl messages packed by pyigtl, CPU", build_peer, len(build_peer), "peer library"))
    print(_row("solve + pack + send, wall time", wall, len(wall)))
    print(_row("solve + pack + send, CPU time of the thread", cpu, len(cpu), "the work per frame"))
    print(_row("publish while another client stalls", stalled, len(stalled), "never waits for it"))
    print(_row(wire, ours.sent_ms, ours.n_source, f"{target}: {_verdict(_p99(ours.sent_ms) <= TARGET_P99_MS)}"))
    print(_row(wire_cpu, ours.cpu_ms, ours.n_source, "the work in it"))
    print(_row(at_client, ours.at_client_ms, ours.n_source, "incl. receiver wake-up"))
    print(_row(at_peer, peer.at_client_ms, peer.n_source, "peer library"))
    print(f"frames lost: study.ar {ours.loss_text()}; pyigtl {peer.loss_text()}")

    print(f"-- {hogs}, normal scheduling, {busy_s:.0f} s")
    ok = _p99(busy_normal.sent_ms) <= TARGET_P99_MS
    print(_row(wire, busy_normal.sent_ms, busy_normal.n_source, f"{target}: {_verdict(ok)}"))
    print(_row(wire_cpu, busy_normal.cpu_ms, busy_normal.n_source, "the work in it"))
    print(_row(at_client, busy_normal.at_client_ms, busy_normal.n_source))
    print(f"frames lost: study.ar {busy_normal.loss_text()}")

    print(f"-- {hogs}, the stream's threads under {policy}: the target's run, {target_s:.0f} s (pyigtl {busy_s:.0f} s)")
    ok = _p99(busy_target.sent_ms) <= TARGET_P99_MS
    peer_p99 = _p99(busy_peer.at_client_ms)
    verdict = f"{target}: {_verdict(ok)} (pyigtl at its client: p99 {peer_p99:.3f})"
    print(_row(wire, busy_target.sent_ms, busy_target.n_source, verdict))
    print(_row(wire_cpu, busy_target.cpu_ms, busy_target.n_source, "the work in it"))
    print(_row(at_client, busy_target.at_client_ms, busy_target.n_source, "client under normal scheduling"))
    print(_row(at_peer, busy_peer.at_client_ms, busy_peer.n_source, "peer library"))
    lost = f"target 0: {_verdict(busy_target.lost == 0)}"
    print(f"frames lost: study.ar {busy_target.loss_text()}, {lost}; pyigtl {busy_peer.loss_text()}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--client":
        client_main(int(sys.argv[2]))
    else:
        main(quick="--quick" in sys.argv)
