"""Tiny data roots with known values, written in the documented layout (docs/data-format.md).

Every number a test checks is known by construction here:

* M1 demo k of participant i: a square of side ``side_mm(i, k)`` traced at constant speed in
  ``duration_s(i, "M1", k)`` -> L_tra = 4 * side, T_tot = duration.
* M2 demo k: a straight line of length ``line_mm(i, k)`` -> L_tra = line, T_tot = duration.
* TLX: ratings and weights per participant and modality (``TLX_RATINGS``), scores by hand.
* reproduction run: X_r = X_d + (0.3, 0, 0) mm -> e_tra = 0.3 mm; the shaft passes 2 mm from the RCM
  -> e_rcm = 2 mm.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from study.calibration.store import save_calibration_section
from study.data import Participant, write_json_atomic, write_participants

RATE_HZ = 20.0
RCM_MM = np.array([-334.3, 523.5, 224.8])
E_TRA_MM = 0.3
E_RCM_MM = 2.0
SUBSCALES = ("MD", "PD", "TD", "PE", "EF", "FR")


def side_mm(i: int, k: int) -> float:
    return 40.0 + 5.0 * i + 1.0 * k


def line_mm(i: int, k: int) -> float:
    return 30.0 + 2.0 * i + 0.5 * k


def duration_s(i: int, modality: str, k: int) -> float:
    return (20.0 + i - 0.5 * k) if modality == "M1" else (10.0 + 0.5 * i - 0.2 * k)


def tlx_answers(i: int, modality: str) -> tuple[dict[str, int], dict[str, int]]:
    """Ratings (steps of 5) and weights (sum 15) of participant i after a modality."""
    base = (
        {"MD": 40, "PD": 70, "TD": 50, "PE": 30, "EF": 60, "FR": 35}
        if modality == "M1"
        else {"MD": 45, "PD": 30, "TD": 45, "PE": 25, "EF": 45, "FR": 30}
    )
    ratings = {s: int(min(100, max(0, v + 5 * ((i * (j + 1)) % 3 - 1)))) for j, (s, v) in enumerate(base.items())}
    weights = (
        {"MD": 3, "PD": 4, "TD": 2, "PE": 2, "EF": 3, "FR": 1}
        if i % 2
        else {"MD": 2, "PD": 5, "TD": 2, "PE": 1, "EF": 4, "FR": 1}
    )
    return ratings, weights


def square_path(side: float, n: int) -> np.ndarray:
    """n points at equal arc length around a square of the given side (closed: last = first)."""
    corners = np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0], [0, 0, 0]], dtype=float)
    s = np.linspace(0.0, 4 * side, n)
    seg = np.minimum((s // side).astype(int), 3)
    frac = (s - seg * side) / side
    return corners[seg] + (corners[seg + 1] - corners[seg]) * frac[:, None]


def _write_tsv(path: Path, columns: list[str], rows: np.ndarray, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["\t".join(columns)]
    for r in rows:
        lines.append("\t".join("nan" if not math.isfinite(v) else f"{v:.6f}" for v in r))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    meta = {
        "format_version": 1,
        "columns": columns,
        "clean_stop": True,
        "stop_reason": "stopped",
        "n_rows": len(rows),
        **meta,
    }
    write_json_atomic(path.with_suffix(".json"), meta)


def demo_rows(i: int, modality: str, k: int) -> np.ndarray:
    """The samples ``t_s x_mm y_mm z_mm valid`` of one demo (offset to the phantom's place in {B})."""
    d = duration_s(i, modality, k)
    n = 4 * int(round(d * RATE_HZ / 4)) + 1  # (n - 1) divisible by 4: the square's corners are samples
    t = np.linspace(0.0, d, n)
    if modality == "M1":
        p = square_path(side_mm(i, k), n)
    else:
        p = np.zeros((n, 3))
        p[:, 0] = np.linspace(0.0, line_mm(i, k), n)
    p = p + np.array([-360.0, 500.0, 102.0])
    return np.column_stack([t, p, np.ones(n)])


def write_tree(
    root: Path,
    *,
    n_participants: int = 4,
    n_demos: int = 3,
    synthetic: bool = True,
    runs: bool = True,
    calibration: bool = True,
    gmr: bool = True,
    tlx: bool = True,
    run_error_columns: bool = True,
) -> Path:
    """Write a data root with known values; returns the root."""
    parts = [
        Participant(
            f"sub-{i:02d}",
            age=24 + i,
            sex="f" if i == 2 else "m",
            handedness="right",
            consent=True,
            modality_order=("M1", "M2") if i % 2 else ("M2", "M1"),
            synthetic=synthetic,
            enrolled_utc="2026-01-01T00:00:00+00:00",
        )
        for i in range(1, n_participants + 1)
    ]
    write_participants(root, parts)
    cols = ["t_s", "x_mm", "y_mm", "z_mm", "valid"]
    for i in range(1, n_participants + 1):
        pid = f"sub-{i:02d}"
        for mod in ("M1", "M2"):
            for k in range(1, n_demos + 1):
                meta = {
                    "modality": mod,
                    "rate_hz": RATE_HZ,
                    "frame": "base",
                    "synthetic": synthetic,
                    "source_device": "kuka_lwr4plus (FRI 1.x)"
                    if mod == "M1"
                    else "polaris_vicra (CAPI over TCP 127.0.0.1:8765)",
                }
                _write_tsv(root / pid / mod / f"demo-{k}.tsv", cols, demo_rows(i, mod, k), meta)
            if tlx:
                ratings, weights = tlx_answers(i, mod)
                raw = sum(ratings.values()) / 6
                weighted = sum(weights[s] * ratings[s] for s in SUBSCALES) / 15
                write_json_atomic(
                    root / pid / mod / "tlx.json",
                    {
                        "format_version": 1,
                        "modality": mod,
                        "variant": "weighted",
                        "ratings": ratings,
                        "comparisons": [],
                        "weights": weights,
                        "raw": round(raw, 3),
                        "weighted": round(weighted, 3),
                        "adjusted": {s: round(weights[s] * ratings[s] / 15, 3) for s in SUBSCALES},
                        "order": "ratings_then_weights",
                        "completed_utc": "2026-01-01T00:00:00+00:00",
                        "synthetic": synthetic,
                    },
                )
            if gmr and mod == "M2":
                t = np.linspace(0, 10, 50)
                mean = np.column_stack([np.linspace(-360, -330, 50), np.full(50, 500.0), np.full(50, 102.0)])
                cov = np.tile([0.25, 0.0, 0.0, 0.25, 0.0, 0.09], (50, 1))
                gcols = [
                    "t_s",
                    "x_mm",
                    "y_mm",
                    "z_mm",
                    "cov_xx_mm2",
                    "cov_xy_mm2",
                    "cov_xz_mm2",
                    "cov_yy_mm2",
                    "cov_yz_mm2",
                    "cov_zz_mm2",
                ]
                _write_tsv(
                    root / pid / mod / "gmr.tsv", gcols, np.column_stack([t, mean, cov]), {"synthetic": synthetic}
                )
        if calibration:
            cal = root / pid / "calibration.json"
            save_calibration_section(
                cal,
                "pivot",
                {
                    "tip_in_stylus_mm": [-2.1, 1.4, -158.6],
                    "pivot_in_tracker_mm": [0, 0, -1000],
                    "rms_mm": 0.1 + 0.01 * i,
                    "max_mm": 0.3 + 0.01 * i,
                    "n_poses": 200,
                    "accepted": True,
                    "threshold_mm": 0.5,
                    "synthetic": synthetic,
                },
            )
            save_calibration_section(
                cal,
                "hand_eye",
                {
                    "tracker2base": np.eye(4).tolist(),
                    "ref2tcp": np.eye(4).tolist(),
                    "method": "tsai",
                    "residual_rms_mm": 0.3,
                    "validation": {"median_mm": 1.8 + 0.1 * i, "sd_mm": 0.3, "max_mm": 2.6, "n": 8},
                    "n_poses": 50,
                    "accepted": True,
                    "threshold_mm": 2.5,
                    "synthetic": synthetic,
                },
            )
        if runs and i == 1:
            n = 101
            t = np.linspace(0, 10, n)
            xd = np.column_stack([np.linspace(-360, -330, n), np.full(n, 500.0), np.full(n, 102.0)])
            x = xd + np.array([E_TRA_MM, 0.0, 0.0])
            # shaft direction a = cos(th) r_hat + sin(th) w, w perpendicular to r = RCM - X_r and
            # sin(th) = e_rcm / |r|, so that |r x a| = e_rcm exactly (eq. (17) right)
            r = RCM_MM - x
            length = np.linalg.norm(r, axis=1, keepdims=True)
            w = np.cross(r, [1.0, 0.0, 0.0])
            w /= np.linalg.norm(w, axis=1, keepdims=True)
            sin_th = E_RCM_MM / length
            axis = np.sqrt(1 - sin_th**2) * r / length + sin_th * w
            e_tra = np.full(n, E_TRA_MM)
            e_rcm = np.full(n, E_RCM_MM)
            q = np.zeros((n, 7))
            rcols = [
                "t_s",
                "x_mm",
                "y_mm",
                "z_mm",
                "xd_mm",
                "yd_mm",
                "zd_mm",
                "e_tra_mm",
                "e_rcm_mm",
                "ax",
                "ay",
                "az",
            ] + [f"q{j}_rad" for j in range(1, 8)]
            table = np.column_stack([t, x, xd, e_tra, e_rcm, axis, q])
            if not run_error_columns:  # the analysis must then evaluate eq. (17) itself
                keep = [j for j, c in enumerate(rcols) if c not in ("e_tra_mm", "e_rcm_mm")]
                rcols, table = [rcols[j] for j in keep], table[:, keep]
            _write_tsv(
                root / pid / "reproduction" / "run-1.tsv",
                rcols,
                table,
                {
                    "source": f"{pid}/M2/gmr.tsv",
                    "rcm_mm": RCM_MM.tolist(),
                    "target": "simulation",
                    "synthetic": synthetic,
                    "e_tra_max_mm": E_TRA_MM,
                    "e_rcm_max_mm": E_RCM_MM,
                },
            )
    return root


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A synthetic data root of 4 participants x 2 modalities x 3 demos with known values."""
    return write_tree(tmp_path / "participants")


@pytest.fixture
def make_tree(tmp_path: Path):
    """Factory: ``make_tree(name, **options)`` writes another data root under tmp_path."""

    def make(name: str = "participants", **kw) -> Path:
        return write_tree(tmp_path / name, **kw)

    return make


def read_json_file(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.fixture
def known():
    """This module: the functions and constants that define the fixture trees' true values."""
    import sys

    return sys.modules[__name__]


# --- shared control (issue #20): adapted runs in sub-<id>/M3/, the format of docs/data-format.md ---

SHARED_N = 101  # samples, t = 0, 0.1, ..., 10 s
SHARED_LEARNED_SD_MM = 0.5  # isotropic learned sd: learned_mahalanobis = |tip - learned| / 0.5
SHARED_CORRELATION_S = 1.45
SHARED_BUMP = range(65, 76)  # samples where the adapted desired trajectory is 3 mm off in y (the via-point)
SHARED_EXCURSION = range(10, 15)  # samples 1.5 mm off in z where the operator said nothing
SHARED_WINDOW = range(56, 85)  # phase within 1.45 s of the accepted via-point's 6.0 s (phase = t - 1 there)


def shared_tlx_answers(i: int) -> tuple[dict[str, int], dict[str, int]]:
    """The M3 NASA-TLX of participant i: M2's ratings lowered by 5 + 5 * (i % 2), same weights."""
    ratings, weights = tlx_answers(i, "M2")
    return {s: max(0, r - 5 - 5 * (i % 2)) for s, r in ratings.items()}, weights


def shared_expected(e_tra_mm: float = E_TRA_MM) -> dict[str, float]:
    """The metrics of :func:`write_adapted_run`'s run, computed by hand (docs in the function)."""
    d2_bump, d2_exc, d2_rest = e_tra_mm**2 + 9.0, e_tra_mm**2 + 2.25, e_tra_mm**2
    n_bump, n_exc = len(SHARED_BUMP), len(SHARED_EXCURSION)
    n_rest = SHARED_N - n_bump - n_exc
    # time weights: 0.1 s per interior sample (0.05 s at the ends); total 10 s.  Outside the tube:
    # the excursion (0.5 s) and the bump (1.1 s); the window spans 29 samples = 2.9 s.
    return {
        "deviation_max_mm": math.sqrt(d2_bump),
        "deviation_rms_mm": math.sqrt((n_bump * d2_bump + n_exc * d2_exc + n_rest * d2_rest) / SHARED_N),
        "tube_fraction": (10.0 - 0.5 - 1.1) / 10.0,
        "tube_fraction_outside": (7.1 - 0.5) / 7.1,
        "time_outside_s": 7.1,
        # the excursion is off the adapted desired trajectory too; the bump is not (it is the via-point)
        "e_tra_max_mm": math.sqrt(d2_exc),
        "e_tra_rms_mm": math.sqrt((n_exc * d2_exc + (SHARED_N - n_exc) * d2_rest) / SHARED_N),
        "e_rcm_max_mm": 0.3,
        "e_rcm_rms_mm": math.sqrt((51 * 0.04 + 50 * 0.09) / 101),
        "held_s": 1.0,
        "n_accepted": 2,
        "n_refused": 1,
        "duration_s": 10.0,
    }


def write_adapted_run(path: Path, pid: str = "sub-01", *, e_tra_mm: float = E_TRA_MM, synthetic: bool = True) -> Path:
    """One adapted run with numbers known by construction (:func:`shared_expected`).

    t = 0 .. 10 s every 0.1 s; a hold at 4 s, resumed at 5 s (phase 4 s meanwhile, then t - 1).
    Learned mean: x = -360 + 3 * phase, y = 500, z = 102, sd 0.5 mm on each axis.  Via-points: #1
    accepted at phase 6 s (added at 3 s); #2 refused; #3 accepted at 1.0 s and undone at 1.5 s
    before its window began.  The adapted desired trajectory is the learned mean + 3 mm in y on
    samples 65-75; the tip is the desired + ``e_tra_mm`` in x, and 1.5 mm off in z on samples 10-14
    (outside the tube where the operator said nothing, and off the desired trajectory).  e_rcm
    alternates 0.2 / 0.3 mm (even / odd rows).
    """
    n = SHARED_N
    i = np.arange(n)
    t = 0.1 * i
    phase = np.where(t <= 4.0, t, np.where(t <= 5.0, 4.0, t - 1.0))
    rate = np.where((t > 4.0) & (t <= 5.0), 0.0, 1.0)
    learned = np.column_stack([-360.0 + 3.0 * phase, np.full(n, 500.0), np.full(n, 102.0)])
    xd = learned.copy()
    xd[list(SHARED_BUMP), 1] += 3.0
    x = xd + np.array([e_tra_mm, 0.0, 0.0])
    x[list(SHARED_EXCURSION), 2] += 1.5
    mahal = np.linalg.norm(x - learned, axis=1) / SHARED_LEARNED_SD_MM
    e_rcm = np.where(i % 2 == 0, 0.2, 0.3)
    r = RCM_MM - x
    length = np.linalg.norm(r, axis=1, keepdims=True)
    w = np.cross(r, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    sin_th = e_rcm[:, None] / length
    axis = np.sqrt(1 - sin_th**2) * r / length + sin_th * w
    e_tra = np.linalg.norm(xd - x, axis=1)
    cols = (
        ["t_s", "x_mm", "y_mm", "z_mm", "xd_mm", "yd_mm", "zd_mm", "e_tra_mm", "e_rcm_mm", "ax", "ay", "az"]
        + [f"q{j}_rad" for j in range(1, 8)]
        + ["phase_s", "rate", "learned_x_mm", "learned_y_mm", "learned_z_mm", "learned_mahalanobis"]
    )
    rows = np.column_stack([t, x, xd, e_tra, e_rcm, axis, np.zeros((n, 7)), phase, rate, learned, mahal])
    vp = {"point_mm": [-342.0, 503.0, 102.0], "sd_mm": 1.0, "reason": None, "undone_at_s": None}
    shared = {
        "condition": "M3",
        "gmr": f"{pid}/M2/gmr.tsv",
        "correlation_time_s": SHARED_CORRELATION_S,
        "min_lead_s": 0.3,
        "blend_s": 0.3,
        "hold_ramp_s": 0.3,
        "via_points": [
            {**vp, "seq": 1, "added_at_s": 3.0, "t_s": 6.0, "source": "simulated_operator", "accepted": True},
            {
                **vp,
                "seq": 2,
                "added_at_s": 6.0,
                "t_s": 8.5,
                "source": "console",
                "accepted": False,
                "point_mm": [-320.0, 530.0, 102.0],
                "reason": "the adapted trajectory leaves the RCM-feasible set (insertion depth)",
            },
            {
                **vp,
                "seq": 3,
                "added_at_s": 1.0,
                "t_s": 3.0,
                "point_mm": [-351.0, 496.0, 102.0],
                "source": "console",
                "accepted": True,
                "undone_at_s": 1.5,
            },
        ],
        "holds": [
            {"at_s": 4.0, "action": "hold", "phase_s": 4.0, "source": "console"},
            {"at_s": 5.0, "action": "resume", "phase_s": 4.0, "source": "console"},
        ],
        "n_accepted": 2,
        "n_refused": 1,
    }
    _write_tsv(
        path,
        cols,
        rows,
        {
            "kind": "reproduction",
            "modality": "M3",
            "learned_from": "M2",
            "source": f"{pid}/M2/gmr.tsv",
            "rcm_mm": RCM_MM.tolist(),
            "target": "simulation",
            "frame": "base",
            "synthetic": synthetic,
            "controller": {"secondary": "paper"},
            "shared_control": shared,
        },
    )
    return path


def add_shared_condition(root: Path, *, n_participants: int, runs: int = 2, tlx: bool = True) -> Path:
    """Add ``sub-<i>/M3/run-<k>.tsv`` (run k with e_tra 0.3 + 0.2 (k - 1) mm) and ``tlx.json``."""
    for i in range(1, n_participants + 1):
        pid = f"sub-{i:02d}"
        for k in range(1, runs + 1):
            write_adapted_run(root / pid / "M3" / f"run-{k}.tsv", pid, e_tra_mm=E_TRA_MM + 0.2 * (k - 1))
        if tlx:
            ratings, weights = shared_tlx_answers(i)
            write_json_atomic(
                root / pid / "M3" / "tlx.json",
                {
                    "format_version": 1,
                    "modality": "M3",
                    "variant": "weighted",
                    "ratings": ratings,
                    "comparisons": [],
                    "weights": weights,
                    "order": "ratings_then_weights",
                    "completed_utc": "2026-01-01T00:00:00+00:00",
                    "synthetic": True,
                },
            )
    return root
