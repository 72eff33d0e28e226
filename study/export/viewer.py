"""A study's recordings in the Rerun viewer (``study view``), or as an ``.rrd`` file.

What is logged, all in the robot base frame {B}, millimetres (``docs/data-format.md``, section
"Rerun viewer", has the whole entity tree):

* ``/phantom/contour``: the protocol's reference contour (static);
* per usable demonstration ``/<sub>/<modality>/demo-<k>/``: ``path`` (static line strips, one per
  run of consecutive valid samples), ``tip`` (one row per TSV row; **no point** on an invalid
  sample, never an interpolated one), ``valid`` (1/0 per TSV row) and ``speed`` (mm/s, one row per
  segment whose two samples are valid, at the later sample's time);
* per learned trajectory ``/<sub>/<modality>/gmr/``: ``mean`` (static line strip) and ``tube`` (one
  ellipsoid of 2 standard deviations per time step of ``gmr.tsv``, axes from the covariance);
* per reproduction run ``/<sub>/reproduction/run-<k>/``: ``rcm`` (static), ``path`` and
  ``desired_path`` (static), ``tip``, ``arm`` (the LWR 4+ links from the base through A1..A7, and
  the instrument from the flange to its tip, by forward kinematics of the row's joints), ``speed``,
  ``e_tra`` and ``e_rcm`` (mm, eq. (17));
* ``/notes``: a text document naming the protocol the contour came from and every file skipped.

Time: every row is on two timelines, ``t_s`` (seconds since the start of its own recording, shared
by all recordings so that they overlay in the plots) and one named after the recording
(``sub-01/M1/demo-3``): choosing that timeline in the viewer plays that recording alone.

Only enrolled participants who consented, and only complete recordings, are logged:
:func:`analysis.dataset.load_study` makes those checks, and what it skipped is in ``/notes``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from analysis.dataset import StudyData, load_study
from analysis.metrics import rcm_error, tracking_error, valid_segments
from study.data import JOINT_COLUMNS, read_demo
from study.data.layout import session_log_path
from study.errors import DataFormatError, ProtocolError, StudyError
from study.learning.store import read_trajectory_tsv
from study.protocol import Protocol, default_protocol_path, load_protocol
from study.robot.kinematics import LWR4
from study.robot.runfile import read_run_table
from study.session.log import read_session_log

__all__ = [
    "APPLICATION_ID",
    "COMMON_TIMELINE",
    "ViewSummary",
    "find_study_protocol",
    "log_study",
    "study_blueprint",
    "view",
]

log = logging.getLogger(__name__)

APPLICATION_ID = "ar_lfd_study"
#: the timeline every recording shares: seconds since the start of that recording
COMMON_TIMELINE = "t_s"
#: the GMR tube's half-axes, in standard deviations
TUBE_SIGMA = 2.0

_MODALITY_COLOURS = {"M1": (31, 119, 180), "M2": (255, 127, 14)}
_OTHER_COLOURS = ((44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194))
_CONTOUR_COLOUR = (90, 90, 90)
_GMR_COLOUR = (30, 170, 90)
_TUBE_COLOUR = (30, 170, 90, 90)
_RUN_COLOUR = (214, 39, 40)
_DESIRED_COLOUR = (160, 160, 160)
_LINK_COLOUR = (200, 200, 200)
_SHAFT_COLOUR = (40, 40, 40)
_RCM_COLOUR = (230, 0, 230)


@dataclass
class ViewSummary:
    """What :func:`log_study` logged, and what it left out.

    Attributes
    ----------
    root : Path
        The data root.
    participants : list of str
        The participants logged.
    recordings : list of str
        Every recording logged, as its timeline name (``sub-01/M1/demo-1``, ``sub-01/reproduction/run-2``).
    series : dict of str to list of str
        The entity paths of the time series, by kind: ``speed``, ``valid``, ``e_tra``, ``e_rcm``.
    skipped : list of str
        ``"<file>: <reason>"`` for each file or participant left out.
    notes : list of str
        Other remarks (the protocol used, a run without joints, ...).
    protocol_source : str
        Which protocol file the contour came from and how it was found.
    """

    root: Path
    participants: list[str] = field(default_factory=list)
    recordings: list[str] = field(default_factory=list)
    series: dict[str, list[str]] = field(default_factory=lambda: {"speed": [], "valid": [], "e_tra": [], "e_rcm": []})
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    protocol_source: str = ""


def _colour(modality: str, order: list[str]) -> tuple[int, int, int]:
    """M1 blue, M2 orange, any other modality a colour of its own (by its place in ``order``)."""
    if modality in _MODALITY_COLOURS:
        return _MODALITY_COLOURS[modality]
    return _OTHER_COLOURS[order.index(modality) % len(_OTHER_COLOURS)]


def find_study_protocol(root: Path, participants: list[str]) -> tuple[Protocol, str]:
    """The protocol a study was run with, and a sentence saying how it was found.

    The data root names its protocol only in each session log: the ``session_started`` record of
    ``sub-<id>/session.jsonl`` holds ``protocol`` (its name) and ``protocol_file`` (the file's name,
    not its path).  That file is looked for in the data root, beside it, and among the protocols
    shipped with the platform; it is used if it loads and carries the recorded name.  Otherwise the
    shipped default protocol is used, and the sentence says so.

    Parameters
    ----------
    root : Path
        The data root.
    participants : list of str
        Whose session logs to read, in order; the first that names a protocol decides.
    """
    default = default_protocol_path()
    for pid in participants:
        path = session_log_path(root, pid)
        if not path.is_file():
            continue
        try:
            records, _ = read_session_log(path)
        except DataFormatError:
            continue
        started = next((r for r in records if r.get("event") == "session_started"), None)
        if started is None or not isinstance(started.get("protocol_file"), str):
            continue
        name, wanted = Path(started["protocol_file"]).name, started.get("protocol")
        for folder in (root, root.parent, default.parent):
            candidate = folder / name
            if not candidate.is_file():
                continue
            try:
                proto = load_protocol(candidate)
            except ProtocolError as exc:
                log.info("protocol %s named by %s cannot be read: %s", candidate, path, exc)
                continue
            if wanted is None or proto.name == wanted:
                return proto, f"{candidate} (named by {pid}/session.jsonl: protocol {wanted!r}, file {name!r})"
        proto = load_protocol(default)
        return proto, (
            f"{default} (the shipped default protocol, {proto.name!r}): {pid}/session.jsonl names protocol "
            f"{wanted!r} in file {name!r}, which is not in the data root, beside it or among the shipped protocols"
        )
    proto = load_protocol(default)
    return proto, f"{default} (the shipped default protocol, {proto.name!r}): no session log names a protocol"


def _times(name: str, t_s: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(COMMON_TIMELINE, duration=t_s), rr.TimeColumn(name, duration=t_s)]


def _strips(points_mm: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    """The runs of consecutive samples where ``ok`` holds, each as a (m, 3) strip (m >= 2)."""
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [points_mm[a:b] for a, b in zip(starts, stops) if b - a >= 2]


def _log_tip(
    rec: rr.RecordingStream,
    entity: str,
    name: str,
    t_s: np.ndarray,
    points_mm: np.ndarray,
    ok: np.ndarray,
    colour: tuple[int, ...],
    radius_mm: float,
) -> None:
    """One row per sample: a point where ``ok``, no point (an empty row) elsewhere; style logged once."""
    rec.log(entity, rr.Points3D.from_fields(colors=[colour], radii=[radius_mm]), static=True)
    rec.send_columns(
        entity,
        indexes=_times(name, t_s),
        columns=rr.Points3D.columns(positions=points_mm[ok]).partition(ok.astype(int)),
    )


def _log_series(rec: rr.RecordingStream, entity: str, name: str, t_s: np.ndarray, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=_times(name, t_s), columns=rr.Scalars.columns(scalars=values))


def _speed(t_s: np.ndarray, points_mm: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed (mm/s) over each segment whose two samples are valid, at the later sample's time.

    The segments are those eq. (16) counts (:func:`analysis.metrics.valid_segments`); a segment of
    zero duration has no speed.
    """
    seg = valid_segments(len(t_s), ok, points_mm)
    dt = np.diff(t_s)
    seg &= dt > 0
    step = np.linalg.norm(np.diff(points_mm, axis=0), axis=1)
    idx = np.flatnonzero(seg)
    return t_s[idx + 1], step[idx] / dt[idx]


