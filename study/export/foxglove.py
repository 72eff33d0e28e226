"""MCAP files with Foxglove schemas: one per demonstration and per reproduction run.

``study export mcap DATA --out DIR`` writes ``sub-<id>_<modality>_demo-<k>.mcap`` for every usable
demonstration and ``sub-<id>_run-<k>.mcap`` for every usable reproduction run of the enrolled,
consenting participants, which Foxglove's 3D panel shows without configuration (the mapping, the
panels and what is lost: ``docs/data-format.md``, section MCAP (Foxglove)).

Every file holds, with protobuf encoding and the schemas of ``foxglove_schemas_protobuf``
(registered as the ``FileDescriptorSet`` of the generated class, dependencies first, as Foxglove's
MCAP guide builds it; ``mcap-protobuf-support`` is not needed):

=================  ======================  ==========================================================
topic              schema                  content
=================  ======================  ==========================================================
``/tf``            foxglove.FrameTransform  per sample: ``base`` -> ``tcp`` ({T}, forward kinematics
                                           of the joints), ``base`` -> ``stylus`` ({S}, M2 probe)
``/tf_static``     foxglove.FrameTransform  once: ``base`` -> ``tracker`` ({N}), ``tcp`` -> ``ref``
                                           ({R}), ``stylus`` -> ``tip`` ({P}), ``tcp`` ->
                                           ``instrument_tip``, from ``calibration.json`` / sidecar
``/tip``           foxglove.PoseInFrame     the tool tip of every valid sample
``/joint_states``  foxglove.JointStates     LWR 4+ joints ``lwr_a1`` .. ``lwr_a7`` (rad; rad/s)
``/scene``         foxglove.SceneUpdate     GMR mean (line), 2-sigma tube (ellipsoids), RCM point
``/log``           foxglove.Log             the recording's facts; the feasibility verdict
``/samples``       JSON (jsonschema)        every TSV column of every row, for the Plot panel
=================  ======================  ==========================================================

Positions are in metres (Foxglove's unit), joints in radians.  ``log_time`` (and every message's
``timestamp``) is the recording's own ``t_s`` anchored at the sidecar's ``start_time_utc``:
``epoch_ns(start_time_utc) + round(t_s * 1e9)`` (``t_s`` alone, from the Unix epoch, when the
sidecar has no start time); ``host_time_s`` and ``device_time_s`` are kept as values in
``/samples``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import Writer

import study
from analysis.dataset import Skipped, find_data_root, load_study
from study.calibration.store import CalibrationSet
from study.data.demo import JOINT_COLUMNS, QUATERNION_COLUMNS, DemoTable, read_demo
from study.data.layout import consented_participant
from study.errors import DataFormatError, StudyError
from study.geometry import matrix_from_quaternion, quaternion_from_matrix, quaternion_from_rotation
from study.learning.store import read_trajectory_tsv
from study.robot.kinematics import LWR4
from study.robot.runfile import RunSidecar, read_run_table
from study.robot.urdf import JOINT_NAMES

__all__ = [
    "FRAME_IDS",
    "TOPICS",
    "McapExport",
    "export_mcap",
    "export_study_mcap",
    "file_descriptor_set",
]

log = logging.getLogger(__name__)

#: Foxglove frame ids of the paper's frames (``docs/conventions.md``).
FRAME_IDS = {
    "{B}": "base",
    "{N}": "tracker",
    "{S}": "stylus",
    "{P}": "tip",
    "{T}": "tcp",
    "{R}": "ref",
}
#: Topic -> schema name of every channel an export can hold.
TOPICS = {
    "/tf": "foxglove.FrameTransform",
    "/tf_static": "foxglove.FrameTransform",
    "/tip": "foxglove.PoseInFrame",
    "/joint_states": "foxglove.JointStates",
    "/scene": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
    "/samples": "study.Sample",
}
_MAX_TUBE_ELLIPSOIDS = 120  # the 2-sigma tube: enough ellipsoids to read as a tube, few enough to draw
_RCM_SPHERE_M = 0.008
_MM = 1e-3
_TOPIC_ENCODING = {topic: "json" if topic == "/samples" else "protobuf" for topic in TOPICS}


@dataclass(frozen=True)
class McapExport:
    """What an export wrote and what it left out.

    Attributes
    ----------
    paths : list of Path
        The ``.mcap`` files written, in the order of the study (participant, modality, demo; runs).
    skipped : list of Skipped
        Every recording, participant or file not exported, with the reason (the analysis' checks:
        cut, unreadable, discarded, not consenting, ...).
    """

    paths: list[Path] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)


def file_descriptor_set(message_class: type[Message]) -> bytes:
    """The serialized ``FileDescriptorSet`` of a generated protobuf class and every file it imports.

    What an MCAP ``protobuf`` schema record holds (MCAP spec, appendix "well-known schema encodings"):
    dependencies come before the files that import them, each file once.
    """
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


_SCHEMA_CLASSES: dict[str, type[Message]] = {
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.JointStates": JointStates,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
}


def _sample_schema(columns: Sequence[str]) -> bytes:
    """JSON schema of a ``/samples`` message: one number (null where the TSV says nan) per column."""
    schema = {
        "title": "study.Sample",
        "description": "one row of the recording's TSV (docs/data-format.md); null where the file says nan",
        "type": "object",
        "properties": {c: {"type": ["number", "null"]} for c in columns},
    }
    return json.dumps(schema).encode("utf-8")


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _vec(p_m: Sequence[float]) -> Vector3:
    return Vector3(x=float(p_m[0]), y=float(p_m[1]), z=float(p_m[2]))


def _quat(q_wxyz: Sequence[float]) -> Quaternion:
    return Quaternion(w=float(q_wxyz[0]), x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3]))


def _pose(p_m: Sequence[float], q_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> Pose:
    return Pose(position=_vec(p_m), orientation=_quat(q_wxyz))


def _transform(ns: int, parent: str, child: str, A2B: np.ndarray) -> FrameTransform:
    """``child2parent`` (4, 4), translation in metres, as a FrameTransform (pose of child in parent)."""
    q = quaternion_from_rotation(A2B[:3, :3].tolist())  # one matrix a sample: the plain-float conversion
    return FrameTransform(
        timestamp=_stamp(ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=_vec(A2B[:3, 3]),
        rotation=_quat(q),
    )


def _start_ns(start_time_utc: str | None) -> int:
    """Unix-epoch nanoseconds of the sidecar's ``start_time_utc``; 0 when absent or not ISO 8601."""
    if not start_time_utc:
        return 0
    try:
        when = datetime.fromisoformat(start_time_utc)
    except ValueError:
        return 0
    if when.tzinfo is None:
        return 0  # a time without a zone is not an instant; t_s alone is used
    return int(round(when.timestamp() * 1e6)) * 1000


