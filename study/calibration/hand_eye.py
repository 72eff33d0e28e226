"""Eye-to-hand calibration: the tracker {N} in the robot base {B} (eqs. (2)-(4)).

The reference marker {R} is screwed to the robot flange {T} and the tracker stands still, so for
every robot configuration ``i``::

    tcp2base_i @ ref2tcp == tracker2base @ ref2tracker_i          (eq. (2) rearranged)

with two constant unknowns, ``tracker2base`` (the paper's ^B_N T, X of ``AX = XB`` in eq. (4)) and
``ref2tcp`` (^T_R T).  Pairs of configurations eliminate ``ref2tcp`` and give eq. (3).

The closed-form solvers are OpenCV's (:func:`cv2.calibrateHandEye`: Tsai-Lenz as in the paper,
Park, Horaud, Andreff, Daniilidis; :func:`cv2.calibrateRobotWorldHandEye`: Shah, Li).  They are
written for a camera on the gripper; this module wraps the eye-to-hand conversion (OpenCV's
"gripper2base" input is our ``base2tcp``) so that callers never invert a pose.  What OpenCV does
not do is added here:

* **pose-pair selection**: OpenCV's Tsai keeps a fixed window of pairs (about 17-116 deg of relative
  rotation) and its other solvers every pair; the refined method's Tsai-Lenz start uses the pairs
  whose relative rotation is at least ``min_pair_angle_deg`` away from 0 deg (no information about
  the rotation axis) and 180 deg (the axis sign is ill-defined in Tsai's rotation vector);
* **refinement** (``method="refined"``, the default): a joint nonlinear least-squares fit of both
  unknowns (scipy ``least_squares`` from the Tsai start) that minimises position residuals of
  points on the reference marker, i.e. the quantity the tracker actually measures with
  near-isotropic noise, instead of the algebraic errors of the closed-form methods;
* **outlier rejection**: RANSAC over poses (OpenCV Tsai on random minimal sets, scored by position
  residuals) so that a few corrupted tracker poses (a half-occluded reference tool) do not ruin the
  result, followed by a soft-L1 robust loss in the refinement;
* **clear errors** for too few poses, degenerate motion and non-rigid matrices.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from study.calibration.errors import CalibrationError
from study.geometry import check_transforms, invert, rotation_angle_deg

__all__ = [
    "HAND_EYE_METHODS",
    "MIN_HAND_EYE_POSES",
    "HandEyeResult",
    "eye_to_hand",
    "hand_eye_residuals_mm",
    "select_pose_pairs",
]

log = logging.getLogger(__name__)

MIN_HAND_EYE_POSES = 3
#: second rotation axis spread (RMS, deg) below which the motion counts as "about one axis"
MIN_AXIS_SPREAD_DEG = 2.0
_INPUT_TOL = 1e-4
_OPENCV_HAND_EYE = ("tsai", "park", "horaud", "andreff", "daniilidis")
_OPENCV_ROBOT_WORLD = ("shah", "li")
#: every method :func:`eye_to_hand` accepts
HAND_EYE_METHODS = ("refined", *_OPENCV_HAND_EYE, *_OPENCV_ROBOT_WORLD)


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    """Result of :func:`eye_to_hand`.

    Attributes
    ----------
    tracker2base : ndarray, shape (4, 4)
        ^B_N T, mm: the tracker frame in the robot base frame.
    ref2tcp : ndarray, shape (4, 4)
        ^T_R T, mm: the reference marker in the flange (TCP) frame.
    residuals_mm : ndarray, shape (n,)
        ``||(tcp2base_i @ ref2tcp)[:3, 3] - (tracker2base @ ref2tracker_i)[:3, 3]||`` for every input
        pose, outliers included.
    inliers : ndarray of bool, shape (n,)
        Poses the solution was computed from (after pair selection and outlier rejection).
    method : str
        The method used (``"refined"`` or an OpenCV method name).
    n_pairs_dropped : int
        Pose pairs the refined method's start left out (near-0 or near-180 deg relative rotation).
    """

    tracker2base: np.ndarray
    ref2tcp: np.ndarray
    residuals_mm: np.ndarray
    inliers: np.ndarray
    method: str
    n_pairs_dropped: int = 0

    @property
    def rms_mm(self) -> float:
        """RMS residual over the inlier poses, mm."""
        return float(np.sqrt(np.mean(self.residuals_mm[self.inliers] ** 2)))

    @property
    def n_poses(self) -> int:
        return int(len(self.inliers))

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def hand_eye_residuals_mm(
    tracker2base: np.ndarray, ref2tcp: np.ndarray, tcp2base: np.ndarray, ref2tracker: np.ndarray
) -> np.ndarray:
    """Position residual (n,) in mm of ``tcp2base_i @ ref2tcp`` against ``tracker2base @ ref2tracker_i``."""
    a = tcp2base[:, :3, :3] @ ref2tcp[:3, 3] + tcp2base[:, :3, 3]
    b = ref2tracker[:, :3, 3] @ tracker2base[:3, :3].T + tracker2base[:3, 3]
    return np.linalg.norm(a - b, axis=1)


def _check_inputs(tcp2base: np.ndarray, ref2tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for value, name in ((tcp2base, "tcp2base"), (ref2tracker, "ref2tracker")):
        try:
            T = check_transforms(value, name=name, tol=_INPUT_TOL)
        except ValueError as exc:
            raise CalibrationError(
                f"eye_to_hand: {exc}; pass rigid poses of shape (n, 4, 4) in mm "
                "(orthonormal rotation, bottom row 0 0 0 1)"
            ) from None
        T = T.copy()
        # project onto SO(3): matrices from files carry ~1e-6 rounding
        u, _, vt = np.linalg.svd(T[:, :3, :3])
        T[:, :3, :3] = u @ vt
        out.append(T)
    tcp, ref = out
    if len(tcp) != len(ref):
        raise CalibrationError(
            f"eye_to_hand: got {len(tcp)} robot poses but {len(ref)} tracker poses; "
            "pass one tracker pose per robot configuration"
        )
    if len(tcp) < MIN_HAND_EYE_POSES:
        raise CalibrationError(
            f"eye_to_hand: got {len(tcp)} poses, need at least {MIN_HAND_EYE_POSES} (the protocol uses 50); "
            "move the robot to more configurations"
        )
    return tcp, ref


def _axis_spread_deg(R: np.ndarray) -> tuple[float, float]:
    """RMS rotation (deg) of the rotations relative to the first, along their two main axes."""
    rv = Rotation.from_matrix(np.swapaxes(R[:1], 1, 2) @ R[1:]).as_rotvec(degrees=True)
    s = np.linalg.svd(rv, compute_uv=False) / np.sqrt(len(rv))
    return float(s[0]), float(s[1]) if len(s) > 1 else 0.0


def _check_motion(tcp2base: np.ndarray) -> None:
    s0, s1 = _axis_spread_deg(tcp2base[:, :3, :3])
    if s1 < MIN_AXIS_SPREAD_DEG:
        raise CalibrationError(
            f"eye_to_hand: degenerate motion: the flange rotations are all about one axis (RMS {s0:.1f} deg about "
            f"it, {s1:.2f} deg about any other; need >= {MIN_AXIS_SPREAD_DEG} deg); move the robot through "
            "configurations that rotate the flange about at least two different axes (vary A4-A7, not one joint)"
        )


def select_pose_pairs(tcp2base: np.ndarray, min_angle_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of poses whose relative rotation is at least ``min_angle_deg`` away from 0 and 180 deg.

    A pair with almost no relative rotation says nothing about the rotation axis, and near 180 deg
    the sign of Tsai's rotation vector ``2 sin(theta/2) u`` flips with the noise, so such pairs are
    left out of the pairwise solve (OpenCV's Tsai keeps a fixed 17-116 deg window, its other solvers
    every pair).

    Parameters
    ----------
    tcp2base : ndarray, shape (n, 4, 4)
    min_angle_deg : float

    Returns
    -------
    i, j : ndarray of int, shape (m,)
        The selected pairs, ``i < j``.
    """
    R = np.asarray(tcp2base, dtype=float)[:, :3, :3]
    i, j = np.triu_indices(len(R), k=1)
    angles = rotation_angle_deg(np.swapaxes(R[j], 1, 2) @ R[i])
    good = (angles >= min_angle_deg) & (angles <= 180.0 - min_angle_deg)
    return i[good], j[good]


