"""One tracker frame of the M2 demonstration turned into a robot configuration and a verdict.

For every probe pose the AR stage asks: *could the robot put its instrument tip where the probe tip
is, with its shaft through the RCM port?* (paper Sec. II-C, Fig. 1b/6).  This module holds that
question without any I/O:

1. the probe tip in the robot base frame {B} through the transform chain of eq. (1),
   ``tip2base = tracker2base @ stylus2tracker @ tip2stylus``;
2. the RCM-constrained configuration from the robot's solver, warm-started from the previous frame;
3. the verdict: the solver's own status (reach, joint limits, insertion depth, convergence) and, the
   probe being a straight instrument itself, the distance of the probe's shaft (the stylus frame's
   +z axis, from the tip towards the handle) from the RCM point.

Units: millimetres here and in every record (``_mm``), metres only across the call into
:mod:`study.robot` (``_m``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from study.calibration.chain import tip_in_base
from study.geometry import check_transform
from study.protocol import Protocol
from study.robot.kinematics import LWR4

__all__ = [
    "FEASIBLE",
    "PROBE_MISSING",
    "PROBE_OFF_RCM",
    "ArFrame",
    "FeasibilityLimits",
    "RcmEvaluator",
    "probe_shaft_rcm_distance_mm",
]

#: verdicts this module adds to the solver's statuses (``RcmStatus`` values)
FEASIBLE = "feasible"
PROBE_OFF_RCM = "probe_off_rcm"
PROBE_MISSING = "probe_missing"


def probe_shaft_rcm_distance_mm(tip_mm: np.ndarray, shaft_dir: np.ndarray, rcm_mm: np.ndarray) -> float:
    """Distance (mm) of the RCM point from the probe's shaft.

    The shaft is the half-line from the tip along ``shaft_dir`` (towards the handle).  If the RCM
    lies behind the tip (the probe points away from the port) the distance is that to the tip itself.

    Parameters
    ----------
    tip_mm : ndarray, shape (3,)
        Probe tip in {B}, mm.
    shaft_dir : ndarray, shape (3,)
        Unit shaft direction in {B} (the stylus frame's +z).
    rcm_mm : ndarray, shape (3,)
        The RCM point in {B}, mm.
    """
    # in Python floats, numpy's operations in numpy's order (the same bits): it runs every frame
    (rx, ry, rz), (tx, ty, tz) = (np.asarray(v, dtype=float).tolist() for v in (rcm_mm, tip_mm))
    ux, uy, uz = np.asarray(shaft_dir, dtype=float).tolist()
    dx, dy, dz = rx - tx, ry - ty, rz - tz
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / n, uy / n, uz / n
    s = dx * ux + dy * uy + dz * uz
    if s <= 0.0:
        return math.sqrt(dx * dx + dy * dy + dz * dz)
    ex, ey, ez = dx - s * ux, dy - s * uy, dz - s * uz
    return math.sqrt(ex * ex + ey * ey + ez * ez)


@dataclass(frozen=True)
class FeasibilityLimits:
    """What makes an M2 sample feasible, from the protocol.

    Attributes
    ----------
    rcm_mm : tuple of 3 float
        The RCM point in {B} (protocol ``[rcm] point_mm``).
    insertion_depth_mm : (float, float)
        Allowed tip depth below the RCM along the shaft (``[rcm] insertion_depth_mm``).
    max_probe_rcm_distance_mm : float
        How far the probe's own shaft may pass from the RCM (``[probe] max_shaft_rcm_distance_mm``).
    tool_length_mm : float
        The robot instrument's shaft length (``[tool] shaft_length_mm``).
    home_deg : tuple of 7 float
        The configuration the solver starts from before the first frame (``[robot] home_deg``).
    """

    rcm_mm: tuple[float, float, float]
    insertion_depth_mm: tuple[float, float]
    max_probe_rcm_distance_mm: float
    tool_length_mm: float
    home_deg: tuple[float, ...]

    @classmethod
    def from_protocol(cls, proto: Protocol) -> FeasibilityLimits:
        return cls(
            rcm_mm=tuple(float(v) for v in proto.rcm.point_mm),  # type: ignore[arg-type]
            insertion_depth_mm=proto.rcm.insertion_depth_mm,
            max_probe_rcm_distance_mm=proto.probe.max_shaft_rcm_distance_mm,
            tool_length_mm=proto.tool.shaft_length_mm,
            home_deg=tuple(float(v) for v in proto.robot.home_deg),
        )


@dataclass(frozen=True, eq=False)
class ArFrame:
    """The outcome of one tracker frame: where the probe is, what the robot would do, and whether it may.

    Attributes
    ----------
    frame_number : int
        The tracker's frame counter.
    host_time_s : float
        ``time.monotonic()`` when the tracker frame was received.
    probe_visible : bool
        False if the probe was occluded or out of volume (then the poses are NaN).
    stylus2base_mm : ndarray, shape (4, 4)
        The probe marker {S} in {B}, mm.
    tip_in_base_mm : ndarray, shape (3,)
        The probe tip {P} in {B} (eq. 1), mm.
    q_rad : ndarray, shape (7,)
        The RCM-constrained configuration (the solver's best attempt even when infeasible; the last
        one when the probe is missing).
    status : str
        ``feasible``, a solver status (``out_of_reach``, ``joint_limit``, ``insertion_depth``,
        ``not_converged``), ``probe_off_rcm`` or ``probe_missing``.
    tip_error_mm, rcm_error_mm, insertion_depth_mm : float
        The solver's residuals at ``q_rad`` and the instrument tip's depth below the RCM.
    probe_rcm_distance_mm : float
        Distance of the probe's own shaft from the RCM (:func:`probe_shaft_rcm_distance_mm`).
    solve_time_s : float
        Wall time of the solve.
    quality : float
        The tracker's RMS marker error (mm).
    """

    frame_number: int
    host_time_s: float
    probe_visible: bool
    stylus2base_mm: np.ndarray
    tip_in_base_mm: np.ndarray
    q_rad: np.ndarray
    status: str
    tip_error_mm: float
    rcm_error_mm: float
    insertion_depth_mm: float
    probe_rcm_distance_mm: float
    solve_time_s: float
    quality: float = float("nan")

    @property
    def feasible(self) -> bool:
        return self.status == FEASIBLE


SolverFn = Callable[..., Any]


def _default_solver() -> SolverFn:
    from study.robot import solve_rcm_ik

    return solve_rcm_ik


class RcmEvaluator:
    """Turns probe poses into RCM-constrained configurations and verdicts, warm-starting each solve.

    Parameters
    ----------
    limits : FeasibilityLimits
    tracker2base : ndarray, shape (4, 4)
        ^B_N T from the eye-to-hand calibration (mm).
    tip_in_stylus_mm : ndarray, shape (3,)
        The pivot-calibrated probe tip in {S} (^S_P T).
    solver : callable, optional
        ``solve_rcm_ik(tip_target_m, rcm_m, q_prev, robot, *, depth_range_m)`` from
        :mod:`study.robot` (the default).
    """

    def __init__(
        self,
        limits: FeasibilityLimits,
        tracker2base: np.ndarray,
        tip_in_stylus_mm: np.ndarray,
        *,
        solver: SolverFn | None = None,
    ) -> None:
        self.limits = limits
        self.tracker2base = check_transform(tracker2base, name="tracker2base")
        tip = np.asarray(tip_in_stylus_mm, dtype=float)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise ValueError(f"tip_in_stylus_mm: expected 3 finite numbers (mm), got {tip_in_stylus_mm!r}")
        self.tip_in_stylus_mm = tip
        self.robot = LWR4(tool_length_m=limits.tool_length_mm / 1000.0)
        self.rcm_mm = np.asarray(limits.rcm_mm, dtype=float)
        self._rcm_m = self.rcm_mm / 1000.0
        self._depth_m = (limits.insertion_depth_mm[0] / 1000.0, limits.insertion_depth_mm[1] / 1000.0)
        self.home_rad = np.radians(np.asarray(limits.home_deg, dtype=float))
        self.q_prev = self.home_rad.copy()
        self._solver = solver if solver is not None else _default_solver()

    def reset(self) -> None:
        """Start the next solve from the home configuration again."""
        self.q_prev = self.home_rad.copy()

    def evaluate(
        self,
        stylus2tracker_mm: np.ndarray | None,
        *,
        frame_number: int = 0,
        host_time_s: float = float("nan"),
        quality: float = float("nan"),
    ) -> ArFrame:
        """Solve and judge one probe pose (None: the probe is not visible in this frame)."""
        if stylus2tracker_mm is None:
            return ArFrame(
                frame_number,
                host_time_s,
                False,
                np.full((4, 4), np.nan),
                np.full(3, np.nan),
                self.q_prev.copy(),
                PROBE_MISSING,
                np.nan,
                np.nan,
                np.nan,
                np.nan,
                0.0,
                quality,
            )
        stylus2tracker = np.asarray(stylus2tracker_mm, dtype=float)
        stylus2base = self.tracker2base @ stylus2tracker
        tip_mm = tip_in_base(self.tracker2base, stylus2tracker, self.tip_in_stylus_mm)
        probe_dist = probe_shaft_rcm_distance_mm(tip_mm, stylus2base[:3, 2], self.rcm_mm)
        t0 = time.perf_counter()
        res = self._solver(tip_mm / 1000.0, self._rcm_m, self.q_prev, self.robot, depth_range_m=self._depth_m)
        solve_s = time.perf_counter() - t0
        q = np.asarray(res.q, dtype=float)
        if q.shape == (7,) and np.all(np.isfinite(q)):
            self.q_prev = q.copy()  # warm start the next frame, feasible or not: it is the closest guess
        else:
            q = self.q_prev.copy()
        status = str(getattr(res.status, "value", res.status))
        if bool(res.feasible):
            status = FEASIBLE if probe_dist <= self.limits.max_probe_rcm_distance_mm else PROBE_OFF_RCM
        return ArFrame(
            frame_number=frame_number,
            host_time_s=host_time_s,
            probe_visible=True,
            stylus2base_mm=stylus2base,
            tip_in_base_mm=tip_mm,
            q_rad=q,
            status=status,
            tip_error_mm=float(res.tip_error_m) * 1000.0,
            rcm_error_mm=float(res.rcm_error_m) * 1000.0,
            insertion_depth_mm=float(res.insertion_depth_m) * 1000.0,
            probe_rcm_distance_mm=probe_dist,
            solve_time_s=solve_s,
            quality=quality,
        )
