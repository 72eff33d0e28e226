"""The simulated operator of the shared-control condition (issue #20, item 5).

A callable ``operator(control)`` for :func:`study.robot.shared.reproduce_shared`, called before
every control step.  It watches the desired trajectory a little ahead of the current phase, as an
operator watching the console would, and corrects it where it strays from the phantom's contour:

1. Every ``check_period_s`` of run time it looks at the phase ``phi_a = phase + lookahead_s``
   (default ``min_lead_s + blend_s`` of the controller plus 0.1 s, so that a via-point there is
   accepted and its blend ends before it).
2. If the desired position ``D(phi_a)`` is farther than ``threshold_mm`` from the contour (the
   protocol's contour spline in {B}, :meth:`study.protocol.Contour.sample`), it scans the stretch
   ``[phi_a, phi_a + spacing_s / 2]`` for the phase where the distance is largest and adds a
   via-point there, at the nearest point of the contour (``source="simulated_operator"``).
3. Rate limits: at most one request per ``spacing_s`` of phase (default the correlation time of
   the adaptation, :func:`study.learning.correlation_time_s`, within which one via-point already
   moves the trajectory) and at most ``max_per_run`` requests per run; a refused request counts.
4. Optionally it holds once for ``hold_s`` of run time when the phase reaches ``hold_at_phase_s``
   and then resumes (:func:`simulated_operator` draws whether and where from the seed).

It is deterministic: its decisions depend only on the controller's state and its own settings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from study.learning import correlation_time_s
from study.protocol import Protocol, SharedControlCondition
from study.robot.shared import SharedControl

__all__ = ["OPERATOR_SOURCE", "THRESHOLD_SPREAD", "SimulatedOperator", "nearest_on_polyline", "simulated_operator"]

log = logging.getLogger(__name__)

OPERATOR_SOURCE = "simulated_operator"
#: the range of the factor on the protocol's correction threshold, drawn once per run (an assumption of
#: the simulated operator, not a measured property of people)
THRESHOLD_SPREAD = (0.75, 1.25)
#: contour samples for the distance (about 0.3 mm apart on the paper's 180 mm contour)
CONTOUR_SAMPLES = 600


def nearest_on_polyline(points_mm: np.ndarray, polyline_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point of a polyline to each point, and the distance.

    Parameters
    ----------
    points_mm : array-like, shape (k, 3)
    polyline_mm : array-like, shape (n, 3), n >= 2

    Returns
    -------
    nearest_mm : ndarray, shape (k, 3)
    distance_mm : ndarray, shape (k,)
    """
    p = np.atleast_2d(np.asarray(points_mm, dtype=float))
    poly = np.asarray(polyline_mm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or poly.ndim != 2 or poly.shape[1] != 3 or len(poly) < 2:
        raise ValueError(f"expected points (k, 3) and a polyline (n >= 2, 3), got {p.shape} and {poly.shape}")
    a, b = poly[:-1], poly[1:]  # segments (n-1, 3)
    ab = b - a
    len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    u = np.clip(np.einsum("kij,ij->ki", p[:, None, :] - a[None], ab) / len2, 0.0, 1.0)  # (k, n-1)
    foot = a[None] + u[:, :, None] * ab[None]  # (k, n-1, 3)
    d = np.linalg.norm(foot - p[:, None, :], axis=2)
    j = np.argmin(d, axis=1)
    rows = np.arange(len(p))
    return foot[rows, j], d[rows, j]


@dataclass
class SimulatedOperator:
    """Corrects the shared-control reproduction towards the contour (module docstring).

    Parameters
    ----------
    contour_mm : array-like, shape (n, 3)
        The contour in {B}, densely sampled (a polyline).
    threshold_mm : float
        Correct where the desired trajectory is farther than this from the contour.
    sd_mm : float
        Tolerance of the via-points it adds.
    max_per_run : int
        Requests per run at most.
    spacing_s : float, optional
        Phase between two requests at least (default: the adaptation's correlation time).
    lookahead_s : float, optional
        How far ahead of the phase it looks (default ``min_lead_s + blend_s + 0.1``).
    check_period_s : float
        Run time between two looks.
    hold_at_phase_s : float, optional
        Hold once when the phase reaches this, for ``hold_s`` of run time, then resume.
    hold_s : float
    """

    contour_mm: np.ndarray
    threshold_mm: float = 2.0
    sd_mm: float = 1.0
    max_per_run: int = 3
    spacing_s: float | None = None
    lookahead_s: float | None = None
    check_period_s: float = 0.05
    hold_at_phase_s: float | None = None
    hold_s: float = 1.0
    requests: list[Any] = field(default_factory=list, init=False)
    _last_check_s: float = field(default=-np.inf, init=False)
    _held_at_s: float | None = field(default=None, init=False)
    _resumed: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        self.contour_mm = np.asarray(self.contour_mm, dtype=float)
        if self.contour_mm.ndim != 2 or self.contour_mm.shape[1] != 3 or len(self.contour_mm) < 2:
            raise ValueError(f"contour_mm: expected shape (n >= 2, 3), got {self.contour_mm.shape}")
        for name in ("threshold_mm", "sd_mm", "check_period_s", "hold_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.max_per_run < 0:
            raise ValueError(f"max_per_run must be >= 0, got {self.max_per_run}")

    def distance_mm(self, points_mm: Any) -> np.ndarray:
        """Distance (mm) of each point (k, 3) from the contour."""
        return nearest_on_polyline(points_mm, self.contour_mm)[1]

    def __call__(self, control: SharedControl) -> None:
        if control.done:
            return
        self._hold(control)
        if control.t_s - self._last_check_s < self.check_period_s - 1e-12:
            return
        self._last_check_s = control.t_s
        if len(self.requests) >= self.max_per_run or control.held:
            return
        spacing = self._spacing(control)
        lookahead = self.lookahead_s if self.lookahead_s is not None else control.min_lead_s + control.blend_s + 0.1
        phi_a = control.phase_s + lookahead
        if phi_a > control.phase_end_s:
            return
        if self.requests and phi_a - self.requests[-1].t_s < spacing:
            return
        if self.distance_mm(control.desired_mm(phi_a)[None])[0] <= self.threshold_mm:
            return
        # the worst point of the stretch ahead, and the contour point nearest to it
        phases = np.linspace(phi_a, min(phi_a + spacing / 2.0, control.phase_end_s), 16)
        desired = np.array([control.desired_mm(p) for p in phases])
        nearest, dist = nearest_on_polyline(desired, self.contour_mm)
        i = int(np.argmax(dist))
        record = control.add_via_point(float(phases[i]), nearest[i], self.sd_mm, source=OPERATOR_SOURCE)
        self.requests.append(record)
        log.debug(
            "simulated operator: via-point at phase %.2f s (%.1f mm off the contour) %s",
            phases[i],
            dist[i],
            "accepted" if record.accepted else f"refused: {record.reason}",
        )

    def _spacing(self, control: SharedControl) -> float:
        if self.spacing_s is None:
            self.spacing_s = (
                float(control.correlation_time_s)
                if control.correlation_time_s is not None
                else float(correlation_time_s(control.trajectory))
            )
        return self.spacing_s

    def _hold(self, control: SharedControl) -> None:
        if self.hold_at_phase_s is None or self._resumed:
            return
        if self._held_at_s is None:
            if control.phase_s >= self.hold_at_phase_s:
                control.hold(source=OPERATOR_SOURCE)
                self._held_at_s = control.t_s
        elif control.t_s - self._held_at_s >= self.hold_s:
            control.resume(source=OPERATOR_SOURCE)
            self._resumed = True


def simulated_operator(
    protocol: Protocol,
    trajectory: Any,
    rng: np.random.Generator,
    *,
    repetition: int = 1,
    hold_repetition: int | None = None,
    sd_mm: float | None = None,
    threshold_mm: float | None = None,
    max_per_run: int = 3,
) -> SimulatedOperator:
    """The simulated operator of one run of the protocol's shared-control condition.

    Parameters
    ----------
    protocol : Protocol
        Its contour, and the condition's ``correction_threshold_mm`` and ``via_point_sd_mm`` (unless
        given; defaults 1.5 mm and 1 mm without a condition).  The protocol's threshold is scaled per
        run by a factor drawn from :data:`THRESHOLD_SPREAD` (an operator does not notice the same
        deviation every time, so repetitions differ); a given ``threshold_mm`` is used as it is.
    trajectory : with t_s (m,)
        The trajectory of the run (for the hold's phase).
    rng : numpy.random.Generator
        Draws where the hold happens (in the middle half of the trajectory), how long it lasts, and
        the run's threshold.
    repetition : int
        Which repetition this run is.
    hold_repetition : int, optional
        The repetition in which the operator holds once for about 1 s (none if None).
    """
    settings = protocol.shared_control or SharedControlCondition()
    t = np.asarray(trajectory.t_s, dtype=float)
    hold_at = float(rng.uniform(t[0] + 0.25 * (t[-1] - t[0]), t[0] + 0.75 * (t[-1] - t[0])))
    hold_s = float(rng.uniform(0.9, 1.1))
    if threshold_mm is None:  # what the operator notices varies from run to run (THRESHOLD_SPREAD)
        threshold_mm = settings.correction_threshold_mm * float(rng.uniform(*THRESHOLD_SPREAD))
    return SimulatedOperator(
        contour_mm=protocol.contour.sample(CONTOUR_SAMPLES),
        threshold_mm=threshold_mm,
        sd_mm=sd_mm if sd_mm is not None else settings.via_point_sd_mm,
        max_per_run=max_per_run,
        hold_at_phase_s=hold_at if repetition == hold_repetition else None,
        hold_s=hold_s,
    )
