"""Shared control on the robot: :class:`~study.robot.shared.SharedControl` stepped once per FRI cycle.

Inside the remote's ``joint_target`` callback (every cycle, 1 ms) the controller takes one step and
the new joint command goes back to the KRC in the same answer; nothing else runs there.  Operator
inputs (the console, a script, the tracked probe) arrive on a thread-safe queue and are applied by
a worker thread: a via-point's conditioning and feasibility check (tens of ms) run in that thread,
never in the callback, and an accepted change takes effect at the next cycle.

Control: joint impedance with stiffness (KRL scheme ``scheme_joint_impedance``, ``JNTPOS |
JNTSTIFF | JNTDAMP``; the arm follows the command on a spring), or joint position.  The guards are
those of :func:`study.devices.fri.stream.stream_joint_trajectory`: quality below OK or leaving CMD
stops, a non-finite measured joint stops, the measured configuration's e_rcm (eq. 17) above the
protocol's maximum stops.  Before the first step a cosine ramp brings the arm from where it is to
the manual-insertion configuration.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from study.devices.fri.codec import DEFAULT_REMOTE_PORT, FriControl, FriState, MsrData
from study.devices.fri.errors import FriError
from study.devices.fri.remote import DEFAULT_JOINT_STIFFNESS_NM_RAD, FriIntent, FriRemote
from study.devices.fri.stream import _approach, commanding_problem, rcm_error_function
from study.devices.scheduling import fifo_scheduling
from study.protocol import KrlHandshake
from study.robot.control import ExecutionModel
from study.robot.rcm import rcm_distance
from study.robot.shared import OperatorEvent, SharedControl, SharedRun, apply_event, learned_mahalanobis

__all__ = [
    "CONTROL_MODES",
    "SharedFriSummary",
    "run_shared_over_fri",
]

log = logging.getLogger(__name__)

CONTROL_MODES = ("joint_impedance", "joint_position")


@dataclass
class SharedFriSummary:
    """What :func:`run_shared_over_fri` did, one row per commanded cycle.

    Attributes
    ----------
    completed : bool
        The phase reached the end, the arm settled and the KRC went back to MON.
    stop_reason : str
    control_mode : str
        ``joint_impedance`` or ``joint_position``.
    n_commanded : int
    t_s : ndarray, shape (n,)
        The controller's run time of each cycle (s).
    krc_time_s : ndarray, shape (n,)
        The KRC's time stamp of the measurement answered.
    q_measured_rad, q_commanded_rad : ndarray, shape (n, 7)
        The measured joints and the command sent in answer.
    qd_rad_s : ndarray, shape (n, 7)
        The commanded joint velocity of the step.
    phase_s, rate : ndarray, shape (n,)
    desired_mm : ndarray, shape (n, 3)
        The (adapted, blended) desired tip position of the step.
    e_rcm_measured_mm : ndarray, shape (n,)
        Eq. (17) of the measured joints.
    max_rcm_error_mm : float
    approach_s : float
    krc_stat : dict
    events : list of dict
        :meth:`SharedControl.events`.
    shared : dict
        The sidecar's ``shared_control`` object.
    """

    completed: bool = False
    stop_reason: str = ""
    control_mode: str = "joint_impedance"
    n_commanded: int = 0
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    krc_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q_measured_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    q_commanded_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    qd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    phase_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rate: np.ndarray = field(default_factory=lambda: np.zeros(0))
    desired_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    e_rcm_measured_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_rcm_error_mm: float = float("nan")
    approach_s: float = 0.0
    krc_stat: dict[str, float] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    shared: dict[str, Any] = field(default_factory=dict)
    port: int = DEFAULT_REMOTE_PORT
    krc_address: str | None = None

    def to_run(self, control: SharedControl) -> SharedRun:
        """The run as the robot executed it: the measured joints, their tip, e_tra to the desired and e_rcm.

        Write it with :func:`study.robot.runfile.write_run` and ``meta=summary.run_meta()``.
        """
        robot = control.robot
        q = self.q_measured_rad
        n = len(q)
        tip = np.empty((n, 3))
        axis = np.empty((n, 3))
        for i, qi in enumerate(q):
            F = robot.flange_pose(qi)
            axis[i] = F[:3, 2]
            tip[i] = F[:3, 3] + axis[i] * robot.tool_length_m
        tip_mm = tip * 1000.0
        learned, maha = learned_mahalanobis(control.trajectory, self.phase_s, tip_mm)
        return SharedRun(
            t_s=self.t_s,
            q=q,
            qd=self.qd_rad_s,
            tip_mm=tip_mm,
            axis=axis,
            desired_mm=self.desired_mm,
            e_tra_mm=np.linalg.norm(tip_mm - self.desired_mm, axis=1),
            e_rcm_mm=np.asarray(rcm_distance(control.rcm_mm / 1000.0, tip, axis)) * 1000.0 if n else np.zeros(0),
            rcm_mm=control.rcm_mm,
            start=control.start,
            saturated=np.zeros(n, dtype=bool),
            limit_events=list(control.limit_events),
            stopped_reason=None if self.completed else self.stop_reason,
            settings=control.settings,
            tool_length_m=robot.tool_length_m,
            q_cmd=self.q_commanded_rad,
            phase_s=self.phase_s,
            rate=self.rate,
            learned_mm=learned,
            learned_mahalanobis=maha,
            via_points=list(control.via_points),
            holds=list(control.holds),
            shared=self.shared,
            events=self.events,
        )

    def run_meta(self) -> dict[str, Any]:
        """Sidecar keys of the run over FRI: ``target`` and ``execution_model`` of the robot, the control mode."""
        period_s = float(np.median(np.diff(self.krc_time_s))) if len(self.krc_time_s) > 1 else 0.001
        model = ExecutionModel.over_fri(period_s, self.port, self.krc_address)
        out = model.to_json()
        mode = self.control_mode.replace("_", " ")
        krc = f"the KRC at {self.krc_address}" if self.krc_address else "the first KRC that sent"
        out["description"] = (
            f"the robot over FRI in {mode} control: the shared-control follower's joint command, computed online "
            f"once per {period_s * 1e3:g} ms cycle, sent to {krc} (this PC on UDP {self.port}); its servo, latency "
            "and limits are the robot's own, not modelled (on the simulated rig, the virtual KRC's)"
        )
        return {
            "target": "fri",
            "execution_model": out,
            "fri": {
                "control_mode": self.control_mode,
                "completed": self.completed,
                "stop_reason": self.stop_reason,
                "n_commanded": self.n_commanded,
                "max_measured_rcm_error_mm": self.max_rcm_error_mm,
                "approach_s": self.approach_s,
                "krc_stat": self.krc_stat,
            },
        }


class _Operator(threading.Thread):
    """Applies queued operator inputs (and scripted events at their run time) to the controller."""

    def __init__(self, control: SharedControl, inputs: queue.Queue | None, events: Iterable[OperatorEvent]) -> None:
        super().__init__(name="shared-control-operator", daemon=True)
        self.control = control
        self.inputs = inputs
        self.scripted = sorted(events, key=lambda e: e.at_s)
        self.stop = threading.Event()
        self.started_stepping = threading.Event()
        self.error: BaseException | None = None

    def _apply(self, ev: OperatorEvent) -> None:
        apply_event(self.control, ev)

    def run(self) -> None:
        try:
            i = 0
            while not self.stop.is_set():
                if not self.started_stepping.wait(0.01):
                    continue
                while i < len(self.scripted) and self.scripted[i].at_s <= self.control.t_s:
                    self._apply(self.scripted[i])
                    i += 1
                if self.inputs is not None:
                    try:
                        self._apply(self.inputs.get(timeout=0.001))
                    except queue.Empty:
                        pass
                else:
                    time.sleep(0.001)
        except BaseException as exc:  # reported by run_shared_over_fri, never lost in the thread
            self.error = exc


def run_shared_over_fri(
    control: SharedControl,
    remote_port: int = DEFAULT_REMOTE_PORT,
    *,
    inputs: queue.Queue | None = None,
    events: Iterable[OperatorEvent] = (),
    control_mode: str = "joint_impedance",
    stiffness_nm_rad: float = DEFAULT_JOINT_STIFFNESS_NM_RAD,
    max_rcm_error_mm: float = 5.0,
    connect_timeout_s: float = 5.0,
    packet_timeout_s: float = 0.5,
    handshake_timeout_s: float = 5.0,
    close_krc: bool = False,
    fifo: bool = False,
    krc_address: str | None = None,
    krl: KrlHandshake | None = None,
    shared_meta: dict[str, Any] | None = None,
) -> SharedFriSummary:
    """Run a shared-control reproduction on the robot over FRI, one controller step per cycle, guarded.

    Parameters
    ----------
    control : SharedControl
        A fresh controller (phase 0, at the manual-insertion configuration).
    remote_port : int
    inputs : queue.Queue of OperatorEvent, optional
        Operator inputs from any thread (``at_s`` is ignored: applied as they come).
    events : iterable of OperatorEvent
        Scripted inputs applied once the controller's run time reaches their ``at_s``.
    control_mode : {"joint_impedance", "joint_position"}
    stiffness_nm_rad : float
        Joint stiffness in joint impedance.
    max_rcm_error_mm : float
        The protocol's ``rcm.max_error_mm``: the measured e_rcm guard.
    close_krc : bool
        ``friClose`` at the end.
    fifo : bool
        The loop under ``SCHED_FIFO`` where the OS allows it.
    krc_address, krl
        As for :class:`FriRemote`.
    shared_meta : dict, optional
        Keys of the ``shared_control`` object (``condition``, ``gmr``).

    Raises
    ------
    FriTimeoutError
        No KRC answers, or the handshake to CMD fails.
    ValueError
        Unknown ``control_mode``.
    """
    if control_mode not in CONTROL_MODES:
        raise ValueError(f"control_mode must be one of {', '.join(CONTROL_MODES)}, got {control_mode!r}")
    if not (np.isfinite(stiffness_nm_rad) and stiffness_nm_rad > 0):
        raise ValueError(f"stiffness_nm_rad must be > 0 (zero stiffness is hand guiding), got {stiffness_nm_rad}")
    impedance = control_mode == "joint_impedance"
    remote = FriRemote(remote_port, krc_host=krc_address, krl=krl)
    remote.joint_stiffness_nm_rad = np.full(7, float(stiffness_nm_rad))
    e_rcm_of = rcm_error_function(control.rcm_mm, control.robot.tool_length_m)
    summary = SharedFriSummary(control_mode=control_mode, port=int(remote_port), krc_address=krc_address)
    worker = _Operator(control, inputs, events)
    remote.open()
    rt = fifo and fifo_scheduling(True)
    try:
        first = remote.wait_first(connect_timeout_s)
        cycle_s = float(first.msr.desired_cmd_sample_time_s) or 0.001
        if abs(cycle_s - control.settings.period_s) > 1e-6:
            log.warning(
                "the KRC's cycle %.3g ms differs from the controller's period %.3g ms: phase runs at the controller's",
                cycle_s * 1e3,
                control.settings.period_s * 1e3,
            )
        ramp = _approach(np.asarray(first.msr.msr_jnt_pos, dtype=float), control.q.copy(), cycle_s)
        summary.approach_s = len(ramp) * cycle_s
        rows: list[tuple[Any, ...]] = []
        state = {"ramp_i": 0, "last": control.q.copy()}

        def target(msr: MsrData) -> np.ndarray:
            if state["ramp_i"] < len(ramp):
                out = ramp[state["ramp_i"]]
                state["ramp_i"] += 1
                return out
            if control.done:
                return state["last"]
            worker.started_stepping.set()
            q_msr = np.asarray(msr.msr_jnt_pos, dtype=float).copy()
            s = control.step(q_msr)
            state["last"] = s.q_next
            rows.append((s.t_s, float(msr.timestamp_s), q_msr, s.q_next, s.qd, s.phase_s, s.rate, s.desired_mm))
            return s.q_next

        worker.start()
        start_commanded = remote.counters.n_commanded
        remote.joint_target = target
        remote.intent = FriIntent.JOINT_IMPEDANCE if impedance else FriIntent.JOINT_POSITION
        want = FriControl.JNT_IMP if impedance else FriControl.POSITION
        remote.pump_until(
            lambda m: m.state == FriState.CMD and m.control == want, handshake_timeout_s, packet_timeout_s
        )
        max_e = 0.0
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
            problem = commanding_problem(got[-1], control_mode.replace("_", " "))
            if problem is not None:
                reason = problem
                break
            if worker.error is not None:
                reason = f"stopped: an operator input failed ({worker.error!r})"
                break
            if state["ramp_i"] >= len(ramp):
                e = e_rcm_of(np.asarray(msr.msr_jnt_pos, dtype=float))
                max_e = max(max_e, e)
                if e > max_rcm_error_mm:
                    reason = f"stopped: e_rcm {e:.2f} mm above {max_rcm_error_mm:g} mm"
                    break
            if control.done:
                settle += 1
                if settle > 2:
                    summary.completed = True
                    reason = "completed"
                    break
        worker.stop.set()
        worker.join(5.0)
        remote.joint_target = None
        summary.stop_reason = reason
        summary.max_rcm_error_mm = max_e
        summary.n_commanded = remote.counters.n_commanded - start_commanded
        if rows:
            cols = list(zip(*rows, strict=True))
            summary.t_s = np.array(cols[0])
            summary.krc_time_s = np.array(cols[1])
            summary.q_measured_rad = np.array(cols[2])
            summary.q_commanded_rad = np.array(cols[3])
            summary.qd_rad_s = np.array(cols[4])
            summary.phase_s = np.array(cols[5])
            summary.rate = np.array(cols[6])
            summary.desired_mm = np.array(cols[7])
            summary.e_rcm_measured_mm = np.array([e_rcm_of(q) for q in summary.q_measured_rad])
        if remote.last is not None:
            m = remote.last.msr
            summary.krc_stat = {
                "answer_rate": float(m.answer_rate),
                "latency_ms": m.latency_s * 1000.0,
                "jitter_ms": m.jitter_s * 1000.0,
                "miss_counter": int(m.miss_counter),
            }
        try:
            remote.leave_command_mode(close_krc, packet_timeout_s)
        except FriError as exc:
            log.info("leaving command mode: %s", exc)
            summary.completed = False
        summary.events = control.events()
        summary.shared = control.shared_json(**(shared_meta or {}))
        log.info("shared control over FRI: %d cycles commanded (%s)", summary.n_commanded, reason)
        return summary
    finally:
        worker.stop.set()
        remote.joint_target = None
        if rt:
            fifo_scheduling(False)
        remote.close()
