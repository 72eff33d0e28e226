"""The FRI remote's cycle in a native thread, for the intents whose answer needs no Python.

While a kinesthetic recording runs, the remote either hand-guides the arm
(:attr:`~study.devices.fri.remote.FriIntent.GRAVITY_COMPENSATION`: mirror the measured joints in joint
impedance with zero stiffness) or watches it (``MONITOR``).  Each answer then depends only on the
measurement it answers, so :class:`NativeCycle` runs the whole cycle (receive, check, answer, hand
over) in a thread of the compiled module ``study.devices.fri._cycle``, which never takes the GIL: the
1 ms answer does not wait for the stage thread, a garbage collection or the interpreter's switch
interval, and costs a few microseconds of CPU instead of tens (``docs/fri.md``).

The Python remote (:meth:`FriRemote.exchange <study.devices.fri.remote.FriRemote.exchange>`) is the
reference: the native cycle sends the same bytes, counts the same things and hands over the same
measurements (``tests/fri/test_native.py`` compares the two datagram for datagram).  It takes the link's
state from the remote when it starts and gives it back when it stops, so the handshake before it and
the friStop after it run in Python on the same socket.  Between :meth:`~NativeCycle.start` and
:meth:`~NativeCycle.stop` nothing else may call the remote's ``exchange``.

The measurements wait in a ring (8192 slots by default, 8 s at 1 kHz) until :meth:`~NativeCycle.drain`
takes them.  The ring never overwrites: when it is full the native thread waits for the consumer before
it receives again, the KRC sees late answers (its quality says so) and nothing received is lost.

The module is built by ``pip install`` where a C compiler and Python's headers are present
(``pyproject.toml``); :func:`available` says whether it was.  ``STUDY_FRI_NATIVE=0`` in the environment
makes :func:`wanted` false, so recordings use the Python remote (the benchmark's comparison).
"""

from __future__ import annotations

import ipaddress
import logging
import os
from dataclasses import fields
from typing import Any

import numpy as np

from study.devices.fri.errors import FriError, FriPacketError
from study.devices.fri.remote import (
    FriIntent,
    FriRemote,
    Measurement,
    RemoteCounters,
    _measurement,
    checked_measurement,
)

try:  # the compiled module is optional: without a compiler the install goes on, the Python remote answers
    from study.devices.fri import _cycle
except ImportError:  # pragma: no cover - exercised only where the module was not built
    _cycle = None

__all__ = ["DEFAULT_RING_SLOTS", "NATIVE_INTENTS", "NativeCycle", "available", "wanted"]

log = logging.getLogger(__name__)

DEFAULT_RING_SLOTS = 1 << 13
#: the EEVDF slice the thread asks for under the fair scheduler (it runs ~15 us per 1 ms cycle)
DEFAULT_SLICE_US = 100.0
#: the intents the native cycle answers (the others call back into Python: joint targets, friClose)
NATIVE_INTENTS = frozenset({FriIntent.MONITOR, FriIntent.GRAVITY_COMPENSATION})
#: the remote's counters, which the thread keeps under the same names (its COUNT_NAMES)
_COUNTERS = tuple(f.name for f in fields(RemoteCounters))


def available() -> bool:
    """True if the compiled cycle was built with this install."""
    return _cycle is not None


def wanted() -> bool:
    """True if recordings should use the native cycle: it is built, and ``STUDY_FRI_NATIVE`` is not ``0``."""
    return available() and os.environ.get("STUDY_FRI_NATIVE", "1") != "0"


def _ip(address: str) -> int:
    return int(ipaddress.IPv4Address(address))


def _address(ip: int, port: int) -> tuple[str, int]:
    return str(ipaddress.IPv4Address(ip)), port


