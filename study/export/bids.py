"""A study's data root as a Motion-BIDS dataset (BIDS 1.9+, the ``motion`` datatype).

What maps to what (docs/data-format.md, section Motion-BIDS):

* every usable demonstration (:func:`analysis.dataset.load_study`: complete, not discarded, with
  metrics) of every enrolled, consenting participant becomes
  ``sub-<label>/motion/sub-<label>_task-<task>_tracksys-<sys>_acq-<modality>_run-<k>_motion.tsv``
  with its ``_motion.json``, ``_channels.tsv`` and ``_channels.json`` (entity order as the
  specification's entity table: task, tracksys, acq, run);
* time stamps as a ``LATENCY`` channel (``t_s`` minus the first ``t_s``, exact decimal arithmetic),
  since a tracker drops frames and the FRI clock jitters: regular sampling at ``SamplingFrequency``
  would move every sample; the recording onset goes to ``scans.tsv`` ``acq_time``;
* the ``valid`` flag as a ``MISC`` channel, and the coordinates of an invalid sample as ``n/a``
  (they are NaN in the data root, never interpolated);
* the NASA-TLX as ``phenotype/nasatlx_<modality>.tsv`` (a questionnaire is participant-level
  assessment data; ``phenotype/`` tables are indexed by ``participant_id``, one row each, hence one
  table per modality);
* reproduction runs as the derivative dataset ``derivatives/reproduction/`` (no ``desc`` entity:
  the schema allows none on motion files).

Everything left out is listed with the reason in :class:`BidsSummary`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np

import study
from analysis.dataset import Skipped, StudyData, TlxRecord, find_data_root, load_study
from study.data import DemoSidecar, DemoTable, read_demo
from study.data.layout import Participant
from study.errors import StudyError
from study.questionnaires.tlx import SUBSCALE_IDS
from study.robot.runfile import RunSidecar, read_run_table

__all__ = [
    "BIDS_VERSION",
    "TASK_LABEL",
    "BidsSummary",
    "Channel",
    "LeftOut",
    "TrackingSystem",
    "export_bids",
]

log = logging.getLogger(__name__)

#: The BIDS version the export follows: the schema the official validator (bids-validator-deno 3.0.2)
#: checks against.  The motion datatype exists since 1.9.0.
BIDS_VERSION = "1.11.1"
#: ``task-<label>``: the protocol's study (``tumor_resection``) as a BIDS label (letters and digits).
TASK_LABEL = "tumorResection"
INSTRUCTIONS = (
    "Trace the tumour-resection margin drawn on the silicone phantom, from the red start dot to the white end dot."
)
TASK_DESCRIPTION = (
    "Trace the tumour-resection margin drawn on a silicone phantom, from the start dot to the end dot. "
    "acq-M1: kinesthetic, hand-guiding a KUKA LWR 4+ in gravity compensation (tool tip over FRI); "
    "acq-M2: AR-assisted, with an NDI Polaris-tracked probe while a HoloLens 2 shows the robot "
    "configuration under the remote centre of motion."
)
PIPELINE = "reproduction"  # derivatives/<PIPELINE>/
RUN_DESCRIPTION = (
    "A reproduction of the learned trajectory (GMR mean) by the null-space RCM controller, eqs. (12)-(15): "
    "executed tool tip (Tool), desired tool tip (DesiredTool), e_tra and e_rcm (eq. 17), joint angles."
)
PLATFORM = "ar-lfd-study"
NA = "n/a"
FRAMES = {
    "base": ("robotBase", "The robot base frame {B} (KUKA LWR 4+ base), right-handed, millimetres."),
    "tracker": ("tracker", "The NDI Polaris tracker frame {N}, right-handed, millimetres (no calibration)."),
}


@dataclass(frozen=True)
class TrackingSystem:
    """A recording device as BIDS names it: ``tracksys-<label>`` and the hardware keys of ``_motion.json``.

    Attributes
    ----------
    label : str
        The ``tracksys`` entity (letters and digits).
    joints_measured : bool
        True if the device measures the joint angles it writes (the robot over FRI); the joints an M2
        demo holds are solved under the RCM, not measured, and are left out of the raw data.
    quality_units, quality_description : str
        What the ``quality`` column holds on this device.
    """

    label: str
    name: str
    manufacturer: str
    model: str
    joints_measured: bool
    quality_units: str
    quality_description: str


_LWR_FRI = TrackingSystem(
    "LWR4FRI", "KUKA LWR 4+ over FRI 1.x", "KUKA", "LWR 4+", True, NA, "FRI connection quality (-1 ... 3)"
)
#: The devices the recorders name in ``source_device`` (its first word), and what BIDS calls them.
TRACKING_SYSTEMS: dict[str, TrackingSystem] = {
    "kuka_lwr4plus": _LWR_FRI,
    "polaris_vicra": TrackingSystem(
        "NDIPolaris", "NDI Polaris Vicra", "Northern Digital Inc.", "Polaris Vicra", False, "mm", "NDI RMS marker error"
    ),
    "polaris_vega": TrackingSystem(
        "NDIPolaris", "NDI Polaris Vega", "Northern Digital Inc.", "Polaris Vega", False, "mm", "NDI RMS marker error"
    ),
}
_UNKNOWN_SYSTEM = TrackingSystem("unknown", "unknown device", NA, NA, False, NA, "device quality value")
_SIMULATED_ARM = TrackingSystem(
    "LWR4sim", "simulated KUKA LWR 4+ (null-space RCM controller)", "KUKA", "LWR 4+ (simulated)", True, NA, ""
)


@dataclass(frozen=True)
class Channel:
    """One row of ``_channels.tsv`` and the data-root column it comes from (its ``name``)."""

    name: str
    component: str
    type: str
    tracked_point: str
    units: str
    reference_frame: str
    description: str


#: Something of the data root that is not in the BIDS dataset, and why: the analysis's own record
#: of what it could not use (``what``, ``reason``), so the report, the MCAP export and this one share it
LeftOut = Skipped


@dataclass(frozen=True)
class BidsSummary:
    """What :func:`export_bids` wrote and what it left out; ``str()`` is the command's summary.

    Attributes
    ----------
    out_dir : Path
        The BIDS dataset.
    participants : tuple of str
        The exported subjects (data-root pseudonyms, ``sub-01``).
    recordings, runs : tuple of str
        The motion files written (relative to ``out_dir``): raw demonstrations and derivative runs.
    tlx_rows : int
        Rows written to the ``phenotype/`` NASA-TLX tables.
    left_out : tuple of LeftOut
        Every file, participant or column left out, with the reason.
    synthetic : bool
        True if the data root holds simulated data (the dataset says so).
    """

    out_dir: Path
    participants: tuple[str, ...]
    recordings: tuple[str, ...]
    runs: tuple[str, ...]
    tlx_rows: int
    left_out: tuple[LeftOut, ...]
    synthetic: bool

    def __str__(self) -> str:
        lines = [
            f"wrote the Motion-BIDS dataset {self.out_dir} (BIDS {BIDS_VERSION}"
            + (", synthetic data" if self.synthetic else "")
            + ")",
            f"  {len(self.participants)} participant(s): {', '.join(self.participants) or 'none'}",
            f"  {len(self.recordings)} demonstration(s) in sub-*/motion/, {len(self.runs)} reproduction run(s) in "
            f"derivatives/{PIPELINE}/, {self.tlx_rows} NASA-TLX row(s) in phenotype/",
        ]
        if self.left_out:
            lines.append(f"  left out ({len(self.left_out)}):")
            lines.extend(f"    {item.what}: {item.reason}" for item in self.left_out)
        else:
            lines.append("  nothing left out")
        lines.append(f"  check it with: bids-validator-deno {self.out_dir}")
        return "\n".join(lines)


@dataclass
class _Export:
    """The state of one export: where it writes and what it has written or left out."""

    data: StudyData
    out: Path
    left_out: list[LeftOut] = field(default_factory=list)
    recordings: list[str] = field(default_factory=list)
    runs: list[str] = field(default_factory=list)
    scans: dict[str, list[tuple[str, str]]] = field(default_factory=dict)
    dropped_columns: dict[str, set[str]] = field(default_factory=dict)

    def leave_out(self, what: str, reason: str) -> None:
        log.info("left out %s: %s", what, reason)
        self.left_out.append(LeftOut(what, reason))


# --------------------------------------------------------------------------------------------------
# values and files


def _cell(value: float) -> str:
    """A number as the data root holds it, without exponent or rounding (NaN -> ``n/a``)."""
    if not math.isfinite(value):
        return NA
    return np.format_float_positional(value, trim="-")


def _latencies(t_s: np.ndarray) -> list[str]:
    """``t - t[0]`` per sample in exact decimal arithmetic on the stored values, as ``s[.ffffff]``."""
    t0 = Decimal(repr(float(t_s[0])))
    return [format(Decimal(repr(float(t))) - t0, "f") for t in t_s]


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8", newline="\n")


def _write_json(path: Path, data: dict[str, Any]) -> None:
    _write_text(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def _write_tsv(path: Path, header: list[str] | None, rows: list[list[str]]) -> None:
    lines = (["\t".join(header)] if header is not None else []) + ["\t".join(r) for r in rows]
    _write_text(path, "\n".join(lines) + "\n")


def _label(participant_id: str) -> str:
    return participant_id.removeprefix("sub-")


def _acq_time(side: DemoSidecar, t0_s: float) -> str:
    """The time of the first sample (``start_time_utc + t_s[0]``) in UTC, or ``n/a`` if unknown."""
    if not side.start_time_utc:
        return NA
    try:
        start = datetime.fromisoformat(side.start_time_utc)
    except ValueError:
        return NA
    if start.tzinfo is None:
        start = start.replace(tzinfo=timezone.utc)
    first = (start + timedelta(seconds=float(t0_s))).astimezone(timezone.utc)
    return first.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _system_for(side: DemoSidecar) -> TrackingSystem:
    device = (side.source_device or "").split(" ", 1)[0]
    return TRACKING_SYSTEMS.get(device, _UNKNOWN_SYSTEM)


# --------------------------------------------------------------------------------------------------
# channels


def _frame(side: DemoSidecar) -> str:
    return FRAMES["tracker"][0] if side.frame == "tracker" else FRAMES["base"][0]


def _demo_channels(table: DemoTable, side: DemoSidecar, system: TrackingSystem) -> list[Channel]:
    """The channels of a demonstration, in the order of its columns (``t_s`` first)."""
    frame = _frame(side)
    out: list[Channel] = []
    for col in table.columns:
        if col == "t_s":
            out.append(Channel(col, NA, "LATENCY", NA, "s", NA, "time since the first sample"))
        elif col in ("x_mm", "y_mm", "z_mm"):
            out.append(
                Channel(col, col[0], "POS", "Tool", "mm", frame, f"tool-tip {col[0]} (n/a where the sample is invalid)")
            )
        elif col in ("qw", "qx", "qy", "qz"):
            out.append(Channel(col, f"quat_{col[1]}", "ORNT", "Tool", NA, frame, "tool orientation, unit quaternion"))
        elif col.startswith("q") and col.endswith("_rad") and col[1:-4].isdigit() and system.joints_measured:
            j = col[1:-4]
            out.append(Channel(col, NA, "JNTANG", f"LWR4Joint{j}", "rad", NA, f"measured angle of joint A{j}"))
        elif col == "valid":
            out.append(
                Channel(col, NA, "MISC", "Tool", NA, NA, "1 = measured, 0 = occluded or missing (positions n/a)")
            )
        elif col == "quality":
            out.append(Channel(col, NA, "MISC", "Tool", system.quality_units, NA, system.quality_description))
        elif col == "frame":
            out.append(Channel(col, NA, "MISC", NA, NA, NA, "device frame number (NDI frame / FRI sequence counter)"))
    return out


_RUN_CHANNELS: dict[str, tuple[str, str, str, str, str]] = {
    # column: (component, type, tracked_point, units, description)
    "t_s": (NA, "LATENCY", NA, "s", "time since the first sample"),
    "x_mm": ("x", "POS", "Tool", "mm", "executed tool tip X_r"),
    "y_mm": ("y", "POS", "Tool", "mm", "executed tool tip X_r"),
    "z_mm": ("z", "POS", "Tool", "mm", "executed tool tip X_r"),
    "xd_mm": ("x", "POS", "DesiredTool", "mm", "desired tool tip X_d (the learned GMR mean)"),
    "yd_mm": ("y", "POS", "DesiredTool", "mm", "desired tool tip X_d (the learned GMR mean)"),
    "zd_mm": ("z", "POS", "DesiredTool", "mm", "desired tool tip X_d (the learned GMR mean)"),
    "e_tra_mm": (NA, "MISC", "Tool", "mm", "tracking error e_tra, eq. (17)"),
    "e_rcm_mm": (NA, "MISC", "Tool", "mm", "RCM error e_rcm, eq. (17)"),
    "ax": ("x", "MISC", "Tool", NA, "unit shaft direction"),
    "ay": ("y", "MISC", "Tool", NA, "unit shaft direction"),
    "az": ("z", "MISC", "Tool", NA, "unit shaft direction"),
    "saturated": (NA, "MISC", NA, NA, "1 where a joint velocity command was scaled to the limits"),
}


def _run_channels(table: DemoTable) -> list[Channel]:
    out: list[Channel] = []
    for col in table.columns:
        if col in _RUN_CHANNELS:
            comp, kind, point, units, text = _RUN_CHANNELS[col]
            frame = FRAMES["base"][0] if kind == "POS" or col in ("ax", "ay", "az") else NA
            out.append(Channel(col, comp, kind, point, units, frame, text))
        elif col.startswith("qd") and col.endswith("_rad_s") and col[2:-6].isdigit():
            j = col[2:-6]
            out.append(Channel(col, NA, "MISC", f"LWR4Joint{j}", "rad/s", NA, f"commanded velocity of joint A{j}"))
        elif col.startswith("q") and col.endswith("_rad") and col[1:-4].isdigit():
            j = col[1:-4]
            out.append(Channel(col, NA, "JNTANG", f"LWR4Joint{j}", "rad", NA, f"angle of joint A{j}"))
    return out


def _channel_counts(channels: list[Channel]) -> dict[str, int]:
    counts = {"MotionChannelCount": len(channels)}
    # every type the specification counts, 0 included (MISCChannelCount: the name of the 1.11 schema)
    for kind in ("ACCEL", "ANGACCEL", "GYRO", "JNTANG", "LATENCY", "MAGN", "MISC", "ORNT", "POS", "VEL"):
        counts[f"{kind}ChannelCount"] = sum(c.type == kind for c in channels)
    counts["TrackedPointsCount"] = len({c.tracked_point for c in channels if c.tracked_point != NA})
    return counts


def _write_recording(
    base: Path,
    table: DemoTable,
    channels: list[Channel],
    sidecar: dict[str, Any],
    description: str | None = None,
) -> None:
    """``<base>_motion.tsv`` (no header), ``_motion.json``, ``_channels.tsv``, ``_channels.json``.

    ``description`` (derivatives: the ``Description`` their sidecars should have) goes into both JSON files.
    """
    t = table.t_s
    columns = {c.name: table.column(c.name) for c in channels}
    latency = _latencies(t)
    # values as stored: an invalid sample's NaN coordinates become n/a, never a guess
    rows = [
        [latency[i] if c.type == "LATENCY" else _cell(float(columns[c.name][i])) for c in channels]
        for i in range(len(t))
    ]
    _write_tsv(base.with_name(base.name + "_motion.tsv"), None, rows)
    duration = float(t[-1] - t[0])
    effective = (len(t) - 1) / duration if duration > 0 else None
    if sidecar.get("SamplingFrequency") is None:  # a number is required: the effective rate stands in
        sidecar = {**sidecar, "SamplingFrequency": effective if effective is not None else 1.0}
        sidecar["SamplingFrequencyNote"] = "no nominal rate recorded: SamplingFrequency is the effective rate"
    meta: dict[str, Any] = {
        **({"Description": description} if description else {}),
        "TaskName": TASK_LABEL,
        "TaskDescription": TASK_DESCRIPTION,
        "Instructions": INSTRUCTIONS,
        "SoftwareVersions": f"{PLATFORM} {study.__version__} (recorder and export)",
        **sidecar,
        "RecordingDuration": duration,
        "SamplingFrequencyEffective": effective if effective is not None else NA,
        "MissingValues": NA,
        **_channel_counts(channels),
    }
    _write_json(base.with_name(base.name + "_motion.json"), meta)
    _write_tsv(
        base.with_name(base.name + "_channels.tsv"),
        ["name", "component", "type", "tracked_point", "units", "reference_frame", "description"],
        [[c.name, c.component, c.type, c.tracked_point, c.units, c.reference_frame, c.description] for c in channels],
    )
    used = {c.reference_frame for c in channels} - {NA}
    levels = {label: {"Description": text} for label, text in FRAMES.values() if label in used}
    _write_json(
        base.with_name(base.name + "_channels.json"),
        {
            **({"Description": description} if description else {}),
            "reference_frame": {
                "LongName": "reference frame",
                "Description": "The frame a channel's coordinates are given in (docs/conventions.md of the platform).",
                "Levels": levels,
            },
        },
    )


# --------------------------------------------------------------------------------------------------
# the parts of the dataset


def _export_demos(exp: _Export) -> None:
    data = exp.data
    for rec in sorted(data.demos, key=lambda d: (d.participant_id, d.modality, d.demo)):
        if not rec.modality.isalnum():
            exp.leave_out(data.rel(rec.path), f"modality id {rec.modality!r} is not a BIDS label (letters and digits)")
            continue
        table = read_demo(rec.path)  # the reader load_study used; it accepted this recording
        side = table.sidecar
        assert side is not None  # load_study keeps only recordings with a readable sidecar
        system = _system_for(side)
        if system is _UNKNOWN_SYSTEM:
            exp.leave_out(
                data.rel(rec.path),
                f"source_device {side.source_device!r} is not a known device: exported as tracksys-unknown "
                "without manufacturer",
            )
        channels = _demo_channels(table, side, system)
        names = {c.name for c in channels}
        for col in table.columns:
            if col not in names:
                exp.dropped_columns.setdefault(col, set()).add(rec.modality)
        label = _label(rec.participant_id)
        stem = f"sub-{label}_task-{TASK_LABEL}_tracksys-{system.label}_acq-{rec.modality}_run-{rec.demo}"
        base = exp.out / f"sub-{label}" / "motion" / stem
        sidecar = {
            "TrackingSystemName": system.name,
            "Manufacturer": system.manufacturer,
            "ManufacturersModelName": system.model,
            "SamplingFrequency": rec.rate_hz if math.isfinite(rec.rate_hz) else None,
            "SubjectArtefactDescription": (
                f"{int((~table.valid).sum())} of {len(table.t_s)} samples invalid (occluded, missing or out of volume)"
            ),
            "SourceDevice": side.source_device or NA,
            "SourceRecording": data.rel(rec.path),
            "Synthetic": bool(side.synthetic),
        }
        _write_recording(base, table, channels, sidecar)
        exp.recordings.append(str(base.relative_to(exp.out)) + "_motion.tsv")
        exp.scans.setdefault(rec.participant_id, []).append(
            (f"motion/{stem}_motion.tsv", _acq_time(side, float(table.t_s[0])))
        )


def _export_runs(exp: _Export, subjects: set[str]) -> None:
    data = exp.data
    deriv = exp.out / "derivatives" / PIPELINE
    for rec in sorted(data.runs, key=lambda r: (r.participant_id, r.run)):
        if rec.participant_id not in subjects:
            exp.leave_out(data.rel(rec.path), "the participant has no exported demonstration (not a BIDS subject)")
            continue
        run = read_run_table(rec.path)  # the reader load_study used
        side: RunSidecar | None = run.sidecar
        table = run.table
        system = _SIMULATED_ARM if side is None or side.target == "simulation" else _LWR_FRI
        channels = _run_channels(table)
        names = {c.name for c in channels}
        for col in table.columns:
            if col not in names:
                exp.dropped_columns.setdefault(col, set()).add("reproduction")
        acq = f"_acq-{rec.modality}" if rec.modality and rec.modality.isalnum() else ""
        label = _label(rec.participant_id)
        # no desc entity: the 1.11 schema does not allow it on motion files; the derivative dataset says what they are
        stem = f"sub-{label}_task-{TASK_LABEL}_tracksys-{system.label}{acq}_run-{rec.run}"
        base = deriv / f"sub-{label}" / "motion" / stem
        rate = (1.0 / side.record_period_s) if side is not None and side.record_period_s else None
        sidecar: dict[str, Any] = {
            "TrackingSystemName": system.name,
            "Manufacturer": system.manufacturer,
            "ManufacturersModelName": system.model,
            "SamplingFrequency": rate,
            "SourceRecording": data.rel(rec.path),
            "SourceTrajectory": rec.source,
            "Target": rec.target,
            "RCMPoint_mm": list(rec.rcm_mm) if rec.rcm_mm is not None else NA,
            "Controller": rec.controller or NA,
            "ExecutionModel": rec.execution_model or NA,
            "TrackingErrorMax_mm": rec.e_tra.max_mm,
            "RCMErrorMax_mm": rec.e_rcm.max_mm if rec.e_rcm is not None else NA,
            "Synthetic": bool(side.recording.synthetic) if side is not None else NA,
        }
        if side is not None:
            sidecar["Completed"] = side.completed if side.completed is not None else NA
            sidecar["ControllerSettings"] = dict(side.controller) if side.controller is not None else NA
        _write_recording(base, table, channels, sidecar, description=RUN_DESCRIPTION)
        exp.runs.append(str(base.relative_to(exp.out)) + "_motion.tsv")


def _participants(exp: _Export, subjects: list[str]) -> None:
    rows = []
    for pid in subjects:
        p: Participant | None = exp.data.participants[pid]
        assert p is not None
        age = NA if p.age is None else str(min(p.age, 89))  # the specification caps ages at 89 for privacy
        sex = {"f": "F", "m": "M", "x": "O"}.get(p.sex, NA)
        rows.append([pid, age, sex, p.handedness, ",".join(p.modality_order) or NA, "yes" if p.synthetic else "no"])
    _write_tsv(
        exp.out / "participants.tsv",
        ["participant_id", "age", "sex", "handedness", "modality_order", "synthetic"],
        rows,
    )
    _write_json(
        exp.out / "participants.json",
        {
            "participant_id": {"Description": "pseudonym from the study's registry (never a name, initials or date)"},
            "age": {"Description": "age at enrolment", "Units": "year", "Maximum": 89},
            "sex": {
                "Description": "as recorded in the registry",
                "Levels": {"F": "female", "M": "male", "O": "other (the registry's x)"},
            },
            "handedness": {
                "Description": "as recorded in the registry",
                "Levels": {"left": "left-handed", "right": "right-handed", "ambidextrous": "ambidextrous"},
            },
            "modality_order": {
                "Description": "counterbalanced order in which the participant did the modalities (acq labels)",
            },
            "synthetic": {
                "Description": "whether the participant was simulated",
                "Levels": {"yes": "simulated participant", "no": "real participant"},
            },
        },
    )


def _tlx(exp: _Export, subjects: set[str]) -> int:
    """``phenotype/nasatlx_<modality>.tsv`` + ``.json``: one row per participant; returns the rows written."""
    data = exp.data
    by_modality: dict[str, list[TlxRecord]] = {}
    for (pid, modality), rec in sorted({**data.tlx, **data.condition_tlx}.items()):  # modalities and M3
        if pid not in subjects:
            exp.leave_out(f"{pid}/{modality}/tlx.json", "the participant has no exported demonstration")
            continue
        if not modality.isalnum():
            exp.leave_out(f"{pid}/{modality}/tlx.json", "the modality id is not a BIDS label (letters and digits)")
            continue
        by_modality.setdefault(modality, []).append(rec)
    n = 0
    for modality, records in by_modality.items():
        header = ["participant_id", *SUBSCALE_IDS, *(f"{s}_weight" for s in SUBSCALE_IDS), "raw", "weighted"]
        rows = []
        for rec in records:
            weights = rec.weights or {}
            rows.append(
                [
                    rec.participant_id,
                    *(_cell(rec.ratings[s]) for s in SUBSCALE_IDS),
                    *(_cell(weights[s]) if s in weights else NA for s in SUBSCALE_IDS),
                    _cell(rec.raw),
                    _cell(rec.weighted),
                ]
            )
        _write_tsv(exp.out / "phenotype" / f"nasatlx_{modality}.tsv", header, rows)
        after = f"modality {modality}" if modality in data.modalities else f"condition {modality}"
        names = {
            "MD": "mental demand",
            "PD": "physical demand",
            "TD": "temporal demand",
            "PE": "performance",
            "EF": "effort",
            "FR": "frustration",
        }
        sidecar: dict[str, Any] = {
            "MeasurementToolMetadata": {
                "Description": f"NASA Task Load Index (Hart & Staveland 1988), answered after {after}",
            }
        }
        for s in SUBSCALE_IDS:
            sidecar[s] = {"Description": f"rating of {names[s]}, 0-100 in steps of 5"}
        for s in SUBSCALE_IDS:
            sidecar[f"{s}_weight"] = {
                "Description": f"weight of {names[s]} from the 15 pairwise comparisons (0-5, sum 15); n/a for raw TLX"
            }
        sidecar["raw"] = {"Description": "raw TLX: mean of the six ratings", "Derivative": True}
        sidecar["weighted"] = {"Description": "weighted TLX: sum(weight * rating) / 15", "Derivative": True}
        _write_json(exp.out / "phenotype" / f"nasatlx_{modality}.json", sidecar)
        n += len(rows)
    return n


def _scans(exp: _Export) -> None:
    for pid, entries in exp.scans.items():
        label = _label(pid)
        _write_tsv(
            exp.out / f"sub-{label}" / f"sub-{label}_scans.tsv",
            ["filename", "acq_time"],
            [list(e) for e in sorted(entries)],
        )
        _write_json(
            exp.out / f"sub-{label}" / f"sub-{label}_scans.json",
            {
                "acq_time": {
                    "Description": "UTC time of the first sample: the recording's start_time_utc plus its first t_s"
                }
            },
        )


def _generated_by(description: str) -> list[dict[str, str]]:
    return [{"Name": PLATFORM, "Version": study.__version__, "Description": description}]


def _synthetic_note(data: StudyData) -> str:
    return (
        "The data are SYNTHETIC: simulated participants and devices (" + "; ".join(data.synthetic_reasons) + ")."
        if data.synthetic
        else "The data were recorded from real participants."
    )


def _top_level(exp: _Export, subjects: list[str]) -> None:
    data = exp.data
    synthetic = data.synthetic
    name = "AR-assisted robot learning from demonstration: tumour-resection contour (Motion-BIDS)"
    _write_json(
        exp.out / "dataset_description.json",
        {
            "Name": name + (" [synthetic data]" if synthetic else ""),
            "BIDSVersion": BIDS_VERSION,
            "DatasetType": "raw",
            "License": "n/a (set by the study's data owner before sharing)",
            "GeneratedBy": _generated_by(f"study export bids, from the platform's data root. {_synthetic_note(data)}"),
        },
    )
    today = datetime.now(timezone.utc).date().isoformat()
    _write_text(
        exp.out / "CHANGES",
        f"1.0.0 {today}\n  - Exported from the study's data root by study export bids "
        f"({PLATFORM} {study.__version__}).\n",
    )
    left = "\n".join(f"- {item.what}: {item.reason}" for item in exp.left_out) or "- nothing"
    _write_text(
        exp.out / "README",
        f"""{name}
{"=" * len(name)}