def _log_times(t_s: np.ndarray, start_ns: int) -> np.ndarray:
    """``start_ns + round(t_s * 1e9)``, shifted so that no time is before the epoch (int64 ns)."""
    ns = start_ns + np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)
    if ns.size and ns.min() < 0:
        ns = ns - ns.min()
    return ns


class _File:
    """One MCAP file being written: channels registered on first use, written atomically."""

    def __init__(self, path: Path, columns: Sequence[str], metadata: dict[str, str]) -> None:
        self.path = path
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        self._tmp = Path(tmp)
        self._stream = os.fdopen(fd, "wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile="", library=f"ar-lfd-study {study.__version__} (mcap-python)")
        self._columns = tuple(columns)
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._writer.add_metadata("study", metadata)

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            name = TOPICS[topic]
            if topic == "/samples":
                schema = self._writer.register_schema(name, "jsonschema", _sample_schema(self._columns))
            else:
                schema = self._writer.register_schema(name, "protobuf", file_descriptor_set(_SCHEMA_CLASSES[name]))
            self._channels[topic] = self._writer.register_channel(topic, _TOPIC_ENCODING[topic], schema)
            self._sequence[topic] = 0
        return self._channels[topic]

    def add(self, topic: str, ns: int, message: Message | dict[str, Any]) -> None:
        channel = self._channel(topic)
        if isinstance(message, Message):
            data = message.SerializeToString()
        else:
            data = json.dumps(message, allow_nan=False).encode("utf-8")
        self._sequence[topic] += 1
        self._writer.add_message(
            channel_id=channel, log_time=int(ns), publish_time=int(ns), data=data, sequence=self._sequence[topic]
        )

    def close(self) -> Path:
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        os.chmod(self._tmp, 0o644)  # mkstemp makes it private; an export is meant to be shared
        self._tmp.replace(self.path)
        return self.path

    def abort(self) -> None:
        self._stream.close()
        self._tmp.unlink(missing_ok=True)


def _row_json(columns: Sequence[str], row: np.ndarray) -> dict[str, float | None]:
    return {c: (float(v) if math.isfinite(v) else None) for c, v in zip(columns, row)}


def _joints(table: DemoTable) -> np.ndarray | None:
    """``q1_rad .. q7_rad`` (n, 7) if the table has all seven, else None."""
    if not all(table.has(c) for c in JOINT_COLUMNS):
        return None
    return np.column_stack([table.column(c) for c in JOINT_COLUMNS])


def _quaternions(table: DemoTable) -> np.ndarray | None:
    if not all(table.has(c) for c in QUATERNION_COLUMNS):
        return None
    return np.column_stack([table.column(c) for c in QUATERNION_COLUMNS])


def _unit_or_none(q: np.ndarray) -> np.ndarray | None:
    """``q`` normalised if it is a finite non-zero quaternion, else None."""
    if not np.all(np.isfinite(q)):
        return None
    n = float(np.linalg.norm(q))
    return q / n if n > 1e-9 else None


def _ellipsoid(cov_mm2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 2-sigma ellipsoid of a (3, 3) covariance: (diameters (3,) in m, orientation quaternion w x y z)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov_mm2 + cov_mm2.T))
    if np.linalg.det(vecs) < 0:  # a rotation, not a reflection
        vecs[:, 0] = -vecs[:, 0]
    diameters_m = 2.0 * 2.0 * np.sqrt(np.clip(vals, 0.0, None)) * _MM
    return diameters_m, quaternion_from_matrix(vecs)


