"""The LWR 4+ hand-guided over FRI as a pose source of the recording pipeline (modality M1).

:class:`FriSource` is the remote PC's side of a kinesthetic demonstration: :meth:`~FriSource.connect`
binds the FRI port, waits for the KRC and performs the handshake into joint impedance with zero
stiffness (gravity compensation: the participant guides the arm by hand), or stays in MON for
``mode="monitor"``; every :meth:`~FriSource.read` answers the KRC's measurements
(:meth:`FriRemote.exchange`) and hands them out as ``"flange"`` frames with the measured joints and the
KRC's time stamp; :meth:`~FriSource.close` takes the KRC out of command mode (and, if asked, lets the
KRL program ``friClose``).

Faults end a recording with the rows before them kept: a KRC that falls silent
(:class:`~study.errors.DeviceError`, ``device lost``); quality below OK or a KRC that left command
mode (:class:`~study.devices.base.DeviceDegraded`); the virtual KRC's scripted participant finishing
(``$FRI_TO_INT[1] == 2``, with ``until_finished``) is the source's clean end
(:class:`~study.devices.base.SourceExhausted`).

Only the KRC is recorded: the remote locks onto the first KRC's address and port (or accepts only
``krc_address``), and what it ignored from other senders or as noise is counted in the sidecar's
``fri`` entry.  A measurement whose joints are not finite gives a frame with status ``missing``
(the row is written with ``valid`` 0).
"""

from __future__ import annotations

import logging
import threading
import time
from functools import cached_property
from typing import Any

import numpy as np

from study.devices.base import DeviceDegraded, FrameStatus, PoseFrame, SourceExhausted
from study.devices.fri.codec import DEFAULT_REMOTE_PORT, FriControl, FriQuality, FriState, MsrData
from study.devices.fri.errors import FriError
from study.devices.fri.native import NativeCycle
from study.devices.fri.native import wanted as native_wanted
from study.devices.fri.remote import FriIntent, FriRemote, Measurement, check_krc_host
from study.errors import DeviceError
from study.protocol import KrlHandshake

__all__ = ["SCRIPT_PHASE_FINISHED", "FriFrame", "FriSource", "FriSourceSpec"]

log = logging.getLogger(__name__)

SCRIPT_PHASE_FINISHED = 2  # $FRI_TO_INT[1] of the virtual KRC
# plain ints for the per-cycle comparisons (an IntEnum member is a slower operand)
_CMD, _OK = int(FriState.CMD), int(FriQuality.OK)
MODES = ("gravity_compensation", "monitor")
_BRIDGE_WAIT_S = 0.005  # how long the bridge's loop may take to notice that the first read wants the socket


class FriFrame(PoseFrame):
    """A ``"flange"`` :class:`~study.devices.base.PoseFrame` of one measurement whose joints (and the status
    they imply) are decoded from the datagram when first read.

    The FRI loop makes one per cycle and queues it; the stage thread, which reads the joints, pays for
    their conversion, so the answer path does not.  The values are those of an eagerly made frame:
    ``joints_rad`` the measured joints as float64, ``status`` OK if every one is finite, else MISSING.

    Attributes
    ----------
    msr : MsrData
        The measurement the frame is of.
    """

    @classmethod
    def of(cls, m: Measurement) -> FriFrame:
        """The frame of measurement ``m`` (its joints not decoded yet)."""
        msr = m.msr
        f = object.__new__(cls)
        # the dataclass's __init__ and frozen __setattr__ are the costly part of a frame made per cycle
        object.__setattr__(
            f,
            "__dict__",
            {
                "frame_number": m.frame_number,
                "host_time_s": m.host_time_s,
                "tool_id": "flange",
                "pose_mm": None,
                "quality": float(msr.quality),
                "device_time_s": float(msr.timestamp_s),
                "msr": msr,
            },
        )
        return f

    @cached_property
    def joints_rad(self) -> np.ndarray:  # type: ignore[override]
        return np.asarray(self.msr.msr_jnt_pos, dtype=float)

    @cached_property
    def joint_values(self) -> list[float]:
        """The measured joints as 7 Python floats (``joints_rad.tolist()``, without the array): what the
        M1 stage computes with."""
        return self.msr.msr_jnt_pos_values()

    @cached_property
    def status(self) -> FrameStatus:  # type: ignore[override]
        return FrameStatus.OK if np.isfinite(self.joints_rad).all() else FrameStatus.MISSING


def _stat_block(msr: MsrData) -> dict[str, float]:
    return {
        "answer_rate": float(msr.answer_rate),
        "latency_ms": float(msr.latency_s) * 1000.0,
        "jitter_ms": float(msr.jitter_s) * 1000.0,
        "miss_rate": float(msr.miss_rate),
        "miss_counter": int(msr.miss_counter),
    }


