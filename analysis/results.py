"""From a loaded study to the report's tables (pandas DataFrames), no plotting and no files.

Tables
------
``metrics``      one row per demonstration (``metrics.csv``).
``quality``      the same demonstrations with sample counts, gaps and device (``demo_quality.csv``).
``per_participant``  per participant and modality: medians of the demonstration metrics and the
                 TLX scores -- the unit of analysis of the tests (``per_participant.csv``).
``stats``        one row per metric and test (``stats.csv``).
``stats_detail`` the same with group summaries, the Holm family, stars and notes, plus the rank-sum
                 test over pooled demonstrations for comparison (``stats_detail.csv``).
``mixed``        mixed-model fixed effects per demonstration metric (``mixed_model.csv``).
``power``        follow-up planning per metric (``power.csv``).
``reproduction`` e_tra and e_rcm max/mean/RMS per run (``reproduction.csv``).
``calibration``  calibration errors per participant (``calibration.csv``).

Only when the data hold shared-control (M3) runs (else these tables are empty and the report
has no shared-control section):

``shared_runs``  one row per adapted run (``shared_control_runs.csv``).
``shared_per_participant``  per participant and condition: the medians of the runs
                 (``shared_control_per_participant.csv``).
``shared_tlx``   the NASA-TLX totals of each participant after M1, M2 and M3 (``shared_control_tlx.csv``).
``shared_stats`` signed-rank tests of the TLX totals, M3 against each modality, Holm-corrected
                 within the section (``shared_control_stats.csv``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from analysis.dataset import TLX_SUBSCALES, StudyData
from analysis.stats import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_SEED,
    MixedModelResult,
    holm,
    mixed_model,
    p_value_floor,
    power_analysis,
    rank_sum,
    signed_rank,
    significance_stars,
)
from analysis.workers import Job, Workers

__all__ = [
    "DEMO_METRICS",
    "METRICS_COLUMNS",
    "STATS_COLUMNS",
    "STATS_METRICS",
    "CONTROLLER_NAMES",
    "MARK_RULE",
    "MARK_TEST",
    "figure_mark",
    "REPRODUCTION_COLUMNS",
    "SHARED_METRICS",
    "SHARED_RUN_COLUMNS",
    "SHARED_STATS_COLUMNS",
    "Results",
    "shared_min_pairs",
    "compute_results",
]

log = logging.getLogger(__name__)

#: per-participant demonstration metrics, tested; the filtered length is the primary L_tra
#: (docs/analysis.md), eq. (16) on the raw samples stays beside it
DEMO_METRICS = ("L_tra_filtered_mm", "L_tra_mm", "T_tot_s", "V_avg_mm_s")
STATS_METRICS = DEMO_METRICS + ("tlx_raw", "tlx_weighted") + TLX_SUBSCALES
METRICS_COLUMNS = (
    "participant_id",
    "modality",
    "demo",
    "L_tra_filtered_mm",
    "L_tra_mm",
    "T_tot_s",
    "V_avg_mm_s",
    "T_valid_s",
    "V_valid_mm_s",
    "invalid_fraction",
)
STATS_COLUMNS = ("metric", "test", "n", "statistic", "p_value", "p_holm", "effect_size", "ci_low", "ci_high")
#: How the report names a run's null-space RCM term (``RunRecord.controller``, docs/robot.md)
CONTROLLER_NAMES = {"paper": "eq. (15) as printed", "priority": "task priority (Siciliano-Slotine)", "": "not recorded"}
#: The one rule behind every significance mark (figures, tables): stated under each figure.
MARK_TEST = "signed_rank"
MARK_RULE = (
    "Marks: Wilcoxon signed-rank on per-participant pairs (the primary test), Holm-corrected within its "
    "family; * p < 0.05, ** p < 0.01, *** p < 0.001, n.s. otherwise"
)
REPRODUCTION_COLUMNS = (
    "participant_id",
    "run",
    "modality",
    "source",
    "target",
    "controller",
    "execution_model",
    "n_samples",
    "duration_s",
    "e_tra_max_mm",
    "e_tra_mean_mm",
    "e_tra_rms_mm",
    "e_rcm_max_mm",
    "e_rcm_mean_mm",
    "e_rcm_rms_mm",
    "e_tra_source",
    "e_rcm_source",
)
#: per-run shared-control metrics; the per-participant table holds their medians
SHARED_METRICS = (
    "deviation_max_mm",
    "deviation_rms_mm",
    "tube_fraction",
    "tube_fraction_outside",
    "e_tra_max_mm",
    "e_tra_rms_mm",
    "e_rcm_max_mm",
    "e_rcm_rms_mm",
    "n_accepted",
    "n_refused",
    "held_s",
)
SHARED_RUN_COLUMNS = (
    "participant_id",
    "condition",
    "run",
    "learned_from",
    "source",
    "target",
    "controller",
    "n_samples",
    "duration_s",
    "deviation_max_mm",
    "deviation_rms_mm",
    "tube_fraction",
    "tube_fraction_outside",
    "time_outside_s",
    "e_tra_max_mm",
    "e_tra_rms_mm",
    "e_rcm_max_mm",
    "e_rcm_rms_mm",
    "n_accepted",
    "n_refused",
    "n_undone",
    "held_s",
    "e_tra_source",
    "e_rcm_source",
)
SHARED_TLX_METRICS = ("tlx_raw", "tlx_weighted")
SHARED_STATS_COLUMNS = (
    "metric",
    "comparison",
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
    "median_condition",
    "median_reference",
    "note",
)
# Holm families: the tests within one family are corrected together (docs/analysis.md).
FAMILIES = (
    {m: "demonstration" for m in ("L_tra_filtered_mm", "T_tot_s", "V_avg_mm_s")}
    | {"L_tra_mm": "demonstration_raw_length"}  # eq. (16) on raw samples: beside the primary length
    | {"tlx_raw": "tlx_total", "tlx_weighted": "tlx_total"}
    | {s: "tlx_subscale" for s in TLX_SUBSCALES}
)
POWER_COLUMNS = [
    "metric",
    "n_pairs",
    "effect_dz",
    "power_signed_rank",
    "n_pairs_signed_rank_80",
    "power_t_test",
    "n_pairs_t_test_80",
    "effect_d_between",
    "n_per_group_independent_80",
    "note",
]
UNIT_DEMO = "participant (median of that participant's demonstrations per modality)"
UNIT_TLX = "participant (one questionnaire per modality)"


@dataclass
class Results:
    """The report's tables and what they were computed from."""

    data: StudyData
    pair: tuple[str, str] | None
    metrics: pd.DataFrame
    quality: pd.DataFrame
    per_participant: pd.DataFrame
    stats: pd.DataFrame
    stats_detail: pd.DataFrame
    mixed: pd.DataFrame
    power: pd.DataFrame
    reproduction: pd.DataFrame
    calibration: pd.DataFrame
    subscale_scale: str
    n_boot: int
    seed: int
    notes: list[str] = field(default_factory=list)
    shared_runs: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(SHARED_RUN_COLUMNS)))
    shared_per_participant: pd.DataFrame = field(default_factory=pd.DataFrame)
    shared_tlx: pd.DataFrame = field(default_factory=pd.DataFrame)
    shared_stats: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(SHARED_STATS_COLUMNS)))

    @property
    def has_shared(self) -> bool:
        """The data hold usable shared-control runs (the report then has its section)."""
        return len(self.shared_runs) > 0


