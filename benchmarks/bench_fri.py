"""FRI 1.x on loopback: does the remote answer every cycle in time while it records?

Targets (issue 7): at a 1 ms cycle the remote answers >= 99.5 % of the cycles in time while
recording a kinesthetic demonstration, over 60 s; the same at 2 ms with the AR stream (OpenIGTLink
to the headset, 60 Hz) running during the recording.  The AR stream runs as its own process (as
``study ar-stream`` does) and, for comparison, as threads inside the recording process, where it
shares the GIL with the FRI loop.  Each run is shown with normal scheduling and with both FRI loops
under ``SCHED_FIFO``.  The figures are the virtual KRC's own (``study.sim.krc.stats``): a cycle is
answered in time if the command echoing its measurement arrived before the next measurement left;
latency is measurement sent -> command received (the kernel's receive time stamp); jitter is the
max - min latency over the KRC's 100-cycle window (median and worst window reported).  Misses are
attributed: "miss" counts the cycles the remote (or the link) left unanswered, "late" the answers that
arrived after their cycle, "KRC ovr" the send slots the virtual KRC missed itself (its own process was
late: no measurement went out, the sequence counter moved on) and "KRC late" its worst lateness.  The
KRC's own overruns never lower the quality; a run with many of them says the machine, not the remote,
was the problem.

There is no other FRI 1.x implementation in Python to race, so the peer comparison is for the codec:
our ``struct`` pack/unpack against numpy structured dtypes laid out from the same offset table.
An ablation runs the same 1 ms recording with ``DemoWriter`` called inline in the FRI loop instead
of on the recorder's background thread (which exists so that an fsync on a slow disk cannot delay
an answer).  A run whose KRC drops out of command mode ends the recording early (flagged), which
the table says.

Issue 21 (item 2) adds, in the same run: the codec per packet, the ``struct`` codec it replaced (kept
as the tests' reference, ``tests/fri/fri_struct_reference.py``) beside the numpy one; the remote's CPU
per cycle, measured inside its loop with ``time.thread_time_ns`` (``FriRemote.cpu``: "answer" from the
socket being readable to the answer sent, "loop" up to the next wait, so with the frames handed to
the writer) against 30 us median / 100 us p99; and the 1 ms recording with two CPU-bound processes
(``python3 -c 'while True: pass'``, started and killed here) on the machine's cores, with normal
scheduling and under ``SCHED_FIFO``, against >= 99.9 % of cycles answered in time.  Those busy runs
record twice each: answered by the native cycle (``study.devices.fri.native``, the default where it is
built; its own thread's CPU clock, the same clock as ``time.thread_time_ns``) and by the Python remote
it replaced while recording (``STUDY_FRI_NATIVE=0``), the peer in the same run.  The other runs use the
default.

Run: ``python benchmarks/bench_fri.py`` (60 s per run) or ``main(quick=True)`` (10 s per run);
``--busy-only`` runs the codec and the four busy-machine rows alone.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from study.devices.fri import codec, native
from study.devices.fri.remote import FriRemote
from study.recording import Scheduling
from study.recording.robot import record_robot_demo
from study.sim.krc import KrcProcess
from study.sim.participant import ParticipantTraits

TARGET_ANSWER_RATE = 0.995
TARGET_ANSWER_RATE_BUSY = 0.999  # issue 21: with two CPU-bound processes on the cores
TARGET_CPU_MEDIAN_US = 30.0
TARGET_CPU_P99_US = 100.0
N_BUSY = 2
REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "fri" / "fri_struct_reference.py"


def _struct_codec():
    """The struct codec the numpy one replaced (the tests' reference), loaded from its file."""
    spec = importlib.util.spec_from_file_location("fri_struct_reference", REFERENCE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _numpy_msr_dtype() -> np.dtype:
    names = [
        "head",
        "realData",
        "intData",
        "boolFill",
        "timestamp",
        "stateQuality",
        "times",
        "stat",
        "missCounter",
        "robot",
        "temperature",
        "data",
    ]
    formats = [
        ("<u2", 4),
        ("<f4", 16),
        ("<i4", 16),
        ("<u2", 2),
        "<f4",
        ("<u2", 2),
        ("<f4", 3),
        ("<f4", 4),
        "<u4",
        ("<u2", 4),
        ("<f4", 7),
        ("<f4", 175),
    ]
    offsets = [0, 8, 72, 136, 140, 144, 148, 160, 176, 180, 188, 216]
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 916})