class FriSource:
    """The robot over FRI as a :class:`~study.devices.base.PoseSource` for kinesthetic recordings.

    Parameters
    ----------
    port : int
        UDP port the remote binds (the KRL program sends there).
    mode : {"gravity_compensation", "monitor"}
    until_finished : bool
        End cleanly when the virtual KRC reports that its scripted participant finished; a real KRL
        program never sets the flag unless told to.
    close_krc : bool
        On close, ask the KRL program to ``friClose`` (ends the virtual KRC's session).
    connect_timeout_s, packet_timeout_s, handshake_timeout_s : float
        How long to wait for the first packet, between packets, and for CMD.
    remote : FriRemote, optional
        An already open remote to use (left open on close).
    krc_address : str, optional
        The KRC's IPv4 address (the protocol's ``robot.krc_address``); only its packets are accepted.
    krl : KrlHandshake, optional
        The KRL program's handshake (the protocol's ``[robot.krl]``; default Stanford's ``FRIControl.src``).
        Without it the remote locks onto the first KRC that sends.  Applied to ``remote`` too.
    native : bool, optional
        Answer from the compiled cycle's thread between :meth:`connect` and :meth:`close`
        (:class:`~study.devices.fri.native.NativeCycle`); False: the Python remote answers in :meth:`read`.
        Default: where the module was built, unless ``STUDY_FRI_NATIVE=0``.
    """

    def __init__(
        self,
        port: int = DEFAULT_REMOTE_PORT,
        *,
        mode: str = "gravity_compensation",
        until_finished: bool = False,
        close_krc: bool = False,
        connect_timeout_s: float = 5.0,
        packet_timeout_s: float = 0.5,
        handshake_timeout_s: float = 5.0,
        remote: FriRemote | None = None,
        krc_address: str | None = None,
        krl: KrlHandshake | None = None,
        native: bool | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode: expected 'gravity_compensation' or 'monitor', got {mode!r}")
        self.mode = mode
        self.until_finished = until_finished
        self.close_krc = close_krc
        self.connect_timeout_s = connect_timeout_s
        self.packet_timeout_s = packet_timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self._own = remote is None
        self.remote = remote or FriRemote(port, krc_host=krc_address, krl=krl)
        if remote is not None and krc_address:
            self.remote.krc_host = check_krc_host(krc_address)
        if remote is not None and krl is not None:
            self.remote.krl = krl
        self.cycle_s: float | None = None
        self.n_missing = 0
        self.min_quality: int | None = None
        self.last_msr: MsrData | None = None
        self._last_frame: int | None = None
        self._start_stale = 0
        self._start_ignored = (0, 0)
        self._pending: BaseException | None = None
        self._last_rx = 0.0
        self._connected = False
        self._bridge: _Bridge | None = None
        #: answer from the native thread (``study.devices.fri.native``) once connected; None: if it is built
        self.native = native_wanted() if native is None else native
        self._native: NativeCycle | None = None

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def description(self) -> str:
        return f"kuka_lwr4plus (FRI 1.x over UDP {self.remote.host}:{self.remote.port})"

    def connect(self) -> None:
        """Bind, wait for the KRC and hand-shake into the mode; FriTimeoutError with a checklist if it does not come."""
        self.remote.open()
        self._start_ignored = (self.remote.counters.n_foreign, self.remote.counters.n_bad_packets)
        try:
            first = self.remote.wait_first(self.connect_timeout_s)
            if self.mode == "gravity_compensation":
                self.remote.intent = FriIntent.GRAVITY_COMPENSATION
                self.remote.pump_until(
                    lambda m: m.state == FriState.CMD and m.control == FriControl.JNT_IMP,
                    self.handshake_timeout_s,
                    self.packet_timeout_s,
                )
            else:
                self.remote.intent = FriIntent.MONITOR
        except BaseException:
            if self._own:
                self.remote.close()
            raise
        self.cycle_s = float(first.msr.desired_msr_sample_time_s) or 0.001
        self._start_stale = self.remote.counters.n_stale_dropped
        self._last_rx = time.monotonic()
        self._connected = True
        # whoever connected (the pipeline, before it starts its capture thread) still has to write the
        # sidecar and start threads: milliseconds in which nobody would answer the KRC, which in CMD
        # costs the cycles that take its quality below OK at the very start of a recording.  The native
        # thread answers from here on; without it a bridge thread answers until the first read.
        if self.native:
            self._native = NativeCycle(
                self.remote,
                end_krl_int=(0, SCRIPT_PHASE_FINISHED) if self.until_finished else None,
                guarding=self.mode == "gravity_compensation",
            ).start()
        else:
            self._bridge = _Bridge(self.remote)

    def frame_of(self, m: Measurement) -> PoseFrame:
        """A ``"flange"`` frame carrying the measured joints (the stage computes the tool tip, eq. (12))."""
        return FriFrame.of(m)

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        """Answer the KRC until a measurement arrives; the frames of every fresh measurement (usually one)."""
        if self._pending is not None:
            raise self._pending
        if self._bridge is not None:
            got = self._end_bridge()
            if got:
                self._last_rx = time.monotonic()
                return self._frames(got)
        exchange = self._native.drain if self._native is not None else self.remote.exchange
        while True:
            got = exchange(min(0.05, self.packet_timeout_s))
            now = time.monotonic()
            if got:
                self._last_rx = now
                return self._frames(got)
            if now - self._last_rx > self.packet_timeout_s:
                note = self.remote.ignored_note()
                raise DeviceError(
                    f"no FRI measurement for {self.packet_timeout_s:g} s (the KRC stopped sending"
                    + (f"; {note}" if note else "")
                    + ")"
                )

    def _frames(self, got: list[Measurement]) -> list[PoseFrame]:
        out: list[PoseFrame] = []
        guiding = self.mode == "gravity_compensation"
        for m in got:
            msr = m.msr
            quality = msr.quality
            if guiding and (quality < _OK or msr.state != _CMD):
                why = (
                    f"quality {FriQuality(msr.quality).name}"
                    if msr.quality < FriQuality.OK
                    else f"state {FriState(msr.state).name}"
                )
                fault = DeviceDegraded(f"the KRC left gravity compensation ({why}) at frame {m.frame_number}")
                if not out:
                    raise fault
                self._pending = fault  # the rows before it are recorded first
                return out
            if self._last_frame is not None:
                self.n_missing += m.frame_number - self._last_frame - 1
            self._last_frame = m.frame_number
            self.last_msr = msr
            if self.min_quality is None or quality < self.min_quality:
                self.min_quality = int(quality)
            out.append(FriFrame.of(m))
            if self.until_finished and msr.krl_int_value(0) == SCRIPT_PHASE_FINISHED:
                self._pending = SourceExhausted("the participant finished")
                return out
        return out

    def connected_meta(self) -> dict[str, Any]:
        """Sidecar entries known once the KRC answered: its FRI rate."""
        assert self.cycle_s is not None
        return {"rate_hz": round(1.0 / self.cycle_s, 3)}

    def sidecar_facts(self) -> dict[str, Any]:
        """The ``fri`` entry of the recording's sidecar (``docs/data-format.md``)."""
        last = self.last_msr
        c = self.remote.counters
        krc = self.remote.krc_address
        return {
            "fri": {
                "n_missing": self.n_missing,
                "n_stale_dropped": c.n_stale_dropped - self._start_stale,
                "n_foreign": c.n_foreign - self._start_ignored[0],
                "n_bad_packets": c.n_bad_packets - self._start_ignored[1],
                "krc_address": f"{krc[0]}:{krc[1]}" if krc is not None else "",
                "min_quality": FriQuality(self.min_quality).name if self.min_quality is not None else "",
                "krc_stat_last": _stat_block(last) if last is not None else {},
                "cycle_ms": float(last.desired_msr_sample_time_s) * 1000.0 if last is not None else None,
            }
        }

    def _end_bridge(self) -> list[Measurement]:
        """Take the FRI loop back from the bridge: the measurements it answered (raises what it failed with)."""
        bridge, self._bridge = self._bridge, None
        assert bridge is not None
        return bridge.stop()

    def close(self) -> None:
        """friStop (back to MON), then optionally friClose; a KRC that is gone is not an error here."""
        if self._native is not None:
            native, self._native = self._native, None
            try:
                native.stop()  # the link's state back to the remote, which leaves command mode below
            except (OverflowError, OSError) as exc:  # read() raised it already, if anyone read
                log.info("the native FRI cycle ended with: %s", exc)
        if self._bridge is not None:
            try:
                self._end_bridge()
            except (FriError, OSError) as exc:  # what close() does next finds out the same
                log.info("the FRI loop before the first read: %s", exc)
        if self._connected:
            self._connected = False
            try:
                self.remote.leave_command_mode(self.close_krc, self.packet_timeout_s)
            except FriError as exc:  # a KRC that is gone is not an error here
                log.info("leaving command mode: %s", exc)
        if self._own:
            self.remote.close()


class _Bridge:
    """Answers the KRC in a thread of its own from the end of :meth:`FriSource.connect` to the first
    :meth:`FriSource.read`, keeping what it received for that read (in order, as a backlog would be).

    The thread inherits the connecting thread's scheduling (``SCHED_FIFO`` where the recording asked for it).
    """

    def __init__(self, remote: FriRemote) -> None:
        self.remote = remote
        self.got: list[Measurement] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fri-bridge", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.got.extend(self.remote.exchange(_BRIDGE_WAIT_S))
        except BaseException as exc:  # handed to the reader, which would have met it
            self.error = exc

    def stop(self) -> list[Measurement]:
        """Stop answering (within one wait) and return the measurements; raises what the loop failed with."""
        self._stop.set()
        self._thread.join()
        if self.error is not None:
            raise self.error
        return self.got


class FriSourceSpec:
    """A picklable recipe for :class:`FriSource` (a recorder process opens its own remote)."""

    def __init__(self, port: int, **kwargs: Any) -> None:
        if "remote" in kwargs:
            raise ValueError("a recorder process opens its own FriRemote; do not pass remote")
        self.port = int(port)
        self.kwargs = kwargs

    def open(self) -> FriSource:
        return FriSource(self.port, **self.kwargs)
