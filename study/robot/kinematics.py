"""KUKA LWR 4+ kinematics in numpy: forward kinematics of every link, geometric Jacobians, limits.

The chain (``docs/robot.md``; source: the LWR 4+ URDF used by the ROS community): every joint
origin is a pure z offset from its parent at the zero configuration, and the joint axes alternate
+z, -y, +z, +y, +z, -y, +z.  Units are metres and radians inside this module.

The instrument is a straight shaft along the flange z axis; its tip is ``flange2base @ [0, 0, L]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import cos, sin

import numpy as np

__all__ = [
    "JOINT_AXES",
    "JOINT_OFFSETS_M",
    "LWR4",
    "ChainFloats",
    "arm_frames_mm",
    "ChainState",
    "WRIST_TO_FLANGE_M",
    "chain_floats",
    "chain_state",
    "state_from_floats",
    "tip_and_wrist_jacobians",
    "POSITION_LIMITS_RAD",
    "SOFT_LIMITS_RAD",
    "TORQUE_LIMITS_NM",
    "VELOCITY_LIMITS_RAD_S",
    "LinkFrames",
]

#: z offset (m) from the parent joint (or the base) to each joint A1..A7, then A7 -> flange.
JOINT_OFFSETS_M = np.array([0.11, 0.2005, 0.20, 0.20, 0.20, 0.19, 0.078])
FLANGE_OFFSET_M = 0.0  # the flange coincides with the A7 frame (A6 -> flange = 0.078 m)
#: joint axes in each joint's own frame
JOINT_AXES = np.array([[0, 0, 1], [0, -1, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, 1]], dtype=float)
POSITION_LIMITS_RAD = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 170.0])
SOFT_LIMITS_RAD = np.radians([160.0, 110.0, 160.0, 110.0, 160.0, 110.0, 160.0])
VELOCITY_LIMITS_RAD_S = np.radians([110.0, 110.0, 128.0, 128.0, 204.0, 184.0, 184.0])
TORQUE_LIMITS_NM = np.array([176.0, 176.0, 100.0, 100.0, 100.0, 38.0, 38.0])
WRIST_JOINT_INDEX = 5  # A6 (0-based): the paper's wrist point q_w of eq. (15)


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation about a unit coordinate axis (+-x, +-y, +-z)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = axis
    # Rodrigues for a unit axis
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


@dataclass(frozen=True, eq=False)
class LinkFrames:
    """Forward kinematics of one configuration.

    Attributes
    ----------
    joint2base : ndarray, shape (7, 4, 4)
        Frame of each joint A1..A7 (after its rotation) in the base frame {B}.
    flange2base : ndarray, shape (4, 4)
        The flange / TCP frame {T}.
    """

    joint2base: np.ndarray
    flange2base: np.ndarray

    @property
    def joint_positions_m(self) -> np.ndarray:
        """(7, 3) origins of the joint frames."""
        return self.joint2base[:, :3, 3]

    @property
    def joint_axes_in_base(self) -> np.ndarray:
        """(7, 3) unit rotation axes in {B}."""
        return np.einsum("kij,kj->ki", self.joint2base[:, :3, :3], JOINT_AXES)


class LWR4:
    """The KUKA LWR 4+ arm with a straight instrument of ``tool_length_m`` along the flange z axis."""

    n_joints = 7
    position_limits_rad = POSITION_LIMITS_RAD
    velocity_limits_rad_s = VELOCITY_LIMITS_RAD_S

    def __init__(self, tool_length_m: float = 0.0) -> None:
        if tool_length_m < 0:
            raise ValueError(f"tool_length_m must be >= 0, got {tool_length_m}")
        self.tool_length_m = float(tool_length_m)

    def check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (7,):
            raise ValueError(f"q: expected 7 joint angles in radians, shape (7,), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q: expected finite joint angles, got NaN or inf")
        return q

    def link_frames(self, q: np.ndarray) -> LinkFrames:
        """Frames of every joint and of the flange at configuration ``q`` (7,) rad."""
        q = self.check_q(q)
        T = np.eye(4)
        frames = np.empty((7, 4, 4))
        for i in range(7):
            T = T.copy()
            T[:3, 3] += T[:3, 2] * JOINT_OFFSETS_M[i]
            T[:3, :3] = T[:3, :3] @ _axis_rotation(JOINT_AXES[i], q[i])
            frames[i] = T
        flange = frames[6].copy()
        flange[:3, 3] += flange[:3, 2] * FLANGE_OFFSET_M
        return LinkFrames(joint2base=frames, flange2base=flange)

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """``flange2base`` (4, 4), metres."""
        return self.link_frames(q).flange2base

    def tool_tip(self, q: np.ndarray) -> np.ndarray:
        """Instrument tip position in {B} (3,), metres (eq. 12, X = phi(q))."""
        F = self.flange_pose(q)
        return F[:3, 3] + F[:3, 2] * self.tool_length_m

    def tool_axis(self, q: np.ndarray) -> np.ndarray:
        """Unit shaft direction in {B} (3,), pointing from the flange to the tip."""
        return self.flange_pose(q)[:3, 2].copy()

    def wrist_point(self, q: np.ndarray) -> np.ndarray:
        """Origin of A6 (the wrist point q_w of eq. 15) in {B} (3,), metres."""
        return self.link_frames(q).joint_positions_m[5].copy()

    def jacobian(self, q: np.ndarray, point: str = "tool") -> np.ndarray:
        """Geometric Jacobian (6, 7) of a point: rows vx vy vz wx wy wz in {B}.

        Parameters
        ----------
        q : ndarray, shape (7,)
        point : {"tool", "flange", "wrist"}
            ``wrist`` is the A6 origin; only joints A1..A5 move it (columns 6 and 7 are zero).
        """
        lf = self.link_frames(q)
        p_joint = lf.joint_positions_m
        z = lf.joint_axes_in_base
        if point == "tool":
            p = lf.flange2base[:3, 3] + lf.flange2base[:3, 2] * self.tool_length_m
            active = 7
        elif point == "flange":
            p = lf.flange2base[:3, 3]
            active = 7
        elif point == "wrist":
            p = p_joint[5]
            active = 5
        else:
            raise ValueError(f"point: expected 'tool', 'flange' or 'wrist', got {point!r}")
        J = np.zeros((6, 7))
        J[:3, :active] = np.cross(z[:active], p - p_joint[:active]).T
        J[3:, :active] = z[:active].T
        return J

    def within_limits(self, q: np.ndarray, *, margin_rad: float = 0.0) -> bool:
        q = self.check_q(q)
        return bool(np.all(np.abs(q) <= self.position_limits_rad - margin_rad))

    def state(self, q: np.ndarray) -> ChainState:
        """Tip, shaft axis, wrist point and joint axes at ``q`` (7,) rad in one pass (:func:`chain_state`)."""
        return chain_state(self.check_q(q), self.tool_length_m)

    @property
    def wrist_to_tip_m(self) -> float:
        """Distance (m) from the wrist point to the tip; wrist, flange and tip lie on the shaft line."""
        return WRIST_TO_FLANGE_M + self.tool_length_m


#: distance (m) from the wrist point (A6 origin) to the flange along the flange z axis
WRIST_TO_FLANGE_M = float(JOINT_OFFSETS_M[6] + FLANGE_OFFSET_M)
#: :func:`chain_floats`' answer: joint origins (21), joint axes (21), flange rotation (9), tip (3), shaft axis (3)
ChainFloats = tuple[list[float], list[float], tuple[float, ...], tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True, eq=False)
class ChainState:
    """What the controllers need from one configuration, computed in one pass.

    Attributes
    ----------
    joint_positions_m : ndarray, shape (7, 3)
        Origins of the joint frames A1..A7 in {B}.
    joint_axes : ndarray, shape (7, 3)
        Unit rotation axes of A1..A7 in {B}.
    flange_rotation : ndarray, shape (3, 3)
        Rotation block of ``flange2base``.
    tip_m : ndarray, shape (3,)
        Instrument tip in {B} (eq. 12, ``X = phi(q)``).
    axis : ndarray, shape (3,)
        Unit shaft direction (flange z axis) in {B}, from the flange towards the tip.
    wrist_m : ndarray, shape (3,)
        The wrist point q_w (A6 origin) of eq. (15).
    """

    joint_positions_m: np.ndarray
    joint_axes: np.ndarray
    flange_rotation: np.ndarray
    tip_m: np.ndarray
    axis: np.ndarray
    wrist_m: np.ndarray

    def position_jacobian(self, point: np.ndarray, n_active: int = 7) -> np.ndarray:
        """Position Jacobian (3, 7) of a point fixed to link ``n_active`` (joints beyond it: zero columns).

        Column i is ``z_i x (p - p_i)`` (revolute joints), in {B}, metres per radian.
        """
        z = self.joint_axes[:n_active]
        r = point - self.joint_positions_m[:n_active]
        J = np.zeros((3, 7))
        J[0, :n_active] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
        J[1, :n_active] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
        J[2, :n_active] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
        return J

    def tip_and_wrist_jacobians(self, wrist_to_tip_m: float) -> tuple[np.ndarray, np.ndarray]:
        """``(J, J_w)``, both (3, 7): tip and wrist position Jacobians (the controller's pair).

        :func:`tip_and_wrist_jacobians` of this state's joint origins and axes.
        """
        positions, axes = self.joint_positions_m.ravel().tolist(), self.joint_axes.ravel().tolist()
        return tip_and_wrist_jacobians(positions, axes, self.axis.tolist(), wrist_to_tip_m)

    def tip_jacobian(self) -> np.ndarray:
        """The 3x7 position Jacobian J of the tool tip (eq. 13)."""
        return self.position_jacobian(self.tip_m, 7)

    def wrist_jacobian(self) -> np.ndarray:
        """The 3x7 Jacobian J_w of the wrist point q_w (eq. 15); columns 5-7 are zero.

        A5 rotates about the line A5-A6, so it does not move the A6 origin either.
        """
        return self.position_jacobian(self.wrist_m, 5)

    def rotation_jacobian(self) -> np.ndarray:
        """Angular-velocity Jacobian (3, 7) of the flange: the joint axes as columns."""
        return self.joint_axes.T.copy()


def chain_state(q: np.ndarray, tool_length_m: float) -> ChainState:
    """Forward kinematics of the LWR 4+ in one pass of scalar arithmetic.

    The same chain as :meth:`LWR4.link_frames` (the tests check them against each other), written
    with Python floats because for a 7-joint chain that is several times faster than small numpy
    matrix products; the controller calls it every 1 ms control period.

    Parameters
    ----------
    q : ndarray, shape (7,)
        Joint angles (rad); not validated here (call :meth:`LWR4.check_q` at the boundary).
    tool_length_m : float
        Shaft length from the flange to the tip (m).
    """
    return state_from_floats(*chain_floats(np.asarray(q, dtype=float).tolist(), tool_length_m))


#: per joint: its z offset from the parent (m), whether it turns about its own z axis (else y), and
#: the sign of that axis in :data:`JOINT_AXES`
_JOINTS = tuple(
    (float(d), bool(a[2] != 0), float(a[2] if a[2] != 0 else a[1])) for d, a in zip(JOINT_OFFSETS_M, JOINT_AXES)
)


def chain_floats(q: Sequence[float], tool_length_m: float) -> ChainFloats:
    """:func:`chain_state` as plain Python floats, for loops that call it every control period.

    Building the arrays and the dataclass of a :class:`ChainState` costs more than the arithmetic,
    so the reproduction loop keeps the floats (:func:`state_from_floats` makes the state of them).

    Parameters
    ----------
    q : sequence of 7 float
        Joint angles (rad).
    tool_length_m : float

    Returns
    -------
    ChainFloats
        ``(positions, axes, rotation, tip, axis)``: the joint origins and unit axes A1..A7 in {B},
        row after row (21 floats each), the flange rotation row after row (9), the tip (3) and
        the shaft direction (3).
    """
    # columns of the running rotation R = [a | b | c]
    ax_, ay_, az_ = 1.0, 0.0, 0.0
    bx, by, bz = 0.0, 1.0, 0.0
    cx, cy, cz = 0.0, 0.0, 1.0
    px = py = pz = 0.0
    pos: list[float] = []
    axes: list[float] = []
    for (d, about_z, sign), qi in zip(_JOINTS, q):
        px += cx * d
        py += cy * d
        pz += cz * d
        pos += (px, py, pz)
        c = cos(qi)
        s = sin(qi)
        if about_z:  # R @ Rz(q): a' = c a + s b, b' = -s a + c b
            ax_, ay_, az_, bx, by, bz = (
                c * ax_ + s * bx,
                c * ay_ + s * by,
                c * az_ + s * bz,
                c * bx - s * ax_,
                c * by - s * ay_,
                c * bz - s * az_,
            )
            axes += (cx, cy, cz)
        else:  # R @ Ry(sign q): a' = c a - s' c_, c' = s' a + c c_
            s *= sign
            ax_, ay_, az_, cx, cy, cz = (
                c * ax_ - s * cx,
                c * ay_ - s * cy,
                c * az_ - s * cz,
                s * ax_ + c * cx,
                s * ay_ + c * cy,
                s * az_ + c * cz,
            )
            axes += (sign * bx, sign * by, sign * bz)
    fx = px + cx * FLANGE_OFFSET_M
    fy = py + cy * FLANGE_OFFSET_M
    fz = pz + cz * FLANGE_OFFSET_M
    L = tool_length_m
    rotation = (ax_, bx, cx, ay_, by, cy, az_, bz, cz)
    return pos, axes, rotation, (fx + cx * L, fy + cy * L, fz + cz * L), (cx, cy, cz)


def arm_frames_mm(q: Sequence[float], tool_length_m: float) -> np.ndarray:
    """The frames of A1..A7, the flange and the instrument tip in {B}, millimetres, shape (9, 4, 4).

    The joint frames and the flange are :meth:`LWR4.link_frames`' (``joint2base``, ``flange2base``);
    the instrument's is the flange frame moved ``tool_length_m`` along its z axis.  The rotations are
    :func:`chain_floats`' arithmetic in Python floats, every joint's frame kept: the same frames
    as ``link_frames`` to within a few ulps (not the same bits: its 3x3 products are BLAS's), at a
    tenth of its cost, for the headset's scene of every AR frame, which goes out as float32.

    Parameters
    ----------
    q : sequence of 7 float
        Joint angles (rad).
    tool_length_m : float
        Shaft length from the flange to the tip (m).
    """
    ax_, ay_, az_ = 1.0, 0.0, 0.0
    bx, by, bz = 0.0, 1.0, 0.0
    cx, cy, cz = 0.0, 0.0, 1.0
    px = py = pz = 0.0
    out: list[float] = []
    for (d, about_z, sign), qi in zip(_JOINTS, q):
        px += cx * d
        py += cy * d
        pz += cz * d
        c = cos(qi)
        s = sin(qi)
        if about_z:
            ax_, ay_, az_, bx, by, bz = (
                c * ax_ + s * bx, c * ay_ + s * by, c * az_ + s * bz,
                c * bx - s * ax_, c * by - s * ay_, c * bz - s * az_,
            )  # fmt: skip
        else:
            s *= sign
            ax_, ay_, az_, cx, cy, cz = (
                c * ax_ - s * cx, c * ay_ - s * cy, c * az_ - s * cz,
                s * ax_ + c * cx, s * ay_ + c * cy, s * az_ + c * cz,
            )  # fmt: skip
        out += (ax_, bx, cx, px * 1000.0, ay_, by, cy, py * 1000.0, az_, bz, cz, pz * 1000.0, 0.0, 0.0, 0.0, 1.0)
    for length in (FLANGE_OFFSET_M, FLANGE_OFFSET_M + tool_length_m):  # the flange, then the instrument tip
        out += (
            ax_, bx, cx, (px + cx * length) * 1000.0, ay_, by, cy, (py + cy * length) * 1000.0,
            az_, bz, cz, (pz + cz * length) * 1000.0, 0.0, 0.0, 0.0, 1.0,
        )  # fmt: skip
    return np.array(out).reshape(9, 4, 4)


def tip_jacobian_rows(
    positions: Sequence[float], axes: Sequence[float], tip: Sequence[float]
) -> tuple[list[float], list[float], list[float]]:
    """The rows of the 3x7 tip Jacobian, columns ``z_i x (X - p_i)``, from :func:`chain_floats`' floats.

    :meth:`ChainState.position_jacobian`'s elementwise operations in floats, so the same bits.
    """
    tx, ty, tz = tip
    row_x: list[float] = []
    row_y: list[float] = []
    row_z: list[float] = []
    joint_axes, origins = iter(axes), iter(positions)  # three floats of each per joint
    for zx, zy, zz, px, py, pz in zip(joint_axes, joint_axes, joint_axes, origins, origins, origins):
        rx, ry, rz = tx - px, ty - py, tz - pz
        row_x.append(zy * rz - zz * ry)
        row_y.append(zz * rx - zx * rz)
        row_z.append(zx * ry - zy * rx)
    return row_x, row_y, row_z


def state_from_floats(
    positions: Sequence[float],
    axes: Sequence[float],
    rotation: Sequence[float],
    tip: Sequence[float],
    axis: Sequence[float],
) -> ChainState:
    """The :class:`ChainState` of :func:`chain_floats`' answer (its arrays)."""
    return ChainState(
        joint_positions_m=np.array(positions).reshape(7, 3),
        joint_axes=np.array(axes).reshape(7, 3),
        flange_rotation=np.array(rotation).reshape(3, 3),
        tip_m=np.array(tip),
        axis=np.array(axis),
        wrist_m=np.array(positions[15:18]),
    )


def tip_and_wrist_jacobians(
    positions: Sequence[float], axes: Sequence[float], axis: Sequence[float], wrist_to_tip_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(J, J_w)``, both (3, 7): tip and wrist position Jacobians from :func:`chain_floats`' floats.

    Column i of ``J_w`` is ``z_i x (w - p_i)`` (as :meth:`ChainState.position_jacobian`
    computes it); the wrist columns of A5-A7 vanish by geometry (their axes pass through the wrist
    point).  The tip lies ``D = wrist_to_tip_m`` along the shaft ``a`` from the wrist, so
    ``z_i x (X - p_i) = z_i x (w - p_i) + D z_i x a``: one Jacobian gives the other.

    Parameters
    ----------
    positions, axes : sequence of 21 float
        Joint origins and unit axes A1..A7, row after row.
    axis : sequence of 3 float
        Unit shaft direction.
    wrist_to_tip_m : float
    """
    wx, wy, wz = positions[15:18]
    # the five columns of A1..A5 written out: a loop over slices costs more than their arithmetic
    p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14 = positions[:15]
    x0, y0, z0, x1, y1, z1, x2, y2, z2, x3, y3, z3, x4, y4, z4 = axes[:15]
    r0, s0, t0 = wx - p0, wy - p1, wz - p2
    r1, s1, t1 = wx - p3, wy - p4, wz - p5
    r2, s2, t2 = wx - p6, wy - p7, wz - p8
    r3, s3, t3 = wx - p9, wy - p10, wz - p11
    r4, s4, t4 = wx - p12, wy - p13, wz - p14
    ax, ay, az = axis
    # J_w (column i: z_i x (w - p_i)), S^T (S @ v = a x v) and the axes Z in one array: numpy's cost
    # is per call, not per element
    buf = np.array(
        (
            *(y0 * t0 - z0 * s0, y1 * t1 - z1 * s1, y2 * t2 - z2 * s2, y3 * t3 - z3 * s3, y4 * t4 - z4 * s4, 0.0, 0.0),
            *(z0 * r0 - x0 * t0, z1 * r1 - x1 * t1, z2 * r2 - x2 * t2, z3 * r3 - x3 * t3, z4 * r4 - x4 * t4, 0.0, 0.0),
            *(x0 * s0 - y0 * r0, x1 * s1 - y1 * r1, x2 * s2 - y2 * r2, x3 * s3 - y3 * r3, x4 * s4 - y4 * r4, 0.0, 0.0),
            *(0.0, az, -ay, -az, 0.0, ax, ay, -ax, 0.0),
            *axes,
        )
    )
    Jw = buf[:21].reshape(3, 7)
    Zt = buf[30:].reshape(7, 3).T
    # columns of (Z S)^T = S^T Z^T are z_i x a: a matrix product, not floats, for its rounding (BLAS
    # rounds as fused multiply-adds), which is the one the controller always had; then D times it
    # plus J_w in its buffer (elementwise, so the same bits as ``Jw + D * product``)
    J = buf[21:30].reshape(3, 3).dot(Zt)
    J *= wrist_to_tip_m
    J += Jw
    return J, Jw