def _metrics_tables(data: StudyData) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows, quality = [], []
    for d in data.demos:
        m = d.metrics
        rows.append(
            (
                d.participant_id,
                d.modality,
                d.demo,
                m.L_tra_filtered_mm,
                m.L_tra_mm,
                m.T_tot_s,
                m.V_avg_mm_s,
                m.T_valid_s,
                m.V_valid_mm_s,
                m.invalid_fraction,
            )
        )
        quality.append(
            (
                d.participant_id,
                d.modality,
                d.demo,
                m.n_samples,
                m.n_invalid,
                m.invalid_fraction,
                m.n_gaps,
                m.gap_s,
                d.rate_hz,
                d.source_device,
                "yes" if d.synthetic else "no",
            )
        )
    metrics = pd.DataFrame(rows, columns=list(METRICS_COLUMNS))
    q = pd.DataFrame(
        quality,
        columns=[
            "participant_id",
            "modality",
            "demo",
            "n_samples",
            "n_invalid",
            "invalid_fraction",
            "n_gaps",
            "gap_s",
            "rate_hz",
            "source_device",
            "synthetic",
        ],
    )
    key = ["participant_id", "modality", "demo"]
    return metrics.sort_values(key, ignore_index=True), q.sort_values(key, ignore_index=True)


