"""The simulated LWR 4+ behind the virtual KRC: position control and hand guiding (floats and numpy).

Two behaviours, chosen by the KRC's control scheme:

* **joint position** (``FRI_CTRL_POSITION``, or joint impedance with non-zero stiffness): the arm
  follows the commanded joint positions, each joint limited to its maximum velocity (``docs/robot.md``)
  and clipped to its position limits;
* **gravity compensation** (joint impedance with zero stiffness, modality M1): the arm is an
  admittance driven by the hand.  The simulated hand pulls the tool tip with a spring-damper towards
  where the participant wants it; the tip responds as an effective mass ``m`` with viscous damping
  ``b`` (the gravity-compensated arm's inertia and joint friction)::

      m dv/dt = F_hand - b v,     F_hand = k_h (x_hand - x_tip) + d_h (v_hand - v)

  The instrument passes through the port at the RCM, which pushes the shaft back towards it: the
  shaft point nearest the RCM moves laterally with ``k_rcm * e`` (a stiff trocar).  Both are solved
  as one 5-row task (3 tip rows, 2 lateral RCM rows) by least squares; the remaining two degrees of
  freedom (elbow, shaft roll) stay still, as a passive redundant arm in gravity compensation does.

The hand's target comes from :func:`study.sim.participant.demonstrate` with the modality
``"kinesthetic"`` (its low-frequency deviation and 8--12 Hz tremor); the arm's inertia filters the
tremor, as on the real robot.  Units: metres, radians, seconds, newtons.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from study.robot.kinematics import (
    LWR4,
    POSITION_LIMITS_RAD,
    VELOCITY_LIMITS_RAD_S,
    chain_floats,
    tip_jacobian_rows,
)
from study.robot.rcm import perpendicular_basis_floats, rcm_offset

__all__ = ["AdmittanceParams", "ArmPose", "SimulatedArm", "arm_pose", "initial_configuration", "shaft_rcm_error_m"]


@dataclass(frozen=True)
class AdmittanceParams:
    """Hand-guiding dynamics (SI units)."""

    effective_mass_kg: float = 3.0
    damping_ns_m: float = 30.0
    hand_stiffness_n_m: float = 400.0
    hand_damping_ns_m: float = 10.0
    rcm_gain_1_s: float = 40.0
    max_hand_force_n: float = 40.0


def shaft_rcm_error_m(flange2base: np.ndarray, rcm_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral error of the shaft at the RCM (eq. 17, e_rcm as a vector).

    Returns
    -------
    e : ndarray, shape (3,)
        From the shaft point nearest the RCM to the RCM (m), perpendicular to the shaft.
    p_c : ndarray, shape (3,)
        That shaft point in {B} (m).
    """
    return _shaft_rcm_error(flange2base[:3, 3], flange2base[:3, 2], rcm_m)


