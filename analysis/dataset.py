"""Read a study's data root (``docs/data-format.md``) into what the analysis needs.

Everything that cannot be used is *skipped with a reason* rather than failing the whole report: a
participant without one of the modalities, an empty or cut demonstration, a non-numeric cell, a
malformed ``tlx.json`` or ``calibration.json``.  Data files are only read, never changed.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from analysis.metrics import (
    DemoMetrics,
    ErrorSummary,
    SharedRunMetrics,
    demo_metrics,
    error_summary,
    held_time,
    hold_intervals,
    rcm_error,
    shared_run_metrics,
    tracking_error,
    via_point_windows,
)
from analysis.workers import Workers
from study.calibration.store import CalibrationSet, load_calibration
from study.data import DemoSidecar, demo_files, read_demo, read_json
from study.data.demo import recording_files, recording_problem, sidecar_path
from study.data.layout import Participant, read_registry
from study.data.records import (
    check_object,
    optional_bool,
    optional_int,
    optional_number,
    optional_object,
    optional_str,
    optional_vector,
    require,
)
from study.errors import DataFormatError, StudyError
from study.questionnaires.errors import QuestionnaireError
from study.questionnaires.tlx import SUBSCALE_IDS, check_rating, check_weights, tlx_equations
from study.robot.runfile import RunSidecar, RunTable, read_run_table

__all__ = [
    "SHARED_COLUMNS",
    "TLX_SUBSCALES",
    "AdaptedRunRecord",
    "DemoRecord",
    "HoldEvent",
    "RunRecord",
    "SharedControlLog",
    "Skipped",
    "StudyData",
    "TlxRecord",
    "ViaPoint",
    "find_data_root",
    "load_study",
    "score_tlx",
]

log = logging.getLogger(__name__)

TLX_SUBSCALES = SUBSCALE_IDS  # MD PD TD PE EF FR
#: participants per job of :func:`load_study` when worker processes share the reading
LOAD_CHUNK = 50
_SCORE_TOL = 0.01  # tlx.json stores scores rounded to about 3 decimals
_ERROR_CHECK_MM = 0.01  # stored vs recomputed e_tra/e_rcm: 6-decimal positions and unit axes allow ~1e-4 mm


@dataclass(frozen=True)
class Skipped:
    """Something the analysis could not use: the file (relative to the data root) and why."""

    what: str
    reason: str


@dataclass(frozen=True)
class DemoRecord:
    """One usable demonstration and its metrics."""

    participant_id: str
    modality: str
    demo: int
    metrics: DemoMetrics
    path: Path
    rate_hz: float
    source_device: str
    synthetic: bool


@dataclass(frozen=True)
class TlxRecord:
    """NASA-TLX scores of one participant after one modality, recomputed from the answers.

    Attributes
    ----------
    ratings : dict
        The six ratings, 0-100.
    weights : dict or None
        Pairwise-comparison weights (sum 15), None for raw TLX.
    raw : float
        Mean of the ratings (RTLX).
    weighted : float
        sum(w r) / 15, NaN without weights.
    adjusted : dict or None
        w r / 15 per subscale (they add up to ``weighted``).
    """

    participant_id: str
    modality: str
    ratings: dict[str, float]
    weights: dict[str, float] | None
    raw: float
    weighted: float
    adjusted: dict[str, float] | None
    synthetic: bool


@dataclass(frozen=True)
class RunRecord:
    """One reproduction run with e_tra and e_rcm summaries (eq. (17)).

    Attributes
    ----------
    controller : str
        The null-space form it was computed with (the sidecar's ``controller.secondary``):
        ``"paper"`` (eq. (15) as printed) or ``"priority"`` (task priority); ``""`` when the sidecar
        does not say (older data) or says something unusable (a note says what).
    execution_model : str
        One line on what executed the joint command (the sidecar's ``execution_model.description``:
        the simulated arm's delay, servo lag and limits); ``""`` when absent or unusable.
    """

    participant_id: str
    run: int
    source: str
    modality: str | None
    e_tra_source: str
    target: str
    e_tra: ErrorSummary
    e_rcm: ErrorSummary | None
    e_rcm_source: str
    duration_s: float
    path: Path
    rcm_mm: tuple[float, float, float] | None
    controller: str = ""
    execution_model: str = ""


#: The columns an adapted (shared-control) run adds to a reproduction run (docs/data-format.md)
SHARED_COLUMNS = ("phase_s", "rate", "learned_x_mm", "learned_y_mm", "learned_z_mm", "learned_mahalanobis")
_HOLD_ACTIONS = ("hold", "resume")


@dataclass(frozen=True)
class ViaPoint:
    """One operator request for a via-point during an adapted run, accepted or refused.

    Attributes
    ----------
    seq : int
        Its number in the run (1, 2, ...).
    added_at_s : float
        Run time of the request (s).
    t_s : float
        Its phase on the learned trajectory's time axis (s).
    point_mm : tuple of 3 float
        Where the operator wanted the tip, in {B} (mm).
    sd_mm : float
        Its tolerance (standard deviation, mm).
    source : str
        ``console``, ``simulated_operator``, ``script`` or ``probe``.
    accepted : bool
    reason : str or None
        Why it was refused.
    undone_at_s : float or None
        Run time it was undone, None if it never was.
    """

    seq: int
    added_at_s: float
    t_s: float
    point_mm: tuple[float, float, float]
    sd_mm: float
    source: str
    accepted: bool
    reason: str | None
    undone_at_s: float | None


@dataclass(frozen=True)
class HoldEvent:
    """A hold or resume of an adapted run: run time, ``action`` (hold / resume), phase, who."""

    at_s: float
    action: str
    phase_s: float | None
    source: str


@dataclass(frozen=True)
class SharedControlLog:
    """The ``shared_control`` object of an adapted run's sidecar (docs/data-format.md).

    Attributes
    ----------
    condition : str
        The protocol's condition id (``M3``).
    gmr : str or None
        The learned trajectory that was adapted (``sub-<id>/<modality>/gmr.tsv``).
    correlation_time_s : float
        Support radius of the adaptation's temporal correlation (s): the via-points' windows.
    via_points : tuple of ViaPoint
        Every request, in order.
    holds : tuple of HoldEvent
    n_accepted, n_refused : int or None
        As the sidecar states them (checked against ``via_points``).
    """

    condition: str
    gmr: str | None
    correlation_time_s: float
    min_lead_s: float | None
    blend_s: float | None
    hold_ramp_s: float | None
    via_points: tuple[ViaPoint, ...]
    holds: tuple[HoldEvent, ...]
    n_accepted: int | None
    n_refused: int | None

    @classmethod
    def from_json(cls, data: Any, where: str) -> SharedControlLog:
        """Take the ``shared_control`` object apart.

        Raises
        ------
        DataFormatError
            Naming ``where`` and the key: a required key missing or of the wrong type.
        """
        obj = check_object(data, where, "the sidecar's shared_control object")
        condition = optional_str(obj, "condition", where, required=True)
        corr = _required_number(obj, "correlation_time_s", where)
        if corr <= 0:
            raise DataFormatError(
                f"{where}: key 'correlation_time_s' is {corr!r}, expected a positive number of seconds"
            )
        vps = require(obj, "via_points", where)
        if not isinstance(vps, list):
            raise DataFormatError(f"{where}: key 'via_points' is {vps!r}, expected a list of via-point objects")
        holds = obj.get("holds", [])
        if not isinstance(holds, list):
            raise DataFormatError(f"{where}: key 'holds' is {holds!r}, expected a list of hold objects")
        return cls(
            condition=str(condition),
            gmr=optional_str(obj, "gmr", where),
            correlation_time_s=float(corr),
            min_lead_s=optional_number(obj, "min_lead_s", where),
            blend_s=optional_number(obj, "blend_s", where),
            hold_ramp_s=optional_number(obj, "hold_ramp_s", where),
            via_points=tuple(_via_point(v, f"{where}: via_points[{i}]") for i, v in enumerate(vps)),
            holds=tuple(_hold(h, f"{where}: holds[{i}]") for i, h in enumerate(holds)),
            n_accepted=optional_int(obj, "n_accepted", where),
            n_refused=optional_int(obj, "n_refused", where),
        )


def _required_number(obj: Any, key: str, where: str) -> float:
    """A required, finite number of a shared-control record (null refused as well as absent)."""
    value = optional_number(obj, key, where, required=True)
    if value is None:
        raise DataFormatError(f"{where}: key {key!r} is null, expected a number")
    return float(value)


def _via_point(data: Any, where: str) -> ViaPoint:
    obj = check_object(data, where, "a via-point")
    point = optional_vector(obj, "point_mm", where, 3, required=True)
    sd = _required_number(obj, "sd_mm", where)
    if sd <= 0:
        raise DataFormatError(f"{where}: key 'sd_mm' is {sd!r}, expected a positive number of mm")
    undone = optional_number(obj, "undone_at_s", where)
    return ViaPoint(
        seq=int(optional_int(obj, "seq", where, required=True, nullable=False) or 0),
        added_at_s=_required_number(obj, "added_at_s", where),
        t_s=_required_number(obj, "t_s", where),
        point_mm=(float(point[0]), float(point[1]), float(point[2])) if point is not None else (0.0, 0.0, 0.0),
        sd_mm=float(sd),
        source=optional_str(obj, "source", where) or "unknown",
        accepted=bool(optional_bool(obj, "accepted", where, required=True)),
        reason=optional_str(obj, "reason", where),
        undone_at_s=None if undone is None else float(undone),
    )


def _hold(data: Any, where: str) -> HoldEvent:
    obj = check_object(data, where, "a hold")
    action = optional_str(obj, "action", where, required=True)
    if action not in _HOLD_ACTIONS:
        raise DataFormatError(f"{where}: key 'action' is {action!r}, expected one of {', '.join(_HOLD_ACTIONS)}")
    phase = optional_number(obj, "phase_s", where)
    return HoldEvent(
        at_s=_required_number(obj, "at_s", where),
        action=str(action),
        phase_s=None if phase is None else float(phase),
        source=optional_str(obj, "source", where) or "unknown",
    )


@dataclass(frozen=True)
class AdaptedRunRecord:
    """One adapted (shared-control) run: the operator moved the learned trajectory while it ran.

    Attributes
    ----------
    condition : str
        The condition id (the sidecar's ``shared_control.condition``, ``M3``).
    learned_from : str or None
        The modality whose ``gmr.tsv`` was adapted (``M2``).
    log : SharedControlLog
        Via-points and holds as recorded.
    metrics : SharedRunMetrics
        Deviation from the learned mean, time in the 2-sigma tube, e_tra, e_rcm, time held.
    """

    participant_id: str
    condition: str
    run: int
    path: Path
    learned_from: str | None
    source: str
    target: str
    log: SharedControlLog
    metrics: SharedRunMetrics
    e_tra_source: str
    e_rcm_source: str
    rcm_mm: tuple[float, float, float]
    controller: str = ""
    synthetic: bool = False

    @property
    def n_accepted(self) -> int:
        return sum(v.accepted for v in self.log.via_points)

    @property
    def n_refused(self) -> int:
        return sum(not v.accepted for v in self.log.via_points)

    @property
    def n_undone(self) -> int:
        return sum(v.accepted and v.undone_at_s is not None for v in self.log.via_points)


@dataclass
class StudyData:
    """Everything usable in a data root, and what was skipped."""

    root: Path
    participants: dict[str, Participant | None] = field(default_factory=dict)
    modalities: tuple[str, ...] = ()
    demos: list[DemoRecord] = field(default_factory=list)
    tlx: dict[tuple[str, str], TlxRecord] = field(default_factory=dict)
    calibration: dict[str, CalibrationSet] = field(default_factory=dict)
    gmr_paths: dict[tuple[str, str], Path] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
    adapted_runs: list[AdaptedRunRecord] = field(default_factory=list)
    condition_tlx: dict[tuple[str, str], TlxRecord] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    synthetic_reasons: list[str] = field(default_factory=list)

    @property
    def synthetic(self) -> bool:
        return bool(self.synthetic_reasons)

    def rel(self, path: Path) -> str:
        try:
            return str(Path(path).relative_to(self.root))
        except ValueError:
            return str(path)

    def skip(self, path: Path | str, reason: str) -> None:
        what = self.rel(Path(path)) if isinstance(path, Path) else path
        log.info("skipped %s: %s", what, reason)
        self.skipped.append(Skipped(what, reason))

    def mark_synthetic(self, reason: str) -> None:
        if reason not in self.synthetic_reasons:
            self.synthetic_reasons.append(reason)

    @property
    def conditions(self) -> tuple[str, ...]:
        """The shared-control conditions with at least one usable adapted run (``("M3",)``)."""
        return tuple(sorted({r.condition for r in self.adapted_runs}))

    @property
    def comparison(self) -> tuple[str, str] | None:
        """The two modalities compared, reference first (M1, M2 when present)."""
        mods = list(self.modalities)
        if "M1" in mods and "M2" in mods:
            return ("M1", "M2")
        if len(mods) >= 2:
            return (mods[0], mods[1])
        return None


def find_data_root(path: str | Path) -> Path:
    """The data root for ``path``: itself, or ``path/participants`` (what ``study demo --out`` writes).

    Raises
    ------
    StudyError
        If neither holds ``participants.tsv`` nor ``sub-*`` folders.
    """
    path = Path(path)
    if not path.is_dir():
        raise StudyError(
            f"{path}: no such folder; give the data root (the folder with participants.tsv and sub-* folders)"
        )

    def looks_like_root(p: Path) -> bool:
        return (p / "participants.tsv").exists() or any(c.is_dir() and c.name.startswith("sub-") for c in p.iterdir())

    if looks_like_root(path):
        return path
    if (path / "participants").is_dir() and looks_like_root(path / "participants"):
        return path / "participants"
    raise StudyError(
        f"{path}: no participants.tsv and no sub-* folders here or "
        f"in {path / 'participants'}; is this a study data root?"
    )


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataFormatError(f"{what} is {value!r}, not a number")
    v = float(value)
    if not math.isfinite(v):
        raise DataFormatError(f"{what} is {value!r}, not a finite number")
    return v


def score_tlx(
    data: dict[str, Any], where: str
) -> tuple[dict[str, float], dict[str, float] | None, float, float, dict[str, float] | None]:
    """Recompute NASA-TLX scores from a ``tlx.json`` dict (Hart & Staveland 1988).

    The answers are checked as the instrument defines them (ratings 0-100 in steps of 5, weights
    whole numbers 0-5 summing to 15: :func:`study.questionnaires.tlx.check_rating` and
    :func:`~study.questionnaires.tlx.check_weights`; the messages name the file and the subscale)
    and scored by :func:`study.questionnaires.tlx.tlx_equations`.

    Returns
    -------
    ratings, weights, raw, weighted, adjusted
        ``weights``/``adjusted`` are None and ``weighted`` NaN for a raw-TLX file.

    Raises
    ------
    DataFormatError
        Missing or non-numeric ratings, ratings outside 0-100 or between two ticks, weights that are
        not whole numbers 0-5 or do not sum to 15.
    """
    if not isinstance(data, dict) or not isinstance(data.get("ratings"), dict):
        raise DataFormatError(f"{where}: no 'ratings' object with the six subscales {', '.join(TLX_SUBSCALES)}")
    missing = [s for s in TLX_SUBSCALES if s not in data["ratings"]]
    if missing:
        raise DataFormatError(f"{where}: ratings lack {', '.join(missing)}")
    ratings = {s: _number(data["ratings"][s], f"{where}: ratings.{s}") for s in TLX_SUBSCALES}
    bad = [s for s, r in ratings.items() if not 0 <= r <= 100]
    if bad:
        raise DataFormatError(f"{where}: ratings {', '.join(f'{s}={ratings[s]}' for s in bad)} outside 0-100")
    weights = None
    w = data.get("weights")  # optional: a raw-TLX file has none (or null)
    if isinstance(w, dict) and w:
        weights = {s: _number(w.get(s), f"{where}: weights.{s}") for s in TLX_SUBSCALES}
    try:  # the instrument's own checks: ratings on the 21 ticks, weights 0-5 summing to 15
        for s in TLX_SUBSCALES:
            check_rating(s, data["ratings"][s])  # as stored, so the message shows the file's value
        if weights is not None:
            check_weights({s: w[s] for s in TLX_SUBSCALES})
    except QuestionnaireError as exc:
        raise DataFormatError(f"{where}: {exc}") from None
    raw, _, adjusted = tlx_equations(ratings, weights)
    # The weighted score as the report has always summed it: over the adjusted scores.  It can
    # differ from tlx_equations' sum(w r) / 15 in the last bit, and the rank tests see such a bit as
    # a broken tie, so switching would change reported numbers (left to a deliberate decision).
    weighted = math.nan if adjusted is None else sum(adjusted.values())
    return ratings, weights, raw, weighted, adjusted


def _without_path(message: object, path: Path) -> str:
    """A reader's message without the file name it starts with (the report names the file)."""
    text = str(message)
    prefix = str(path)
    if text.startswith(prefix):
        text = text[len(prefix) :].lstrip(":")
        text = re.sub(r"^(\d+):\s*", r"line \1: ", text).strip()
    return text


def _participant_dirs(root: Path) -> list[Path]:
    return sorted((p for p in root.iterdir() if p.is_dir() and p.name.startswith("sub-")), key=lambda p: p.name)


def load_study(root: str | Path, *, workers: Workers | None = None) -> StudyData:
    """Read every participant, demonstration, TLX, calibration, learned trajectory and reproduction run.

    Parameters
    ----------
    root : path-like
        The data root, or the folder ``study demo --out`` wrote (its ``participants/`` is used).
    workers : Workers, optional
        Worker processes that read :data:`LOAD_CHUNK` participants each once one has started
        (the chunks before that are read here); the data are the same either way.

    Returns
    -------
    StudyData
        With ``skipped`` listing each file or participant left out and why.
    """
    root = find_data_root(root)
    data = StudyData(root=root)
    # Only participants with a valid registry row and consent "yes" are analysed: a missing or
    # unreadable participants.tsv refuses the report (DataFormatError), a bad row skips that one
    # participant, and a sub-* folder without a valid row is skipped, never "analysed anyway".
    registry = read_registry(root)
    for prob in registry.problems:
        data.skip(f"participants.tsv:{prob.line}", f"{prob.reason}; that participant is not analysed")
    for p in registry.participants:
        if p.synthetic:
            data.mark_synthetic("participants.tsv marks participants as synthetic")
    dirs = {d.name: d for d in _participant_dirs(root)}
    for p in registry.participants:
        if p.participant_id not in dirs:
            data.skip(f"{p.participant_id}/", "listed in participants.tsv but has no data folder")
    modalities: set[str] = set()
    # a condition's folder name, once one participant's folder shows it (run files, no demos), marks
    # it in every participant: a sub-02/M3/ with only its tlx.json is still M3, not a modality
    condition_names = {sub.name for folder in dirs.values() for sub in folder.iterdir() if _is_condition_folder(sub)}
    people: list[tuple[str, Path, Participant | None, str]] = []
    for pid, folder in dirs.items():
        part = registry.get(pid)
        refusal = ""
        if part is None:
            prob = registry.problem_for(pid)
            refusal = (
                f"its row in participants.tsv (line {prob.line}) cannot be used ({prob.reason}): not analysed"
                if prob is not None
                else "not listed in participants.tsv: only enrolled participants with consent yes are analysed; "
                "not analysed"
            )
        elif not part.consent:
            refusal = "participants.tsv says consent is 'no': the data are not analysed"
        people.append((pid, folder, None if refusal else part, refusal))
    runner = Workers(1) if workers is None else workers
    chunks = [
        runner.submit_short(_read_participants, root, people[i : i + LOAD_CHUNK], condition_names)
        for i in range(0, len(people), LOAD_CHUNK)
    ]
    for job in chunks:  # in order: the lists and tables are as one pass over the participants makes them
        chunk, found = job.result()
        _merge(data, chunk)
        modalities |= found
    data.modalities = tuple(sorted(modalities))
    # participants without a usable demo in one of the compared modalities
    pair = data.comparison
    if pair is None:
        data.notes.append(
            f"modalities found: {', '.join(data.modalities) or 'none'}; "
            "two are needed for the comparison, so no tests were run"
        )
    else:
        have = {(d.participant_id, d.modality) for d in data.demos}
        for pid in data.participants:
            lacking = [m for m in pair if (pid, m) not in have]
            if lacking and len(lacking) < 2:
                data.skip(
                    f"{pid}/",
                    f"no usable demonstration in {', '.join(lacking)}: left out of the paired (signed-rank) "
                    "tests of the demonstration metrics, kept in the rank-sum tests and the mixed model",
                )
            elif lacking:
                data.skip(f"{pid}/", "no usable demonstration in any modality")
    return data


def _read_participants(
    root: Path, people: list[tuple[str, Path, Participant | None, str]], condition_names: set[str]
) -> tuple[StudyData, set[str]]:
    """Read some participants' folders (:func:`load_study`'s pass over them) into a :class:`StudyData` of
    their own; also returns the modality folders found.  ``people``: id, folder, registry row (None:
    not analysed) and why not."""
    data = StudyData(root=root)
    modalities: set[str] = set()
    for pid, folder, part, refusal in people:
        if part is None:
            data.skip(folder, refusal)
            continue
        data.participants[pid] = part
        for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
            if sub.name == "reproduction":
                _load_runs(data, pid, sub)
                continue
            if sub.name in condition_names and not demo_files(sub):
                _load_condition(data, pid, sub)
                continue
            if not demo_files(sub) and not (sub / "tlx.json").exists() and not (sub / "gmr.tsv").exists():
                data.notes.append(f"{data.rel(sub)}/: no demos, tlx.json or gmr.tsv; not a modality folder, ignored")
                continue
            modalities.add(sub.name)
            _load_modality(data, pid, sub)
        cal = folder / "calibration.json"
        if cal.exists():
            _load_calibration(data, pid, cal)
    return data, modalities


def _merge(data: StudyData, part: StudyData) -> None:
    """Append what :func:`_read_participants` read of the next participants to ``data``."""
    data.participants.update(part.participants)
    data.demos.extend(part.demos)
    data.tlx.update(part.tlx)
    data.calibration.update(part.calibration)
    data.gmr_paths.update(part.gmr_paths)
    data.runs.extend(part.runs)
    data.adapted_runs.extend(part.adapted_runs)
    data.condition_tlx.update(part.condition_tlx)
    data.skipped.extend(part.skipped)
    data.notes.extend(part.notes)
    for reason in part.synthetic_reasons:
        data.mark_synthetic(reason)


def _load_modality(data: StudyData, pid: str, folder: Path) -> None:
    modality = folder.name
    demos, others = recording_files(folder, "demo")
    for path, reason in others:
        data.skip(path, reason)
    if not demos:
        data.skip(folder, "no demo-<k>.tsv files")
    for k, path in demos:
        _load_demo(data, pid, modality, k, path)
    tlx = folder / "tlx.json"
    if tlx.exists() or tlx.is_symlink():
        _load_tlx(data, pid, modality, tlx)
    else:
        data.skip(tlx, "tlx.json missing: no NASA-TLX for this participant and modality")
    gmr = folder / "gmr.tsv"
    if gmr.exists():
        data.gmr_paths[(pid, modality)] = gmr


def _sidecar_note(data: StudyData, path: Path, problems: tuple[str, ...], what: str) -> None:
    """Note that a sidecar is missing or unusable, and why (the reader's message without the path)."""
    why = (
        "; ".join(_without_path(_without_path(p, path.with_suffix(".json")), path) for p in problems)
        or "sidecar missing"
    )
    data.notes.append(f"{data.rel(path)}: sidecar missing or unreadable ({why}); {what}")


def _load_demo(data: StudyData, pid: str, modality: str, k: int, path: Path) -> None:
    try:
        table = read_demo(path)
    except DataFormatError as exc:
        data.skip(path, _without_path(exc, path))
        return
    side: DemoSidecar | None = table.sidecar
    if side is not None and side.synthetic:
        data.mark_synthetic("demonstration sidecars say synthetic")
    problem = recording_problem(table, "demonstration")  # the same checks as the XDF export
    if problem is not None:
        data.skip(path, problem)
        return
    if side is None:  # recording_problem refuses a demo without a readable sidecar; never reached
        return
    try:
        m = demo_metrics(table.t_s, table.points_mm, table.valid)
    except ValueError as exc:
        data.skip(path, f"no metrics: {exc}")
        return
    if side.frame == "tracker":
        data.notes.append(
            f"{data.rel(path)}: positions in the tracker frame; L_tra, "
            "T_tot and V_avg do not depend on the frame (rigid motion)"
        )
    data.demos.append(
        DemoRecord(
            participant_id=pid,
            modality=modality,
            demo=k,
            metrics=m,
            path=path,
            rate_hz=float(side.rate_hz) if side.rate_hz is not None else math.nan,
            source_device=side.source_device if side.source_device is not None else "unknown",
            synthetic=bool(side.synthetic),
        )
    )


def _stored_score(record: dict[str, Any], key: str) -> float | None:
    """A score stored in ``tlx.json`` (``raw``, ``weighted``), None if absent or not a number."""
    value = record[key] if key in record else None
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _load_tlx(
    data: StudyData, pid: str, modality: str, path: Path, into: dict[tuple[str, str], TlxRecord] | None = None
) -> None:
    """Score ``tlx.json`` into ``into`` (default ``data.tlx``), or skip it with the reason."""
    try:
        record = read_json(path)
        ratings, weights, raw, weighted, adjusted = score_tlx(record, data.rel(path))
    except DataFormatError as exc:
        data.skip(path, _without_path(_without_path(exc, path), Path(data.rel(path))))
        return
    synthetic = bool(record["synthetic"]) if "synthetic" in record else False
    if synthetic:
        data.mark_synthetic("tlx.json files say synthetic")
    for key, ours in (("raw", raw), ("weighted", weighted)):
        stored = _stored_score(record, key)
        if stored is not None and math.isfinite(ours) and abs(stored - ours) > _SCORE_TOL:
            data.notes.append(
                f"{data.rel(path)}: stored {key} score {record[key]} differs from the one "
                f"recomputed from the answers ({ours:.3f}); the recomputed score is used"
            )
    target = data.tlx if into is None else into
    target[(pid, modality)] = TlxRecord(pid, modality, ratings, weights, raw, weighted, adjusted, synthetic)


def _load_calibration(data: StudyData, pid: str, path: Path) -> None:
    try:
        cal = load_calibration(path)
    except DataFormatError as exc:
        data.skip(path, _without_path(exc, path))
        return
    data.calibration[pid] = cal
    if cal.synthetic:
        data.mark_synthetic("calibration.json marks simulated calibrations")


def _run_modality(side: RunSidecar | None) -> str | None:
    """The modality a run reproduces: the sidecar's ``modality``, else the folder of its ``source``.

    ``study.sim.scene_reproduce`` writes both; a run written without ``modality`` still names its
    learned trajectory (``sub-01/M2/gmr.tsv`` -> ``M2``).
    """
    if side is None:
        return None
    if side.recording.modality is not None:
        return side.recording.modality
    if side.source:
        parent = Path(side.source).parent.name
        return parent if parent and not parent.startswith("sub-") else None
    return None


def _run_facts(data: StudyData, path: Path, side: RunSidecar | None) -> tuple[str, str]:
    """The run's controller form and execution model from its sidecar, ``""`` where it has none.

    A malformed value leaves that fact empty with a note naming the file and the key; the run itself
    stays in the analysis (its errors do not depend on the sidecar's words).
    """
    if side is None:
        return "", ""
    facts = []
    for read, what in ((side.controller_form, "controller form"), (side.execution_description, "execution model")):
        try:
            facts.append(read() or "")
        except DataFormatError as exc:
            data.notes.append(
                f"{data.rel(path)}: {_without_path(exc, sidecar_path(path))}; the run's {what} is unknown"
            )
            facts.append("")
    return facts[0], facts[1]


def _run_errors(
    data: StudyData, run: RunTable, xd: np.ndarray, ok: np.ndarray
) -> tuple[np.ndarray, str, np.ndarray | None, str]:
    """e_tra and e_rcm of a run's samples ``ok`` and where each came from.

    The run's own columns (computed at full precision by the controller) are used when present and
    checked against eq. (17) on the stored 6-decimal values (a note when they differ); without them
    eq. (17) is evaluated here.
    """
    table, side, path = run.table, run.sidecar, run.path
    x = table.points_mm
    e_tra_eq = tracking_error(xd[ok], x[ok])
    e_tra, e_tra_source = e_tra_eq, "recomputed (eq. 17)"
    if table.has("e_tra_mm") and np.isfinite(table.column("e_tra_mm")[ok]).all():
        e_tra, e_tra_source = table.column("e_tra_mm")[ok], "file column e_tra_mm"
        worst = float(np.max(np.abs(e_tra - e_tra_eq)))
        if worst > _ERROR_CHECK_MM:
            data.notes.append(f"{data.rel(path)}: column e_tra_mm differs from ||X_d - X_r|| by up to {worst:.4f} mm")
    rcm = np.asarray(side.rcm_mm, dtype=float) if side is not None else None
    e_rcm_eq = None
    axis_all = run.columns_mm(("ax", "ay", "az"))
    if rcm is not None and axis_all is not None:
        axis = axis_all[ok]
        good = np.all(np.isfinite(axis), axis=1) & (np.linalg.norm(np.nan_to_num(axis), axis=1) > 1e-12)
        if good.all():
            e_rcm_eq = rcm_error(rcm, x[ok], axis)
    e_rcm, e_rcm_source = None, "none (no RCM point and shaft axis, no e_rcm_mm column)"
    if table.has("e_rcm_mm") and np.isfinite(table.column("e_rcm_mm")[ok]).all():
        e_rcm, e_rcm_source = table.column("e_rcm_mm")[ok], "file column e_rcm_mm"
        if e_rcm_eq is not None:
            worst = float(np.max(np.abs(e_rcm - e_rcm_eq)))
            e_rcm_source += f" (eq. (17) on the stored values agrees within {worst:.1e} mm)"
            if worst > _ERROR_CHECK_MM:
                data.notes.append(f"{data.rel(path)}: column e_rcm_mm differs from eq. (17) by up to {worst:.4f} mm")
    elif e_rcm_eq is not None:
        e_rcm, e_rcm_source = e_rcm_eq, "recomputed (eq. 17)"
    return e_tra, e_tra_source, e_rcm, e_rcm_source


def _load_runs(data: StudyData, pid: str, folder: Path) -> None:
    runs, others = recording_files(folder, "run")
    for path, reason in others:
        data.skip(path, reason)
    for k, path in runs:
        try:
            run = read_run_table(path)
        except DataFormatError as exc:
            data.skip(path, _without_path(exc, path))
            continue
        table, side = run.table, run.sidecar
        problem = recording_problem(table, "reproduction run")  # cut, unchecked or impossible values
        if problem is not None:
            data.skip(path, problem)
            continue
        if side is None:  # the recording keys are sound, a run key is not
            _sidecar_note(data, path, run.problems, "no RCM point, source or target for this run")
        if side is not None and (side.recording.synthetic or side.target == "simulation"):
            data.mark_synthetic("reproduction runs are simulated")
        needed = ("xd_mm", "yd_mm", "zd_mm")
        xd = run.columns_mm(needed)
        if xd is None:
            data.skip(path, f"no desired-trajectory columns {' '.join(needed)}: e_tra cannot be computed")
            continue
        x = table.points_mm
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(xd), axis=1)
        if ok.sum() == 0:
            data.skip(path, "no finite samples")
            continue
        e_tra, e_tra_source, e_rcm, e_rcm_source = _run_errors(data, run, xd, ok)
        rcm = np.asarray(side.rcm_mm, dtype=float) if side is not None else None
        t = table.t_s[ok]
        controller, execution_model = _run_facts(data, path, side)
        data.runs.append(
            RunRecord(
                participant_id=pid,
                run=k,
                source=side.source if side is not None and side.source else "unknown",
                modality=_run_modality(side),
                e_tra_source=e_tra_source,
                target=side.target if side is not None else "unknown",
                e_tra=error_summary(e_tra),
                e_rcm=error_summary(e_rcm) if e_rcm is not None else None,
                e_rcm_source=e_rcm_source,
                duration_s=float(t[-1] - t[0]) if len(t) > 1 else 0.0,
                path=path,
                rcm_mm=(float(rcm[0]), float(rcm[1]), float(rcm[2])) if rcm is not None else None,
                controller=controller,
                execution_model=execution_model,
            )
        )


def _is_condition_folder(folder: Path) -> bool:
    """A shared-control condition's folder: run files (``run-<k>.tsv``) and no demonstrations.

    Its name is the condition id of the protocol (``M3``); the runs' sidecars say it again
    (``shared_control.condition``).  A modality folder has demonstrations and never run files.
    """
    return folder.is_dir() and not demo_files(folder) and any(folder.glob("run-*.tsv"))


def _load_condition(data: StudyData, pid: str, folder: Path) -> None:
    """The adapted runs and NASA-TLX of one participant in a shared-control condition."""
    runs, others = recording_files(folder, "run")
    for path, reason in others:
        data.skip(path, reason)
    if not runs:
        data.skip(folder, "no run-<k>.tsv files: no shared-control run of this participant")
    for k, path in runs:
        _load_adapted_run(data, pid, folder.name, k, path)
    tlx = folder / "tlx.json"
    if tlx.exists() or tlx.is_symlink():
        _load_tlx(data, pid, folder.name, tlx, into=data.condition_tlx)
    else:
        data.skip(tlx, "tlx.json missing: no NASA-TLX for this participant in the shared-control condition")


def _load_adapted_run(data: StudyData, pid: str, folder_condition: str, k: int, path: Path) -> None:
    """Read one adapted run and compute its metrics; anything unusable is skipped with the reason."""
    try:
        run = read_run_table(path)
    except DataFormatError as exc:
        data.skip(path, _without_path(exc, path))
        return
    table, side = run.table, run.sidecar
    problem = recording_problem(table, "shared-control run")
    if problem is not None:
        data.skip(path, problem)
        return
    if side is None:
        why = "; ".join(_without_path(_without_path(p, sidecar_path(path)), path) for p in run.problems)
        data.skip(path, f"sidecar unusable ({why or 'missing'}): no RCM point or via-points, the run is not used")
        return
    where = data.rel(sidecar_path(path))
    # the raw sidecar: these keys are the shared-control format's, whichever typed record holds them
    extra = table.meta if table.meta is not None else {}
    try:
        log_obj = optional_object(extra, "shared_control", where, required=True)
        shared = SharedControlLog.from_json(log_obj, f"{where}: shared_control")
        learned_from = optional_str(extra, "learned_from", where)
    except DataFormatError as exc:
        data.skip(path, f"not a usable shared-control run: {_without_path(exc, Path(where))}")
        return
    condition = shared.condition
    if condition != folder_condition:
        data.notes.append(
            f"{data.rel(path)}: shared_control.condition is {condition!r} but the run lies in {folder_condition}/; "
            f"the sidecar's {condition!r} is used"
        )
    needed = ("xd_mm", "yd_mm", "zd_mm", *SHARED_COLUMNS)
    missing = [c for c in needed if not table.has(c)]
    if missing:
        data.skip(path, f"missing column(s) {' '.join(missing)}: the shared-control metrics cannot be computed")
        return
    if side.recording.synthetic or side.target == "simulation":
        data.mark_synthetic("reproduction runs are simulated")
    xd = run.columns_mm(("xd_mm", "yd_mm", "zd_mm"))
    learned = run.columns_mm(("learned_x_mm", "learned_y_mm", "learned_z_mm"))
    assert xd is not None and learned is not None  # the columns were checked above
    x = table.points_mm
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(xd), axis=1)
    if ok.sum() == 0:
        data.skip(path, "no finite samples")
        return
    e_tra, e_tra_source, e_rcm, e_rcm_source = _run_errors(data, run, xd, ok)
    t = table.t_s[ok]
    accepted = [v for v in shared.via_points if v.accepted]
    nan = math.nan
    try:
        window = via_point_windows(
            t,
            table.column("phase_s")[ok],
            np.array([v.t_s for v in accepted]),
            np.array([v.added_at_s for v in accepted]),
            np.array([nan if v.undone_at_s is None else v.undone_at_s for v in accepted]),
            shared.correlation_time_s,
        )
        spans = hold_intervals([(h.at_s, h.action) for h in shared.holds], float(t[-1]))
        metrics = shared_run_metrics(
            t,
            x[ok],
            learned[ok],
            table.column("learned_mahalanobis")[ok],
            e_tra,
            e_rcm,
            window,
            held_time(spans, float(t[0]), float(t[-1])),
        )
    except ValueError as exc:
        data.skip(path, f"no shared-control metrics: {exc}")
        return
    for key, stated, counted in (
        ("n_accepted", shared.n_accepted, sum(v.accepted for v in shared.via_points)),
        ("n_refused", shared.n_refused, sum(not v.accepted for v in shared.via_points)),
    ):
        if stated is not None and stated != counted:
            data.notes.append(
                f"{data.rel(path)}: shared_control.{key} is {stated} but via_points lists {counted}; the list is used"
            )
    controller, _ = _run_facts(data, path, side)
    data.adapted_runs.append(
        AdaptedRunRecord(
            participant_id=pid,
            condition=condition,
            run=k,
            path=path,
            learned_from=learned_from,
            source=shared.gmr or side.source or "unknown",
            target=side.target,
            log=shared,
            metrics=metrics,
            e_tra_source=e_tra_source,
            e_rcm_source=e_rcm_source,
            rcm_mm=(float(side.rcm_mm[0]), float(side.rcm_mm[1]), float(side.rcm_mm[2])),
            controller=controller,
            synthetic=bool(side.recording.synthetic),
        )
    )