def _per_packet_us(fn, n: int) -> float:
    for _ in range(min(n, 200)):
        fn()
    t = time.thread_time_ns()
    for _ in range(n):
        fn()
    return (time.thread_time_ns() - t) / n / 1e3


def bench_codec(n: int) -> list[tuple[str, float, float | None]]:
    """(operation, us per packet, the struct codec's us for the same operation or None)."""
    from study.devices.fri.remote import FriIntent

    ref = _struct_codec()
    m = codec.MsrData(
        msr_jnt_pos=np.linspace(-1, 1, 7), state=codec.FriState.CMD, quality=codec.FriQuality.PERFECT, control=3
    )
    data = codec.pack_msr(m)
    c = codec.CmdData(jnt_pos=np.linspace(-1, 1, 7))
    dt = _numpy_msr_dtype()
    rx = bytearray(data)
    remote = FriRemote(0)
    remote.intent = FriIntent.GRAVITY_COMPENSATION
    decoded = codec.unpack_msr(data)

    def decode_new():  # as the remote does: from its receive buffer, then the joints read
        codec.unpack_msr(memoryview(rx)).msr_jnt_pos

    def decode_old():
        ref.unpack_msr(bytes(rx)).msr_jnt_pos

    def view_joints():
        r = np.frombuffer(data, dtype=dt)[0]
        r["data"][:7].astype(float)

    buf = np.zeros(1, dtype=dt)

    def fill_joints():
        buf["data"][0, :7] = m.msr_jnt_pos
        buf.tobytes()

    out = bytearray(codec.CMD_SIZE)
    old_decode, old_pack_cmd = _per_packet_us(decode_old, n), _per_packet_us(lambda: ref.pack_cmd(c), n)
    old_unpack_cmd = _per_packet_us(lambda: ref.unpack_cmd(ref.pack_cmd(c)), n) - old_pack_cmd
    cmd_bytes = codec.pack_cmd(c)
    return [
        ("struct: unpack tFriMsrData (to MsrData)", _per_packet_us(lambda: ref.unpack_msr(data), n), None),
        ("struct: pack tFriCmdData", old_pack_cmd, None),
        ("numpy dtype: view tFriMsrData + joints", _per_packet_us(view_joints, n), None),
        ("numpy dtype: fill joints + tobytes", _per_packet_us(fill_joints, n), None),
        ("codec: unpack_msr + joints read (remote)", _per_packet_us(decode_new, n), old_decode),
        ("codec: unpack_msr", _per_packet_us(lambda: codec.unpack_msr(data), n), None),
        ("codec: pack_cmd", _per_packet_us(lambda: codec.pack_cmd(c), n), old_pack_cmd),
        ("codec: pack_cmd_into a buffer", _per_packet_us(lambda: codec.pack_cmd_into(c, out), n), old_pack_cmd),
        ("codec: unpack_cmd (virtual KRC)", _per_packet_us(lambda: codec.unpack_cmd(cmd_bytes), n), old_unpack_cmd),
        (
            "codec: pack_msr (virtual KRC)",
            _per_packet_us(lambda: codec.pack_msr(m), n),
            _per_packet_us(lambda: ref.pack_msr(m), n),
        ),
        ("remote: state + answer in place", _per_packet_us(lambda: remote._encode_answer(decoded), n), None),
    ]


def bench_cycle(n: int) -> dict[str, float]:
    """The remote's cycle in a warm loop, one thread, no recording: medians of thread CPU in microseconds.

    A socket in this thread plays the KRC (its send and receive are outside the figures): ``answer`` is
    the remote's own ring (socket readable -> answer sent), ``frames`` the source's frames and the queue
    put that hand the measurement to the stage thread in a recording.
    """
    import queue
    import socket

    from study.devices.fri.remote import FriIntent
    from study.devices.fri.source import FriSource

    m = codec.MsrData(
        msr_jnt_pos=np.linspace(-1, 1, 7), state=codec.FriState.CMD, quality=codec.FriQuality.PERFECT, control=3
    )
    packets = []
    for k in range(n + 200):
        m.send_seq, m.timestamp_s = (k + 1) & 0xFFFF, k * 0.001
        packets.append(codec.pack_msr(m))
    handed: queue.SimpleQueue = queue.SimpleQueue()
    frames_ns = np.zeros(n + 200, dtype=np.int64)
    with FriRemote(0) as remote, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as krc:
        remote.intent = FriIntent.GRAVITY_COMPENSATION
        source = FriSource(remote=remote)
        dest = ("127.0.0.1", remote.port)
        for k, packet in enumerate(packets):
            krc.sendto(packet, dest)
            got = remote.exchange(1.0)
            t = time.thread_time_ns()
            handed.put(source._frames(got))
            frames_ns[k] = time.thread_time_ns() - t
            krc.recv(2048)
            if k == 199:
                remote.cpu.clear()
        answer = remote.cpu.last_answer_ns()
    return {"answer_us": float(np.median(answer)) / 1e3, "frames_us": float(np.median(frames_ns[200:])) / 1e3}


