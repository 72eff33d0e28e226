"""Reproduction run files: ``reproduction/run-<k>.tsv`` and its ``run-<k>.json`` sidecar.

Layout in ``docs/data-format.md``: ``t_s x_mm y_mm z_mm`` (executed tip in {B}), ``xd_mm yd_mm
zd_mm`` (desired), ``e_tra_mm e_rcm_mm``, ``ax ay az`` (unit shaft direction), ``q1_rad .. q7_rad``;
this writer adds ``qd1_rad_s .. qd7_rad_s`` (commanded joint velocities) and ``saturated`` (1 if the
command was scaled to the velocity limits), which readers that do not know them ignore.

The controller runs at 1 kHz; ``decimate`` keeps every n-th sample in the file, while the maxima
in the sidecar are always those of the full-rate run.

The sidecar is a demo sidecar (:class:`study.data.DemoSidecar`, written by the same
:class:`study.data.DemoWriter`) plus the run's own keys (:class:`RunSidecar`).  One reader,
:func:`read_run_table`, serves the robot code (:func:`read_run`) and the analysis.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from study.data.demo import (
    JOINT_COLUMNS,
    SIDECAR_REQUIRED_KEYS,
    DemoSidecar,
    DemoTable,
    read_demo,
    sidecar_path,
    utc_now_iso,
    write_demo,
)
from study.data.jsonio import read_json, to_jsonable, write_json_atomic
from study.data.layout import next_number, numbered_files
from study.data.records import (
    check_object,
    optional_bool,
    optional_int,
    optional_number,
    optional_object,
    optional_str,
    optional_vector,
    ordered_json,
)
from study.errors import DataFormatError
from study.robot.control import SECONDARY_FORMS, ControllerSettings, ExecutionModel, ReproductionRun
from study.robot.kinematics import LWR4
from study.robot.shared import SharedRun, ViaPointRecord

__all__ = [
    "RUN_COLUMNS",
    "RUN_KEYS",
    "RUN_REQUIRED_KEYS",
    "SHARED_COLUMNS",
    "RunSidecar",
    "RunTable",
    "next_run_number",
    "read_run",
    "read_run_sidecar",
    "read_run_table",
    "run_files",
    "run_path",
    "update_run_sidecar",
    "write_run",
]

VELOCITY_COLUMNS = tuple(f"qd{i}_rad_s" for i in range(1, 8))
RUN_COLUMNS = (
    ("t_s", "x_mm", "y_mm", "z_mm", "xd_mm", "yd_mm", "zd_mm", "e_tra_mm", "e_rcm_mm", "ax", "ay", "az")
    + JOINT_COLUMNS
    + VELOCITY_COLUMNS
    + ("saturated",)
)
#: The extra columns of an adapted (shared-control) run, after :data:`RUN_COLUMNS` (docs/data-format.md).
SHARED_COLUMNS = ("phase_s", "rate", "learned_x_mm", "learned_y_mm", "learned_z_mm", "learned_mahalanobis")
#: The run's own sidecar keys with a typed attribute in :class:`RunSidecar` (``docs/data-format.md``).
RUN_KEYS = (
    "kind",
    "target",
    "rcm_mm",
    "source",
    "tool_length_mm",
    "controller",
    "execution_model",
    "control_period_s",
    "record_period_s",
    "decimate",
    "e_tra_max_mm",
    "e_rcm_max_mm",
    "completed",
    "stopped_reason",
    "joint_limit_events",
    "replay_check",
    "replay",
    "learned_from",
    "shared_control",
)
#: What :func:`write_run` always writes, so every run sidecar has it.
RUN_REQUIRED_KEYS = ("target", "rcm_mm")
_DEFAULT_TOOL_LENGTH_MM = 300.0


@dataclass(frozen=True)
class RunSidecar:
    """The JSON sidecar of a ``run-<k>.tsv``, format version 1.

    Attributes
    ----------
    recording : DemoSidecar
        The keys every TSV sidecar has (``columns``, ``clean_stop``, ``n_rows``, ``synthetic``,
        ``modality``, ``participant_id``, ``frame``, ...); its ``extra`` holds the run's other keys
        (``start_q_rad``, ``n_steps``, ``e_tra_rms_mm``, ``written_utc``, ``protocol``,
        ``home_deg``, ...), verbatim.
    target : str
        ``simulation`` (what the robot did over FRI goes to ``run-<k>-fri.json``).
    rcm_mm : tuple of 3 float
        P_rcm in {B}, mm.
    kind : str or None
        ``reproduction``.
    source : str or None
        The learned trajectory (``sub-<id>/<modality>/gmr.tsv``, relative to the data root).
    tool_length_mm : float or None
        Shaft length the run was computed with (mm).
    controller : dict or None
        :meth:`ControllerSettings.to_json <study.robot.control.ControllerSettings.to_json>`: the
        null-space form (``secondary``, ``equation``), ``law``, the gains and limits.  Read the form
        with :meth:`controller_form`.
    execution_model : dict or None
        :meth:`ExecutionModel.to_json <study.robot.control.ExecutionModel.to_json>`: what executed
        the command (the simulated arm's delay, servo lag and limits); None in runs written before
        it was recorded.  Its one-line ``description``: :meth:`execution_description`.
    control_period_s, record_period_s : float or None
        Control period and the period of the rows in the TSV (s).
    decimate : int or None
        Every how many control steps a row was written.
    e_tra_max_mm, e_rcm_max_mm : float or None
        Maxima of e_tra and e_rcm (eq. (17)) at the full control rate (mm).
    completed : bool or None
    stopped_reason : str or None
        Why the run stopped early; None if it completed.
    joint_limit_events : list of str or None
    replay_check : dict or None
        The PyBullet replay check (:func:`study.sim.scene_reproduce`).
    replay : str or None
        The replay video, relative to the run's folder.
    learned_from : str or None
        An adapted run: the modality whose ``gmr.tsv`` was adapted (``M2``).
    shared_control : dict or None
        An adapted run: the ``shared_control`` object (condition, gmr, correlation_time_s,
        min_lead_s, blend_s, hold_ramp_s, via_points, holds, n_accepted, n_refused).
    key_order : tuple of str
        The keys in the order of the file read.
    """

    recording: DemoSidecar
    target: str
    rcm_mm: tuple[float, float, float]
    kind: str | None = None
    source: str | None = None
    tool_length_mm: float | None = None
    controller: Mapping[str, Any] | None = None
    execution_model: Mapping[str, Any] | None = None
    control_period_s: float | None = None
    record_period_s: float | None = None
    decimate: int | None = None
    e_tra_max_mm: float | None = None
    e_rcm_max_mm: float | None = None
    completed: bool | None = None
    stopped_reason: str | None = None
    joint_limit_events: tuple[str, ...] | None = None
    replay_check: Mapping[str, Any] | None = None
    replay: str | None = None
    learned_from: str | None = None
    shared_control: Mapping[str, Any] | None = None
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)
    where: str = field(default="", repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Any, where: str) -> RunSidecar:
        """Take a run sidecar's JSON object apart.

        Raises
        ------
        DataFormatError
            Naming ``where`` and the key: a required key (demo or run) missing, or a value of the
            wrong type.
        """
        obj = check_object(data, where, "a reproduction run sidecar")
        recording = DemoSidecar.from_json({k: v for k, v in obj.items() if k not in RUN_KEYS}, where)
        fields = _run_fields(obj, where)
        return cls(recording=recording, **fields, key_order=tuple(obj), where=where)

    def controller_form(self) -> str | None:
        """The null-space form the run was computed with (``controller.secondary``).

        Returns
        -------
        str or None
            ``"paper"`` (eq. (15) as printed) or ``"priority"`` (task priority); None when the
            sidecar has no ``controller`` or it has no ``secondary`` (runs written without it).

        Raises
        ------
        DataFormatError
            ``secondary`` is there but is not one of the forms (file and key named).
        """
        if self.controller is None or "secondary" not in self.controller:
            return None
        form = self.controller["secondary"]
        if not isinstance(form, str) or form not in SECONDARY_FORMS:
            raise DataFormatError(
                f"{self.where}: key 'controller.secondary' is {form!r}, expected one of {', '.join(SECONDARY_FORMS)}"
            )
        return form

    def execution_description(self) -> str | None:
        """The one-line description of what executed the run (``execution_model.description``).

        Returns
        -------
        str or None
            None when the sidecar has no ``execution_model`` (runs written before it was recorded)
            or it has no ``description``.

        Raises
        ------
        DataFormatError
            ``description`` is there but is not a string (file and key named).
        """
        if self.execution_model is None or "description" not in self.execution_model:
            return None
        text = self.execution_model["description"]
        if not isinstance(text, str):
            raise DataFormatError(f"{self.where}: key 'execution_model.description' is {text!r}, expected a string")
        return text

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this sidecar (the same keys, values and order as the file read)."""
        values: dict[str, Any] = {key: getattr(self, key) for key in RUN_KEYS}
        values["rcm_mm"] = list(self.rcm_mm)
        if self.joint_limit_events is not None:
            values["joint_limit_events"] = list(self.joint_limit_events)
        return ordered_json(values, RUN_REQUIRED_KEYS + SIDECAR_REQUIRED_KEYS, self.recording.to_json(), self.key_order)


def _run_fields(obj: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The typed run keys of a sidecar object (shared by the writer's check and the reader)."""
    rcm = optional_vector(obj, "rcm_mm", where, 3, required=True)
    events = obj.get("joint_limit_events")
    if events is not None and (
        not isinstance(events, Sequence) or isinstance(events, str) or not all(isinstance(e, str) for e in events)
    ):
        raise DataFormatError(f"{where}: key 'joint_limit_events' is {events!r}, expected a list of strings")
    return {
        "target": optional_str(obj, "target", where, required=True),
        "rcm_mm": rcm,
        "kind": optional_str(obj, "kind", where),
        "source": optional_str(obj, "source", where),
        "tool_length_mm": optional_number(obj, "tool_length_mm", where),
        "controller": optional_object(obj, "controller", where),
        "execution_model": optional_object(obj, "execution_model", where),
        "control_period_s": optional_number(obj, "control_period_s", where),
        "record_period_s": optional_number(obj, "record_period_s", where),
        "decimate": optional_int(obj, "decimate", where),
        "e_tra_max_mm": optional_number(obj, "e_tra_max_mm", where),
        "e_rcm_max_mm": optional_number(obj, "e_rcm_max_mm", where),
        "completed": optional_bool(obj, "completed", where),
        "stopped_reason": optional_str(obj, "stopped_reason", where),
        "joint_limit_events": None if events is None else tuple(events),
        "replay_check": optional_object(obj, "replay_check", where),
        "replay": optional_str(obj, "replay", where),
        "learned_from": optional_str(obj, "learned_from", where),
        "shared_control": _shared_control(obj, where),
    }


def _shared_control(obj: Mapping[str, Any], where: str) -> Mapping[str, Any] | None:
    """The ``shared_control`` object, its lists checked (``via_points`` and ``holds`` are lists of objects)."""
    shared = optional_object(obj, "shared_control", where)
    if shared is None:
        return None
    for key in ("via_points", "holds"):
        items = shared.get(key, [])
        if not isinstance(items, list) or not all(isinstance(v, Mapping) for v in items):
            raise DataFormatError(f"{where}: key 'shared_control.{key}' is {items!r}, expected a list of objects")
    for i, vp in enumerate(shared.get("via_points", [])):
        for key in ("seq", "t_s", "point_mm", "accepted"):
            if key not in vp:
                raise DataFormatError(f"{where}: 'shared_control.via_points[{i}]' has no key {key!r}")
    return shared


def read_run_sidecar(path: str | Path) -> RunSidecar:
    """Read ``run-<k>.json`` (pass the ``.tsv`` or the ``.json``).

    Raises
    ------
    DataFormatError
        The file is missing or not JSON, or (naming the file and the key) not a format-1 run sidecar.
    """
    side = sidecar_path(path)
    return RunSidecar.from_json(read_json(side), str(side))


def update_run_sidecar(path: str | Path, **changes: Any) -> RunSidecar:
    """Change keys of a run's sidecar on disk (e.g. ``replay_check`` and ``replay`` once the replay
    has been checked) and return the new record; checked as :func:`read_run_sidecar` reads it.

    Raises
    ------
    DataFormatError
        If the sidecar on disk is not a format-1 run sidecar, or a change has the wrong type (file and
        key named; nothing is written then).
    """
    side = sidecar_path(path)
    content = {**read_run_sidecar(side).to_json(), **to_jsonable(changes)}
    record = RunSidecar.from_json(content, str(side))
    write_json_atomic(side, record.to_json())
    return record


@dataclass(frozen=True, eq=False)
class RunTable:
    """A reproduction run as read from disk, columns as they are.

    Attributes
    ----------
    table : DemoTable
        The TSV (every complete row before a fault) and the raw sidecar.
    sidecar : RunSidecar or None
        The typed sidecar; None if it is missing or not a format-1 run sidecar (``problems`` says why).
    problems : tuple of str
        What is wrong with the sidecar, one message each (file and key named).
    """

    table: DemoTable
    sidecar: RunSidecar | None
    problems: tuple[str, ...] = ()

    @property
    def path(self) -> Path:
        return self.table.path

    def columns_mm(self, names: Sequence[str]) -> np.ndarray | None:
        """The columns ``names`` side by side, shape (n, len(names)); None if one is absent."""
        if not all(self.table.has(c) for c in names):
            return None
        return np.column_stack([self.table.column(c) for c in names]).reshape(len(self.table.data), len(names))


def read_run_table(path: str | Path, *, strict: bool = False) -> RunTable:
    """Read a run TSV and its sidecar; the one reader of run files.

    Parameters
    ----------
    path : path-like
        ``.../reproduction/run-<k>.tsv``.
    strict : bool
        As for :func:`study.data.read_demo`: a corrupt row raises instead of ending the table.

    Raises
    ------
    DataFormatError
        If the TSV is missing, empty or lacks ``t_s x_mm y_mm z_mm`` (a bad sidecar is reported in
        ``problems`` instead, so the rows stay usable).
    """
    table = read_demo(path, strict=strict)
    problems = list(table.problems)
    sidecar = None
    if table.meta is not None and table.sidecar is not None:
        try:
            sidecar = RunSidecar.from_json(table.meta, str(sidecar_path(table.path)))
        except DataFormatError as exc:
            problems.append(str(exc))
    return RunTable(table=table, sidecar=sidecar, problems=tuple(problems))


def run_path(reproduction_dir: str | Path, k: int) -> Path:
    """``<dir>/run-<k>.tsv`` (k counts from 1)."""
    if k < 1:
        raise ValueError(f"run number must be >= 1, got {k}")
    return Path(reproduction_dir) / f"run-{k}.tsv"


def run_files(reproduction_dir: str | Path) -> list[tuple[int, Path]]:
    """The ``run-<k>.tsv`` files of a ``reproduction/`` folder, as ``(k, path)`` sorted by k."""
    return numbered_files(reproduction_dir, "run")


def next_run_number(reproduction_dir: str | Path) -> int:
    """The number of the next run in ``reproduction_dir`` (after the highest on disk; 1 if none)."""
    return next_number(k for k, _ in run_files(reproduction_dir))


def write_run(run: ReproductionRun, path: str | Path, meta: dict[str, Any] | None = None, *, decimate: int = 1) -> Path:
    """Write a reproduction run (TSV + JSON sidecar); never overwrites.

    Parameters
    ----------
    run : ReproductionRun
    path : path-like
        ``.../reproduction/run-<k>.tsv``.
    meta : dict, optional
        Extra sidecar keys: ``source`` (the learned trajectory, relative to the data root),
        ``participant_id``, ``modality``, ... ``target`` defaults to ``"simulation"``.
    decimate : int
        Keep every ``decimate``-th control sample (and always the last one).

    A :class:`~study.robot.shared.SharedRun` adds the :data:`SHARED_COLUMNS` and the sidecar keys
    ``modality`` (its condition), ``learned_from`` (``M2``; ``meta`` may say otherwise) and
    ``shared_control`` (docs/data-format.md).

    Raises
    ------
    DataFormatError
        If the file exists already (runs are never overwritten), or ``meta`` gives a documented
        key a value of the wrong type (the message names it).
    """
    if decimate < 1:
        raise ValueError(f"decimate must be >= 1, got {decimate}")
    n = len(run.t_s)
    idx = np.arange(0, n, decimate)
    if n and idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    columns = RUN_COLUMNS
    shared_rows: list[np.ndarray] = []
    if isinstance(run, SharedRun):
        columns = RUN_COLUMNS + SHARED_COLUMNS
        shared_rows = [run.phase_s[idx], run.rate[idx], run.learned_mm[idx], run.learned_mahalanobis[idx]]
    rows = np.column_stack(
        [
            run.t_s[idx],
            run.tip_mm[idx],
            run.desired_mm[idx],
            run.e_tra_mm[idx],
            run.e_rcm_mm[idx],
            run.axis[idx],
            run.q[idx],
            run.qd[idx],
            run.saturated[idx].astype(float),
            *shared_rows,
        ]
    )
    side: dict[str, Any] = {
        "kind": "reproduction",
        "target": "simulation",
        "frame": "base",
        "rcm_mm": run.rcm_mm,
        "tool_length_mm": run.tool_length_m * 1000.0,
        "controller": run.settings.to_json(),
        "execution_model": ExecutionModel.simulated(
            run.settings, LWR4(run.tool_length_m).velocity_limits_rad_s
        ).to_json(),
        "control_period_s": run.settings.period_s,
        "record_period_s": run.settings.period_s * decimate,
        "decimate": decimate,
        "start_q_rad": run.start.q if run.start is not None else (run.q[0] if n else None),
        "start_status": run.start.status.value if run.start is not None else None,
        **run.summary(),
        "written_utc": utc_now_iso(),
    }
    if isinstance(run, SharedRun):
        side["modality"] = run.shared.get("condition", "M3")
        side["learned_from"] = "M2"
        side["shared_control"] = run.shared
    side.update(meta or {})
    where = str(sidecar_path(path))
    _run_fields(to_jsonable(side), where)  # the run keys, checked as the reader reads them
    write_demo(path, columns, rows, side)  # the demo keys: DemoWriter writes a DemoSidecar
    return Path(path)


def read_run(path: str | Path) -> ReproductionRun:
    """Read a run written by :func:`write_run` (or any TSV with the documented columns).

    An adapted run (the :data:`SHARED_COLUMNS` present) comes back as a
    :class:`~study.robot.shared.SharedRun` with its via-points and holds from the sidecar.

    A missing or malformed sidecar leaves the RCM point NaN and the controller settings and tool
    length at their defaults (the sidecar as read, if any, is in ``meta``).

    Raises
    ------
    DataFormatError
        Missing file, a required column is absent (the message names it), or the sidecar's
        ``controller`` settings are invalid.
    """
    run_table = read_run_table(path)
    table = run_table.table
    needed = ("xd_mm", "yd_mm", "zd_mm", "e_tra_mm", "e_rcm_mm", "ax", "ay", "az") + JOINT_COLUMNS
    missing = [c for c in needed if not table.has(c)]
    if missing:
        raise DataFormatError(f"{table.path}: not a reproduction run: missing column(s) {', '.join(missing)}")
    meta = dict(table.meta or {})
    if table.fault:
        meta["read_fault"] = table.fault

    def cols(names: tuple[str, ...]) -> np.ndarray:
        return np.column_stack([table.column(c) for c in names])

    n = len(table.data)
    qd = cols(VELOCITY_COLUMNS) if all(table.has(c) for c in VELOCITY_COLUMNS) else np.full((n, 7), np.nan)
    saturated = table.column("saturated") > 0.5 if table.has("saturated") else np.zeros(n, dtype=bool)
    side = run_table.sidecar
    settings = ControllerSettings()
    if side is not None and side.controller is not None:
        known = {k: v for k, v in side.controller.items() if k in ControllerSettings.__dataclass_fields__}
        if "depth_range_m" in known:
            known["depth_range_m"] = tuple(known["depth_range_m"])
        try:
            settings = ControllerSettings(**known)
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{table.path}: sidecar 'controller' settings are invalid: {exc}") from None
    rcm = np.asarray(side.rcm_mm if side is not None else [np.nan] * 3, dtype=float)
    tool_length_mm = (
        side.tool_length_mm if side is not None and side.tool_length_mm is not None else _DEFAULT_TOOL_LENGTH_MM
    )
    common = dict(
        t_s=table.t_s,
        q=cols(JOINT_COLUMNS),
        qd=qd,
        tip_mm=table.points_mm,
        axis=cols(("ax", "ay", "az")),
        desired_mm=cols(("xd_mm", "yd_mm", "zd_mm")),
        e_tra_mm=table.column("e_tra_mm"),
        e_rcm_mm=table.column("e_rcm_mm"),
        rcm_mm=rcm,
        start=None,
        saturated=saturated,
        limit_events=list(side.joint_limit_events or []) if side is not None else [],
        stopped_reason=side.stopped_reason if side is not None else None,
        settings=settings,
        tool_length_m=float(tool_length_mm) / 1000.0,
        meta=meta,
    )
    if not all(table.has(c) for c in SHARED_COLUMNS):
        return ReproductionRun(**common)
    shared = dict(side.shared_control) if side is not None and side.shared_control is not None else {}
    records = [
        ViaPointRecord(
            seq=int(v["seq"]),
            added_at_s=float(v.get("added_at_s", float("nan"))),
            t_s=float(v["t_s"]),
            point_mm=tuple(float(x) for x in v["point_mm"]),  # type: ignore[arg-type]
            sd_mm=float(v.get("sd_mm", float("nan"))),
            source=str(v.get("source", "")),
            accepted=bool(v["accepted"]),
            reason=v.get("reason"),
            undone_at_s=v.get("undone_at_s"),
        )
        for v in shared.get("via_points", [])
    ]
    return SharedRun(
        **common,
        phase_s=table.column("phase_s"),
        rate=table.column("rate"),
        learned_mm=cols(("learned_x_mm", "learned_y_mm", "learned_z_mm")),
        learned_mahalanobis=table.column("learned_mahalanobis"),
        via_points=records,
        holds=[dict(h) for h in shared.get("holds", [])],
        shared=shared,
    )
