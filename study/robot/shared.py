"""Shared control during reproduction: a phase-based follower of the learned trajectory that the
operator adjusts online (via-points, hold, resume, undo), under the RCM (eqs. 12-15).

Time along the learned X_d is a phase ``phi`` (s, on the trajectory's own time axis) advanced by a
rate ``r`` in [0, 1] every control period, ``phi += r T``.  A hold ramps ``r`` to 0 and a resume
back to 1 over ``hold_ramp_s`` of run time with the quintic smoothstep
``s(u) = 10 u^3 - 15 u^4 + 6 u^5`` (C2), so the commanded tip velocity ``Xdot_d = D'(phi) r`` stays
continuous.

The desired position ``D(phi)`` is the not-a-knot cubic spline of the current adapted mean on
``trajectory.t_s`` (the spline :func:`study.robot.control.resample_desired` uses).  A via-point
conditions the learned distribution (:func:`study.learning.condition_on_via_points`, on every
accepted via-point at once) and the new mean ``S`` is blended in from the current phase ``phi_0``
over ``blend_s`` of phase::

    D_new(phi) = D_old(phi) + w(phi) (S(phi) - D_old(phi)),   w = s((phi - phi_0) / blend_s)

so that position and velocity (and acceleration) are continuous; blends started while another is
under way nest (``D_old`` is then itself a blend).  Before a change is accepted, the new mean is
checked along the stretch where it differs from the current one (> 1e-3 mm): the RCM-constrained
inverse kinematics (:func:`study.robot.rcm.solve_rcm_ik`, reach, insertion depth, joint position
limits) every ~20 ms of phase, warm-started in sequence from the current joints, and the joint
rates between consecutive solutions against the velocity limits.  A refused change leaves
everything as it was and says why (:class:`ViaPointRecord`).

The operator inputs may come from any thread; the (slow) check runs in the caller's thread and an
accepted change takes effect at the next :meth:`SharedControl.step`, so the control loop itself
only evaluates a few cubic polynomials and :func:`study.robot.control.control_step`.
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from study.learning.adapt import check_trajectory
from study.robot.control import (
    DEFAULT_TOOL_LENGTH_M,
    MAX_REPRODUCTION_S,
    ControllerSettings,
    ReproductionRun,
    control_step,
)
from study.robot.errors import ReproductionError
from study.robot.kinematics import LWR4, chain_state
from study.robot.rcm import RcmStatus, rcm_distance, solve_rcm_ik

__all__ = [
    "OPERATOR_EVENT_KINDS",
    "OperatorEvent",
    "SharedControl",
    "SharedRun",
    "SharedStep",
    "ViaPointRecord",
    "apply_event",
    "learned_mahalanobis",
    "reproduce_shared",
    "shared_run_from_steps",
    "smoothstep5",
]

log = logging.getLogger(__name__)

OPERATOR_EVENT_KINDS = ("via_point", "hold", "resume", "undo")
#: samples of the new mean that differ from the current one by more than this are checked (mm)
CHANGED_MM = 1e-3
#: phase spacing of the feasibility check along the changed stretch (s)
CHECK_SPACING_S = 0.02
#: the shortest blend when an accepted change is picked up late (close to its via-point), s of phase
MIN_BLEND_S = 0.05
#: the run is done once the phase is at the end and the tip is this close to X_d(end) (mm) ...
SETTLED_MM = 0.01
#: ... or this long after the phase reached the end (s)
SETTLE_MAX_S = 0.5

Conditioner = Callable[..., tuple[np.ndarray, np.ndarray]]


def smoothstep5(u: float) -> tuple[float, float]:
    """The quintic smoothstep ``s(u) = 10 u^3 - 15 u^4 + 6 u^5`` on [0, 1] (clamped) and ``ds/du``.

    ``s`` and its first two derivatives are 0 at u = 0 and (1, 0, 0) at u = 1: a C2 ramp.
    """
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    u2 = u * u
    return u2 * u * (10.0 + u * (-15.0 + 6.0 * u)), 30.0 * u2 * (1.0 - u) * (1.0 - u)


@dataclass
class ViaPointRecord:
    """One via-point request, accepted or refused (``via_points`` of the sidecar, docs/data-format.md).

    Attributes
    ----------
    seq : int
        1, 2, ... in the order of the requests.
    added_at_s : float
        Run time of the request (s).
    t_s : float
        Its phase on X_d's time axis (s).
    point_mm : tuple of 3 float
        The via-point in {B} (mm).
    sd_mm : float
        Its tolerance / standard deviation (mm).
    source : str
        ``console``, ``simulated_operator``, ``script`` or ``probe``.
    accepted : bool
    reason : str or None
        Why it was refused (None when accepted).
    undone_at_s : float or None
        Run time of the undo that removed it.
    """

    seq: int
    added_at_s: float
    t_s: float
    point_mm: tuple[float, float, float]
    sd_mm: float
    source: str
    accepted: bool
    reason: str | None = None
    undone_at_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "added_at_s": self.added_at_s,
            "t_s": self.t_s,
            "point_mm": [float(v) for v in self.point_mm],
            "sd_mm": self.sd_mm,
            "source": self.source,
            "accepted": self.accepted,
            "reason": self.reason,
            "undone_at_s": self.undone_at_s,
        }


@dataclass(frozen=True)
class OperatorEvent:
    """A scripted operator input of :func:`reproduce_shared`, applied at run time ``at_s``.

    ``kind`` is one of :data:`OPERATOR_EVENT_KINDS`; a ``via_point`` needs ``t_s`` (phase, s) and
    ``point_mm`` (3,), ``sd_mm`` defaults to the controller's.
    """

    at_s: float
    kind: str
    t_s: float | None = None
    point_mm: tuple[float, float, float] | None = None
    sd_mm: float | None = None
    source: str = "script"

    def __post_init__(self) -> None:
        if self.kind not in OPERATOR_EVENT_KINDS:
            raise ValueError(f"OperatorEvent kind must be one of {', '.join(OPERATOR_EVENT_KINDS)}, got {self.kind!r}")
        if not np.isfinite(self.at_s) or self.at_s < 0:
            raise ValueError(f"OperatorEvent at_s must be a finite run time >= 0 s, got {self.at_s!r}")
        if self.kind == "via_point" and (self.t_s is None or self.point_mm is None):
            raise ValueError("a via_point OperatorEvent needs t_s (its phase, s) and point_mm (x, y, z in mm)")


@dataclass(eq=False, slots=True)
class SharedStep:
    """One control period of :meth:`SharedControl.step`: the state it was computed at and the command.

    Attributes
    ----------
    t_s, phase_s, rate : float
        Run time, phase and phase rate at this instant.
    desired_mm, velocity_mm_s : ndarray, shape (3,)
        The (adapted, blended) desired tip position and velocity the controller tracked.
    q : ndarray, shape (7,)
        The commanded joints at this instant (rad) that the controller linearised at.
    q_next : ndarray, shape (7,)
        The command for the next period, ``q + qd T`` clamped to the position limits.
    qd : ndarray, shape (7,)
    tip_m : ndarray, shape (3,)
        Forward kinematics of ``q`` (m); :attr:`tip_mm` in mm.
    axis : ndarray, shape (3,)
    saturated : bool
    """

    t_s: float
    phase_s: float
    rate: float
    desired_mm: np.ndarray
    velocity_mm_s: np.ndarray
    q: np.ndarray
    q_next: np.ndarray
    qd: np.ndarray
    tip_m: np.ndarray
    axis: np.ndarray
    saturated: bool

    @property
    def tip_mm(self) -> np.ndarray:
        return self.tip_m * 1000.0


class _Spline:
    """The not-a-knot cubic spline of a (m, 3) mean on t_s, evaluated with Python floats (cheap at 1 kHz)."""

    __slots__ = ("x", "rows", "last")

    def __init__(self, t_s: np.ndarray, mean_mm: np.ndarray) -> None:
        sp = CubicSpline(t_s, mean_mm, bc_type="not-a-knot" if len(t_s) > 3 else "natural")
        self.x = [float(v) for v in sp.x]
        # per interval the 12 coefficients (cubic, quadratic, linear, constant) x (x, y, z) as Python floats
        self.rows = np.transpose(sp.c, (1, 0, 2)).reshape(len(self.x) - 1, 12).tolist()
        self.last = len(self.x) - 2

    def __call__(self, phi: float) -> tuple[list[float], list[float]]:
        i = bisect.bisect_right(self.x, phi) - 1
        i = 0 if i < 0 else (self.last if i > self.last else i)
        d = phi - self.x[i]
        a0, a1, a2, b0, b1, b2, c0, c1, c2, e0, e1, e2 = self.rows[i]
        pos = [((a0 * d + b0) * d + c0) * d + e0, ((a1 * d + b1) * d + c1) * d + e1, ((a2 * d + b2) * d + c2) * d + e2]
        vel = [
            (3.0 * a0 * d + 2.0 * b0) * d + c0,
            (3.0 * a1 * d + 2.0 * b1) * d + c1,
            (3.0 * a2 * d + 2.0 * b2) * d + c2,
        ]
        return pos, vel


@dataclass(frozen=True)
class _Blend:
    spline: _Spline
    phase0_s: float
    length_s: float


@dataclass(frozen=True)
class _Change:
    """An accepted change waiting for the next step: the new adapted mean and what it came from."""

    mean_mm: np.ndarray
    spline: _Spline
    blend_until_s: float | None  # the earliest new via-point's phase (the blend must end before it)


def _check_trajectory(trajectory: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`study.learning.adapt.check_trajectory` as a ReproductionError, no longer than a reproduction."""
    try:
        t, mean, cov = check_trajectory(trajectory)
    except ValueError as exc:
        raise ReproductionError(str(exc)) from None
    if t[-1] - t[0] > MAX_REPRODUCTION_S:
        raise ReproductionError(
            f"trajectory lasts {t[-1] - t[0]:.3g} s; the longest reproduction is {MAX_REPRODUCTION_S:g} s"
        )
    return t, mean, cov