def _gmr_entities(gmr_path: Path, ns: int, frame_id: str, rel: str) -> list[SceneEntity]:
    """The learned trajectory as two entities: the mean X_d (line strip) and its 2-sigma tube."""
    t_s, mean_mm, cov_mm2 = read_trajectory_tsv(gmr_path)
    del t_s
    mean = SceneEntity(
        timestamp=_stamp(ns),
        frame_id=frame_id,
        id="gmr_mean",
        frame_locked=True,
        lines=[
            LinePrimitive(
                type=LinePrimitive.LINE_STRIP,
                pose=_pose((0.0, 0.0, 0.0)),
                thickness=3.0,
                scale_invariant=True,
                points=[Point3(x=p[0] * _MM, y=p[1] * _MM, z=p[2] * _MM) for p in mean_mm],
                color=Color(r=0.1, g=0.4, b=1.0, a=1.0),
            )
        ],
    )
    mean.metadata.add(key="source", value=rel)
    mean.metadata.add(key="points", value=str(len(mean_mm)))
    step = max(1, math.ceil(len(mean_mm) / _MAX_TUBE_ELLIPSOIDS))
    spheres = []
    for p, c in zip(mean_mm[::step], cov_mm2[::step]):
        size, q = _ellipsoid(c)
        spheres.append(
            SpherePrimitive(pose=_pose(p * _MM, q), size=_vec(size), color=Color(r=0.1, g=0.4, b=1.0, a=0.15))
        )
    tube = SceneEntity(
        timestamp=_stamp(ns), frame_id=frame_id, id="gmr_tube_2sigma", frame_locked=True, spheres=spheres
    )
    tube.metadata.add(key="source", value=rel)
    tube.metadata.add(key="every_nth_point", value=str(step))
    return [mean, tube]


