"""What the operator reviews: the calibration results, the learned trajectory and the reproduction runs.

No Qt here; the console's pages draw these records.

* :func:`review_calibration` reads ``calibration.json`` (through
  :func:`study.calibration.store.load_calibration`) and checks each section against the protocol's
  thresholds: pivot RMS, eye-to-hand validation median, headset FRE (paper Sec. III-A).  The
  check is the one the lab rig's ``calibrate`` step makes (``study.session.lab.check_calibration_file``),
  and :meth:`CalibrationReport.summary` gives that step's summary, so it could use this function.
* :func:`calibration_rejection` says why the last calibration attempt of a session was not accepted,
  from the session log.
* :func:`tube_outline_xy` is the x-y outline of the GMR mean +- k sigma (the learning page's tube),
  :func:`load_learned` reads ``gmr.tsv`` with it.
* :func:`newest_run` finds a modality's newest reproduction run, :func:`replay_video` its rendered replay.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from study.calibration.store import HandEyeSection, PivotSection, load_calibration
from study.data import modality_dir, reproduction_dir
from study.errors import StudyError
from study.protocol import Protocol
from study.session.runner import EventKind

__all__ = [
    "CalibrationReport",
    "CalibrationSection",
    "HandEyeReview",
    "HeadsetReview",
    "LearnedTrajectory",
    "PivotReview",
    "SectionReview",
    "calibration_rejection",
    "load_learned",
    "newest_run",
    "replay_video",
    "review_calibration",
    "tube_outline_xy",
]


class CalibrationSection(Enum):
    """The three sections of ``calibration.json``, in the order of the procedure."""

    PIVOT = "pivot"
    HAND_EYE = "hand_eye"
    HEADSET = "headset"

    @property
    def label(self) -> str:
        """The operator's name of the step."""
        return {"pivot": "pivot", "hand_eye": "eye-to-hand", "headset": "headset"}[self.value]

    @property
    def metric(self) -> str:
        """What is checked against the threshold (the key in the lab step's summary)."""
        return {"pivot": "rms_mm", "hand_eye": "validation median", "headset": "fre_mm"}[self.value]


@dataclass(frozen=True)
class SectionReview:
    """One section checked against the protocol.

    Attributes
    ----------
    section : CalibrationSection
    present : bool
        The section is in the file (that step has run).
    value_mm : float or None
        The error checked against the threshold (pivot RMS, eye-to-hand validation median,
        headset FRE); None if the section is missing or the value is not a number.
    threshold_mm : float
        The protocol's acceptance threshold.
    within_threshold : bool
        ``value_mm <= threshold_mm`` (False if missing).
    recorded_threshold_mm : float or None
        The threshold the procedure stored with its result.
    recorded_accepted : bool or None
        The procedure's own verdict, as stored (None if the file does not say).
    """

    section: CalibrationSection
    present: bool
    value_mm: float | None
    threshold_mm: float
    within_threshold: bool
    recorded_threshold_mm: float | None = None
    recorded_accepted: bool | None = None


@dataclass(frozen=True)
class PivotReview(SectionReview):
    """The pivot calibration: the tip in the marker frame, RMS and max residual."""

    tip_in_stylus_mm: tuple[float, ...] = ()
    rms_mm: float | None = None
    max_mm: float | None = None


@dataclass(frozen=True)
class HandEyeReview(SectionReview):
    """The eye-to-hand calibration (AX = XB): solver, poses, residual, validation errors."""

    method: str = ""
    n_poses: int | None = None
    residual_rms_mm: float | None = None
    validation_median_mm: float | None = None
    validation_sd_mm: float | None = None
    validation_n: int | None = None


@dataclass(frozen=True)
class HeadsetReview(SectionReview):
    """The headset registration (eq. 5): points, FRE, TRE."""

    n_points: int | None = None
    fre_mm: float | None = None
    tre_mm: float | None = None


