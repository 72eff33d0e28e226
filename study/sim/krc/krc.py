"""The virtual KRC: a KRC2lr with FRI 1.x running the Stanford ``FRIControl`` KRL program.

It sends one ``tFriMsrData`` per cycle (1--10 ms, ``friOpen``) from its own fixed port to the remote
PC, reads the answers and plays the KRL side of the monitor -> command handshake (``docs/fri.md``;
the variables and values are the protocol's ``[robot.krl]``, :class:`study.protocol.KrlHandshake`,
whose defaults are Stanford's):

1. after ``friOpen`` it streams in MON with ``$FRI_TO_INT[16] = 10``;
2. when the remote writes ``$FRI_FRM_INT[16] = 10`` (with the control scheme in ``$FRI_FRM_INT[15]``:
   10 joint position, 30 joint impedance) and the quality is at least OK, ``friStart`` switches to
   CMD and ``$FRI_TO_INT[16] = 20``;
3. ``$FRI_FRM_INT[16] = 20`` calls ``friStop`` (back to MON, 10); 30 or 40 calls ``friClose``
   (``$FRI_TO_INT[16] = 30``, a few last packets, then silence);
4. whenever the quality falls below OK while in CMD the KRC drops to MON by itself.

A command moves the arm only if it echoes (``reflSeqCount``) the measurement of its cycle and arrived
within one cycle of it, before the next measurement left; late, duplicated and stale commands are
counted and ignored.  Before it closes a cycle the KRC reads every answer waiting in its socket and
judges each by when it arrived (the kernel's receive time stamp), not by when the KRC got round to
reading it, so its own stalls are never the remote's misses.  Those stalls are counted apart
(``krc_overruns``: send slots that passed without a measurement); a missed slot advances the
sequence counter and the clock, as one lost packet of a real KRC would, so ``timestamp = (sendSeqCount
- 1) x cycle`` on every packet.  The statistics block and the quality follow :mod:`study.sim.krc.stats`.

Simulator annotations in the KRL user block (a real KRL program is free to use these variables):
``$FRI_TO_INT[1]`` is the scripted participant's phase (0 waiting for gravity compensation,
1 guiding, 2 finished) and ``$FRI_TO_REA[1]`` the script time (s).
"""

from __future__ import annotations

import logging
import math
import select
import signal
import socket
import struct
import sys
import time
from bisect import bisect_left
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.data.jsonio import write_json_atomic
from study.devices.fri.codec import (
    MSR_DATAGRAM_ID,
    MSR_DTYPE,
    MSR_SIZE,
    CmdData,
    CmdFlags,
    FriControl,
    FriPacketError,
    FriQuality,
    FriState,
    MsrData,
    unpack_cmd,
)
from study.protocol import KrlHandshake
from study.robot.kinematics import LWR4
from study.sim.krc.arm import AdmittanceParams, ArmPose, SimulatedArm, initial_configuration
from study.sim.krc.faults import FaultConfig, FaultyLink
from study.sim.krc.stats import CommStats
from study.sim.participant import DemoMotion

__all__ = ["HandScript", "KrcConfig", "VirtualKrc", "missed_slots"]

log = logging.getLogger(__name__)

PHASE_WAITING, PHASE_GUIDING, PHASE_FINISHED = 0, 1, 2
CLOSING_PACKETS = 10
ZERO_STIFFNESS_NM_RAD = 1e-3
KRL_JOINT_STIFFNESS_NM_RAD = (
    1000.0  # what FRIControl.src sets before friStart in joint impedance (not zero: no JNTSTIFF, no hand guiding)
)
# constant blocks of every measurement (read-only: shared by every packet)
_TEMPERATURE = np.full(7, 30.0)
_ZEROS_7 = np.zeros(7)
_ZEROS_12 = np.zeros(12)
_ZEROS_7x7 = np.zeros((7, 7))
for _a in (_TEMPERATURE, _ZEROS_7, _ZEROS_12, _ZEROS_7x7):
    _a.flags.writeable = False
# kernel receive time stamps of the answers (Linux: SO_TIMESTAMPNS = SCM_TIMESTAMPNS = 35, a struct timespec)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35) if sys.platform == "linux" else None
_CMSG_SPACE = socket.CMSG_SPACE(16)
_MSR_SEQ_OFFSET, _MSR_TIMESTAMP_OFFSET = 0, 140  # head.sendSeqCount (u16), intf.timestamp (f32) in tFriMsrData
_JNTPOS, _JNTSTIFF = int(CmdFlags.JNTPOS), int(CmdFlags.JNTSTIFF)  # as ints: an IntFlag operation costs a microsecond
#: the lock-step cycle's wait for its answer when faults are injected (they may swallow or delay an answer; the
#: tests' late answers come after it)
LOCKSTEP_FAULT_TIMEOUT_S = 0.25
#: the wait without injected faults: a remote answers every measurement, so on the simulated clock a cycle is
#: missed only when its remote stalled this long or went away, however busy the machine (a wait for the
#: scheduler must not change what the simulated arm does)
LOCKSTEP_STALL_S = 5.0
STOP_POLL_S = 0.1  # the longest the loop sleeps before it looks at a stop request again
LATE_ECHO_WINDOW = 1000  # an echo of one of the last this many measurements is a late answer; older: stale