class _Busy:
    """``n`` CPU-bound processes (``python3 -c 'while True: pass'``), started here and killed on exit."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> _Busy:
        for _ in range(self.n):
            self.procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


class _ArStream:
    """The AR stream of the live loop: OpenIGTLink TRANSFORM + STRING frames at 60 Hz to a connected client."""

    def __init__(self) -> None:
        import socket

        import pyigtl

        from study.ar.server import HeadsetServer

        self._pyigtl = pyigtl
        self.server = HeadsetServer(0).start()
        self.client = socket.create_connection(("127.0.0.1", self.server.port))
        self._stop = threading.Event()
        self.n_frames = 0
        self.n_bytes = 0
        self._threads = [
            threading.Thread(target=self._publish, daemon=True),
            threading.Thread(target=self._drain, daemon=True),
        ]
        for th in self._threads:
            th.start()

    def _publish(self) -> None:
        period = 1.0 / 60.0
        next_t = time.monotonic()
        rng = np.random.default_rng(0)
        while not self._stop.is_set():
            msgs = []
            for name in ("Probe", "RobotBase", "RCM", "Link1", "Link2", "Link3", "Link4", "Link5", "Link6", "Link7"):
                T = np.eye(4)
                T[:3, 3] = rng.normal(size=3)
                msgs.append(self._pyigtl.TransformMessage(T, device_name=name))
            msgs.append(self._pyigtl.StringMessage("feasible=1 e_rcm_mm=0.4", device_name="ArState"))
            self.server.publish(b"".join(m.pack() for m in msgs))
            self.n_frames += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _drain(self) -> None:
        self.client.settimeout(0.2)
        while not self._stop.is_set():
            try:
                chunk = self.client.recv(1 << 16)
            except OSError:
                continue
            if not chunk:
                break
            self.n_bytes += len(chunk)

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self.client.close()
        self.server.stop()


class _ArStreamProcess:
    """The AR stream as its own process (as ``study ar-stream`` runs): same frames, no GIL shared with FRI."""

    def __init__(self) -> None:
        import subprocess

        self.proc = subprocess.Popen([sys.executable, __file__, "--ar-stream-child"], stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("streaming"):
            raise RuntimeError(f"the AR stream process did not start: {line!r}")
        self.n_frames = 0

    def stop(self) -> None:
        self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=5)
            self.n_frames = int(out.split()[-1]) if out.strip() else 0
        except Exception:  # noqa: BLE001 - a benchmark helper; kill whatever is left
            self.proc.kill()
            self.proc.wait()


def _ar_stream_child() -> None:
    import signal

    ar = _ArStream()
    print("streaming", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait(600)
    ar.stop()
    print(ar.n_frames, flush=True)


def _inline_writer_record(out: Path, remote: FriRemote, seconds: float, fifo: bool) -> None:
    """The ablation: the same recording with DemoWriter in the FRI loop (no background thread)."""
    from study.data import DemoWriter
    from study.devices.fri.codec import FriState
    from study.devices.fri.remote import FriIntent
    from study.devices.fri.source import FriSource
    from study.devices.scheduling import fifo_scheduling
    from study.recording.robot import ROBOT_DEMO_COLUMNS, RobotRows

    maker, frames = RobotRows(300.0), FriSource(remote=remote)
    if fifo:
        fifo_scheduling(True)
    remote.wait_first(60.0)  # a bound for a slow KRC start on a loaded machine
    remote.intent = FriIntent.GRAVITY_COMPENSATION
    remote.pump_until(lambda m: m.state == FriState.CMD, 30.0)
    with DemoWriter(out, ROBOT_DEMO_COLUMNS, {"modality": "M1"}) as w:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for m in remote.exchange(0.5):
                f = frames.frame_of(m)
                w.write_row((f.device_time_s, *maker.rows([f])[0].values))
    remote.intent = FriIntent.CLOSE
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end and remote.exchange(0.1):
        pass
    if fifo:
        fifo_scheduling(False)


def run_link(
    cycle_ms: float,
    seconds: float,
    *,
    ar_stream: str = "",
    inline_writer: bool = False,
    fifo: bool = False,
    busy: int = 0,
    remote_kind: str = "native",
    krc_fifo: bool | None = None,
) -> dict:
    """One recording against a virtual KRC process; ``remote_kind`` "native" (the compiled cycle answers,
    where built) or "python" (the Python remote answers: ``STUDY_FRI_NATIVE=0``); ``fifo`` puts the
    recording under ``SCHED_FIFO``, ``krc_fifo`` (default: as ``fifo``) the virtual KRC's loop."""
    if remote_kind == "native" and not native.available():
        raise RuntimeError("the native FRI cycle is not built (pip install -e . with a C compiler)")
    before = os.environ.get("STUDY_FRI_NATIVE")
    os.environ["STUDY_FRI_NATIVE"] = "1" if remote_kind == "native" else "0"
    try:
        return _run_link(
            cycle_ms,
            seconds,
            ar_stream=ar_stream,
            inline_writer=inline_writer,
            fifo=fifo,
            busy=busy,
            krc_fifo=fifo if krc_fifo is None else krc_fifo,
        )
    finally:
        if before is None:
            del os.environ["STUDY_FRI_NATIVE"]
        else:
            os.environ["STUDY_FRI_NATIVE"] = before


