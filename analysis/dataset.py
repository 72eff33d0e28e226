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

from analysis.metrics import DemoMetrics, ErrorSummary, demo_metrics, error_summary, rcm_error, tracking_error
from study.data import read_demo, read_json, read_participants
from study.data.layout import Participant
from study.errors import DataFormatError, StudyError

__all__ = ["TLX_SUBSCALES", "DemoRecord", "RunRecord", "Skipped", "StudyData", "TlxRecord", "find_data_root", "load_study", "score_tlx"]

log = logging.getLogger(__name__)

TLX_SUBSCALES = ("MD", "PD", "TD", "PE", "EF", "FR")
_DEMO_RE = re.compile(r"demo-(\d+)\.tsv")
_RUN_RE = re.compile(r"run-(\d+)\.tsv")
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
    """One reproduction run with e_tra and e_rcm summaries (eq. (17))."""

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


@dataclass
class StudyData:
    """Everything usable in a data root, and what was skipped."""

    root: Path
    participants: dict[str, Participant | None] = field(default_factory=dict)
    modalities: tuple[str, ...] = ()
    demos: list[DemoRecord] = field(default_factory=list)
    tlx: dict[tuple[str, str], TlxRecord] = field(default_factory=dict)
    calibration: dict[str, dict[str, Any]] = field(default_factory=dict)
    gmr_paths: dict[tuple[str, str], Path] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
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
        raise StudyError(f"{path}: no such folder; give the data root (the folder with participants.tsv and sub-* folders)")

    def looks_like_root(p: Path) -> bool:
        return (p / "participants.tsv").exists() or any(c.is_dir() and c.name.startswith("sub-") for c in p.iterdir())

    if looks_like_root(path):
        return path
    if (path / "participants").is_dir() and looks_like_root(path / "participants"):
        return path / "participants"
    raise StudyError(f"{path}: no participants.tsv and no sub-* folders here or in {path / 'participants'}; is this a study data root?")


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataFormatError(f"{what} is {value!r}, not a number")
    v = float(value)
    if not math.isfinite(v):
        raise DataFormatError(f"{what} is {value!r}, not a finite number")
    return v


def score_tlx(data: dict[str, Any], where: str) -> tuple[dict[str, float], dict[str, float] | None, float, float, dict[str, float] | None]:
    """Recompute NASA-TLX scores from a ``tlx.json`` dict (Hart & Staveland 1988).

    Returns
    -------
    ratings, weights, raw, weighted, adjusted
        ``weights``/``adjusted`` are None and ``weighted`` NaN for a raw-TLX file.

    Raises
    ------
    DataFormatError
        Missing or non-numeric ratings, ratings outside 0-100, weights that do not sum to 15.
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
    raw = sum(ratings.values()) / 6.0
    weights = adjusted = None
    weighted = math.nan
    w = data.get("weights")
    if isinstance(w, dict) and w:
        weights = {s: _number(w.get(s), f"{where}: weights.{s}") for s in TLX_SUBSCALES}
        if abs(sum(weights.values()) - 15.0) > 1e-9:
            raise DataFormatError(f"{where}: weights sum to {sum(weights.values())}, not 15 (one per pairwise comparison)")
        adjusted = {s: weights[s] * ratings[s] / 15.0 for s in TLX_SUBSCALES}
        weighted = sum(adjusted.values())
    return ratings, weights, raw, weighted, adjusted


def _without_path(message: object, path: Path) -> str:
    """A reader's message without the file name it starts with (the report names the file)."""
    text = str(message)
    prefix = str(path)
    if text.startswith(prefix):
        text = text[len(prefix):].lstrip(":")
        text = re.sub(r"^(\d+):\s*", r"line \1: ", text).strip()
    return text


def _participant_dirs(root: Path) -> list[Path]:
    return sorted((p for p in root.iterdir() if p.is_dir() and p.name.startswith("sub-")), key=lambda p: p.name)


