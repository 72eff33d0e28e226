"""The native FRI cycle against the Python remote it replaces while recording: the same answers, byte for
byte, the same counts and the same measurements handed over, datagram for datagram.

Each scenario is a seeded stream of datagrams with everything the remote must handle: MON -> CMD and
back, every quality, sequence numbers that wrap, repeat, go back and jump, joints and KRL values that are
NaN (signalling ones too), infinite, huge or subnormal, datagrams of the wrong size, id or ``packetSize``,
values no KRC sends, and a second sender.  One datagram is sent at a time and each side is stepped until
it has taken it (``exchange`` for Python; ``drain`` until the native thread's count of received datagrams
moves), so no timing is involved.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import struct

import numpy as np
import pytest

from study.devices.fri import codec, native
from study.devices.fri.remote import FriIntent, FriRemote

STEP_S = 10.0  # the bound on one step (a busy machine); a step normally takes well under a millisecond


def test_the_native_cycle_is_built():
    """The install builds it where a compiler and Python's headers exist (they do wherever the tests run)."""
    assert native.available(), (
        "study.devices.fri._cycle was not built: install a C compiler and Python's headers, then pip install -e ."
    )


def _f32_bits(bits: int) -> float:
    """A float32 bit pattern as a Python float (quiet NaNs keep their payload)."""
    return struct.unpack("<f", struct.pack("<I", bits))[0]


def _odd_value(rng: np.random.Generator) -> float:
    return float(
        rng.choice(
            [
                np.nan,
                np.inf,
                -np.inf,
                3.0e38,
                -3.0e38,
                1e-40,
                -0.0,
                2.0**127,
                _f32_bits(0x7FC00123),
                _f32_bits(0xFFC00001),
            ]
        )
    )