def _rcm_entity(rcm_mm: Sequence[float], ns: int, frame_id: str) -> SceneEntity:
    p = np.asarray(rcm_mm, dtype=float) * _MM
    entity = SceneEntity(
        timestamp=_stamp(ns),
        frame_id=frame_id,
        id="rcm",
        frame_locked=True,
        spheres=[
            SpherePrimitive(pose=_pose(p), size=_vec([_RCM_SPHERE_M] * 3), color=Color(r=1.0, g=0.2, b=0.2, a=0.9))
        ],
        texts=[
            TextPrimitive(
                pose=_pose(p + np.array([0.0, 0.0, 0.015])),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                text="RCM",
            )
        ],
    )
    entity.metadata.add(key="rcm_mm", value=" ".join(f"{v:.3f}" for v in rcm_mm))
    return entity


def _log(ns: int, level: int, name: str, message: str) -> Log:
    return Log(timestamp=_stamp(ns), level=level, name=name, message=message)


def _orientation_owner(source_device: str | None) -> str | None:
    """Whose orientation ``qw qx qy qz`` is: ``flange`` (the robot, M1), ``stylus`` (the tracked probe)."""
    device = (source_device or "").lower()
    if device.startswith("kuka"):
        return "flange"
    if device.startswith(("polaris", "ndi", "aurora")):
        return "stylus"
    return None


def _static_transforms(
    out: _File,
    ns: int,
    *,
    calibration: CalibrationSet | None,
    has_tcp: bool,
    stylus: bool,
    tool_length_mm: float | None,
) -> list[str]:
    """Write the fixed transforms; returns the child frames written."""
    written = []
    if calibration is not None and calibration.tracker2base is not None:
        T = calibration.tracker2base.copy()
        T[:3, 3] *= _MM
        out.add("/tf_static", ns, _transform(ns, "base", "tracker", T))
        written.append("tracker")
    if (
        has_tcp
        and calibration is not None
        and calibration.hand_eye is not None
        and calibration.hand_eye.ref2tcp is not None
    ):
        T = calibration.hand_eye.ref2tcp.copy()
        T[:3, 3] *= _MM
        out.add("/tf_static", ns, _transform(ns, "tcp", "ref", T))
        written.append("ref")
    if stylus and calibration is not None and calibration.tip_in_stylus_mm is not None:
        T = np.eye(4)
        T[:3, 3] = calibration.tip_in_stylus_mm * _MM
        out.add("/tf_static", ns, _transform(ns, "stylus", "tip", T))
        written.append("tip")
    if has_tcp and tool_length_mm is not None and tool_length_mm > 0:
        T = np.eye(4)
        T[2, 3] = tool_length_mm * _MM
        out.add("/tf_static", ns, _transform(ns, "tcp", "instrument_tip", T))
        written.append("instrument_tip")
    return written


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _write_samples(
    out: _File,
    table: DemoTable,
    times: np.ndarray,
    frame_id: str,
    *,
    calibration: CalibrationSet | None,
    owner: str | None,
    velocities: np.ndarray | None = None,
) -> None:
    """The per-sample channels: /tip, /tf (tcp, stylus), /joint_states, /samples (and feasibility logs)."""
    points_m = table.points_mm * _MM
    valid = table.valid
    quats = _quaternions(table)
    joints = _joints(table)
    arm = LWR4()
    tip_in_stylus_m = (
        calibration.tip_in_stylus_mm * _MM
        if owner == "stylus" and calibration is not None and calibration.tip_in_stylus_mm is not None
        else None
    )
    feasible = table.column("feasible") if table.has("feasible") else None
    last_feasible: bool | None = None
    for i, ns in enumerate(times):
        ns = int(ns)
        flange = None
        if joints is not None and np.all(np.isfinite(joints[i])):
            flange = arm.flange_pose(joints[i])
            out.add("/tf", ns, _transform(ns, "base", "tcp", flange))
            js = JointStates(timestamp=_stamp(ns))
            for j, name in enumerate(JOINT_NAMES):
                state = JointState(name=name, position=float(joints[i, j]))
                if velocities is not None and math.isfinite(velocities[i, j]):
                    state.velocity = float(velocities[i, j])
                js.joints.append(state)
            out.add("/joint_states", ns, js)
        q = _unit_or_none(quats[i]) if quats is not None else None
        if q is None and flange is not None and owner != "stylus":
            q = np.asarray(quaternion_from_rotation(flange[:3, :3].tolist()))  # the shaft lies along the flange z axis
        if valid[i]:
            out.add(
                "/tip",
                ns,
                PoseInFrame(
                    timestamp=_stamp(ns),
                    frame_id=frame_id,
                    pose=_pose(points_m[i], q if q is not None else (1.0, 0.0, 0.0, 0.0)),
                ),
            )
            if tip_in_stylus_m is not None and q is not None:
                R = matrix_from_quaternion(q)
                stylus2frame = np.eye(4)
                stylus2frame[:3, :3] = R
                stylus2frame[:3, 3] = points_m[i] - R @ tip_in_stylus_m
                out.add("/tf", ns, _transform(ns, frame_id, "stylus", stylus2frame))
        if feasible is not None and math.isfinite(feasible[i]):
            now = bool(feasible[i] > 0.5)
            if now != last_feasible:
                t = float(table.t_s[i])
                out.add(
                    "/log",
                    ns,
                    _log(
                        ns,
                        Log.INFO if now else Log.WARNING,
                        "feasibility",
                        f"t = {t:.3f} s: the RCM-constrained configuration is {'feasible' if now else 'NOT feasible'}",
                    ),
                )
                last_feasible = now
        out.add("/samples", ns, _row_json(table.columns, table.data[i]))