class NativeCycle:
    """Answer an open :class:`FriRemote`'s KRC from a native thread, from :meth:`start` to :meth:`stop`.

    Parameters
    ----------
    remote : FriRemote
        Open, with its ``intent`` one of :data:`NATIVE_INTENTS` (fixed while the thread runs).
    ring_slots : int
        Measurements the ring holds for the consumer (a power of two).
    end_krl_int : (int, int), optional
        ``(i, value)``: stop answering after a measurement whose ``krl_int[i]`` (0-based) is ``value``.
    guarding : bool
        Stop answering after a measurement outside CMD or below quality OK.
    slice_us : float
        Under the fair scheduler (no ``SCHED_FIFO``), the EEVDF slice the thread asks the kernel for
        (``sched_setattr``'s ``sched_runtime``; Linux >= 6.12, no privilege needed; 0: the default slice).
        A slice near what a cycle runs lets its wake-up preempt a CPU-bound process at once.

    Both end conditions are where :class:`~study.devices.fri.source.FriSource` stops reading (the
    participant finished; the KRC left gravity compensation), so that the KRC sees the same answers as
    from the Python loop, which stops exchanging there: on the virtual KRC's simulated clock the data
    are then the same whichever answered.
    """

    def __init__(
        self,
        remote: FriRemote,
        ring_slots: int = DEFAULT_RING_SLOTS,
        *,
        end_krl_int: tuple[int, int] | None = None,
        guarding: bool = False,
        slice_us: float = DEFAULT_SLICE_US,
    ) -> None:
        if _cycle is None:
            raise FriError(
                "the native FRI cycle was not built (it needs a C compiler and Python's headers when the "
                "package is installed); reinstall with them, or record with the Python remote (STUDY_FRI_NATIVE=0)"
            )
        if remote.sock is None:
            raise FriError("the FRI remote is not open; call open() first")
        if remote.intent not in NATIVE_INTENTS:
            raise ValueError(f"intent: the native cycle answers monitor and gravity compensation, not {remote.intent}")
        self.remote = remote
        self.ring_slots = int(ring_slots)
        self.end_krl_int = end_krl_int
        self.guarding = guarding
        self.slice_us = float(slice_us)
        self._cycle = _cycle.Cycle()
        self._running = False

    @property
    def short_slice(self) -> bool:
        """True once the thread runs with the short EEVDF slice it asked for (never under ``SCHED_FIFO``)."""
        return bool(self._cycle.slice_set)

    @property
    def running(self) -> bool:
        """True from :meth:`start` until :meth:`stop` (the thread itself may have ended on an error)."""
        return self._running

    def start(self) -> NativeCycle:
        """Take the remote's link state and answer in the native thread (it inherits this thread's scheduling)."""
        r = self.remote
        assert r.sock is not None
        krl, c, cpu = r.krl, r.counters, r.cpu
        locked = r.krc_address is not None
        last_pos = r._last_pos
        state: dict[str, Any] = {
            "fd": r.sock.fileno(),
            "intent": _cycle.INTENT_GRAVITY if r.intent is FriIntent.GRAVITY_COMPENSATION else _cycle.INTENT_MONITOR,
            "scheme_index": krl.scheme_index,
            "request_index": krl.request_index,
            "scheme_joint_impedance": krl.scheme_joint_impedance,
            "request_start": krl.request_start,
            "request_stop": krl.request_stop,
            "min_start_quality": int(r.min_start_quality),
            "host_filter": int(r.krc_host is not None),
            "host_ip": _ip(r.krc_host) if r.krc_host is not None else 0,
            "locked": int(locked),
            "krc_ip": _ip(r.krc_address[0]) if r.krc_address is not None else 0,
            "krc_port": r.krc_address[1] if r.krc_address is not None else 0,
            "have_last_seq": int(r._last_seq is not None),
            "last_seq": r._last_seq or 0,
            "send_seq": r._send_seq,
            "frame": r._frame,
            "last_pos": None if last_pos is None else [float(v) for v in last_pos],
            "have_min_quality": int(r.min_quality_seen is not None),
            "min_quality": r.min_quality_seen or 0,
            "foreign_seen": [(_ip(a), p) for a, p in r._foreign_seen],
            "n_answer": cpu.n_answer,
            "n_loop": cpu.n_loop,
            "ring_slots": self.ring_slots,
            "end_index": -1 if self.end_krl_int is None else int(self.end_krl_int[0]),
            "end_value": 0 if self.end_krl_int is None else int(self.end_krl_int[1]),
            "guarding": int(self.guarding),
            "slice_ns": int(self.slice_us * 1000),
            **{name: getattr(c, name) for name in _COUNTERS},
        }
        r._wake_ns = None  # the Python loop's last cycle is not completed by this thread's clock
        self._cycle.start(state, cpu.answer_ns, cpu.loop_ns)
        self._running = True
        return self

    def drain(self, timeout_s: float) -> list[Measurement]:
        """The measurements the thread handed over (in order; usually one), waiting up to ``timeout_s`` for
        its next cycle; ``[]`` when nothing fresh came.  Keeps the remote's counters and ``last`` current.

        Raises what the Python remote would have raised in that cycle (``OverflowError`` for a mirrored
        joint position too large for float32), once the measurements before it are taken.
        """
        # running: whether the thread ran when the slots were read (not after: it may stop in between)
        got, notes, counts, running = self._cycle.drain(max(0.0, float(timeout_s)))
        r = self.remote
        if counts["locked"] and r.krc_address is None:  # the thread locked onto the KRC
            r.krc_address = _address(counts["krc_ip"], counts["krc_port"])
        for kind, ip, port, value, data in notes:
            self._note(kind, _address(ip, port), value, data)
        c = r.counters
        for name in _COUNTERS:
            setattr(c, name, counts[name])
        r.cpu.n_answer, r.cpu.n_loop = counts["n_answer"], counts["n_loop"]
        if not got:
            if not running:  # an end condition (or stop) came, and what it published was taken before
                raise FriError("the native FRI cycle is not answering any more (it reached its end condition)")
            return []
        out = [_measurement(checked_measurement(data), frame, host_time_s) for data, frame, host_time_s in got]
        r.last = out[-1]
        return out

    def _note(self, kind: int, addr: tuple[str, int], value: int, data: bytes | None) -> None:
        r = self.remote
        if kind == _cycle.NOTE_FOREIGN:
            r._warn_foreign(addr)
        elif kind == _cycle.NOTE_BAD:
            assert data is not None
            try:  # the Python remote's words for what the thread rejected (the same checks)
                checked_measurement(data)
            except FriPacketError as exc:
                log.warning("ignored a datagram from %s:%d: %s", addr[0], addr[1], exc)
        else:
            log.warning("could not answer the KRC at %s:%d: %s", addr[0], addr[1], OSError(value, os.strerror(value)))

    def stop(self) -> None:
        """Stop the thread (within one wait) and give the link's state back to the remote; raises what the
        thread ended with (see :meth:`drain`) after giving it back."""
        if not self._running:
            return
        self._running = False
        try:
            self._cycle.stop()
        finally:
            self._give_back()

    def _give_back(self) -> None:
        st = self._cycle.state()
        r = self.remote
        for name in _COUNTERS:
            setattr(r.counters, name, st[name])
        r.cpu.n_answer, r.cpu.n_loop = st["n_answer"], st["n_loop"]
        if st["locked"]:
            r.krc_address = _address(st["krc_ip"], st["krc_port"])
        r._last_seq = st["last_seq"] if st["have_last_seq"] else None
        r._send_seq = st["send_seq"]
        r._frame = st["frame"]
        if st["last_pos"] is not None:
            r._last_pos = np.array(st["last_pos"], dtype=np.float64)
        r.min_quality_seen = st["min_quality"] if st["have_min_quality"] else None
        r._foreign_seen.update(_address(ip, port) for ip, port in st["foreign_seen"])
