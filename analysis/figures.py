"""The report's figures (paper Figs. 8-10 and calibration quality), drawn with matplotlib.

Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas, never through
``pyplot``, so nothing here touches a GUI backend or global state.  Each ``plot_*`` helper draws on
the axes it is given; each ``figure_*`` function returns a whole figure or None when the data lack
what it shows.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from analysis.dataset import TLX_SUBSCALES, AdaptedRunRecord, RunRecord
from analysis.results import CONTROLLER_NAMES, MARK_RULE, Results, figure_mark
from study.data import DemoTable, read_demo
from study.errors import DataFormatError
from study.robot.runfile import read_run_table

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "FIGURES",
    "SHARED_FIGURES",
    "figure_calibration",
    "figure_fig8ab",
    "figure_fig8c",
    "figure_fig9",
    "figure_fig10",
    "figure_shared_control",
    "save_figure",
    "select_shared_example",
    "select_example",
]

log = logging.getLogger(__name__)

COLORS = {"M1": "#d95f02", "M2": "#1b9e77"}
_FALLBACK = ("#7570b3", "#e7298a", "#66a61e")


def _color(mod: str, i: int = 0) -> str:
    return COLORS.get(mod, _FALLBACK[i % len(_FALLBACK)])


def _new_figure(w: float, h: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


SYNTHETIC_MARK = "SYNTHETIC DATA: simulated participants and devices, not measurements of people"


def save_figure(fig: Figure, out_dir: Path, name: str, *, synthetic: bool = False) -> dict[str, Path]:
    """Write ``name.png`` (110 dpi) and ``name.svg`` into ``out_dir``; returns both paths.

    With ``synthetic`` the figure carries :data:`SYNTHETIC_MARK` twice: as a visible red line at its
    top and in each file's metadata (the PNG's ``Description`` text chunk, the SVG's Dublin Core
    ``dc:description``), so a figure copied out of the report still says what it shows.
    """
    out = {"png": out_dir / f"{name}.png", "svg": out_dir / f"{name}.svg"}
    description = "AR-assisted robot learning study report figure"
    if synthetic:
        fig.text(0.5, 0.995, SYNTHETIC_MARK, ha="center", va="top", color="#b00020", fontsize=9, weight="bold")
        engine = fig.get_layout_engine()
        if engine is not None:  # keep the mark clear of the axes
            engine.set(rect=(0.0, 0.0, 1.0, 0.965))
        description = f"{SYNTHETIC_MARK}. {description}"
    fig.savefig(out["png"], dpi=110, metadata={"Description": description})
    fig.savefig(out["svg"], metadata={"Description": description})
    return out


def _run_modality(run: RunRecord, modalities: tuple[str, ...]) -> str | None:
    if run.modality in modalities:
        return run.modality
    for m in modalities:
        if re.search(rf"(^|[/\\]){re.escape(m)}([/\\]|$)", run.source):
            return m
    return None


def select_example(res: Results) -> tuple[str, str, RunRecord | None] | None:
    """The participant, modality and run shown in Fig. 8: one with a reproduction run and a learned
    trajectory if there is one, else one with a learned trajectory, else the first with demos."""
    data = res.data
    pref = res.pair[1] if res.pair else (data.modalities[0] if data.modalities else None)
    # prefer the second modality (M2, the paper's framework, as in its Fig. 8) and the paper's
    # controller form, eq. (15), so that Fig. 8c compares like with like
    runs = sorted(
        data.runs,
        key=lambda r: (_run_modality(r, data.modalities) != pref, r.controller != "paper", r.participant_id, r.run),
    )
    for run in runs:
        mod = _run_modality(run, data.modalities) or pref
        if mod and (run.participant_id, mod) in data.gmr_paths:
            return run.participant_id, mod, run
    for run in runs:
        mod = _run_modality(run, data.modalities) or pref
        if mod:
            return run.participant_id, mod, run
    for pid, mod in sorted(data.gmr_paths):
        return pid, mod, None
    for d in data.demos:
        if d.modality == pref:
            return d.participant_id, d.modality, None
    if data.demos:
        return data.demos[0].participant_id, data.demos[0].modality, None
    return None


def _read(path: Path) -> DemoTable | None:
    try:
        return read_demo(path)
    except DataFormatError as exc:
        log.warning("figure: cannot read %s: %s", path, exc)
        return None


def _read_run(path: Path) -> DemoTable | None:
    """A run's rows, through the one reader of run files."""
    try:
        return read_run_table(path).table
    except DataFormatError as exc:
        log.warning("figure: cannot read %s: %s", path, exc)
        return None