def _metadata(pid: str, rel: str, kind: str, synthetic: bool | None, frame: str, **more: str) -> dict[str, str]:
    return {
        "participant_id": pid,
        "recording": rel,
        "kind": kind,
        "frame": frame,
        "synthetic": "yes" if synthetic else "no",
        "units": "positions m, joints rad, log_time ns from start_time_utc + t_s",
        "exported_by": f"ar-lfd-study {study.__version__} (study export mcap)",
        **more,
    }


def _export_demo(
    path: Path,
    out_path: Path,
    *,
    pid: str,
    modality: str,
    rel: str,
    calibration: CalibrationSet | None,
    gmr: tuple[Path, str] | None,
) -> Path:
    table = read_demo(path)
    side = table.sidecar
    if side is None:  # load_study only lists demos with a readable sidecar
        raise DataFormatError(f"{path}: sidecar missing or unreadable")
    frame_id = "tracker" if side.frame == "tracker" else "base"
    times = _log_times(table.t_s, _start_ns(side.start_time_utc))
    t0 = int(times[0]) if len(times) else 0
    owner = _orientation_owner(side.source_device)
    joints = _joints(table)
    tool_length = _number(side.extra.get("tool_length_mm")) if "tool_length_mm" in side.extra else None
    out = _File(
        out_path, table.columns, _metadata(pid, rel, "demonstration", side.synthetic, frame_id, modality=modality)
    )
    try:
        _static_transforms(
            out,
            t0,
            calibration=calibration,
            has_tcp=joints is not None,
            stylus=owner == "stylus",
            tool_length_mm=tool_length,
        )
        entities = _gmr_entities(gmr[0], t0, "base", gmr[1]) if gmr is not None else []
        if entities:
            out.add("/scene", t0, SceneUpdate(entities=entities))
        facts = [
            f"{pid} {modality} {path.stem}: {side.n_rows} rows at {side.rate_hz} Hz, {side.n_invalid or 0} invalid",
            f"device: {side.source_device or 'unknown'}",
            f"stop: {side.stop_reason or 'unknown'}",
        ]
        feas = side.extra.get("feasibility") if "feasibility" in side.extra else None
        if isinstance(feas, dict) and _number(feas.get("fraction_feasible")) is not None:
            facts.append(
                f"feasible {feas.get('n_feasible')}/{feas.get('n_evaluated')} samples "
                f"({100 * float(feas['fraction_feasible']):.1f} %)"
            )
        out.add("/log", t0, _log(t0, Log.INFO, "recording", "; ".join(facts)))
        _write_samples(out, table, times, frame_id, calibration=calibration, owner=owner)
        return out.close()
    except BaseException:
        out.abort()
        raise