def _quat_vector(R: np.ndarray) -> np.ndarray:
    """``2 sin(theta/2) u`` of rotations (m, 3, 3): twice the vector part of the w >= 0 quaternion."""
    return 2.0 * Rotation.from_matrix(R).as_quat(canonical=True)[:, :3]


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _tsai_on_pairs(tcp2base: np.ndarray, ref2tracker: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Tsai-Lenz (1989) on the given pose pairs only; returns ``tracker2base``.

    The same equations as OpenCV's ``CALIB_HAND_EYE_TSAI`` (identical results in the tests when given
    the pairs OpenCV keeps), written out because OpenCV offers no way to choose the pairs: its Tsai
    (4.x/5.x) always keeps exactly the pairs with rotation vectors ``2 sin(theta/2)`` between 0.3 and
    1.7 (about 17-116 deg) and its other methods keep every pair.  Eye-to-hand: Tsai's gripper motion
    is ``G_ij = base2tcp_j^-1 base2tcp_i`` and the camera motion ``C_ij = ref2tracker_j ref2tracker_i^-1``.
    Both rotation vectors of a pair come from the w >= 0 quaternion, so their signs agree.
    """
    base2tcp = invert(tcp2base)
    G = invert(base2tcp[j]) @ base2tcp[i]
    C = ref2tracker[j] @ invert(ref2tracker[i])
    pg, pc = _quat_vector(G[:, :3, :3]), _quat_vector(C[:, :3, :3])
    # skew(Pg + Pc) x = Pc - Pg (Tsai eq. 12), then Pcg = 2 x / sqrt(1 + |x|^2) (eq. 14)
    x, *_ = np.linalg.lstsq(_skew(pg + pc).reshape(-1, 3), (pc - pg).reshape(-1), rcond=None)
    pcg = 2.0 * x / np.sqrt(1.0 + x @ x)
    v = pcg / 2.0
    R = Rotation.from_quat(np.append(v, np.sqrt(max(1.0 - v @ v, 0.0)))).as_matrix()
    # (R_Gij - I) t = R C_ij_t - G_ij_t (eq. 15)
    A = (G[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    b = (C[:, :3, 3] @ R.T - G[:, :3, 3]).reshape(-1)
    t, *_ = np.linalg.lstsq(A, b, rcond=None)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t
    return X


def _average_ref2tcp(tracker2base: np.ndarray, tcp2base: np.ndarray, ref2tracker: np.ndarray) -> np.ndarray:
    """``ref2tcp`` given ``tracker2base``: the mean of ``base2tcp_i @ tracker2base @ ref2tracker_i``."""
    Y = invert(tcp2base) @ tracker2base @ ref2tracker
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(Y[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = Y[:, :3, 3].mean(axis=0)
    return out


def _transform_from_opencv(R: np.ndarray | None, t: np.ndarray | None, method: str) -> np.ndarray:
    """(4, 4) from an OpenCV (R, t) result, projected onto SO(3) (some solvers are orthonormal only
    to ~1e-9, and calibration.json readers check 1e-6); an empty or non-finite result is an error."""
    R = np.asarray(R if R is not None else [], dtype=float)
    t = np.asarray(t if t is not None else [], dtype=float).ravel()
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise CalibrationError(
            f"eye_to_hand: OpenCV's {method} method found no solution (too few informative motions); "
            "record configurations with larger rotations between them (20-110 deg)"
        )
    u, _, vt = np.linalg.svd(R)
    X = np.eye(4)
    X[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    X[:3, 3] = t
    return X


def _opencv_solve(method: str, tcp2base: np.ndarray, ref2tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One OpenCV solver in the eye-to-hand set-up; returns (tracker2base, ref2tcp)."""
    import cv2  # lazily: OpenCV is heavy and only the solvers need it

    base2tcp = invert(tcp2base)

    def split(T: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        return [np.ascontiguousarray(m[:3, :3]) for m in T], [np.ascontiguousarray(m[:3, 3:4]) for m in T]

    if method == "tsai":
        # OpenCV's Tsai silently returns the identity when fewer than 2 pairs fall in its window
        i, j = np.triu_indices(len(tcp2base), k=1)
        ng = np.linalg.norm(_quat_vector((invert(base2tcp[j]) @ base2tcp[i])[:, :3, :3]), axis=1)
        nc = np.linalg.norm(_quat_vector((ref2tracker[j] @ invert(ref2tracker[i]))[:, :3, :3]), axis=1)
        if np.count_nonzero((ng >= 0.3) & (ng <= 1.7) & (nc >= 0.3) & (nc <= 1.7)) < 2:
            raise CalibrationError(
                "eye_to_hand: OpenCV's tsai method needs at least 2 pose pairs with 17-116 deg of relative "
                "rotation; record configurations with larger rotations between them, or use method='refined'"
            )
    if method in _OPENCV_HAND_EYE:
        flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
        # eye-to-hand: OpenCV's gripper2base is our base2tcp and its target2cam our ref2tracker, so its
        # cam2gripper comes out as tracker2base
        R_g, t_g = split(base2tcp)
        R_t, t_t = split(ref2tracker)
        R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=flag)
        X = _transform_from_opencv(R, t, method)
        return X, _average_ref2tcp(X, tcp2base, ref2tracker)
    flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method.upper()}")
    # robot-world: OpenCV's world2cam_i = gripper2cam @ base2gripper_i @ world2base maps to our
    # tracker2ref_i = tcp2ref @ base2tcp_i @ tracker2base ("world" = tracker, "cam" = reference)
    R_w, t_w = split(invert(ref2tracker))
    R_b, t_b = split(base2tcp)
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(R_w, t_w, R_b, t_b, method=flag)
    return invert(_transform_from_opencv(R_bw, t_bw, method)), invert(_transform_from_opencv(R_gc, t_gc, method))


