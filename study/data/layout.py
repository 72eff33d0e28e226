"""Where things live in a study's data root (``docs/data-format.md``, format version 1).

::

    <root>/participants.tsv
    <root>/sub-<id>/calibration.json
    <root>/sub-<id>/session.jsonl
    <root>/sub-<id>/<modality>/demo-<k>.tsv   (+ demo-<k>.json sidecar)
    <root>/sub-<id>/<modality>/tlx.json
    <root>/sub-<id>/reproduction/...
"""

from __future__ import annotations

import csv
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from study.data.jsonio import fsync_dir
from study.errors import DataFormatError

__all__ = [
    "PARTICIPANT_COLUMNS",
    "Participant",
    "calibration_path",
    "check_participant_id",
    "demo_files",
    "demo_numbers",
    "demo_path",
    "modality_dir",
    "next_demo_number",
    "next_number",
    "numbered_files",
    "participant_dir",
    "participants_path",
    "read_participants",
    "reproduction_dir",
    "session_log_path",
    "tlx_path",
    "write_participants",
]

_ID_RE = re.compile(r"^sub-[A-Za-z0-9]+$")
PARTICIPANT_COLUMNS = (
    "participant_id",
    "age",
    "sex",
    "handedness",
    "consent",
    "modality_order",
    "synthetic",
    "enrolled_utc",
)
SEXES = ("f", "m", "x", "n/a")
HANDEDNESS = ("left", "right", "ambidextrous", "n/a")


@dataclass(frozen=True)
class Participant:
    """One row of ``participants.tsv``: pseudonymous id, demographics, consent and modality order.

    No names or other identifying data are stored anywhere in the data root.
    """

    participant_id: str  # "sub-01"
    age: int | None
    sex: str  # f | m | x | n/a
    handedness: str  # left | right | ambidextrous | n/a
    consent: bool
    modality_order: tuple[str, ...]  # e.g. ("M2", "M1")
    synthetic: bool = False
    enrolled_utc: str = ""

    def __post_init__(self) -> None:
        check_participant_id(self.participant_id)
        if self.age is not None and not 0 < self.age < 130:
            raise DataFormatError(f"{self.participant_id}: age {self.age} is not a plausible age in years")
        if self.sex not in SEXES:
            raise DataFormatError(f"{self.participant_id}: sex {self.sex!r} is not one of {', '.join(SEXES)}")
        if self.handedness not in HANDEDNESS:
            raise DataFormatError(
                f"{self.participant_id}: handedness {self.handedness!r} is not one of {', '.join(HANDEDNESS)}"
            )


def check_participant_id(participant_id: str) -> str:
    if not isinstance(participant_id, str) or not _ID_RE.match(participant_id):
        raise DataFormatError(
            f"participant id {participant_id!r} is not of the form sub-<letters and digits> (e.g. sub-01); "
            "ids are pseudonyms, never names"
        )
    return participant_id


def participant_dir(root: str | Path, participant_id: str) -> Path:
    return Path(root) / check_participant_id(participant_id)


def modality_dir(root: str | Path, participant_id: str, modality: str) -> Path:
    return participant_dir(root, participant_id) / modality


def demo_path(root: str | Path, participant_id: str, modality: str, k: int) -> Path:
    """``<root>/sub-<id>/<modality>/demo-<k>.tsv`` (k counts from 1)."""
    if k < 1:
        raise ValueError(f"demo number must be >= 1, got {k}")
    return modality_dir(root, participant_id, modality) / f"demo-{k}.tsv"


def numbered_files(folder: str | Path, stem: str) -> list[tuple[int, Path]]:
    """The ``<stem>-<k>.tsv`` files in ``folder``, as ``(k, path)`` sorted by k.

    The one place that knows how recordings are numbered: ``demo-<k>.tsv`` in a modality folder,
    ``run-<k>.tsv`` in ``reproduction/``.  Other names (``demo-1-old.tsv``, ``run-1-fri.json``) are
    not numbered recordings and are left out; a missing folder has none.

    Parameters
    ----------
    folder : path-like
    stem : str
        ``"demo"`` or ``"run"``.

    Returns
    -------
    list of (int, Path)
    """
    pattern = re.compile(rf"{re.escape(stem)}-(\d+)\.tsv")
    found = []
    for p in Path(folder).glob(f"{stem}-*.tsv"):
        m = pattern.fullmatch(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found, key=lambda kp: kp[0])


