"""The remote-PC side of FRI 1.x: answer every measurement within the cycle, drive the handshake.

:class:`FriRemote` binds a UDP port (default 49938), receives the KRC's ``tFriMsrData`` and answers
each with a ``tFriCmdData`` that echoes its ``sendSeqCount`` in ``reflSeqCount``.  What the answer
commands depends on :attr:`FriRemote.intent`:

* ``MONITOR``: mirror ``cmdJntPos + cmdJntPosFriOffset`` and ask the KRL program to stay in (or go
  back to) MON (``$FRI_FRM_INT[16] = 20``);
* ``JOINT_POSITION``: ask for CMD in joint position control (scheme 10, request 10); once in CMD with
  quality >= OK, command the joint positions returned by :attr:`FriRemote.joint_target`;
* ``JOINT_IMPEDANCE``: as ``JOINT_POSITION``, but in joint impedance (scheme 30) with the stiffness
  and damping of :attr:`FriRemote.joint_stiffness_nm_rad` and :attr:`FriRemote.joint_damping`
  (shared control: the arm follows the targets and yields to a push);
* ``GRAVITY_COMPENSATION``: ask for CMD in joint impedance (scheme 30) with zero stiffness and mirror
  the measured position (modality M1, hand guiding);
* ``CLOSE``: ask the KRL program to end (``friClose``, request 30).

Whatever the intent, the remote commands motion only while the KRC is in CMD with quality >= OK;
otherwise it mirrors.  It answers only the newest measurement: a packet older than one already
seen (reordered, duplicated) is dropped unanswered, and a backlog of packets (the remote was late)
is recorded in full but answered once, for the newest.  It never sends without a fresh measurement.

It talks to one KRC: the first sender of a plausible measurement (or, with ``krc_host``, the first
from that address) is locked onto by address and port, and datagrams from anyone else are counted
(``n_foreign``) and ignored, never recorded or answered.  A datagram that is not a measurement
(wrong size or header, or values no KRC sends: :func:`~study.devices.fri.codec.measurement_problem`)
is counted (``n_bad_packets``) and ignored, before the lock as after.  An answer never carries a
non-finite joint position: where the measurement has one, the last finite position is sent.

:class:`FriRobot` wraps it as a :class:`~study.devices.base.PoseSource` that returns the flange pose
and the joints as :class:`~study.devices.base.PoseFrame` records, like the tracker driver.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from threading import get_ident

import numpy as np

from study.devices.base import FrameStatus, PoseFrame
from study.devices.fri.codec import (
    CMD_DATAGRAM_ID,
    CMD_DTYPE,
    CMD_SIZE,
    DEFAULT_REMOTE_PORT,
    MSR_DTYPE,
    CmdData,
    CmdFlags,
    FriQuality,
    FriState,
    MsrData,
    measurement_problem,
    unpack_msr,
)
from study.devices.fri.errors import FriError, FriPacketError, FriTimeoutError
from study.protocol import KrlHandshake
from study.robot.kinematics import LWR4

__all__ = [
    "DEFAULT_JOINT_DAMPING",
    "DEFAULT_JOINT_STIFFNESS_NM_RAD",
    "CycleCpu",
    "FriIntent",
    "FriRemote",
    "FriRobot",
    "Measurement",
    "RemoteCounters",
]

log = logging.getLogger(__name__)

GRAVITY_COMP_DAMPING = 0.7  # joint damping ratio while hand guiding
#: joint stiffness commanded in joint impedance with stiffness (Nm/rad): stiff enough to follow, as KRL's default
DEFAULT_JOINT_STIFFNESS_NM_RAD = 1000.0
#: joint damping ratio commanded in joint impedance with stiffness
DEFAULT_JOINT_DAMPING = 0.7
# what an answer's stiffness and damping fields hold: zeros, hand guiding's, or the commanded impedance
_IMP_NONE, _IMP_GRAVITY, _IMP_STIFF = 0, 1, 2
RX_BUFFER_BYTES = 2048  # larger datagrams are truncated (and then rejected for their size)
_F32_OVERFLOW = 3.4028235677973366e38  # finite values at or beyond this become inf as float32
_FLAGS_POSITION = CmdFlags.JNTPOS
_FLAGS_IMPEDANCE = CmdFlags.JNTPOS | CmdFlags.JNTSTIFF | CmdFlags.JNTDAMP
_MSR_JNT_POS = slice(MSR_DTYPE.fields["msr_jnt_pos"][1], MSR_DTYPE.fields["msr_jnt_pos"][1] + 28)
_MSR_JNT_POS_HIGH = slice(_MSR_JNT_POS.start + 3, _MSR_JNT_POS.stop, 4)  # the sign/exponent byte of each joint
_TX_KRL_INT = CMD_DTYPE.fields["krl_int"][1]
_TX_FLAGS = CMD_DTYPE.fields["cmd_flags"][1]
_TX_JNT_POS = slice(CMD_DTYPE.fields["jnt_pos"][1], CMD_DTYPE.fields["jnt_pos"][1] + 28)
_FLAGS_NO_POSITION = {f: CmdFlags(int(f) & ~int(CmdFlags.JNTPOS)) for f in (_FLAGS_POSITION, _FLAGS_IMPEDANCE)}
# the answer's words written per cycle, packed in place (cheaper than numpy scalars or int.to_bytes)
_SEQ_COUNTS = struct.Struct("<2H")
_U16 = struct.Struct("<H")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
# plain ints for the per-cycle comparisons (an IntEnum member is a slower operand)
_CMD, _OK = int(FriState.CMD), int(FriQuality.OK)


def check_krc_host(value: str | None) -> str | None:
    """The KRC's IPv4 address in normal form, None for none (``""`` too); ValueError naming the value."""
    if not value:
        return None
    try:
        return str(ipaddress.IPv4Address(value))
    except ValueError:
        raise ValueError(
            f"krc_host: expected an IPv4 address such as 192.168.0.20 (the KRC's), got {value!r}"
        ) from None