def _shaft_rcm_error(p_f: np.ndarray, a: np.ndarray, rcm_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e, d = rcm_offset(rcm_m, p_f, a)
    return e, p_f + d * a


_NO_ROWS = np.zeros((0, 7))
_NO_ROWS.flags.writeable = False
_NO_ERROR = np.zeros(0)
_NO_ERROR.flags.writeable = False
_LOWER_RAD = tuple((-POSITION_LIMITS_RAD).tolist())
_UPPER_RAD = tuple(POSITION_LIMITS_RAD.tolist())
_VELOCITY_LIMITS = tuple(VELOCITY_LIMITS_RAD_S.tolist())
_ZEROS_3 = (0.0, 0.0, 0.0)
_RCM_ROWS = (0.0,) * 14  # ArmPose.task's rows 4 and 5 until the guiding step writes them
#: the hand's force is measured with its exact norm (one BLAS dot) only when the float sum of squares is this
#: close to the cap or above it: that sum is within a few ulps of the dot's, so below the margin the cap cannot apply
_CAP_MARGIN = 1e-9


@dataclass(slots=True, eq=False)
class ArmPose:
    """Forward kinematics of one configuration, as the arm's and the measurement's every cycle need it.

    Attributes
    ----------
    positions, axes : list of 21 float
        Joint origins and unit axes A1..A7 in {B}, row after row (:func:`~study.robot.kinematics.chain_floats`).
    rotation : tuple of 9 float
        The flange rotation, row after row.
    tip, axis : tuple of 3 float
        The tool tip (m) and the unit shaft direction ``a``.
    tip_jacobian : ndarray, shape (3, 7)
        Position Jacobian of the tip, columns ``z_i x (X - p_i)``.
    task : ndarray, shape (5, 7)
        The guiding task's rows: ``tip_jacobian`` (a view of its first three) and the two RCM rows, written
        by the guiding step (the arm's only one at this pose).
    axes_t : ndarray, shape (3, 7)
        The joint axes as columns (the transpose of their (7, 3) rows).
    rcm_basis, rcm_turned : ndarray, shape (2, 3)
        Rows ``(u, w)`` perpendicular to ``a`` (:func:`~study.robot.rcm.perpendicular_basis`) and ``(w, -u)``.
    axis_cross : ndarray, shape (3, 3)
        Its product with ``axes_t`` has the columns ``z_i x a``.
    """

    positions: list[float]
    axes: list[float]
    rotation: tuple[float, ...]
    tip: tuple[float, float, float]
    axis: tuple[float, float, float]
    tip_jacobian: np.ndarray
    task: np.ndarray
    axes_t: np.ndarray
    rcm_basis: np.ndarray
    rcm_turned: np.ndarray
    axis_cross: np.ndarray


def arm_pose(q: Sequence[float], tool_length_m: float) -> ArmPose:
    """:class:`ArmPose` of the joint angles ``q`` (7 floats, rad): one chain pass, the Jacobian in floats.

    The tip Jacobian's cross products are elementwise, so floats give the bits numpy's would.  One array
    holds it, room for the RCM rows, the joint axes and the small matrices of the cycle's products
    (numpy's cost is per call, not per element).
    """
    positions, axes, rotation, tip, axis = chain_floats(q, tool_length_m)
    row_x, row_y, row_z = tip_jacobian_rows(positions, axes, tip)
    ux, uy, uz, wx, wy, wz = perpendicular_basis_floats(axis)
    ax, ay, az = axis
    buf = np.array(
        (
            *row_x,
            *row_y,
            *row_z,
            *_RCM_ROWS,
            *axes,
            *(ux, uy, uz, wx, wy, wz),
            *(wx, wy, wz, -ux, -uy, -uz),
            *(0.0, az, -ay, -az, 0.0, ax, ay, -ax, 0.0),
        )
    )
    task = buf[:35].reshape(5, 7)
    return ArmPose(
        positions,
        axes,
        rotation,
        tip,
        axis,
        tip_jacobian=task[:3],
        task=task,
        axes_t=buf[35:56].reshape(7, 3).T,
        rcm_basis=buf[56:62].reshape(2, 3),
        rcm_turned=buf[62:68].reshape(2, 3),
        axis_cross=buf[68:].reshape(3, 3),
    )


def _rcm_task(pose: ArmPose, rcm_m: Sequence[float], rows: np.ndarray) -> tuple[float, float]:
    """The 2-row RCM task for the RCM at ``rcm_m`` (3 floats): its rows (2, 7) written into ``rows``, its
    error (2 floats) returned.

    The rows are the lateral velocity, in the basis ``(u, w)`` perpendicular to the shaft axis ``a``,
    of the shaft point ``p_c = X + d a`` nearest the RCM: its Jacobian is ``J_tip + d (z_i x a)``, and
    with ``w = a x u`` the rows ``(u, w) (z_i x a)`` are ``(z_i . w, -z_i . u)``, so no second set of
    cross products is needed.  The two products stay matrix products (BLAS rounds them with fused
    multiply-adds; floats would not give the same bits).
    """
    (rx, ry, rz), (tx, ty, tz), (ax, ay, az) = rcm_m, pose.tip, pose.axis
    # eq. (17) as a vector, as rcm_offset writes it (without its array): p_c = tip + d a, e = P_rcm - p_c
    d = (rx - tx) * ax + (ry - ty) * ay + (rz - tz) * az
    ex, ey, ez = rx - (tx + d * ax), ry - (ty + d * ay), rz - (tz + d * az)
    np.matmul(pose.rcm_basis, pose.tip_jacobian, out=rows)
    rows += d * (pose.rcm_turned @ pose.axes_t)
    (ux, uy, uz), (wx, wy, wz) = pose.rcm_basis.tolist()
    return ux * ex + uy * ey + uz * ez, wx * ex + wy * ey + wz * ez


def _solve(A: np.ndarray, b: np.ndarray, damping: float = 1e-4) -> np.ndarray:
    """Damped least squares ``A qd = b`` (minimum-norm, robust near singularities)."""
    AAt = A @ A.T
    AAt.flat[:: AAt.shape[0] + 1] += damping**2
    return A.T @ np.linalg.solve(AAt, b)


def initial_configuration(
    model: LWR4,
    q_home: np.ndarray,
    tip_m: np.ndarray,
    rcm_m: np.ndarray | None,
    *,
    iterations: int = 300,
    tol_m: float = 1e-6,
) -> np.ndarray:
    """The joint configuration nearest ``q_home`` with the tool tip at ``tip_m`` and the shaft through the RCM.

    Parameters
    ----------
    model : LWR4
    q_home : ndarray, shape (7,), rad
    tip_m : ndarray, shape (3,)
    rcm_m : ndarray, shape (3,) or None

    Returns
    -------
    q : ndarray, shape (7,), rad

    Raises
    ------
    ValueError
        If the tip cannot be placed within 0.1 mm (the start point is out of reach under the RCM).
    """
    q = model.check_q(q_home).copy()
    tip_m = np.asarray(tip_m, dtype=float)
    rcm = None if rcm_m is None else np.asarray(rcm_m, dtype=float).tolist()
    err = np.inf
    for _ in range(iterations):
        pose = arm_pose(q.tolist(), model.tool_length_m)
        J_rcm, e_rcm = _NO_ROWS, _NO_ERROR
        if rcm is not None:
            J_rcm = np.empty((2, 7))
            e_rcm = np.array(_rcm_task(pose, rcm, J_rcm))
        e_tip = tip_m - np.array(pose.tip)
        err = max(float(np.linalg.norm(e_tip)), float(np.linalg.norm(e_rcm)) if e_rcm.size else 0.0)
        if err < tol_m:
            break
        A = np.vstack([pose.tip_jacobian, J_rcm])
        b = np.concatenate([e_tip, e_rcm])
        q = np.clip(q + _solve(A, b, 1e-3), -POSITION_LIMITS_RAD, POSITION_LIMITS_RAD)
    if err > 1e-4:
        raise ValueError(
            f"cannot place the tool tip at {np.round(tip_m * 1000, 1).tolist()} mm under the RCM "
            f"(residual {err * 1000:.2f} mm)"
        )
    return q


class SimulatedArm:
    """Joint state of the simulated arm and its two behaviours.

    The state is kept in Python floats and every elementwise step (the hand's spring-damper, the
    semi-implicit Euler, the velocity limit, the integration and the clipping) is written in floats in
    numpy's operation order, so it gives numpy's bits; the matrix products, the norm and the solve stay
    one numpy call each (their BLAS rounding is not a float loop's).  This runs every cycle of the
    virtual KRC, where the arrays' per-call cost was most of the arm's time.

    Parameters
    ----------
    model : LWR4
        Kinematics with the protocol's tool length.
    q0 : ndarray, shape (7,), rad
    rcm_m : ndarray, shape (3,) or None
        The port the instrument passes through (gravity compensation keeps the shaft near it).
    params : AdmittanceParams
    """

    def __init__(
        self, model: LWR4, q0: np.ndarray, rcm_m: np.ndarray | None = None, params: AdmittanceParams | None = None
    ) -> None:
        self.model = model
        self.q = model.check_q(q0)
        self._rcm = None if rcm_m is None else tuple(np.asarray(rcm_m, dtype=float).tolist())
        self.params = params or AdmittanceParams()
        self._qd = (0.0,) * 7
        self._tip_velocity = _ZEROS_3
        self._hand_force = _ZEROS_3
        self.n_velocity_limited = 0
        self.n_position_limited = 0

    @property
    def q(self) -> np.ndarray:
        """(7,) joint positions (rad), a new array (:attr:`q_floats` without one)."""
        return np.array(self._q)

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self._set_q(tuple(np.asarray(value, dtype=float).tolist()))

    def _set_q(self, q: tuple[float, ...]) -> None:
        self._q = q
        self._pose: ArmPose | None = None

    @property
    def rcm_m(self) -> np.ndarray | None:
        """(3,) the port (m), or None."""
        return None if self._rcm is None else np.array(self._rcm)

    @property
    def q_floats(self) -> tuple[float, ...]:
        """The joint positions (rad) as 7 floats."""
        return self._q

    @property
    def qd(self) -> np.ndarray:
        """(7,) joint velocities of the last cycle (rad/s)."""
        return np.array(self._qd)

    @property
    def tip_velocity(self) -> np.ndarray:
        """(3,) tip velocity of the last cycle (m/s)."""
        return np.array(self._tip_velocity)

    @property
    def hand_force(self) -> np.ndarray:
        """(3,) the hand's force on the tip in the last cycle (N)."""
        return np.array(self._hand_force)

    @property
    def hand_force_floats(self) -> tuple[float, float, float]:
        """:attr:`hand_force` as 3 floats."""
        return self._hand_force

    def pose(self) -> ArmPose:
        """Forward kinematics of the current ``q`` (one pass, kept until ``q`` changes)."""
        if self._pose is None:
            self._pose = arm_pose(self._q, self.model.tool_length_m)
        return self._pose

    def tip_m(self) -> np.ndarray:
        return np.array(self.pose().tip)

    def _limit(self, qd: list[float]) -> list[float]:
        ratio = max([abs(v) / limit for v, limit in zip(qd, _VELOCITY_LIMITS)])
        if ratio > 1.0:
            self.n_velocity_limited += 1
            qd = [v / ratio for v in qd]
        return qd

    def _integrate(self, qd: list[float], dt: float) -> None:
        q = self._q
        moved = [qi + v * dt for qi, v in zip(q, qd)]
        # np.clip's order (the upper bound last; a NaN stays NaN)
        clipped = [lo if x < lo else hi if x > hi else x for x, lo, hi in zip(moved, _LOWER_RAD, _UPPER_RAD)]
        if True in [c != x for c, x in zip(clipped, moved)]:  # != as np.any(clipped != q): a NaN counts
            self.n_position_limited += 1
        self._qd = tuple([(c - qi) / dt for c, qi in zip(clipped, q)])
        self._set_q(tuple(clipped))

    def hold(self, dt: float) -> None:
        """Brakes / KRL position hold: the arm stays where it is."""
        self._qd = (0.0,) * 7
        self._tip_velocity = _ZEROS_3
        self._hand_force = _ZEROS_3

    def follow(self, q_cmd: np.ndarray | Sequence[float], dt: float) -> None:
        """One cycle of joint position control towards ``q_cmd`` (7,) rad within the velocity limits."""
        cmd = np.asarray(q_cmd, dtype=float).tolist()
        self._integrate(self._limit([(c - qi) / dt for c, qi in zip(cmd, self._q)]), dt)
        self._tip_velocity = _ZEROS_3
        self._hand_force = _ZEROS_3

    def _hand(self, hand_tip_m: Sequence[float], hand_velocity_m_s: Sequence[float]) -> tuple[float, float, float]:
        """The hand's spring-damper force on the tip (N), capped at ``max_hand_force_n``."""
        p = self.params
        k, c = p.hand_stiffness_n_m, p.hand_damping_ns_m
        (tx, ty, tz), (vx, vy, vz) = self.pose().tip, self._tip_velocity
        hx, hy, hz = hand_tip_m
        hvx, hvy, hvz = hand_velocity_m_s
        fx, fy, fz = k * (hx - tx) + c * (hvx - vx), k * (hy - ty) + c * (hvy - vy), k * (hz - tz) + c * (hvz - vz)
        cap = p.max_hand_force_n
        if fx * fx + fy * fy + fz * fz < cap * cap * (1.0 - _CAP_MARGIN):
            return fx, fy, fz
        norm = float(np.linalg.norm(np.array((fx, fy, fz))))
        if norm > cap:
            s = cap / norm
            return fx * s, fy * s, fz * s
        return fx, fy, fz

    def guide(self, hand_tip_m: Sequence[float], hand_velocity_m_s: Sequence[float], dt: float) -> None:
        """One cycle of gravity compensation with the hand pulling the tip towards ``hand_tip_m`` (3,)."""
        p = self.params
        pose = self.pose()
        J_tip = pose.tip_jacobian
        self._hand_force = fx, fy, fz = self._hand(hand_tip_m, hand_velocity_m_s)
        # semi-implicit Euler of m dv/dt = F - b v (stable for any dt with the implicit damping term)
        m = p.effective_mass_kg
        denom = 1.0 + dt * p.damping_ns_m / m
        vx, vy, vz = self._tip_velocity
        v_new = ((vx + dt * fx / m) / denom, (vy + dt * fy / m) / denom, (vz + dt * fz / m) / denom)
        if self._rcm is None:
            A, b = J_tip, np.array(v_new)
        else:
            A = pose.task
            e0, e1 = _rcm_task(pose, self._rcm, A[3:])
            gain = p.rcm_gain_1_s
            b = np.array((*v_new, gain * e0, gain * e1))
        self._integrate(self._limit(_solve(A, b).tolist()), dt)
        self._tip_velocity = tuple((J_tip @ np.array(self._qd)).tolist())