def load_study(root: str | Path) -> StudyData:
    """Read every participant, demonstration, TLX, calibration, learned trajectory and reproduction run.

    Parameters
    ----------
    root : path-like
        The data root, or the folder ``study demo --out`` wrote (its ``participants/`` is used).

    Returns
    -------
    StudyData
        With ``skipped`` listing each file or participant left out and why.
    """
    root = find_data_root(root)
    data = StudyData(root=root)
    try:
        registry = {p.participant_id: p for p in read_participants(root)}
    except DataFormatError as exc:
        registry = {}
        data.notes.append(f"participants.tsv could not be read ({exc}); participants taken from the sub-* folders")
    if not (root / "participants.tsv").exists():
        data.notes.append("participants.tsv is missing; participants taken from the sub-* folders")
    for p in registry.values():
        if p.synthetic:
            data.mark_synthetic("participants.tsv marks participants as synthetic")
    dirs = {d.name: d for d in _participant_dirs(root)}
    for pid in registry:
        if pid not in dirs:
            data.skip(f"{pid}/", "listed in participants.tsv but has no data folder")
    modalities: set[str] = set()
    for pid, folder in dirs.items():
        part = registry.get(pid)
        if registry and part is None:
            data.notes.append(f"{pid}: data folder present but not listed in participants.tsv; analysed anyway")
        if part is not None and not part.consent:
            data.skip(folder, "participants.tsv says consent is 'no': the data are not analysed")
            continue
        data.participants[pid] = part
        for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
            if sub.name == "reproduction":
                _load_runs(data, pid, sub)
                continue
            if not any(sub.glob("demo-*.tsv")) and not (sub / "tlx.json").exists() and not (sub / "gmr.tsv").exists():
                data.notes.append(f"{data.rel(sub)}/: no demos, tlx.json or gmr.tsv; not a modality folder, ignored")
                continue
            modalities.add(sub.name)
            _load_modality(data, pid, sub)
        cal = folder / "calibration.json"
        if cal.exists():
            _load_calibration(data, pid, cal)
    data.modalities = tuple(sorted(modalities))
    # participants without a usable demo in one of the compared modalities
    pair = data.comparison
    if pair is None:
        data.notes.append(f"modalities found: {', '.join(data.modalities) or 'none'}; two are needed for the comparison, so no tests were run")
    else:
        have = {(d.participant_id, d.modality) for d in data.demos}
        for pid in data.participants:
            lacking = [m for m in pair if (pid, m) not in have]
            if lacking and len(lacking) < 2:
                data.skip(f"{pid}/", f"no usable demonstration in {', '.join(lacking)}: left out of the paired (signed-rank) tests of the demonstration metrics, kept in the rank-sum tests and the mixed model")
            elif lacking:
                data.skip(f"{pid}/", "no usable demonstration in any modality")
    return data


def _load_modality(data: StudyData, pid: str, folder: Path) -> None:
    modality = folder.name
    demos = sorted(((int(m.group(1)), p) for p in folder.glob("demo-*.tsv") if (m := _DEMO_RE.fullmatch(p.name))), key=lambda kp: kp[0])
    if not demos:
        data.skip(folder, "no demo-<k>.tsv files")
    for k, path in demos:
        _load_demo(data, pid, modality, k, path)
    tlx = folder / "tlx.json"
    if tlx.exists():
        _load_tlx(data, pid, modality, tlx)
    else:
        data.skip(tlx, "tlx.json missing: no NASA-TLX for this participant and modality")
    gmr = folder / "gmr.tsv"
    if gmr.exists():
        data.gmr_paths[(pid, modality)] = gmr


def _load_demo(data: StudyData, pid: str, modality: str, k: int, path: Path) -> None:
    try:
        table = read_demo(path)
    except DataFormatError as exc:
        data.skip(path, _without_path(exc, path))
        return
    meta = table.meta or {}
    if table.meta is None:
        data.notes.append(f"{data.rel(path)}: sidecar missing or unreadable; the demo is analysed without it")
    if meta.get("synthetic"):
        data.mark_synthetic("demonstration sidecars say synthetic")
    if table.fault:
        data.skip(path, f"{_without_path(table.fault, path)}; an incomplete demonstration is not compared with complete ones")
        return
    if meta.get("discarded"):
        data.skip(path, f"discarded by the operator ({meta.get('stop_reason', 'no reason given')})")
        return
    if table.meta is not None and not table.clean_stop:
        data.skip(path, f"recording was cut (sidecar clean_stop false, stop_reason {meta.get('stop_reason', 'none')!r}); rows kept on disk, not analysed as a complete demonstration")
        return
    if len(table.data) == 0:
        data.skip(path, "empty demonstration (header only, no samples)")
        return
    try:
        m = demo_metrics(table.t_s, table.points_mm, table.valid)
    except ValueError as exc:
        data.skip(path, f"no metrics: {exc}")
        return
    if meta.get("frame") == "tracker":
        data.notes.append(f"{data.rel(path)}: positions in the tracker frame; L_tra, T_tot and V_avg do not depend on the frame (rigid motion)")
    data.demos.append(
        DemoRecord(
            participant_id=pid,
            modality=modality,
            demo=k,
            metrics=m,
            path=path,
            rate_hz=float(meta.get("rate_hz", math.nan) or math.nan),
            source_device=str(meta.get("source_device", "unknown")),
            synthetic=bool(meta.get("synthetic", False)),
        )
    )


