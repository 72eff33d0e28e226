"""Reproduction of a learned trajectory under the RCM: the null-space controller of eqs. (13)-(15).

Two tasks with strict priority, at a fixed control period (FRI's 1 ms cycle by default):

1. **tip tracking** (primary): ``Xdot = Xdot_d + K_p (X_d - X)`` through the damped pseudo-inverse
   of the 3x7 tip Jacobian, ``qdot_1 = J^+ Xdot`` (eq. 13, first term);
2. **RCM** (secondary): the wrist point q_w must lie on the line from the tip through the RCM, at
   its fixed distance ``D = L + 0.078 m`` behind the tip.  Its target is
   ``w* = X + D u`` with ``u = (P_rcm - X) / ||P_rcm - X||``, and the wrist velocity is
   ``Xdot_w = dw*/dt + K_w (w* - w)`` (the method of the paper's ref. [32]; derivation in
   ``docs/robot.md``).  It acts in the null space ``N = I - J^+ J`` of eq. (14).

Two forms of the secondary term are offered:

``"priority"`` (default)
    ``qdot_w = (B J_w N)^+ B (Xdot_w - J_w J^+ Xdot)`` with ``B`` the 2x3 basis orthogonal to the
    shaft: the null-space motion produces exactly the wrist velocity still missing after the
    primary task (Siciliano-Slotine task priority).  ``N qdot_w = qdot_w`` since the solution lies in
    the range of ``N``.
``"paper"``
    eq. (15) as printed, ``qdot_w = J_w^+ Xdot_w``, projected by ``N``.  The primary task's own wrist
    motion is not compensated, so the RCM error is larger; kept for comparison (benchmark).

Damped least squares near singularities (Nakamura / Chiaverini: the damping grows as the
smallest singular value falls below a threshold), uniform scaling of ``qdot`` to the joint-velocity
limits, and position limits enforced (and reported) at every step.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from operator import gt, truediv
from typing import Any

import numpy as np
from scipy.interpolate import make_interp_spline

from study.robot.errors import ReproductionError
from study.robot.kinematics import LWR4, ChainState, chain_floats, state_from_floats, tip_and_wrist_jacobians
from study.robot.rcm import RcmIkResult, line_distance_floats, perpendicular_basis_floats, rcm_distance, solve_rcm_ik

try:
    # np.linalg.inv's own gufunc (LAPACK gesv against the identity: the same call, the same bits); its
    # Python wrapper (type checks, an errstate context) costs twice the inversion of a 3x3 at 1 kHz.
    # A private module of numpy: where a numpy lacks it, the public wrapper does the same inversion.
    _lapack_inv: Any = importlib.import_module("numpy.linalg._umath_linalg").inv
except (ImportError, AttributeError):  # pragma: no cover - depends on the numpy build
    _lapack_inv = None

__all__ = [
    "SECONDARY_EQUATIONS",
    "SECONDARY_FORMS",
    "ControllerSettings",
    "ExecutionModel",
    "ReproductionRun",
    "StepResult",
    "control_command",
    "control_step",
    "damped_pinv",
    "refuse_invalid_samples",
    "reproduce",
]

log = logging.getLogger(__name__)

DEFAULT_TOOL_LENGTH_M = 0.300  # the protocol's shaft (tool.shaft_length_mm = 300)
SECONDARY_FORMS = ("priority", "paper")
#: what each form of the null-space term implements, as a run's sidecar states it (``controller.equation``)
SECONDARY_EQUATIONS = {"priority": "task priority (Siciliano-Slotine)", "paper": "eq. (15) as printed"}
#: the control law of every form, as a run's sidecar states it (``controller.law``)
CONTROL_LAW = "eqs. (13)-(15), damped least squares"
#: the longest X_d a reproduction accepts (s): a study's demonstration takes about half a minute; a
#: longer t_s is a wrong unit or a broken file (5e6 s at 1 ms would be ~37 GiB of joint arrays)
MAX_REPRODUCTION_S = 600.0
#: a step between X_d samples this many times the median step (and over GAP_MIN_S) is a gap: the
#: spline would invent the trajectory across it
GAP_FACTOR = 5.0
GAP_MIN_S = 0.05


@dataclass(frozen=True)
class ControllerSettings:
    """Gains and limits of the reproduction controller.

    Attributes
    ----------
    period_s : float
        Control period (s); FRI's cycle, 1 ms in the protocol.
    tip_gain_per_s : float
        K_p of the primary task (1/s).
    rcm_gain_per_s : float
        K_w of the wrist / RCM task (1/s).
    singular_threshold_m : float
        Below this smallest singular value of a Jacobian (m/rad) damping starts.
    max_damping_m : float
        Damping factor at a singular configuration (m/rad).
    secondary : {"priority", "paper"}
        Form of the null-space term (module docstring).
    velocity_scale : float
        Fraction of the joint-velocity limits the command may use (1.0 = the datasheet limits).
    stop_rcm_error_m : float or None
        Stop the run when e_rcm exceeds this (the protocol's ``rcm.max_error_mm``); None = never.
    depth_range_m : (float, float)
        Insertion depth range for the manual-insertion start (passed to :func:`solve_rcm_ik`).
    execution_delay_cycles : int
        Execution model of the simulated arm: the joints follow the command this many control
        periods late (0 = at once).
    servo_time_constant_s : float
        Execution model: first-order lag of the joint servo following the (delayed) command
        (0 = exact).  The controller integrates its own command (FRI joint-position mode) and never
        sees these; the run records what the joints actually did.  Both are assumptions for
        sensitivity studies, not LWR 4+ data.
    """

    period_s: float = 0.001
    tip_gain_per_s: float = 60.0
    rcm_gain_per_s: float = 60.0
    singular_threshold_m: float = 0.04
    max_damping_m: float = 0.04
    secondary: str = "priority"
    velocity_scale: float = 1.0
    stop_rcm_error_m: float | None = None
    depth_range_m: tuple[float, float] = (0.02, 0.22)
    execution_delay_cycles: int = 0
    servo_time_constant_s: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.execution_delay_cycles, int) and 0 <= self.execution_delay_cycles <= 1000):
            raise ValueError(
                f"execution_delay_cycles must be an integer in [0, 1000], got {self.execution_delay_cycles!r}"
            )
        if not self.servo_time_constant_s >= 0:
            raise ValueError(f"servo_time_constant_s must be >= 0, got {self.servo_time_constant_s}")
        if not 1e-5 <= self.period_s <= 0.1:
            raise ValueError(f"period_s must be between 1e-5 and 0.1 s, got {self.period_s}")
        for name in ("tip_gain_per_s", "rcm_gain_per_s", "singular_threshold_m", "max_damping_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.tip_gain_per_s * self.period_s >= 1.0 or self.rcm_gain_per_s * self.period_s >= 1.0:
            raise ValueError(
                "gain x period must stay below 1 for a stable discrete loop; lower the gains or the period"
            )
        if self.secondary not in SECONDARY_FORMS:
            raise ValueError(f"secondary must be one of {', '.join(SECONDARY_FORMS)}, got {self.secondary!r}")
        if not 0 < self.velocity_scale <= 1.0:
            raise ValueError(f"velocity_scale must be in (0, 1], got {self.velocity_scale}")

    @property
    def equation(self) -> str:
        """What the secondary form implements: ``eq. (15) as printed`` or ``task priority (Siciliano-Slotine)``."""
        return SECONDARY_EQUATIONS[self.secondary]

    def to_json(self) -> dict[str, Any]:
        """The settings as a run sidecar's ``controller`` object: the form first, then every setting.

        ``secondary``, ``equation`` (:data:`SECONDARY_EQUATIONS`) and ``law``, then the fields of
        this dataclass by name (gains, limits, the execution model's parameters), so that
        ``ControllerSettings(**{k: v for k in fields})`` gives the settings back.
        """
        fields = asdict(self)
        return {"secondary": fields.pop("secondary"), "equation": self.equation, "law": CONTROL_LAW, **fields}


#: what the simulated execution does not model (``ExecutionModel.not_modelled``, docs/robot.md)
_NOT_MODELLED_SIMULATION = (
    "joint dynamics and torque limits",
    "joint-specific tracking errors and compliance",
    "encoder noise",
    "FRI latency and packet loss",
)


@dataclass(frozen=True)
class ExecutionModel:
    """What executed a reproduction's joint command: the simulated arm's model, or the robot over FRI.

    Stated in every run sidecar (``execution_model``, ``docs/data-format.md``) so that runs from
    different arms are never compared as if they were alike.

    Attributes
    ----------
    target : {"simulation", "fri"}
        The simulated LWR 4+ of :func:`reproduce`, or the robot (or the virtual KRC) over FRI.
    description : str
        One line for people (the report, the console).
    delay_cycles : int or None
        Simulation: the joints follow the command this many control periods late.
    servo_time_constant_s : float or None
        Simulation: first-order lag of the joints behind the (delayed) command (s); 0 = none.
    period_s : float
        The control period the command was computed at (s); on FRI, the streaming period.
    joint_velocity_limits_rad_s : tuple of 7 float or None
        Simulation: the joint rates the command is held to.  The *controller* enforces them (it
        scales its command uniformly to ``velocity_scale`` times the datasheet limits); the
        simulated execution applies no rate limit of its own (its lag only slows the joints).
    joint_position_limits : str or None
        Simulation: what happens at a joint's position limit.
    not_modelled : tuple of str
        What the execution leaves out (empty for the robot: it has all of it).
    """

    target: str
    description: str
    delay_cycles: int | None
    servo_time_constant_s: float | None
    period_s: float
    joint_velocity_limits_rad_s: tuple[float, ...] | None
    joint_position_limits: str | None
    not_modelled: tuple[str, ...] = ()

    @classmethod
    def simulated(cls, settings: ControllerSettings, velocity_limits_rad_s: Any) -> ExecutionModel:
        """The execution of :func:`reproduce` with ``settings`` (its loop is the source of every word).

        Parameters
        ----------
        settings : ControllerSettings
        velocity_limits_rad_s : array-like, shape (7,)
            The arm's datasheet joint-velocity limits (``LWR4.velocity_limits_rad_s``).
        """
        limits = np.asarray(velocity_limits_rad_s, dtype=float) * settings.velocity_scale
        d, tau, period = settings.execution_delay_cycles, settings.servo_time_constant_s, settings.period_s
        if d == 0 and tau == 0.0:
            how = "joints execute the integrated command q += qd T exactly (no delay, no servo lag)"
        else:
            parts = [f"{d} control period(s) ({d * period * 1e3:g} ms) late" if d else "without delay"]
            parts.append(f"through a first-order servo lag of {tau * 1e3:g} ms" if tau else "without servo lag")
            how = f"joints follow the integrated command {' '.join(parts)} (assumed values, not LWR 4+ data)"
        rate = f"{100 * settings.velocity_scale:g} % of the datasheet limits"
        description = (
            f"simulated LWR 4+ at {period * 1e3:g} ms: {how}; joint rates held to {rate} by the controller's "
            "uniform scaling, joint positions clamped at their limits; no dynamics, compliance, noise or FRI latency"
        )
        return cls(
            target="simulation",
            description=description,
            delay_cycles=d,
            servo_time_constant_s=tau,
            period_s=period,
            joint_velocity_limits_rad_s=tuple(float(v) for v in limits),
            joint_position_limits="the command is clamped at the limit (the run's joint_limit_events)",
            not_modelled=_NOT_MODELLED_SIMULATION,
        )

    @classmethod
    def over_fri(cls, period_s: float, port: int, krc_address: str | None = None) -> ExecutionModel:
        """The robot over FRI: a checked simulated run's joints streamed in joint position control.

        Parameters
        ----------
        period_s : float
            Streaming period (s), one run sample per period.
        port : int
            The UDP port this PC bound.
        krc_address : str, optional
            The KRC's address the remote locked onto (None: the first KRC that sent).
        """
        krc = f"the KRC at {krc_address}" if krc_address else "the first KRC that sent"
        description = (
            f"the robot over FRI in joint position control: the simulated run's joint positions streamed every "
            f"{period_s * 1e3:g} ms to {krc} (this PC on UDP {port}); its servo, latency and limits are the "
            "robot's own, not modelled (on the simulated rig, the virtual KRC's)"
        )
        return cls(
            target="fri",
            description=description,
            delay_cycles=None,
            servo_time_constant_s=None,
            period_s=period_s,
            joint_velocity_limits_rad_s=None,
            joint_position_limits=None,
        )

    def to_json(self) -> dict[str, Any]:
        """The record as a sidecar's ``execution_model`` object (tuples as lists)."""
        out = asdict(self)
        for key in ("joint_velocity_limits_rad_s", "not_modelled"):
            if out[key] is not None:
                out[key] = list(out[key])
        return out


def _damped_pinv_2(T: np.ndarray, threshold: float, max_damping: float) -> tuple[np.ndarray, float]:
    """:func:`damped_pinv` for a (2, n) matrix, with the 2x2 eigenvalue and inverse in closed form."""
    Tt = T.T
    (a, b), (_, c) = T.dot(Tt).tolist()
    h = 0.5 * (a - c)
    sigma2_min = max(0.5 * (a + c) - (h * h + b * b) ** 0.5, 0.0)
    t2 = threshold * threshold
    lam2 = 0.0 if sigma2_min >= t2 else (1.0 - sigma2_min / t2) * max_damping * max_damping
    a += lam2
    c += lam2
    det = a * c - b * b
    off = -b / det
    return Tt.dot(np.array((c / det, off, off, a / det)).reshape(2, 2)), lam2**0.5


def _damped_pinv_3(J: np.ndarray, threshold: float, max_damping: float) -> tuple[np.ndarray, float]:
    """:func:`damped_pinv` for a (3, n) matrix: the 3x3 inverse by cofactors, the eigenvalue only when needed.

    ``lambda_min >= det(G) / (tr(G) / 2)^2`` for a symmetric positive semi-definite 3x3 ``G``
    (``lambda_1 lambda_2 <= ((lambda_1 + lambda_2) / 2)^2``), so a well-conditioned ``J`` skips
    the eigenvalue solver.
    """
    G = J.dot(J.T)
    (a, b, c), (_, d, e), (_, _, f) = G.tolist()
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    t2 = threshold * threshold
    half_tr = 0.5 * (a + d + f)
    lam2 = 0.0
    if det < t2 * half_tr * half_tr:  # possibly near a singularity: compute sigma_min exactly
        sigma2_min = max(float(np.linalg.eigvalsh(G)[0]), 0.0)
        if sigma2_min < t2:
            lam2 = (1.0 - sigma2_min / t2) * max_damping * max_damping
            a += lam2
            d += lam2
            f += lam2
            det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    inv = (c00 / det, c01 / det, c02 / det, c01 / det, c11 / det, c12 / det, c02 / det, c12 / det, c22 / det)
    return J.T.dot(np.array(inv).reshape(3, 3)), lam2**0.5


def _surely_above(G: np.ndarray, t2: float) -> bool:
    """Whether the smallest eigenvalue of the symmetric positive semi-definite 3x3 ``G`` is >= ``t2``, by a bound.

    ``lambda_min >= det(G) / (tr(G) / 2)^2`` (as in :func:`_damped_pinv_3`); the bound must clear
    ``t2`` by far more than the rounding of the determinant (``~1e-14 tr^3``) and of an eigenvalue
    solver (``~1e-14 tr``), so that True is only ever said where ``eigvalsh`` would also say
    ``>= t2``: the answer, not only the speed, stays that of the solver.  False means "don't know".
    """
    (a, b, c), (_, d, e), (_, _, f) = G.tolist()
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    tr = a + d + f
    return det > t2 * (0.25 * tr * tr) + 1e-12 * tr * tr * tr


def damped_pinv(J: np.ndarray, threshold: float, max_damping: float) -> tuple[np.ndarray, float]:
    """Damped least-squares inverse ``J^T (J J^T + lambda^2 I)^-1`` with singularity-adaptive damping.

    ``lambda^2 = (1 - (sigma_min / threshold)^2) max_damping^2`` when the smallest singular value
    ``sigma_min`` is below ``threshold``, else 0 (the exact pseudo-inverse ``J^T (J J^T)^-1`` of
    eq. 13).

    Parameters
    ----------
    J : ndarray, shape (m, n), m <= n, full row rank unless singular
    threshold, max_damping : float

    Returns
    -------
    J_pinv : ndarray, shape (n, m)
    damping : float
        The lambda used.
    """
    JJt = J @ J.T
    t2 = threshold * threshold
    lam2 = 0.0
    if JJt.shape != (3, 3) or not _surely_above(JJt, t2):
        sigma2_min = max(float(np.linalg.eigvalsh(JJt)[0]), 0.0)
        lam2 = 0.0 if sigma2_min >= t2 else (1.0 - sigma2_min / t2) * max_damping * max_damping
    if lam2 > 0.0:
        JJt = JJt + lam2 * np.eye(JJt.shape[0])
    # positive definite when its smallest eigenvalue is >= t2 > 0 or it is damped: LAPACK needs no
    # singularity check then (NaN, inf or t2 = 0 take np.linalg.inv, which raises as always)
    definite = _lapack_inv is not None and t2 > 0.0 and JJt.dtype == np.float64 and bool(np.isfinite(JJt).all())
    return J.T @ (_lapack_inv(JJt, signature="d->d") if definite else np.linalg.inv(JJt)), lam2**0.5


@dataclass(frozen=True, eq=False)
class StepResult:
    """One control step: the joint velocity command and what it was computed from."""

    qd: np.ndarray  # (7,) rad/s, after velocity scaling
    state: ChainState
    damping: float  # lambda of the primary task
    saturated: bool  # the command was scaled down to the velocity limits
    scale: float  # that scale factor (1.0 = none)


_EYE7 = np.eye(7)


def control_step(
    q: np.ndarray,
    xd_m: np.ndarray,
    vd_m_s: np.ndarray,
    rcm_m: np.ndarray,
    robot: LWR4,
    settings: ControllerSettings,
    state: ChainState | None = None,
) -> StepResult:
    """The joint velocity of eqs. (13)-(15) for one control period.

    Parameters
    ----------
    q : ndarray, shape (7,)
        Current joint angles (rad).
    xd_m, vd_m_s : ndarray, shape (3,)
        Desired tip position (m) and velocity (m/s) in {B} at this instant.
    rcm_m : ndarray, shape (3,)
    robot : LWR4
    settings : ControllerSettings
    state : ChainState, optional
        Forward kinematics of ``q`` if already computed.
    """
    if state is None:
        chain = chain_floats(np.asarray(q, dtype=float).tolist(), robot.tool_length_m)
        state = state_from_floats(*chain)
        positions, axes, _, tip, axis = chain
    else:
        positions, axes = state.joint_positions_m.ravel().tolist(), state.joint_axes.ravel().tolist()
        tip, axis = state.tip_m.tolist(), state.axis.tolist()
    D = robot.wrist_to_tip_m
    J, Jw = tip_and_wrist_jacobians(positions, axes, axis, D)
    qd, lam, saturated, scale = _command(
        J,
        Jw,
        tip,
        positions[15:18],
        axis,
        xd_m.tolist(),
        vd_m_s.tolist(),
        rcm_m.tolist(),
        D,
        robot.velocity_limits_rad_s.tolist(),
        settings,
    )
    return StepResult(qd=np.array(qd), state=state, damping=lam, saturated=saturated, scale=scale)


def control_command(
    J: np.ndarray,
    Jw: np.ndarray,
    tip_m: np.ndarray,
    wrist_m: np.ndarray,
    axis: np.ndarray,
    xd_m: np.ndarray,
    vd_m_s: np.ndarray,
    rcm_m: np.ndarray,
    wrist_to_tip_m: float,
    velocity_limits_rad_s: np.ndarray,
    settings: ControllerSettings,
) -> tuple[np.ndarray, float, bool, float]:
    """Eqs. (13)-(15) from given Jacobians and points (any kinematics library can supply them).

    Parameters
    ----------
    J, Jw : ndarray, shape (3, 7)
        Tip and wrist position Jacobians.
    tip_m, wrist_m, axis : ndarray, shape (3,)
        Tip X, wrist point q_w and unit shaft direction in {B}.
    xd_m, vd_m_s, rcm_m : ndarray, shape (3,)
    wrist_to_tip_m : float
    velocity_limits_rad_s : ndarray, shape (7,)
    settings : ControllerSettings

    Returns
    -------
    qd : ndarray, shape (7,)
        rad/s, scaled to the velocity limits.
    damping : float
    saturated : bool
    scale : float
    """
    vectors = (tip_m, wrist_m, axis, xd_m, vd_m_s, rcm_m, velocity_limits_rad_s)
    tip, wrist, a, xd, vd, rcm, limits = (np.asarray(v, dtype=float).tolist() for v in vectors)
    qd, lam, saturated, scale = _command(J, Jw, tip, wrist, a, xd, vd, rcm, wrist_to_tip_m, limits, settings)
    return np.array(qd), lam, saturated, scale


def _command(
    J: np.ndarray,
    Jw: np.ndarray,
    tip_m: Sequence[float],
    wrist_m: Sequence[float],
    axis: Sequence[float],
    xd_m: Sequence[float],
    vd_m_s: Sequence[float],
    rcm_m: Sequence[float],
    wrist_to_tip_m: float,
    velocity_limits_rad_s: Sequence[float],
    settings: ControllerSettings,
) -> tuple[list[float], float, bool, float]:
    """:func:`control_command` with the vectors as Python floats and ``qd`` as a list.

    3-vector arithmetic in floats (cheaper than numpy calls on arrays this small); every matrix
    product stays a BLAS one, each on the same operands as always, so that the command keeps its
    rounding to the last bit (BLAS rounds as fused multiply-adds, which floats cannot; the written
    runs are compared byte for byte).  Products are ``ndarray.dot``: the same BLAS routine as
    ``@`` with half its dispatch cost on arrays this small.
    """
    kp = settings.tip_gain_per_s
    x0, x1, x2 = tip_m
    d0, d1, d2 = xd_m
    f0, f1, f2 = vd_m_s
    v0, v1, v2 = f0 + kp * (d0 - x0), f1 + kp * (d1 - x1), f2 + kp * (d2 - x2)

    # wrist target on the line tip -> RCM, at the rigid distance D behind the tip
    D = wrist_to_tip_m
    c0, c1, c2 = rcm_m
    u0, u1, u2 = c0 - x0, c1 - x1, c2 - x2
    r = (u0 * u0 + u1 * u1 + u2 * u2) ** 0.5
    u0, u1, u2 = u0 / r, u1 / r, u2 / r
    # w* = X + D u and, for the commanded tip velocity v, dw*/dt = v - (D / r) (I - u u^T) v
    uv = u0 * v0 + u1 * v1 + u2 * v2
    g = D / r
    kw = settings.rcm_gain_per_s
    w0, w1, w2 = wrist_m
    vw0 = v0 - g * (v0 - u0 * uv) + kw * (x0 + D * u0 - w0)
    vw1 = v1 - g * (v1 - u1 * uv) + kw * (x1 + D * u1 - w1)
    vw2 = v2 - g * (v2 - u2 * uv) + kw * (x2 + D * u2 - w2)
    priority = settings.secondary == "priority"
    # v, Xdot_w (and the shaft basis B) in one array: numpy's cost is per call, not per element
    vectors = np.array((v0, v1, v2, vw0, vw1, vw2, *(perpendicular_basis_floats(axis) if priority else ())))
    v, vw = vectors[:3], vectors[3:6]

    J_pinv, lam = _damped_pinv_3(J, settings.singular_threshold_m, settings.max_damping_m)
    qd1 = J_pinv.dot(v)
    N = J_pinv.dot(J)
    np.subtract(_EYE7, N, out=N)  # eq. (14), in the product's buffer
    if priority:
        B = vectors[6:].reshape(2, 3)
        T = B.dot(Jw.dot(N))  # (2, 7): the wrist motions the null space can make
        T_pinv, _ = _damped_pinv_2(T, settings.singular_threshold_m, settings.max_damping_m)
        qd = qd1 + T_pinv.dot(B.dot(vw - Jw.dot(qd1)))
    else:  # eq. (15) as printed: qdot_w = J_w^+ Xdot_w, projected by N
        # J_w's columns of A6, A7 are zero, so its pseudo-inverse is that of the columns of A1..A5 with
        # zero rows below, to the last bit: each of their products adds an exact zero
        Jw_pinv, _ = damped_pinv(Jw, settings.singular_threshold_m, settings.max_damping_m)
        qd = qd1 + N.dot(Jw_pinv.dot(vw))

    out = qd.tolist()
    ratio = _largest(list(map(truediv, map(abs, out), velocity_limits_rad_s))) / settings.velocity_scale
    scale = 1.0
    if ratio > 1.0:
        scale = 1.0 / ratio
        out = [w * scale for w in out]
    return out, lam, ratio > 1.0, scale


def _largest(values: list[float]) -> float:
    """``max(values)`` that is NaN when any value is, as ``np.max`` (the values are >= 0 or NaN)."""
    total = sum(values)  # a sum of values >= 0 is NaN exactly when one of them is
    return total if total != total else max(values)


@dataclass(frozen=True, eq=False)
class ReproductionRun:
    """A reproduction as executed, sampled every control period.

    Attributes
    ----------
    t_s : ndarray, shape (k,)
    q : ndarray, shape (k, 7)
        Joint angles (rad) at each instant, as the (simulated) arm executed them.
    qd : ndarray, shape (k, 7)
        Joint velocity commanded over the following period (rad/s).
    tip_mm : ndarray, shape (k, 3)
        Tool tip from forward kinematics of ``q``, in {B}.
    axis : ndarray, shape (k, 3)
        Unit shaft direction from forward kinematics.
    desired_mm : ndarray, shape (k, 3)
        X_d resampled at ``t_s``.
    e_tra_mm, e_rcm_mm : ndarray, shape (k,)
        Eq. (17).
    rcm_mm : ndarray, shape (3,)
    start : RcmIkResult or None
        The manual-insertion configuration (None for a run read back from disk).
    saturated : ndarray of bool, shape (k,)
        Steps whose command was scaled to the velocity limits.
    limit_events : list of str
        Joint position limits reached (the command was clamped there), one line each.
    stopped_reason : str or None
        Why the run ended early (e.g. e_rcm above the protocol's maximum), None if it completed.
    settings : ControllerSettings
    tool_length_m : float
    meta : dict or None
        The sidecar, for a run read back from disk (:func:`study.robot.runfile.read_run`).
    q_cmd : ndarray, shape (k, 7), or None
        The joint command the controller integrated (equal to ``q`` unless the settings model a
        delayed or lagging arm; None for a run read from disk).
    """

    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray
    desired_mm: np.ndarray
    e_tra_mm: np.ndarray
    e_rcm_mm: np.ndarray
    rcm_mm: np.ndarray
    start: RcmIkResult | None
    saturated: np.ndarray
    limit_events: list[str] = field(default_factory=list)
    stopped_reason: str | None = None
    settings: ControllerSettings = field(default_factory=ControllerSettings)
    tool_length_m: float = DEFAULT_TOOL_LENGTH_M
    meta: dict[str, Any] | None = None
    q_cmd: np.ndarray | None = None

    @property
    def e_tra_max_mm(self) -> float:
        return float(np.max(self.e_tra_mm)) if len(self.e_tra_mm) else float("nan")

    @property
    def e_rcm_max_mm(self) -> float:
        return float(np.max(self.e_rcm_mm)) if len(self.e_rcm_mm) else float("nan")

    @property
    def completed(self) -> bool:
        return self.stopped_reason is None

    def max_velocity_ratio(self, robot: LWR4 | None = None) -> float:
        """Largest |qd_i| / qd_max_i over the run (<= 1 means no velocity limit exceeded)."""
        limits = (robot or LWR4(self.tool_length_m)).velocity_limits_rad_s
        return float(np.max(np.abs(self.qd) / limits)) if len(self.qd) else 0.0

    def summary(self) -> dict[str, Any]:
        """Plain-JSON numbers for sidecars, logs and the console."""
        return {
            "n_steps": int(len(self.t_s)),
            "duration_s": float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0,
            "e_tra_max_mm": self.e_tra_max_mm,
            "e_tra_rms_mm": float(np.sqrt(np.mean(self.e_tra_mm**2))) if len(self.t_s) else float("nan"),
            "e_rcm_max_mm": self.e_rcm_max_mm,
            "e_rcm_rms_mm": float(np.sqrt(np.mean(self.e_rcm_mm**2))) if len(self.t_s) else float("nan"),
            "velocity_saturated_steps": int(np.count_nonzero(self.saturated)),
            "max_velocity_ratio": self.max_velocity_ratio(),
            "joint_limit_events": list(self.limit_events),
            "completed": self.completed,
            "stopped_reason": self.stopped_reason,
        }


def _check_inputs(
    t_s: Any, desired_mm: Any, rcm_mm: Any, q0: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    X = np.asarray(desired_mm, dtype=float)
    rcm = np.asarray(rcm_mm, dtype=float)
    q0 = np.asarray(q0, dtype=float)
    if t.ndim != 1 or len(t) < 2:
        raise ReproductionError(f"t_s: expected shape (m,) with m >= 2 samples, got shape {t.shape}")
    if X.shape != (len(t), 3):
        raise ReproductionError(f"desired_mm: expected shape ({len(t)}, 3) to match t_s, got shape {X.shape}")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(X)):
        raise ReproductionError("t_s / desired_mm contain NaN or inf; drop invalid samples before reproducing")
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ReproductionError(
            f"t_s must increase strictly; sample {i + 1} ({t[i + 1]:.6f} s) does not come after {t[i]:.6f} s"
        )
    duration = float(t[-1] - t[0])
    if duration > MAX_REPRODUCTION_S:
        raise ReproductionError(
            f"X_d lasts {duration:.3g} s (t_s {t[0]:.3g} to {t[-1]:.3g} s); the longest reproduction is "
            f"{MAX_REPRODUCTION_S:g} s: check that t_s is in seconds and that the file is the learned trajectory"
        )
    dt = np.diff(t)
    i = int(np.argmax(dt))
    if len(dt) >= 2 and dt[i] > max(GAP_FACTOR * float(np.median(dt)), GAP_MIN_S):
        raise ReproductionError(
            f"X_d has a gap of {dt[i]:.3g} s between samples {i} and {i + 1} ({t[i]:.3f} s and {t[i + 1]:.3f} s; "
            f"the samples are {float(np.median(dt)):.3g} s apart elsewhere); a reproduction never invents the "
            "trajectory across a gap: learn X_d again (`study learn`) or reproduce one complete stretch"
        )
    if rcm.shape != (3,) or not np.all(np.isfinite(rcm)):
        raise ReproductionError(f"rcm_mm: expected 3 finite numbers, got {rcm.tolist()}")
    if q0.shape != (7,) or not np.all(np.isfinite(q0)):
        raise ReproductionError(f"q0: expected 7 finite joint angles (rad), got shape {q0.shape}")
    return t, X, rcm, q0


def refuse_invalid_samples(source: object, t_s: np.ndarray, valid: np.ndarray) -> None:
    """Raise if any sample of a desired trajectory is invalid (``valid`` = 0 or a NaN position).

    A reproduction follows X_d as given: it is never interpolated across missing samples (the run
    would record invented positions as the desired ones).  The message names the rows (0-based data
    rows) and times of every invalid stretch.

    Raises
    ------
    ReproductionError
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.all():
        return
    bad = ~valid
    starts = np.flatnonzero(bad & ~np.concatenate([[False], bad[:-1]]))
    ends = np.flatnonzero(bad & ~np.concatenate([bad[1:], [False]]))
    t = np.asarray(t_s, dtype=float)
    stretches = [
        f"data rows {a}-{b} (t_s {t[a]:.3f}-{t[b]:.3f} s)" if b > a else f"data row {a} (t_s {t[a]:.3f} s)"
        for a, b in zip(starts[:5], ends[:5], strict=True)
    ]
    more = f" and {len(starts) - 5} more stretch(es)" if len(starts) > 5 else ""
    raise ReproductionError(
        f"{source}: {int(bad.sum())} of {len(valid)} samples of the desired trajectory are invalid "
        f"({', '.join(stretches)}{more}); a reproduction never interpolates across them: learn X_d again "
        "(`study learn` leaves gaps out) or give a trajectory without invalid samples"
    )


def resample_desired(
    t_s: np.ndarray, desired_mm: np.ndarray, period_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X_d and its velocity on the control grid: a cubic interpolating spline through the samples.

    Returns
    -------
    t : ndarray, shape (k,)
        ``t_s[0] + i * period_s``, the last one at or just after ``t_s[-1]`` (the target holds
        still at X_d(t_end) from there).
    xd_m : ndarray, shape (k, 3)
    vd_m_s : ndarray, shape (k, 3)
    """
    k = min(3, len(t_s) - 1)
    spline = make_interp_spline(t_s, desired_mm / 1000.0, k=k)
    n = int(np.ceil((t_s[-1] - t_s[0]) / period_s - 1e-9)) + 1
    t = t_s[0] + np.arange(n) * period_s
    inside = np.minimum(t, t_s[-1])
    vd = spline.derivative()(inside)
    vd[t > t_s[-1]] = 0.0
    return t, spline(inside), vd


@dataclass
class _LoopRows:
    """What :func:`_control_loop` recorded, one row per control period.

    The vectors are flat lists of Python floats, row after row (7 joint values or 3 coordinates
    per period): one array conversion of a flat list costs half of one of a list of rows.
    """

    q: list[float] = field(default_factory=list)
    q_cmd: list[float] = field(default_factory=list)
    qd: list[float] = field(default_factory=list)
    tip: list[float] = field(default_factory=list)
    axis: list[float] = field(default_factory=list)
    saturated: list[bool] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    stopped: str | None = None


def _control_loop(
    t: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    rcm_m: np.ndarray,
    q0: np.ndarray,
    robot: LWR4,
    settings: ControllerSettings,
) -> _LoopRows:
    """The control loop of :func:`reproduce` from ``q0``: command, integration, limits, execution model.

    Every per-step vector is a list of Python floats (numpy's cost per call on 3- and 7-vectors is
    larger than their arithmetic) and each float operation is the one the array code did, in the
    same order, so the run is the same to the last bit; :func:`reproduce` makes the arrays.

    Parameters
    ----------
    t, xd, vd : ndarray
        The control grid and X_d, dX_d/dt on it (:func:`resample_desired`).
    rcm_m, q0 : ndarray
    robot : LWR4
    settings : ControllerSettings
    """
    T = settings.period_s
    # execution model: the joints follow the command `delay` periods late through a first-order lag
    delay = settings.execution_delay_cycles
    tau = settings.servo_time_constant_s
    ideal = delay == 0 and tau == 0.0
    alpha = 1.0 if tau == 0.0 else 1.0 - float(np.exp(-T / tau))
    L = robot.tool_length_m
    D = robot.wrist_to_tip_m
    limits = robot.position_limits_rad.tolist()
    velocity_limits = robot.velocity_limits_rad_s.tolist()
    rcm = rcm_m.tolist()
    xd_rows, vd_rows = xd.tolist(), vd.tolist()
    stop_rcm = settings.stop_rcm_error_m
    rows = _LoopRows()
    at_limit = [False] * 7
    q = q0.tolist()
    q_act = q
    for k in range(len(t)):
        chain = chain_floats(q, L)
        rows.q_cmd += q
        if ideal:
            q_act, executed = q, chain
        else:
            late = 7 * max(k - delay, 0)
            q_act = [a + alpha * (c - a) for a, c in zip(q_act, rows.q_cmd[late : late + 7])]
            executed = chain_floats(q_act, L)
        rows.q += q_act
        rows.tip += executed[3]
        rows.axis += executed[4]
        if stop_rcm is not None:
            e_rcm_m = line_distance_floats(rcm, executed[3], executed[4])
            if e_rcm_m > stop_rcm:
                rows.stopped = (
                    f"e_rcm {e_rcm_m * 1e3:.2f} mm exceeded the maximum {stop_rcm * 1e3:.2f} mm at t = {t[k]:.3f} s"
                )
                rows.qd += [0.0] * 7
                rows.saturated.append(False)
                break
        positions, axes, _, tip, axis = chain
        J, Jw = tip_and_wrist_jacobians(positions, axes, axis, D)
        qd, _, saturated, _ = _command(
            J, Jw, tip, positions[15:18], axis, xd_rows[k], vd_rows[k], rcm, D, velocity_limits, settings
        )
        rows.qd += qd
        rows.saturated.append(saturated)
        q = [a + w * T for a, w in zip(q, qd)]
        over = list(map(gt, map(abs, q), limits))
        if True in over:
            for i, (now, before) in enumerate(zip(over, at_limit)):
                if now and not before:
                    rows.events.append(
                        f"A{i + 1} reached its limit {np.degrees(limits[i]):.0f} deg at t = {t[k] + T:.3f} s"
                    )
            q = [min(max(a, -m), m) for a, m in zip(q, limits)]
        at_limit = over
    return rows


def reproduce(
    t_s: np.ndarray,
    desired_mm: np.ndarray,
    rcm_mm: np.ndarray,
    q0: np.ndarray,
    *,
    robot: LWR4 | None = None,
    period_s: float | None = None,
    settings: ControllerSettings | None = None,
) -> ReproductionRun:
    """Reproduce a learned trajectory X_d under the RCM constraint (Sec. II-E, eqs. 13-15).

    The run starts with the paper's manual insertion: the configuration with the tip at X_d(0) and
    the shaft through the RCM, solved by :func:`solve_rcm_ik` warm-started from ``q0``.  The
    controller then integrates ``q += qdot * period`` at every control period (the simulated robot
    executes the command exactly; on the real arm FRI does).

    Parameters
    ----------
    t_s : array-like, shape (m,)
        Sample times of X_d (s), strictly increasing.
    desired_mm : array-like, shape (m, 3)
        X_d in {B} (mm).
    rcm_mm : array-like, shape (3,)
        The RCM point in {B} (mm).
    q0 : array-like, shape (7,)
        Warm start for the manual insertion (rad), e.g. the protocol's ``home_deg``.
    robot : LWR4, optional
        Default ``LWR4(0.300)``, the protocol's 300 mm shaft.
    period_s : float, optional
        Control period (s); overrides ``settings.period_s`` (default 0.001 s, FRI's 1 ms cycle).
    settings : ControllerSettings, optional

    Returns
    -------
    ReproductionRun

    Raises
    ------
    ReproductionError
        Malformed input, or no feasible manual-insertion configuration at X_d(0) (the message gives
        the solver's reason).
    """
    t_in, X, rcm, q0 = _check_inputs(t_s, desired_mm, rcm_mm, q0)
    robot = robot or LWR4(DEFAULT_TOOL_LENGTH_M)
    settings = settings or ControllerSettings()
    if period_s is not None:
        settings = replace(settings, period_s=float(period_s))
    rcm_m = rcm / 1000.0
    t, xd, vd = resample_desired(t_in, X, settings.period_s)

    start = solve_rcm_ik(xd[0], rcm_m, q0, robot, depth_range_m=settings.depth_range_m)
    if not start.feasible:
        raise ReproductionError(
            f"manual insertion impossible: no configuration puts the tip at X_d(0) = {np.round(X[0], 1).tolist()} mm "
            f"with the shaft through the RCM {np.round(rcm, 1).tolist()} mm ({start.status.value}: {start.message})"
        )
    rows = _control_loop(t, xd, vd, rcm_m, start.q, robot, settings)
    if rows.stopped:
        log.warning("reproduction stopped: %s", rows.stopped)
    k_end = len(rows.saturated)
    t, xd = t[:k_end], xd[:k_end]
    Q, Q_cmd, QD = (np.array(r, dtype=float).reshape(k_end, 7) for r in (rows.q, rows.q_cmd, rows.qd))
    tip, axis = (np.array(r, dtype=float).reshape(k_end, 3) for r in (rows.tip, rows.axis))
    saturated = np.array(rows.saturated, dtype=bool)
    e_tra = np.linalg.norm(tip - xd, axis=1) * 1000.0
    e_rcm_mm = np.asarray(rcm_distance(rcm_m, tip, axis)) * 1000.0
    return ReproductionRun(
        t_s=t,
        q=Q,
        qd=QD,
        tip_mm=tip * 1000.0,
        axis=axis,
        desired_mm=xd * 1000.0,
        e_tra_mm=e_tra,
        e_rcm_mm=e_rcm_mm,
        rcm_mm=rcm,
        start=start,
        saturated=saturated,
        limit_events=rows.events,
        stopped_reason=rows.stopped,
        settings=settings,
        tool_length_m=robot.tool_length_m,
        q_cmd=Q_cmd,
    )
