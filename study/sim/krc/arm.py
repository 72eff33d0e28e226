"""The simulated LWR 4+ behind the virtual KRC: position control and hand guiding (numpy model).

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

from dataclasses import dataclass

import numpy as np

from study.robot.kinematics import LWR4, POSITION_LIMITS_RAD, VELOCITY_LIMITS_RAD_S, ChainState, chain_state
from study.robot.rcm import perpendicular_basis, rcm_offset

__all__ = ["AdmittanceParams", "SimulatedArm", "initial_configuration", "shaft_rcm_error_m"]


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


def _task(
    model: LWR4,
    q: np.ndarray,
    rcm_m: np.ndarray | None,
    state: ChainState | None = None,
    J_tip: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, ChainState, np.ndarray, np.ndarray]:
    """Tip position (3,), tip Jacobian (3, 7), the chain state and the 2-row RCM task (rows (2, 7), error (2,)).

    One pass of :func:`~study.robot.kinematics.chain_state` (pass ``state``, and ``J_tip``, if they
    are already known for ``q``).  The tip Jacobian's columns are ``z_i x (X - p_i)``.  The RCM rows are the lateral
    velocity, in the basis ``(u, w)`` perpendicular to the shaft axis ``a``, of the shaft point
    ``p_c = X + d a`` nearest the RCM: its Jacobian is ``J_tip + d (z_i x a)``, and with
    ``w = a x u`` the rows ``(u, w) (z_i x a)`` are ``(z_i . w, -z_i . u)``, so no second set of
    cross products is needed (this runs every cycle of the virtual KRC).
    """
    s = state if state is not None else chain_state(q, model.tool_length_m)
    tip = s.tip_m
    if J_tip is None:
        J_tip = s.position_jacobian(tip)
    if rcm_m is None:
        return tip, J_tip, s, _NO_ROWS, _NO_ERROR
    a = s.axis
    e, d = rcm_offset(rcm_m, tip, a)  # eq. (17) as a vector; p_c = tip + d a
    ex, ey, ez = e.tolist()
    basis = perpendicular_basis(a)
    (ux, uy, uz), (wx, wy, wz) = basis.tolist()
    e_rcm = np.array([ux * ex + uy * ey + uz * ez, wx * ex + wy * ey + wz * ez])
    J_rcm = basis @ J_tip + d * (np.array([[wx, wy, wz], [-ux, -uy, -uz]]) @ s.joint_axes.T)
    return tip, J_tip, s, J_rcm, e_rcm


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
    err = np.inf
    for _ in range(iterations):
        tip, J_tip, _, J_rcm, e_rcm = _task(model, q, rcm_m)
        e_tip = tip_m - tip
        err = max(float(np.linalg.norm(e_tip)), float(np.linalg.norm(e_rcm)) if e_rcm.size else 0.0)
        if err < tol_m:
            break
        A = np.vstack([J_tip, J_rcm])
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
        self._state: ChainState | None = None
        self._tip_jacobian: np.ndarray | None = None
        self.q = model.check_q(q0).copy()
        self.qd = np.zeros(7)
        self.rcm_m = None if rcm_m is None else np.asarray(rcm_m, dtype=float)
        self.params = params or AdmittanceParams()
        self.tip_velocity = np.zeros(3)
        self.hand_force = np.zeros(3)
        self.n_velocity_limited = 0
        self.n_position_limited = 0

    @property
    def q(self) -> np.ndarray:
        """(7,) joint positions (rad)."""
        return self._q

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self._q = value
        self._state = None

    def state(self) -> ChainState:
        """Forward kinematics of the current ``q`` (one pass, kept until ``q`` changes)."""
        if self._state is None:
            self._state = chain_state(self._q, self.model.tool_length_m)
            self._tip_jacobian = None
        return self._state

    def tip_jacobian(self) -> np.ndarray:
        """(3, 7) position Jacobian of the tool tip at the current ``q`` (kept with :meth:`state`)."""
        st = self.state()
        if self._tip_jacobian is None:
            self._tip_jacobian = st.position_jacobian(st.tip_m)
        return self._tip_jacobian

    def tip_m(self) -> np.ndarray:
        return self.state().tip_m.copy()

    def _limit(self, qd: np.ndarray) -> np.ndarray:
        ratio = float(np.max(np.abs(qd) / VELOCITY_LIMITS_RAD_S))
        if ratio > 1.0:
            self.n_velocity_limited += 1
            qd = qd / ratio
        return qd

    def _integrate(self, qd: np.ndarray, dt: float) -> None:
        q = self.q + qd * dt
        clipped = np.clip(q, -POSITION_LIMITS_RAD, POSITION_LIMITS_RAD)
        if np.any(clipped != q):
            self.n_position_limited += 1
        self.qd = (clipped - self.q) / dt
        self.q = clipped

    def hold(self, dt: float) -> None:
        """Brakes / KRL position hold: the arm stays where it is."""
        self.qd[:] = 0.0
        self.tip_velocity[:] = 0.0
        self.hand_force[:] = 0.0

    def follow(self, q_cmd: np.ndarray, dt: float) -> None:
        """One cycle of joint position control towards ``q_cmd`` (7,) rad within the velocity limits."""
        qd = self._limit((np.asarray(q_cmd, dtype=float) - self.q) / dt)
        self._integrate(qd, dt)
        self.tip_velocity[:] = 0.0
        self.hand_force[:] = 0.0

    def guide(self, hand_tip_m: np.ndarray, hand_velocity_m_s: np.ndarray, dt: float) -> None:
        """One cycle of gravity compensation with the hand pulling the tip towards ``hand_tip_m`` (3,)."""
        p = self.params
        tip, J_tip, _, J_rcm, e_rcm = _task(self.model, self.q, self.rcm_m, self.state(), self.tip_jacobian())
        v = self.tip_velocity
        force = p.hand_stiffness_n_m * (hand_tip_m - tip) + p.hand_damping_ns_m * (hand_velocity_m_s - v)
        norm = float(np.linalg.norm(force))
        if norm > p.max_hand_force_n:
            force *= p.max_hand_force_n / norm
        self.hand_force = force
        # semi-implicit Euler of m dv/dt = F - b v (stable for any dt with the implicit damping term)
        v_new = (v + dt * force / p.effective_mass_kg) / (1.0 + dt * p.damping_ns_m / p.effective_mass_kg)
        A = np.vstack([J_tip, J_rcm])
        b = np.concatenate([v_new, p.rcm_gain_1_s * e_rcm])
        qd = self._limit(_solve(A, b))
        self._integrate(qd, dt)
        self.tip_velocity = J_tip @ self.qd
