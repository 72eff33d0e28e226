"""Every number the paper reports, beside ours (Fu et al., Sec. III-IV; Figs. 8-10).

The paper's values are transcribed from the paper's text (Sec. III-A, III-B2, IV-A to IV-C).  Our
side is computed from the analysed data; where the data lack the item (no calibration file, no
reproduction run), it says so instead of inventing a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from analysis.results import CONTROLLER_NAMES, MARK_RULE, Results, figure_mark

__all__ = ["PAPER", "STATEMENTS", "ComparisonRow", "floor_note", "paper_comparison"]

#: The paper's own words, verbatim (LaTeX markup dropped; "[...]" where the quote skips text), by
#: key: the only source of the "paper" column below.  A value the paper does not state is not
#: attributed to it; where the report needs one (a tracker rate, the name of the ± statistic) it is
#: said to be ours.
STATEMENTS: dict[str, tuple[str, str]] = {
    "participants": (
        "Sec. III-B2",
        "P = 10 healthy participants (8 males and 2 females), aged between 24-31 (Avg = 26.3, Std = 2.16)",
    ),
    "design": (
        "Sec. III-B1",
        "a tumor resection MIS task scenario is employed and comparative experiment is conducted with "
        "traditional kinesthetic teaching-based modality",
    ),
    "practice": ("Sec. III-B2", "the participants did practice with the task trajectories to avoid unfair comparison"),
    "repetitions": (
        "Sec. IV-A",
        "Fig. 8(a) illustrates the demonstration results for the tumor resection task with 6 repetitions.",
    ),
    "tracker": (
        "Sec. III-A1",
        "NDI Polaris Vicra, Northern Digital Inc., Canada), with 0.5mm tracking and repetition accuracy at 95% "
        "confidence interval",
    ),
    "pivot": ("Sec. IV-A", "obtained using the Pivot Calibration from 3D Slicer, with a maximum error of 0.384 mm"),
    "hand_eye": (
        "Sec. IV-A",
        "Tasi's algorithm calculates the transformation matrix between the NDI optical tracking system and the "
        "KUKA robot by adjusting robot to 50 different configurations",
    ),
    "validation": (
        "Sec. IV-A",
        "verified with a median value of 1.93 ± 0.34 mm in 8 different Cartesian positions within the primary "
        "workspace of the NDI device, in the dimension of approximately 60 × 50 × 50 cm",
    ),
    "rcm": ("Sec. IV-A", "The RCM position is collected as [-334.3, 523.5, 224.8] mm."),
    "reproduction": (
        "Sec. IV-A",
        "the trajectory tracking errors e_tra and the RCM error e_rcm for the reproduction of the learned desired "
        "trajectory X_d are calculated and shown in Fig. 8(c) with 0.4 mm and 4.5 mm maximum, respectively",
    ),
    "controller": (
        "Sec. II-D",
        "a null-space projector is implemented to deal with the task priority issue by leveraging robot's "
        "redundancy [...] q̇_w = Ẋ_w / J_w (15)",
    ),
    "scale": (
        "Sec. III-B3",
        "The total perceived workload from the NASA TLX questionnaire score is scaled in the range from 0 to 100.",
    ),
    "test": (
        "Sec. III-B3",
        "the Wilcoxon Rank-Sum test is exploited. A significant difference can be assessed with p -value < 0.05",
    ),
    "tlx_total": (
        "Sec. IV-C",
        "the kinesthetic teaching-based and the proposed robot learning framework received a score of "
        "32.14 ± 4.39 and 26.98 ± 4.75 , respectively. Also, the Wilcoxon Rank-Sum test calculates the "
        "p -value for the total score, which is 0.0231",
    ),
    "tlx_pd": (
        "Sec. IV-C",
        "A significant difference can be observed in the PD item, with average scores of 7.30 ± 1.53 for M1 "
        "and 4.37 ± 1.56 for M2, and with p -value result of 0.0021",
    ),
    "tlx_md": ("Sec. IV-C", "the MD item for M2 is a little higher than M1"),
    "tlx_other": ("Sec. IV-C", "No significant difference is observed for the rest workload indexes"),
    "L_tra": (
        "Sec. IV-B",
        "the AR-based robot learning framework achieves a lower Median and Standard Deviation (Std) value in "
        "the trajectory length L_tra performance index. p < 0.01 is observed",
    ),
    "T_tot": (
        "Sec. IV-B",
        "a significant difference with p < 0.001 [...] in the performance index time cost T_tot is observed, "
        "which means a higher demonstration efficiency",
    ),
    "V_avg": (
        "Sec. IV-B",
        "the average velocity V_avg in Fig. 9(c) for performing demonstrations is also higher than the "
        "kinesthetic teaching-based one",
    ),
    "stars": ("Fig. 9 caption", "(*, p < 0.05; **, p < 0.01; ***, p < 0.001)"),
    "robot": (
        "Sec. III-A",
        "A serial lightweight redundant robot (LWR 4+, KUKA, Germany) with 7-DoFs is utilized. [...] PC-1 is "
        "connected to the KUKA LWR 4+ robot through a User Datagram Protocol (UDP) and controls the robot "
        "through the FastResearchInterface (FRI) Library.",
    ),
}

# (key, what, the paper's value: only what STATEMENTS[key] says, condensed)
PAPER: tuple[tuple[str, str, str], ...] = (
    ("participants", "participants", "10 (8 m, 2 f), aged 24-31 (Avg 26.3, Std 2.16)"),
    ("design", "design", "M1 (kinesthetic) compared with M2 (AR-assisted); the design is not named"),
    ("repetitions", "demonstrations", "Fig. 8(a) shows 6 repetitions; the number per participant is not stated"),
    ("tracker", "tracker", "NDI Polaris Vicra, 0.5 mm tracking and repetition accuracy at 95 % CI; no rate stated"),
    ("pivot", "pivot calibration of the probe", "maximum error 0.384 mm (3D Slicer)"),
    ("hand_eye", "eye-to-hand calibration", "Tsai's algorithm on 50 robot configurations"),
    ("validation", "calibration validation", "median 1.93 ± 0.34 mm at 8 positions (~60 × 50 × 50 cm)"),
    ("rcm", "RCM position (robot base frame)", "[-334.3, 523.5, 224.8] mm"),
    ("controller", "reproduction controller", "eqs. (12)-(15): null-space RCM term of eq. (15)"),
    ("reproduction", "reproduction: e_tra max, e_rcm max", "0.4 mm, 4.5 mm (Fig. 8(c))"),
    ("scale", "NASA-TLX scale", "total perceived workload scaled from 0 to 100"),
    ("test", "statistical test", "Wilcoxon rank-sum; significant at p < 0.05"),
    ("tlx_total", "NASA-TLX total", "M1 32.14 ± 4.39, M2 26.98 ± 4.75 (a score of; ± not named), p = 0.0231"),
    ("tlx_pd", "NASA-TLX physical demand", "average scores M1 7.30 ± 1.53, M2 4.37 ± 1.56, p = 0.0021"),
    ("tlx_md", "NASA-TLX mental demand", "M2 a little higher than M1"),
    ("tlx_other", "NASA-TLX TD, PE, EF, FR", "no significant difference"),
    ("L_tra", "trajectory length L_tra", "M2 lower median and Std than M1, p < 0.01"),
    ("T_tot", "time T_tot", "p < 0.001; higher demonstration efficiency with M2"),
    ("V_avg", "average velocity V_avg", "M2 higher than M1"),
    ("stars", "significance marks", "* p < 0.05, ** p < 0.01, *** p < 0.001"),
    ("robot", "robot", "KUKA LWR 4+ (7-DoF), FRI library over UDP"),
)


@dataclass(frozen=True)
class ComparisonRow:
    """One line of the side-by-side table."""

    key: str
    what: str
    paper: str
    ours: str


def _fmt(v: float | None, digits: int = 2) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _g(v: float) -> str:
    """Three significant figures: reproduction errors span 1e-5 mm (simulation) to several mm."""
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.3g}"


def _p(v: float) -> str:
    if v is None or not np.isfinite(v):
        return "n/a"
    return f"{v:.2g}" if v < 0.001 else f"{v:.4f}"


def _stat(res: Results, metric: str, test: str) -> dict[str, Any]:
    d = res.stats_detail
    if d is None or len(d) == 0:
        return {}
    row = d[(d["metric"] == metric) & (d["test"] == test)]
    return row.iloc[0].to_dict() if len(row) else {}


def _mean_sd(row: dict[str, Any], mod: str) -> str:
    return f"{mod} {_fmt(row.get(f'mean_{mod}', math.nan))} ± {_fmt(row.get(f'sd_{mod}', math.nan))}"


def _floor(row: dict[str, Any]) -> str:
    """How close a p-value is to the smallest its test can give (the exact-test floor)."""
    p, floor = row.get("p_value", math.nan), row.get("p_floor", math.nan)
    if not (np.isfinite(p) and np.isfinite(floor)):
        return ""
    if p <= floor * (1 + 1e-9):
        return ", the smallest p this test can give at this n"
    return f", smallest possible {_p(floor)}"


def _tests(rs: dict[str, Any], sr: dict[str, Any]) -> str:
    return (
        f"rank-sum p = {_p(rs.get('p_value', math.nan))} (the paper's test{_floor(rs)}); signed-rank p = "
        f"{_p(sr.get('p_value', math.nan))} (primary, n = {sr.get('n', 0)} pairs{_floor(sr)})"
    )


def floor_note(res: Results) -> str:
    """One sentence on the primary test's floor at this study's n ("" without tests)."""
    d = res.stats_detail
    if d is None or len(d) == 0 or "p_floor" not in d:
        return ""
    sr = d[d["test"] == "signed_rank"]
    floors = sorted({(int(n), float(f)) for n, f in zip(sr["n"], sr["p_floor"]) if np.isfinite(f)})
    if not floors:
        return ""
    n, floor = floors[0]
    unreachable = "; *** (p < 0.001) cannot occur" if floor >= 0.001 else ""
    return f"With {n} pairs the exact signed-rank p cannot go below {_p(floor)}{unreachable}."


def _reproduction(res: Results) -> tuple[str, str]:
    """The controller row and the reproduction row: one line per controller form, eq. (15) first."""
    rep = res.reproduction
    if not len(rep):
        return "no reproduction runs in the data", "no reproduction runs in the data"
    forms = CONTROLLER_NAMES
    controllers = [c for c in ("paper", "priority", "") if c in set(rep["controller"])]
    controllers += sorted(set(rep["controller"]) - set(controllers))
    lines = []
    for c in controllers:
        g = rep[rep["controller"] == c]
        targets = ", ".join(sorted(set(g["target"])))
        models = "; ".join(sorted(set(g["execution_model"]) - {""})) or "execution model not recorded"
        lines.append(
            f"{forms.get(c, c)}: {_g(g['e_tra_max_mm'].max())} mm, {_g(g['e_rcm_max_mm'].max())} mm (worst of "
            f"{len(g)} run{'s' if len(g) != 1 else ''}, target {targets}, {models}; median of the maxima "
            f"{_g(g['e_tra_max_mm'].median())}, {_g(g['e_rcm_max_mm'].median())} mm)"
        )
    controller = "; ".join(f"{forms.get(c, c)} ({int((rep['controller'] == c).sum())} runs)" for c in controllers)
    return controller, " | ".join(lines)


def paper_comparison(res: Results) -> list[ComparisonRow]:
    """The side-by-side table: every number of the paper and ours."""
    data = res.data
    pair = res.pair or ("M1", "M2")
    a, b = pair
    parts = [p for p in data.participants.values() if p is not None]
    ours: dict[str, str] = {}
    ages = np.array([p.age for p in parts if p.age is not None], dtype=float)
    sexes = {s: sum(p.sex == s for p in parts) for s in ("m", "f", "x")}
    age = (
        f", age {ages.min():.0f}-{ages.max():.0f} (mean {ages.mean():.1f}, "
        f"sd {np.std(ages, ddof=1) if len(ages) > 1 else math.nan:.2f})"
        if len(ages)
        else ""
    )
    ours["participants"] = (
        f"{len(data.participants)} ({sexes['m']} m, {sexes['f']} "
        f"f{', ' + str(sexes['x']) + ' x' if sexes['x'] else ''}){age}"
    )
    orders = sorted({",".join(p.modality_order) for p in parts})
    ours["design"] = (
        f"within-subject (our reading of the paper): modalities {', '.join(data.modalities) or 'none'} "
        f"for every participant; orders {'; '.join(orders) or 'n/a'}"
    )
    if len(res.metrics):
        reps = res.metrics.groupby(["participant_id", "modality"]).size().groupby("modality").agg(["min", "max"])
        ours["repetitions"] = (
            "; ".join(
                f"{m}: {int(r['min'])}"
                + (f"-{int(r['max'])}" if r["max"] != r["min"] else "")
                + " usable per participant"
                for m, r in reps.iterrows()
            )
            + " (the number is our protocol's choice)"
        )
    else:
        ours["repetitions"] = "no usable demonstrations"
    trackers = sorted({(d.source_device, d.rate_hz) for d in data.demos if d.modality == b})
    ours["tracker"] = (
        "; ".join(f"{s} at {r:g} Hz" for s, r in trackers) + " (the rate is ours: the Vicra's data-sheet rate)"
        if trackers
        else "n/a"
    )
    robots = sorted({(d.source_device, d.rate_hz) for d in data.demos if d.modality == a})
    ours["robot"] = "; ".join(f"{s} at {r:g} Hz" for s, r in robots) or "n/a"
    cal = res.calibration
    if len(cal):
        ours["pivot"] = (
            f"maximum error median {_fmt(np.nanmedian(cal['pivot_max_mm']), 3)} mm (worst "
            f"{_fmt(np.nanmax(cal['pivot_max_mm']), 3)} mm) over {len(cal)} participants"
            if np.isfinite(cal["pivot_max_mm"]).any()
            else "no pivot section"
        )
        ours["hand_eye"] = (
            f"{_fmt(np.nanmedian(cal['hand_eye_n_poses']), 0)} configurations, "
            f"method {', '.join(sorted(set(cal['method']) - {''})) or 'n/a'}"
            if np.isfinite(cal["hand_eye_n_poses"]).any()
            else "no hand-eye section"
        )
        ours["validation"] = (
            f"median {_fmt(np.nanmedian(cal['validation_median_mm']))} ± "
            f"{_fmt(np.nanmedian(cal['validation_sd_mm']))} mm at "
            f"{_fmt(np.nanmedian(cal['validation_n']), 0)} positions (median over participants)"
            if np.isfinite(cal["validation_median_mm"]).any()
            else "no validation figures"
        )
    else:
        for k in ("pivot", "hand_eye", "validation"):
            ours[k] = "no calibration.json in the data"
    rcms = sorted({r.rcm_mm for r in data.runs if r.rcm_mm is not None})
    ours["rcm"] = (
        "; ".join("[" + ", ".join(f"{v:.1f}" for v in p) + "] mm" for p in rcms)
        if rcms
        else "not in the reproduction sidecars"
    )
    ours["controller"], ours["reproduction"] = _reproduction(res)
    per = res.per_participant
    weighted = (
        pd.to_numeric(per["tlx_weighted"], errors="coerce") if "tlx_weighted" in per else pd.Series([], dtype=float)
    )
    total = "tlx_weighted" if np.isfinite(weighted.to_numpy(dtype=float)).any() else "tlx_raw"
    rs, sr = _stat(res, total, "rank_sum"), _stat(res, total, "signed_rank")
    ours["scale"] = "raw TLX (mean rating) and weighted TLX (sum of w*r / 15), both 0-100"
    ours["test"] = "primary: Wilcoxon signed-rank on per-participant pairs; the paper's rank-sum beside it"
    ours["tlx_total"] = (
        f"{'weighted' if total == 'tlx_weighted' else 'raw'} TLX, mean ± sd (our reading of ±): "
        f"{_mean_sd(rs, a)}, {_mean_sd(rs, b)}; {_tests(rs, sr)}"
        if rs.get("n")
        else "no tlx.json in the data"
    )
    rs, sr = _stat(res, "PD", "rank_sum"), _stat(res, "PD", "signed_rank")
    ours["tlx_pd"] = (
        f"{res.subscale_scale} (the paper's values are consistent with this scale, and with 0-10 or 0-20 "
        f"ratings), mean ± sd: {_mean_sd(rs, a)}, {_mean_sd(rs, b)}; "
        f"{_tests(rs, sr)}, Holm {_p(sr.get('p_holm', math.nan))}"
        if rs.get("n")
        else "no tlx.json in the data"
    )
    rs, sr = _stat(res, "MD", "rank_sum"), _stat(res, "MD", "signed_rank")
    if rs.get("n"):
        diff = rs.get(f"mean_{b}", math.nan) - rs.get(f"mean_{a}", math.nan)
        ours["tlx_md"] = (
            f"{b} {'higher' if diff > 0 else 'lower'} than {a} by {_fmt(abs(diff))}; signed-rank p = "
            f"{_p(sr.get('p_value', math.nan))} ({figure_mark(res, 'MD')[0]} after Holm)"
        )
    else:
        ours["tlx_md"] = "no tlx.json in the data"
    others = []
    for s in ("TD", "PE", "EF", "FR"):
        sr = _stat(res, s, "signed_rank")
        if sr.get("n"):
            others.append(f"{s} p = {_p(sr.get('p_value', math.nan))} (Holm {_p(sr.get('p_holm', math.nan))})")
    ours["tlx_other"] = "signed-rank: " + ", ".join(others) if others else "no tlx.json in the data"
    for key, metric in (("L_tra", "L_tra_filtered_mm"), ("T_tot", "T_tot_s"), ("V_avg", "V_avg_mm_s")):
        rs, sr = _stat(res, metric, "rank_sum"), _stat(res, metric, "signed_rank")
        if not rs.get("n"):
            ours[key] = "no usable demonstrations"
            continue
        ours[key] = (
            f"median {a} {_fmt(rs.get(f'median_{a}'))}, {b} {_fmt(rs.get(f'median_{b}'))} "
            f"(sd {_fmt(rs.get(f'sd_{a}'))}, {_fmt(rs.get(f'sd_{b}'))}) of per-participant medians; {_tests(rs, sr)}"
        )
    if ours.get("L_tra", "").startswith("median"):
        ours["L_tra"] = "filtered length (docs/analysis.md), " + ours["L_tra"]
        raw = _stat(res, "L_tra_mm", "signed_rank")
        ours["L_tra"] += f"; eq. (16) on raw samples: signed-rank p = {_p(raw.get('p_value', math.nan))}"
    ours["stars"] = f"the same thresholds. {MARK_RULE}. {floor_note(res)}".strip()
    return [ComparisonRow(key, what, paper, ours.get(key, "n/a")) for key, what, paper in PAPER]
