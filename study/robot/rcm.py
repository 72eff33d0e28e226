"""RCM geometry (eq. 17) and the RCM-constrained configuration solver of modality M2.

The instrument is a straight shaft along the flange z axis, so the wrist point q_w (A6 origin), the
flange and the tip all lie on the shaft line, the wrist ``L + 0.078 m`` behind the tip.  A
configuration respects the remote centre of motion (RCM) when that line passes through the RCM
point; its tip is at the target when ``phi(q) = X``.  Together that is a 5-dimensional task
(3 for the tip, 2 for the direction of the shaft) for a 7-joint arm: the elbow swivel and the
rotation of A7 about the shaft are free, and the solver spends them on staying close to the
previous configuration (minimum-norm steps from the warm start).

Everything here is in metres and radians, in the robot base frame {B}.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from study.robot.kinematics import JOINT_OFFSETS_M, LWR4, chain_floats, chain_state, tip_jacobian_rows

__all__ = [
    "RcmIkResult",
    "RcmStatus",
    "insertion_depth",
    "perpendicular_basis",
    "perpendicular_basis_floats",
    "rcm_distance",
    "rcm_offset",
    "reach_shell_m",
    "solve_rcm_ik",
]

log = logging.getLogger(__name__)

Point = tuple[float, float, float]

#: shoulder (A2) height above the base plate, and the upper / lower arm lengths (A2-A4, A4-A6)
_SHOULDER_M = np.array([0.0, 0.0, float(JOINT_OFFSETS_M[0] + JOINT_OFFSETS_M[1])])
_UPPER_ARM_M = float(JOINT_OFFSETS_M[2] + JOINT_OFFSETS_M[3])
_FOREARM_M = float(JOINT_OFFSETS_M[4] + JOINT_OFFSETS_M[5])


#: How close (rad) to a joint limit a stalled answer must be for the failure to be the limit's
LIMIT_STALL_RAD = float(np.radians(1.0))


class RcmStatus(str, Enum):
    """Outcome of :func:`solve_rcm_ik`, shown live on the console and the headset."""

    FEASIBLE = "feasible"
    OUT_OF_REACH = "out_of_reach"  # the wrist point the RCM requires is outside the arm's reach
    JOINT_LIMIT = "joint_limit"  # reachable in principle, but only beyond a joint limit
    INSERTION_DEPTH = "insertion_depth"  # tip too shallow / too deep below the RCM (or above it)
    NOT_CONVERGED = "not_converged"  # the iteration did not meet the tolerance (e.g. near a singularity)


@dataclass(frozen=True, eq=False)
class RcmIkResult:
    """Result of :func:`solve_rcm_ik`.

    Attributes
    ----------
    q : ndarray, shape (7,)
        Best configuration found (rad), within the joint limits, also when infeasible (for display).
    status : RcmStatus
    tip_error_m : float
        ``||phi(q) - X_target||``.
    rcm_error_m : float
        Distance from the RCM to the shaft line at ``q`` (eq. 17).
    insertion_depth_m : float
        Signed distance of the tip beyond the RCM along the shaft at ``q`` (negative: tip above it).
    iterations : int
        Newton / damped-least-squares iterations used.
    message : str
        One line for a person: what is wrong and by how much (empty when feasible).
    cold_start : bool
        True when the warm start did not converge and the solver restarted from a geometric seed
        (the configuration may then jump away from ``q_prev``).
    """

    q: np.ndarray
    status: RcmStatus
    tip_error_m: float
    rcm_error_m: float
    insertion_depth_m: float
    iterations: int = 0
    message: str = ""
    cold_start: bool = False

    @property
    def feasible(self) -> bool:
        return self.status is RcmStatus.FEASIBLE


def rcm_distance(rcm_m: np.ndarray, tip_m: np.ndarray, axis: np.ndarray) -> np.ndarray | float:
    """Distance from the RCM point to the instrument axis line, eq. (17) right.

    ``e_rcm = ||u1 x u2|| / ||u2||`` with ``u1 = X_r - P_rcm`` (RCM to tip) and ``u2`` the shaft
    direction.  Any unit is fine as long as ``rcm_m`` and ``tip_m`` share it.  The one
    implementation of e_rcm: the controller, the FRI stream guard, the virtual KRC and the analysis
    call it (or :func:`rcm_offset`, its vector form).

    Parameters
    ----------
    rcm_m : array-like, shape (3,) or (n, 3)
    tip_m : array-like, shape (3,) or (n, 3)
    axis : array-like, shape (3,) or (n, 3)
        Shaft direction (need not be unit length; must not be zero).

    Returns
    -------
    float, or ndarray of shape (n,) when any input has rows.
    """
    rcm = np.asarray(rcm_m, dtype=float)
    tip = np.asarray(tip_m, dtype=float)
    u2 = np.asarray(axis, dtype=float)
    for name, v in (("rcm_m", rcm), ("tip_m", tip), ("axis", u2)):
        if v.shape[-1:] != (3,) or v.ndim > 2:
            raise ValueError(f"rcm_distance: {name} must have shape (3,) or (n, 3), got shape {v.shape}")
    norm2 = np.linalg.norm(u2, axis=-1)
    if np.any(norm2 == 0) or not np.all(np.isfinite(norm2)):
        raise ValueError("rcm_distance: axis must be a finite, non-zero direction")
    u1 = tip - rcm
    d = np.linalg.norm(np.cross(u1, u2), axis=-1) / norm2
    return float(d) if np.ndim(d) == 0 else d


def rcm_offset(rcm_m: np.ndarray, point_m: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, float]:
    """Eq. (17) as a vector: from the shaft line's point nearest the RCM to the RCM.

    With the unit shaft direction ``a`` and any point ``X`` on the shaft line (the tip, the flange),
    the nearest point is ``p_c = X + d a`` with ``d = (P_rcm - X) . a``, and the offset is
    ``e = P_rcm - p_c``; ``||e||`` is e_rcm of :func:`rcm_distance`.  Written out in floats for one
    configuration: the virtual KRC evaluates it every cycle.

    Parameters
    ----------
    rcm_m : array-like, shape (3,)
        P_rcm.
    point_m : array-like, shape (3,)
        A point of the shaft line, in the unit of ``rcm_m``.
    axis : array-like, shape (3,)
        Unit shaft direction ``a``.

    Returns
    -------
    e : ndarray, shape (3,)
        ``P_rcm - p_c``, perpendicular to ``a``.
    d : float
        Signed distance of ``p_c`` from ``point_m`` along ``a``.
    """
    ax, ay, az = float(axis[0]), float(axis[1]), float(axis[2])
    tx, ty, tz = float(point_m[0]), float(point_m[1]), float(point_m[2])
    rx, ry, rz = float(rcm_m[0]), float(rcm_m[1]), float(rcm_m[2])
    d = (rx - tx) * ax + (ry - ty) * ay + (rz - tz) * az
    return np.array([rx - (tx + d * ax), ry - (ty + d * ay), rz - (tz + d * az)]), d


def insertion_depth(rcm_m: np.ndarray, tip_m: np.ndarray, axis: np.ndarray) -> np.ndarray | float:
    """Signed insertion depth: how far the tip is beyond the RCM along the unit shaft direction.

    Parameters
    ----------
    rcm_m, tip_m, axis : array-like, shape (3,) or (n, 3)
        ``axis`` points from the flange to the tip (unit length).
    """
    d = np.einsum("...i,...i->...", np.asarray(tip_m, float) - np.asarray(rcm_m, float), np.asarray(axis, float))
    return float(d) if np.ndim(d) == 0 else d


def reach_shell_m() -> tuple[float, float]:
    """Radii (m) of the shell around the shoulder (A2) that the wrist point can reach.

    The outer radius is the stretched arm (A2-A4 + A4-A6); the inner one is the distance with the
    elbow A4 at its 120 degree limit.
    """
    a, b = _UPPER_ARM_M, _FOREARM_M
    inner = float(np.sqrt(a * a + b * b - 2 * a * b * np.cos(np.pi - np.radians(120.0))))
    return inner, a + b


#: :func:`reach_shell_m`, computed once: the solver asks for it every frame
_REACH_SHELL_M = reach_shell_m()


def _check_vec(name: str, v: np.ndarray, n: int) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape != (n,):
        raise ValueError(f"solve_rcm_ik: {name} must have shape ({n},), got shape {v.shape}")
    if not math.isfinite(v.sum()) and not np.all(np.isfinite(v)):  # the sum of finite numbers may overflow
        raise ValueError(f"solve_rcm_ik: {name} must be finite, got {v.tolist()}")
    return v


def line_distance_floats(point: Sequence[float], origin: Sequence[float], axis: Sequence[float]) -> float:
    """:func:`rcm_distance` of one configuration in Python floats, the same operations in the same order.

    ``||(origin - point) x axis|| / ||axis||``, as numpy evaluates it for 3-vectors (products and
    sums from the first component on), so the value is the same to the bit.
    """
    ux, uy, uz = origin[0] - point[0], origin[1] - point[1], origin[2] - point[2]
    ax, ay, az = axis
    cx, cy, cz = uy * az - uz * ay, uz * ax - ux * az, ux * ay - uy * ax
    return math.sqrt(cx * cx + cy * cy + cz * cz) / math.sqrt(ax * ax + ay * ay + az * az)


def perpendicular_basis(a: np.ndarray | Sequence[float]) -> np.ndarray:
    """Two unit vectors orthogonal to the unit shaft direction ``a`` and to each other.

    ``u = a x h / ||a x h||`` with the helper ``h = e_x`` (``e_y`` when ``a`` is within about 25
    degrees of x), and ``w = a x u``; ``(u, w, a)`` is right-handed.  The basis in which the RCM's
    two lateral task rows are written (the solver here, the controller, the virtual KRC's arm).
    Written out in floats (:func:`perpendicular_basis_floats`): it runs every control cycle.

    Parameters
    ----------
    a : array-like, shape (3,)
        Unit vector.

    Returns
    -------
    ndarray, shape (2, 3)
        Rows ``u`` and ``w``.
    """
    return np.array(perpendicular_basis_floats(a)).reshape(2, 3)


def perpendicular_basis_floats(a: np.ndarray | Sequence[float]) -> tuple[float, float, float, float, float, float]:
    """:func:`perpendicular_basis` as six Python floats, ``u`` then ``w``."""
    x, y, z = float(a[0]), float(a[1]), float(a[2])
    if abs(x) < 0.9:  # u = a x e_x
        u = (0.0, z, -y)
    else:  # u = a x e_y
        u = (-z, 0.0, x)
    n = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) ** 0.5
    u0, u1, u2 = u[0] / n, u[1] / n, u[2] / n
    return u0, u1, u2, y * u2 - z * u1, z * u0 - x * u2, x * u1 - y * u0


def solve_rcm_ik(
    tip_target_m: np.ndarray,
    rcm_m: np.ndarray,
    q_prev: np.ndarray,
    robot: LWR4,
    *,
    depth_range_m: tuple[float, float] = (0.02, 0.22),
    q_limit_margin_rad: float = 0.0,
    tolerance_m: float = 1e-7,
    max_iterations: int = 60,
    max_step_rad: float = 0.35,
    damping: float = 1e-3,
    port_normal: np.ndarray = (0.0, 0.0, 1.0),
) -> RcmIkResult:
    """A joint configuration with the shaft through the RCM and the tip at the target.

    Newton iterations with damped least squares on the 5-dimensional task [tip position (3);
    shaft direction (2)], the desired direction being ``(X - P_rcm) / ||X - P_rcm||``.  Each step
    is the minimum-norm (damped) solution, so the free elbow swivel and the A7 roll stay as close
    to ``q_prev`` as the task allows.  Joint limits (minus ``q_limit_margin_rad``) are enforced by
    clamping: a joint that reaches its limit is held there and its column removed, and the rest
    of the arm solves the task without it.  If the warm start does not converge (a far or
    singular previous frame), the solver restarts once from a geometric seed (``cold_start``).

    Parameters
    ----------
    tip_target_m : array-like, shape (3,)
        Desired tool-tip position X in {B} (m).
    rcm_m : array-like, shape (3,)
        The RCM point P_rcm in {B} (m).
    q_prev : array-like, shape (7,)
        Warm start (rad): the previous frame's configuration.
    robot : LWR4
        The arm with its tool length.
    depth_range_m : (float, float)
        Allowed insertion depth of the tip below the RCM along the shaft (m).
    q_limit_margin_rad : float
        Keep this far inside the position limits.
    tolerance_m : float
        Convergence: tip error and RCM distance both below this (m).
    max_iterations : int
    max_step_rad : float
        Largest joint change of one iteration (keeps a far cold start stable).
    damping : float
        Damping factor of the least-squares steps (m).
    port_normal : array-like, shape (3,)
        Outward normal of the abdominal wall at the port in {B} (default +z, up): the tip must be
        on the other side of the wall.

    Returns
    -------
    RcmIkResult
        ``status`` is :attr:`RcmStatus.FEASIBLE` only when the tip and RCM errors meet the tolerance,
        the depth is in range and the joints are within limits; otherwise it names the first
        reason in the order out of reach, insertion depth, joint limit, not converged.  Bad input
        shapes or values raise ``ValueError``; infeasibility never raises.
    """
    target = _check_vec("tip_target_m", tip_target_m, 3)
    rcm = _check_vec("rcm_m", rcm_m, 3)
    q = _check_vec("q_prev", q_prev, 7).copy()
    lo_d, hi_d = (float(v) for v in depth_range_m)
    if not 0.0 <= lo_d < hi_d:
        raise ValueError(f"solve_rcm_ik: depth_range_m must be (min, max) with 0 <= min < max, got {depth_range_m}")
    limits = robot.position_limits_rad - float(q_limit_margin_rad)
    if np.any(limits <= 0):
        raise ValueError(f"solve_rcm_ik: q_limit_margin_rad={q_limit_margin_rad} leaves no joint range")
    L = robot.tool_length_m

    # --- the geometry the target and the RCM demand, before iterating ---------------------------
    inward = -_check_vec("port_normal", port_normal, 3)
    inward /= np.linalg.norm(inward)
    r = target - rcm
    depth_wanted = float(np.linalg.norm(r))
    reasons: list[tuple[RcmStatus, str]] = []
    if depth_wanted < 1e-9:
        a_des = None
    else:
        a_des = r / depth_wanted
        if a_des @ inward < 0:  # tip outside the body: show the shaft pulled back through the port
            a_des = -a_des
            reasons.append(
                (
                    RcmStatus.INSERTION_DEPTH,
                    f"the tip target is outside the body, {depth_wanted * 1e3:.1f} mm from the RCM "
                    "on the outer side of the wall",
                )
            )
    if reasons:  # outside the body: already said
        pass
    elif depth_wanted >= L:
        reasons.append(
            (
                RcmStatus.INSERTION_DEPTH,
                f"the tip target is {depth_wanted * 1e3:.1f} mm beyond the RCM; the shaft is {L * 1e3:.0f} mm long",
            )
        )
    elif not lo_d <= depth_wanted <= hi_d:
        reasons.append(
            (
                RcmStatus.INSERTION_DEPTH,
                f"insertion depth {depth_wanted * 1e3:.1f} mm is outside [{lo_d * 1e3:.0f}, {hi_d * 1e3:.0f}] mm",
            )
        )
    if a_des is None:  # target on the RCM: any direction; keep the current one
        a_des = chain_state(np.clip(q, -limits, limits), L).axis
    wrist_wanted = target - robot.wrist_to_tip_m * a_des
    inner, outer = _REACH_SHELL_M
    reach = float(np.linalg.norm(wrist_wanted - _SHOULDER_M))
    if not inner <= reach <= outer:
        reasons.insert(
            0,
            (
                RcmStatus.OUT_OF_REACH,
                f"the wrist would have to be {reach * 1e3:.0f} mm from the "
                f"shoulder; the arm reaches {inner * 1e3:.0f}-{outer * 1e3:.0f} mm",
            ),
        )

    # --- damped Newton iterations from the warm start; a geometric seed if that fails ------------
    solve = dict(
        target=target,
        rcm=rcm,
        a_des=a_des,
        limits=limits,
        L=L,
        tolerance_m=tolerance_m,
        max_iterations=max_iterations,
        max_step_rad=max_step_rad,
        damping=damping,
    )
    q, tip, axis, converged, it, err = _iterate(np.clip(q, -limits, limits), **solve)
    cold_start = False
    if not converged and not (reasons and reasons[0][0] is RcmStatus.OUT_OF_REACH):
        q2, tip2, axis2, converged2, it2, err2 = _iterate(_seed(wrist_wanted, a_des, limits), **solve)
        it += it2
        if converged2 or err2 < err:
            q, tip, axis, converged, cold_start = q2, tip2, axis2, converged2, True
    # the residuals in floats, in numpy's order of operations (the same bits)
    (px, py, pz), (ax, ay, az), (tx, ty, tz), (rx, ry, rz) = tip, axis, target.tolist(), rcm.tolist()
    tip_err = math.sqrt((px - tx) * (px - tx) + (py - ty) * (py - ty) + (pz - tz) * (pz - tz))
    rcm_err = line_distance_floats((rx, ry, rz), tip, axis)  # eq. (17), as rcm_distance
    depth = (px - rx) * ax + (py - ry) * ay + (pz - rz) * az
    # a stalled iteration whose answer presses against a limit (the damped steps shrink before they
    # reach it exactly) is the limit's doing, not a numerical failure
    at_limit = np.abs(q) >= limits - LIMIT_STALL_RAD
    if not converged:
        if at_limit.any():
            names = ", ".join(f"A{i + 1}" for i in np.flatnonzero(at_limit))
            reasons.append(
                (
                    RcmStatus.JOINT_LIMIT,
                    f"{names} at (or within 1 deg of) the joint limit; tip off by {tip_err * 1e3:.2f} mm, "
                    f"RCM off by {rcm_err * 1e3:.2f} mm",
                )
            )
        reasons.append(
            (
                RcmStatus.NOT_CONVERGED,
                f"no solution after {it} iterations: tip off by "
                f"{tip_err * 1e3:.2f} mm, RCM off by {rcm_err * 1e3:.2f} mm",
            )
        )
    if reasons:
        status, message = reasons[0]
    else:
        status, message = RcmStatus.FEASIBLE, ""
    if status is not RcmStatus.FEASIBLE:
        log.debug("solve_rcm_ik: %s: %s", status.value, message)
    return RcmIkResult(
        q=q,
        status=status,
        tip_error_m=tip_err,
        rcm_error_m=rcm_err,
        insertion_depth_m=depth,
        iterations=it,
        message=message,
        cold_start=cold_start,
    )


def _iterate(
    q: np.ndarray,
    *,
    target: np.ndarray,
    rcm: np.ndarray,
    a_des: np.ndarray,
    limits: np.ndarray,
    L: float,
    tolerance_m: float,
    max_iterations: int,
    max_step_rad: float,
    damping: float,
) -> tuple[np.ndarray, Point, Point, bool, int, float]:
    """Damped Newton on [tip (3); shaft direction (2)] from ``q``.

    Returns (q, tip, shaft direction, converged, iterations, error), the tip and the direction at
    ``q`` as floats.  The forward kinematics, the tip Jacobian and the 3-vector products are Python
    floats in numpy's order of operations (:func:`~study.robot.kinematics.chain_state`'s numbers,
    the same bits, a fraction of the per-call cost); the matrix products and the solve stay numpy's.
    """
    eye5 = damping * damping * np.eye(5)
    tol2 = tolerance_m * tolerance_m
    clamped = np.zeros(7, dtype=bool)
    best_err, best_q, stalled = np.inf, q, 0
    it = 0
    positions, axes, _, tip, axis = chain_floats(q.tolist(), L)
    dx, dy, dz = a_des.tolist()
    tx, ty, tz = target.tolist()
    rx, ry, rz = rcm.tolist()
    for it in range(1, max_iterations + 1):
        px, py, pz = tip
        ax, ay, az = axis
        ex, ey, ez = tx - px, ty - py, tz - pz
        cx, cy, cz = ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx  # a x a_des
        sin_t = math.sqrt(cx * cx + cy * cy + cz * cz)
        cos_t = ax * dx + ay * dy + az * dz
        if sin_t > 1e-12:
            k = float(np.arctan2(sin_t, cos_t)) / sin_t
            e_o = np.array([cx * k, cy * k, cz * k])  # rotation vector taking a to a_des
        elif cos_t < 0:
            e_o = perpendicular_basis(axis)[0] * np.pi
        else:
            e_o = np.zeros(3)
        ux, uy, uz = px - rx, py - ry, pz - rz
        ox, oy, oz = uy * az - uz * ay, uz * ax - ux * az, ux * ay - uy * ax  # (tip - rcm) x a
        if ex * ex + ey * ey + ez * ez <= tol2 and ox * ox + oy * oy + oz * oz <= tol2:
            return q, tip, axis, True, it - 1, 0.0
        B = perpendicular_basis(axis)
        J = np.empty((5, 7))
        J[:3] = tip_jacobian_rows(positions, axes, tip)
        J[3:] = B @ np.array(axes).reshape(7, 3).T
        e = np.concatenate([np.array([ex, ey, ez]), B @ e_o])
        err = float(np.sqrt(e @ e))
        if err < best_err:
            best_q = q
        if err < 0.99 * best_err:
            stalled = 0
        else:
            stalled += 1
            if stalled >= 6:  # no progress: out of reach or against a limit
                break
        best_err = min(best_err, err)
        # active set: a joint at its limit whose step would push it further is held there
        clamped[:] = False
        Jc = J
        for _ in range(7):
            dq = Jc.T @ np.linalg.solve(Jc @ Jc.T + eye5, e)
            q_new = q + dq
            if (np.abs(q_new) <= limits).all():
                break
            over = (~clamped) & (np.abs(q_new) > limits)  # q is inside: crossing means moving outwards
            if not over.any():
                break
            clamped |= over
            Jc = J.copy()
            Jc[:, clamped] = 0.0
        step = np.abs(dq).max()
        if step > max_step_rad:
            dq *= max_step_rad / step
        q = np.minimum(np.maximum(q + dq, -limits), limits)  # np.clip, without its wrapper's cost
        positions, axes, _, tip, axis = chain_floats(q.tolist(), L)
    if best_q is not q:  # keep the best configuration seen, for display
        q = best_q
        _, _, _, tip, axis = chain_floats(q.tolist(), L)
    return q, tip, axis, False, it, best_err


def _seed(wrist_m: np.ndarray, a_des: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """A configuration near the solution from the arm's planar geometry (elbow up, A3 = A5 = A7 = 0).

    A1 turns the arm's plane towards the wrist point (positive A2 leans the arm along -x at A1 = 0);
    A2 and A4 solve the two-link triangle shoulder-elbow-wrist; A6 points the shaft's in-plane
    component.  Used when the warm start does not converge (a far or singular previous frame).
    """
    wx, wy, wz = (float(v) for v in wrist_m)
    q1 = float(np.arctan2(-wy, -wx))
    rho = float(np.hypot(wx, wy))
    h = wz - float(_SHOULDER_M[2])
    a, b = _UPPER_ARM_M, _FOREARM_M
    dist = float(np.clip(np.hypot(rho, h), abs(a - b) + 1e-6, a + b - 1e-6))
    delta = float(np.arccos(np.clip((dist * dist - a * a - b * b) / (2 * a * b), -1.0, 1.0)))
    phi = float(np.arctan2(rho, h)) - float(np.arctan2(b * np.sin(delta), a + b * np.cos(delta)))
    psi = phi + delta  # forearm angle from the vertical, towards the wrist
    out_dir = np.array([-np.cos(q1), -np.sin(q1), 0.0])  # "towards -x" of the turned plane
    theta_shaft = float(np.arctan2(a_des @ out_dir, a_des[2]))
    q6 = float(np.angle(np.exp(1j * (theta_shaft - psi))))
    q = np.array([q1, phi, 0.0, -delta, 0.0, q6, 0.0])
    return np.clip(q, -limits, limits)