def _log_demos(rec: rr.RecordingStream, study: StudyData, pids: set[str], summary: ViewSummary) -> None:
    order = list(study.modalities)
    for d in study.demos:
        if d.participant_id not in pids:
            continue
        table = read_demo(d.path)  # load_study has read and checked it: complete, sidecar sound
        name = f"{d.participant_id}/{d.modality}/demo-{d.demo}"
        base = f"/{name}"
        t, p, ok = table.t_s, table.points_mm, table.valid
        colour = _colour(d.modality, order)
        rec.log(f"{base}/path", rr.LineStrips3D(_strips(p, ok), colors=colour, radii=0.4), static=True)
        _log_tip(rec, f"{base}/tip", name, t, p, ok, colour, 1.5)
        _log_series(rec, f"{base}/valid", name, t, ok.astype(float))
        ts, v = _speed(t, p, ok)
        _log_series(rec, f"{base}/speed", name, ts, v)
        summary.recordings.append(name)
        summary.series["valid"].append(f"{base}/valid")
        summary.series["speed"].append(f"{base}/speed")


def _tube(cov_mm2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-axes (mm) and orientations (quaternions x y z w) of the 2-sigma ellipsoids of ``cov_mm2`` (m, 3, 3)."""
    eigval, eigvec = np.linalg.eigh(cov_mm2)
    half = TUBE_SIGMA * np.sqrt(np.clip(eigval, 0.0, None))
    det = np.linalg.det(eigvec)
    eigvec[:, :, 2] *= np.where(det < 0, -1.0, 1.0)[:, None]  # a proper rotation: det +1
    return half, Rotation.from_matrix(eigvec).as_quat()


def _log_gmr(rec: rr.RecordingStream, study: StudyData, pids: set[str], summary: ViewSummary) -> None:
    for (pid, modality), path in sorted(study.gmr_paths.items()):
        if pid not in pids:
            continue
        try:
            _, mean_mm, cov_mm2 = read_trajectory_tsv(path)
        except DataFormatError as exc:
            summary.skipped.append(f"{study.rel(path)}: {exc}")
            continue
        base = f"/{pid}/{modality}/gmr"
        rec.log(f"{base}/mean", rr.LineStrips3D([mean_mm], colors=_GMR_COLOUR, radii=0.6), static=True)
        half, quat = _tube(cov_mm2)
        rec.log(
            f"{base}/tube",
            rr.Ellipsoids3D(
                centers=mean_mm,
                half_sizes=half,
                quaternions=quat,
                colors=_TUBE_COLOUR,
                fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
            ),
            static=True,
        )


def _arm_strips(arm: LWR4, q_rad: np.ndarray) -> list[list[np.ndarray]]:
    """Per row of ``q_rad`` (n, 7): the links (base, A1..A7 origins) and the instrument, in mm.

    The flange coincides with the A7 frame (``study.robot.kinematics``), so the instrument runs from
    the A7 origin to the tip; :meth:`LWR4.state` is the chain's fast one-pass forward kinematics.
    """
    out = []
    for q in q_rad:
        state = arm.state(q)
        links = np.vstack([np.zeros(3), state.joint_positions_m]) * 1000.0
        out.append([links, np.vstack([links[-1], state.tip_m * 1000.0])])
    return out


def _log_runs(
    rec: rr.RecordingStream, study: StudyData, pids: set[str], protocol: Protocol, summary: ViewSummary
) -> None:
    for r in study.runs:
        if r.participant_id not in pids:
            continue
        run = read_run_table(r.path)  # load_study has read and checked it
        table, side = run.table, run.sidecar
        name = f"{r.participant_id}/reproduction/run-{r.run}"
        base = f"/{name}"
        t, x = table.t_s, table.points_mm
        ok = np.all(np.isfinite(x), axis=1)
        rcm = np.asarray(r.rcm_mm, dtype=float) if r.rcm_mm is not None else None
        if rcm is None:
            rcm = np.asarray(protocol.rcm.point_mm, dtype=float)
            summary.notes.append(f"{study.rel(r.path)}: no RCM point in the sidecar; the protocol's is shown")
        rec.log(f"{base}/rcm", rr.Points3D([rcm], colors=_RCM_COLOUR, radii=3.0, labels="RCM"), static=True)
        rec.log(f"{base}/path", rr.LineStrips3D(_strips(x, ok), colors=_RUN_COLOUR, radii=0.4), static=True)
        xd = run.columns_mm(("xd_mm", "yd_mm", "zd_mm"))
        if xd is not None:
            ok_d = np.all(np.isfinite(xd), axis=1)
            rec.log(
                f"{base}/desired_path",
                rr.LineStrips3D(_strips(xd, ok_d), colors=_DESIRED_COLOUR, radii=0.3),
                static=True,
            )
        _log_tip(rec, f"{base}/tip", name, t, x, ok, _RUN_COLOUR, 2.0)
        q = run.columns_mm(JOINT_COLUMNS)
        if q is not None:
            q_ok = np.all(np.isfinite(q), axis=1)
            length_mm = side.tool_length_mm if side is not None and side.tool_length_mm else None
            if length_mm is None:
                length_mm = protocol.tool.shaft_length_mm
                summary.notes.append(f"{study.rel(r.path)}: no tool_length_mm; the protocol's shaft length is used")
            strips = _arm_strips(LWR4(length_mm / 1000.0), q[q_ok])
            rec.log(  # per row two strips, links then instrument: their colours and radii once
                f"{base}/arm",
                rr.LineStrips3D.from_fields(colors=[_LINK_COLOUR, _SHAFT_COLOUR], radii=[4.0, 1.5]),
                static=True,
            )
            rec.send_columns(
                f"{base}/arm",
                indexes=_times(name, t[q_ok]),
                columns=rr.LineStrips3D.columns(strips=[s for pair in strips for s in pair]).partition(
                    np.full(len(strips), 2)
                ),
            )
        else:
            summary.notes.append(f"{study.rel(r.path)}: no joint columns q1_rad..q7_rad; the arm is not shown")
        ts, v = _speed(t, x, ok)
        _log_series(rec, f"{base}/speed", name, ts, v)
        summary.series["speed"].append(f"{base}/speed")
        # e_tra, e_rcm: the run's own columns when present (the controller's full-precision values,
        # which load_study has checked against eq. (17)); else eq. (17) on the stored positions
        e_tra = table.column("e_tra_mm") if table.has("e_tra_mm") else None
        if e_tra is None and xd is not None:
            e_tra = np.full(len(t), np.nan)
            both = ok & np.all(np.isfinite(xd), axis=1)
            e_tra[both] = tracking_error(xd[both], x[both])
        e_rcm = table.column("e_rcm_mm") if table.has("e_rcm_mm") else None
        axis = run.columns_mm(("ax", "ay", "az"))
        if e_rcm is None and axis is not None:
            e_rcm = np.full(len(t), np.nan)
            both = ok & np.all(np.isfinite(axis), axis=1)
            e_rcm[both] = rcm_error(rcm, x[both], axis[both])
        for kind, err in (("e_tra", e_tra), ("e_rcm", e_rcm)):
            if err is None:
                summary.notes.append(f"{study.rel(r.path)}: no {kind} (neither the column nor what eq. (17) needs)")
                continue
            fine = np.isfinite(err)
            _log_series(rec, f"{base}/{kind}", name, t[fine], err[fine])
            summary.series[kind].append(f"{base}/{kind}")
        summary.recordings.append(name)


def _study_name(root: Path) -> str:
    """The study's name: its data root's folder, or the one above ``participants/`` (``study demo --out``)."""
    return root.parent.name if root.name == "participants" else root.name


def _notes_markdown(summary: ViewSummary) -> str:
    lines = [
        f"# {_study_name(summary.root)}",
        "",
        f"Participants: {', '.join(summary.participants) or 'none'}; {len(summary.recordings)} recordings.",
        "",
        f"Phantom contour from {summary.protocol_source}.",
        "",
        "Invalid samples have no tip point and break the path; `valid` is 1/0 per sample.",
        "",
    ]
    if summary.skipped:
        lines += ["## Skipped", ""] + [f"* {s}" for s in summary.skipped] + [""]
    if summary.notes:
        lines += ["## Notes", ""] + [f"* {n}" for n in summary.notes] + [""]
    return "\n".join(lines)


def _selected(study: StudyData, participant: str | None) -> list[str]:
    """The participants to log: all consenting ones with data, or ``participant`` if it is one."""
    pids = sorted(study.participants)
    if participant is None:
        return pids
    if participant not in study.participants:
        why = [s.reason for s in study.skipped if s.what.rstrip("/") == participant]
        raise StudyError(
            f"{participant}: not a consenting participant with data in {study.root}"
            + (f" ({why[0]})" if why else "")
            + f"; participants: {', '.join(pids) or 'none'}"
        )
    return [participant]


def log_study(
    rec: rr.RecordingStream,
    data_dir: str | Path | StudyData,
    *,
    participant: str | None = None,
    protocol: str | Path | Protocol | None = None,
) -> ViewSummary:
    """Log a study's recordings into ``rec``.

    Parameters
    ----------
    rec : rerun.RecordingStream
        Where to log (a file sink, a spawned viewer, a memory recording).
    data_dir : path-like or StudyData
        The data root, or the folder ``study demo --out`` wrote, or what
        :func:`analysis.dataset.load_study` read from it.
    participant : str, optional
        Only this participant (``sub-01``); by default every consenting participant.
    protocol : path-like or Protocol, optional
        The protocol (file) whose contour is shown; by default the one the session logs name
        (:func:`find_study_protocol`).

    Returns
    -------
    ViewSummary

    Raises
    ------
    StudyError
        If the data root is not one, ``participant`` is not a consenting participant with data, or
        the protocol file cannot be read.
    """
    study = data_dir if isinstance(data_dir, StudyData) else load_study(data_dir)
    pids = _selected(study, participant)
    summary = ViewSummary(root=study.root, participants=pids)
    summary.skipped = [
        f"{s.what}: {s.reason}"
        for s in study.skipped
        if participant is None or s.what.split("/")[0].split(":")[0] in (participant, "participants.tsv")
    ]
    summary.notes = [n for n in study.notes if participant is None or n.startswith(f"{participant}/")]
    if protocol is not None:
        proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
        summary.protocol_source = f"{proto.path} (given)"
    else:
        proto, summary.protocol_source = find_study_protocol(study.root, pids)
    log.info("phantom contour from %s", summary.protocol_source)

    rec.send_recording_name(_study_name(study.root))
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # {B}: z up
    rec.log(
        "/phantom/contour",
        rr.LineStrips3D([proto.contour.sample(500)], colors=_CONTOUR_COLOUR, radii=0.8, labels="contour"),
        static=True,
    )
    selected = set(pids)
    _log_demos(rec, study, selected, summary)
    _log_gmr(rec, study, selected, summary)
    _log_runs(rec, study, selected, proto, summary)
    rec.log("/notes", rr.TextDocument(_notes_markdown(summary), media_type=rr.MediaType.MARKDOWN), static=True)
    return summary


def study_blueprint(summary: ViewSummary) -> rrb.Blueprint:
    """The layout: the 3D scene beside plots of speed, validity, e_tra and e_rcm, and the notes."""
    titles = {
        "speed": "speed (mm/s)",
        "valid": "valid sample (1) / invalid (0)",
        "e_tra": "e_tra (mm)",
        "e_rcm": "e_rcm (mm)",
    }
    plots = [
        rrb.TimeSeriesView(name=titles[kind], contents=[f"+ {p}" for p in paths])
        for kind, paths in summary.series.items()
        if paths
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="phantom, demonstrations, GMR and reproductions", origin="/", contents=["+ /**", "- /notes"]
            ),
            rrb.Vertical(*plots, rrb.TextDocumentView(name="notes", origin="/notes")),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=COMMON_TIMELINE),
        collapse_panels=False,
    )


def view(
    data_dir: str | Path,
    *,
    participant: str | None = None,
    save: str | Path | None = None,
    protocol: str | Path | None = None,
) -> Path | None:
    """Open a study's recordings in the Rerun viewer, or write them to an ``.rrd`` file.

    Parameters
    ----------
    data_dir : path-like
        The data root, or the folder ``study demo --out`` wrote.
    participant : str, optional
        Only this participant.
    save : path-like, optional
        Write this ``.rrd`` file (``.rrd`` is added to a name without a suffix) instead of spawning
        the viewer. It may not lie inside the data root.
    protocol : path-like, optional
        The protocol file whose contour is shown (default: found from the session logs).

    Returns
    -------
    Path or None
        The file written, or None when the viewer was spawned.
    """
    study = load_study(data_dir)  # checked before anything is written or spawned
    _selected(study, participant)
    proto = load_protocol(protocol) if protocol is not None else None
    if save is None:
        rec = rr.RecordingStream(APPLICATION_ID)
        rec.spawn()
        summary = log_study(rec, study, participant=participant, protocol=proto)
        rec.send_blueprint(study_blueprint(summary), make_active=True, make_default=True)
        rec.flush()
        log.info("sent %d recordings of %d participants", len(summary.recordings), len(summary.participants))
        return None
    target = Path(save)
    if target.suffix == "":
        target = target.with_suffix(".rrd")
    if target.resolve().is_relative_to(study.root.resolve()):
        raise StudyError(f"{target}: inside the data root {study.root}; write the .rrd file elsewhere")
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.partial")  # renamed once complete: no half-written .rrd
    try:
        rec = rr.RecordingStream(APPLICATION_ID)
        rec.save(partial)  # a file sink; the blueprint follows once the entities are known
        summary = log_study(rec, study, participant=participant, protocol=proto)
        rec.send_blueprint(study_blueprint(summary), make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()  # closes the file, with its footer
        os.replace(partial, target)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    log.info("wrote %d recordings of %d participants to %s", len(summary.recordings), len(summary.participants), target)
    return target