def _per_participant(data: StudyData, metrics: pd.DataFrame, use_adjusted: bool) -> pd.DataFrame:
    cols = ["participant_id", "modality", "n_demos", *DEMO_METRICS, "tlx_raw", "tlx_weighted", *TLX_SUBSCALES]
    keys = sorted({(r.participant_id, r.modality) for r in metrics.itertuples()} | set(data.tlx))
    # plain dicts: a pandas look-up per participant costs more than the medians themselves
    groups = metrics.groupby(["participant_id", "modality"])
    med = groups[list(DEMO_METRICS)].median().to_dict("index") if len(metrics) else {}
    counts = groups.size().to_dict() if len(metrics) else {}
    rows = []
    for pid, mod in keys:
        row: dict[str, object] = {"participant_id": pid, "modality": mod}
        if (pid, mod) in med:
            row.update(med[(pid, mod)])
            row["n_demos"] = int(counts[(pid, mod)])
        else:
            row.update({m: math.nan for m in DEMO_METRICS})
            row["n_demos"] = 0
        t = data.tlx.get((pid, mod))
        row["tlx_raw"] = t.raw if t else math.nan
        row["tlx_weighted"] = t.weighted if t else math.nan
        for s in TLX_SUBSCALES:
            if t is None:
                row[s] = math.nan
            elif use_adjusted:
                row[s] = t.adjusted[s] if t.adjusted else math.nan
            else:
                row[s] = t.ratings[s]
        rows.append(row)
    return pd.DataFrame(rows, columns=cols)


def figure_mark(res: Results, metric: str) -> tuple[str, float]:
    """The mark of ``metric`` under :data:`MARK_RULE` and the p-value it comes from ("" and NaN if untested)."""
    d = res.stats_detail
    if d is None or len(d) == 0 or "p_holm" not in d:
        return "", math.nan
    row = d[(d["metric"] == metric) & (d["test"] == MARK_TEST)]
    if not len(row):
        return "", math.nan
    p = float(row["p_holm"].iloc[0])
    return significance_stars(p), p


def _describe(v: np.ndarray) -> dict[str, float]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "median": math.nan, "mean": math.nan, "sd": math.nan}
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "sd": float(np.std(v, ddof=1)) if v.size > 1 else math.nan,
    }