def _default_conditioner() -> Conditioner:
    from study.learning.adapt import condition_on_via_points

    return condition_on_via_points


class SharedControl:
    """The online shared-control follower of a learned trajectory (module docstring).

    Parameters
    ----------
    trajectory : LearnedTrajectory or GaussianTrajectory
        ``t_s`` (m,) s, ``mean_mm`` (m, 3) and ``cov_mm2`` (m, 3, 3) in {B}.
    rcm_mm : array-like, shape (3,)
    q0 : array-like, shape (7,)
        Warm start of the manual insertion at X_d(0) (rad).
    robot : LWR4, optional
        Default ``LWR4(0.300)``.
    settings : ControllerSettings, optional
    correlation_time_s : float, optional
        Passed to the conditioning (default: its own, from the GMR).
    min_lead_s : float
        A via-point must lie at least this far (phase, s) ahead of the current phase; >= ``blend_s``.
    blend_s : float
        Phase over which a change is blended in (s).
    hold_ramp_s : float
        Run time over which a hold / resume ramps the phase rate (s).
    sd_mm : float
        Default via-point tolerance (mm).
    conditioner : callable, optional
        ``(trajectory, t_s, points_mm, sd_mm, correlation_time_s=...) -> (mean, cov)``; default
        :func:`study.learning.condition_on_via_points`.

    Raises
    ------
    ReproductionError
        Malformed input, or no manual-insertion configuration at X_d(0).
    """

    def __init__(
        self,
        trajectory: Any,
        rcm_mm: Any,
        q0: Any,
        *,
        robot: LWR4 | None = None,
        settings: ControllerSettings | None = None,
        correlation_time_s: float | None = None,
        min_lead_s: float = 0.3,
        blend_s: float = 0.3,
        hold_ramp_s: float = 0.3,
        sd_mm: float = 1.0,
        conditioner: Conditioner | None = None,
    ) -> None:
        t, mean, cov = _check_trajectory(trajectory)
        rcm = np.asarray(rcm_mm, dtype=float)
        q0 = np.asarray(q0, dtype=float)
        if rcm.shape != (3,) or not np.all(np.isfinite(rcm)):
            raise ReproductionError(f"rcm_mm: expected 3 finite numbers, got {np.asarray(rcm_mm).tolist()}")
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ReproductionError(f"q0: expected 7 finite joint angles (rad), got shape {q0.shape}")
        for name, v in (("blend_s", blend_s), ("hold_ramp_s", hold_ramp_s), ("sd_mm", sd_mm)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (np.isfinite(min_lead_s) and min_lead_s >= blend_s):
            raise ValueError(
                f"min_lead_s must be >= blend_s ({blend_s:g} s) so that a blend ends before its via-point, "
                f"got {min_lead_s!r}"
            )
        if correlation_time_s is not None and not (np.isfinite(correlation_time_s) and correlation_time_s > 0):
            raise ValueError(f"correlation_time_s must be a finite number > 0 or None, got {correlation_time_s!r}")
        self.trajectory = trajectory
        self.robot = robot or LWR4(DEFAULT_TOOL_LENGTH_M)
        self.settings = settings or ControllerSettings()
        self.rcm_mm = rcm
        self._rcm_m = rcm / 1000.0
        self.correlation_time_s = correlation_time_s
        self.min_lead_s = float(min_lead_s)
        self.blend_s = float(blend_s)
        self.hold_ramp_s = float(hold_ramp_s)
        self.sd_mm = float(sd_mm)
        self._conditioner = conditioner
        self._t_grid = t
        self._learned = mean
        self._learned_cov = cov
        self.phase_start_s = float(t[0])
        self.phase_end_s = float(t[-1])

        self.start = solve_rcm_ik(
            mean[0] / 1000.0, self._rcm_m, q0, self.robot, depth_range_m=self.settings.depth_range_m
        )
        if not self.start.feasible:
            raise ReproductionError(
                "manual insertion impossible: no configuration puts the tip at X_d(0) = "
                f"{np.round(mean[0], 1).tolist()} mm with the shaft through the RCM {np.round(rcm, 1).tolist()} mm "
                f"({self.start.status.value}: {self.start.message})"
            )
        # state
        self.q = self.start.q.copy()
        self.t_s = 0.0
        self.phase_s = self.phase_start_s
        self.rate = 1.0
        self.held = False
        self.done = False
        self.via_points: list[ViaPointRecord] = []
        self.holds: list[dict[str, Any]] = []
        self.limit_events: list[str] = []
        #: (run time, phase, length of phase) of every blend, as it started at a step
        self.blend_windows: list[tuple[float, float, float]] = []
        self._events: list[dict[str, Any]] = []
        self._at_limit = np.zeros(7, dtype=bool)
        self._ramp: tuple[float, float, float] | None = None  # (t0, rate0, rate1)
        self._end_reached_at: float | None = None
        # trajectory: base spline + nested blends; the stack of accepted adapted means
        self._base = _Spline(t, mean)
        self._blends: list[_Blend] = []
        self._stack: list[np.ndarray] = [mean.copy()]  # [learned, after 1st accepted, ...]
        self._accepted: list[ViaPointRecord] = []  # the accepted, not undone via-points, oldest first
        self._pending: list[_Change] = []
        self._lock = threading.Lock()  # guards state shared with the operator threads
        self._input_lock = threading.Lock()  # one operator input at a time

    # --- the desired trajectory ------------------------------------------------------------------
    @property
    def adapted_mm(self) -> np.ndarray:
        """(m, 3) the current adapted mean on ``trajectory.t_s`` (the target once blending ends)."""
        return self._stack[-1]

    @property
    def learned_mm(self) -> np.ndarray:
        """(m, 3) the learned (unadapted) mean."""
        return self._learned

    def _desired(self, phi: float) -> tuple[list[float], list[float]]:
        """D(phi) (mm) and dD/dphi (mm/s of phase) through the nested blends."""
        x, dx = self._base(phi)
        for b in self._blends:
            s, ds = b.spline(phi)
            w, dw = smoothstep5((phi - b.phase0_s) / b.length_s)
            dw /= b.length_s
            for j in range(3):
                diff = s[j] - x[j]
                dx[j] = dx[j] + dw * diff + w * (ds[j] - dx[j])
                x[j] = x[j] + w * diff
        return x, dx

    def desired_mm(self, phase_s: float | None = None) -> np.ndarray:
        """The current (adapted, blended) desired position at ``phase_s`` (default: the current phase), (3,) mm."""
        phi = self.phase_s if phase_s is None else float(phase_s)
        with self._lock:
            return np.array(self._desired(min(max(phi, self.phase_start_s), self.phase_end_s))[0])

    # --- one control period ----------------------------------------------------------------------
    def _apply_pending(self) -> None:
        for change in self._pending:
            length = self.blend_s
            if change.blend_until_s is not None:
                length = max(min(length, change.blend_until_s - self.phase_s), MIN_BLEND_S)
            self._blends.append(_Blend(change.spline, self.phase_s, length))
            self.blend_windows.append((self.t_s, self.phase_s, length))
        self._pending.clear()

    def _rate_at(self, t: float) -> float:
        if self._ramp is None:
            return self.rate
        t0, r0, r1 = self._ramp
        w, _ = smoothstep5((t - t0) / self.hold_ramp_s)
        if w >= 1.0:
            self._ramp = None
            return r1
        return r0 + w * (r1 - r0)

    def step(self, q_measured: Any = None) -> SharedStep:
        """One control period: the desired state at the phase, eqs. (13)-(15), then advance.

        The controller linearises at and integrates its own command ``q`` (as
        :func:`study.robot.control.reproduce` does); ``q_measured`` (the arm's joints, e.g. over
        FRI) is not fed back, only used for the e_rcm of the run by the caller.
        """
        T = self.settings.period_s
        with self._lock:
            if self._pending:
                self._apply_pending()
            self.rate = rate = self._rate_at(self.t_s)
            phi = self.phase_s
            x, dx = self._desired(phi)
            if self._blends:
                last = self._blends[-1]
                if phi >= last.phase0_s + last.length_s:  # the newest blend is complete: D = its spline
                    self._base = last.spline
                    self._blends = []
        at_end = phi >= self.phase_end_s
        xd_m = np.array((x[0] * 1e-3, x[1] * 1e-3, x[2] * 1e-3))
        g = 0.0 if at_end else rate
        v_mm_s = (dx[0] * g, dx[1] * g, dx[2] * g)
        vd_m_s = np.array((v_mm_s[0] * 1e-3, v_mm_s[1] * 1e-3, v_mm_s[2] * 1e-3))
        q = self.q
        st = chain_state(q, self.robot.tool_length_m)
        res = control_step(q, xd_m, vd_m_s, self._rcm_m, self.robot, self.settings, state=st)
        q_next = q + res.qd * T
        limits = self.robot.position_limits_rad
        over = np.abs(q_next) > limits
        if over.any():
            for i in np.flatnonzero(over & ~self._at_limit):
                self.limit_events.append(
                    f"A{i + 1} reached its limit {np.degrees(limits[i]):.0f} deg at t = {self.t_s + T:.3f} s"
                )
            q_next = np.clip(q_next, -limits, limits)
        self._at_limit = over
        out = SharedStep(
            t_s=self.t_s,
            phase_s=phi,
            rate=rate,
            desired_mm=np.array(x),
            velocity_mm_s=np.array(v_mm_s),
            q=q,
            q_next=q_next,
            qd=res.qd,
            tip_m=st.tip_m,
            axis=st.axis,
            saturated=res.saturated,
        )
        with self._lock:
            self.q = q_next
            self.t_s += T
            if at_end:
                if self._end_reached_at is None:
                    self._end_reached_at = out.t_s
                settled = float(np.linalg.norm(out.tip_mm - out.desired_mm)) <= SETTLED_MM
                if settled or out.t_s - self._end_reached_at >= SETTLE_MAX_S:
                    self.done = True
            else:
                self.phase_s = min(phi + rate * T, self.phase_end_s)
        return out

    # --- operator inputs -------------------------------------------------------------------------
    def _log(
        self, action: str, source: str, *, at: tuple[float, float] | None = None, **payload: Any
    ) -> dict[str, Any]:
        """Append an event; ``at`` = (run time, phase) of the request (default: now)."""
        at_s, phase_s = at if at is not None else (self.t_s, self.phase_s)
        entry = {"at_s": at_s, "action": action, "phase_s": phase_s, "source": source, **payload}
        self._events.append(entry)
        return entry

    def events(self) -> list[dict[str, Any]]:
        """Every operator input with its run time (``at_s``), phase and outcome, JSON-ready, in order."""
        with self._lock:
            return [dict(e) for e in self._events]

    def hold(self, *, source: str = "script") -> None:
        """Ramp the phase rate to 0 over ``hold_ramp_s`` (the arm comes to rest on the trajectory)."""
        self._set_rate(0.0, "hold", source)

    def resume(self, *, source: str = "script") -> None:
        """Ramp the phase rate back to 1 over ``hold_ramp_s``."""
        self._set_rate(1.0, "resume", source)

    def _set_rate(self, target: float, action: str, source: str) -> None:
        with self._lock:
            self.held = target == 0.0
            self._ramp = (self.t_s, self._rate_at(self.t_s), target)
            entry = self._log(action, source)
            self.holds.append({"at_s": entry["at_s"], "action": action, "phase_s": entry["phase_s"], "source": source})

    def add_via_point(
        self, t_s: float, point_mm: Any, sd_mm: float | None = None, *, source: str = "script"
    ) -> ViaPointRecord:
        """Ask for the trajectory to pass through ``point_mm`` at phase ``t_s``; accepted or refused.

        Parameters
        ----------
        t_s : float
            Phase on the trajectory's time axis (s), at least ``min_lead_s`` ahead of the current phase.
        point_mm : array-like, shape (3,)
        sd_mm : float, optional
            Its tolerance (mm); default the controller's ``sd_mm``.
        source : str

        Returns
        -------
        ViaPointRecord
            ``accepted`` False with the ``reason`` when the via-point is too close, outside the
            trajectory's time range, or the adapted trajectory is infeasible; nothing changes then.
        """
        with self._input_lock:
            sd = self.sd_mm if sd_mm is None else float(sd_mm)
            p = np.asarray(point_mm, dtype=float).reshape(-1)
            with self._lock:
                phase, q, run_t = self.phase_s, self.q.copy(), self.t_s
                seq = len(self.via_points) + 1
            point = tuple(float(v) for v in p[:3]) if p.size >= 3 else (float("nan"),) * 3
            record = ViaPointRecord(seq, run_t, float(t_s), point, sd, source, accepted=False)  # type: ignore[arg-type]
            reason = None
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                reason = f"point_mm must be 3 finite numbers (x, y, z in mm), got {np.asarray(point_mm).tolist()}"
            elif not (np.isfinite(sd) and sd > 0):
                reason = f"sd_mm must be a finite number > 0, got {sd!r}"
            elif not np.isfinite(t_s) or t_s > self.phase_end_s:
                reason = (
                    f"phase {t_s:.3f} s is outside the trajectory "
                    f"({self.phase_start_s:.3f} to {self.phase_end_s:.3f} s)"
                )
            elif t_s < phase + self.min_lead_s:
                reason = (
                    f"phase {t_s:.3f} s is not at least {self.min_lead_s:g} s ahead of the current phase {phase:.3f} s"
                )
            new: np.ndarray | None = None
            if reason is None:
                kept = [*self._accepted, record]
                try:
                    new = self._condition(kept)
                except ValueError as exc:
                    reason = f"the conditioning refused it: {exc}"
            if new is not None and reason is None:
                reason = self._infeasible(new, phase, q)
            with self._lock:
                record.accepted = reason is None
                record.reason = reason
                self.via_points.append(record)
                if new is not None and reason is None:
                    self._accepted.append(record)
                    self._stack.append(new)
                    self._pending.append(_Change(new, _Spline(self._t_grid, new), record.t_s))
                payload = {k: v for k, v in record.to_json().items() if k != "source"}
                payload.pop("added_at_s")  # the event's at_s
                self._log("via_point" if reason is None else "refused", source, at=(run_t, phase), **payload)
        if reason is None:
            log.info("via-point %d at phase %.3f s accepted", record.seq, record.t_s)
        else:
            log.info("via-point %d refused: %s", record.seq, reason)
        return record

    def undo(self, *, source: str = "script") -> ViaPointRecord | None:
        """Remove the newest accepted via-point: re-adapt from the others, blended and checked the same way.

        Returns the record undone (its ``undone_at_s`` set), or None when there is nothing to undo
        or the previous trajectory is no longer feasible from here (logged as ``undo_refused``).
        """
        with self._input_lock:
            with self._lock:
                if not self._accepted:
                    self._log("undo", source, seq=None, reason="nothing to undo")
                    return None
                phase, q = self.phase_s, self.q.copy()
                record = self._accepted[-1]
                previous = self._stack[-2]
            reason = self._infeasible(previous, phase, q)
            with self._lock:
                if reason is not None:
                    self._log("undo_refused", source, seq=record.seq, reason=reason)
                    return None
                self._accepted.pop()
                self._stack.pop()
                record.undone_at_s = self.t_s
                self._pending.append(_Change(previous, _Spline(self._t_grid, previous), None))
                self._log("undo", source, seq=record.seq, reason=None)
        return record

    def _condition(self, records: Sequence[ViaPointRecord]) -> np.ndarray:
        fn = self._conditioner or _default_conditioner()
        kwargs = {} if self.correlation_time_s is None else {"correlation_time_s": self.correlation_time_s}
        mean, _ = fn(
            self.trajectory,
            np.array([r.t_s for r in records]),
            np.array([r.point_mm for r in records]),
            np.array([r.sd_mm for r in records]),
            **kwargs,
        )
        return np.asarray(mean, dtype=float)

    def _infeasible(self, new_mm: np.ndarray, phase: float, q: np.ndarray) -> str | None:
        """Why ``new_mm`` cannot be followed from ``phase`` (joints ``q``), or None if it can."""
        t = self._t_grid
        changed = np.linalg.norm(new_mm - self.adapted_mm, axis=1) > CHANGED_MM
        changed &= t >= phase - 1e-12
        if not changed.any():
            return None
        idx = np.flatnonzero(changed)
        lo, hi = max(float(t[idx[0]]), phase), float(t[idx[-1]])
        n = max(int(np.ceil((hi - lo) / CHECK_SPACING_S)), 1) + 1
        phases = np.linspace(lo, hi, n)
        spline = _Spline(t, new_mm)
        limits = self.robot.velocity_limits_rad_s * self.settings.velocity_scale
        lo_d, hi_d = self.settings.depth_range_m
        q_prev = q
        prev_phi = None
        for phi in phases.tolist():
            x, _ = spline(phi)
            x_m = np.array(x) / 1000.0
            res = solve_rcm_ik(x_m, self._rcm_m, q_prev, self.robot, depth_range_m=self.settings.depth_range_m)
            where = f"at phase {phi:.2f} s the adapted trajectory (tip {np.round(x, 1).tolist()} mm)"
            if not res.feasible:
                if res.status is RcmStatus.INSERTION_DEPTH:
                    return f"{where} leaves the insertion depth range {lo_d * 1e3:g}-{hi_d * 1e3:g} mm: {res.message}"
                if res.status is RcmStatus.JOINT_LIMIT:
                    return f"{where} needs a joint beyond its limit: {res.message}"
                if res.status is RcmStatus.OUT_OF_REACH:
                    return f"{where} is out of the arm's reach under the RCM: {res.message}"
                return f"{where} has no RCM-feasible configuration ({res.status.value}): {res.message}"
            if prev_phi is not None:
                ratio = np.abs(res.q - q_prev) / (phi - prev_phi) / limits
                j = int(np.argmax(ratio))
                if ratio[j] > 1.0:
                    speed = np.linalg.norm(np.array(x) - np.array(spline(prev_phi)[0])) / (phi - prev_phi)
                    return (
                        f"{where} needs A{j + 1} at {100 * ratio[j]:.0f} % of its velocity limit at the learned speed "
                        f"(the tip would have to move at {speed:.0f} mm/s)"
                    )
            q_prev, prev_phi = res.q, phi
        return None

    # --- records ---------------------------------------------------------------------------------
    def shared_json(self, **extra: Any) -> dict[str, Any]:
        """The sidecar's ``shared_control`` object (docs/data-format.md); ``extra``: condition, gmr, ..."""
        with self._lock:
            vps = [r.to_json() for r in self.via_points]
            holds = [dict(h) for h in self.holds]
        corr = self.correlation_time_s
        if corr is None and self._conditioner is None:
            try:
                from study.learning.adapt import correlation_time_s as corr_fn

                corr = float(corr_fn(self.trajectory))
            except (ImportError, ValueError):  # pragma: no cover - without the adapt module
                corr = None
        out: dict[str, Any] = {
            "condition": "M3",
            "gmr": None,
            "correlation_time_s": corr,
            "min_lead_s": self.min_lead_s,
            "blend_s": self.blend_s,
            "hold_ramp_s": self.hold_ramp_s,
        }
        out.update(extra)
        out.update(
            {
                "via_points": vps,
                "holds": holds,
                "n_accepted": sum(1 for v in vps if v["accepted"]),
                "n_refused": sum(1 for v in vps if not v["accepted"]),
            }
        )
        return out


def learned_mahalanobis(trajectory: Any, phase_s: Any, tip_mm: Any) -> tuple[np.ndarray, np.ndarray]:
    """The learned mean at each phase and the Mahalanobis distance of the tip from N(mean, cov) there.

    The mean is the cubic spline of ``mean_mm`` (as the controller's), the covariance linearly
    interpolated element-wise between the samples of ``cov_mm2``.

    Parameters
    ----------
    trajectory : with t_s (m,), mean_mm (m, 3), cov_mm2 (m, 3, 3)
    phase_s : array-like, shape (k,)
    tip_mm : array-like, shape (k, 3)

    Returns
    -------
    learned_mm : ndarray, shape (k, 3)
    distance : ndarray, shape (k,)
        ``sqrt((x - mu)^T Sigma^-1 (x - mu))``; "inside the 2-sigma tube" is distance <= 2.
    """
    t, mean, cov = _check_trajectory(trajectory)
    phi = np.clip(np.asarray(phase_s, dtype=float), t[0], t[-1])
    tip = np.asarray(tip_mm, dtype=float)
    if tip.shape != (len(phi), 3):
        raise ValueError(f"tip_mm: expected shape ({len(phi)}, 3) to match phase_s, got {tip.shape}")
    mu = CubicSpline(t, mean)(phi) if len(t) > 3 else np.column_stack([np.interp(phi, t, mean[:, j]) for j in range(3)])
    S = np.empty((len(phi), 3, 3))
    flat = cov.reshape(len(t), 9)
    for j in range(9):
        S.reshape(len(phi), 9)[:, j] = np.interp(phi, t, flat[:, j])
    d = tip - mu
    sol = np.linalg.solve(S, d[:, :, None])[:, :, 0]
    return mu, np.sqrt(np.maximum(np.einsum("ij,ij->i", d, sol), 0.0))


@dataclass(frozen=True, eq=False)
class SharedRun(ReproductionRun):
    """A :class:`~study.robot.control.ReproductionRun` with the shared-control channels.

    ``desired_mm`` is the adapted, blended desired position the controller tracked.

    Attributes
    ----------
    phase_s, rate : ndarray, shape (k,)
    learned_mm : ndarray, shape (k, 3)
        The learned (unadapted) mean at the phase.
    learned_mahalanobis : ndarray, shape (k,)
        Of the executed tip from the learned distribution at the phase.
    via_points : list of ViaPointRecord
    holds : list of dict
    shared : dict
        The sidecar's ``shared_control`` object.
    events : list of dict
        :meth:`SharedControl.events`.
    """

    phase_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rate: np.ndarray = field(default_factory=lambda: np.zeros(0))
    learned_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    learned_mahalanobis: np.ndarray = field(default_factory=lambda: np.zeros(0))
    via_points: list[ViaPointRecord] = field(default_factory=list)
    holds: list[dict[str, Any]] = field(default_factory=list)
    shared: dict[str, Any] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)


