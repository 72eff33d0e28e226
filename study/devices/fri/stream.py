"""Reproduction on the robot: stream a joint trajectory to the KRC in joint position control.

:func:`check_joint_trajectory` is the simulated check that must pass before anything moves: every
sample within the joint limits, every step within the joint velocity limits, and (with an RCM
check) every sample's e_rcm (eq. 17) within the protocol's threshold.  :func:`stream_joint_trajectory`
then performs the handshake to CMD in joint position control, commands one sample per FRI cycle
(linearly interpolated in time when the trajectory's period differs from the cycle), and stops as
soon as the quality drops below OK, the KRC leaves CMD, or the measured configuration's e_rcm
exceeds the threshold.  If the arm is not at the first sample, a cosine ramp at half the velocity
limits brings it there first.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from study.devices.fri.codec import DEFAULT_REMOTE_PORT, FriControl, FriQuality, FriState, MsrData
from study.devices.fri.errors import FriError, FriGuardError
from study.devices.fri.remote import FriIntent, FriRemote, Measurement
from study.devices.scheduling import fifo_scheduling
from study.protocol import KrlHandshake
from study.robot.kinematics import LWR4, POSITION_LIMITS_RAD, VELOCITY_LIMITS_RAD_S
from study.robot.rcm import rcm_distance

__all__ = [
    "StreamSummary",
    "check_joint_trajectory",
    "commanding_problem",
    "rcm_error_function",
    "stream_joint_trajectory",
]

log = logging.getLogger(__name__)


def rcm_error_function(rcm_mm: np.ndarray, tool_length_m: float) -> Callable[[np.ndarray], float]:
    """e_rcm of a configuration (eq. 17): distance (mm) from the RCM to the instrument's shaft line.

    ``e_rcm = |u1 x u2| / |u2|`` with ``u1`` from the RCM to the tool tip and ``u2`` the shaft vector
    (:func:`study.robot.rcm.rcm_distance`).
    """
    model = LWR4(tool_length_m)
    rcm_m = np.asarray(rcm_mm, dtype=float) / 1000.0

    def e_rcm_mm(q: np.ndarray) -> float:
        F = model.flange_pose(q)
        u2 = F[:3, 2]
        return float(rcm_distance(rcm_m, F[:3, 3] + u2 * model.tool_length_m, u2)) * 1000.0

    return e_rcm_mm


def check_joint_trajectory(
    q_rad: np.ndarray,
    period_s: float,
    *,
    position_margin_rad: float = 0.0,
    velocity_fraction: float = 1.0,
    rcm_error_mm: Callable[[np.ndarray], float] | None = None,
    max_rcm_error_mm: float = 5.0,
) -> np.ndarray:
    """Refuse a joint trajectory that the robot must not be sent.

    Parameters
    ----------
    q_rad : array-like, shape (k, 7)
        Joint positions, one row per sample (rad).
    period_s : float
        Time between samples (s).
    position_margin_rad : float
        Keep this far inside the joint limits.
    velocity_fraction : float
        Allow this fraction of each joint's maximum velocity.
    rcm_error_mm : callable, optional
        ``q -> e_rcm`` in mm (:func:`rcm_error_function`).
    max_rcm_error_mm : float

    Returns
    -------
    q : ndarray, shape (k, 7), float

    Raises
    ------
    FriGuardError
        Naming the first offending sample and joint.
    """
    q = np.asarray(q_rad, dtype=float)
    if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 1:
        raise FriGuardError(f"joint trajectory: expected shape (k, 7) in radians, got shape {q.shape}")
    if not period_s > 0:
        raise FriGuardError(f"period_s: expected a positive sample period, got {period_s}")
    if not np.all(np.isfinite(q)):
        i = int(np.argwhere(~np.isfinite(q))[0, 0])
        raise FriGuardError(f"joint trajectory: sample {i} has NaN or inf; refusing to stream")
    limit = POSITION_LIMITS_RAD - position_margin_rad
    over = np.abs(q) > limit
    if np.any(over):
        i, j = (int(v) for v in np.argwhere(over)[0])
        raise FriGuardError(
            f"joint trajectory: sample {i} puts A{j + 1} at {np.degrees(q[i, j]):.1f} deg, beyond its limit "
            f"+-{np.degrees(limit[j]):.1f} deg; refusing to stream (re-plan the reproduction)"
        )
    if len(q) > 1:
        vel = np.abs(np.diff(q, axis=0)) / period_s
        vmax = VELOCITY_LIMITS_RAD_S * velocity_fraction
        over = vel > vmax
        if np.any(over):
            i, j = (int(v) for v in np.argwhere(over)[0])
            raise FriGuardError(
                f"joint trajectory: step {i}->{i + 1} moves A{j + 1} at {np.degrees(vel[i, j]):.1f} deg/s, above "
                f"{np.degrees(vmax[j]):.1f} deg/s; refusing to stream (slow the trajectory down)"
            )
    if rcm_error_mm is not None:
        for i, qi in enumerate(q):
            e = rcm_error_mm(qi)
            if not e <= max_rcm_error_mm:
                raise FriGuardError(
                    f"joint trajectory: sample {i} has e_rcm {e:.2f} mm, above the protocol's {max_rcm_error_mm:g} mm; "
                    "refusing to stream"
                )
    return q


def commanding_problem(measurement: Measurement, control: str) -> str | None:
    """Why a commanded stream must stop at this measurement, or None: the guards every stream shares.

    The KRC left CMD or its quality fell below OK, or it sent a non-finite joint position (the RCM
    guard cannot judge that configuration).

    Parameters
    ----------
    measurement : Measurement
        The newest measurement of a cycle.
    control : str
        The control mode for the message (``"joint position"``, ``"joint impedance"``).
    """
    msr = measurement.msr
    if msr.quality < FriQuality.OK or msr.state != FriState.CMD:
        low = msr.quality < FriQuality.OK
        why = f"quality {FriQuality(msr.quality).name}" if low else f"state {FriState(msr.state).name}"
        return f"stopped: the KRC left {control} control ({why})"
    if not np.isfinite(msr.msr_jnt_pos).all():
        return f"stopped: the KRC sent a non-finite joint position at frame {measurement.frame_number}"
    return None


def _approach(q_from: np.ndarray, q_to: np.ndarray, cycle_s: float) -> np.ndarray:
    """Cosine ramp (n, 7) from ``q_from`` to ``q_to`` at no more than half the velocity limits."""
    d = np.abs(q_to - q_from)
    if np.max(d) < 1e-6:
        return np.zeros((0, 7))
    # peak velocity of a cosine ramp is pi/2 * d / T
    T = max(float(np.max(np.pi / 2 * d / (0.5 * VELOCITY_LIMITS_RAD_S))), 0.2)
    s = np.linspace(0.0, 1.0, int(np.ceil(T / cycle_s)) + 1)
    w = 0.5 - 0.5 * np.cos(np.pi * s)
    return q_from + w[:, None] * (q_to - q_from)


@dataclass
class StreamSummary:
    """What :func:`stream_joint_trajectory` did.

    Attributes
    ----------
    completed : bool
        The whole trajectory was commanded and the KRC went back to MON.
    stop_reason : str
    n_commanded : int
        Command packets that carried a trajectory sample.
    t_s : ndarray, shape (n,)
        KRC time of each measurement while commanding, from the first trajectory sample.
    q_measured_rad, q_commanded_rad : ndarray, shape (n, 7)
        Measured and commanded joints per cycle.
    max_rcm_error_mm : float
        Largest e_rcm of the measured configurations (NaN without an RCM check).
    krc_stat : dict
        The last statistics block.
    """

    completed: bool = False
    stop_reason: str = ""
    n_commanded: int = 0
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q_measured_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    q_commanded_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    max_rcm_error_mm: float = float("nan")
    approach_s: float = 0.0
    krc_stat: dict[str, float] = field(default_factory=dict)


def stream_joint_trajectory(
    q_rad: np.ndarray,
    period_s: float,
    remote_port: int = DEFAULT_REMOTE_PORT,
    *,
    rcm_error_mm: Callable[[np.ndarray], float] | None = None,
    max_rcm_error_mm: float = 5.0,
    position_margin_rad: float = 0.0,
    velocity_fraction: float = 1.0,
    approach: bool = True,
    max_start_offset_rad: float = 1e-3,
    connect_timeout_s: float = 5.0,
    packet_timeout_s: float = 0.5,
    handshake_timeout_s: float = 5.0,
    close_krc: bool = False,
    remote: FriRemote | None = None,
    fifo: bool = False,
    krc_address: str | None = None,
    krl: KrlHandshake | None = None,
) -> StreamSummary:
    """Stream a joint trajectory to the robot in joint position control, guarded.

    Parameters
    ----------
    q_rad : array-like, shape (k, 7)
        The reproduction's joint positions (rad), one row per ``period_s``.
    period_s : float
    remote_port : int
        UDP port the remote binds.
    rcm_error_mm : callable, optional
        ``q -> e_rcm`` (mm); checked on every sample before streaming and on every measurement.
    max_rcm_error_mm : float
        The protocol's ``rcm.max_error_mm``.
    position_margin_rad, velocity_fraction : float
        Guards of :func:`check_joint_trajectory`.
    approach : bool
        Ramp from the measured position to the first sample if they differ by more than
        ``max_start_offset_rad``; without it such a start is refused.
    close_krc : bool
        ``friClose`` at the end (ends the virtual KRC's process).
    remote : FriRemote, optional
        An already open remote (left open); by default one is opened on ``remote_port``.
    fifo : bool
        Run the loop under ``SCHED_FIFO`` while streaming (recommended at a 1 ms cycle).
    krc_address : str, optional
        The KRC's IPv4 address (the protocol's ``robot.krc_address``) for the remote opened here;
        without it the remote locks onto the first KRC that sends.
    krl : KrlHandshake, optional
        The KRL program's handshake (the protocol's ``[robot.krl]``) for the remote opened here.

    Raises
    ------
    FriGuardError
        Before anything is sent, if the trajectory fails the check.
    FriTimeoutError
        If no KRC answers or the handshake to CMD fails.
    """
    q = check_joint_trajectory(
        q_rad,
        period_s,
        position_margin_rad=position_margin_rad,
        velocity_fraction=velocity_fraction,
        rcm_error_mm=rcm_error_mm,
        max_rcm_error_mm=max_rcm_error_mm,
    )
    own = remote is None
    remote = remote or FriRemote(remote_port, krc_host=krc_address, krl=krl)
    remote.open()
    summary = StreamSummary()
    rt = fifo and fifo_scheduling(True)
    try:
        first = remote.wait_first(connect_timeout_s)
        cycle_s = float(first.msr.desired_cmd_sample_time_s) or 0.001
        q_now = np.asarray(first.msr.msr_jnt_pos, dtype=float)
        ramp = np.zeros((0, 7))
        if np.max(np.abs(q_now - q[0])) > max_start_offset_rad:
            if not approach:
                raise FriGuardError(
                    f"the arm is {np.degrees(np.max(np.abs(q_now - q[0]))):.2f} deg from the "
                    "trajectory's first sample; bring it there first (approach=True ramps to it)"
                )
            ramp = _approach(q_now, q[0], cycle_s)
        summary.approach_s = len(ramp) * cycle_s
        t_traj = np.arange(len(q)) * period_s
        T_end = t_traj[-1]
        state: dict = {"t_start": None, "ramp_i": 0, "done": False, "log": []}

        def target(msr: MsrData) -> np.ndarray | None:
            if state["done"]:
                return q[-1]
            if state["ramp_i"] < len(ramp):
                out = ramp[state["ramp_i"]]
                state["ramp_i"] += 1
                return out
            if state["t_start"] is None:
                state["t_start"] = float(msr.timestamp_s)
            t = float(msr.timestamp_s) - state["t_start"]
            if t >= T_end:
                state["done"] = True
                out = q[-1]
            else:
                out = np.array([np.interp(t, t_traj, q[:, j]) for j in range(7)])
            state["log"].append((t, np.asarray(msr.msr_jnt_pos, dtype=float).copy(), out))
            return out

        start_commanded = remote.counters.n_commanded
        remote.joint_target = target
        remote.intent = FriIntent.JOINT_POSITION
        remote.pump_until(
            lambda m: m.state == FriState.CMD and m.control == FriControl.POSITION,
            handshake_timeout_s,
            packet_timeout_s,
        )
        max_e = 0.0 if rcm_error_mm is not None else float("nan")
        last_rx = time.monotonic()
        reason = ""
        settle = 0
        while True:
            got = remote.exchange(min(0.05, packet_timeout_s))
            now = time.monotonic()
            if not got:
                if now - last_rx > packet_timeout_s:
                    reason = f"device lost: no FRI measurement for {packet_timeout_s:g} s"
                    break
                continue
            last_rx = now
            msr = got[-1].msr
            problem = commanding_problem(got[-1], "joint position")
            if problem is not None:
                reason = problem
                break
            if rcm_error_mm is not None and state["t_start"] is not None:
                e = rcm_error_mm(np.asarray(msr.msr_jnt_pos, dtype=float))
                max_e = max(max_e, e)
                if e > max_rcm_error_mm:
                    reason = f"stopped: e_rcm {e:.2f} mm above {max_rcm_error_mm:g} mm"
                    break
            if state["done"]:
                settle += 1
                if settle > 2:
                    summary.completed = True
                    reason = "completed"
                    break
        summary.stop_reason = reason
        summary.max_rcm_error_mm = max_e
        summary.n_commanded = remote.counters.n_commanded - start_commanded
        if state["log"]:
            summary.t_s = np.array([r[0] for r in state["log"]])
            summary.q_measured_rad = np.array([r[1] for r in state["log"]])
            summary.q_commanded_rad = np.array([r[2] for r in state["log"]])
        if remote.last is not None:
            m = remote.last.msr
            summary.krc_stat = {
                "answer_rate": float(m.answer_rate),
                "latency_ms": m.latency_s * 1000.0,
                "jitter_ms": m.jitter_s * 1000.0,
                "miss_counter": int(m.miss_counter),
            }
        remote.joint_target = None
        try:
            remote.leave_command_mode(close_krc, packet_timeout_s)
        except FriError as exc:
            log.info("leaving command mode: %s", exc)
            summary.completed = False if not summary.completed else summary.completed
        log.info("streamed %d samples (%s)", summary.n_commanded, reason)
        return summary
    finally:
        remote.joint_target = None
        if rt:
            fifo_scheduling(False)
        if own:
            remote.close()
