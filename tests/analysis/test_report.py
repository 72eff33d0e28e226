"""``study report`` end to end: every file, its columns, and its numbers against a recomputation."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats as sps
from statsmodels.stats.multitest import multipletests

from analysis.report import build_report
from study.cli import main as study_main

METRICS_COLUMNS = ["participant_id", "modality", "demo", "L_tra_mm", "T_tot_s", "V_avg_mm_s", "invalid_fraction"]
STATS_COLUMNS = ["metric", "test", "n", "statistic", "p_value", "p_holm", "effect_size", "ci_low", "ci_high"]
STATS_METRICS = {"L_tra_mm", "T_tot_s", "V_avg_mm_s", "tlx_raw", "tlx_weighted", "MD", "PD", "TD", "PE", "EF", "FR"}
FIGURES = [
    "fig8ab_demonstrations_gmr",
    "fig8c_reproduction_errors",
    "fig9_performance",
    "fig10_tlx_subscales",
    "calibration_quality",
]


def recompute_demo(path: Path) -> tuple[float, float, float]:
    """L_tra, T_tot and the invalid fraction straight from the TSV, with pandas (independent code)."""
    df = pd.read_csv(path, sep="\t")
    ok = (df["valid"] > 0.5) & df[["x_mm", "y_mm", "z_mm"]].notna().all(axis=1)
    both = (ok & ok.shift(1, fill_value=False)).to_numpy()[1:]
    steps = np.sqrt((df[["x_mm", "y_mm", "z_mm"]].diff() ** 2).sum(axis=1, min_count=3)).to_numpy()[1:]
    t = df["t_s"].dropna()  # T_tot = t_last - t_first: the clock runs through occlusions
    return float(steps[both].sum()), float(t.iloc[-1] - t.iloc[0]), float((~ok).mean())


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    import importlib.util

    spec = importlib.util.spec_from_file_location("analysis_tree", Path(__file__).with_name("conftest.py"))
    tree_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tree_mod)
    root = tree_mod.write_tree(tmp_path_factory.mktemp("study") / "participants")
    out = root.parent / "report"
    summary = build_report(root, out, pdf=True, n_boot=300, seed=1)
    return tree_mod, root, out, summary


def test_every_file_is_written(built):
    _, _, out, summary = built
    for name in (
        "metrics.csv",
        "stats.csv",
        "reproduction.csv",
        "report.html",
        "report.pdf",
        "skipped.csv",
        "mixed_model.csv",
        "power.csv",
        "per_participant.csv",
    ):
        assert (out / name).stat().st_size > 0, name
    for fig in FIGURES:
        assert (out / f"{fig}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / f"{fig}.svg").read_bytes()[:2000]
    assert summary.figures_missing == []
    assert summary.skipped == []


def test_metrics_csv_columns_and_numbers(built):
    known, root, out, _ = built
    m = pd.read_csv(out / "metrics.csv")
    assert list(m.columns) == METRICS_COLUMNS
    assert len(m) == 4 * 2 * 3
    for r in m.itertuples():
        i = int(r.participant_id[-2:])
        true_len = 4 * known.side_mm(i, r.demo) if r.modality == "M1" else known.line_mm(i, r.demo)
        true_t = known.duration_s(i, r.modality, r.demo)
        assert r.L_tra_mm == pytest.approx(true_len, abs=1e-4)  # positions are stored with 6 decimals
        assert r.T_tot_s == pytest.approx(true_t, abs=1e-6)
        assert r.V_avg_mm_s == pytest.approx(true_len / true_t, rel=1e-5)
        L, T, inv = recompute_demo(root / r.participant_id / r.modality / f"demo-{r.demo}.tsv")
        assert (r.L_tra_mm, r.T_tot_s, r.invalid_fraction) == pytest.approx((L, T, inv), abs=1e-8)


def test_stats_csv_matches_scipy_on_recomputed_per_participant_values(built):
    known, root, out, _ = built
    s = pd.read_csv(out / "stats.csv")
    assert list(s.columns) == STATS_COLUMNS
    assert set(s["metric"]) == STATS_METRICS and set(s["test"]) == {"rank_sum", "signed_rank"}
    # recompute the unit of analysis from the raw TSVs and the TLX answers
    per: dict[str, dict[str, list[float]]] = {}
    for i in range(1, 5):
        pid = f"sub-{i:02d}"
        for mod in ("M1", "M2"):
            vals = [recompute_demo(root / pid / mod / f"demo-{k}.tsv") for k in (1, 2, 3)]
            L = np.median([v[0] for v in vals])
            T = np.median([v[1] for v in vals])
            V = np.median([v[0] / v[1] for v in vals])
            ratings, weights = known.tlx_answers(i, mod)
            d = per.setdefault(mod, {})
            for key, v in (
                ("L_tra_mm", L),
                ("T_tot_s", T),
                ("V_avg_mm_s", V),
                ("tlx_raw", sum(ratings.values()) / 6),
                ("tlx_weighted", sum(weights[k] * ratings[k] for k in ratings) / 15),
            ):
                d.setdefault(key, []).append(v)
            for k in ratings:
                d.setdefault(k, []).append(weights[k] * ratings[k] / 15)  # weighted adjusted subscale
    subscale_p = {}
    for metric in STATS_METRICS:
        x, y = np.array(per["M1"][metric]), np.array(per["M2"][metric])
        rs = s[(s.metric == metric) & (s.test == "rank_sum")].iloc[0]
        sr = s[(s.metric == metric) & (s.test == "signed_rank")].iloc[0]
        ref = sps.mannwhitneyu(x, y, alternative="two-sided", method="auto")
        assert rs.p_value == pytest.approx(ref.pvalue, rel=1e-9) and rs.statistic == pytest.approx(ref.statistic)
        assert rs.n == 8 and sr.n == 4
        if np.all(x == y):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref_w = sps.wilcoxon(x, y)
        assert sr.p_value == pytest.approx(ref_w.pvalue, rel=1e-9)
        assert sr.statistic == pytest.approx(ref_w.statistic)
        assert sr.ci_low <= sr.effect_size <= sr.ci_high
        if metric in ("MD", "PD", "TD", "PE", "EF", "FR"):
            subscale_p[metric] = sr.p_value
    # Holm across the six subscales, signed-rank family
    sub = s[(s.test == "signed_rank") & s.metric.isin(["MD", "PD", "TD", "PE", "EF", "FR"])]
    np.testing.assert_allclose(sub["p_holm"], multipletests(sub["p_value"], method="holm")[1])


def test_reproduction_csv_matches_the_constructed_errors(built):
    known, _, out, _ = built
    r = pd.read_csv(out / "reproduction.csv")
    assert {
        "participant_id",
        "run",
        "e_tra_max_mm",
        "e_tra_mean_mm",
        "e_tra_rms_mm",
        "e_rcm_max_mm",
        "e_rcm_mean_mm",
        "e_rcm_rms_mm",
    } <= set(r.columns)
    row = r.iloc[0]
    assert (row.participant_id, row.run) == ("sub-01", 1)
    for c in ("e_tra_max_mm", "e_tra_mean_mm", "e_tra_rms_mm"):
        assert row[c] == pytest.approx(known.E_TRA_MM, abs=1e-5)
    for c in ("e_rcm_max_mm", "e_rcm_mean_mm", "e_rcm_rms_mm"):
        assert row[c] == pytest.approx(known.E_RCM_MM, abs=1e-6)
    assert row.modality == "M2"
    assert row.e_tra_source == "file column e_tra_mm" and row.e_rcm_source.startswith("file column e_rcm_mm (eq. (17)")


def test_reproduction_errors_recomputed_with_eq17_without_error_columns(make_tree, tmp_path, known):
    root = make_tree("no_err_cols", n_participants=2, n_demos=2, run_error_columns=False, calibration=False)
    build_report(root, tmp_path / "out_eq17", n_boot=200, figures=False)
    row = pd.read_csv(tmp_path / "out_eq17" / "reproduction.csv").iloc[0]
    assert row.e_tra_source.startswith("recomputed") and row.e_rcm_source.startswith("recomputed")
    for c in ("e_tra_max_mm", "e_tra_mean_mm", "e_tra_rms_mm"):
        assert row[c] == pytest.approx(known.E_TRA_MM, abs=1e-5)
    for c in ("e_rcm_max_mm", "e_rcm_mean_mm", "e_rcm_rms_mm"):
        assert row[c] == pytest.approx(known.E_RCM_MM, abs=1e-3)  # the shaft axis is stored with 6 decimals


def test_html_is_self_contained_with_banner_paper_numbers_and_unit_of_analysis(built):
    _, _, out, _ = built
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "SYNTHETIC DATA" in html
    assert html.count("data:image/png;base64,") == len(FIGURES)
    assert not re.search(r'<img[^>]+src="(?!data:)', html)  # nothing loaded from elsewhere
    assert "<script" not in html and "<link" not in html
    for number in (
        "0.384",
        "1.93",
        "0.34",
        "-334.3",
        "523.5",
        "224.8",
        "0.4 mm",
        "4.5 mm",
        "32.14",
        "4.39",
        "26.98",
        "4.75",
        "0.0231",
        "7.30",
        "1.53",
        "4.37",
        "1.56",
        "0.0021",
        "26.3",
        "2.16",
    ):
        assert number in html, number
    assert "Unit of analysis of the tests: the participant" in html


def test_not_synthetic_data_has_no_banner(make_tree, tmp_path):
    root = make_tree("real", synthetic=False, runs=False, calibration=False, n_participants=3, n_demos=2)
    summary = build_report(root, tmp_path / "out_real", n_boot=200, figures=False)
    html = (tmp_path / "out_real" / "report.html").read_text(encoding="utf-8")
    assert not summary.synthetic and "SYNTHETIC DATA" not in html
    assert "No reproduction runs in the data" in html and "No calibration.json in the data" in html


def test_bad_input_builds_for_what_is_valid_and_lists_what_was_skipped(make_tree, tmp_path):
    root = make_tree("bad", n_participants=4, n_demos=3, runs=False)
    # sub-04 has no M2 at all
    for p in sorted((root / "sub-04" / "M2").iterdir()):
        p.unlink()
    (root / "sub-04" / "M2").rmdir()
    # an empty demo: header only
    (root / "sub-01" / "M1" / "demo-2.tsv").write_text("t_s\tx_mm\ty_mm\tz_mm\tvalid\n", encoding="utf-8")
    # a non-numeric cell in the middle of a demo
    path = root / "sub-02" / "M2" / "demo-1.tsv"
    lines = path.read_text(encoding="utf-8").splitlines()
    cells = lines[5].split("\t")
    cells[2] = "oops"
    lines[5] = "\t".join(cells)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    # a TLX with a non-numeric rating
    tlx = root / "sub-03" / "M1" / "tlx.json"
    tlx.write_text(tlx.read_text(encoding="utf-8").replace('"PD": ', '"PD": "high", "_": ', 1), encoding="utf-8")
    out = tmp_path / "out_bad"
    summary = build_report(root, out, n_boot=200)
    skipped = pd.read_csv(out / "skipped.csv")
    why = dict(zip(skipped["what"], skipped["reason"]))
    assert "empty demonstration" in why["sub-01/M1/demo-2.tsv"]
    assert "line 6" in why["sub-02/M2/demo-1.tsv"] and "'oops'" in why["sub-02/M2/demo-1.tsv"]
    assert "not a number" in why["sub-03/M1/tlx.json"]
    assert "no usable demonstration in M2" in why["sub-04/"]
    m = pd.read_csv(out / "metrics.csv")
    assert len(m) == 24 - 3 - 1 - 1  # sub-04 M2 missing, one empty, one corrupt
    s = pd.read_csv(out / "stats.csv")
    L = s[s.metric == "L_tra_mm"].set_index("test")
    assert L.loc["signed_rank", "n"] == 3 and L.loc["rank_sum", "n"] == 7
    pd_row = s[(s.metric == "PD") & (s.test == "signed_rank")].iloc[0]
    assert pd_row.n == 2  # sub-03 M1 questionnaire skipped, sub-04 has no M2
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "oops" in html and "empty demonstration" in html
    assert summary.n_demos == len(m)
    # the data were only read
    assert "oops" in path.read_text(encoding="utf-8")


def test_cli_report_and_clear_errors(tree, tmp_path, capsys):
    out = tmp_path / "cli_out"
    assert study_main(["report", str(tree.parent), "--out", str(out), "--no-figures", "--bootstrap", "200"]) == 0
    text = capsys.readouterr().out
    assert "report of 4 participants and 24 demonstrations" in text and "SYNTHETIC DATA" in text
    assert (out / "metrics.csv").exists()
    assert study_main(["report", str(tmp_path / "nowhere"), "--out", str(out)]) == 3
    assert "no such folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert study_main(["report", str(empty), "--out", str(out)]) == 3
    assert "is this a study data root" in capsys.readouterr().err
    assert study_main(["report", str(tree), "--out", str(tree / "sub-01" / "rep")]) == 3
    assert "participant folder" in capsys.readouterr().err


@pytest.mark.slow
def test_report_on_study_demo_output(tmp_path, capsys):
    from study.protocol import default_protocol_path

    # the paper's protocol with 2 repetitions per modality, to keep the run short
    text = default_protocol_path().read_text(encoding="utf-8")
    text = text.replace('"roms/', f'"{default_protocol_path().parent.as_posix()}/roms/')  # the copy lives elsewhere
    assert text.count("repetitions = 6") == 2
    proto = tmp_path / "short.toml"
    proto.write_text(text.replace("repetitions = 6", "repetitions = 2"), encoding="utf-8")
    demo = tmp_path / "demo"
    assert (
        study_main(
            ["demo", "--participants", "2", "--seed", "4", "--out", str(demo), "--no-report", "--protocol", str(proto)]
        )
        == 0
    )
    capsys.readouterr()
    out = tmp_path / "demo_report"
    summary = build_report(demo, out, n_boot=200, figures=False)  # figures: see the fixture-tree tests
    root = demo / "participants"
    m = pd.read_csv(out / "metrics.csv")
    assert list(m.columns) == METRICS_COLUMNS
    assert summary.synthetic and len(m) == summary.n_demos > 0
    for r in m.sample(6, random_state=0).itertuples():
        L, T, inv = recompute_demo(root / r.participant_id / r.modality / f"demo-{r.demo}.tsv")
        assert (r.L_tra_mm, r.T_tot_s, r.invalid_fraction) == pytest.approx((L, T, inv), rel=1e-9, abs=1e-9)
    assert list(pd.read_csv(out / "stats.csv").columns) == STATS_COLUMNS
    rep = pd.read_csv(out / "reproduction.csv")
    for r in rep.itertuples():  # the run's error columns, summarised
        errors = pd.read_csv(root / r.participant_id / "reproduction" / f"run-{r.run}.tsv", sep="\t")
        assert r.e_tra_max_mm == pytest.approx(errors["e_tra_mm"].max())
        assert r.e_rcm_rms_mm == pytest.approx(np.sqrt(np.mean(errors["e_rcm_mm"] ** 2)))
    assert (out / "report.html").exists() and len(pd.read_csv(out / "calibration.csv")) == 2


def test_analysis_imports_neither_qt_nor_pybullet():
    code = (
        "import sys, analysis.report, analysis.figures, analysis.stats, analysis.metrics, study.commands.report\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pybullet', 'pyqtgraph', 'shiboken6')]\n"
        "assert not bad, bad\n"
        "import matplotlib; assert matplotlib.get_backend().lower() in ('agg',) "
        "or 'matplotlib.pyplot' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_out_dir_in_data_root_is_refused(tree):
    from study.errors import StudyError

    with pytest.raises(StudyError, match="data root itself"):
        build_report(tree, tree)


def test_cut_discarded_tracker_frame_and_no_consent(make_tree, tmp_path):
    import json

    from study.data import read_participants, write_participants

    root = make_tree("flags", n_participants=3, n_demos=2, runs=False, calibration=False)
    side = root / "sub-01" / "M1" / "demo-1.json"
    meta = json.loads(side.read_text(encoding="utf-8"))
    side.write_text(
        json.dumps({**meta, "clean_stop": False, "stop_reason": "device lost: FRI timeout"}), encoding="utf-8"
    )
    side = root / "sub-01" / "M2" / "demo-2.json"
    meta = json.loads(side.read_text(encoding="utf-8"))
    side.write_text(
        json.dumps({**meta, "discarded": True, "stop_reason": "discarded: probe slipped"}), encoding="utf-8"
    )
    side = root / "sub-02" / "M2" / "demo-1.json"
    meta = json.loads(side.read_text(encoding="utf-8"))
    side.write_text(json.dumps({**meta, "frame": "tracker"}), encoding="utf-8")
    parts = read_participants(root)
    parts[2] = type(parts[2])(**{**parts[2].__dict__, "consent": False})
    write_participants(root, parts)
    (root / "sub-02" / "scratch").mkdir()
    summary = build_report(root, tmp_path / "out_flags", n_boot=200, figures=False)
    why = dict(summary.skipped)
    assert "clean_stop false" in why["sub-01/M1/demo-1.tsv"] and "FRI timeout" in why["sub-01/M1/demo-1.tsv"]
    assert "discarded by the operator" in why["sub-01/M2/demo-2.tsv"]
    assert "consent" in why["sub-03"]
    m = pd.read_csv(tmp_path / "out_flags" / "metrics.csv")
    assert set(m.participant_id) == {"sub-01", "sub-02"} and len(m) == 8 - 2
    notes = " ".join(summary.results.data.notes)
    assert "tracker frame" in notes and "sub-02/scratch/" in notes
    assert summary.results.data.modalities == ("M1", "M2")