def _scenario(seed: int, n: int = 260) -> list[tuple[str, bytes]]:
    """(sender, datagram): "krc" or "other" (a second socket)."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, bytes]] = []
    seq = int(rng.choice([1, 65500]))
    state, quality = codec.FriState.MON, codec.FriQuality.PERFECT
    for k in range(n):
        m = codec.MsrData(control=3)
        r = rng.random()
        if k > 0 and r < 0.05:
            seq = (seq - int(rng.integers(0, 3))) & 0xFFFF  # repeated or older: stale
        elif r < 0.10:
            seq = (seq + int(rng.integers(2, 6))) & 0xFFFF  # a gap
        else:
            seq = (seq + 1) & 0xFFFF
        m.send_seq = seq
        m.refl_seq = int(rng.integers(0, 65536))
        if rng.random() < 0.08:
            state = codec.FriState(int(rng.choice([-1, 0, 1, 2])))
        elif rng.random() < 0.05:
            state = codec.FriState.CMD
        if rng.random() < 0.1:
            quality = codec.FriQuality(int(rng.integers(-1, 4)))
        m.state, m.quality = state, quality
        m.timestamp_s = k * 0.001
        m.desired_msr_sample_time_s = float(rng.choice([0.001, 0.002, 0.005]))
        m.msr_jnt_pos = rng.uniform(-2, 2, 7)
        m.cmd_jnt_pos = rng.uniform(-2, 2, 7)
        m.cmd_jnt_pos_fri_offset = rng.uniform(-0.1, 0.1, 7)
        m.krl_real = rng.normal(size=16)
        m.krl_int = rng.integers(-1000, 1000, 16)
        m.krl_bool = int(rng.integers(0, 65536))
        if rng.random() < 0.15:
            m.msr_jnt_pos[int(rng.integers(7))] = _odd_value(rng)
        if rng.random() < 0.1:
            m.cmd_jnt_pos[int(rng.integers(7))] = _odd_value(rng) if rng.random() < 0.5 else np.nan
            m.cmd_jnt_pos = np.clip(m.cmd_jnt_pos, -1e38, 1e38) if rng.random() < 0.5 else m.cmd_jnt_pos
        if rng.random() < 0.1:
            m.krl_real[int(rng.integers(16))] = _odd_value(rng)
        data = bytearray(codec.pack_msr(_no_overflow(m)))
        if rng.random() < 0.1:  # signalling NaNs as raw bits (a Python float would quiet them on the way)
            field = ["krl_real", "msr_jnt_pos", "cmd_jnt_pos"][int(rng.integers(3))]
            dtype, offset = codec.MSR_DTYPE.fields[field]
            at = offset + 4 * int(rng.integers(dtype.shape[0]))
            data[at : at + 4] = struct.pack("<I", int(rng.choice([0x7FA00001, 0xFF800123, 0x7F800001])))
        r = rng.random()
        if r < 0.03:  # values no KRC sends
            field, value = [
                ("state", 7),
                ("quality", 9),
                ("control", 5),
                ("timestamp_s", np.nan),
                ("desired_msr_sample_time_s", 0.2),
            ][int(rng.integers(5))]
            fmt, offset = codec.MSR_DTYPE.fields[field][0], codec.MSR_DTYPE.fields[field][1]
            data[offset : offset + fmt.itemsize] = np.array(value, dtype=fmt).tobytes()
        elif r < 0.05:  # a wrong header or size
            kind = int(rng.integers(4))
            if kind == 0:
                data[6:8] = struct.pack("<H", 0x1005)
            elif kind == 1:
                data[4:6] = struct.pack("<H", 900)
            elif kind == 2:
                data = data[:100]
            else:
                data = data + bytes(1200)
        sender = "other" if k > 0 and rng.random() < 0.05 else "krc"
        out.append((sender, bytes(data)))
    return out


def _no_overflow(m: codec.MsrData) -> codec.MsrData:
    """Keep cmdJntPos + offset finite in float32 (the overflow is a test of its own below)."""
    total = np.asarray(m.cmd_jnt_pos, dtype=float) + np.asarray(m.cmd_jnt_pos_fri_offset, dtype=float)
    big = np.isfinite(total) & (np.abs(total) >= 3.4e38)
    m.cmd_jnt_pos = np.where(big, 1.0, m.cmd_jnt_pos)
    return m


class _Side:
    """A remote, the KRC's socket and a second sender's; ``step`` sends one datagram and has it taken."""

    def __init__(self, intent: FriIntent, krc_host: str | None, krc_ip: str, other_ip: str, use_native: bool):
        self.remote = FriRemote(0, krc_host=krc_host).open()
        self.remote.intent = intent
        self.krc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.krc.bind((krc_ip, 0))
        self.other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.other.bind((other_ip, 0))
        for s in (self.krc, self.other):
            s.settimeout(STEP_S)
        self.cycle: native.NativeCycle | None = None
        if use_native:
            self.go_native()

    def go_native(self):
        self.cycle = native.NativeCycle(self.remote).start()

    def go_python(self):
        assert self.cycle is not None
        self.cycle.stop()
        self.cycle = None

    def step(self, sender: str, data: bytes):
        """(answer bytes or None, [(frame number, datagram)] handed over)."""
        sock = self.krc if sender == "krc" else self.other
        c = self.remote.counters
        received, answered = c.n_received, c.n_answered
        sock.sendto(data, ("127.0.0.1", self.remote.port))
        got = []
        if self.cycle is None:
            got = self.remote.exchange(STEP_S)
        else:
            for _ in range(100):
                got += self.cycle.drain(STEP_S / 100)
                if c.n_received > received:
                    break
        assert c.n_received == received + 1, "the datagram was not taken"
        answer = None
        if c.n_answered > answered:
            answer = sock.recv(4096)
        return answer, [(m.frame_number, m.msr._wire) for m in got]

    def close(self):
        if self.cycle is not None:
            self.cycle.stop()
        self.remote.close()
        self.krc.close()
        self.other.close()


def _state(r: FriRemote):
    pos = r._last_pos
    return (
        vars(r.counters),
        None if pos is None else pos.tolist(),
        r.min_quality_seen,
        r._send_seq,
        r._last_seq,
        r._frame,
        r.krc_address is not None,
    )


def _normalized(records) -> list[str]:
    return [re.sub(r":\d+", ":PORT", r.getMessage()) for r in records if r.levelno >= logging.WARNING]


CASES = [
    (FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", 1),
    (FriIntent.MONITOR, None, "127.0.0.1", "127.0.0.1", 2),
    (FriIntent.GRAVITY_COMPENSATION, "127.0.0.2", "127.0.0.2", "127.0.0.1", 3),  # only the configured KRC
    (FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", 4),
]


@pytest.mark.parametrize("intent, krc_host, krc_ip, other_ip, seed", CASES)
def test_the_native_cycle_answers_as_the_python_remote(intent, krc_host, krc_ip, other_ip, seed, caplog):
    caplog.set_level(logging.WARNING, logger="study.devices.fri")
    scenario = _scenario(seed)
    py = _Side(intent, krc_host, krc_ip, other_ip, use_native=False)
    py_log_start = len(caplog.records)
    try:
        reference = [py.step(sender, data) for sender, data in scenario]
        py_state = _state(py.remote)
    finally:
        py.close()
    py_log = _normalized(caplog.records[py_log_start:])
    nat = _Side(intent, krc_host, krc_ip, other_ip, use_native=True)
    nat_log_start = len(caplog.records)
    try:
        for k, (sender, data) in enumerate(scenario):
            assert nat.step(sender, data) == reference[k], f"datagram {k} ({sender})"
        nat.go_python()  # the state given back is the one the Python remote reached
        assert _state(nat.remote) == py_state
    finally:
        nat.close()
    assert _normalized(caplog.records[nat_log_start:]) == py_log
    counters = py_state[0]
    # the scenario had every kind of datagram in it
    assert counters["n_stale_dropped"] and counters["n_bad_packets"] and counters["n_missing"]
    assert counters["n_commanded"] or intent is FriIntent.MONITOR
    assert counters["n_foreign"] or seed == 4  # (seed 4's second sender came first: the one it locked onto)
    assert sum(a is not None for a, _ in reference) > 150


def test_the_link_state_goes_back_and_forth_between_python_and_the_native_cycle():
    """Python, native, Python, native on one remote answer as Python alone does (the hand-over keeps
    sequence counters, the address lock, the last finite position and the counts)."""
    scenario = _scenario(5)
    py = _Side(FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", use_native=False)
    try:
        reference = [py.step(s, d) for s, d in scenario]
        py_state = _state(py.remote)
    finally:
        py.close()
    mixed = _Side(FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", use_native=False)
    try:
        for k, (sender, data) in enumerate(scenario):
            if k in (40, 170):
                mixed.go_native()
            elif k in (100, 220):
                mixed.go_python()
            assert mixed.step(sender, data) == reference[k], f"datagram {k}"
        assert _state(mixed.remote) == py_state
    finally:
        mixed.close()


def test_a_mirrored_position_too_large_for_float32_is_the_python_remote_s_error():
    m = codec.MsrData(send_seq=1, state=codec.FriState.MON, quality=codec.FriQuality.OK, control=1)
    m.desired_msr_sample_time_s = 0.001
    m.cmd_jnt_pos = np.full(7, 3.0e38)
    m.cmd_jnt_pos_fri_offset = np.full(7, 3.0e38)  # finite in float32, their sum is not
    data = codec.pack_msr(m)
    errors = []
    for use_native in (False, True):
        side = _Side(FriIntent.MONITOR, None, "127.0.0.1", "127.0.0.1", use_native)
        try:
            side.krc.sendto(data, ("127.0.0.1", side.remote.port))
            with pytest.raises(OverflowError) as exc:
                if side.cycle is None:
                    side.remote.exchange(STEP_S)
                else:
                    for _ in range(100):
                        side.cycle.drain(STEP_S / 100)
            errors.append(str(exc.value))
            assert side.remote.counters.n_answered == 0
        finally:
            side.close()
    assert errors[0] == errors[1] and "too large for float32" in errors[0]


def test_a_full_ring_waits_for_the_consumer_and_loses_nothing():
    """A ring of 4 slots and 40 measurements sent before anything is taken: the thread waits for the
    consumer, and every measurement comes out, in order, byte for byte."""
    side = _Side(FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", use_native=False)
    side.remote.cpu.clear()
    cycle = native.NativeCycle(side.remote, ring_slots=4).start()
    side.krc.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    try:
        sent = []
        for k in range(40):
            m = codec.MsrData(send_seq=k + 1, state=codec.FriState.CMD, quality=codec.FriQuality.PERFECT, control=3)
            m.desired_msr_sample_time_s, m.timestamp_s = 0.001, k * 0.001
            m.msr_jnt_pos = np.full(7, 0.01 * k)
            sent.append(codec.pack_msr(m))
            side.krc.sendto(sent[-1], ("127.0.0.1", side.remote.port))
        got = []
        for _ in range(400):
            got += cycle.drain(STEP_S / 100)
            if len(got) == 40:
                break
        assert [m.frame_number for m in got] == list(range(1, 41))
        assert [m.msr._wire for m in got] == sent
        c = side.remote.counters
        assert c.n_fresh == 40 and c.n_stale_dropped == c.n_missing == c.n_bad_packets == 0
        assert 1 <= c.n_answered <= 40 and c.n_backlog == 40 - c.n_answered
        cycle.stop()
        # every answer's CPU time is in the remote's ring, from the native thread's clock
        assert side.remote.cpu.n_answer == c.n_answered and (side.remote.cpu.last_answer_ns() > 0).all()
        answers = [codec.unpack_cmd(side.krc.recv(4096)) for _ in range(c.n_answered)]
        assert answers[-1].refl_seq == 40 and np.allclose(answers[-1].jnt_pos, 0.39, atol=1e-6)
    finally:
        cycle.stop()
        side.close()


def test_the_native_cycle_refuses_what_it_does_not_answer():
    with FriRemote(0) as remote:
        remote.intent = FriIntent.JOINT_POSITION  # its answer calls the joint target: Python's
        with pytest.raises(ValueError, match="monitor and gravity compensation"):
            native.NativeCycle(remote)
    with pytest.raises(native.FriError, match="not open"):
        native.NativeCycle(FriRemote(0))


def test_under_the_fair_scheduler_the_thread_asks_for_a_short_slice():
    """Linux >= 6.12 takes a per-thread EEVDF slice from sched_setattr, unprivileged; older kernels refuse it."""
    import platform

    major, minor = (int(x) for x in re.match(r"(\d+)\.(\d+)", platform.release()).groups())
    side = _Side(FriIntent.GRAVITY_COMPENSATION, None, "127.0.0.1", "127.0.0.1", use_native=True)
    try:
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the test's thread, whose policy the native one inherits
        answer, got = side.step("krc", _scenario(6, 1)[0][1])  # one cycle: the thread has run
        assert answer is not None and len(got) == 1
        assert side.cycle.short_slice == ((major, minor) >= (6, 12))
    finally:
        side.close()