def _set_equal_3d(ax: Any, pts: np.ndarray) -> None:
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return
    mid = (pts.max(axis=0) + pts.min(axis=0)) / 2
    half = max(float((pts.max(axis=0) - pts.min(axis=0)).max()) / 2, 1.0)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)


def _normalised(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    span = np.nanmax(t) - np.nanmin(t) if t.size else 0.0
    return (t - np.nanmin(t)) / span if span > 0 else np.zeros_like(t)


def _legend(ax: Axes, **kwargs: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _gmr_sd(gmr: DemoTable) -> np.ndarray | None:
    """The per-axis standard deviations (n, 3) of a ``gmr.tsv`` (mm), None without its covariance."""
    cov_cols = ("cov_xx_mm2", "cov_yy_mm2", "cov_zz_mm2")
    if not all(gmr.has(c) for c in cov_cols):
        return None
    sd: np.ndarray = np.sqrt(np.column_stack([gmr.column(c) for c in cov_cols]))
    return sd


def _plot_tube_xy(ax: Axes, mean_mm: np.ndarray, sd_mm: np.ndarray, label: str = "+-2 sigma") -> None:
    """The outline of the +-2 sigma tube in the top view: +-2 sigma across the path in x-y."""
    tang = np.gradient(mean_mm[:, :2], axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normal = np.column_stack([-tang[:, 1], tang[:, 0]])
    width = 2 * np.sqrt((normal[:, 0] * sd_mm[:, 0]) ** 2 + (normal[:, 1] * sd_mm[:, 1]) ** 2)
    for sgn in (-1, 1):
        edge = mean_mm[:, :2] + sgn * normal * width[:, None]
        ax.plot(edge[:, 0], edge[:, 1], color="k", lw=0.6, ls="--", label=label if sgn > 0 else None)


def figure_fig8ab(res: Results) -> Figure | None:
    """Fig. 8a-b: the demonstrations of one participant and modality, the GMR mean with its
    +-2 sigma tube, and the reproduced trajectory.  Returns None if there is nothing to show."""
    pick = select_example(res)
    if pick is None:
        return None
    pid, mod, run = pick
    data = res.data
    demos = [d for d in data.demos if d.participant_id == pid and d.modality == mod]
    tables = [t for t in (_read(d.path) for d in demos) if t is not None]
    gmr = _read(data.gmr_paths[(pid, mod)]) if (pid, mod) in data.gmr_paths else None
    run_t = _read_run(run.path) if run is not None else None
    fig = _new_figure(12, 9)
    grid = fig.add_gridspec(2, 2)
    ax_a = fig.add_subplot(grid[0, 0], projection="3d")
    ax_b = fig.add_subplot(grid[0, 1], projection="3d")
    ax_top = fig.add_subplot(grid[1, 0])
    right = grid[1, 1].subgridspec(3, 1)
    axes_t = [fig.add_subplot(right[i, 0]) for i in range(3)]
    every = []
    for i, t in enumerate(tables):
        p = t.points_mm
        step = max(1, len(p) // 2000)
        ax_a.plot(p[::step, 0], p[::step, 1], p[::step, 2], lw=0.8, label=f"demo {demos[i].demo}")
        ax_b.plot(p[::step, 0], p[::step, 1], p[::step, 2], lw=0.5, color="0.75")
        ax_top.plot(p[::step, 0], p[::step, 1], lw=0.5, color="0.75")
        every.append(p)
    ax_a.set_title(f"(a) {len(tables)} demonstrations, {pid} {mod}")
    ax_a.legend(fontsize=7, loc="upper left")
    if gmr is not None:
        gp = gmr.points_mm
        ax_b.plot(gp[:, 0], gp[:, 1], gp[:, 2], color="k", lw=2, label="GMR mean X_d")
        ax_top.plot(gp[:, 0], gp[:, 1], color="k", lw=2, label="GMR mean X_d")
        sd = _gmr_sd(gmr)
        tn = _normalised(gmr.t_s)
        for k, axk in enumerate(axes_t):
            axk.plot(tn, gp[:, k], color="k", lw=1.5)
            if sd is not None:
                axk.fill_between(tn, gp[:, k] - 2 * sd[:, k], gp[:, k] + 2 * sd[:, k], color="k", alpha=0.15, lw=0)
        if sd is not None:  # the tube's outline in the top view: +-2 sigma across the path in x-y
            _plot_tube_xy(ax_top, gp, sd)
        every.append(gp)
    else:
        ax_b.text2D(0.05, 0.9, f"no gmr.tsv for {pid} {mod}", transform=ax_b.transAxes)
    if run_t is not None and run is not None:
        rp = run_t.points_mm
        ax_b.plot(rp[:, 0], rp[:, 1], rp[:, 2], color="#e41a1c", lw=1.2, ls="--", label=f"reproduced (run {run.run})")
        ax_top.plot(rp[:, 0], rp[:, 1], color="#e41a1c", lw=1.0, ls="--", label=f"reproduced (run {run.run})")
        every.append(rp)
    for t in tables:
        p = t.points_mm
        step = max(1, len(p) // 2000)
        for k, axk in enumerate(axes_t):
            axk.plot(_normalised(t.t_s)[::step], p[::step, k], lw=0.5, color="0.7")
    if run_t is not None:
        for k, axk in enumerate(axes_t):
            axk.plot(_normalised(run_t.t_s), run_t.points_mm[:, k], lw=1.0, ls="--", color="#e41a1c")
    for k, axk in enumerate(axes_t):
        axk.set_ylabel(f"{'xyz'[k]} (mm)")
    axes_t[-1].set_xlabel("normalised time (0 = start, 1 = end)")
    axes_t[0].set_title("GMR mean +-2 sigma (grey: demos, red: reproduced)", fontsize=9)
    ax_b.set_title("(b) GMR result and reproduction")
    _legend(ax_b, fontsize=7, loc="upper left")
    ax_top.set_title("(b) top view, robot base frame")
    ax_top.set_xlabel("x (mm)")
    ax_top.set_ylabel("y (mm)")
    ax_top.set_aspect("equal", adjustable="datalim")
    _legend(ax_top, fontsize=7)
    if every:
        allp = np.concatenate(every)
        for ax in (ax_a, ax_b):
            _set_equal_3d(ax, allp)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
            ax.set_zlabel("z (mm)")
    return fig


def figure_fig8c(res: Results) -> Figure | None:
    """Fig. 8c: e_tra and e_rcm over time for the run shown in Fig. 8b (None without runs)."""
    pick = select_example(res)
    if pick is None or pick[2] is None:
        return None
    run = pick[2]
    t = _read_run(run.path)
    if t is None:
        return None
    fig = _new_figure(10, 4.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    from analysis.metrics import rcm_error, tracking_error

    # the same sources as reproduction.csv: the run's columns, else eq. (17)
    if t.has("e_tra_mm"):
        e_tra = t.column("e_tra_mm")
    else:
        xd = t.data[:, [t.columns.index(c) for c in ("xd_mm", "yd_mm", "zd_mm")]]
        e_tra = tracking_error(xd, t.points_mm)
    ax1.plot(t.t_s, e_tra, color="#377eb8")
    ax1.set_ylabel("e_tra (mm)")
    ax1.set_title(
        f"(c) {run.participant_id} run {run.run} ({CONTROLLER_NAMES.get(run.controller, run.controller)}): "
        f"e_tra max {run.e_tra.max_mm:.3g} mm" + (f", e_rcm max {run.e_rcm.max_mm:.3g} mm" if run.e_rcm else "")
    )
    rcm = np.array(run.rcm_mm) if run.rcm_mm is not None else None
    e_rcm = None
    if t.has("e_rcm_mm"):
        e_rcm = t.column("e_rcm_mm")
    elif rcm is not None and all(t.has(c) for c in ("ax", "ay", "az")):
        axis = t.data[:, [t.columns.index(c) for c in ("ax", "ay", "az")]]
        good = np.linalg.norm(np.nan_to_num(axis), axis=1) > 1e-12
        e_rcm = np.full(len(t.t_s), np.nan)
        e_rcm[good] = rcm_error(rcm, t.points_mm[good], axis[good])
    if e_rcm is not None:
        ax2.plot(t.t_s, e_rcm, color="#984ea3")
    else:
        ax2.text(0.05, 0.5, "no RCM point or shaft axis in this run", transform=ax2.transAxes)
    ax2.set_ylabel("e_rcm (mm)")
    ax2.set_xlabel("t (s)")
    for ax, e in ((ax1, e_tra), (ax2, e_rcm)):  # errors are distances: axes from 0, no offset
        top = float(np.nanmax(e)) if e is not None and np.isfinite(e).any() else 1.0
        ax.set_ylim(0.0, max(top, 1e-6) * 1.15)
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    return fig


def _box_with_points(
    ax: Axes, values: list[np.ndarray], labels: list[str], pairs: np.ndarray | None, rng: np.random.Generator
) -> None:
    """Box plots with every participant's point; with ``pairs`` (n, 2), a grey line joins each
    participant's two points (drawn at the same jittered positions)."""
    clean = [v[np.isfinite(v)] for v in values]
    ax.boxplot(clean, tick_labels=labels, widths=0.5, showfliers=False, medianprops={"color": "k"})
    if pairs is not None:
        jitter = rng.uniform(-0.12, 0.12, size=len(pairs))
        for j in range(2):
            ax.scatter(
                j + 1.0 + jitter, pairs[:, j], s=14, color=_color(labels[j], j), alpha=0.8, zorder=3, edgecolor="none"
            )
        if len(pairs) <= 60:  # legible up to a few dozen people
            for (x, y), dj in zip(pairs, jitter):
                if np.isfinite(x) and np.isfinite(y):
                    ax.plot([1 + dj, 2 + dj], [x, y], color="0.6", lw=0.5, zorder=2)
        return
    for i, v in enumerate(clean):
        ax.scatter(
            np.full(len(v), i + 1.0) + rng.uniform(-0.12, 0.12, size=len(v)),
            v,
            s=14,
            color=_color(labels[i], i),
            alpha=0.8,
            zorder=3,
            edgecolor="none",
        )


def _stars(ax: Axes, mark: str, p: float, label: str) -> None:
    if not mark:
        return
    lo, hi = ax.get_ylim()
    y = hi + 0.02 * (hi - lo)
    ax.plot([1, 1, 2, 2], [y, y + 0.02 * (hi - lo), y + 0.02 * (hi - lo), y], color="k", lw=0.8)
    ax.text(1.5, y + 0.03 * (hi - lo), f"{mark}  ({label} p = {p:.2g})", ha="center", va="bottom", fontsize=8)
    ax.set_ylim(lo, hi + 0.15 * (hi - lo))


def _pairs(res: Results, metric: str) -> np.ndarray | None:
    if res.pair is None:
        return None
    wide = res.per_participant.pivot(index="participant_id", columns="modality", values=metric)
    if not all(m in wide.columns for m in res.pair):
        return None
    pairs: np.ndarray = wide[list(res.pair)].to_numpy(float)
    return pairs


def figure_fig9(res: Results) -> Figure | None:
    """Fig. 9: L_tra, T_tot, V_avg (per-participant medians) and the TLX total per modality, with
    individual points, paired lines and the significance marks of :data:`analysis.results.MARK_RULE`."""
    if res.pair is None or len(res.per_participant) == 0:
        return None
    per = res.per_participant
    total = "tlx_weighted" if np.isfinite(per["tlx_weighted"]).any() else "tlx_raw"
    panels = [
        ("L_tra_filtered_mm", "(a) trajectory length L_tra, filtered (mm)"),
        ("T_tot_s", "(b) time T_tot (s)"),
        ("V_avg_mm_s", "(c) average velocity V_avg (mm/s)"),
        (total, f"(d) NASA-TLX total ({'weighted' if total == 'tlx_weighted' else 'raw'}, 0-100)"),
    ]
    fig = _new_figure(13, 3.8)
    axes = fig.subplots(1, 4)
    rng = np.random.default_rng(0)
    for ax, (metric, title) in zip(axes, panels):
        vals = [per.loc[per["modality"] == m, metric].to_numpy(float) for m in res.pair]
        if not any(np.isfinite(v).any() for v in vals):
            ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
            ax.set_title(title, fontsize=9)
            continue
        _box_with_points(ax, vals, list(res.pair), _pairs(res, metric), rng)
        mark, p = figure_mark(res, metric)
        _stars(ax, mark, p, "Holm")
        ax.set_title(title, fontsize=9)
    fig.suptitle(
        "Per-participant values (demonstration metrics: median of each participant's demos).\n" + MARK_RULE,
        fontsize=9,
    )
    return fig


def figure_fig10(res: Results) -> Figure | None:
    """Fig. 10: the six NASA-TLX subscales per modality (None without TLX)."""
    if res.pair is None:
        return None
    per = res.per_participant
    if not np.isfinite(per[list(TLX_SUBSCALES)].to_numpy(float)).any():
        return None
    fig = _new_figure(11, 4)
    ax = fig.subplots()
    rng = np.random.default_rng(1)
    width = 0.35
    for j, mod in enumerate(res.pair):
        sub = per[per["modality"] == mod]
        vals = [sub[s].to_numpy(float) for s in TLX_SUBSCALES]
        vals = [v[np.isfinite(v)] for v in vals]
        pos = np.arange(len(TLX_SUBSCALES)) + (j - 0.5) * width
        bp = ax.boxplot(
            vals, positions=pos, widths=width * 0.8, showfliers=False, patch_artist=True, medianprops={"color": "k"}
        )
        for patch in bp["boxes"]:
            patch.set_facecolor(_color(mod, j))
            patch.set_alpha(0.35)
        for p, v in zip(pos, vals):
            ax.scatter(p + rng.uniform(-0.05, 0.05, len(v)), v, s=8, color=_color(mod, j), zorder=3)
        ax.plot([], [], color=_color(mod, j), lw=6, alpha=0.5, label=mod)
    ymax = np.nanmax(per[list(TLX_SUBSCALES)].to_numpy(float))
    for i, s in enumerate(TLX_SUBSCALES):
        mark, _ = figure_mark(res, s)
        if mark:
            ax.text(i, ymax * 1.05, mark, ha="center", fontsize=8)
    ax.set_xticks(np.arange(len(TLX_SUBSCALES)), TLX_SUBSCALES)
    ax.set_ylim(top=ymax * 1.15 + 1e-9)
    ax.set_ylabel(res.subscale_scale)
    ax.set_title(f"NASA-TLX subscales per modality ({res.subscale_scale})\n{MARK_RULE}", fontsize=9)
    ax.legend()
    return fig


def figure_calibration(res: Results) -> Figure | None:
    """Calibration quality per participant against the acceptance thresholds (None without files)."""
    cal = res.calibration
    if len(cal) == 0:
        return None
    items = [
        ("pivot_rms_mm", "pivot RMS (mm)", "pivot_threshold_mm"),  # the pivot is accepted on its RMS
        ("pivot_max_mm", "pivot max (mm)", None),
        ("validation_median_mm", "eye-to-hand validation median (mm)", "hand_eye_threshold_mm"),
        ("headset_fre_mm", "headset FRE (mm)", "headset_threshold_mm"),
        ("headset_tre_mm", "headset TRE (mm)", None),
    ]
    items = [it for it in items if np.isfinite(cal[it[0]]).any()]
    if not items:
        return None
    fig = _new_figure(3.2 * len(items), 3.6)
    axes = np.atleast_1d(fig.subplots(1, len(items)))
    rng = np.random.default_rng(2)
    for ax, (col, label, thr) in zip(axes, items):
        v = cal[col].to_numpy(float)
        ax.scatter(rng.uniform(-0.1, 0.1, len(v)), v, s=16, color="#377eb8")
        if thr and np.isfinite(cal[thr]).any():
            ax.axhline(float(np.nanmedian(cal[thr])), color="#e41a1c", ls="--", lw=1, label="acceptance threshold")
            ax.legend(fontsize=7)
        ax.set_xticks([])
        ax.set_xlim(-0.5, 0.5)
        ax.set_ylim(bottom=0.0)
        ax.set_title(label, fontsize=9)
    fig.suptitle(f"Calibration quality, {len(cal)} participants", fontsize=9)
    return fig


FIGURES = (
    ("fig8ab_demonstrations_gmr", "Fig. 8a-b: demonstrations, GMR tube and reproduced trajectory", figure_fig8ab),
    ("fig8c_reproduction_errors", "Fig. 8c: e_tra and e_rcm over time during reproduction", figure_fig8c),
    (
        "fig9_performance",
        f"Fig. 9: L_tra (filtered), T_tot, V_avg and NASA-TLX total per modality. {MARK_RULE}.",
        figure_fig9,
    ),
    ("fig10_tlx_subscales", f"Fig. 10: NASA-TLX subscales per modality. {MARK_RULE}.", figure_fig10),
    ("calibration_quality", "Calibration quality", figure_calibration),
)


def select_shared_example(res: Results) -> AdaptedRunRecord | None:
    """The adapted run shown in the shared-control figure: the one with the most accepted via-points
    (then the fewest refused, the first participant and run); None without adapted runs."""
    runs = sorted(res.data.adapted_runs, key=lambda r: (-r.n_accepted, r.n_refused, r.participant_id, r.run))
    return runs[0] if runs else None


def figure_shared_control(res: Results) -> Figure | None:
    """A shared-control run in the top view: the learned mean with its +-2 sigma tube (the adapted
    modality's ``gmr.tsv``), the adapted desired trajectory the controller tracked, the executed tip,
    and the via-points (accepted, undone, refused).  None without adapted runs."""
    run = select_shared_example(res)
    if run is None:
        return None
    table = _read_run(run.path)
    if table is None:
        return None
    data = res.data
    fig = _new_figure(8, 6.5)
    ax = fig.subplots()
    gmr_path = data.gmr_paths.get((run.participant_id, run.learned_from or ""))
    if gmr_path is None and run.source:  # the gmr the sidecar names, relative to the data root
        candidate = data.root / run.source
        gmr_path = candidate if candidate.is_file() else None
    gmr = _read(gmr_path) if gmr_path is not None else None
    every = [table.points_mm]
    if gmr is not None:
        gp = gmr.points_mm
        ax.plot(gp[:, 0], gp[:, 1], color="k", lw=1.5, label=f"learned mean X_d ({run.learned_from or 'gmr.tsv'})")
        sd = _gmr_sd(gmr)
        if sd is not None:
            _plot_tube_xy(ax, gp, sd, label="learned +-2 sigma tube")
        every.append(gp)
    elif all(table.has(c) for c in ("learned_x_mm", "learned_y_mm")):
        ax.plot(
            table.column("learned_x_mm"),
            table.column("learned_y_mm"),
            color="k",
            lw=1.5,
            label="learned mean at the phase (no gmr.tsv: no tube)",
        )
    if all(table.has(c) for c in ("xd_mm", "yd_mm")):
        ax.plot(table.column("xd_mm"), table.column("yd_mm"), color="#1b9e77", lw=1.5, label="adapted desired")
    ax.plot(table.points_mm[:, 0], table.points_mm[:, 1], color="#e41a1c", lw=1.0, ls="--", label="executed tip")
    styles: dict[str, dict[str, Any]] = {
        "accepted": {"marker": "o", "color": "#7570b3", "s": 50},
        "undone": {"marker": "o", "facecolors": "none", "edgecolors": "#7570b3", "s": 50},
        "refused": {"marker": "x", "color": "#d95f02", "s": 50},
    }
    for kind, style in styles.items():
        pts = [
            v
            for v in run.log.via_points
            if (kind == "refused" and not v.accepted)
            or (kind == "undone" and v.accepted and v.undone_at_s is not None)
            or (kind == "accepted" and v.accepted and v.undone_at_s is None)
        ]
        if not pts:
            continue
        xy = np.array([v.point_mm[:2] for v in pts])
        ax.scatter(xy[:, 0], xy[:, 1], zorder=4, label=f"via-point {kind} ({len(pts)})", **style)
        for v, (x, y) in zip(pts, xy):
            ax.annotate(f"#{v.seq} t={v.t_s:.2f} s", (x, y), textcoords="offset points", xytext=(5, 5), fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    m = run.metrics
    ax.set_title(
        f"{run.participant_id} {run.condition} run {run.run} (top view, robot base frame)\n"
        f"via-points: {run.n_accepted} accepted, {run.n_refused} refused; "
        f"{100 * m.tube_fraction:.0f} % of the time inside the learned 2-sigma tube",
        fontsize=9,
    )
    _legend(ax, fontsize=7)
    return fig


#: Drawn only when the data hold shared-control runs (the report's "Shared control" section).
SHARED_FIGURES = (
    (
        "shared_control_run",
        "Shared control: an adapted run's desired trajectory and executed tip beside the learned 2-sigma tube "
        "(top view), with its via-points",
        figure_shared_control,
    ),
)
