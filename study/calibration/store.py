"""``calibration.json``: the calibration a participant's session used, with its errors.

One file per participant (``sub-<id>/calibration.json``, ``docs/data-format.md``).  Three sections,
each optional until that step has run: ``pivot`` (the probe tip), ``hand_eye`` (tracker to robot
base) and ``headset`` (tracker to HoloLens).  Capture and the live AR loop read the transforms through
:func:`load_calibration`; the report reads the errors from the typed sections
(:class:`PivotSection`, :class:`HandEyeSection`, :class:`HeadsetSection`).
:func:`save_calibration_section` writes a section after checking it as the reader reads it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.data.jsonio import read_json, to_jsonable, write_json_atomic
from study.data.records import (
    check_object,
    optional_bool,
    optional_int,
    optional_number,
    optional_object,
    optional_str,
    optional_vector,
    ordered_json,
    require,
    split_known,
)
from study.errors import DataFormatError
from study.geometry import check_transform

__all__ = [
    "CALIBRATION_FORMAT_VERSION",
    "CalibrationSet",
    "HandEyeSection",
    "HandEyeValidation",
    "HeadsetSection",
    "PivotSection",
    "load_calibration",
    "save_calibration_section",
]

CALIBRATION_FORMAT_VERSION = 1
SECTIONS = ("pivot", "hand_eye", "headset")


def _transform(obj: Mapping[str, Any], key: str, where: str, *, required: bool) -> np.ndarray | None:
    """A (4, 4) rigid transform stored as nested lists."""
    if required:
        require(obj, key, where)
    elif obj.get(key) is None:
        return None
    try:
        return check_transform(np.array(obj[key], dtype=float), name=f"{where}.{key}")
    except (TypeError, ValueError) as exc:
        raise DataFormatError(f"{where}.{key}: expected a 4x4 rigid transform ({exc})") from None


def _numbers(obj: Mapping[str, Any], key: str, where: str) -> tuple[float, ...] | None:
    value = obj.get(key)
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
    ):
        raise DataFormatError(f"{where}: key {key!r} is {value!r}, expected a list of numbers")
    return tuple(value)


@dataclass(frozen=True, eq=False)
class PivotSection:
    """The ``pivot`` section: the probe tip in its marker frame and the pivot fit's errors.

    Attributes
    ----------
    tip_in_stylus_mm : tuple of 3 float
        ^S_P t, the tip in the probe marker frame (mm).  Required.
    pivot_in_tracker_mm : tuple of 3 float or None
        The pivot point in {N} (mm).
    rms_mm, max_mm : float or None
        RMS and largest residual of the fit (mm).
    n_poses, n_inliers : int or None
    rotation_spread_deg : float or None
    accepted : bool or None
        Whether ``rms_mm`` met ``threshold_mm`` (the protocol's acceptance threshold, mm).
    threshold_mm : float or None
    synthetic : bool or None
    truth_error : dict or None
        Simulated runs: the error against the rig's ground truth.
    extra : dict
        Further keys, verbatim.
    key_order : tuple of str
        The section's keys in file order.
    """

    tip_in_stylus_mm: tuple[float, ...]
    pivot_in_tracker_mm: tuple[float, ...] | None = None
    rms_mm: float | None = None
    max_mm: float | None = None
    n_poses: int | None = None
    n_inliers: int | None = None
    rotation_spread_deg: float | None = None
    accepted: bool | None = None
    threshold_mm: float | None = None
    synthetic: bool | None = None
    truth_error: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, repr=False)
    key_order: tuple[str, ...] = field(default=(), repr=False)

    KEYS = (
        "tip_in_stylus_mm",
        "pivot_in_tracker_mm",
        "rms_mm",
        "max_mm",
        "n_poses",
        "n_inliers",
        "rotation_spread_deg",
        "accepted",
        "threshold_mm",
        "synthetic",
        "truth_error",
    )

    @classmethod
    def from_json(cls, data: Any, where: str) -> PivotSection:
        """Read the section; DataFormatError naming ``where`` and the key for a missing or bad value."""
        obj = check_object(data, where, "the pivot section")
        try:
            tip = optional_vector(obj, "tip_in_stylus_mm", where, 3, required=True)
        except DataFormatError:
            raise DataFormatError(f"{where}.tip_in_stylus_mm: expected 3 numbers (mm)") from None
        assert tip is not None
        if not np.all(np.isfinite(tip)):
            raise DataFormatError(f"{where}.tip_in_stylus_mm: expected 3 numbers (mm)")
        return cls(
            tip_in_stylus_mm=tip,
            pivot_in_tracker_mm=optional_vector(obj, "pivot_in_tracker_mm", where, 3),
            rms_mm=optional_number(obj, "rms_mm", where),
            max_mm=optional_number(obj, "max_mm", where),
            n_poses=optional_int(obj, "n_poses", where),
            n_inliers=optional_int(obj, "n_inliers", where),
            rotation_spread_deg=optional_number(obj, "rotation_spread_deg", where),
            accepted=optional_bool(obj, "accepted", where),
            threshold_mm=optional_number(obj, "threshold_mm", where),
            synthetic=optional_bool(obj, "synthetic", where),
            truth_error=optional_object(obj, "truth_error", where),
            extra=split_known(obj, cls.KEYS),
            key_order=tuple(obj),
        )

    def to_json(self) -> dict[str, Any]:
        """The section's JSON object (the same keys, values and order as the file read)."""
        values: dict[str, Any] = {key: getattr(self, key) for key in self.KEYS}
        values["tip_in_stylus_mm"] = list(self.tip_in_stylus_mm)
        if self.pivot_in_tracker_mm is not None:
            values["pivot_in_tracker_mm"] = list(self.pivot_in_tracker_mm)
        return ordered_json(values, ("tip_in_stylus_mm",), self.extra, self.key_order)


@dataclass(frozen=True, eq=False)
class HandEyeValidation:
    """``hand_eye.validation``: the errors on held-out poses (mm).

    Attributes
    ----------
    median_mm, sd_mm, max_mm : float or None
    n : int or None
        Held-out poses.
    errors_mm : tuple of float or None
        Each pose's error (mm).
    extra : dict
    key_order : tuple of str
    """

    median_mm: float | None = None
    sd_mm: float | None = None
    max_mm: float | None = None
    n: int | None = None
    errors_mm: tuple[float, ...] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, repr=False)
    key_order: tuple[str, ...] = field(default=(), repr=False)

    KEYS = ("median_mm", "sd_mm", "max_mm", "n", "errors_mm")

    @classmethod
    def from_json(cls, data: Any, where: str) -> HandEyeValidation:
        obj = check_object(data, where, "the hand-eye validation")
        return cls(
            median_mm=optional_number(obj, "median_mm", where),
            sd_mm=optional_number(obj, "sd_mm", where),
            max_mm=optional_number(obj, "max_mm", where),
            n=optional_int(obj, "n", where),
            errors_mm=_numbers(obj, "errors_mm", where),
            extra=split_known(obj, cls.KEYS),
            key_order=tuple(obj),
        )

    def to_json(self) -> dict[str, Any]:
        values: dict[str, Any] = {key: getattr(self, key) for key in self.KEYS}
        if self.errors_mm is not None:
            values["errors_mm"] = list(self.errors_mm)
        return ordered_json(values, (), self.extra, self.key_order)