@dataclass(frozen=True)
class CalibrationReport:
    """The calibration file of one participant against the protocol.

    Attributes
    ----------
    path : Path
    sections : tuple of SectionReview
        Pivot, eye-to-hand, headset, in that order (missing ones with ``present=False``).
    """

    path: Path
    sections: tuple[SectionReview, ...]

    @property
    def accepted(self) -> bool:
        """Every section is there and within the protocol's threshold."""
        return all(s.present and s.within_threshold for s in self.sections)

    @property
    def present(self) -> tuple[SectionReview, ...]:
        """The sections in the file."""
        return tuple(s for s in self.sections if s.present)

    def section(self, which: CalibrationSection) -> SectionReview:
        return next(s for s in self.sections if s.section is which)

    def summary(self) -> dict[str, Any]:
        """The summary a ``calibrate`` step returns to the runner (logged with the step).

        ``{"accepted": bool, "sections": {name: {"accepted": bool, <metric>: value, "threshold_mm": t}}}``,
        a missing section as ``{"accepted": False, "reason": "missing: run that calibration step"}``.
        """
        sections: dict[str, Any] = {}
        for s in self.sections:
            if not s.present:
                sections[s.section.value] = {"accepted": False, "reason": "missing: run that calibration step"}
            else:
                sections[s.section.value] = {
                    "accepted": s.within_threshold,
                    s.section.metric: s.value_mm,
                    "threshold_mm": s.threshold_mm,
                }
        return {"accepted": self.accepted, "sections": sections}