def _marker_points(lever_mm: float) -> np.ndarray:
    return np.array([[0.0, 0.0, 0.0], [lever_mm, 0.0, 0.0], [0.0, lever_mm, 0.0], [0.0, 0.0, lever_mm]])


def _refine(
    X0: np.ndarray,
    Y0: np.ndarray,
    tcp2base: np.ndarray,
    ref2tracker: np.ndarray,
    *,
    lever_mm: float,
    robust_scale_mm: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint least squares over (tracker2base, ref2tcp), position residuals of marker points."""
    P = _marker_points(lever_mm)  # (k, 3) in {R}
    q = np.einsum("nij,kj->nki", ref2tracker[:, :3, :3], P) + ref2tracker[:, None, :3, 3]  # (n, k, 3) in {N}
    Rt, tt = tcp2base[:, :3, :3], tcp2base[:, :3, 3]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        RX = X0[:3, :3] @ Rotation.from_rotvec(x[0:3]).as_matrix()
        RY = Y0[:3, :3] @ Rotation.from_rotvec(x[6:9]).as_matrix()
        return RX, X0[:3, 3] + x[3:6], RY, Y0[:3, 3] + x[9:12]

    def fun(x: np.ndarray) -> np.ndarray:
        RX, tX, RY, tY = unpack(x)
        p_tcp = P @ RY.T + tY  # (k, 3) points in {T}
        a = np.einsum("nij,kj->nki", Rt, p_tcp) + tt[:, None, :]
        b = q @ RX.T + tX
        return (a - b).ravel()

    if robust_scale_mm is None:
        sol = least_squares(fun, np.zeros(12), method="lm", x_scale="jac")
    else:
        sol = least_squares(fun, np.zeros(12), method="trf", loss="soft_l1", f_scale=robust_scale_mm, x_scale="jac")
    RX, tX, RY, tY = unpack(sol.x)
    X, Y = np.eye(4), np.eye(4)
    X[:3, :3], X[:3, 3] = RX, tX
    Y[:3, :3], Y[:3, 3] = RY, tY
    return X, Y


def _pairwise_tsai(
    tcp2base: np.ndarray, ref2tracker: np.ndarray, min_angle_deg: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Tsai on the selected pairs of these poses; returns (tracker2base, ref2tcp, pairs dropped)."""
    i, j = select_pose_pairs(tcp2base, min_angle_deg)
    n_all = len(tcp2base) * (len(tcp2base) - 1) // 2
    if len(i) < 2:
        i, j = np.triu_indices(len(tcp2base), k=1)
    X = _tsai_on_pairs(tcp2base, ref2tracker, i, j)
    return X, _average_ref2tcp(X, tcp2base, ref2tracker), n_all - len(i)


def _ransac(
    tcp2base: np.ndarray,
    ref2tracker: np.ndarray,
    *,
    threshold_mm: float,
    iterations: int,
    sample_size: int,
    min_angle_deg: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Inlier mask of the largest consensus of pairwise-Tsai solutions on random pose sets (MSAC score)."""
    n = len(tcp2base)
    best, best_score = np.ones(n, dtype=bool), (-1, np.inf)
    if n <= sample_size:
        return best
    for _ in range(iterations):
        idx = rng.choice(n, size=sample_size, replace=False)
        if _axis_spread_deg(tcp2base[idx, :3, :3])[1] < MIN_AXIS_SPREAD_DEG:
            continue
        X, Y, _ = _pairwise_tsai(tcp2base[idx], ref2tracker[idx], min_angle_deg)
        res = hand_eye_residuals_mm(X, Y, tcp2base, ref2tracker)
        mask = res < threshold_mm
        score = (int(mask.sum()), float(np.sum(np.minimum(res, threshold_mm) ** 2)))
        if score[0] > best_score[0] or (score[0] == best_score[0] and score[1] < best_score[1]):
            best, best_score = mask, score
    return best


def eye_to_hand(
    tcp2base: np.ndarray,
    ref2tracker: np.ndarray,
    method: str = "refined",
    *,
    reject_outliers: bool | None = None,
    inlier_threshold_mm: float = 2.0,
    min_pair_angle_deg: float = 5.0,
    lever_mm: float = 50.0,
    ransac_iterations: int = 150,
    rng: np.random.Generator | None = None,
) -> HandEyeResult:
    """Solve ``tcp2base_i @ ref2tcp == tracker2base @ ref2tracker_i`` for both unknowns (eqs. (2)-(4)).

    Parameters
    ----------
    tcp2base : array-like, shape (n, 4, 4)
        Flange poses ^B_T T_i from the robot's kinematics, mm.
    ref2tracker : array-like, shape (n, 4, 4)
        Reference-marker poses ^N_R T_i reported by the tracker at the same configurations, mm.
    method : str
        ``"refined"`` (default): Tsai-Lenz on the selected pose pairs as the start, then a joint
        least-squares fit of position residuals of both unknowns.  Or one of OpenCV's closed-form
        methods on all pose pairs, exactly as OpenCV computes them: ``"tsai"`` (the paper's),
        ``"park"``, ``"horaud"``, ``"andreff"``, ``"daniilidis"``, or the robot-world methods
        ``"shah"``, ``"li"``.
    reject_outliers : bool, optional
        RANSAC over poses before solving (and a robust loss in the refinement).  Default: True for
        ``"refined"``, False for the OpenCV methods (their plain behaviour, for comparisons).
    inlier_threshold_mm : float
        RANSAC: a pose whose position residual exceeds this is an outlier.  After the robust
        refinement the threshold tightens to 3.5x the median inlier residual (at least 0.3 mm).
    min_pair_angle_deg : float
        Pose-pair selection of the refined method's start and of RANSAC: pairs whose relative
        rotation is closer than this to 0 or 180 deg are left out.
    lever_mm : float
        The refinement fits the marker origin and three points this far along the marker axes (the
        size of a passive reference tool), which weighs orientation as the tracker measures it.
    ransac_iterations : int
    rng : numpy.random.Generator, optional
        RANSAC randomness (default: seeded with 0, for reproducible calibrations).

    Returns
    -------
    HandEyeResult

    Raises
    ------
    ValueError
        Fewer than 3 poses, unequal counts, non-rigid matrices, degenerate motion (all rotations about
        one axis), or an unknown method.
    """
    if method not in HAND_EYE_METHODS:
        raise CalibrationError(f"eye_to_hand: unknown method {method!r}; choose one of {', '.join(HAND_EYE_METHODS)}")
    tcp, ref = _check_inputs(tcp2base, ref2tracker)
    _check_motion(tcp)
    if reject_outliers is None:
        reject_outliers = method == "refined"
    n = len(tcp)
    inliers = np.ones(n, dtype=bool)
    if reject_outliers:
        if inlier_threshold_mm <= 0:
            raise CalibrationError(f"eye_to_hand: inlier_threshold_mm must be > 0, got {inlier_threshold_mm}")
        rng = rng if rng is not None else np.random.default_rng(0)
        sample = min(max(MIN_HAND_EYE_POSES + 3, n // 6), 10)
        inliers = _ransac(
            tcp,
            ref,
            threshold_mm=inlier_threshold_mm,
            iterations=ransac_iterations,
            sample_size=sample,
            min_angle_deg=min_pair_angle_deg,
            rng=rng,
        )
        if inliers.sum() < MIN_HAND_EYE_POSES:
            raise CalibrationError(
                f"eye_to_hand: outlier rejection kept {inliers.sum()} poses within {inlier_threshold_mm} mm; "
                "check the tracker saw the whole reference tool, or raise inlier_threshold_mm"
            )
        _check_motion(tcp[inliers])

    n_pairs_dropped = 0
    if method == "refined":
        X, Y, n_pairs_dropped = _pairwise_tsai(tcp[inliers], ref[inliers], min_pair_angle_deg)
        if n_pairs_dropped:
            log.info("pose-pair selection left out %d pairs (relative rotation near 0 or 180 deg)", n_pairs_dropped)
        if reject_outliers:
            X, Y = _refine(X, Y, tcp[inliers], ref[inliers], lever_mm=lever_mm, robust_scale_mm=0.5)
            # re-classify with the refined model: now that the noise level is known, the threshold
            # tightens to 3.5x the median residual (about 5 sigma of a 3D Gaussian residual), never
            # below 0.3 mm nor above inlier_threshold_mm; then a plain least-squares fit on the inliers
            for _ in range(2):
                res = hand_eye_residuals_mm(X, Y, tcp, ref)
                threshold = float(np.clip(3.5 * np.median(res[inliers]), 0.3, inlier_threshold_mm))
                final = res < threshold
                if final.sum() < MIN_HAND_EYE_POSES:
                    break
                inliers = final
                X, Y = _refine(X, Y, tcp[inliers], ref[inliers], lever_mm=lever_mm, robust_scale_mm=None)
        else:
            X, Y = _refine(X, Y, tcp[inliers], ref[inliers], lever_mm=lever_mm, robust_scale_mm=None)
    else:
        X, Y = _opencv_solve(method, tcp[inliers], ref[inliers])
    res = hand_eye_residuals_mm(X, Y, tcp, ref)
    rms = np.sqrt(np.mean(res[inliers] ** 2))
    log.info("eye-to-hand (%s): %d of %d poses, residual RMS %.3f mm", method, inliers.sum(), n, rms)
    return HandEyeResult(
        tracker2base=X, ref2tcp=Y, residuals_mm=res, inliers=inliers, method=method, n_pairs_dropped=n_pairs_dropped
    )