{_synthetic_note(data)}

Participants demonstrated a tumour-resection contour on a silicone phantom in two modalities:
M1 (kinesthetic: hand-guiding a KUKA LWR 4+, recorded over FRI) and M2 (AR-assisted: a probe tracked
by an NDI Polaris while a HoloLens 2 showed the robot configuration under the remote centre of motion).

Layout
------
- sub-<label>/motion/*_tracksys-<system>_acq-<M1|M2>_run-<k>_motion.tsv: one demonstration each
  (run k = the demonstration number in the study's data root); columns as in the matching
  _channels.tsv. Time stamps are the LATENCY channel (s since the first sample), the first sample's
  UTC time is acq_time in sub-<label>_scans.tsv. The MISC channel "valid" is 1 for a measured sample,
  0 for an occluded or missing one, whose positions are n/a (never interpolated).
- phenotype/nasatlx_<modality>.tsv: NASA-TLX answered after each modality.
- derivatives/{PIPELINE}/: the learned trajectories reproduced by the null-space RCM controller.
- Positions are in millimetres in the robot base frame {{B}} (reference_frame robotBase), or the
  tracker frame {{N}} for a recording made without calibration (reference_frame tracker).

Left out of this dataset
------------------------
{left}

Generated by {PLATFORM} {study.__version__} (`study export bids`).
""",
    )


def _derivative_top(exp: _Export) -> None:
    deriv = exp.out / "derivatives" / PIPELINE
    if not exp.runs:
        return
    _write_json(
        deriv / "dataset_description.json",
        {
            "Name": "Reproductions of the learned trajectories by the null-space RCM controller"
            + (" [synthetic data]" if exp.data.synthetic else ""),
            "BIDSVersion": BIDS_VERSION,
            "DatasetType": "derivative",
            "GeneratedBy": _generated_by(
                "study reproduce / the simulated study: GMR mean tracked under the remote centre of motion "
                f"(eqs. 12-15); exported by study export bids. {_synthetic_note(exp.data)}"
            ),
        },
    )
    _write_text(
        deriv / "README",
        "Reproduction runs: executed (Tool) and desired (DesiredTool) tool tip in the robot base frame, "
        "e_tra and e_rcm (eq. 17), shaft direction, joint angles and commanded joint velocities.\n",
    )


# --------------------------------------------------------------------------------------------------


def _check_out(root: Path, out: Path) -> None:
    out_r, root_r = out.resolve(), root.resolve()
    if out_r == root_r or root_r in out_r.parents or out_r in root_r.parents:
        raise StudyError(
            f"{out}: the BIDS dataset must be written outside the data root {root} (and not around it); "
            "the export never writes into the data root"
        )
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StudyError(f"{out}: exists and is not an empty folder; give a new folder for the BIDS dataset")


def export_bids(data_dir: str | Path, out_dir: str | Path) -> BidsSummary:
    """Write a study's data root as a Motion-BIDS dataset.

    Parameters
    ----------
    data_dir : path-like
        The data root, or the folder ``study demo --out`` wrote.
    out_dir : path-like
        A new (or empty) folder outside the data root.  The dataset is written beside it first and
        moved into place at the end, so a failed export leaves no half dataset.

    Returns
    -------
    BidsSummary

    Raises
    ------
    StudyError
        ``data_dir`` is not a data root (as ``study report`` says), ``out_dir`` is not empty or lies in
        the data root; DataFormatError if ``participants.tsv`` is missing or unreadable.
    """
    root = find_data_root(data_dir)
    out = Path(out_dir)
    _check_out(root, out)
    data = load_study(root)  # only enrolled, consenting participants; every check the report applies
    staging = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    exp = _Export(data=data, out=staging)
    for item in data.skipped:
        exp.leave_out(item.what, item.reason)
    try:
        _export_demos(exp)
        subjects = sorted(exp.scans)
        for pid in data.participants:
            if pid not in exp.scans:
                exp.leave_out(f"{pid}/", "no usable demonstration: not a subject of the BIDS dataset")
        _export_runs(exp, set(subjects))
        for rec in sorted(data.adapted_runs, key=lambda r: (r.participant_id, r.condition, r.run)):
            exp.leave_out(
                data.rel(rec.path),
                f"shared-control ({rec.condition}) run: an adapted reproduction with its via-points has no BIDS "
                "counterpart yet; it stays in the native layout (docs/data-format.md) and the MCAP export",
            )
        tlx_rows = _tlx(exp, set(subjects))
        _leave_out_columns(exp)
        for what, reason in _NOT_EXPORTED:
            exp.leave_out(what, reason)
        _participants(exp, subjects)
        _scans(exp)
        _derivative_top(exp)
        _top_level(exp, subjects)
        if out.exists():
            out.rmdir()  # checked empty above
        out.parent.mkdir(parents=True, exist_ok=True)
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return BidsSummary(
        out_dir=out,
        participants=tuple(subjects),
        recordings=tuple(exp.recordings),
        runs=tuple(exp.runs),
        tlx_rows=tlx_rows,
        left_out=tuple(exp.left_out),
        synthetic=data.synthetic,
    )


#: Why a data-root column has no channel in the export.
_DROPPED = {
    "host_time_s": "host monotonic clock at reception: the LATENCY channel carries t_s, the analysis's time base",
    "device_time_s": "the FRI time stamp: the LATENCY channel carries t_s, the analysis's time base",
    "feasible": "computed by the AR stage, not measured: a derived value",
    "tip_error_mm": "computed by the AR stage's RCM solver, not measured",
    "rcm_error_mm": "computed by the AR stage's RCM solver, not measured",
    "probe_rcm_mm": "computed by the AR stage (probe distance to the RCM), not measured",
    **{f"q{j}_rad": "joint angles solved under the RCM, not measured by the tracking system" for j in range(1, 8)},
}


def _leave_out_columns(exp: _Export) -> None:
    """One line per reason: the data-root columns without a channel, and where they occur."""
    groups: dict[tuple[str, str], list[str]] = {}
    for col, where in sorted(exp.dropped_columns.items()):
        reason = _DROPPED.get(col, "no Motion-BIDS channel type for it")
        groups.setdefault((reason, ", ".join(sorted(where))), []).append(col)
    for (reason, found_in), cols in groups.items():
        exp.leave_out(f"column{'s' if len(cols) > 1 else ''} {', '.join(cols)} ({found_in})", reason)


#: Parts of the data root the BIDS dataset does not carry.
_NOT_EXPORTED = (
    ("calibration.json", "pivot, hand-eye and headset registration have no BIDS motion counterpart"),
    ("session.jsonl", "the operator's session log is the platform's own record"),
    ("gmr.tsv, gmr-model.json", "the learned trajectory is in the reproduction runs (DesiredTool channels)"),
)
