"""Reproduce a learned trajectory in simulation and replay it in the PyBullet scene, into the data layout.

``reproduce_for_participant`` is what the session runner and ``study demo`` call after learning:
it reproduces the learned trajectory once with each form of the null-space term in
:data:`STUDY_FORMS` (eq. (15) as printed, then task priority), so that the study's reproduction
rows compare the paper's controller with the default one on the same X_d.  ``study reproduce`` is
one such run for a person at the command line.  Files written (``docs/data-format.md``):
``reproduction/run-<k>.tsv`` + ``run-<k>.json`` (the sidecar states the form and the simulated
arm's execution model) and, unless disabled, ``reproduction/replay-<k>.gif``.  The run is written
before the replay check and the video, and the check's result is added to the sidecar afterwards,
so a failure there never loses the run.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from study.data import read_demo, read_json, write_json_atomic
from study.data.demo import sidecar_path
from study.protocol import Protocol, load_protocol
from study.robot import LWR4, ControllerSettings, ReproductionError, ReproductionRun, reproduce, run_path, write_run
from study.robot.control import SECONDARY_FORMS, refuse_invalid_samples
from study.sim.scene import SceneGeometry, check_run, render_replay

__all__ = [
    "STUDY_FORMS",
    "load_trajectory",
    "reproduce_for_participant",
    "reproduce_trajectory_file",
    "settings_from_protocol",
]

log = logging.getLogger(__name__)

#: the null-space forms a participant's learned trajectory is reproduced with, in run order: the
#: paper's eq. (15) as printed first (run k), then task priority (run k + 1, the default of
#: ``study reproduce`` and the run the console shows as the newest)
STUDY_FORMS = ("paper", "priority")


def settings_from_protocol(proto: Protocol, **overrides: Any) -> ControllerSettings:
    """Controller settings from the protocol: control period, e_rcm stop level, insertion depth range."""
    base = dict(
        period_s=proto.robot.control_period_ms / 1000.0,
        stop_rcm_error_m=proto.rcm.max_error_mm / 1000.0,
        depth_range_m=(proto.rcm.insertion_depth_mm[0] / 1000.0, proto.rcm.insertion_depth_mm[1] / 1000.0),
    )
    base.update(overrides)
    return ControllerSettings(**base)


def load_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``t_s`` (m,) and X_d (m, 3) mm from a gmr.tsv or any TSV with ``t_s x_mm y_mm z_mm`` in {B}.

    A trajectory with invalid rows (``valid`` = 0 or NaN positions) is refused: X_d is never
    interpolated across a gap.  A recording in the tracker frame is refused.

    Raises
    ------
    DataFormatError
        Unreadable file or missing columns (from :func:`study.data.read_demo`).
    ReproductionError
        Tracker-frame data, invalid samples, or fewer than 2 samples.
    """
    table = read_demo(path)
    meta = table.meta or {}
    if meta.get("frame") == "tracker":
        raise ReproductionError(
            f"{table.path}: positions are in the tracker frame {{N}}; reproduce a trajectory in the robot base frame "
            "(record with a calibration, or learn from calibrated demos)"
        )
    ok = table.valid
    refuse_invalid_samples(table.path, table.t_s, ok)
    t = table.t_s[ok]
    X = table.points_mm[ok]
    if len(t) < 2:
        raise ReproductionError(f"{table.path}: fewer than 2 valid samples ({len(t)}); nothing to reproduce")
    if table.fault:
        log.warning("%s", table.fault)
    return t, X, meta


def _relative(path: Path, start: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), start.resolve())
    except ValueError:  # another drive
        return str(path)