def missed_slots(late_s: float, cycle_s: float) -> int:
    """The send slots a measurement leaving ``late_s`` after its tick has missed (the KRC's own overrun).

    Less than a cycle late it keeps its slot (jitter).  Once a whole tick has passed it takes the tick
    nearest to when it leaves, and the slots before that carry no packet.
    """
    if late_s < cycle_s:
        return 0
    return int(late_s / cycle_s + 0.5)


@dataclass(frozen=True)
class KrcConfig:
    """Settings of one virtual KRC run.

    Attributes
    ----------
    remote_host, remote_port : where the measurement packets go (the remote PC).
    krc_port : the fixed port the KRC sends from (0: one the OS picks, fixed for the run).
    cycle_s : the FRI cycle, 1--10 ms (``friOpen``).
    tool_length_m : the instrument length along the flange z axis.
    q_home_rad : (7,) where the arm starts if there is no script.
    rcm_m : (3,) or None: the port the shaft passes through.
    max_seconds : stop after this long (None: until ``friClose`` or SIGTERM).
    linger_s : after falling silent (fault injection), how long the process stays before it exits.
    report_path : JSON report written at exit.
    log_path : TSV of every send slot, written at exit: seq, time, sent (0: lost to a fault or missed by the
        KRC), state, quality, joints, krc_missed (1: a slot the KRC's own overrun left without a packet).
    exit_if_unanswered_s : end the run once no command has arrived for this long after the first one
        (a remote that went away; in lock-step also if none came since the start; None: keep sending).
    lockstep : run on a simulated clock: each cycle starts as soon as the remote has answered the last
        measurement (or after :attr:`lockstep_wait_s` without an answer), and the time stamps, the
        hand script and the arm advance by ``cycle_s`` per cycle.  The packets and the handshake are
        the same; a simulated study runs faster than real time this way.
    lockstep_timeout_s : in lock-step, how long a cycle waits for its answer before it counts as missed
        (None: :data:`LOCKSTEP_FAULT_TIMEOUT_S` with injected faults, else :data:`LOCKSTEP_STALL_S`).
    krl : the KRL program's handshake (the protocol's ``[robot.krl]``; default Stanford's ``FRIControl.src``).
    """

    remote_host: str = "127.0.0.1"
    remote_port: int = 49938
    krc_port: int = 49939
    cycle_s: float = 0.001
    tool_length_m: float = 0.3
    q_home_rad: tuple[float, ...] = (0.0,) * 7
    rcm_m: tuple[float, float, float] | None = None
    max_seconds: float | None = None
    linger_s: float = 0.2
    report_path: Path | None = None
    log_path: Path | None = None
    exit_if_unanswered_s: float | None = None
    faults: FaultConfig = field(default_factory=FaultConfig)
    admittance: AdmittanceParams = field(default_factory=AdmittanceParams)
    lockstep: bool = False
    lockstep_timeout_s: float | None = None
    krl: KrlHandshake = field(default_factory=KrlHandshake)

    @property
    def lockstep_wait_s(self) -> float:
        """How long a lock-step cycle waits for its answer (s of wall time)."""
        if self.lockstep_timeout_s is not None:
            return self.lockstep_timeout_s
        return LOCKSTEP_FAULT_TIMEOUT_S if self.faults.active else LOCKSTEP_STALL_S

    def __post_init__(self) -> None:
        if not 0.001 <= self.cycle_s <= 0.010 + 1e-12:
            raise ValueError(f"cycle_s: the virtual KRC runs a 1-10 ms cycle, got {self.cycle_s * 1000:g} ms")
        if self.krl.state_index == 1:
            raise ValueError(
                "robot.krl.state_index: the virtual KRC writes the simulated participant's phase into "
                "$FRI_TO_INT[1]; put the handshake state in another $FRI_TO_INT (2-16)"
            )
        if self.remote_host not in ("127.0.0.1", "localhost"):
            raise ValueError(
                f"remote_host: the virtual KRC talks over loopback only (127.0.0.1), got {self.remote_host!r}"
            )