def apply_event(control: SharedControl, ev: OperatorEvent) -> None:
    """Give ``control`` the operator input ``ev`` (a via-point, hold, resume or undo)."""
    if ev.kind == "via_point":
        control.add_via_point(float(ev.t_s), ev.point_mm, ev.sd_mm, source=ev.source)  # type: ignore[arg-type]
    elif ev.kind == "hold":
        control.hold(source=ev.source)
    elif ev.kind == "resume":
        control.resume(source=ev.source)
    else:
        control.undo(source=ev.source)


def reproduce_shared(
    trajectory: Any,
    rcm_mm: Any,
    q0: Any,
    *,
    operator: Callable[[SharedControl], None] | None = None,
    events: Iterable[OperatorEvent] = (),
    robot: LWR4 | None = None,
    settings: ControllerSettings | None = None,
    max_duration_s: float | None = None,
    shared_meta: dict[str, Any] | None = None,
    **kwargs: Any,
) -> SharedRun:
    """A simulated shared-control reproduction: :class:`SharedControl` stepped until done.

    The simulated arm executes the command exactly (``q += qd T``; the settings' delay and servo
    lag are not applied here).  Scripted ``events`` are applied at the first step whose run time
    reaches their ``at_s``; ``operator(control)`` is called before every step.

    Parameters
    ----------
    trajectory, rcm_mm, q0, robot, settings
        As for :class:`SharedControl`; ``**kwargs`` go to it too (``min_lead_s``, ``blend_s``, ...).
    operator : callable, optional
    events : iterable of OperatorEvent
    max_duration_s : float, optional
        Stop (``stopped_reason``) after this much run time; default the trajectory's duration + 60 s.
    shared_meta : dict, optional
        Keys of the ``shared_control`` object (``condition``, ``gmr``).

    Returns
    -------
    SharedRun
    """
    control = SharedControl(trajectory, rcm_mm, q0, robot=robot, settings=settings, **kwargs)
    st = control.settings
    if st.execution_delay_cycles or st.servo_time_constant_s:
        control.settings = st = replace(st, execution_delay_cycles=0, servo_time_constant_s=0.0)
        log.info("reproduce_shared: the simulated arm executes the command exactly (delay and servo lag ignored)")
    pending = sorted(events, key=lambda e: e.at_s)
    limit_s = (control.phase_end_s - control.phase_start_s) + 60.0 if max_duration_s is None else float(max_duration_s)
    stop_rcm = st.stop_rcm_error_m
    rows: list[SharedStep] = []
    stopped = None
    i_ev = 0
    while not control.done:
        if control.t_s > limit_s:
            stopped = f"the run lasted more than {limit_s:g} s (held and never resumed?)"
            break
        while i_ev < len(pending) and pending[i_ev].at_s <= control.t_s + 1e-9:
            apply_event(control, pending[i_ev])
            i_ev += 1
        if operator is not None:
            operator(control)
        s = control.step()
        rows.append(s)
        if stop_rcm is not None:
            e = float(rcm_distance(control._rcm_m, s.tip_m, s.axis))
            if e > stop_rcm:
                stopped = f"e_rcm {e * 1e3:.2f} mm exceeded the maximum {stop_rcm * 1e3:.2f} mm at t = {s.t_s:.3f} s"
                break
    if stopped:
        log.warning("shared reproduction stopped: %s", stopped)
    return shared_run_from_steps(control, rows, stopped_reason=stopped, shared_meta=shared_meta)