def _stats_tables(
    per: pd.DataFrame, metrics: pd.DataFrame, pair: tuple[str, str], n_boot: int, seed: int, subscale_scale: str
) -> tuple[pd.DataFrame, pd.DataFrame]:
    a, b = pair
    wide = per.pivot(index="participant_id", columns="modality")
    detail = []
    for metric in STATS_METRICS:
        xa = per.loc[per["modality"] == a, metric].to_numpy(float)
        ya = per.loc[per["modality"] == b, metric].to_numpy(float)
        if (metric, a) in wide.columns and (metric, b) in wide.columns:
            xp = wide[(metric, a)].to_numpy(float)
            yp = wide[(metric, b)].to_numpy(float)
        else:
            xp = yp = np.array([])
        unit = UNIT_DEMO if metric in DEMO_METRICS else UNIT_TLX
        scale = subscale_scale if metric in TLX_SUBSCALES else ""
        da, db = _describe(xa), _describe(ya)
        for res in (rank_sum(xa, ya, n_boot=n_boot, seed=seed), signed_rank(xp, yp, n_boot=n_boot, seed=seed)):
            detail.append(
                {
                    "metric": metric,
                    "test": res.test,
                    "n": res.n,
                    "statistic": res.statistic,
                    "p_value": res.p_value,
                    "effect_size": res.effect_size,
                    "ci_low": res.ci_low,
                    "ci_high": res.ci_high,
                    "family": FAMILIES[metric],
                    "unit": unit,
                    "scale": scale,
                    f"n_{a}": da["n"],
                    f"median_{a}": da["median"],
                    f"mean_{a}": da["mean"],
                    f"sd_{a}": da["sd"],
                    f"n_{b}": db["n"],
                    f"median_{b}": db["median"],
                    f"mean_{b}": db["mean"],
                    f"sd_{b}": db["sd"],
                    "note": res.note,
                    "p_floor": res.p_floor,
                    "separation": res.separation,
                }
            )
    df = pd.DataFrame(detail)
    df["p_holm"] = math.nan
    for (family, test), idx in df.groupby(["family", "test"]).groups.items():
        df.loc[idx, "p_holm"] = holm(df.loc[idx, "p_value"].to_numpy(float))
    df["stars"] = [significance_stars(p) for p in df["p_holm"]]  # MARK_RULE, for every test's row
    # for comparison only: the paper may have pooled all demonstrations (not independent samples)
    pooled = []
    for metric in DEMO_METRICS:
        xa = metrics.loc[metrics["modality"] == a, metric].to_numpy(float)
        ya = metrics.loc[metrics["modality"] == b, metric].to_numpy(float)
        res = rank_sum(xa, ya, n_boot=n_boot, seed=seed)
        da, db = _describe(xa), _describe(ya)
        pooled.append(
            {
                "metric": metric,
                "test": "rank_sum_pooled_demos",
                "n": res.n,
                "statistic": res.statistic,
                "p_value": res.p_value,
                "p_holm": math.nan,
                "effect_size": res.effect_size,
                "ci_low": res.ci_low,
                "ci_high": res.ci_high,
                "family": "",
                "unit": "demonstration (pooled; demonstrations of one person are not independent)",
                "scale": "",
                f"n_{a}": da["n"],
                f"median_{a}": da["median"],
                f"mean_{a}": da["mean"],
                f"sd_{a}": da["sd"],
                f"n_{b}": db["n"],
                f"median_{b}": db["median"],
                f"mean_{b}": db["mean"],
                f"sd_{b}": db["sd"],
                "note": "; ".join(n for n in ("for comparison only", res.note) if n),
                "p_floor": res.p_floor,
                "separation": res.separation,
                "stars": "",
            }
        )
    detail_df = pd.concat([df, pd.DataFrame(pooled)], ignore_index=True)
    front = [
        "metric",
        "test",
        "n",
        "statistic",
        "p_value",
        "p_holm",
        "effect_size",
        "ci_low",
        "ci_high",
        "stars",
        "family",
        "unit",
        "scale",
    ]
    detail_df = detail_df[front + [c for c in detail_df.columns if c not in front]]
    return df[list(STATS_COLUMNS)].copy(), detail_df


def _submit_mixed(metrics: pd.DataFrame, pair: tuple[str, str], workers: Workers) -> list[Job[MixedModelResult]]:
    """The mixed model of each demonstration metric, one job each (:data:`DEMO_METRICS` order)."""
    sub = metrics[metrics["modality"].isin(pair)]
    return [
        workers.submit_short(
            mixed_model,
            metric,
            sub[metric].to_numpy(float),
            list(sub["modality"]),
            sub["demo"].to_numpy(float),
            list(sub["participant_id"]),
            pair[0],
        )
        for metric in DEMO_METRICS
    ]


def _mixed_table(fits: list[MixedModelResult]) -> pd.DataFrame:
    rows = []
    for res in fits:
        metric = res.metric
        if not res.terms:
            rows.append(
                {
                    "metric": metric,
                    "term": "",
                    "estimate": math.nan,
                    "se": math.nan,
                    "ci_low": math.nan,
                    "ci_high": math.nan,
                    "p_value": math.nan,
                    "n_obs": res.n_obs,
                    "n_participants": res.n_groups,
                    "group_var": math.nan,
                    "converged": False,
                    "note": res.note,
                }
            )
        for t in res.terms:
            rows.append(
                {
                    "metric": metric,
                    "term": t.term,
                    "estimate": t.estimate,
                    "se": t.se,
                    "ci_low": t.ci_low,
                    "ci_high": t.ci_high,
                    "p_value": t.p_value,
                    "n_obs": res.n_obs,
                    "n_participants": res.n_groups,
                    "group_var": res.group_var,
                    "converged": res.converged,
                    "note": res.note,
                }
            )
    return pd.DataFrame(rows)