class HandScript:
    """The simulated participant's hand during gravity compensation.

    Parameters
    ----------
    motion : DemoMotion
        Where the person wants the tool tip (mm, {B}), from :func:`study.sim.participant.demonstrate`.
    settle_s : float
        After the motion ends the hand holds the last point this long, then the script is finished.
    """

    def __init__(self, motion: DemoMotion, settle_s: float = 0.3) -> None:
        self.motion = motion
        self.settle_s = float(settle_s)
        t = motion.t_s - motion.t_s[0]
        tip_m = motion.tip_mm / 1000.0
        vel_m_s = np.gradient(tip_m, t, axis=0) if len(t) > 1 else np.zeros_like(tip_m)
        self._start_m = tip_m[0]
        # the lookup and the interpolation run every cycle: on lists of floats (the arithmetic of the array rows)
        self._t_list = t.tolist()
        self._tip_rows = [tuple(row) for row in tip_m.tolist()]
        self._vel_rows = [tuple(row) for row in vel_m_s.tolist()]

    @property
    def start_m(self) -> np.ndarray:
        return self._start_m.copy()

    @property
    def duration_s(self) -> float:
        return self._t_list[-1]

    def target(self, t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Hand target position (3 floats, m) and velocity (3 floats, m/s) at script time ``t_s``."""
        times = self._t_list
        end = times[-1]
        t = min(max(t_s, 0.0), end)
        i = bisect_left(times, t)  # == np.searchsorted of the times
        if i <= 0:
            return self._tip_rows[0], self._vel_rows[0]
        if i >= len(times):
            return self._tip_rows[-1], (0.0, 0.0, 0.0)
        w = (t - times[i - 1]) / (times[i] - times[i - 1])
        u = 1 - w
        (ax, ay, az), (bx, by, bz) = self._tip_rows[i - 1], self._tip_rows[i]
        p = (u * ax + w * bx, u * ay + w * by, u * az + w * bz)
        if t_s >= end:
            return p, (0.0, 0.0, 0.0)
        (ax, ay, az), (bx, by, bz) = self._vel_rows[i - 1], self._vel_rows[i]
        return p, (u * ax + w * bx, u * ay + w * by, u * az + w * bz)

    def phase(self, t_s: float) -> int:
        return PHASE_FINISHED if t_s >= self.duration_s + self.settle_s else PHASE_GUIDING


def _msr_offset(name: str) -> int:
    """Byte offset of a ``tFriMsrData`` field (the codec's layout)."""
    return MSR_DTYPE.fields[name][1]


# the fields of the measurement that change from cycle to cycle, each group one struct at its offset (struct's
# "f" rounds a float to float32 as numpy's cast does)
_HEAD = struct.Struct("<2H")  # head.sendSeqCount, reflSeqCount
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")
# intf.timestamp, state, quality, desiredMsrSampleTime, desiredCmdSampleTime, safetyLimits, the intf.stat block
# (answerRate, latency, jitter, missRate, missCounter), robot.power, control, error, warning
_INTF = struct.Struct("<f2H3f4fI4H")
_DATA = struct.Struct("<45f")  # data.msrJntPos, msrCartPos, cmdJntPos, cmdJntPosFriOffset, cmdCartPos
_FT_JACOBIAN = struct.Struct("<48f")  # data.estExtTcpFT, data.jacobian
_KRL_REAL_AT, _KRL_INT_AT, _INTF_AT = _msr_offset("krl_real"), _msr_offset("krl_int"), _msr_offset("timestamp_s")
_DATA_AT, _FT_AT = _msr_offset("msr_jnt_pos"), _msr_offset("est_ext_tcp_ft")
assert _msr_offset("temperature") == _INTF_AT + _INTF.size and _msr_offset("jacobian") == _FT_AT + 24
assert _msr_offset("cmd_cart_pos_fri_offset") == _DATA_AT + _DATA.size
_NO_TORQUES = (0.0, 0.0, 0.0)  # the moments of estExtTcpFT


class MeasurementDatagram:
    """The virtual KRC's measurement datagram, kept in one buffer and rewritten in place each cycle.

    The same bytes as :func:`~study.devices.fri.codec.pack_msr` of :meth:`VirtualKrc.measurement`
    (the tests compare the two every cycle of a demonstration) without building a
    :class:`~study.devices.fri.codec.MsrData` and its arrays: the blocks that never change (sizes,
    temperatures, the zero torques and mass matrix) are written once, the rest with a few precompiled
    structs at their offsets (:meth:`VirtualKrc.measurement_datagram`).  The virtual KRC's
    values are bounded (joints within their limits, the hand's force capped), so the float32
    overflow checks of :func:`pack_msr` have nothing to find here.

    Parameters
    ----------
    cycle_s : float
    handshake_index : int
        The ``$FRI_TO_INT`` (1--16) that carries the KRL handshake state.
    """

    def __init__(self, cycle_s: float, handshake_index: int) -> None:
        self.buffer = bytearray(MSR_SIZE)
        rec = np.frombuffer(self.buffer, MSR_DTYPE, 1)[0]
        rec["packet_size"] = MSR_SIZE
        rec["datagram_id"] = MSR_DATAGRAM_ID
        rec["temperature"] = _TEMPERATURE
        self.cycle_s = cycle_s
        self.handshake_at = _KRL_INT_AT + 4 * (handshake_index - 1)


class VirtualKrc:
    """One virtual KRC: socket, state machine, arm and statistics.

    Parameters
    ----------
    config : KrcConfig
    script : HandScript or None
        The hand that guides the arm in gravity compensation; the arm starts with the tip on the
        script's first point and the shaft through the RCM.
    """

    def __init__(self, config: KrcConfig, script: HandScript | None = None) -> None:
        self.config = config
        self.script = script
        self.model = LWR4(config.tool_length_m)
        rcm = None if config.rcm_m is None else np.asarray(config.rcm_m, dtype=float)
        q0 = np.asarray(config.q_home_rad, dtype=float)
        if script is not None:
            q0 = initial_configuration(self.model, q0, script.start_m, rcm)
        self.arm = SimulatedArm(self.model, q0, rcm, config.admittance)
        self.stats = CommStats(config.cycle_s)
        self.krl = config.krl
        self._scheme_to_ctrl = {
            self.krl.scheme_joint_position: FriControl.POSITION,
            self.krl.scheme_cartesian_impedance: FriControl.CART_IMP,
            self.krl.scheme_joint_impedance: FriControl.JNT_IMP,
        }
        self._min_quality = FriQuality[self.krl.min_quality]
        self.state = FriState.MON
        self.handshake = self.krl.state_mon
        self.control = FriControl.POSITION
        self.q_krl = self.arm.q_floats  # the KRL-commanded position (cmdJntPos), 7 floats (rad)
        self.q_cmd = self.arm.q_floats  # cmdJntPos + cmdJntPosFriOffset
        self.script_t = 0.0
        self.phase = PHASE_WAITING
        self.transitions: list[dict[str, Any]] = []
        self.counters = dict(
            n_sent=0,
            n_cmd_received=0,
            n_cmd_in_time=0,
            n_cmd_late=0,
            n_cmd_stale=0,
            n_cmd_duplicate=0,
            n_cmd_bad=0,
            n_cmd_applied=0,
            n_cmd_for_reordered=0,
            n_cycles_cmd=0,
            krc_overrun_events=0,
        )
        self.krc_late_max_s = 0.0  # the latest a send left after its tick (s)
        self.krc_clock_lag_s = 0.0  # how far the KRC's clock (its time stamps) is behind the wall clock (s)
        self.arrival_clock = "read"  # "kernel" once SO_TIMESTAMPNS time stamps arrive
        # the running cycle: its measurement's sequence number, when it left, and its answer so far
        self._cycle_seq: int | None = None
        self._cycle_sent_at = 0.0
        self._answered = False
        self._latency: float | None = None
        self._fresh_cmd: CmdData | None = None  # the in-time answer of the running cycle
        self._last_request_cmd: CmdData | None = None
        self._last_answer_at: float | None = None
        self.min_quality_in_cmd: int | None = None
        self._stop = False
        self._closing = 0
        self._log: list[tuple] = []
        self.sock: socket.socket | None = None
        self.link: FaultyLink | None = None
        # the socket (registered by open), asked before each read: an empty socket's read raises, which costs
        # several times a poll
        self._waiting = select.poll()
        self._datagram = MeasurementDatagram(config.cycle_s, self.krl.state_index)
        self._flange_of: tuple[ArmPose, list[float], list[float]] | None = None  # _flange's, for one pose

    # --- the KRL program ---------------------------------------------------------------------------
    def _transition(self, t: float, new: FriState, reason: str) -> None:
        self.transitions.append({"t_s": round(t, 6), "from": self.state.name, "to": new.name, "reason": reason})
        log.info("KRC %s -> %s at %.3f s (%s)", self.state.name, new.name, t, reason)
        self.state = new

    def _krl_step(self, t: float, cmd: CmdData | None) -> None:
        krl = self.krl
        quality = self.stats.quality
        request = cmd.values("krl_int")[krl.request_index - 1] if cmd is not None else 0
        if self._closing:
            return
        if request in krl.request_close:
            if self.state is FriState.CMD:
                self._transition(t, FriState.MON, "friClose requested by the remote")
            self.handshake = krl.state_closed
            self._closing = 1
            return
        if self.state is FriState.CMD:
            if quality < self._min_quality:
                self._transition(t, FriState.MON, f"quality {quality.name} below {self._min_quality.name}")
                self.handshake = krl.state_mon
            elif request == krl.request_stop:
                self._transition(t, FriState.MON, "friStop requested by the remote")
                self.handshake = krl.state_mon
        elif self.state is FriState.MON and request == krl.request_start and quality >= self._min_quality:
            assert cmd is not None
            ctrl = self._scheme_to_ctrl.get(cmd.values("krl_int")[krl.scheme_index - 1])
            if ctrl is None or ctrl is FriControl.CART_IMP:
                return  # the virtual KRC implements joint position and joint impedance only
            self.control = ctrl
            self.q_krl = self.q_cmd = self.arm.q_floats
            self._transition(t, FriState.CMD, f"friStart ({ctrl.name})")
            self.handshake = krl.state_cmd

    def _arm_step(self, cmd: CmdData | None) -> None:
        dt = self.config.cycle_s
        if self.state is not FriState.CMD:
            self.arm.hold(dt)
            self.q_krl = self.q_cmd = self.arm.q_floats
            return
        self.counters["n_cycles_cmd"] += 1
        q = self.stats.quality
        self.min_quality_in_cmd = int(q) if self.min_quality_in_cmd is None else min(self.min_quality_in_cmd, int(q))
        if cmd is None:
            self.arm.hold(dt)  # no fresh command this cycle: never move on stale data
            return
        self.counters["n_cmd_applied"] += 1
        flags = int(cmd.cmd_flags)
        if flags & _JNTPOS:
            self.q_cmd = cmd.values("jnt_pos")
        # without JNTSTIFF the KRL program's joint stiffness stays in force (it is not zero)
        gravity_comp = (
            self.control is FriControl.JNT_IMP
            and bool(flags & _JNTSTIFF)
            and all(abs(k) < ZERO_STIFFNESS_NM_RAD for k in cmd.values("jnt_stiffness"))
        )
        if gravity_comp:
            if self.script is None:
                self.arm.hold(dt)
                return
            self.phase = self.script.phase(self.script_t)
            p, v = self.script.target(self.script_t)
            self.arm.guide(p, v, dt)
            self.script_t += dt
        elif all(math.isfinite(x) for x in self.q_cmd):
            self.arm.follow(self.q_cmd, dt)

    # --- packets ------------------------------------------------------------------------------------
    def _flange(self) -> tuple[list[float], list[float]]:
        """The flange frame (12 floats: ``msrCartPos``, rotation and position (m) row by row) and Jacobian
        (42 floats: rows X Y Z RZ RY RX, friComm.h order), computed once per pose of the arm."""
        pose = self.arm.pose()  # one forward-kinematics pass, reused by the next cycle's arm step
        if self._flange_of is None or self._flange_of[0] is not pose:
            L = self.model.tool_length_m
            (tx, ty, tz), (ax, ay, az) = pose.tip, pose.axis
            r = pose.rotation
            frame = [r[0], r[1], r[2], tx - ax * L, r[3], r[4], r[5], ty - ay * L, r[6], r[7], r[8], tz - az * L]
            # z_i x (f - p_i) = z_i x (X - p_i) - L z_i x a: from the tip Jacobian the arm keeps for its next
            # step (a matrix product, for BLAS's rounding)
            top = (pose.tip_jacobian - L * (pose.axis_cross @ pose.axes_t)).ravel().tolist()
            axes = pose.axes
            self._flange_of = (pose, frame, [*top, *axes[2::3], *axes[1::3], *axes[0::3]])
        return self._flange_of[1], self._flange_of[2]

    def measurement(self, seq: int, refl: int, t: float) -> MsrData:
        """This cycle's measurement as a :class:`MsrData` (what :meth:`measurement_datagram` encodes)."""
        frame_floats, jacobian = self._flange()
        frame = np.array(frame_floats)
        krl_int = np.zeros(16, dtype=np.int64)
        krl_int[0] = self.phase
        krl_int[self.krl.state_index - 1] = self.handshake
        krl_real = np.zeros(16)
        krl_real[0] = self.script_t
        ft = np.zeros(6)
        ft[:3] = self.arm.hand_force
        s = self.stats
        return MsrData(
            send_seq=seq,
            refl_seq=refl,
            krl_real=krl_real,
            krl_int=krl_int,
            timestamp_s=t,
            state=int(self.state),
            quality=int(s.quality),
            desired_msr_sample_time_s=self.config.cycle_s,
            desired_cmd_sample_time_s=self.config.cycle_s,
            answer_rate=s.answer_rate,
            latency_s=s.latency_s,
            jitter_s=s.jitter_s,
            miss_rate=s.miss_rate,
            miss_counter=s.miss_counter,
            power=0x7F,
            control=int(self.control),
            temperature=_TEMPERATURE,
            msr_jnt_pos=self.arm.q,
            msr_cart_pos=frame,
            cmd_jnt_pos=np.array(self.q_krl),
            cmd_jnt_pos_fri_offset=np.array(self.q_cmd) - np.array(self.q_krl),
            cmd_cart_pos=frame.copy(),
            cmd_cart_pos_fri_offset=_ZEROS_12,
            msr_jnt_trq=_ZEROS_7,
            est_ext_jnt_trq=_ZEROS_7,
            est_ext_tcp_ft=ft,
            jacobian=np.array(jacobian).reshape(6, 7),
            mass_matrix=_ZEROS_7x7,
            gravity=_ZEROS_7,
        )

    def measurement_datagram(self, seq: int, refl: int, t: float) -> bytes:
        """This cycle's measurement on the wire: ``pack_msr(self.measurement(seq, refl, t))``, written in place."""
        frame, jacobian = self._flange()
        d = self._datagram
        buf = d.buffer
        s = self.stats
        _HEAD.pack_into(buf, 0, seq & 0xFFFF, refl & 0xFFFF)
        _F32.pack_into(buf, _KRL_REAL_AT, self.script_t)
        _I32.pack_into(buf, _KRL_INT_AT, self.phase)
        _I32.pack_into(buf, d.handshake_at, self.handshake)
        _INTF.pack_into(
            buf,
            _INTF_AT,
            t,
            int(self.state) & 0xFFFF,
            int(s.quality) & 0xFFFF,
            d.cycle_s,
            d.cycle_s,
            0.0,
            s.answer_rate,
            s.latency_s,
            s.jitter_s,
            s.miss_rate,
            s.miss_counter,
            0x7F,
            int(self.control) & 0xFFFF,
            0,
            0,
        )
        q_krl = self.q_krl
        offset = [c - k for c, k in zip(self.q_cmd, q_krl)]
        _DATA.pack_into(buf, _DATA_AT, *self.arm.q_floats, *frame, *q_krl, *offset, *frame)
        _FT_JACOBIAN.pack_into(buf, _FT_AT, *self.arm.hand_force_floats, *_NO_TORQUES, *jacobian)
        return bytes(buf)

    # --- the loop -----------------------------------------------------------------------------------
    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.config.krc_port))
        self.sock.setblocking(False)
        if _SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError as exc:  # then the read time is the arrival time (docs/fri.md)
                log.warning("no kernel receive time stamps (%s): answers are timed when read", exc)
        self.link = FaultyLink(self.sock, ("127.0.0.1", self.config.remote_port), self.config.faults)
        self._waiting.register(self.sock, select.POLLIN)

    @property
    def port(self) -> int:
        assert self.sock is not None
        return self.sock.getsockname()[1]

    def request_stop(self, *_: Any) -> None:
        self._stop = True

    def _drain(self, now: float) -> None:
        """Read every datagram waiting in the socket, each stamped with when the kernel received it."""
        sock, link = self.sock, self.link
        assert sock is not None and link is not None
        offset = None
        waiting = self._waiting.poll
        while waiting(0):
            try:
                data, ancillary, _, _ = sock.recvmsg(2048, _CMSG_SPACE)
            except OSError:
                break  # nothing after all, or ICMP errors from a remote that went away
            t_arr = now
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                    if offset is None:
                        offset = time.time() - time.monotonic()  # CLOCK_REALTIME stamps on the monotonic clock
                    sec, nsec = struct.unpack_from("qq", payload)
                    t_arr = min(now, sec + nsec * 1e-9 - offset)
                    self.arrival_clock = "kernel"
            link.receive(data, t_arr)

    def _take_answers(self, now: float) -> None:
        """Judge every answer that has arrived by ``now`` (fault delays applied) by its arrival time."""
        link = self.link
        assert link is not None
        budget = self.config.lockstep_wait_s if self.config.lockstep else self.config.cycle_s
        c = self.counters
        for t_arr, data in link.due(now):
            c["n_cmd_received"] += 1
            try:
                cmd = unpack_cmd(data)
            except FriPacketError as exc:
                c["n_cmd_bad"] += 1
                log.debug("ignored a bad command packet: %s", exc)
                continue
            if cmd.refl_seq in link.reordered_seqs:
                c["n_cmd_for_reordered"] += 1
            seq = self._cycle_seq
            back = None if seq is None else (seq - cmd.refl_seq) & 0xFFFF
            if back == 0:
                if self._answered:
                    c["n_cmd_duplicate"] += 1
                elif t_arr - self._cycle_sent_at <= budget:
                    self._answered = True
                    self._latency = max(0.0, t_arr - self._cycle_sent_at)
                    self._last_answer_at = t_arr
                    self._fresh_cmd = cmd
                    self._last_request_cmd = cmd
                    c["n_cmd_in_time"] += 1
                else:
                    c["n_cmd_late"] += 1  # the answer to this cycle, but more than a cycle after its measurement
            elif back is not None and back <= LATE_ECHO_WINDOW:
                c["n_cmd_late"] += 1  # arrived after the next measurement left
            else:
                c["n_cmd_stale"] += 1  # echoes no measurement this KRC sent lately

    def run(self) -> dict[str, Any]:
        """Run until ``friClose``, ``max_seconds`` or :meth:`request_stop`; returns the report."""
        if self.sock is None:
            self.open()
        cfg = self.config
        link = self.link
        sock = self.sock
        assert link is not None and sock is not None
        cycle = cfg.cycle_s
        t0 = time.monotonic()
        next_send = t0  # the tick of the next send slot (lock-step: when the running cycle gives up waiting)
        slot = 0  # the next send slot: its measurement carries sendSeqCount slot + 1 and timestamp slot x cycle
        ended_at = None
        while not self._stop:
            now = time.monotonic()
            if cfg.lockstep and self._answered:
                next_send = now  # simulated clock: the answer is in, the next cycle starts now
            if now < next_send:
                due = link.next_due()
                wake = next_send if due is None else min(next_send, due)
                # at most STOP_POLL_S at a time: a stop request (SIGTERM) is seen while a lock-step cycle waits
                r, _, _ = select.select([sock], [], [], min(max(0.0, wake - now), STOP_POLL_S))
                now = time.monotonic()
                if r:
                    self._drain(now)
                self._take_answers(now)
                continue
            # the cycle ends: first every answer that reached the socket, whenever this loop got to run
            self._drain(now)
            self._take_answers(now)
            if self._cycle_seq is not None:
                latency = self._latency
                if cfg.lockstep and latency is not None:
                    # the simulated cycle waited for this answer, so it arrived within the cycle
                    latency = min(latency, 0.5 * cycle)
                self.stats.close_cycle(self._answered, latency)
            fresh_cmd = self._fresh_cmd
            last_request_cmd = self._last_request_cmd
            self._krl_step(slot * cycle, last_request_cmd if fresh_cmd is None else fresh_cmd)
            self._arm_step(fresh_cmd)
            if self._closing:
                self._closing += 1
            t = slot * cycle
            seq = (slot + 1) & 0xFFFF
            refl = (
                fresh_cmd.send_seq if fresh_cmd is not None else (last_request_cmd.send_seq if last_request_cmd else 0)
            )
            quality = int(self.stats.quality)  # as measured, before a missed slot below counts
            datagram = self.measurement_datagram(seq, refl, t)
            if not cfg.lockstep:
                # which tick this send takes is decided the moment it leaves, so that a stall anywhere in the
                # cycle's work is the KRC's own overrun
                late = time.monotonic() - next_send
                self.krc_late_max_s = max(self.krc_late_max_s, late)
                missed = missed_slots(late, cycle)
                if missed:
                    # those ticks passed without a measurement: the sequence counter and the clock move past
                    # them (as past a lost packet), and the tick restarts from this send
                    self.stats.note_krc_overrun(missed)
                    self.counters["krc_overrun_events"] += 1
                    if cfg.log_path is not None:
                        q = self.arm.q_floats
                        for k in range(slot, slot + missed):
                            row = ((k + 1) & 0xFFFF, k * cycle, 0, int(self.state), int(self.stats.quality), *q, 1)
                            self._log.append(row)
                    slot += missed
                    t = slot * cycle
                    seq = (slot + 1) & 0xFFFF
                    patched = bytearray(datagram)
                    struct.pack_into("<H", patched, _MSR_SEQ_OFFSET, seq)
                    struct.pack_into("<f", patched, _MSR_TIMESTAMP_OFFSET, t)
                    datagram = bytes(patched)
                    next_send = time.monotonic()
            sent = link.send_msr(datagram, seq, t)
            sent_at = time.monotonic()  # after sendto: a stall of this process never makes the remote look late
            self._cycle_seq, self._cycle_sent_at = seq, sent_at
            self._answered, self._latency, self._fresh_cmd = False, None, None
            slot += 1
            if sent:
                self.counters["n_sent"] += 1
            if cfg.log_path is not None:
                self._log.append((seq, t, int(sent), int(self.state), quality, *self.arm.q_floats, 0))
            if cfg.lockstep:
                next_send = sent_at + cfg.lockstep_wait_s
            else:
                # the next tick, but never less than half a cycle after this send: the remote always has
                # that long to answer a measurement the KRC sent late (the KRC's clock falls behind instead)
                next_send = max(next_send + cycle, sent_at + 0.5 * cycle)
                self.krc_clock_lag_s = (sent_at - t0) - t
            stall = link.stall_after_send() if sent else 0.0
            if stall:
                time.sleep(stall)  # fault injection: the KRC's own loop blocks, the answers queue in its socket
            if self._closing > CLOSING_PACKETS:
                break  # friClose: the last packets said so, the KRC falls silent
            if link.silent:
                ended_at = now if ended_at is None else ended_at
                if now - ended_at >= cfg.linger_s:
                    break
            if cfg.max_seconds is not None and t >= cfg.max_seconds:
                break
            if cfg.exit_if_unanswered_s is not None:
                # in lock-step a KRC whose remote never answered has nothing to wait for either
                since = self._last_answer_at
                if since is None and cfg.lockstep:
                    since = t0
                if since is not None and time.monotonic() - since > cfg.exit_if_unanswered_s:
                    log.info("no command for %.1f s: the remote is gone, ending", cfg.exit_if_unanswered_s)
                    break
        return self.finish(time.monotonic() - t0)

    def finish(self, run_s: float) -> dict[str, Any]:
        """Close the socket, write the report and the log; returns the report."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        lat = np.array(self.stats.latencies_s) * 1000.0
        s = self.stats
        link = self.link
        report = {
            "cycle_ms": self.config.cycle_s * 1000.0,
            "run_s": run_s,
            "n_cycles": s.n_cycles,
            "n_answered_in_time": s.n_answered,
            "answer_rate": s.n_answered / s.n_cycles if s.n_cycles else 0.0,
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "latency_ms_max": float(lat.max()) if lat.size else None,
            "jitter_ms_window_last": s.jitter_s * 1000.0,
            "miss_counter": s.miss_counter,
            "quality_last": FriQuality(s.quality).name,
            "min_quality_in_cmd": None if self.min_quality_in_cmd is None else FriQuality(self.min_quality_in_cmd).name,
            "transitions": self.transitions,
            "closed": self._closing > 0,
            "q_final_rad": self.arm.q.tolist(),
            "n_velocity_limited": self.arm.n_velocity_limited,
            "n_position_limited": self.arm.n_position_limited,
            "script_t_s": self.script_t,
            "phase": self.phase,
            **self.counters,
            "n_cmd_late_or_stale": self.counters["n_cmd_late"] + self.counters["n_cmd_stale"],
            "krc_overruns": s.krc_overruns,
            "krc_late_max_ms": self.krc_late_max_s * 1000.0,
            "krc_clock_lag_ms": self.krc_clock_lag_s * 1000.0,
            "arrival_clock": self.arrival_clock,
            "faults": {
                **asdict(self.config.faults),
                "n_msr_dropped": link.n_msr_dropped if link else 0,
                "n_cmd_dropped": link.n_cmd_dropped if link else 0,
                "n_cmd_delayed": link.n_cmd_delayed if link else 0,
                "n_msr_reordered": len(link.reordered_seqs) if link else 0,
                "n_msr_suppressed": link.n_msr_suppressed if link else 0,
                "n_krc_stalls": link.n_krc_stalls if link else 0,
            },
        }
        # jitter over the whole run, as the KRC's window computes it, summarised by its maximum
        if lat.size >= 2:
            w = self.stats.window
            spans = [lat[i : i + w].max() - lat[i : i + w].min() for i in range(0, max(1, lat.size - w + 1), w)]
            report["jitter_ms_window_max"] = float(max(spans))
            report["jitter_ms_window_median"] = float(np.median(spans))
        if self.config.log_path is not None:
            header = "seq\tt_s\tsent\tstate\tquality\t" + "\t".join(f"q{i}_rad" for i in range(1, 8)) + "\tkrc_missed"
            arr = np.array(self._log, dtype=float).reshape(-1, 13)
            np.savetxt(self.config.log_path, arr, delimiter="\t", header=header, comments="", fmt="%.9g")
        if self.config.report_path is not None:
            write_json_atomic(self.config.report_path, report)
        return report


def install_signal_handlers(krc: VirtualKrc) -> None:
    """SIGTERM and SIGINT end the loop cleanly (the report is still written)."""
    signal.signal(signal.SIGTERM, krc.request_stop)
    signal.signal(signal.SIGINT, krc.request_stop)