def _run_link(
    cycle_ms: float, seconds: float, *, ar_stream: str, inline_writer: bool, fifo: bool, busy: int, krc_fifo: bool
) -> dict:
    with tempfile.TemporaryDirectory() as tmp, FriRemote(0) as remote, _Busy(busy):
        ar = {"process": _ArStreamProcess, "thread": _ArStream, "": lambda: None}[ar_stream]()
        try:
            with KrcProcess(
                remote.port,
                cycle_ms=cycle_ms,
                traits=ParticipantTraits(),
                seed=0,
                max_seconds=seconds + 30,
                fifo=krc_fifo,
            ) as krc:
                out = Path(tmp) / "demo-1.tsv"
                if inline_writer:
                    _inline_writer_record(out, remote, seconds, fifo)
                    rows = None
                    report_reason = "n/a (ablation)"
                else:
                    summary = record_robot_demo(
                        out,
                        seconds=seconds,
                        remote=remote,
                        close_krc=True,
                        synthetic=True,
                        scheduling=Scheduling.FIFO if fifo else Scheduling.NORMAL,
                        # a loaded machine slows the KRC process's start: a bound, not a measurement
                        connect_timeout_s=60.0,
                        handshake_timeout_s=30.0,
                    )
                    rows = summary.n_rows
                    report_reason = summary.stop_reason
                report = krc.wait(10.0)
        finally:
            if ar is not None:
                ar.stop()
    # the answer rate while recording: the cycles in CMD (the handshake's first window is excluded)
    report["rows"] = rows
    report["stop_reason"] = report_reason
    report["ar_frames"] = ar.n_frames if ar is not None else 0
    report["remote_cpu"] = remote.cpu.summary()
    return report


def bench_lockstep() -> dict[str, float]:
    """One simulated kinesthetic demonstration on the virtual KRC's lock-step clock (5 ms cycle)."""
    from study.data import read_demo
    from study.sim.krc.process import simulated_robot_demo

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo-1.tsv"
        start = time.perf_counter()
        _, report = simulated_robot_demo(
            out, ParticipantTraits(), seed=4, cycle_ms=5.0, contour_fraction=0.25, fifo=False, lockstep=True
        )
        wall_s = time.perf_counter() - start
        t_s = read_demo(out).t_s
    return {"demo_s": float(t_s[-1] - t_s[0]), "wall_s": wall_s, "answer_rate": float(report["answer_rate"])}


def _load() -> str:
    la = os.getloadavg()
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores"


def _print_codec(quick: bool) -> None:
    print("FRI 1.x codec (per packet, microseconds of thread CPU; the struct codec measured in the same run)")
    print(f"{'operation':<44} {'us':>8} {'struct us':>10} {'ratio':>7}")
    for name, us, old in bench_codec(2000 if quick else 20000):
        extra = f"{old:10.2f} {us / old:6.2f}x" if old else ""
        print(f"{name:<44} {us:8.2f} {extra}")
    warm = bench_cycle(2000 if quick else 20000)
    print(f"{'remote: one cycle, warm loop (answer ring)':<44} {warm['answer_us']:8.2f}")
    print(f"{'source: frames + queue put, warm loop':<44} {warm['frames_us']:8.2f}")
    print()