def _run_verdict(side: RunSidecar) -> tuple[int, str]:
    """The run's feasibility verdict as a Log level and one line."""
    parts = []
    start = side.recording.extra.get("start_status") if "start_status" in side.recording.extra else None
    if isinstance(start, str):
        parts.append(f"start configuration: {start}")
    level = Log.INFO
    if side.completed is True:
        parts.append("completed")
    elif side.completed is False:
        parts.append(f"stopped early: {side.stopped_reason or 'no reason given'}")
        level = Log.WARNING
    if side.joint_limit_events:
        parts.append(f"joint limits reached: {', '.join(side.joint_limit_events)}")
        level = Log.WARNING
    if side.replay_check is not None and "ok" in side.replay_check:
        ok = side.replay_check["ok"] is True
        parts.append("replay check passed" if ok else "replay check FAILED")
        if not ok:
            level = Log.ERROR
    if side.e_tra_max_mm is not None:
        parts.append(f"e_tra max {side.e_tra_max_mm:.4f} mm")
    if side.e_rcm_max_mm is not None:
        parts.append(f"e_rcm max {side.e_rcm_max_mm:.4f} mm")
    form = None
    try:
        form = side.controller_form()
    except DataFormatError:
        pass
    if form:
        parts.append(f"controller: {form}")
    return level, "; ".join(parts) or "no verdict recorded in the run's sidecar"


def _export_run(
    path: Path,
    out_path: Path,
    *,
    pid: str,
    rel: str,
    root: Path,
    calibration: CalibrationSet | None,
    gmr_paths: dict[tuple[str, str], Path],
    modality: str | None,
) -> Path:
    run = read_run_table(path)
    table, side = run.table, run.sidecar
    rec = side.recording if side is not None else table.sidecar
    frame_id = "base"
    times = _log_times(table.t_s, _start_ns(rec.start_time_utc if rec is not None else None))
    t0 = int(times[0]) if len(times) else 0
    end = int(times[-1]) if len(times) else 0
    velocities = (
        np.column_stack([table.column(f"qd{j}_rad_s") for j in range(1, 8)])
        if all(table.has(f"qd{j}_rad_s") for j in range(1, 8))
        else None
    )
    gmr = None
    if side is not None and side.source and (root / side.source).is_file():
        gmr = (root / side.source, side.source)
    elif modality is not None and (pid, modality) in gmr_paths:
        g = gmr_paths[(pid, modality)]
        gmr = (g, str(g.relative_to(root)))
    synthetic = rec.synthetic if rec is not None else None
    out = _File(
        out_path,
        table.columns,
        _metadata(pid, rel, "reproduction", synthetic, frame_id, modality=modality or "unknown"),
    )
    try:
        _static_transforms(
            out,
            t0,
            calibration=calibration,
            has_tcp=_joints(table) is not None,
            stylus=False,
            tool_length_mm=side.tool_length_mm if side is not None else None,
        )
        entities = _gmr_entities(gmr[0], t0, frame_id, gmr[1]) if gmr is not None else []
        if side is not None:
            entities.append(_rcm_entity(side.rcm_mm, t0, frame_id))
        if entities:
            out.add("/scene", t0, SceneUpdate(entities=entities))
        if side is not None:
            out.add(
                "/log",
                t0,
                _log(
                    t0,
                    Log.INFO,
                    "run",
                    f"{pid} {path.stem}: reproduction of {side.source or '?'} "
                    f"({side.target}), RCM at {' '.join(f'{v:.1f}' for v in side.rcm_mm)} mm in {{B}}",
                ),
            )
        _write_samples(out, table, times, frame_id, calibration=calibration, owner="flange", velocities=velocities)
        if side is not None:
            level, verdict = _run_verdict(side)
            out.add("/log", end, _log(end, level, "verdict", verdict))
        return out.close()
    except BaseException:
        out.abort()
        raise


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def _participants(data_participants: dict[str, Any], participant: str | None) -> Iterator[str]:
    for pid in sorted(data_participants):
        if participant is None or pid == participant:
            yield pid


