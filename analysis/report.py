"""``study report``: a data root in, tables, figures and a self-contained HTML report out.

Written into ``out_dir``:

==========================  ===========================================================
``metrics.csv``             one row per usable demonstration (eq. (16), T_tot, V_avg)
``stats.csv``               one row per metric and test (rank-sum, signed-rank)
``reproduction.csv``        e_tra and e_rcm max/mean/RMS per reproduction run (eq. (17))
``per_participant.csv``     the unit of analysis: per participant and modality
``stats_detail.csv``        the tests with group summaries, Holm families, notes
``mixed_model.csv``         the mixed model's fixed effects
``power.csv``               follow-up planning
``calibration.csv``         calibration errors per participant
``shared_control_*.csv``    only with shared-control (M3) runs: per run, per participant,
                            NASA-TLX and its tests (:mod:`analysis.results`)
``demo_quality.csv``        samples, invalid samples and gaps per demonstration
``skipped.csv``             every file or participant left out, and why
``report.html``             everything above, figures embedded (base64 PNG)
``<figure>.png/.svg``       Figs. 8a-b, 8c, 9, 10 and calibration quality (and, with
                            shared-control runs, ``shared_control_run``)
``report.pdf``              optional: the figures and tables as PDF pages
==========================  ===========================================================

The data root is only read.  The files are written into a temporary folder beside ``out_dir`` and
moved into place only when every one is complete: a write that fails (a full disk, a read-only
folder) leaves no partial report, and an earlier report in ``out_dir`` stays as it was.
"""

from __future__ import annotations

import base64
import contextlib
import html
import logging
import math
import os
import shutil
import string
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from analysis.dataset import StudyData, find_data_root, load_study
from analysis.figures import FIGURES, SHARED_FIGURES, save_figure
from analysis.metrics import FILTER_CUTOFF_HZ, FILTER_ORDER, FILTER_RATE_HZ, rate_noise_table
from analysis.paper import floor_note, paper_comparison
from analysis.results import MARK_RULE, Results, compute_results, shared_min_pairs
from analysis.stats import DEFAULT_BOOTSTRAP, DEFAULT_SEED
from analysis.workers import Job, Workers
from study.data.jsonio import fsync_dir
from study.errors import StudyError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["ReportSummary", "build_report", "render_html"]

log = logging.getLogger(__name__)


@dataclass
class ReportSummary:
    """What :func:`build_report` wrote and what it left out."""

    out_dir: Path
    files: list[Path]
    n_participants: int
    n_demos: int
    synthetic: bool
    skipped: list[tuple[str, str]]
    figures_missing: list[str] = field(default_factory=list)
    results: Results | None = None


def _check_out_dir(root: Path, out_dir: Path) -> None:
    root_r, out_r = root.resolve(), out_dir.resolve()
    if out_r == root_r:
        raise StudyError(
            f"{out_dir}: the report must not be written into the data root itself; choose another --out folder"
        )
    try:
        rel = out_r.relative_to(root_r)
    except ValueError:
        return
    if rel.parts and rel.parts[0].startswith("sub-"):
        raise StudyError(
            f"{out_dir}: lies inside a participant folder of the data root; choose a folder outside {root}"
        )


def _fmt_cell(v: object) -> str:
    if isinstance(v, (float, np.floating)):
        if math.isinf(float(v)):
            return "∞" if v > 0 else "-∞"
        if not math.isfinite(float(v)):
            return "n/a"
        a = abs(float(v))
        if a != 0 and (a < 1e-3 or a >= 1e6):
            return f"{float(v):.3g}"
        return (
            f"{float(v):.4g}" if a < 1 else f"{float(v):.4f}".rstrip("0").rstrip(".") if a < 1000 else f"{float(v):.1f}"
        )
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    return html.escape(str(v))