def reproduce_trajectory_file(
    trajectory_tsv: str | Path,
    out_dir: str | Path,
    protocol: Protocol | str | Path | None = None,
    *,
    k: int = 1,
    replay: bool | str | Path = True,
    record_every: int = 10,
    settings: ControllerSettings | None = None,
    gif_width: int = 320,
    gif_height: int = 240,
    gif_fps: float = 8.0,
    gif_max_frames: int | None = 160,
    meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Reproduce one trajectory file, check the replay in PyBullet and write the run (and the GIF).

    Parameters
    ----------
    trajectory_tsv : path-like
        gmr.tsv or any ``t_s x_mm y_mm z_mm`` TSV in {B}.
    out_dir : path-like
        The ``reproduction/`` folder.
    protocol : Protocol or path, optional
        Default: the paper's protocol.
    k : int
        Run number: writes ``run-<k>.tsv``, ``run-<k>.json``, ``replay-<k>.gif``.
    replay : bool or path
        True: ``out_dir/replay-<k>.gif``; a path: write the video there; False: no video (the
        replay check always runs).
    record_every : int
        Keep every n-th 1 kHz control sample in the TSV (10 = 100 Hz); maxima use all samples.
    settings : ControllerSettings, optional
        Default :func:`settings_from_protocol`.

    Returns
    -------
    dict
        The run summary (e_tra/e_rcm maxima, limits, completion), ``secondary`` (the null-space
        form), ``check`` (the replay check), and ``run_tsv`` / ``replay`` paths.
    """
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    trajectory_tsv = Path(trajectory_tsv)
    out_dir = Path(out_dir)
    t, X, src_meta = load_trajectory(trajectory_tsv)
    robot = LWR4(proto.tool.shaft_length_mm / 1000.0)
    settings = settings or settings_from_protocol(proto)
    run: ReproductionRun = reproduce(
        t,
        X,
        proto.rcm.point_mm,
        np.radians(proto.robot.home_deg),
        robot=robot,
        period_s=settings.period_s,
        settings=settings,
    )
    tsv = run_path(out_dir, k)
    side = {
        "source": _relative(trajectory_tsv, out_dir.parent.parent),  # relative to the data root
        "source_synthetic": bool(src_meta.get("synthetic", False)),
        "synthetic": True,
        "protocol": proto.name,
        "home_deg": proto.robot.home_deg,
        **(meta or {}),
    }
    write_run(run, tsv, side, decimate=record_every)
    geometry = SceneGeometry.from_protocol(proto)
    check = check_run(run, geometry)
    summary: dict[str, Any] = {
        **run.summary(),
        "secondary": settings.secondary,
        "check": check.summary(),
        "run_tsv": str(tsv),
        "replay": None,
    }
    sidecar = read_json(sidecar_path(tsv))
    sidecar["replay_check"] = check.summary()
    if replay:
        gif = Path(replay) if not isinstance(replay, bool) else out_dir / f"replay-{k}.gif"
        render_replay(run, geometry, gif, fps=gif_fps, width=gif_width, height=gif_height, max_frames=gif_max_frames)
        sidecar["replay"] = _relative(gif, tsv.parent)
        summary["replay"] = str(gif)
    write_json_atomic(sidecar_path(tsv), sidecar)
    log.info(
        "reproduction %s (%s): e_tra max %.4f mm, e_rcm max %.4f mm, replay check %s",
        tsv,
        settings.equation,
        run.e_tra_max_mm,
        run.e_rcm_max_mm,
        "ok" if check.ok else "found problems",
    )
    return summary


def reproduce_for_participant(
    gmr_tsv: str | Path,
    out_dir: str | Path,
    protocol: Protocol | str | Path | None = None,
    k: int = 1,
    replay: bool = True,
    *,
    forms: Sequence[str] = STUDY_FORMS,
    settings: ControllerSettings | None = None,
    **kwargs: Any,
) -> list[dict[str, Any]]:
    """The session runner's entry point: reproduce a participant's learned trajectory (gmr.tsv) once per form.

    Parameters
    ----------
    gmr_tsv : path-like
        ``sub-<id>/<modality>/gmr.tsv``.
    out_dir : path-like
        The participant's ``reproduction/`` folder (``study.data.reproduction_dir``).
    protocol : Protocol or path, optional
    k : int
        Number of the first run: the runs are ``run-<k>``, ``run-<k+1>``, ... in the order of ``forms``.
    replay : bool
        Render each run's ``replay-<k>.gif``.
    forms : sequence of {"paper", "priority"}
        The null-space forms (``ControllerSettings.secondary``), one run each; default
        :data:`STUDY_FORMS` (eq. (15) as printed, then task priority).
    settings : ControllerSettings, optional
        Everything but the form (default :func:`settings_from_protocol`).
    **kwargs
        Further arguments of :func:`reproduce_trajectory_file` (``meta``, ``record_every``, GIF size).

    Returns
    -------
    list of dict
        The summary of each run (:func:`reproduce_trajectory_file`, with its ``secondary``), in run order.

    Raises
    ------
    ReproductionError
        As :func:`reproduce_trajectory_file` (the manual insertion is the same for every form, so an
        infeasible start writes no run).
    ValueError
        ``forms`` is empty or names an unknown form (nothing is written).
    """
    unknown = [f for f in forms if f not in SECONDARY_FORMS]
    if not forms or unknown:
        raise ValueError(f"forms: expected one or more of {', '.join(SECONDARY_FORMS)}, got {list(forms)!r}")
    gmr_tsv = Path(gmr_tsv)
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    base = settings or settings_from_protocol(proto)
    extra = {"modality": gmr_tsv.parent.name, "participant_id": gmr_tsv.parent.parent.name}
    extra.update(kwargs.pop("meta", None) or {})
    summaries = []
    for i, form in enumerate(forms):
        summary = reproduce_trajectory_file(
            gmr_tsv,
            out_dir,
            proto,
            k=k + i,
            replay=replay,
            meta=extra,
            settings=replace(base, secondary=form),
            **kwargs,
        )
        summaries.append(summary)
    return summaries