def _print_link_head() -> None:
    print(
        f"{'run':<49} {'run s':>6} {'cycles':>7} {'answered':>9} {'miss':>6} {'late':>5} {'KRC ovr':>8} "
        f"{'KRC late':>9} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'jit med':>8} {'jit max':>8} "
        f"{'minQ CMD':>9} {'target':>7}"
    )


def _recorded_to_the_end(r: dict) -> bool:
    """True unless the recording ended early (a fault: ``device degraded: ...``, ``device lost: ...``)."""
    return r["stop_reason"].startswith("stopped") or r["stop_reason"] == "n/a (ablation)"


def _print_link_row(name: str, kw: dict, r: dict, target: float) -> None:
    ok = r["answer_rate"] >= target
    print(
        f"{name:<49} {(r['n_cycles'] + r['krc_overruns']) * kw['cycle_ms'] / 1000:6.1f} {r['n_cycles']:7d} "
        f"{100 * r['answer_rate']:8.3f}% {r['miss_counter']:6d} {r['n_cmd_late']:5d} {r['krc_overruns']:8d} "
        f"{r['krc_late_max_ms']:7.2f}ms {r['latency_ms_p50']:7.3f} "
        f"{r['latency_ms_p99']:7.3f} {r['latency_ms_max']:7.2f} "
        f"{r.get('jitter_ms_window_median', float('nan')):8.3f} {r.get('jitter_ms_window_max', float('nan')):8.3f} "
        f"{str(r['min_quality_in_cmd']):>9} {'met' if ok else 'MISSED':>7}"
    )
    if not _recorded_to_the_end(r):
        print(f"    recording ended early: {r['stop_reason']}")
    sys.stdout.flush()


def _busy_rows(seconds: float) -> None:
    # the virtual KRC stands for a controller of its own (a KRC's real-time OS): its loop runs under SCHED_FIFO in
    # every busy run, so that "SCHED_FIFO" or not is the remote's scheduling alone
    busy = dict(cycle_ms=1.0, busy=N_BUSY, krc_fifo=True)
    runs = [
        (f"1 ms, {N_BUSY} busy, native cycle", busy),
        (f"1 ms, {N_BUSY} busy, native cycle, SCHED_FIFO", dict(busy, fifo=True)),
        (f"1 ms, {N_BUSY} busy, Python remote", dict(busy, remote_kind="python")),
        (f"1 ms, {N_BUSY} busy, Python remote, SCHED_FIFO", dict(busy, fifo=True, remote_kind="python")),
    ]
    print(f"Issue 21: 1 ms cycles with {N_BUSY} CPU-bound processes on the cores ({seconds:g} s per run; {_load()})")
    _print_link_head()
    results = []
    for name, kw in runs:
        try:
            r = run_link(seconds=seconds, **kw)
        except Exception as exc:  # noqa: BLE001 - one failed run must not hide the others
            print(f"{name:<49} failed: {type(exc).__name__}: {exc}")
            continue
        results.append((name, r))
        _print_link_row(name, kw, r, TARGET_ANSWER_RATE_BUSY)
    print(f"target: >= {100 * TARGET_ANSWER_RATE_BUSY:.1f} % of the 1 ms cycles answered in time")
    print()
    print("The remote's CPU per cycle inside its loop (time.thread_time_ns; FriRemote.cpu), same runs")
    print(
        f"{'run':<49} {'cycles':>7} {'answer p50':>11} {'answer p99':>11} {'loop p50':>9} {'loop p99':>9} "
        f"{'loop max':>9} {'target p50/p99':>15} {'met':>5}"
    )
    for name, r in results:
        c = r["remote_cpu"]
        ok = c["loop_us_median"] <= TARGET_CPU_MEDIAN_US and c["loop_us_p99"] <= TARGET_CPU_P99_US
        print(
            f"{name:<49} {c['n_answer']:7d} {c['answer_us_median']:9.1f}us {c['answer_us_p99']:9.1f}us "
            f"{c['loop_us_median']:7.1f}us {c['loop_us_p99']:7.1f}us {c['loop_us_max']:7.0f}us "
            f"{TARGET_CPU_MEDIAN_US:6.0f}/{TARGET_CPU_P99_US:.0f} us {'met' if ok else 'MISSED':>6}"
        )
    print(
        "answer: socket readable -> answer sent (receive, check, state, encode, send); loop: up to the next wait.\n"
        "Native cycle: its thread's clock; the loop ends with the measurements published to the ring the recording\n"
        "drains (the hand-off to the writer).  Python remote (the peer, same run): the loop also makes the frames\n"
        "and puts them in the writer's queue.  The target is for the loop."
    )
    _print_targets(results)
    print(f"({_load()} at the end)")