def _table(df: pd.DataFrame, empty: str, max_rows: int | None = None) -> str:
    if df is None or len(df) == 0:
        return f'<p class="note">{html.escape(empty)}</p>'
    shown = df if max_rows is None or len(df) <= max_rows else df.head(max_rows)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in shown.columns)
    body = []
    for row in shown.itertuples(index=False):
        cells = []
        for v in row:
            cls = (
                ' class="num"'
                if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                else ""
            )
            cells.append(f"<td{cls}>{_fmt_cell(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = (
        f'<p class="note">First {max_rows} of {len(df)} rows; all of them are in the CSV file.</p>'
        if shown is not df
        else ""
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>{more}"


def _list(items: list[str], empty: str) -> str:
    if not items:
        return f'<p class="note">{html.escape(empty)}</p>'
    return "<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items) + "</ul>"


def _methods(res: Results) -> str:
    a, b = res.pair or ("first", "second")
    return f"""<ul>
<li><b>Demonstration metrics</b> (<code>metrics.csv</code>, definitions in <code>docs/analysis.md</code>):
T_tot = time from the first to the last sample (the clock runs while the markers are hidden);
<code>T_valid_s</code> = the time in segments whose two samples are valid; V_avg = L_tra / T_tot.
<b>L_tra, the primary length, is the filtered length</b> (<code>L_tra_filtered_mm</code>): each unbroken run of
valid samples resampled to {FILTER_RATE_HZ:g} Hz and low-pass filtered (zero-lag Butterworth, order
{FILTER_ORDER} run forwards and backwards, {FILTER_CUTOFF_HZ:g} Hz per pass), so that the device's rate and
noise do not change it; gaps are never bridged.
Eq. (16) on the recorded samples
(<code>L_tra_mm</code>) is beside it; see the rate and noise table under Demonstration quality.</li>
<li><b>Unit of analysis of the tests: the participant.</b> For the demonstration metrics each participant contributes
the median of their demonstrations in each modality; TLX scores are one questionnaire per participant and modality.</li>
<li><b>Primary test</b> (the design is within-subject: our reading, the paper does not name it): Wilcoxon signed-rank
on the per-participant pairs (<code>scipy.stats.wilcoxon</code>, default arguments: exact up to 50 pairs, so with
n pairs no p below 2/2<sup>n</sup>). <b>The paper's test</b>, reported for comparison: Wilcoxon rank-sum, two-sided
(<code>scipy.stats.mannwhitneyu</code>, method auto), which ignores the pairing.
The rank-sum over pooled demonstrations is in <code>stats_detail.csv</code> only: \
demonstrations of one person are not independent.</li>
<li><b>Effect sizes</b>: rank-biserial correlations (matched-pairs for the signed-rank test), \
positive when {a} &gt; {b},
with percentile-bootstrap 95 % CIs ({res.n_boot} resamples, seed {res.seed}; \
participants resampled for the paired test); no CI under complete separation, where the bootstrap has one value.</li>
<li><b>Multiple comparisons</b>: Holm within families, per test: the three demonstration metrics (filtered L_tra,
T_tot, V_avg); the two TLX totals; the six TLX subscales; eq. (16)'s raw length on its own.
<code>p_holm</code> is the corrected p-value. {MARK_RULE}: the same rule in every figure and table.</li>
<li><b>NASA-TLX scaling</b>: raw TLX = mean of the six ratings (0-100); weighted TLX = &Sigma; w&middot;r / 15 (0-100).
Subscales are compared as <b>{res.subscale_scale}</b>; \
the paper's subscale values (7.30, 4.37) are consistent with the weighted adjusted scale (and with 0-10 or 0-20
ratings): the paper does not say which.</li>
<li><b>Learning effects</b>: linear mixed model over all demonstrations \
(metric ~ modality + repetition, random intercept per participant).</li>
</ul>"""


def _banner(data: StudyData) -> str:
    if not data.synthetic:
        return ""
    return (
        '<div class="banner">SYNTHETIC DATA: these results come from simulated participants and devices, '
        "not from people." + _list(data.synthetic_reasons, "") + "</div>"
    )


def _quality(res: Results) -> str:
    q = res.quality
    if len(q) == 0:
        return '<p class="note">No usable demonstrations.</p>'
    parts = []
    for mod, g in q.groupby("modality"):
        rates = ", ".join(f"{r:g}" for r in sorted(set(g["rate_hz"].dropna())))
        parts.append(
            f"{mod}: {len(g)} demos, {int(g['n_samples'].sum())} samples at {rates or 'unknown'} Hz, "
            f"invalid fraction median {g['invalid_fraction'].median():.3f} (max {g['invalid_fraction'].max():.3f}), "
            f"{int((g['n_invalid'] > 0).sum())} demos with gaps totalling {g['gap_s'].sum():.2f} s"
        )
    with_gaps = q[q["n_invalid"] > 0]
    return _list(parts, "") + _table(with_gaps, "No demonstration has invalid samples.", max_rows=50)


def _figures_html(fig_files: list[tuple[str, str, dict[str, Path]]], missing: list[str]) -> str:
    out = []
    for name, caption, paths in fig_files:
        b64 = base64.b64encode(paths["png"].read_bytes()).decode("ascii")
        out.append(
            f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{html.escape(caption)} "
            f"(<code>{paths['png'].name}</code>, <code>{paths['svg'].name}</code>)</figcaption></figure>"
        )
    if missing:
        out.append(_list(missing, ""))
    return "\n".join(out)


def _rate_noise() -> tuple[str, str]:
    """The measured effect of sampling rate and noise on both lengths (:func:`analysis.metrics.rate_noise_table`)."""
    table = rate_noise_table()
    spread = {c: float(table[c].max() - table[c].min()) for c in ("L_tra_raw_pct", "L_tra_filtered_pct")}
    intro = (
        "One simulated hand motion (a known curve with tremor), sampled at each rate with white noise of each "
        "size, measured both ways as % of its true length. Eq. (16) on the raw samples grows with noise times "
        f"rate (spread {spread['L_tra_raw_pct']:.1f} points across the cells); the filtered length moves by "
        f"{spread['L_tra_filtered_pct']:.1f} points. The report's primary L_tra is the filtered one."
    )
    return intro, _table(table, "")


def _shared_section(res: Results, fig_files: list[tuple[str, str, dict[str, Path]]], missing_figs: list[str]) -> str:
    """The "Shared control" section; "" when the data hold no shared-control runs."""
    if not res.has_shared:
        return ""
    data = res.data
    conditions = ", ".join(data.conditions)
    refs = sorted({c.split(" vs ")[1] for c in res.shared_stats["comparison"]}) if len(res.shared_stats) else []
    n_run_people = res.shared_runs["participant_id"].nunique()
    n_tlx_people = len({pid for pid, _ in data.condition_tlx})
    n_tests = int(np.isfinite(res.shared_stats["p_value"].to_numpy(float)).sum()) if len(res.shared_stats) else 0
    tested = (
        f"{n_tests} of {len(res.shared_stats)} tests run, Holm-corrected together"
        if n_tests
        else f"none tested: fewer than {shared_min_pairs()} participants have both questionnaires of a comparison"
    )
    tlx_summary = (
        res.shared_tlx.groupby("condition")[["tlx_raw", "tlx_weighted"]]
        .agg(["count", "median"])
        .set_axis(["n_raw", "median_raw", "n_weighted", "median_weighted"], axis=1)
        .reset_index()
        if len(res.shared_tlx)
        else pd.DataFrame()
    )
    return f"""

<h2>Shared control ({html.escape(conditions)})</h2>
<p class="note">The operator adjusted the learned trajectory while the robot followed it (via-points ahead of the
phase, holds; <code>docs/analysis.md</code>). {len(res.shared_runs)} adapted runs of {n_run_people} participants.
Per run (<code>shared_control_runs.csv</code>): <code>deviation_*_mm</code> = max and RMS of |tip &minus; learned
mean at the phase|; <code>tube_fraction</code> = fraction of the run's time with the tip inside the learned 2&sigma;
tube (<code>learned_mahalanobis</code> &le; 2), <code>tube_fraction_outside</code> the same outside every accepted
via-point's window (phase within the correlation time of it, while it stood: where the operator said nothing);
e_tra to the adapted desired trajectory and e_rcm (eq. (17)); via-points accepted, refused and undone; the time
held (from each hold to its resume).</p>
{_table(res.shared_runs, "No shared-control runs.", max_rows=100)}
<h3>Per participant (median of the runs)</h3>
{_table(res.shared_per_participant, "No shared-control runs.", max_rows=100)}
<h3>NASA-TLX: {html.escape(conditions)} beside {html.escape(", ".join(refs) or "the modalities")}</h3>
<p class="note">The same questionnaire and scoring as above (<code>shared_control_tlx.csv</code>); {n_tlx_people}
participants have a {html.escape(conditions)} <code>tlx.json</code>. Wilcoxon signed-rank on the per-participant
pairs, effect size the matched-pairs rank-biserial correlation, positive when {html.escape(conditions)} is larger
(more workload), with a bootstrap 95 % CI ({res.n_boot} resamples, seed {res.seed}); <code>n</code> = the
participants with both questionnaires. A comparison with fewer than {shared_min_pairs()} of them is not tested
(the exact test cannot reach p &lt; 0.05). One Holm family: the tests of this section ({tested}).</p>
{_table(tlx_summary, "No NASA-TLX for the condition.")}
{_table(res.shared_stats, "No tests.")}
{_figures_html(fig_files, missing_figs)}"""


def render_html(
    res: Results,
    fig_files: list[tuple[str, str, dict[str, Path]]],
    missing_figs: list[str],
    files: list[str],
    shared_figs: tuple[list[tuple[str, str, dict[str, Path]]], list[str]] = ([], []),
) -> str:
    """Fill the report template (``analysis/templates/report.html``, :class:`string.Template`)."""
    from study import __version__

    data = res.data
    template = string.Template(
        resources.files("analysis").joinpath("templates/report.html").read_text(encoding="utf-8")
    )
    a, b = res.pair or ("-", "-")
    paper = pd.DataFrame([(r.what, r.paper, r.ours) for r in paper_comparison(res)], columns=["item", "paper", "ours"])
    summary_cols = [c for c in res.stats_detail.columns if c.startswith(("n_", "median_", "mean_", "sd_"))]
    summary = (
        res.stats_detail[res.stats_detail["test"] == "signed_rank"][["metric", "unit", "scale", *summary_cols]]
        if len(res.stats_detail) and "unit" in res.stats_detail
        else pd.DataFrame()
    )
    stats = (
        res.stats_detail[
            [
                "metric",
                "test",
                "n",
                "statistic",
                "p_value",
                "p_holm",
                "p_floor",
                "effect_size",
                "ci_low",
                "ci_high",
                "stars",
                "note",
            ]
        ]
        if len(res.stats_detail) and "stars" in res.stats_detail
        else res.stats
    )
    notes = list(data.notes) + list(res.notes)
    rate_noise_intro, rate_noise = _rate_noise()
    return template.substitute(
        title="AR-assisted robot learning study: report" + (" (SYNTHETIC DATA)" if data.synthetic else ""),
        banner=_banner(data),
        data_root=html.escape(data.root.name),
        generated_utc=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        version=html.escape(__version__),
        n_participants=len(data.participants),
        n_demos=len(data.demos),
        modalities=html.escape(", ".join(data.modalities) or "none"),
        comparison=html.escape(f"{a} vs {b}" if res.pair else "not possible (fewer than two modalities)"),
        methods=_methods(res),
        mark_rule=html.escape(MARK_RULE),
        floor_note=html.escape(floor_note(res)),
        rate_noise_intro=html.escape(rate_noise_intro),
        rate_noise_table=rate_noise,
        paper_table=_table(paper, ""),
        figures=_figures_html(fig_files, missing_figs),
        first=html.escape(a),
        second=html.escape(b),
        n_boot=res.n_boot,
        seed=res.seed,
        subscale_scale=html.escape(res.subscale_scale),
        stats_table=_table(stats, "No tests: the comparison needs two modalities."),
        summary_table=_table(summary, "No group summaries."),
        mixed_table=_table(res.mixed, "No mixed model."),
        power_table=_table(res.power, "No power analysis."),
        reproduction_table=_table(
            res.reproduction, "No reproduction runs in the data (reproduction/run-<k>.tsv).", max_rows=100
        ),
        shared_control=_shared_section(res, *shared_figs),
        calibration_table=_table(res.calibration, "No calibration.json in the data.", max_rows=100),
        quality=_quality(res),
        skipped=_table(
            pd.DataFrame([(s.what, s.reason) for s in data.skipped], columns=["what", "why skipped"]),
            "Nothing was skipped.",
            max_rows=200,
        ),
        notes=_list(
            notes[:200] + ([f"... and {len(notes) - 200} more notes of the same kinds"] if len(notes) > 200 else []),
            "No further notes.",
        ),
        files=_list(files, ""),
    )


def _write_pdf(path: Path, res: Results, figs: list[Figure]) -> None:
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    with PdfPages(path) as pdf:
        page = Figure(figsize=(8.27, 11.69))
        text = ["AR-assisted robot learning study: report", ""]
        if res.data.synthetic:
            text += ["SYNTHETIC DATA: simulated participants and devices", ""]
        text += [
            f"{len(res.data.participants)} participants, {len(res.data.demos)} demonstrations",
            "",
            "Primary test: Wilcoxon signed-rank on per-participant values",
            MARK_RULE,
            "",
        ]
        for r in res.stats.itertuples():
            text.append(
                f"{r.metric:14s} {r.test:12s} n={r.n:<4d} p={r.p_value:.3g}  "
                f"p_holm={r.p_holm:.3g}  r={r.effect_size:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]"
            )
        text += ["", "The paper beside ours:"]
        for row in paper_comparison(res):
            text.append(f"- {row.what}: paper {row.paper}")
            text.append(f"    ours {row.ours}")
        page.text(0.04, 0.98, "\n".join(text), va="top", ha="left", family="monospace", fontsize=5.5, wrap=True)
        pdf.savefig(page)
        for fig in figs:
            pdf.savefig(fig)


def _stage_folder(out: Path) -> Path:
    """A new temporary folder beside ``out`` (same file system, so the final move is a rename)."""
    if out.exists() and not out.is_dir():
        raise StudyError(f"{out}: not a folder (a file of that name exists); choose another --out folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = out.parent / f".{out.name}.{uuid.uuid4().hex[:12]}.tmp"
        os.mkdir(stage)  # the umask's permissions, as the folder made directly would have
        return stage
    except OSError as exc:
        raise StudyError(
            f"{out}: cannot write the report ({exc.strerror or exc}); nothing was written. "
            "Choose a --out folder in a place you can write to"
        ) from None


def _report_names() -> set[str]:
    """Every file name a report can have (so a new report removes what an earlier one left)."""
    names = {f"{n}.csv" for n in (*_TABLES, *_SHARED_TABLES)} | {"skipped.csv", "report.html", "report.pdf"}
    names |= {f"{name}.{ext}" for name, _, _ in (*FIGURES, *SHARED_FIGURES) for ext in ("png", "svg")}
    return names


def _move_into_place(stage: Path, out: Path, names: list[str]) -> None:
    """Move the complete report from ``stage`` to ``out``: a rename if ``out`` is new, else file by file.

    In an existing folder only report files are replaced or removed (other files there are kept).
    """
    if not out.exists():
        os.rename(stage, out)
        fsync_dir(out.parent)
        return
    clash = [n for n in names if (out / n).is_dir()]
    if clash:
        raise StudyError(f"{out}: {', '.join(clash)} is a folder; remove it or choose another --out folder")
    for name in names:
        os.replace(stage / name, out / name)
    for name in _report_names() - set(names):  # an earlier report's figure or PDF this one has not
        path = out / name
        if path.is_file():
            path.unlink()
    fsync_dir(out)
    shutil.rmtree(stage, ignore_errors=True)


_TABLES = (
    "metrics",
    "stats",
    "reproduction",
    "per_participant",
    "stats_detail",
    "mixed_model",
    "power",
    "calibration",
    "demo_quality",
)
#: Written only when the data hold shared-control runs.
_SHARED_TABLES = (
    "shared_control_runs",
    "shared_control_per_participant",
    "shared_control_tlx",
    "shared_control_stats",
)


def _draw_figure(
    make: Callable[[Results], Figure | None], res: Results, out: Path, name: str, synthetic: bool
) -> tuple[dict[str, Path], Figure] | None:
    """Draw one figure and write its PNG and SVG into ``out``; None when the data lack what it shows."""
    fig = make(res)
    if fig is None:
        return None
    return save_figure(fig, out, name, synthetic=synthetic), fig


def _draw_figure_files(
    make: Callable[[Results], Figure | None], res: Results, out: Path, name: str, synthetic: bool
) -> tuple[dict[str, Path], None] | None:
    """:func:`_draw_figure` in a worker: the files only (the figure itself stays there)."""
    drawn = _draw_figure(make, res, out, name, synthetic)
    return None if drawn is None else (drawn[0], None)


FigureJobs = list[tuple[str, str, "Job[tuple[dict[str, Path], Figure | None] | None]"]]


def _submit_figures(
    table: tuple[tuple[str, str, Callable[[Results], Figure | None]], ...], res: Results, out: Path, workers: Workers
) -> FigureJobs:
    """One job per figure of ``table`` (name, caption, drawing function)."""
    draw = _draw_figure_files if workers.n > 1 else _draw_figure  # the PDF pages need the figures here
    return [
        (name, caption, workers.submit(draw, make, res, out, name, res.data.synthetic)) for name, caption, make in table
    ]


def _collect_figures(
    jobs: FigureJobs, written: list[Path], figs: list[Figure]
) -> tuple[list[tuple[str, str, dict[str, Path]]], list[str]]:
    """The figures drawn (name, caption, files) and a note for each one not drawn, in ``jobs`` order."""
    files: list[tuple[str, str, dict[str, Path]]] = []
    missing: list[str] = []
    for name, caption, job in jobs:
        try:
            drawn = job.result()
        except Exception as exc:  # a figure must never stop the report; say what failed
            log.exception("figure %s failed", name)
            missing.append(f"{caption}: not drawn ({type(exc).__name__}: {exc})")
            continue
        if drawn is None:
            missing.append(f"{caption}: not drawn, the data lack what it shows")
            continue
        paths, fig = drawn
        written.extend(paths.values())
        files.append((name, caption, paths))
        if fig is not None:
            figs.append(fig)
    return files, missing


def _write_report(
    out: Path, res: Results, *, pdf: bool, figures: bool, workers: Workers
) -> tuple[list[Path], list[str]]:
    """Write every report file into the (new, empty) folder ``out``; returns the files and the figures missing.

    The figures are drawn by ``workers`` (here with one, or for a PDF, which needs them here) while
    the tables are written.
    """
    figure_workers = workers if not pdf else Workers(1)
    jobs = _submit_figures(FIGURES, res, out, figure_workers) if figures else []
    shared_jobs = _submit_figures(SHARED_FIGURES, res, out, figure_workers) if figures and res.has_shared else []
    try:
        return _write_files(out, res, pdf=pdf, figures=figures, jobs=jobs, shared_jobs=shared_jobs)
    except BaseException:
        for _, _, job in (*jobs, *shared_jobs):  # none may write into ``out`` once this returns
            job.abandon()
        raise


def _write_files(
    out: Path, res: Results, *, pdf: bool, figures: bool, jobs: FigureJobs, shared_jobs: FigureJobs
) -> tuple[list[Path], list[str]]:
    """:func:`_write_report` once the figure jobs are submitted."""
    data = res.data
    written: list[Path] = []

    def csv(df: pd.DataFrame, name: str) -> None:
        path = out / name
        df.to_csv(path, index=False, float_format="%.10g", na_rep="nan", lineterminator="\n")
        written.append(path)

    frames = {
        "metrics": res.metrics,
        "stats": res.stats,
        "reproduction": res.reproduction,
        "per_participant": res.per_participant,
        "stats_detail": res.stats_detail,
        "mixed_model": res.mixed,
        "power": res.power,
        "calibration": res.calibration,
        "demo_quality": res.quality,
    }
    for name in _TABLES:
        csv(frames[name], f"{name}.csv")
    csv(pd.DataFrame([(s.what, s.reason) for s in data.skipped], columns=["what", "reason"]), "skipped.csv")
    figs: list[Figure] = []
    fig_files, missing = _collect_figures(jobs, written, figs)
    if not figures:
        missing.append("figures were not requested")
    shared_files: list[tuple[str, str, dict[str, Path]]] = []
    shared_missing: list[str] = []
    if res.has_shared:  # nothing of this without shared-control runs: the report stays as it was
        shared_frames = dict(
            zip(_SHARED_TABLES, (res.shared_runs, res.shared_per_participant, res.shared_tlx, res.shared_stats))
        )
        for name in _SHARED_TABLES:
            csv(shared_frames[name], f"{name}.csv")
        shared_files, shared_missing = _collect_figures(shared_jobs, written, figs)
        if not figures:
            shared_missing.append("figures were not requested")
    names = [p.name for p in written] + ["report.html"] + (["report.pdf"] if pdf else [])
    html_path = out / "report.html"
    html_path.write_text(render_html(res, fig_files, missing, names, (shared_files, shared_missing)), encoding="utf-8")
    written.append(html_path)
    if pdf:
        _write_pdf(out / "report.pdf", res, figs)
        written.append(out / "report.pdf")
    for path in written:  # on disk before the move, so a power cut leaves the old or the new report
        with open(path, "rb") as f:
            os.fsync(f.fileno())
    return written, missing


def build_report(
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    pdf: bool = False,
    n_boot: int = DEFAULT_BOOTSTRAP,
    seed: int = DEFAULT_SEED,
    figures: bool = True,
    workers: Workers | None = None,
) -> ReportSummary:
    """Analyse a data root and write the report files into ``out_dir``.

    Parameters
    ----------
    data_dir : path-like
        The data root (``participants.tsv`` and ``sub-*``), or the folder ``study demo --out`` wrote.
    out_dir : path-like
        Created if needed; existing report files in it are replaced (other files are kept), only
        once the whole new report is written.
    pdf : bool
        Also write ``report.pdf``.
    n_boot, seed : int
        Bootstrap resamples and seed of the effect-size CIs.
    figures : bool
        Draw the figures (False: tables and HTML only, for quick runs).
    workers : Workers, optional
        The worker processes for the reading, the mixed-model fits, the power table and the
        figures: the caller's, started earlier, or (default) the report's own, one per usable core
        (:class:`analysis.workers.Workers`); ``Workers(1)`` does all of it in this process.  The
        report is the same for any number.

    Raises
    ------
    StudyError
        The data folder is not a data root, ``participants.tsv`` is not a readable registry file,
        ``out_dir`` lies inside a participant's folder or is a file, or the report cannot be written
        (the message says why; no partial report is left).
    """
    root = find_data_root(data_dir)
    out = Path(out_dir)
    _check_out_dir(root, out)
    # the report's own workers unless given: started now, so that their start overlaps the reading
    with Workers() if workers is None else contextlib.nullcontext(workers) as workers:
        data = load_study(root, workers=workers)
        res = compute_results(data, n_boot=n_boot, seed=seed, workers=workers)
        stage = _stage_folder(out)
        try:
            written, missing = _write_report(stage, res, pdf=pdf, figures=figures, workers=workers)
            _move_into_place(stage, out, [p.name for p in written])
        except OSError as exc:
            shutil.rmtree(stage, ignore_errors=True)
            earlier = "the earlier report there is unchanged" if out.is_dir() else "nothing was written"
            raise StudyError(
                f"{out}: cannot write the report ({exc.strerror or exc}); {earlier}. "
                "Free some space or choose a writable --out folder, then run the report again"
            ) from None
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    written = [out / p.name for p in written]
    log.info("report of %d participants, %d demos written to %s", len(data.participants), len(data.demos), out)
    return ReportSummary(
        out_dir=out,
        files=written,
        n_participants=len(data.participants),
        n_demos=len(data.demos),
        synthetic=data.synthetic,
        skipped=[(s.what, s.reason) for s in data.skipped],
        figures_missing=missing,
        results=res,
    )