def _number(value: Any) -> float | None:
    """A JSON number as a float (None for anything else; a bool is not a number here)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _count(value: Any) -> int | None:
    number = _number(value)
    return None if number is None else int(number)


def _flag(value: Any) -> bool | None:
    return value if isinstance(value, bool) else None


def review_calibration(path: str | Path, protocol: Protocol) -> CalibrationReport | None:
    """Check ``calibration.json`` at ``path`` against ``protocol``'s thresholds; None if there is no file.

    Raises
    ------
    DataFormatError
        If the file is not valid JSON or a transform in it is malformed (the message names it).
    """
    path = Path(path)
    if not path.exists():
        return None
    cal = load_calibration(path)  # the typed sections (study.calibration.store), checked as it reads them
    acc = protocol.calibration
    limits = {
        CalibrationSection.PIVOT: float(acc.accept_pivot_rms_mm),
        CalibrationSection.HAND_EYE: float(acc.accept_hand_eye_median_mm),
        CalibrationSection.HEADSET: float(acc.accept_headset_fre_mm),
    }
    sections = {CalibrationSection.PIVOT: cal.pivot, CalibrationSection.HAND_EYE: cal.hand_eye,
                CalibrationSection.HEADSET: cal.headset}  # fmt: skip
    reviews: list[SectionReview] = []
    for which, sec in sections.items():
        limit = limits[which]
        if sec is None:
            reviews.append(
                SectionReview(which, present=False, value_mm=None, threshold_mm=limit, within_threshold=False)
            )
            continue
        common = {
            "section": which,
            "present": True,
            "threshold_mm": limit,
            "recorded_threshold_mm": sec.threshold_mm,
            "recorded_accepted": sec.accepted,
        }
        if isinstance(sec, PivotSection):
            value = sec.rms_mm
            reviews.append(
                PivotReview(
                    **common,
                    value_mm=value,
                    within_threshold=value is not None and value <= limit,
                    tip_in_stylus_mm=tuple(float(x) for x in sec.tip_in_stylus_mm),
                    rms_mm=value,
                    max_mm=sec.max_mm,
                )
            )
        elif isinstance(sec, HandEyeSection):
            validation = sec.validation
            value = validation.median_mm if validation is not None else None
            reviews.append(
                HandEyeReview(
                    **common,
                    value_mm=value,
                    within_threshold=value is not None and value <= limit,
                    method=sec.method or "",
                    n_poses=sec.n_poses,
                    residual_rms_mm=sec.residual_rms_mm,
                    validation_median_mm=value,
                    validation_sd_mm=validation.sd_mm if validation is not None else None,
                    validation_n=validation.n if validation is not None else None,
                )
            )
        else:
            value = sec.fre_mm
            reviews.append(
                HeadsetReview(
                    **common,
                    value_mm=value,
                    within_threshold=value is not None and value <= limit,
                    n_points=sec.n_points,
                    fre_mm=value,
                    tre_mm=sec.tre_mm,
                )
            )
    return CalibrationReport(path, tuple(reviews))


def calibration_rejection(records: Sequence[Mapping[str, Any]]) -> str:
    """Why the last calibration attempt was not accepted ("" if it was, or none was made).

    Reads the newest of ``calibration_rejected``, ``step_completed`` and ``step_failed``: a redo asked
    for by the operator, the sections outside the thresholds, or the calibration step's error.
    """
    last = next(
        (
            r
            for r in reversed(records)
            if r.get("event") in (EventKind.CALIBRATION_REJECTED, EventKind.STEP_COMPLETED, EventKind.STEP_FAILED)
        ),
        None,
    )
    if last is None:
        return ""
    if last["event"] == EventKind.CALIBRATION_REJECTED:
        summary = last.get("summary") or {}
        if summary.get("operator") == "redo":
            return "the operator asked for a redo"
        bad = [k for k, v in (summary.get("sections") or {}).items() if not v.get("accepted")]
        return "outside the thresholds: " + ", ".join(bad) if bad else "rejected"
    if last["event"] == EventKind.STEP_FAILED and last.get("step") == "calibration":
        return str(last.get("error", "failed"))
    return ""


# ------------------------------------------------------------------------------------ learning
def tube_outline_xy(mean: np.ndarray, cov: np.ndarray, k: float = 2.0) -> np.ndarray:
    """Closed x-y outline of the mean +- ``k`` sigma across the path; shape (2m + 1, 2).

    At each sample the offset is along the in-plane normal n of the path (the tangent turned by 90
    degrees), with the standard deviation of the x-y covariance along n: ``sqrt(n^T C n)``.

    Parameters
    ----------
    mean : ndarray, shape (m, >=2)
        The GMR mean X_d (mm).
    cov : ndarray, shape (m, >=2, >=2)
        Its covariances (mm^2).
    k : float
        Number of standard deviations.
    """
    d = np.gradient(mean[:, :2], axis=0)
    n = np.column_stack([-d[:, 1], d[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    var = np.einsum("ni,nij,nj->n", n, cov[:, :2, :2], n)
    off = n * (k * np.sqrt(np.maximum(var, 0.0)))[:, None]
    left, right = mean[:, :2] + off, mean[:, :2] - off
    return np.vstack([left, right[::-1], left[:1]])


@dataclass(frozen=True, eq=False)
class LearnedTrajectory:
    """A modality's learned trajectory (``gmr.tsv``) and its 2-sigma tube.

    Attributes
    ----------
    t_s : ndarray, shape (m,)
    mean_mm : ndarray, shape (m, 3)
    cov_mm2 : ndarray, shape (m, 3, 3)
    tube_xy : ndarray, shape (2m + 1, 2)
    """

    t_s: np.ndarray
    mean_mm: np.ndarray
    cov_mm2: np.ndarray
    tube_xy: np.ndarray


def load_learned(data_root: str | Path, participant_id: str, modality: str, k: float = 2.0) -> LearnedTrajectory | None:
    """The learned trajectory of ``modality`` with its ``k``-sigma tube; None before the learning step."""
    from study.learning.store import read_trajectory_tsv

    path = modality_dir(Path(data_root), participant_id, modality) / "gmr.tsv"
    if not path.exists():
        return None
    t, mean, cov = read_trajectory_tsv(path)
    return LearnedTrajectory(t, mean, cov, tube_outline_xy(mean, cov, k))


# -------------------------------------------------------------------------------- reproduction
def newest_run(data_root: str | Path, participant_id: str, modality: str) -> Path | None:
    """The newest reproduction run (``reproduction/run-<k>.tsv``) of ``modality``, from the runs' sidecars."""
    from study.robot.runfile import read_run_sidecar, run_files

    best = None
    for _, path in run_files(reproduction_dir(Path(data_root), participant_id)):
        try:
            side = read_run_sidecar(path)
        except StudyError:
            continue
        if side.recording.modality == modality:
            best = path
    return best


def replay_video(run_meta: Mapping[str, Any] | None, run_path: Path | None) -> Path | None:
    """The run's rendered replay (``replay-<k>.gif`` named in its sidecar), if it exists on disk."""
    name = (run_meta or {}).get("replay")
    if not name or run_path is None:
        return None
    path = run_path.parent / str(name)
    return path if path.exists() else None