@dataclass(frozen=True, eq=False)
class HandEyeSection:
    """The ``hand_eye`` section: ^B_N T (eye-to-hand) and its errors.

    Attributes
    ----------
    tracker2base : ndarray, shape (4, 4)
        Required.
    ref2tcp : ndarray, shape (4, 4) or None
    method : str or None
    residual_rms_mm, residual_max_mm : float or None
    validation : HandEyeValidation or None
        None when no held-out poses were recorded (null in the file).
    n_poses, n_inliers : int or None
    accepted : bool or None
    threshold_mm : float or None
    synthetic : bool or None
    truth_error : dict or None
    extra : dict
    key_order : tuple of str
    """

    tracker2base: np.ndarray
    ref2tcp: np.ndarray | None = None
    method: str | None = None
    residual_rms_mm: float | None = None
    residual_max_mm: float | None = None
    validation: HandEyeValidation | None = None
    n_poses: int | None = None
    n_inliers: int | None = None
    accepted: bool | None = None
    threshold_mm: float | None = None
    synthetic: bool | None = None
    truth_error: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, repr=False)
    key_order: tuple[str, ...] = field(default=(), repr=False)

    KEYS = (
        "tracker2base",
        "ref2tcp",
        "method",
        "residual_rms_mm",
        "residual_max_mm",
        "validation",
        "n_poses",
        "n_inliers",
        "accepted",
        "threshold_mm",
        "synthetic",
        "truth_error",
    )

    @classmethod
    def from_json(cls, data: Any, where: str) -> HandEyeSection:
        obj = check_object(data, where, "the hand_eye section")
        tracker2base = _transform(obj, "tracker2base", where, required=True)
        assert tracker2base is not None
        validation = obj.get("validation")
        return cls(
            tracker2base=tracker2base,
            ref2tcp=_transform(obj, "ref2tcp", where, required=False),
            method=optional_str(obj, "method", where),
            residual_rms_mm=optional_number(obj, "residual_rms_mm", where),
            residual_max_mm=optional_number(obj, "residual_max_mm", where),
            validation=None if validation is None else HandEyeValidation.from_json(validation, f"{where}.validation"),
            n_poses=optional_int(obj, "n_poses", where),
            n_inliers=optional_int(obj, "n_inliers", where),
            accepted=optional_bool(obj, "accepted", where),
            threshold_mm=optional_number(obj, "threshold_mm", where),
            synthetic=optional_bool(obj, "synthetic", where),
            truth_error=optional_object(obj, "truth_error", where),
            extra=split_known(obj, cls.KEYS),
            key_order=tuple(obj),
        )

    def to_json(self) -> dict[str, Any]:
        values: dict[str, Any] = {key: getattr(self, key) for key in self.KEYS}
        values["tracker2base"] = self.tracker2base.tolist()
        values["ref2tcp"] = None if self.ref2tcp is None else self.ref2tcp.tolist()
        values["validation"] = None if self.validation is None else self.validation.to_json()
        return ordered_json(values, ("tracker2base",), self.extra, self.key_order)


