"""What the report claims: marks, floors, attributions to the paper, synthetic marks, controller form."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from analysis.dataset import load_study
from analysis.figures import FIGURES, SYNTHETIC_MARK, figure_fig9, figure_fig10
from analysis.paper import PAPER, STATEMENTS, paper_comparison
from analysis.report import build_report
from analysis.results import MARK_RULE, compute_results, figure_mark
from analysis.stats import significance_stars
from study.data import read_json, write_json_atomic

NUMBER = re.compile(r"-?\d+(?:\.\d+)?")
#: labels that carry digits but no claim: modality names, equation and figure numbers
LABELS = re.compile(r"\bM\d\b|eqs?\. \(\d+\)(?:-\(\d+\))?|Fig\. \d+(?:\([a-z]\))?")


def _numbers(text: str) -> set[str]:
    return {n.lstrip("-") for n in NUMBER.findall(LABELS.sub(" ", text).replace("24-31", "24 31"))}


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    import importlib.util

    spec = importlib.util.spec_from_file_location("analysis_tree", Path(__file__).with_name("conftest.py"))
    tree = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tree)
    base = tmp_path_factory.mktemp("claims")
    synthetic = tree.write_tree(base / "synthetic" / "participants", n_participants=6, n_demos=2)
    side = synthetic / "sub-01" / "reproduction" / "run-1.json"  # a run that says how it was made
    facts = {"controller": {"secondary": "paper"}, "execution_model": {"description": "commanded joints"}}
    write_json_atomic(side, read_json(side) | facts)
    real = tree.write_tree(base / "real" / "participants", n_participants=3, n_demos=2, synthetic=False, runs=False)
    out_s, out_r = base / "report-synthetic", base / "report-real"
    return build_report(synthetic, out_s, n_boot=200, seed=1), build_report(real, out_r, n_boot=200, seed=1)


# -- attributions -------------------------------------------------------------------------------------


def test_the_paper_column_says_only_what_the_papers_statements_say():
    keys = [k for k, _, _ in PAPER]
    assert len(keys) == len(set(keys)) and set(keys) <= set(STATEMENTS)
    for key, what, paper in PAPER:
        section, quote = STATEMENTS[key]
        assert section.startswith(("Sec.", "Fig.")), key
        missing = _numbers(paper) - _numbers(quote)
        assert not missing, f"{key}: {sorted(missing)} not in the paper's words ({section})"
    text = " ".join(p for _, _, p in PAPER)
    # what the paper does not state must not be in its column (a reviewer's list)
    for claim in ("20 Hz", "mean +-", "mean ±", "within-subject", "repetitions per modality", "6 repetitions of"):
        assert claim not in text, claim
    assert "no rate stated" in dict((k, p) for k, _, p in PAPER)["tracker"]
    assert "± not named" in dict((k, p) for k, _, p in PAPER)["tlx_total"]


def test_our_assumptions_are_marked_as_ours(reports):
    summary, _ = reports
    ours = {r.key: r.ours for r in paper_comparison(summary.results)}
    assert "our reading" in ours["design"] and "within-subject" in ours["design"]
    assert "our reading of ±" in ours["tlx_total"]
    assert "consistent with" in ours["tlx_pd"]
    html = (summary.out_dir / "report.html").read_text(encoding="utf-8")
    assert "consistent with the weighted adjusted scale" in html
    assert "are on the weighted adjusted scale" not in html


# -- exact-test floors ----------------------------------------------------------------------------------


def test_the_floor_is_stated_where_the_marks_are_shown(reports):
    summary, _ = reports
    n = summary.n_participants  # 6 pairs: the exact two-sided floor is 2 / 2**6 = 0.03125
    floor = 2 / 2**n
    html = (summary.out_dir / "report.html").read_text(encoding="utf-8")
    assert f"With {n} pairs the exact signed-rank p cannot go below {floor:.4f}" in html
    assert "*** (p &lt; 0.001) cannot occur" in html
    detail = summary.results.stats_detail
    sr = detail[(detail["test"] == "signed_rank") & (detail["n"] == n)]
    assert np.allclose(sr["p_floor"], floor)
    assert (sr["p_value"] >= floor - 1e-12).all()
    ours = {r.key: r.ours for r in paper_comparison(summary.results)}
    t_tot = ours["T_tot"]  # each p beside its floor, so the paper's "p < 0.001" is not read as a mismatch
    assert "smallest possible" in t_tot or "the smallest p this test can give" in t_tot


# -- one marking rule ------------------------------------------------------------------------------------


def _panel_marks(fig) -> list[str]:
    marks = []
    for ax in fig.axes:
        found = [t.get_text().split()[0] for t in ax.texts if t.get_text().split()[:1] in (["*"], ["**"], ["***"])]
        marks.append(found[0] if found else "")
    return marks


def test_one_marking_rule_in_both_figures(reports):
    summary, _ = reports
    res = summary.results
    detail = res.stats_detail
    sr = detail["test"] == "signed_rank"
    # make the rule decide: every test "significant" before correction, only some after it
    detail.loc[sr, "p_value"] = 0.004
    detail.loc[sr, "p_holm"] = np.where(detail.loc[sr, "metric"].isin(["T_tot_s", "PD", "MD"]), 0.0005, 0.2)
    fig9, fig10 = figure_fig9(res), figure_fig10(res)
    assert fig9 is not None and fig10 is not None
    total = "tlx_weighted" if np.isfinite(res.per_participant["tlx_weighted"]).any() else "tlx_raw"
    metrics9 = ["L_tra_filtered_mm", "T_tot_s", "V_avg_mm_s", total]
    assert _panel_marks(fig9) == [significance_stars(0.0005) if m == "T_tot_s" else "" for m in metrics9]
    texts10 = [t.get_text() for t in fig10.axes[0].texts]
    assert texts10 == ["***", "***", "n.s.", "n.s.", "n.s.", "n.s."]  # MD, PD, TD, PE, EF, FR: corrected p, as Fig. 9
    for metric in ("T_tot_s", "PD", "L_tra_filtered_mm"):
        assert figure_mark(res, metric)[0] == significance_stars(
            float(detail.loc[sr & (detail.metric == metric), "p_holm"].iloc[0])
        )
    assert MARK_RULE in fig9._suptitle.get_text() and MARK_RULE in fig10.axes[0].get_title()
    captions = dict((name, caption) for name, caption, _ in FIGURES)
    assert MARK_RULE in captions["fig9_performance"] and MARK_RULE in captions["fig10_tlx_subscales"]


def test_stars_column_follows_the_same_rule(reports):
    summary, _ = reports
    d = summary.out_dir / "stats_detail.csv"
    import pandas as pd

    df = pd.read_csv(d, keep_default_na=False)
    tested = df[df["test"].isin(["signed_rank", "rank_sum"])]
    for p_holm, stars in zip(tested["p_holm"], tested["stars"]):
        p = float(p_holm) if p_holm not in ("", "nan") else math.nan
        assert stars == significance_stars(p)


# -- synthetic marks in every figure file -----------------------------------------------------------------


def _has_red_band(png: Path) -> bool:
    img = np.asarray(Image.open(png).convert("RGB"), dtype=int)
    top = img[: max(4, img.shape[0] // 25)]
    red = (top[..., 0] > 140) & (top[..., 1] < 60) & (top[..., 2] < 90)
    return int(red.sum()) > 50


def test_every_figure_file_carries_the_synthetic_mark(reports):
    synthetic, real = reports
    pngs = sorted(synthetic.out_dir.glob("*.png"))
    assert len(pngs) == len(FIGURES)
    for png in pngs:
        assert SYNTHETIC_MARK in Image.open(png).text["Description"], png.name
        assert _has_red_band(png), png.name
        svg = png.with_suffix(".svg")
        desc = [e.text for e in ET.parse(svg).iter() if e.tag.endswith("description")]
        assert desc and SYNTHETIC_MARK in desc[0], svg.name
        assert f"<!-- {SYNTHETIC_MARK} -->" in svg.read_text(encoding="utf-8")  # the drawn line (text as paths)
    for png in sorted(real.out_dir.glob("*.png")):
        assert "SYNTHETIC" not in Image.open(png).text.get("Description", "")
        assert not _has_red_band(png), png.name
        assert "SYNTHETIC" not in png.with_suffix(".svg").read_text(encoding="utf-8")


# -- the reproduction row compares like with like ----------------------------------------------------------


def test_controller_form_is_named_and_eq15_comes_first(reports):
    summary, _ = reports
    data = load_study(summary.results.data.root)
    res = compute_results(data, n_boot=100)
    rep = res.reproduction
    assert list(rep["controller"]) and set(rep["controller"]) <= {"paper", "priority", ""}
    rows = {r.key: r for r in paper_comparison(res)}
    assert rows["controller"].paper.startswith("eqs. (12)-(15)")
    ours = rows["reproduction"].ours
    assert ours.startswith("eq. (15) as printed") or "not recorded" in ours
    html = (summary.out_dir / "report.html").read_text(encoding="utf-8")
    assert "<th>controller</th>" in html and "<th>execution_model</th>" in html


def test_reproduction_rows_put_eq15_first_whatever_the_run_order(reports):
    summary, _ = reports
    res = summary.results
    one = res.reproduction.iloc[0].to_dict()
    rows = []
    for k, (form, e_rcm) in enumerate((("priority", 4e-5), ("paper", 1.25), ("priority", 3e-5)), start=1):
        rows.append(one | {"run": k, "controller": form, "e_rcm_max_mm": e_rcm, "execution_model": "lag 2 ms"})
    import pandas as pd

    res.reproduction = pd.DataFrame(rows)
    rows_by_key = {r.key: r for r in paper_comparison(res)}
    ours = rows_by_key["reproduction"].ours
    assert ours.startswith("eq. (15) as printed: ") and "1.25 mm (worst of 1 run," in ours
    assert ours.index("task priority") > ours.index("eq. (15)") and "4e-05 mm (worst of 2 runs" in ours
    assert rows_by_key["controller"].ours == "eq. (15) as printed (1 runs); task priority (Siciliano-Slotine) (2 runs)"
