"""The PyBullet scene of a reproduction: the LWR 4+ from its generated URDF, the phantom with the
tumour contour, and the abdominal wall with the port at the RCM.  DIRECT mode only (no GUI, no GPU);
frames come from PyBullet's TinyRenderer.

What the replay check does with a :class:`~study.robot.control.ReproductionRun`:

* **joint limits**: every sample against the limits PyBullet read from the URDF (an independent
  path from the numpy limits the controller used);
* **velocity limits**: the commanded ``qd`` against the URDF's joint velocities;
* **forward kinematics**: PyBullet's tool tip against the run's, at every checked sample;
* **collisions** (PyBullet's narrow phase after ``resetJointState``): self-collision between
  non-adjacent links, any link or the shaft against the phantom, and against the abdominal wall.
  The port is a square hole of half-width ``rcm.max_error_mm`` + shaft radius, so the shaft touches
  the wall exactly when the RCM error at the wall exceeds the protocol's maximum.

The phantom's top is placed ``phantom_clearance_mm`` below the lowest contour point: the tip traces
the contour drawn on the surface, so a contact reported here means the shaft or the arm went into
the phantom, not that the tip touched the drawing.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from study.robot.control import ReproductionRun
from study.robot.urdf import JOINT_NAMES, LINK_NAMES, SHAFT_RADIUS_M, lwr4_urdf

__all__ = ["Contact", "ReplayCheck", "ReplayScene", "SceneGeometry", "check_run", "render_replay"]

log = logging.getLogger(__name__)

TIP_LINK = LINK_NAMES.index("tool_tip") - 1  # PyBullet link index (base = -1)
SHAFT_LINK = LINK_NAMES.index("tool_shaft") - 1
_JOINTS = list(range(7))


@dataclass(frozen=True, eq=False)
class SceneGeometry:
    """Where the phantom, the contour and the abdominal wall are, in {B} (mm).

    Attributes
    ----------
    rcm_mm : ndarray, shape (3,)
    contour_mm : ndarray, shape (n, 3)
        Points of the drawn contour (start dot first).
    port_half_width_mm : float
        Half side of the square port in the wall.
    wall_half_size_mm, wall_thickness_mm : float
    phantom_clearance_mm : float
        Phantom top below the lowest contour point.
    phantom_margin_mm, phantom_height_mm : float
    """

    rcm_mm: np.ndarray
    contour_mm: np.ndarray
    port_half_width_mm: float = 7.5
    wall_half_size_mm: float = 130.0
    wall_thickness_mm: float = 10.0
    phantom_clearance_mm: float = 2.0
    phantom_margin_mm: float = 60.0
    phantom_height_mm: float = 60.0

    @classmethod
    def from_protocol(cls, proto: Any, n_contour: int = 120) -> SceneGeometry:
        """From a :class:`~study.protocol.Protocol`: RCM, contour and the port sized by ``rcm.max_error_mm``."""
        return cls(
            rcm_mm=np.asarray(proto.rcm.point_mm, dtype=float),
            contour_mm=proto.contour.sample(n_contour),
            port_half_width_mm=float(proto.rcm.max_error_mm) + SHAFT_RADIUS_M * 1000.0,
        )


@dataclass(frozen=True)
class Contact:
    """A contact PyBullet found at one checked sample."""

    t_s: float
    kind: str  # "self", "phantom" or "wall"
    link_a: str
    link_b: str
    depth_mm: float  # penetration (positive = overlapping)

    def __str__(self) -> str:
        return (
            f"t = {self.t_s:.3f} s: {self.kind} collision {self.link_a} / {self.link_b} ({self.depth_mm:.1f} mm deep)"
        )


@dataclass(eq=False)
class ReplayCheck:
    """What the replay in PyBullet found.

    Attributes
    ----------
    n_checked : int
        Samples checked (every ``check_period_s``; the last sample always).
    joint_limit_violations, velocity_limit_violations : list of str
    contacts : list of Contact
        The first contact of each (kind, link pair), in time order.
    n_contact_samples : int
        How many checked samples had any contact.
    fk_max_deviation_mm : float
        Largest distance between PyBullet's tool tip and the run's (the models agree to ~1e-12).
    elapsed_s : float
        Wall-clock time of the check; ``realtime_factor`` = run duration / elapsed.
    """

    n_checked: int = 0
    check_period_s: float = 0.0
    joint_limit_violations: list[str] = field(default_factory=list)
    velocity_limit_violations: list[str] = field(default_factory=list)
    contacts: list[Contact] = field(default_factory=list)
    n_contact_samples: int = 0
    fk_max_deviation_mm: float = 0.0
    elapsed_s: float = 0.0
    duration_s: float = 0.0

    @property
    def realtime_factor(self) -> float:
        return self.duration_s / self.elapsed_s if self.elapsed_s > 0 else float("inf")

    def kinds(self) -> set[str]:
        return {c.kind for c in self.contacts}

    @property
    def ok(self) -> bool:
        return not (self.joint_limit_violations or self.velocity_limit_violations or self.contacts)

    def summary(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "n_checked": self.n_checked,
            "check_period_s": self.check_period_s,
            "joint_limit_violations": list(self.joint_limit_violations),
            "velocity_limit_violations": list(self.velocity_limit_violations),
            "self_collision": "self" in self.kinds(),
            "phantom_collision": "phantom" in self.kinds(),
            "wall_collision": "wall" in self.kinds(),
            "contacts": [str(c) for c in self.contacts],
            "fk_max_deviation_mm": self.fk_max_deviation_mm,
            "elapsed_s": self.elapsed_s,
            "realtime_factor": self.realtime_factor,
        }


class ReplayScene:
    """A PyBullet DIRECT client holding the robot, the phantom and the wall.

    Use as a context manager (or call :meth:`close`): the client is disconnected and the temporary
    URDF removed on exit.

    Parameters
    ----------
    tool_length_m : float
    geometry : SceneGeometry
    markers : bool
        Add the drawn contour as visual-only spheres (default).  A scene that only checks needs
        none: they have no collision shape, and making them is a third of the scene's set-up.
    """

    def __init__(self, tool_length_m: float, geometry: SceneGeometry, *, markers: bool = True) -> None:
        self.geometry = geometry
        self.tool_length_m = float(tool_length_m)
        self._tmp = tempfile.TemporaryDirectory(prefix="study-scene-")
        urdf = Path(self._tmp.name) / "kuka_lwr4plus.urdf"
        urdf.write_text(lwr4_urdf(self.tool_length_m), encoding="utf-8")
        self.client = pb.connect(pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("PyBullet could not start a DIRECT client")
        c = self.client
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        self.robot = pb.loadURDF(str(urdf), useFixedBase=True, flags=flags, physicsClientId=c)
        infos = [
            pb.getJointInfo(self.robot, j, physicsClientId=c)
            for j in range(pb.getNumJoints(self.robot, physicsClientId=c))
        ]
        names = [i[1].decode() for i in infos]
        if tuple(names[:7]) != JOINT_NAMES:
            raise RuntimeError(f"unexpected joints in the generated URDF: {names}")
        self.lower = np.array([i[8] for i in infos[:7]])
        self.upper = np.array([i[9] for i in infos[:7]])
        self.max_velocity = np.array([i[11] for i in infos[:7]])
        self.link_names = {-1: LINK_NAMES[0], **{j: infos[j][12].decode() for j in range(len(infos))}}
        # the COM frame of tool_tip is its link frame (zero inertial offset): read it exactly
        self._phantom = self._add_phantom()
        self._wall = self._add_wall()
        if markers:
            self._add_contour_markers()
        self._kind = {self._phantom: "phantom", **{w: "wall" for w in self._wall}}

    # --- building -------------------------------------------------------------------------------
    def _add_phantom(self) -> int:
        g = self.geometry
        c = self.client
        lo = g.contour_mm.min(axis=0) - g.phantom_margin_mm
        hi = g.contour_mm.max(axis=0) + g.phantom_margin_mm
        top = g.contour_mm[:, 2].min() - g.phantom_clearance_mm
        half = np.array([(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, g.phantom_height_mm / 2]) / 1000.0
        centre = np.array([(hi[0] + lo[0]) / 2, (hi[1] + lo[1]) / 2, top - g.phantom_height_mm / 2]) / 1000.0
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=c)
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=[0.95, 0.75, 0.7, 1.0], physicsClientId=c
        )
        return pb.createMultiBody(0.0, col, vis, basePosition=centre.tolist(), physicsClientId=c)

    def _add_wall(self) -> list[int]:
        g = self.geometry
        c = self.client
        r = g.rcm_mm / 1000.0
        W = g.wall_half_size_mm / 1000.0
        h = g.port_half_width_mm / 1000.0
        t = g.wall_thickness_mm / 2000.0
        side = (W - h) / 2
        boxes = [
            ([side, W, t], [r[0] + h + side, r[1], r[2]]),
            ([side, W, t], [r[0] - h - side, r[1], r[2]]),
            ([h, side, t], [r[0], r[1] + h + side, r[2]]),
            ([h, side, t], [r[0], r[1] - h - side, r[2]]),
        ]
        ids = []
        for half, pos in boxes:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.6, 0.55, 0.6], physicsClientId=c
            )
            ids.append(pb.createMultiBody(0.0, col, vis, basePosition=pos, physicsClientId=c))
        return ids

    def _add_contour_markers(self) -> None:
        """The drawn contour as small visual-only spheres; the start dot red, the end dot white."""
        c = self.client
        pts = self.geometry.contour_mm / 1000.0
        line = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.0012, rgbaColor=[0.1, 0.1, 0.6, 1.0], physicsClientId=c)
        pb.createMultiBody(0.0, -1, line, batchPositions=pts[1:-1:2].tolist(), physicsClientId=c)
        for p, rgba in ((pts[0], [0.9, 0.05, 0.05, 1.0]), (pts[-1], [1.0, 1.0, 1.0, 1.0])):
            dot = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.003, rgbaColor=rgba, physicsClientId=c)
            pb.createMultiBody(0.0, -1, dot, basePosition=p.tolist(), physicsClientId=c)

    # --- use ------------------------------------------------------------------------------------
    def set_q(self, q: np.ndarray) -> None:
        """Put the arm at ``q`` (7,) rad (kinematic: no dynamics are stepped)."""
        pb.resetJointStatesMultiDof(self.robot, _JOINTS, [[float(v)] for v in q], physicsClientId=self.client)

    def tool_tip_m(self) -> np.ndarray:
        """PyBullet's forward kinematics of the tool tip in {B} (m), at the current ``q``."""
        return np.array(
            pb.getLinkState(self.robot, TIP_LINK, computeForwardKinematics=True, physicsClientId=self.client)[0]
        )

    def link_poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Link frames (position (3,), rotation (3, 3)) of links 0..8, from the COM frames and the
        URDF's inertial offsets (PyBullet's separate link-frame output is single precision)."""
        out = []
        c = self.client
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            s = pb.getLinkState(self.robot, j, computeForwardKinematics=True, physicsClientId=c)
            R = np.array(pb.getMatrixFromQuaternion(s[1])).reshape(3, 3)
            local = np.array(s[2])  # inertial frame position in the link frame (no rotation here)
            out.append((np.array(s[0]) - R @ local, R))
        return out

    def contacts_now(self, t_s: float = 0.0) -> list[Contact]:
        """Contacts of the robot at the current ``q`` (self, phantom, wall)."""
        c = self.client
        pb.performCollisionDetection(physicsClientId=c)
        points = pb.getContactPoints(bodyA=self.robot, physicsClientId=c)
        if not points:
            return []
        found = []
        for cp in points:
            body_b, link_a, link_b, dist = cp[2], cp[3], cp[4], cp[8]
            if dist > 0.0:
                continue
            if body_b == self.robot:
                kind = "self"
                name_b = self.link_names.get(link_b, str(link_b))
            else:
                kind = self._kind.get(body_b, "other")
                name_b = kind
            found.append(Contact(t_s, kind, self.link_names.get(link_a, str(link_a)), name_b, -dist * 1000.0))
        return found

    def render(
        self,
        width: int = 320,
        height: int = 240,
        *,
        distance_m: float = 1.35,
        yaw_deg: float = 60.0,
        pitch_deg: float = -20.0,
    ) -> np.ndarray:
        """An RGB frame (height, width, 3) uint8 from TinyRenderer, looking at the port."""
        c = self.client
        target = (self.geometry.rcm_mm / 2000.0 + [0.0, 0.0, 0.25]).tolist()  # between base and port
        view = pb.computeViewMatrixFromYawPitchRoll(target, distance_m, yaw_deg, pitch_deg, 0.0, 2, physicsClientId=c)
        proj = pb.computeProjectionMatrixFOV(45.0, width / height, 0.05, 5.0, physicsClientId=c)
        _, _, rgba, _, _ = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=c)
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            except pb.error:
                pass
            self.client = -1
        self._tmp.cleanup()

    def __enter__(self) -> ReplayScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _sample_indices(t_s: np.ndarray, period_s: float) -> np.ndarray:
    if len(t_s) == 0:
        return np.zeros(0, dtype=int)
    grid = np.arange(t_s[0], t_s[-1] + 1e-12, period_s)
    idx = np.unique(np.clip(np.searchsorted(t_s, grid - 1e-9), 0, len(t_s) - 1))
    if idx[-1] != len(t_s) - 1:
        idx = np.append(idx, len(t_s) - 1)
    return idx


def check_run(
    run: ReproductionRun, geometry: SceneGeometry, *, check_period_s: float = 0.01, scene: ReplayScene | None = None
) -> ReplayCheck:
    """Replay ``run`` in PyBullet and check limits, collisions and forward kinematics.

    Parameters
    ----------
    run : ReproductionRun
    geometry : SceneGeometry
    check_period_s : float
        Check every this many seconds of the run (default 10 ms: 10 control periods); the last
        sample is always checked.  Joint and velocity limits are checked at every sample.
    scene : ReplayScene, optional
        Reuse an open scene (its tool length must match the run's).
    """
    if check_period_s <= 0:
        raise ValueError(f"check_period_s must be > 0, got {check_period_s}")
    own = scene is None
    t0 = time.perf_counter()
    scene = scene or ReplayScene(run.tool_length_m, geometry, markers=False)
    try:
        report = ReplayCheck(
            check_period_s=check_period_s, duration_s=float(run.t_s[-1] - run.t_s[0]) if len(run.t_s) else 0.0
        )
        # limits at every sample, against the URDF's numbers as PyBullet read them
        below = run.q < scene.lower - 1e-9
        above = run.q > scene.upper + 1e-9
        for j in range(7):
            bad = np.flatnonzero(below[:, j] | above[:, j])
            if len(bad):
                report.joint_limit_violations.append(
                    f"A{j + 1} outside [{np.degrees(scene.lower[j]):.1f}, "
                    f"{np.degrees(scene.upper[j]):.1f}] deg at {len(bad)} samples from t = "
                    f"{run.t_s[bad[0]]:.3f} s (worst {np.degrees(np.abs(run.q[bad, j]).max()):.2f} deg)"
                )
        if np.all(np.isfinite(run.qd)):
            ratio = np.abs(run.qd) / scene.max_velocity
            for j in range(7):
                bad = np.flatnonzero(ratio[:, j] > 1.0 + 1e-9)
                if len(bad):
                    report.velocity_limit_violations.append(
                        f"A{j + 1} faster than {np.degrees(scene.max_velocity[j]):.0f} deg/s at {len(bad)} samples "
                        f"from t = {run.t_s[bad[0]]:.3f} s (worst {ratio[bad, j].max() * 100:.0f} % of the limit)"
                    )
        seen: set[tuple[str, str, str]] = set()
        idx = _sample_indices(run.t_s, check_period_s)
        tips = np.empty((len(idx), 3))
        for n, (i, q) in enumerate(zip(idx, run.q[idx].tolist())):  # rows as floats: one conversion
            scene.set_q(q)
            tips[n] = pb.getLinkState(
                scene.robot, TIP_LINK, computeForwardKinematics=True, physicsClientId=scene.client
            )[0]
            found = scene.contacts_now(float(run.t_s[i]))
            if found:
                report.n_contact_samples += 1
            for ct in found:
                key = (ct.kind, *sorted((ct.link_a, ct.link_b)))
                if key not in seen:
                    seen.add(key)
                    report.contacts.append(ct)
        report.n_checked = len(idx)
        if len(idx):
            report.fk_max_deviation_mm = float(np.max(np.linalg.norm(tips * 1000.0 - run.tip_mm[idx], axis=1)))
    finally:
        if own:
            scene.close()
    report.elapsed_s = time.perf_counter() - t0
    log.info(
        "replay check: %d samples, %s, %.0fx real time",
        report.n_checked,
        "ok" if report.ok else "problems",
        report.realtime_factor,
    )
    return report


def render_replay(
    run: ReproductionRun,
    geometry: SceneGeometry,
    path: str | Path,
    *,
    fps: float = 8.0,
    width: int = 320,
    height: int = 240,
    max_frames: int | None = None,
    scene: ReplayScene | None = None,
) -> Path:
    """Write the replay as an animated GIF (TinyRenderer, offscreen).

    Parameters
    ----------
    path : path-like
        ``.gif`` file (``.png`` writes only the middle frame; a folder name writes ``frame-0000.png`` ...).
    fps : float
        Frames per second of run time.
    max_frames : int, optional
        Cap on the number of frames (the frame times are then spread over the whole run).
    """
    from PIL import Image

    path = Path(path)
    idx = _sample_indices(run.t_s, 1.0 / fps)
    if max_frames is not None and len(idx) > max_frames:
        idx = idx[np.linspace(0, len(idx) - 1, max_frames).round().astype(int)]
    own = scene is None
    scene = scene or ReplayScene(run.tool_length_m, geometry)
    try:
        frames = []
        for i in idx:
            scene.set_q(run.q[i])
            frames.append(Image.fromarray(scene.render(width, height)))
    finally:
        if own:
            scene.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        frames[0].save(
            path, save_all=True, append_images=frames[1:], duration=int(round(1000.0 / fps)), loop=0, optimize=False
        )
    elif suffix == ".png":
        frames[len(frames) // 2].save(path)
    else:
        path.mkdir(parents=True, exist_ok=True)
        for k, im in enumerate(frames):
            im.save(path / f"frame-{k:04d}.png")
    return path