def _print_targets(results: list[tuple[str, dict]]) -> None:
    """Each target of issue 21 item 2 beside its figure from the busy runs (which run: its name)."""
    print()
    print("Targets (issue 21, item 2), 1 ms cycles with the busy processes on the cores")
    print(f"{'target':<30} {'run':<49} {'measured':>10} {'goal':>9} {'met':>6}")
    for name, r in results:
        c = r["remote_cpu"]
        rows = (
            (
                "CPU per cycle (loop), median",
                f"{c['loop_us_median']:.1f} us",
                c["loop_us_median"],
                TARGET_CPU_MEDIAN_US,
            ),
            ("CPU per cycle (loop), p99", f"{c['loop_us_p99']:.1f} us", c["loop_us_p99"], TARGET_CPU_P99_US),
        )
        for target, shown, value, goal in rows:
            print(f"{target:<30} {name:<49} {shown:>10} {f'<= {goal:g}':>9} {'met' if value <= goal else 'MISSED':>6}")
        rate = 100 * r["answer_rate"]
        ok = r["answer_rate"] >= TARGET_ANSWER_RATE_BUSY and _recorded_to_the_end(r)
        goal_pct = f">= {100 * TARGET_ANSWER_RATE_BUSY:g}%"
        print(f"{'cycles answered in time':<30} {name:<49} {rate:9.3f}% {goal_pct:>9} {'met' if ok else 'MISSED':>6}")
    print(
        "(an answer rate counts as met only for a run that recorded to its end; the SCHED_FIFO run's figure is the\n"
        "one that needs SCHED_FIFO: the normal-scheduling run is the same recording without it)"
    )
    sys.stdout.flush()


def main(quick: bool = False, busy_only: bool = False) -> None:
    seconds = 10.0 if quick else 60.0
    print(f"({_load()} at the start)")
    _print_codec(quick)
    if busy_only:
        _busy_rows(seconds)
        return
    runs = [
        ("1 ms, recording", dict(cycle_ms=1.0)),
        ("1 ms, recording, SCHED_FIFO", dict(cycle_ms=1.0, fifo=True)),
        ("2 ms, recording + AR stream process", dict(cycle_ms=2.0, ar_stream="process")),
        ("2 ms, recording + AR stream process, SCHED_FIFO", dict(cycle_ms=2.0, ar_stream="process", fifo=True)),
        ("2 ms, AR stream threads in-process, SCHED_FIFO", dict(cycle_ms=2.0, ar_stream="thread", fifo=True)),
        ("1 ms, DemoWriter inline (ablation), SCHED_FIFO", dict(cycle_ms=1.0, inline_writer=True, fifo=True)),
    ]
    print(f"FRI link on loopback, {seconds:g} s per run, figures from the virtual KRC's statistics")
    _print_link_head()
    for name, kw in runs:
        try:
            _print_link_row(name, kw, run_link(seconds=seconds, **kw), TARGET_ANSWER_RATE)
        except Exception as exc:  # noqa: BLE001 - one failed run must not hide the others
            print(f"{name:<49} failed: {type(exc).__name__}: {exc}")
    print(
        f"\ntarget: >= {100 * TARGET_ANSWER_RATE:.1f} % of cycles "
        "answered in time (loopback, this machine's load included)"
    )
    print("miss: cycles the remote left unanswered; late: answers after their cycle; KRC ovr: send slots the")
    print("virtual KRC missed itself (never counted against the remote); KRC late: its worst send lateness")
    print()
    _busy_rows(seconds)
    lockstep = bench_lockstep()
    print(
        f"\nlock-step clock (the simulated study's M1): {lockstep['demo_s']:.1f} s of KRC time in "
        f"{lockstep['wall_s']:.2f} s wall, {lockstep['demo_s'] / lockstep['wall_s']:.1f}x real time, "
        f"answer rate {lockstep['answer_rate']:.4f}"
    )


if __name__ == "__main__":
    if "--ar-stream-child" in sys.argv:
        _ar_stream_child()
    else:
        main(quick="--quick" in sys.argv, busy_only="--busy-only" in sys.argv)