def checked_measurement(data: bytes | bytearray | memoryview) -> MsrData:
    """The measurement in ``data``; :class:`FriPacketError` if it is not one a KRC sends (its size or
    header, or :func:`~study.devices.fri.codec.measurement_problem`)."""
    msr = unpack_msr(data)
    problem = measurement_problem(msr)
    if problem is not None:
        raise FriPacketError(f"FRI measurement packet: {problem}")
    return msr


class FriIntent(str, Enum):
    """What the remote asks of the KRC."""

    MONITOR = "monitor"
    JOINT_POSITION = "joint_position"
    JOINT_IMPEDANCE = "joint_impedance"
    GRAVITY_COMPENSATION = "gravity_compensation"
    CLOSE = "close"


@dataclass(frozen=True, eq=False)
class Measurement:
    """One fresh measurement as received.

    Attributes
    ----------
    msr : MsrData
    frame_number : int
        ``sendSeqCount`` unwrapped past 65535 (a gap means lost packets).
    host_time_s : float
        ``time.monotonic()`` at reception.
    """

    msr: MsrData
    frame_number: int
    host_time_s: float


def _measurement(msr: MsrData, frame_number: int, host_time_s: float) -> Measurement:
    """``Measurement(msr, frame_number, host_time_s)`` without the frozen dataclass's ``__init__`` (one per cycle)."""
    m = object.__new__(Measurement)
    object.__setattr__(m, "__dict__", {"msr": msr, "frame_number": frame_number, "host_time_s": host_time_s})
    return m


@dataclass
class RemoteCounters:
    """What the remote saw of the link."""

    n_received: int = 0
    n_fresh: int = 0
    n_answered: int = 0
    n_commanded: int = 0  # answers that commanded motion (CMD, quality >= OK)
    n_stale_dropped: int = 0  # reordered or duplicated measurements, not answered
    n_bad_packets: int = 0  # datagrams that are not a KRC's measurement (size, header, impossible values)
    n_foreign: int = 0  # datagrams from a sender other than the KRC the remote locked onto
    n_missing: int = 0  # sequence gaps: measurements that never arrived
    n_backlog: int = 0  # fresh measurements recorded but not answered (a newer one was queued)