def shared_run_from_steps(
    control: SharedControl,
    steps: Sequence[SharedStep],
    *,
    stopped_reason: str | None = None,
    shared_meta: dict[str, Any] | None = None,
) -> SharedRun:
    """The :class:`SharedRun` of ``control`` from the steps it made (:func:`reproduce_shared`, the console).

    Parameters
    ----------
    control : SharedControl
        After its last step (its via-points, holds and events are the run's).
    steps : sequence of SharedStep
        Every step, in order.
    stopped_reason : str, optional
        Why the run ended early (its last commanded velocity is then zero).
    shared_meta : dict, optional
        Keys of the ``shared_control`` object (``condition``, ``gmr``).
    """
    rows = list(steps)
    t = np.array([r.t_s for r in rows])
    Q = np.array([r.q for r in rows]).reshape(-1, 7)
    QD = np.array([r.qd for r in rows]).reshape(-1, 7)
    tip = np.array([r.tip_m for r in rows]).reshape(-1, 3) * 1000.0
    axis = np.array([r.axis for r in rows]).reshape(-1, 3)
    xd = np.array([r.desired_mm for r in rows]).reshape(-1, 3)
    phase = np.array([r.phase_s for r in rows])
    rate = np.array([r.rate for r in rows])
    if stopped_reason and len(QD):
        QD[-1] = 0.0
    learned, maha = learned_mahalanobis(control.trajectory, phase, tip)
    return SharedRun(
        t_s=t,
        q=Q,
        qd=QD,
        tip_mm=tip,
        axis=axis,
        desired_mm=xd,
        e_tra_mm=np.linalg.norm(tip - xd, axis=1),
        e_rcm_mm=np.asarray(rcm_distance(control._rcm_m, tip / 1000.0, axis)) * 1000.0,
        rcm_mm=control.rcm_mm,
        start=control.start,
        saturated=np.array([r.saturated for r in rows], dtype=bool),
        limit_events=list(control.limit_events),
        stopped_reason=stopped_reason,
        settings=control.settings,
        tool_length_m=control.robot.tool_length_m,
        q_cmd=Q.copy(),
        phase_s=phase,
        rate=rate,
        learned_mm=learned,
        learned_mahalanobis=maha,
        via_points=list(control.via_points),
        holds=list(control.holds),
        shared=control.shared_json(**(shared_meta or {})),
        events=control.events(),
    )