@dataclass(frozen=True, eq=False)
class HeadsetSection:
    """The ``headset`` section: the tracker in the headset's world frame {H} (eq. 5) and its errors.

    Attributes
    ----------
    tracker2headset : ndarray, shape (4, 4)
        Required.
    fre_mm : float or None
        Fiducial registration error (mm).
    tre_mm : float or None
        Expected target registration error at ``tre_target_in_tracker_mm`` (null with 3 points).
    tre_target_in_tracker_mm : tuple of 3 float or None
    n_points : int or None
    accepted : bool or None
    threshold_mm : float or None
    synthetic : bool or None
    truth_error : dict or None
    extra : dict
    key_order : tuple of str
    """

    tracker2headset: np.ndarray
    fre_mm: float | None = None
    tre_mm: float | None = None
    tre_target_in_tracker_mm: tuple[float, ...] | None = None
    n_points: int | None = None
    accepted: bool | None = None
    threshold_mm: float | None = None
    synthetic: bool | None = None
    truth_error: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, repr=False)
    key_order: tuple[str, ...] = field(default=(), repr=False)

    KEYS = (
        "tracker2headset",
        "fre_mm",
        "tre_mm",
        "tre_target_in_tracker_mm",
        "n_points",
        "accepted",
        "threshold_mm",
        "synthetic",
        "truth_error",
    )

    @classmethod
    def from_json(cls, data: Any, where: str) -> HeadsetSection:
        obj = check_object(data, where, "the headset section")
        tracker2headset = _transform(obj, "tracker2headset", where, required=True)
        assert tracker2headset is not None
        return cls(
            tracker2headset=tracker2headset,
            fre_mm=optional_number(obj, "fre_mm", where),
            tre_mm=optional_number(obj, "tre_mm", where),
            tre_target_in_tracker_mm=optional_vector(obj, "tre_target_in_tracker_mm", where, 3),
            n_points=optional_int(obj, "n_points", where),
            accepted=optional_bool(obj, "accepted", where),
            threshold_mm=optional_number(obj, "threshold_mm", where),
            synthetic=optional_bool(obj, "synthetic", where),
            truth_error=optional_object(obj, "truth_error", where),
            extra=split_known(obj, cls.KEYS),
            key_order=tuple(obj),
        )

    def to_json(self) -> dict[str, Any]:
        values: dict[str, Any] = {key: getattr(self, key) for key in self.KEYS}
        values["tracker2headset"] = self.tracker2headset.tolist()
        if self.tre_target_in_tracker_mm is not None:
            values["tre_target_in_tracker_mm"] = list(self.tre_target_in_tracker_mm)
        return ordered_json(values, ("tracker2headset",), self.extra, self.key_order)