def _power_table(per: pd.DataFrame, pair: tuple[str, str]) -> pd.DataFrame:
    a, b = pair
    wide = per.pivot(index="participant_id", columns="modality")
    rows = []
    for metric in STATS_METRICS:
        if (metric, a) not in wide.columns or (metric, b) not in wide.columns:
            continue
        r = power_analysis(metric, wide[(metric, a)].to_numpy(float), wide[(metric, b)].to_numpy(float))
        rows.append(
            {
                "metric": metric,
                "n_pairs": r.n_pairs,
                "effect_dz": r.effect_dz,
                "power_signed_rank": r.power_signed_rank,
                "n_pairs_signed_rank_80": r.n_signed_rank,
                "power_t_test": r.power_observed,
                "n_pairs_t_test_80": r.n_t_test,
                "effect_d_between": r.effect_d,
                "n_per_group_independent_80": r.n_per_group_independent,
                "note": r.note,
            }
        )
    return pd.DataFrame(rows, columns=POWER_COLUMNS)


def _reproduction_table(data: StudyData) -> pd.DataFrame:
    rows = []
    for r in data.runs:
        nan3 = (math.nan, math.nan, math.nan)
        rc = (r.e_rcm.max_mm, r.e_rcm.mean_mm, r.e_rcm.rms_mm) if r.e_rcm else nan3
        rows.append(
            (
                r.participant_id,
                r.run,
                r.modality or "",
                r.source,
                r.target,
                r.controller,
                r.execution_model,
                r.e_tra.n,
                r.duration_s,
                r.e_tra.max_mm,
                r.e_tra.mean_mm,
                r.e_tra.rms_mm,
                *rc,
                r.e_tra_source,
                r.e_rcm_source,
            )
        )
    return pd.DataFrame(rows, columns=list(REPRODUCTION_COLUMNS))


def _mm(value: float | int | None) -> float:
    """A number of a calibration section as float (NaN where the file has none)."""
    return math.nan if value is None else float(value)


def _calibration_table(data: StudyData) -> pd.DataFrame:
    rows = []
    for pid, cal in sorted(data.calibration.items()):
        pivot, hand_eye, headset = cal.pivot, cal.hand_eye, cal.headset
        validation = hand_eye.validation if hand_eye is not None else None
        rows.append(
            {
                "participant_id": pid,
                "pivot_rms_mm": _mm(pivot.rms_mm) if pivot else math.nan,
                "pivot_max_mm": _mm(pivot.max_mm) if pivot else math.nan,
                "pivot_threshold_mm": _mm(pivot.threshold_mm) if pivot else math.nan,
                "hand_eye_n_poses": _mm(hand_eye.n_poses) if hand_eye else math.nan,
                "hand_eye_residual_rms_mm": _mm(hand_eye.residual_rms_mm) if hand_eye else math.nan,
                "validation_median_mm": _mm(validation.median_mm) if validation else math.nan,
                "validation_sd_mm": _mm(validation.sd_mm) if validation else math.nan,
                "validation_max_mm": _mm(validation.max_mm) if validation else math.nan,
                "validation_n": _mm(validation.n) if validation else math.nan,
                "hand_eye_threshold_mm": _mm(hand_eye.threshold_mm) if hand_eye else math.nan,
                "headset_fre_mm": _mm(headset.fre_mm) if headset else math.nan,
                "headset_tre_mm": _mm(headset.tre_mm) if headset else math.nan,
                "headset_threshold_mm": _mm(headset.threshold_mm) if headset else math.nan,
                "method": hand_eye.method or "" if hand_eye else "",
            }
        )
    return pd.DataFrame(
        rows,
        columns=[
            "participant_id",
            "pivot_rms_mm",
            "pivot_max_mm",
            "pivot_threshold_mm",
            "hand_eye_n_poses",
            "hand_eye_residual_rms_mm",
            "validation_median_mm",
            "validation_sd_mm",
            "validation_max_mm",
            "validation_n",
            "hand_eye_threshold_mm",
            "headset_fre_mm",
            "headset_tre_mm",
            "headset_threshold_mm",
            "method",
        ],
    )


