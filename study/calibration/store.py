"""``calibration.json``: the calibration a participant's session used, with its errors.

One file per participant (``sub-<id>/calibration.json``, ``docs/data-format.md``).  Three sections,
each optional until that step has run: ``pivot`` (the probe tip), ``hand_eye`` (tracker to robot
base) and ``headset`` (tracker to HoloLens).  Capture and the live AR loop read the transforms through
:func:`load_calibration`; the report reads the errors.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study.data.jsonio import read_json, write_json_atomic
from study.errors import DataFormatError
from study.geometry import check_transform

__all__ = ["CALIBRATION_FORMAT_VERSION", "CalibrationSet", "load_calibration", "save_calibration_section"]

CALIBRATION_FORMAT_VERSION = 1
SECTIONS = ("pivot", "hand_eye", "headset")


@dataclass(frozen=True, eq=False)
class CalibrationSet:
    """The transforms of a calibration file (None where that step has not run).

    Attributes
    ----------
    tip_in_stylus_mm : (3,) or None
        The probe tip in its marker frame (pivot calibration, ^S_P T).
    tracker2base : (4, 4) or None
        ^B_N T (eye-to-hand calibration).
    tracker2headset : (4, 4) or None
        The tracker frame in the headset world frame {H} (point registration, eq. 5).
    sections : dict
        The whole file, errors and acceptance included.
    """

    tip_in_stylus_mm: np.ndarray | None
    tracker2base: np.ndarray | None
    tracker2headset: np.ndarray | None
    sections: dict[str, Any]


def load_calibration(path: str | Path) -> CalibrationSet:
    """Read ``calibration.json``; a malformed transform raises DataFormatError naming the key."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a JSON object with sections {', '.join(SECTIONS)}")

    def matrix(section: str, key: str) -> np.ndarray | None:
        if section not in data:
            return None
        try:
            return check_transform(np.array(data[section][key], dtype=float), name=f"{path}: {section}.{key}")
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{path}: {section}.{key}: expected a 4x4 rigid transform ({exc})") from None

    tip = None
    if "pivot" in data:
        try:
            tip = np.array(data["pivot"]["tip_in_stylus_mm"], dtype=float)
        except (KeyError, TypeError, ValueError):
            tip = None
        if tip is None or tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise DataFormatError(f"{path}: pivot.tip_in_stylus_mm: expected 3 numbers (mm)")
    return CalibrationSet(
        tip_in_stylus_mm=tip,
        tracker2base=matrix("hand_eye", "tracker2base"),
        tracker2headset=matrix("headset", "tracker2headset"),
        sections=data,
    )


def save_calibration_section(path: str | Path, section: str, content: dict[str, Any]) -> Path:
    """Write (or replace) one section of ``calibration.json`` atomically, keeping the others."""
    if section not in SECTIONS:
        raise ValueError(f"section must be one of {', '.join(SECTIONS)}, got {section!r}")
    path = Path(path)
    data: dict[str, Any] = read_json(path) if path.exists() else {}
    data["format_version"] = CALIBRATION_FORMAT_VERSION
    data[section] = content
    return write_json_atomic(path, data)
