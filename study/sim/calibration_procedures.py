"""Simulated calibration procedures on the simulated rig (paper Sec. II-B/C, IV-A).

Each procedure produces what the lab would record, drawn from the ground truth of
:class:`~study.sim.rig.SimulatedRig`, so the calibration pipeline can be checked against the truth:

* **pivot**: the probe pivots about its tip in a divot (the tip fixed at one point of the tracker
  frame, the marker tilting up to ~35 deg about it and rolling a little);
* **eye-to-hand**: the KUKA LWR 4+ model moves to N configurations (protocol: 50, plus 8 held out for
  validation) whose flange lies in a ~60 x 50 x 50 cm box inside the Polaris Vicra volume with the
  reference marker facing the camera; ``tcp2base`` comes from forward kinematics and the tracker
  observes ``ref2tracker = base2tracker @ tcp2base_true @ ref2tcp``;
* **headset**: fiducial points measured in the tracker frame (probe tip) and in the HoloLens world
  frame (spatial-anchor / fiducial detection with a few mm of noise).

Tracker noise is modelled where it arises: each marker sphere's measured position gets isotropic
noise of ``noise_rms_mm`` (Vicra: 0.25 mm RMS) and the tool pose is re-fitted to the tool geometry,
so position and orientation noise are consistent with the tool's size.  A half-occluded reference
tool (``occluded_fraction``) displaces one sphere's centroid by 4-10 mm before the fit.  The robot's
true flange pose deviates from its kinematics by ``robot_error_mm`` (repeatability) and, in
:func:`run_simulated_calibration` (the path ``study demo`` takes), by joint zero-offset errors of
:data:`DEFAULT_KINEMATIC_ERROR_DEG` (the absolute kinematic error of an arm that is not
kinematically calibrated, which the paper's 1.93 mm validation error includes); the pivot recording
has the jitter of a resting tool, :data:`DEFAULT_PIVOT_NOISE_RMS_MM` (the paper's 0.384 mm maximum
pivot error).  Everything is synthetic and marked so in ``calibration.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from study.calibration import eye_to_hand, pivot_calibration, register_points, validate_hand_eye
from study.calibration.sections import hand_eye_section, headset_section, pivot_section
from study.calibration.store import save_calibration_section
from study.geometry import invert, transform_points
from study.protocol import Protocol
from study.robot.kinematics import JOINT_AXES, JOINT_OFFSETS_M, SOFT_LIMITS_RAD
from study.sim.rig import SimulatedRig

__all__ = [
    "PROBE_MARKERS_MM",
    "REFERENCE_MARKERS_MM",
    "DEFAULT_KINEMATIC_ERROR_DEG",
    "DEFAULT_PIVOT_NOISE_RMS_MM",
    "ROBOT_SEED",
    "VICRA_DEPTH_MM",
    "HandEyeData",
    "HeadsetData",
    "PivotData",
    "flange_poses_mm",
    "in_vicra_volume",
    "observe_tool",
    "robot_joint_offsets_deg",
    "run_simulated_calibration",
    "simulate_hand_eye",
    "simulate_headset",
    "simulate_pivot",
]

log = logging.getLogger(__name__)

#: sphere centres of the reference tool in {R}: planar (normal +z), asymmetric, ~60 mm across
REFERENCE_MARKERS_MM = np.array([[0.0, 0.0, 0.0], [0.0, 50.0, 0.0], [-25.0, 28.0, 0.0], [32.0, 38.0, 0.0]]) - [
    1.75,
    29.0,
    0.0,
]
#: sphere centres of the probe's marker in {S}: in the stylus y-z plane (normal +x), along the handle
PROBE_MARKERS_MM = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 60.0], [0.0, 32.0, 105.0], [0.0, -30.0, 120.0]]) - [
    0.0,
    0.5,
    71.25,
]
#: Polaris Vicra pyramid, distance in front of the camera (along its -z axis)
VICRA_DEPTH_MM = (557.0, 1336.0)
#: approximate half-width / depth ratios of the Vicra pyramid (x, y)
_VICRA_HALF_WIDTH_RATIO = (0.35, 0.33)
#: joint zero-offset errors (sd, deg) of the simulated, not kinematically calibrated arm: our
#: assumption, chosen so that the eye-to-hand validation error is of the paper's size (Sec. IV-A:
#: median 1.93 +- 0.34 mm at 8 positions; docs/cohort.md quotes the simulated figures)
DEFAULT_KINEMATIC_ERROR_DEG = 0.15
#: seed of the simulated arm's joint zero-offset errors: one robot for every participant's calibration.
#: Arms drawn with seeds 0-5 at 0.15 deg give validation medians of 0.6 to 3.1 mm; seed 1 gives 1.9 mm
#: (docs/cohort.md), the paper's size
ROBOT_SEED = 1


def robot_joint_offsets_deg(kinematic_error_deg: float = DEFAULT_KINEMATIC_ERROR_DEG) -> np.ndarray:
    """The simulated arm's joint zero-offset errors (7,) in degrees, sd ``kinematic_error_deg``.

    Drawn from :data:`ROBOT_SEED`, so that every calibration of a simulated study sees the same
    robot (its kinematic error is a property of the arm, not of the session).
    """
    return np.random.default_rng(ROBOT_SEED).normal(scale=kinematic_error_deg, size=7)


#: 3-D RMS noise (mm) per marker sphere of the poses recorded for the pivot calibration: the probe
#: rests in the divot, so the frame-to-frame jitter of a static tool counts, below the Vicra's
#: 0.25 mm RMS volumetric accuracy; chosen (our assumption) so that the maximum pivot error is of the
#: paper's size (Sec. IV-A: 0.384 mm)
DEFAULT_PIVOT_NOISE_RMS_MM = 0.12
#: default centre of the eye-to-hand workspace box in {B}: between the robot and the camera, above the phantom
DEFAULT_WORKSPACE_CENTER_MM = np.array([-200.0, 450.0, 350.0])


def in_vicra_volume(p_in_tracker_mm: np.ndarray) -> np.ndarray:
    """True where points (n, 3) in {N} lie inside the (approximate) Vicra measurement pyramid."""
    p = np.atleast_2d(np.asarray(p_in_tracker_mm, dtype=float))
    depth = -p[:, 2]
    ok = (depth >= VICRA_DEPTH_MM[0]) & (depth <= VICRA_DEPTH_MM[1])
    ok &= np.abs(p[:, 0]) <= _VICRA_HALF_WIDTH_RATIO[0] * depth
    ok &= np.abs(p[:, 1]) <= _VICRA_HALF_WIDTH_RATIO[1] * depth
    return ok


def observe_tool(
    tool2tracker: np.ndarray,
    markers_in_tool_mm: np.ndarray,
    noise_rms_mm: float,
    rng: np.random.Generator,
    *,
    displaced_mm: np.ndarray | None = None,
) -> np.ndarray:
    """What the tracker reports for tool poses: noisy sphere positions re-fitted to the tool geometry.

    Parameters
    ----------
    tool2tracker : ndarray, shape (n, 4, 4)
        True tool poses, mm.
    markers_in_tool_mm : ndarray, shape (k, 3)
        The tool's sphere centres (its ROM geometry), k >= 3.
    noise_rms_mm : float
        3D RMS noise per sphere (Vicra: 0.25 mm).
    rng : numpy.random.Generator
    displaced_mm : ndarray, shape (n,), optional
        Centroid displacement of one sphere per pose (0 = none), as a partial occlusion causes.

    Returns
    -------
    ndarray, shape (n, 4, 4)
    """
    T = np.asarray(tool2tracker, dtype=float)
    k = len(markers_in_tool_mm)
    spheres = np.einsum("nij,kj->nki", T[:, :3, :3], markers_in_tool_mm) + T[:, None, :3, 3]
    spheres = spheres + rng.normal(scale=noise_rms_mm / np.sqrt(3.0), size=spheres.shape)
    if displaced_mm is not None:
        for i in np.flatnonzero(np.asarray(displaced_mm) > 0):
            d = rng.normal(size=3)
            spheres[i, rng.integers(k)] += displaced_mm[i] * d / np.linalg.norm(d)
    out = np.empty_like(T)
    for i in range(len(T)):
        out[i] = register_points(markers_in_tool_mm, spheres[i]).a2b
    return out


def flange_poses_mm(q_rad: np.ndarray) -> np.ndarray:
    """Batch forward kinematics of the LWR 4+ model: ``flange2base`` (n, 4, 4) in mm for q (n, 7) rad.

    The same chain as :meth:`study.robot.kinematics.LWR4.flange_pose` (checked against it in the
    tests), vectorised over configurations so that thousands of candidates can be screened.
    """
    q = np.atleast_2d(np.asarray(q_rad, dtype=float))
    n = len(q)
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    for i in range(7):
        p = p + R[:, :, 2] * JOINT_OFFSETS_M[i]
        R = R @ Rotation.from_rotvec(np.outer(q[:, i], JOINT_AXES[i])).as_matrix()
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = p * 1000.0
    out[:, 3, 3] = 1.0
    return out


@dataclass(frozen=True, eq=False)
class HandEyeData:
    """A simulated eye-to-hand recording.

    Attributes
    ----------
    tcp2base, ref2tracker : ndarray, shape (n, 4, 4)
        Calibration poses (robot kinematics; tracker), mm.
    validation_tcp2base, validation_ref2tracker : ndarray, shape (m, 4, 4)
        Held-out configurations for validation, mm.
    q_rad, validation_q_rad : ndarray, shape (n, 7) and (m, 7)
    occluded : ndarray of bool, shape (n,)
        Calibration poses observed with a half-occluded reference tool.
    """

    tcp2base: np.ndarray
    ref2tracker: np.ndarray
    validation_tcp2base: np.ndarray
    validation_ref2tracker: np.ndarray
    q_rad: np.ndarray
    validation_q_rad: np.ndarray
    occluded: np.ndarray


def _farthest_points(p: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    chosen = [int(rng.integers(len(p)))]
    d = np.linalg.norm(p - p[chosen[0]], axis=1)
    for _ in range(m - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(p - p[k], axis=1))
    return np.array(chosen)


def simulate_hand_eye(
    rng: np.random.Generator,
    rig: SimulatedRig | None = None,
    *,
    n_poses: int = 50,
    n_validation: int = 8,
    workspace_mm: tuple[float, float, float] = (600.0, 500.0, 500.0),
    workspace_center_mm: np.ndarray = DEFAULT_WORKSPACE_CENTER_MM,
    noise_rms_mm: float = 0.25,
    robot_error_mm: float = 0.05,
    kinematic_error_deg: float = 0.0,
    joint_offsets_deg: np.ndarray | None = None,
    occluded_fraction: float = 0.0,
    max_facing_deg: float = 60.0,
) -> HandEyeData:
    """Move the robot model to ``n_poses + n_validation`` configurations and observe the reference tool.

    Configurations are drawn uniformly within the joint soft limits, kept if the flange lies in the
    workspace box, the reference tool is inside the Vicra volume and faces the camera within
    ``max_facing_deg``, and then thinned by farthest-point sampling so that they spread over the box.
    ``n_validation`` of them, chosen at random, are held out for validation.

    ``robot_error_mm`` is random per pose (repeatability); ``kinematic_error_deg`` draws one set of
    joint zero-offset errors (sd, degrees) for this robot, so that the true flange is
    ``FK(q + dq)`` while the robot reports ``FK(q)``: a configuration-dependent absolute error that
    no hand-eye calibration can absorb, as on a real, not kinematically calibrated arm.
    ``joint_offsets_deg`` (7,) gives that robot's offsets instead (the same arm in every call, as
    :func:`run_simulated_calibration` does with :func:`robot_joint_offsets_deg`).
    """
    rig = rig or SimulatedRig.default()
    if n_poses < 1 or n_validation < 0:
        raise ValueError(f"simulate_hand_eye: need n_poses >= 1 and n_validation >= 0, got {n_poses}, {n_validation}")
    half = np.asarray(workspace_mm, dtype=float) / 2.0
    center = np.asarray(workspace_center_mm, dtype=float)
    total = n_poses + n_validation
    pool_q, pool_T = [], []
    for _ in range(40):
        q = rng.uniform(-SOFT_LIMITS_RAD, SOFT_LIMITS_RAD, size=(4000, 7))
        F = flange_poses_mm(q)
        ok = np.all(np.abs(F[:, :3, 3] - center) <= half, axis=1)
        ref = rig.base2tracker @ F @ rig.ref2tcp
        ok &= in_vicra_volume(ref[:, :3, 3])
        to_camera = -ref[:, :3, 3] / np.linalg.norm(ref[:, :3, 3], axis=1, keepdims=True)
        ok &= np.einsum("ni,ni->n", ref[:, :3, 2], to_camera) >= np.cos(np.radians(max_facing_deg))
        pool_q.append(q[ok])
        pool_T.append(F[ok])
        if sum(len(x) for x in pool_q) >= 4 * total:
            break
    q_pool = np.concatenate(pool_q)
    T_pool = np.concatenate(pool_T)
    if len(q_pool) < total:
        raise ValueError(
            f"simulate_hand_eye: only {len(q_pool)} reachable configurations with the marker visible in the "
            f"workspace box {tuple(workspace_mm)} mm around {center.tolist()}; move the box or enlarge it"
        )
    idx = _farthest_points(T_pool[:, :3, 3], total, rng)
    rng.shuffle(idx)
    q_sel, tcp = q_pool[idx], T_pool[idx]
    true_tcp = tcp.copy()
    if joint_offsets_deg is not None:
        true_tcp = flange_poses_mm(q_sel + np.radians(np.asarray(joint_offsets_deg, dtype=float)))
    elif kinematic_error_deg > 0:
        dq = rng.normal(scale=np.radians(kinematic_error_deg), size=7)
        true_tcp = flange_poses_mm(q_sel + dq)
    true_tcp[:, :3, 3] += rng.normal(scale=robot_error_mm / np.sqrt(3.0), size=(total, 3))
    ref_true = rig.base2tracker @ true_tcp @ rig.ref2tcp
    n_occ = int(round(occluded_fraction * n_poses))
    displaced = np.zeros(total)
    occluded = np.zeros(n_poses, dtype=bool)
    if n_occ:
        occ = rng.choice(n_poses, size=n_occ, replace=False)
        occluded[occ] = True
        displaced[occ] = rng.uniform(4.0, 10.0, size=n_occ)
    ref_obs = observe_tool(ref_true, REFERENCE_MARKERS_MM, noise_rms_mm, rng, displaced_mm=displaced)
    log.info("simulated eye-to-hand: %d + %d configurations from a pool of %d", n_poses, n_validation, len(q_pool))
    return HandEyeData(
        tcp2base=tcp[:n_poses],
        ref2tracker=ref_obs[:n_poses],
        validation_tcp2base=tcp[n_poses:],
        validation_ref2tracker=ref_obs[n_poses:],
        q_rad=q_sel[:n_poses],
        validation_q_rad=q_sel[n_poses:],
        occluded=occluded,
    )


@dataclass(frozen=True, eq=False)
class PivotData:
    """A simulated pivot recording: ``tool2tracker`` (n, 4, 4) mm and the true divot in {N} (3,) mm."""

    tool2tracker: np.ndarray
    pivot_in_tracker: np.ndarray


def simulate_pivot(
    rng: np.random.Generator,
    rig: SimulatedRig | None = None,
    *,
    n_poses: int = 200,
    noise_rms_mm: float = 0.25,
    max_tilt_deg: float = 35.0,
    max_roll_deg: float = 20.0,
    pivot_in_tracker_mm: np.ndarray | None = None,
) -> PivotData:
    """The probe pivoting about its tip in a divot, observed by the tracker.

    The shaft (stylus +z, from the tip to the handle) tilts up to ``max_tilt_deg`` in a cone about the
    direction towards the camera; the marker plane faces the camera, rolled by up to ``max_roll_deg``.
    """
    rig = rig or SimulatedRig.default()
    pivot = (
        np.array([40.0, -60.0, -950.0]) if pivot_in_tracker_mm is None else np.asarray(pivot_in_tracker_mm, dtype=float)
    )
    axis0 = -pivot / np.linalg.norm(pivot)
    tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform(size=n_poses))
    azim = rng.uniform(0.0, 2.0 * np.pi, size=n_poses)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis0, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis0, u)
    z = np.cos(tilt)[:, None] * axis0 + np.sin(tilt)[:, None] * (np.cos(azim)[:, None] * u + np.sin(azim)[:, None] * v)
    # marker plane (stylus y-z plane, normal +x) faces the camera: x = camera direction minus its z part
    to_cam = -(pivot - 150.0 * z)
    x = to_cam - np.einsum("ni,ni->n", to_cam, z)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)
    roll = np.radians(rng.uniform(-max_roll_deg, max_roll_deg, size=n_poses))
    R = R @ Rotation.from_rotvec(np.outer(roll, [0.0, 0.0, 1.0])).as_matrix()
    T = np.zeros((n_poses, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = pivot - np.einsum("nij,j->ni", R, rig.tip_in_stylus_mm)
    T[:, 3, 3] = 1.0
    return PivotData(tool2tracker=observe_tool(T, PROBE_MARKERS_MM, noise_rms_mm, rng), pivot_in_tracker=pivot)


@dataclass(frozen=True, eq=False)
class HeadsetData:
    """Paired fiducials (n, 3) mm: measured with the tracked probe in {N} and by the HoloLens in {H}."""

    p_in_tracker: np.ndarray
    p_in_headset: np.ndarray


def simulate_headset(
    rng: np.random.Generator,
    rig: SimulatedRig | None = None,
    *,
    n_points: int = 8,
    tracker_noise_mm: float = 0.35,
    headset_noise_mm: float = 2.0,
    center_in_tracker_mm: np.ndarray | None = None,
    extent_mm: tuple[float, float, float] = (300.0, 300.0, 150.0),
) -> HeadsetData:
    """Fiducials spread over a calibration object near the phantom, measured in both frames.

    ``tracker_noise_mm`` is the 3D RMS of a probe-tip measurement (tracker noise plus pivot error);
    ``headset_noise_mm`` that of the HoloLens fiducial / spatial-anchor positions.
    """
    rig = rig or SimulatedRig.default()
    center = (
        np.array([0.0, 0.0, -950.0]) if center_in_tracker_mm is None else np.asarray(center_in_tracker_mm, dtype=float)
    )
    true = center + rng.uniform(-0.5, 0.5, size=(n_points, 3)) * np.asarray(extent_mm)
    p_n = true + rng.normal(scale=tracker_noise_mm / np.sqrt(3.0), size=true.shape)
    p_h = transform_points(rig.tracker2headset, true) + rng.normal(
        scale=headset_noise_mm / np.sqrt(3.0), size=true.shape
    )
    return HeadsetData(p_in_tracker=p_n, p_in_headset=p_h)


def run_simulated_calibration(
    path: str | Path,
    protocol: Protocol,
    rng: np.random.Generator,
    rig: SimulatedRig | None = None,
    *,
    kinematic_error_deg: float = DEFAULT_KINEMATIC_ERROR_DEG,
    pivot_noise_rms_mm: float = DEFAULT_PIVOT_NOISE_RMS_MM,
) -> dict[str, Any]:
    """Run the three simulated procedures for one participant and write ``calibration.json``.

    Parameters
    ----------
    path : path-like
        The participant's ``calibration.json`` (sections are replaced, the file written atomically).
    protocol : Protocol
        Pose counts, workspace, tracker noise and acceptance thresholds (``[calibration]``, ``[tracker]``).
    rng : numpy.random.Generator
    rig : SimulatedRig, optional
        Ground truth (default :meth:`SimulatedRig.default`).
    kinematic_error_deg : float
        Joint zero-offset errors (sd, deg) of the simulated arm (see :func:`simulate_hand_eye`);
        0 = the robot model is exact.  The default, :data:`DEFAULT_KINEMATIC_ERROR_DEG`, gives
        validation errors of the paper's size (about 1.9 mm).
    pivot_noise_rms_mm : float
        3-D RMS noise per marker sphere of the pivot recording (:data:`DEFAULT_PIVOT_NOISE_RMS_MM`);
        the eye-to-hand and headset procedures use the protocol's ``[tracker] noise_rms_mm``.

    Returns
    -------
    dict
        ``{"pivot": {...}, "hand_eye": {...}, "headset": {...}}``: the sections written.
    """
    rig = rig or SimulatedRig.default()
    cal = protocol.calibration
    noise = protocol.tracker.noise_rms_mm
    summary: dict[str, Any] = {}

    pivot_data = simulate_pivot(rng, rig, n_poses=cal.pivot_poses, noise_rms_mm=pivot_noise_rms_mm)
    pivot = pivot_calibration(pivot_data.tool2tracker)
    summary["pivot"] = pivot_section(pivot, cal, synthetic=True, true_tip_in_stylus_mm=rig.tip_in_stylus_mm)

    he_data = simulate_hand_eye(
        rng,
        rig,
        n_poses=cal.hand_eye_poses,
        n_validation=cal.validation_positions,
        workspace_mm=cal.workspace_mm,
        noise_rms_mm=noise,
        joint_offsets_deg=robot_joint_offsets_deg(kinematic_error_deg),
    )
    he = eye_to_hand(he_data.tcp2base, he_data.ref2tracker, rng=rng)
    validation = validate_hand_eye(
        he.tracker2base, he.ref2tcp, he_data.validation_tcp2base, he_data.validation_ref2tracker
    )
    summary["hand_eye"] = hand_eye_section(he, validation, cal, synthetic=True, true_tracker2base=rig.tracker2base)

    hs_data = simulate_headset(rng, rig, n_points=cal.headset_points)
    reg = register_points(hs_data.p_in_tracker, hs_data.p_in_headset)
    rcm_in_tracker = transform_points(invert(he.tracker2base), protocol.rcm.point_mm)
    summary["headset"] = headset_section(
        reg, cal, target_in_tracker_mm=rcm_in_tracker, synthetic=True, true_tracker2headset=rig.tracker2headset
    )
    for section, content in summary.items():
        save_calibration_section(path, section, content)
    log.info("simulated calibration written to %s", path)
    return summary
