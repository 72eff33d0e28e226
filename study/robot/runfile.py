"""Reproduction run files: ``reproduction/run-<k>.tsv`` and its ``run-<k>.json`` sidecar.

Layout in ``docs/data-format.md``: ``t_s x_mm y_mm z_mm`` (executed tip in {B}), ``xd_mm yd_mm
zd_mm`` (desired), ``e_tra_mm e_rcm_mm``, ``ax ay az`` (unit shaft direction), ``q1_rad .. q7_rad``;
this writer adds ``qd1_rad_s .. qd7_rad_s`` (commanded joint velocities) and ``saturated`` (1 if the
command was scaled to the velocity limits), which readers that do not know them ignore.

The controller runs at 1 kHz; ``decimate`` keeps every n-th sample in the file, while the maxima
in the sidecar are always those of the full-rate run.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from study.data.demo import JOINT_COLUMNS, read_demo, utc_now_iso, write_demo
from study.errors import DataFormatError
from study.robot.control import ControllerSettings, ReproductionRun

__all__ = ["RUN_COLUMNS", "read_run", "run_path", "write_run"]

VELOCITY_COLUMNS = tuple(f"qd{i}_rad_s" for i in range(1, 8))
RUN_COLUMNS = (
    ("t_s", "x_mm", "y_mm", "z_mm", "xd_mm", "yd_mm", "zd_mm", "e_tra_mm", "e_rcm_mm", "ax", "ay", "az")
    + JOINT_COLUMNS
    + VELOCITY_COLUMNS
    + ("saturated",)
)


def run_path(reproduction_dir: str | Path, k: int) -> Path:
    """``<dir>/run-<k>.tsv`` (k counts from 1)."""
    if k < 1:
        raise ValueError(f"run number must be >= 1, got {k}")
    return Path(reproduction_dir) / f"run-{k}.tsv"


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

    Raises
    ------
    DataFormatError
        If the file exists already (runs are never overwritten).
    """
    if decimate < 1:
        raise ValueError(f"decimate must be >= 1, got {decimate}")
    n = len(run.t_s)
    idx = np.arange(0, n, decimate)
    if n and idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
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
        ]
    )
    side: dict[str, Any] = {
        "kind": "reproduction",
        "target": "simulation",
        "frame": "base",
        "rcm_mm": run.rcm_mm,
        "tool_length_mm": run.tool_length_m * 1000.0,
        "controller": {**asdict(run.settings), "law": "eqs. (13)-(15), damped least squares"},
        "control_period_s": run.settings.period_s,
        "record_period_s": run.settings.period_s * decimate,
        "decimate": decimate,
        "start_q_rad": run.start.q if run.start is not None else (run.q[0] if n else None),
        "start_status": run.start.status.value if run.start is not None else None,
        **run.summary(),
        "written_utc": utc_now_iso(),
    }
    side.update(meta or {})
    write_demo(path, RUN_COLUMNS, rows, side)
    return Path(path)


def read_run(path: str | Path) -> ReproductionRun:
    """Read a run written by :func:`write_run` (or any TSV with the documented columns).

    Raises
    ------
    DataFormatError
        Missing file, or a required column is absent (the message names it).
    """
    table = read_demo(path)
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
    settings = ControllerSettings()
    ctrl = meta.get("controller")
    if isinstance(ctrl, dict):
        known = {k: v for k, v in ctrl.items() if k in ControllerSettings.__dataclass_fields__}
        if "depth_range_m" in known:
            known["depth_range_m"] = tuple(known["depth_range_m"])
        try:
            settings = ControllerSettings(**known)
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{table.path}: sidecar 'controller' settings are invalid: {exc}") from None
    rcm = np.asarray(meta.get("rcm_mm", [np.nan] * 3), dtype=float)
    return ReproductionRun(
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
        limit_events=list(meta.get("joint_limit_events") or []),
        stopped_reason=meta.get("stopped_reason"),
        settings=settings,
        tool_length_m=float(meta.get("tool_length_mm", 300.0)) / 1000.0,
        meta=meta,
    )