def next_number(numbers: Iterable[int]) -> int:
    """The number after the highest in ``numbers`` (1 if there is none): numbers are never reused."""
    return max(numbers, default=0) + 1


def demo_files(folder: str | Path) -> list[tuple[int, Path]]:
    """The ``demo-<k>.tsv`` files of a modality folder, as ``(k, path)`` sorted by k."""
    return numbered_files(folder, "demo")


def demo_numbers(root: str | Path, participant_id: str, modality: str) -> list[int]:
    """The demo numbers present for a participant and modality, sorted."""
    return [k for k, _ in demo_files(modality_dir(root, participant_id, modality))]


def next_demo_number(root: str | Path, participant_id: str, modality: str, used: Iterable[int] = ()) -> int:
    """The number of the next demonstration: after every one on disk and every one in ``used``.

    ``used`` holds numbers handed out this session whose file may not exist yet (a recording that
    failed before its first write); discarded and cut recordings stay on disk, so their numbers are
    never reused.
    """
    return next_number([*demo_numbers(root, participant_id, modality), *used])


def tlx_path(root: str | Path, participant_id: str, modality: str) -> Path:
    return modality_dir(root, participant_id, modality) / "tlx.json"


def calibration_path(root: str | Path, participant_id: str) -> Path:
    return participant_dir(root, participant_id) / "calibration.json"


def session_log_path(root: str | Path, participant_id: str) -> Path:
    return participant_dir(root, participant_id) / "session.jsonl"


def reproduction_dir(root: str | Path, participant_id: str) -> Path:
    return participant_dir(root, participant_id) / "reproduction"


def participants_path(root: str | Path) -> Path:
    return Path(root) / "participants.tsv"


def write_participants(root: str | Path, participants: list[Participant]) -> Path:
    """Write ``participants.tsv`` atomically (all rows; the registry is small)."""
    path = participants_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, delimiter="\t", lineterminator="\n")
        w.writerow(PARTICIPANT_COLUMNS)
        for p in participants:
            w.writerow(
                [
                    p.participant_id,
                    "n/a" if p.age is None else p.age,
                    p.sex,
                    p.handedness,
                    "yes" if p.consent else "no",
                    ",".join(p.modality_order),
                    "yes" if p.synthetic else "no",
                    p.enrolled_utc,
                ]
            )
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    fsync_dir(path.parent)
    return path


def read_participants(root: str | Path) -> list[Participant]:
    """Read ``participants.tsv``; a missing file is an empty registry, a malformed one a DataFormatError."""
    path = participants_path(root)
    if not path.exists():
        return []
    with open(path, encoding="utf-8", newline="") as f:
        rows = list(csv.reader(f, delimiter="\t"))
    if not rows or tuple(rows[0]) != PARTICIPANT_COLUMNS:
        got = rows[0] if rows else []
        raise DataFormatError(f"{path}:1: expected the header {' '.join(PARTICIPANT_COLUMNS)}, got {' '.join(got)!r}")
    out = []
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(PARTICIPANT_COLUMNS):
            raise DataFormatError(f"{path}:{i}: expected {len(PARTICIPANT_COLUMNS)} values, found {len(row)}")
        rec = dict(zip(PARTICIPANT_COLUMNS, row))
        try:
            age = None if rec["age"] in ("", "n/a") else int(rec["age"])
        except ValueError:
            raise DataFormatError(f"{path}:{i}: age {rec['age']!r} is not a whole number") from None
        for key in ("consent", "synthetic"):
            if rec[key] not in ("yes", "no"):
                raise DataFormatError(f"{path}:{i}: {key} must be yes or no, got {rec[key]!r}")
        try:
            out.append(
                Participant(
                    participant_id=rec["participant_id"],
                    age=age,
                    sex=rec["sex"],
                    handedness=rec["handedness"],
                    consent=rec["consent"] == "yes",
                    modality_order=tuple(m for m in rec["modality_order"].split(",") if m),
                    synthetic=rec["synthetic"] == "yes",
                    enrolled_utc=rec["enrolled_utc"],
                )
            )
        except DataFormatError as exc:
            raise DataFormatError(f"{path}:{i}: {exc}") from None
    return out