class CycleCpu:
    """The remote's CPU time per answered cycle (``time.thread_time_ns`` of the thread that calls
    :meth:`FriRemote.exchange`), in two preallocated rings of int64 nanoseconds (the last ``capacity``
    cycles; the counts are totals).

    ``answer_ns``: from the socket being readable to the answer sent (receive, decode, plausibility,
    sequence, state machine, encode, send).  ``loop_ns``: from the socket being readable to the next
    :meth:`~FriRemote.exchange` going back to wait, so it also holds what the caller did with the
    measurements (the pose source's frames, the hand-off to the writer); it is complete one cycle later,
    so it has one sample fewer than ``answer_ns`` while the loop runs, and none for a cycle whose next
    ``exchange`` is called from another thread (a handshake in one thread, the recording in another).
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity < 1 or capacity & (capacity - 1):
            raise ValueError(f"capacity: expected a power of two >= 1, got {capacity}")
        self.capacity = capacity
        self._mask = capacity - 1
        self.answer_ns = np.zeros(capacity, dtype=np.int64)
        self.loop_ns = np.zeros(capacity, dtype=np.int64)
        self.n_answer = 0
        self.n_loop = 0

    def clear(self) -> None:
        self.n_answer = self.n_loop = 0

    def last_answer_ns(self) -> np.ndarray:
        """The kept ``answer_ns`` samples, oldest first."""
        return _ring(self.answer_ns, self.n_answer, self.capacity)

    def last_loop_ns(self) -> np.ndarray:
        return _ring(self.loop_ns, self.n_loop, self.capacity)

    def summary(self) -> dict[str, float]:
        """Median, 99th percentile and maximum of both figures in microseconds, and the counts."""
        out: dict[str, float] = {"n_answer": self.n_answer, "n_loop": self.n_loop}
        for name, values in (("answer", self.last_answer_ns()), ("loop", self.last_loop_ns())):
            if len(values):
                p50, p99 = np.percentile(values, [50, 99]) / 1e3
                out.update({f"{name}_us_median": p50, f"{name}_us_p99": p99, f"{name}_us_max": values.max() / 1e3})
            else:
                out.update({f"{name}_us_median": math.nan, f"{name}_us_p99": math.nan, f"{name}_us_max": math.nan})
        return out


def _ring(buf: np.ndarray, n: int, capacity: int) -> np.ndarray:
    if n <= capacity:
        return buf[:n].copy()
    k = n % capacity
    return np.concatenate([buf[k:], buf[:k]])


class FriRemote:
    """The FRI 1.x remote PC on a UDP port.

    Parameters
    ----------
    port : int
        UDP port to bind (FRI default 49938).
    host : str
        Address to bind; loopback (``127.0.0.1``) unless a real KRC is wired to another interface.
    krc_host : str, optional
        The KRC's IPv4 address (the protocol's ``robot.krc_address``): only packets from it are
        accepted.  Without it the remote locks onto the first sender of a measurement.  Either way
        the lock is on address and port, until the socket is closed.
    krl : KrlHandshake, optional
        The KRL program's handshake (the protocol's ``[robot.krl]``): which ``$FRI_FRM_INT`` carries
        the request and the control scheme, their values, and which ``$FRI_TO_INT`` the program's state.
        Default: the Stanford FRILibrary's ``FRIControl.src``.
    """

    def __init__(
        self,
        port: int = DEFAULT_REMOTE_PORT,
        host: str = "127.0.0.1",
        *,
        krc_host: str | None = None,
        krl: KrlHandshake | None = None,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port: expected a UDP port 0-65535, got {port}")
        self.port = int(port)
        self.host = host
        self.krc_host: str | None = check_krc_host(krc_host)
        self.krl = krl or KrlHandshake()
        self.sock: socket.socket | None = None
        self._poller: select.poll | None = None  # the socket's readiness (cheaper than select.select per cycle)
        self.intent = FriIntent.MONITOR
        #: called with the newest measurement when commanding joint positions; returns (7,) rad or None (mirror)
        self.joint_target: Callable[[MsrData], np.ndarray | None] | None = None
        self.counters = RemoteCounters()
        self.last: Measurement | None = None
        #: the KRC's (address, port), locked onto at its first measurement; None until then
        self.krc_address: tuple[str, int] | None = None
        self._foreign_seen: set[tuple[str, int]] = set()
        self._last_pos_array: np.ndarray | None = None  # the last finite joint position sent (see _last_pos)
        self._last_pos_wire: bytes | None = None  # ... or the measurement whose msrJntPos it was, not decoded yet
        self._send_seq = 0
        self._last_seq: int | None = None
        self._frame = 0
        self.min_quality_seen: int | None = None
        #: ask for CMD only once the link is this good (friStart itself needs OK; PERFECT leaves headroom)
        self.min_start_quality = FriQuality.PERFECT
        #: CPU time per answered cycle (see :class:`CycleCpu`)
        self.cpu = CycleCpu()
        self._wake_ns: int | None = None  # thread CPU clock when the last answered cycle woke up ...
        self._wake_thread = 0  # ... in this thread
        # preallocated receive and answer buffers; the answer is encoded in place through CMD_DTYPE's fields
        self._rx = bytearray(RX_BUFFER_BYTES)
        self._rx_view = memoryview(self._rx)
        self._tx = bytearray(CMD_SIZE)
        self._tx_view = memoryview(self._tx)  # its slices are copied into several times faster than the bytearray's
        tx = np.frombuffer(self._tx, dtype=CMD_DTYPE, count=1)
        tx["packet_size"], tx["datagram_id"] = CMD_SIZE, CMD_DATAGRAM_ID
        self._tx_krl_real = tx["krl_real"][0]
        self._tx_krl_int = tx["krl_int"][0]
        self._tx_jnt_pos = tx["jnt_pos"][0]
        self._tx_jnt_stiffness = tx["jnt_stiffness"][0]
        self._tx_jnt_damping = tx["jnt_damping"][0]
        self._tx_impedance = _IMP_NONE  # what jnt_stiffness and jnt_damping hold (else zeros, as every other field)
        self._tx_flags = 0  # what cmd_flags holds
        #: the stiffness (Nm/rad) and damping ratio of FriIntent.JOINT_IMPEDANCE, one per joint
        self.joint_stiffness_nm_rad = np.full(7, DEFAULT_JOINT_STIFFNESS_NM_RAD)
        self.joint_damping = np.full(7, DEFAULT_JOINT_DAMPING)

    @property
    def _last_pos(self) -> np.ndarray | None:
        """The last finite joint position sent, (7,) rad (decoded here if the answer echoed the wire's)."""
        wire = self._last_pos_wire
        if wire is not None:
            self._last_pos_array = np.array(memoryview(wire)[_MSR_JNT_POS].cast("f").tolist(), dtype=np.float64)
            self._last_pos_wire = None
        return self._last_pos_array

    @_last_pos.setter
    def _last_pos(self, value: np.ndarray | None) -> None:
        self._last_pos_array = value
        self._last_pos_wire = None

    # --- socket -------------------------------------------------------------------------------------
    def open(self) -> FriRemote:
        """Bind the UDP port; raise :class:`FriError` with a checklist if it is taken."""
        if self.sock is not None:
            return self
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((self.host, self.port))
        except OSError as exc:
            s.close()
            raise FriError(
                f"cannot bind UDP {self.host}:{self.port} for FRI ({exc.strerror or exc}); check that no other "
                "FRI client or recorder is running and that the port in the protocol/KRL matches"
            ) from None
        s.setblocking(False)
        self.sock = s
        self._poller = select.poll()
        self._poller.register(s, select.POLLIN)
        self.port = s.getsockname()[1]
        self.krc_address = None  # a new socket: lock onto the KRC that talks to it
        return self

    def close(self) -> None:
        """Release the port (safe to call twice).  The KRC notices the missing answers by itself."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            self._poller = None
        self._wake_ns = None

    def __enter__(self) -> FriRemote:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- one exchange -------------------------------------------------------------------------------
    def exchange(self, timeout_s: float = 0.1) -> list[Measurement]:
        """Wait up to ``timeout_s`` (to the millisecond, rounded up) for measurements, answer the newest,
        return every fresh one in order.

        Returns an empty list on timeout (nothing is sent then).
        """
        sock, poller = self.sock, self._poller
        if sock is None or poller is None:
            raise FriError("the FRI remote is not open; call open() first")
        cpu = self.cpu
        if self._wake_ns is not None:  # the previous answered cycle's loop ends here: back to waiting
            if get_ident() == self._wake_thread:  # (another thread's CPU clock would say nothing about it)
                cpu.loop_ns[cpu.n_loop & cpu._mask] = time.thread_time_ns() - self._wake_ns
                cpu.n_loop += 1
            self._wake_ns = None
        if not poller.poll(max(0.0, timeout_s) * 1000.0):
            return []
        wake_ns = time.thread_time_ns()
        now = time.monotonic()
        fresh: list[Measurement] = []
        c = self.counters
        rx = self._rx
        while True:
            try:
                n, addr = sock.recvfrom_into(rx, RX_BUFFER_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP errors surfacing on the socket
                log.debug("FRI socket error ignored: %s", exc)
                break
            c.n_received += 1
            msr = self._accept(n, addr) if addr == self.krc_address else self._accept_first(n, addr)
            if msr is not None:
                fresh.append(_measurement(msr, self._frame, now))
            # a zero-time poll is several times cheaper than the failing receive that would end the loop
            if not poller.poll(0):
                break
        if not fresh:
            return []
        c.n_fresh += len(fresh)
        c.n_backlog += len(fresh) - 1
        newest = fresh[-1]
        self._encode_answer(newest.msr)
        address = self.krc_address
        assert address is not None
        try:
            sock.sendto(self._tx, address)
            c.n_answered += 1
        except OSError as exc:
            log.warning("could not answer the KRC at %s:%d: %s", address[0], address[1], exc)
        cpu.answer_ns[cpu.n_answer & cpu._mask] = time.thread_time_ns() - wake_ns
        cpu.n_answer += 1
        self._wake_ns, self._wake_thread = wake_ns, get_ident()
        self.last = newest
        q = newest.msr.quality
        if self.min_quality_seen is None or q < self.min_quality_seen:
            self.min_quality_seen = int(q)
        return fresh

    def _accept_first(self, n: int, addr: tuple[str, int]) -> MsrData | None:
        """:meth:`_accept` for a datagram from another address than the KRC's: the first measurement from
        the KRC (any sender, or the configured ``krc_host``) locks onto its address; any other is foreign."""
        locked = self.krc_address
        if locked is not None or self.krc_host not in (None, addr[0]):
            self._foreign(addr)
            return None
        msr = self._accept(n, addr)
        if msr is not None:
            self.krc_address = addr
            log.info("FRI: talking to the KRC at %s:%d", addr[0], addr[1])
        return msr

    def _accept(self, n: int, addr: tuple[str, int]) -> MsrData | None:
        """The measurement in the first ``n`` bytes of the receive buffer if it is a fresh one, else None
        (counted: not a measurement, or stale); moves the frame number on past any gap."""
        c = self.counters
        try:
            msr = checked_measurement(self._rx_view[:n])  # copies the datagram: the buffer is reused
        except FriPacketError as exc:
            c.n_bad_packets += 1
            level = logging.WARNING if c.n_bad_packets == 1 else logging.DEBUG
            log.log(level, "ignored a datagram from %s:%d: %s", addr[0], addr[1], exc)
            return None
        seq, last = msr.send_seq, self._last_seq
        if last is not None:
            step = (seq - last) & 0xFFFF  # seq_newer(seq, last) is 0 < step < 0x8000
            if not 0 < step < 0x8000:
                c.n_stale_dropped += 1
                return None
            c.n_missing += step - 1
            self._frame += step
        else:
            self._frame = seq
        self._last_seq = seq
        return msr

    def _foreign(self, addr: tuple[str, int]) -> None:
        self.counters.n_foreign += 1
        self._warn_foreign(addr)

    def _warn_foreign(self, addr: tuple[str, int]) -> None:
        """Warn once about each of the first 16 other senders."""
        if addr not in self._foreign_seen and len(self._foreign_seen) < 16:
            self._foreign_seen.add(addr)
            krc = (
                f"the KRC at {self.krc_address[0]}:{self.krc_address[1]}"
                if self.krc_address is not None
                else f"the configured KRC address {self.krc_host}"
            )
            log.warning("ignored FRI datagrams from %s:%d: not %s", addr[0], addr[1], krc)

    def ignored_note(self) -> str:
        """What the remote ignored, for error messages ("" if nothing)."""
        c = self.counters
        parts = []
        if c.n_foreign:
            senders = ", ".join(f"{a}:{p}" for a, p in sorted(self._foreign_seen))
            where = (
                f"the KRC at {self.krc_address[0]}:{self.krc_address[1]}"
                if self.krc_address
                else (
                    f"the configured KRC address {self.krc_host} (the protocol's robot.krc_address)"
                    if self.krc_host
                    else "the KRC"
                )
            )
            parts.append(f"{c.n_foreign} datagram(s) from other senders ({senders}) ignored: only {where} is accepted")
        if c.n_bad_packets:
            parts.append(f"{c.n_bad_packets} datagram(s) that are not FRI measurements ignored")
        return "; ".join(parts)

    def _decide(self, msr: MsrData) -> tuple[int | None, int, int, np.ndarray, int]:
        """The answer to ``msr``: (control scheme or None, handshake request, cmdFlags, joint positions (7,),
        what the stiffness and damping fields hold: ``_IMP_NONE``, ``_IMP_GRAVITY`` or ``_IMP_STIFF``),
        counting the answers that command motion.

        The joint positions are never non-finite: where they would be, the last finite position sent,
        or, before any, zeros with ``JNTPOS`` cleared (the KRC keeps its own).
        """
        intent, krl = self.intent, self.krl
        state, quality = msr.state, msr.quality
        commanding = state == FriState.CMD and quality >= FriQuality.OK
        request = krl.request_start
        if state != FriState.CMD and quality < self.min_start_quality:
            request = krl.request_stop  # wait in MON until the link is good enough to start
        # (the hand-guiding cycle in CMD is also decided, identically, in _encode_answer's fast path)
        scheme: int | None = None
        flags = _FLAGS_POSITION
        impedance = _IMP_NONE
        q: np.ndarray | None = None  # None: mirror cmdJntPos + cmdJntPosFriOffset
        if intent is FriIntent.JOINT_POSITION or intent is FriIntent.JOINT_IMPEDANCE:
            if intent is FriIntent.JOINT_POSITION:
                scheme = krl.scheme_joint_position
            else:
                scheme, flags, impedance = krl.scheme_joint_impedance, _FLAGS_IMPEDANCE, _IMP_STIFF
            if commanding and self.joint_target is not None:
                target = self.joint_target(msr)
                if target is not None:
                    q = np.asarray(target, dtype=float)
                    self.counters.n_commanded += 1
        elif intent is FriIntent.GRAVITY_COMPENSATION:
            scheme = krl.scheme_joint_impedance
            flags = _FLAGS_IMPEDANCE
            impedance = _IMP_GRAVITY
            if state == FriState.CMD:
                q = np.array(msr.msr_jnt_pos, dtype=float)  # a copy; zero stiffness: follow the hand
                if commanding:
                    self.counters.n_commanded += 1
        elif intent is FriIntent.CLOSE:
            request = krl.request_close[0]
        else:
            request = krl.request_stop
        if q is None:
            q = msr.commanded_jnt_pos()
        if q.shape != (7,):
            raise ValueError(f"jnt_pos: expected shape (7,), got shape {q.shape}")
        values = q.tolist()
        total = sum(values)  # NaN or inf for a non-finite value (or an overflowing sum: the slow test decides)
        if total - total == 0.0 and -_F32_OVERFLOW < min(values) and max(values) < _F32_OVERFLOW:
            self._last_pos = q
        elif all(math.isfinite(v) for v in values):
            if max(values) >= _F32_OVERFLOW or min(values) <= -_F32_OVERFLOW:
                raise OverflowError(
                    "FRI command packet: a joint position is too large for float32 (|x| > 3.4e38); "
                    "the joint target must return radians"
                )
            self._last_pos = q
        elif self._last_pos is not None:
            q = self._last_pos.copy()
        else:
            q = np.zeros(7)
            flags = _FLAGS_NO_POSITION[flags]
        return scheme, request, flags, q, impedance

    def _command_for(self, msr: MsrData) -> CmdData:
        """The answer to ``msr`` as a :class:`CmdData` (what :meth:`exchange` encodes in place)."""
        self._send_seq = (self._send_seq + 1) & 0xFFFF
        cmd = CmdData(send_seq=self._send_seq, refl_seq=msr.send_seq)
        cmd.krl_real = np.asarray(msr.krl_real, dtype=float).copy()
        cmd.krl_int = np.asarray(msr.krl_int).copy()
        cmd.krl_bool = msr.krl_bool
        scheme, request, flags, q, impedance = self._decide(msr)
        krl = self.krl
        if scheme is not None:
            cmd.krl_int[krl.scheme_index - 1] = scheme  # KRL's indices are 1-based
        cmd.krl_int[krl.request_index - 1] = request
        cmd.cmd_flags = flags
        cmd.jnt_pos = q
        if impedance == _IMP_GRAVITY:
            cmd.jnt_stiffness = np.zeros(7)
            cmd.jnt_damping = np.full(7, GRAVITY_COMP_DAMPING)
        elif impedance == _IMP_STIFF:
            cmd.jnt_stiffness = np.array(self.joint_stiffness_nm_rad, dtype=float)
            cmd.jnt_damping = np.array(self.joint_damping, dtype=float)
        return cmd

    def _encode_answer(self, msr: MsrData) -> None:
        """Encode the answer to ``msr`` into the preallocated datagram: the bytes of
        ``pack_cmd(_command_for(msr))``, without the CmdData."""
        self._send_seq = seq = (self._send_seq + 1) & 0xFFFF
        tx = self._tx
        _SEQ_COUNTS.pack_into(tx, 0, seq, msr.send_seq & 0xFFFF)  # sendSeqCount, reflSeqCount
        wire = msr.__dict__.get("_wire")
        if wire is not None:  # $FRI_TO_REA, _INT and _BOOL echoed as they came (fill stays 0) ...
            self._tx_view[8:138] = wire[8:138]
            high = wire[11:72:4]  # ... unless a REAL may be a NaN (exponent's top bits all set): then
            if 0x7F in high or 0xFF in high:  # through float64 as pack_cmd does (a signalling NaN is quieted)
                self._tx_krl_real[:] = msr.krl_real
            high = wire[_MSR_JNT_POS_HIGH]
        else:
            self._tx_krl_real[:] = msr.krl_real
            self._tx_krl_int[:] = msr.krl_int
            _U16.pack_into(tx, 136, int(msr.krl_bool) & 0xFFFF)
        krl = self.krl
        if (
            wire is not None
            and self.intent is FriIntent.GRAVITY_COMPENSATION
            and msr.state == _CMD
            and not (0x7F in high or 0xFF in high)
        ):
            # hand guiding in CMD with every joint finite and below 2**127: _decide's answer is the measured
            # position, whose float32 bytes are the measurement's own
            if msr.quality >= _OK:
                self.counters.n_commanded += 1
            self._tx_view[_TX_JNT_POS] = wire[_MSR_JNT_POS]
            self._last_pos_wire = wire
            scheme, request, flags, impedance = (
                krl.scheme_joint_impedance,
                krl.request_start,
                _FLAGS_IMPEDANCE,
                _IMP_GRAVITY,
            )
        else:
            scheme, request, flags, q, impedance = self._decide(msr)
            self._tx_jnt_pos[:] = q
        # the words written per cycle as Python ints at their CMD_DTYPE offsets (cheaper than numpy scalars)
        if scheme is not None:
            _I32.pack_into(tx, _TX_KRL_INT + 4 * (krl.scheme_index - 1), scheme)
        _I32.pack_into(tx, _TX_KRL_INT + 4 * (krl.request_index - 1), request)
        if flags != self._tx_flags:  # outside the echoed block: it keeps its value between cycles
            _U32.pack_into(tx, _TX_FLAGS, flags)
            self._tx_flags = flags
        if impedance == _IMP_STIFF:  # the commanded impedance may change between cycles
            self._tx_jnt_stiffness[:] = self.joint_stiffness_nm_rad
            self._tx_jnt_damping[:] = self.joint_damping
            self._tx_impedance = impedance
        elif impedance != self._tx_impedance:
            self._tx_jnt_stiffness[:] = 0.0
            self._tx_jnt_damping[:] = GRAVITY_COMP_DAMPING if impedance == _IMP_GRAVITY else 0.0
            self._tx_impedance = impedance

    @property
    def stat(self) -> dict[str, float]:
        """The KRC's latest statistics block and quality (empty before the first measurement)."""
        if self.last is None:
            return {}
        m = self.last.msr
        return {
            "quality": int(m.quality),
            "state": int(m.state),
            "answer_rate": float(m.answer_rate),
            "latency_ms": float(m.latency_s) * 1000.0,
            "jitter_ms": float(m.jitter_s) * 1000.0,
            "miss_rate": float(m.miss_rate),
            "miss_counter": int(m.miss_counter),
        }

    # --- helpers built on exchange ------------------------------------------------------------------
    def wait_first(self, timeout_s: float = 5.0) -> Measurement:
        """Block until the first measurement arrives; :class:`FriTimeoutError` with a checklist if none."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.exchange(min(0.05, max(0.0, deadline - time.monotonic())))
            if got:
                return got[-1]
        note = self.ignored_note()
        raise FriTimeoutError(
            f"no FRI measurement packet on UDP {self.host}:{self.port} within {timeout_s:g} s"
            + (f" ({note})" if note else "")
            + ". Check: the KRC (or `study sim robot`) is running and sends to this address and port; the KRL "
            "program called friOpen; no firewall drops UDP; no other program holds the port"
            + ("; the protocol's robot.krc_address is the KRC's" if self.krc_host else "")
        )

    def pump_until(
        self, predicate: Callable[[MsrData], bool], timeout_s: float, packet_timeout_s: float = 0.5
    ) -> Measurement:
        """Keep answering until ``predicate(newest msr)`` holds; raise FriTimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        last_rx = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= deadline:
                state = FriState(self.last.msr.state).name if self.last else "nothing received"
                raise FriTimeoutError(
                    f"the KRC did not reach the expected state within {timeout_s:g} s (last state {state})"
                )
            got = self.exchange(min(0.05, deadline - now))
            if got:
                last_rx = time.monotonic()
                if predicate(got[-1].msr):
                    return got[-1]
            elif time.monotonic() - last_rx > packet_timeout_s:
                note = self.ignored_note()
                raise FriTimeoutError(
                    f"the KRC stopped sending (no measurement for {packet_timeout_s:g} s"
                    + (f"; {note}" if note else "")
                    + ")"
                )

    def leave_command_mode(self, close_krc: bool = False, packet_timeout_s: float = 0.5) -> None:
        """friStop (back to MON), then optionally friClose; raises :class:`FriError` if the KRC does not follow.

        After friClose it keeps answering while the KRL program runs its last cycles, until the KRC
        falls silent (no packet for 4 cycles, at least 20 ms): the answers no longer matter to it.
        """
        self.intent = FriIntent.MONITOR
        self.pump_until(lambda m: m.state != FriState.CMD, 2.0, packet_timeout_s)
        if not close_krc:
            return
        self.intent = FriIntent.CLOSE
        i_state, closed = self.krl.state_index - 1, self.krl.state_closed
        self.pump_until(lambda m: int(m.krl_int[i_state]) == closed, 2.0, packet_timeout_s)
        cycle_s = float(self.last.msr.desired_msr_sample_time_s) if self.last is not None else 0.01
        silence_s = max(0.02, 4.0 * cycle_s)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and self.exchange(silence_s):
            pass


class FriRobot:
    """The LWR 4+ over FRI as a :class:`~study.devices.base.PoseSource` (tool id ``"flange"``).

    Parameters
    ----------
    port : int
    tool_length_m : float
        Only for :meth:`tool_tip_mm`; the frame's pose is the flange.
    connect_timeout_s : float
    intent : FriIntent
        What the remote asks of the KRC while reading (monitor by default).
    """

    def __init__(
        self,
        port: int = DEFAULT_REMOTE_PORT,
        *,
        host: str = "127.0.0.1",
        tool_length_m: float = 0.0,
        connect_timeout_s: float = 5.0,
        intent: FriIntent = FriIntent.MONITOR,
    ) -> None:
        self.remote = FriRemote(port, host)
        self.remote.intent = intent
        self.model = LWR4(tool_length_m)
        self.connect_timeout_s = connect_timeout_s
        self._pending: list[Measurement] = []

    def connect(self) -> None:
        self.remote.open()
        try:
            self._pending.append(self.remote.wait_first(self.connect_timeout_s))
        except FriTimeoutError:
            self.remote.close()
            raise

    def frame_of(self, m: Measurement) -> PoseFrame:
        q = np.asarray(m.msr.msr_jnt_pos, dtype=float)
        flange = self.model.flange_pose(q)
        flange[:3, 3] *= 1000.0
        return PoseFrame(
            frame_number=m.frame_number,
            host_time_s=m.host_time_s,
            tool_id="flange",
            pose_mm=flange,
            quality=float(m.msr.quality),
            status=FrameStatus.OK if np.isfinite(q).all() else FrameStatus.MISSING,  # never valid from NaN
            device_time_s=float(m.msr.timestamp_s),
            joints_rad=q,
        )

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        """Frames of every measurement received since the last call (usually one), answering each cycle."""
        if self._pending:
            got, self._pending = self._pending, []
            return [self.frame_of(m) for m in got]
        deadline = time.monotonic() + timeout_s
        while True:
            got = self.remote.exchange(max(0.0, min(0.05, deadline - time.monotonic())))
            if got:
                return [self.frame_of(m) for m in got]
            if time.monotonic() >= deadline:
                raise FriTimeoutError(f"no FRI measurement for {timeout_s:g} s: the KRC stopped sending")

    def close(self) -> None:
        self.remote.close()