def shared_min_pairs(alpha: float = 0.05) -> int:
    """The fewest participant pairs with which the exact signed-rank test can reach p < ``alpha``.

    Below it a test cannot reject whatever the data, so the shared-control section says "not tested"
    (6 pairs at alpha 0.05: the floor :func:`analysis.stats.p_value_floor` is 2/2^n).
    """
    n = 1
    while p_value_floor("signed_rank", n) >= alpha:
        n += 1
    return n


def _shared_run_table(data: StudyData) -> pd.DataFrame:
    rows = []
    for r in data.adapted_runs:
        m = r.metrics
        rc = (m.e_rcm.max_mm, m.e_rcm.rms_mm) if m.e_rcm is not None else (math.nan, math.nan)
        rows.append(
            (
                r.participant_id,
                r.condition,
                r.run,
                r.learned_from or "",
                r.source,
                r.target,
                r.controller,
                m.n_samples,
                m.duration_s,
                m.deviation_max_mm,
                m.deviation_rms_mm,
                m.tube_fraction,
                m.tube_fraction_outside,
                m.time_outside_s,
                m.e_tra.max_mm,
                m.e_tra.rms_mm,
                *rc,
                r.n_accepted,
                r.n_refused,
                r.n_undone,
                m.held_s,
                r.e_tra_source,
                r.e_rcm_source,
            )
        )
    df = pd.DataFrame(rows, columns=list(SHARED_RUN_COLUMNS))
    return df.sort_values(["participant_id", "condition", "run"], ignore_index=True)


def _shared_per_participant(runs: pd.DataFrame) -> pd.DataFrame:
    cols = ["participant_id", "condition", "n_runs", *SHARED_METRICS]
    if len(runs) == 0:
        return pd.DataFrame(columns=cols)
    g = runs.groupby(["participant_id", "condition"])
    med = g[list(SHARED_METRICS)].median()
    med.insert(0, "n_runs", g.size())
    return med.reset_index()[cols]


def _shared_tlx(data: StudyData, references: tuple[str, ...]) -> pd.DataFrame:
    rows = [
        {"participant_id": t.participant_id, "condition": t.modality, "tlx_raw": t.raw, "tlx_weighted": t.weighted}
        for t in [*(v for k, v in data.tlx.items() if k[1] in references), *data.condition_tlx.values()]
    ]
    df = pd.DataFrame(rows, columns=["participant_id", "condition", *SHARED_TLX_METRICS])
    return df.sort_values(["participant_id", "condition"], ignore_index=True)


def _shared_stats(
    tlx: pd.DataFrame, conditions: tuple[str, ...], references: tuple[str, ...], n_boot: int, seed: int
) -> pd.DataFrame:
    """Signed-rank tests condition vs each reference modality on the TLX totals, one Holm family."""
    minimum = shared_min_pairs()
    rows = []
    wide = tlx.pivot(index="participant_id", columns="condition") if len(tlx) else pd.DataFrame()
    for metric in SHARED_TLX_METRICS:
        for cond in conditions:
            for ref in references:
                have = (metric, cond) in wide.columns and (metric, ref) in wide.columns
                x = wide[(metric, cond)].to_numpy(float) if have else np.array([])
                y = wide[(metric, ref)].to_numpy(float) if have else np.array([])
                complete = np.isfinite(x) & np.isfinite(y) if have else np.array([], dtype=bool)
                n = int(complete.sum())
                row: dict[str, object] = {
                    "metric": metric,
                    "comparison": f"{cond} vs {ref}",
                    "test": "signed_rank",
                    "n": n,
                    "median_condition": float(np.median(x[complete])) if n else math.nan,
                    "median_reference": float(np.median(y[complete])) if n else math.nan,
                }
                if n < minimum:
                    row.update(
                        statistic=math.nan,
                        p_value=math.nan,
                        p_floor=p_value_floor("signed_rank", n),
                        effect_size=math.nan,
                        ci_low=math.nan,
                        ci_high=math.nan,
                        note=f"not tested: {n} participant(s) with both questionnaires, the exact signed-rank test "
                        f"needs at least {minimum} to reach p < 0.05",
                    )
                else:
                    res = signed_rank(x[complete], y[complete], n_boot=n_boot, seed=seed)
                    row.update(
                        statistic=res.statistic,
                        p_value=res.p_value,
                        p_floor=res.p_floor,
                        effect_size=res.effect_size,
                        ci_low=res.ci_low,
                        ci_high=res.ci_high,
                        note=res.note,
                    )
                rows.append(row)
    df = pd.DataFrame(rows, columns=[c for c in SHARED_STATS_COLUMNS if c not in ("p_holm", "stars")])
    df["p_holm"] = holm(df["p_value"].to_numpy(float)) if len(df) else []
    df["stars"] = [significance_stars(p) for p in df["p_holm"]]
    return df[list(SHARED_STATS_COLUMNS)]