_SECTION_TYPES: dict[str, type[PivotSection] | type[HandEyeSection] | type[HeadsetSection]] = {
    "pivot": PivotSection,
    "hand_eye": HandEyeSection,
    "headset": HeadsetSection,
}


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
        The whole file as read, errors and acceptance included.
    pivot, hand_eye, headset : PivotSection, HandEyeSection, HeadsetSection or None
        The sections as typed records (None where the section is absent).
    """

    tip_in_stylus_mm: np.ndarray | None
    tracker2base: np.ndarray | None
    tracker2headset: np.ndarray | None
    sections: dict[str, Any]
    pivot: PivotSection | None = None
    hand_eye: HandEyeSection | None = None
    headset: HeadsetSection | None = None

    @property
    def synthetic(self) -> bool:
        """True if any section says it was computed on a simulated rig."""
        return any(bool(s.synthetic) for s in (self.pivot, self.hand_eye, self.headset) if s is not None)


def load_calibration(path: str | Path) -> CalibrationSet:
    """Read ``calibration.json``; a missing or malformed key raises DataFormatError naming it.

    Raises
    ------
    DataFormatError
        The file is missing or not JSON, a section is not an object, a section lacks its transform
        (``pivot.tip_in_stylus_mm``, ``hand_eye.tracker2base``, ``headset.tracker2headset``) or a
        documented key has a value of the wrong type.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a JSON object with sections {', '.join(SECTIONS)}")
    pivot = PivotSection.from_json(data["pivot"], f"{path}: pivot") if "pivot" in data else None
    hand_eye = HandEyeSection.from_json(data["hand_eye"], f"{path}: hand_eye") if "hand_eye" in data else None
    headset = HeadsetSection.from_json(data["headset"], f"{path}: headset") if "headset" in data else None
    return CalibrationSet(
        tip_in_stylus_mm=np.array(pivot.tip_in_stylus_mm, dtype=float) if pivot is not None else None,
        tracker2base=hand_eye.tracker2base if hand_eye is not None else None,
        tracker2headset=headset.tracker2headset if headset is not None else None,
        sections=data,
        pivot=pivot,
        hand_eye=hand_eye,
        headset=headset,
    )


def save_calibration_section(path: str | Path, section: str, content: dict[str, Any]) -> Path:
    """Write (or replace) one section of ``calibration.json`` atomically, keeping the others.

    ``content`` is checked as :func:`load_calibration` reads it (DataFormatError naming the key)
    and written unchanged.
    """
    if section not in SECTIONS:
        raise ValueError(f"section must be one of {', '.join(SECTIONS)}, got {section!r}")
    path = Path(path)
    _SECTION_TYPES[section].from_json(to_jsonable(content), f"{path}: {section}")
    data: dict[str, Any] = read_json(path) if path.exists() else {}
    data["format_version"] = CALIBRATION_FORMAT_VERSION
    data[section] = content
    return write_json_atomic(path, data)