def _load_tlx(data: StudyData, pid: str, modality: str, path: Path) -> None:
    try:
        raw_json = read_json(path)
        ratings, weights, raw, weighted, adjusted = score_tlx(raw_json, data.rel(path))
    except DataFormatError as exc:
        data.skip(path, _without_path(_without_path(exc, path), Path(data.rel(path))))
        return
    if raw_json.get("synthetic"):
        data.mark_synthetic("tlx.json files say synthetic")
    for key, ours in (("raw", raw), ("weighted", weighted)):
        stored = raw_json.get(key)
        if isinstance(stored, (int, float)) and math.isfinite(ours) and abs(float(stored) - ours) > _SCORE_TOL:
            data.notes.append(f"{data.rel(path)}: stored {key} score {stored} differs from the one recomputed from the answers ({ours:.3f}); the recomputed score is used")
    data.tlx[(pid, modality)] = TlxRecord(pid, modality, ratings, weights, raw, weighted, adjusted, bool(raw_json.get("synthetic", False)))


def _load_calibration(data: StudyData, pid: str, path: Path) -> None:
    from study.calibration.store import load_calibration

    try:
        cal = load_calibration(path)
    except DataFormatError as exc:
        data.skip(path, _without_path(exc, path))
        return
    data.calibration[pid] = cal.sections
    if any(isinstance(s, dict) and s.get("synthetic") for s in cal.sections.values()):
        data.mark_synthetic("calibration.json marks simulated calibrations")


def _find_rcm(meta: dict[str, Any]) -> np.ndarray | None:
    for key in ("rcm_mm", "rcm_point_mm", "p_rcm_mm", "rcm"):
        v = meta.get(key)
        if isinstance(v, dict):
            v = v.get("point_mm", v.get("rcm_mm"))
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue
        if arr.shape == (3,) and np.all(np.isfinite(arr)):
            return arr
    return None


def _run_source(meta: dict[str, Any]) -> str:
    for key in ("gmr", "gmr_tsv", "trajectory", "learned_trajectory", "source", "learned_from"):
        v = meta.get(key)
        if isinstance(v, str) and v:
            return v
    return "unknown"


def _load_runs(data: StudyData, pid: str, folder: Path) -> None:
    runs = sorted(((int(m.group(1)), p) for p in folder.glob("run-*.tsv") if (m := _RUN_RE.fullmatch(p.name))), key=lambda kp: kp[0])
    for k, path in runs:
        try:
            table = read_demo(path)
        except DataFormatError as exc:
            data.skip(path, _without_path(exc, path))
            continue
        meta = table.meta or {}
        if table.fault:
            data.notes.append(f"{data.rel(path)}: {_without_path(table.fault, path)}; the rows before it are summarised")
        if len(table.data) == 0:
            data.skip(path, "empty reproduction run (no samples)")
            continue
        if meta.get("synthetic") or meta.get("target") == "simulation":
            data.mark_synthetic("reproduction runs are simulated")
        needed = ("xd_mm", "yd_mm", "zd_mm")
        if not all(table.has(c) for c in needed):
            data.skip(path, f"no desired-trajectory columns {' '.join(needed)}: e_tra cannot be computed")
            continue
        x = table.points_mm
        xd = table.data[:, [table.columns.index(c) for c in needed]]
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(xd), axis=1)
        if ok.sum() == 0:
            data.skip(path, "no finite samples")
            continue
        # e_tra and e_rcm: the run's own columns (computed at full precision by the controller) are
        # used when present and checked against eq. (17) on the stored 6-decimal values; without
        # them eq. (17) is evaluated here.
        e_tra_eq = tracking_error(xd[ok], x[ok])
        e_tra, e_tra_source = e_tra_eq, "recomputed (eq. 17)"
        if table.has("e_tra_mm") and np.isfinite(table.column("e_tra_mm")[ok]).all():
            e_tra, e_tra_source = table.column("e_tra_mm")[ok], "file column e_tra_mm"
            worst = float(np.max(np.abs(e_tra - e_tra_eq)))
            if worst > _ERROR_CHECK_MM:
                data.notes.append(f"{data.rel(path)}: column e_tra_mm differs from ||X_d - X_r|| by up to {worst:.4f} mm")
        rcm = _find_rcm(meta)
        e_rcm_eq = None
        if rcm is not None and all(table.has(c) for c in ("ax", "ay", "az")):
            axis = table.data[:, [table.columns.index(c) for c in ("ax", "ay", "az")]][ok]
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
        modality = meta.get("modality") if isinstance(meta.get("modality"), str) else None
        source = _run_source(meta)
        if modality is None and source != "unknown":  # "sub-01/M2/gmr.tsv" -> M2
            parent = Path(source).parent.name
            modality = parent if parent and not parent.startswith("sub-") else None
        t = table.t_s[ok]
        data.runs.append(
            RunRecord(
                participant_id=pid,
                run=k,
                source=source,
                modality=modality,
                e_tra_source=e_tra_source,
                target=str(meta.get("target", "unknown")),
                e_tra=error_summary(e_tra),
                e_rcm=error_summary(e_rcm) if e_rcm is not None else None,
                e_rcm_source=e_rcm_source,
                duration_s=float(t[-1] - t[0]) if len(t) > 1 else 0.0,
                path=path,
                rcm_mm=tuple(float(v) for v in rcm) if rcm is not None else None,
            )
        )