def _shared_tables(
    data: StudyData, n_boot: int, seed: int
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    runs = _shared_run_table(data)
    per = _shared_per_participant(runs)
    references = data.comparison or tuple(m for m in data.modalities)
    tlx = _shared_tlx(data, references)
    stats = _shared_stats(tlx, data.conditions, references, n_boot, seed)
    return runs, per, tlx, stats


def compute_results(
    data: StudyData, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED, workers: Workers | None = None
) -> Results:
    """Compute every table of the report from a loaded study.

    Parameters
    ----------
    data : StudyData
        From :func:`analysis.dataset.load_study`.
    n_boot : int
        Bootstrap resamples for the effect-size CIs.
    seed : int
        Seed of the bootstrap (the same data and seed give the same CIs).
    workers : Workers, optional
        Where the mixed-model fits and the power table run, beside the tests here (default: here).
        The tables are the same either way.
    """
    workers = Workers(1) if workers is None else workers
    metrics, quality = _metrics_tables(data)
    pair = data.comparison
    tlx_pair = [t for t in data.tlx.values() if pair is None or t.modality in pair]
    use_adjusted = bool(tlx_pair) and all(t.adjusted is not None for t in tlx_pair)
    subscale_scale = "weighted adjusted score w*r/15" if use_adjusted else "raw rating 0-100"
    notes = []
    if tlx_pair and not use_adjusted:
        notes.append("not every tlx.json has pairwise weights: subscales are compared on their raw ratings (0-100)")
    per = _per_participant(data, metrics, use_adjusted)
    if pair is not None:
        fits = _submit_mixed(metrics, pair, workers)  # the longest jobs first
        power_job = workers.submit_short(_power_table, per, pair)
        stats, detail = _stats_tables(per, metrics, pair, n_boot, seed, subscale_scale)
        mixed = _mixed_table([job.result() for job in fits])
        power = power_job.result()
    else:
        stats = pd.DataFrame(columns=list(STATS_COLUMNS))
        detail = pd.DataFrame(columns=list(STATS_COLUMNS))
        mixed = pd.DataFrame(
            columns=[
                "metric",
                "term",
                "estimate",
                "se",
                "ci_low",
                "ci_high",
                "p_value",
                "n_obs",
                "n_participants",
                "group_var",
                "converged",
                "note",
            ]
        )
        power = pd.DataFrame(columns=POWER_COLUMNS)
    shared: dict[str, pd.DataFrame] = {}
    if data.adapted_runs:  # only then: without M3 runs nothing here changes the report
        runs, per_s, tlx_s, stats_s = _shared_tables(data, n_boot, seed)
        shared = {"shared_runs": runs, "shared_per_participant": per_s, "shared_tlx": tlx_s, "shared_stats": stats_s}
    return Results(
        data=data,
        pair=pair,
        metrics=metrics,
        quality=quality,
        per_participant=per,
        stats=stats,
        stats_detail=detail,
        mixed=mixed,
        power=power,
        reproduction=_reproduction_table(data),
        calibration=_calibration_table(data),
        subscale_scale=subscale_scale,
        n_boot=n_boot,
        seed=seed,
        notes=notes,
        **shared,
    )