def export_study_mcap(data_dir: str | Path, out_dir: str | Path, *, participant: str | None = None) -> McapExport:
    """Write one ``.mcap`` per usable demonstration and reproduction run; say what was left out.

    Parameters
    ----------
    data_dir : path-like
        The data root, or the folder ``study demo --out`` wrote.
    out_dir : path-like
        Folder for the files (created); not inside the data root.  Existing files of the same name
        are replaced (each file is written to a temporary name and renamed when complete).
    participant : str, optional
        Only this participant (``sub-01``); they must be enrolled and consenting.

    Returns
    -------
    McapExport

    Raises
    ------
    StudyError
        ``out_dir`` lies inside the data root, cannot be created, or ``participant`` did not consent.
    DataFormatError
        No registry, or ``participant`` is not listed (or their row is malformed).
    """
    root = find_data_root(data_dir)
    out_dir = Path(out_dir)
    if _inside(out_dir, root):
        raise StudyError(f"{out_dir}: inside the data root {root}; exports are written beside the data, never into it")
    if participant is not None:
        consented_participant(root, participant)  # not listed or no consent: refused with the reason
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StudyError(f"{out_dir}: cannot create the folder ({exc.strerror or exc}); nothing was written") from None
    data = load_study(root)  # the report's checks: consent, cut, unreadable and discarded recordings
    result = McapExport(skipped=[s for s in data.skipped if participant is None or s.what.startswith(participant)])
    for pid in _participants(data.participants, participant):
        consented_participant(root, pid)
        calibration = data.calibration.get(pid)
        for demo in sorted((d for d in data.demos if d.participant_id == pid), key=lambda d: (d.modality, d.demo)):
            gmr = data.gmr_paths.get((pid, demo.modality))
            name = f"{pid}_{demo.modality}_demo-{demo.demo}.mcap"
            try:
                written = _export_demo(
                    demo.path,
                    out_dir / name,
                    pid=pid,
                    modality=demo.modality,
                    rel=data.rel(demo.path),
                    calibration=calibration,
                    gmr=(gmr, data.rel(gmr)) if gmr is not None else None,
                )
            except (DataFormatError, ValueError) as exc:
                result.skipped.append(Skipped(data.rel(demo.path), f"not exported: {exc}"))
                continue
            except OSError as exc:
                raise StudyError(f"{out_dir / name}: cannot write ({exc.strerror or exc})") from None
            log.info("wrote %s", written)
            result.paths.append(written)
        # the reproductions, then the shared-control condition's adapted runs (the trajectory learned in learned_from)
        runs = [(r.path, f"{pid}_run-{r.run}.mcap", r.modality) for r in data.runs if r.participant_id == pid]
        runs.sort(key=lambda item: item[1])
        runs += [
            (a.path, f"{pid}_{a.condition}_run-{a.run}.mcap", a.learned_from)
            for a in sorted(data.adapted_runs, key=lambda a: (a.condition, a.run))
            if a.participant_id == pid
        ]
        for path, name, modality in runs:
            try:
                written = _export_run(
                    path,
                    out_dir / name,
                    pid=pid,
                    rel=data.rel(path),
                    root=root,
                    calibration=calibration,
                    gmr_paths=data.gmr_paths,
                    modality=modality,
                )
            except (DataFormatError, ValueError) as exc:
                result.skipped.append(Skipped(data.rel(path), f"not exported: {exc}"))
                continue
            except OSError as exc:
                raise StudyError(f"{out_dir / name}: cannot write ({exc.strerror or exc})") from None
            log.info("wrote %s", written)
            result.paths.append(written)
    for s in result.skipped:
        log.info("not exported: %s: %s", s.what, s.reason)
    return result


def export_mcap(data_dir: str | Path, out_dir: str | Path, *, participant: str | None = None) -> list[Path]:
    """The ``.mcap`` files of a study (see :func:`export_study_mcap`, which also lists what was left out)."""
    return export_study_mcap(data_dir, out_dir, participant=participant).paths
