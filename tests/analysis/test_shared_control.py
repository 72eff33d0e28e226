"""Shared control (issue #20): adapted runs in ``sub-<id>/M3/``, their metrics and the report's section.

Every expected number comes from the fixture's construction (``conftest.write_adapted_run`` and
``shared_expected``, worked out by hand) or from an independent recomputation (pandas on the
files, scipy's Wilcoxon, statsmodels' Holm).
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats as sps
from statsmodels.stats.multitest import multipletests

from analysis.dataset import load_study
from analysis.metrics import held_time, hold_intervals, sample_durations, shared_run_metrics, via_point_windows
from analysis.report import build_report
from analysis.results import compute_results, shared_min_pairs

N_BOOT = 200
RUN = "sub-01/M3/run-1.tsv"


def _approx_metrics(record, expected: dict[str, float]) -> None:
    m = record.metrics
    got = {
        "deviation_max_mm": m.deviation_max_mm,
        "deviation_rms_mm": m.deviation_rms_mm,
        "tube_fraction": m.tube_fraction,
        "tube_fraction_outside": m.tube_fraction_outside,
        "time_outside_s": m.time_outside_s,
        "e_tra_max_mm": m.e_tra.max_mm,
        "e_tra_rms_mm": m.e_tra.rms_mm,
        "e_rcm_max_mm": m.e_rcm.max_mm,
        "e_rcm_rms_mm": m.e_rcm.rms_mm,
        "held_s": m.held_s,
        "n_accepted": record.n_accepted,
        "n_refused": record.n_refused,
        "duration_s": m.duration_s,
    }
    # the files store 6 decimals: 1e-5 mm is far below any difference a wrong rule would make
    assert got == pytest.approx(expected, abs=1e-5)


# --- the pure metrics ---------------------------------------------------------------------------


def test_sample_durations_midpoint_rule():
    w = sample_durations(np.array([0.0, 1.0, 3.0, 4.0]))
    np.testing.assert_allclose(w, [0.5, 1.5, 1.5, 0.5])
    assert w.sum() == pytest.approx(4.0)
    with pytest.raises(ValueError, match="must not decrease"):
        sample_durations(np.array([0.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        sample_durations(np.array([0.0, np.nan, 1.0]))


def test_via_point_windows_respect_undo_and_time_added():
    t = np.arange(11.0)
    phase = t.copy()
    # one via-point at phase 5 with radius 1, added at t = 3: samples 4, 5, 6
    inside = via_point_windows(t, phase, [5.0], [3.0], [np.nan], 1.0)
    assert np.flatnonzero(inside).tolist() == [4, 5, 6]
    # the same, undone at t = 5: only samples 4 (5 is at the undo, no longer standing)
    inside = via_point_windows(t, phase, [5.0], [3.0], [5.0], 1.0)
    assert np.flatnonzero(inside).tolist() == [4]
    # added only at t = 6: its window in phase has passed but for sample 6
    inside = via_point_windows(t, phase, [5.0], [6.0], [np.nan], 1.0)
    assert np.flatnonzero(inside).tolist() == [6]
    assert not via_point_windows(t, phase, [], [], [], 1.0).any()
    with pytest.raises(ValueError, match="positive number of seconds"):
        via_point_windows(t, phase, [5.0], [3.0], [np.nan], 0.0)
    with pytest.raises(ValueError, match="one value per via-point"):
        via_point_windows(t, phase, [5.0, 6.0], [3.0], [np.nan], 1.0)


def test_hold_intervals_and_held_time():
    spans = hold_intervals([(2.0, "hold"), (2.5, "hold"), (4.0, "resume"), (5.0, "resume"), (8.0, "hold")], 10.0)
    assert spans == [(2.0, 4.0), (8.0, 10.0)]  # a second hold or resume changes nothing; an open hold ends the run
    assert held_time(spans, 0.0, 10.0) == pytest.approx(4.0)
    assert held_time(spans, 3.0, 9.0) == pytest.approx(2.0)  # clipped to the run
    with pytest.raises(ValueError, match="expected 'hold' or 'resume'"):
        hold_intervals([(1.0, "pause")], 2.0)


def test_shared_run_metrics_small_case_by_hand():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    learned = np.zeros((5, 3))
    tip = np.zeros((5, 3))
    tip[:, 0] = [0.0, 1.0, 0.0, 4.0, 0.0]
    mahal = np.array([0.0, 1.0, 0.0, 4.0, 0.0])
    window = np.array([False, False, True, True, False])
    m = shared_run_metrics(t, tip, learned, mahal, np.full(5, 0.5), None, window, held_s=0.25)
    assert m.deviation_max_mm == pytest.approx(4.0)
    assert m.deviation_rms_mm == pytest.approx(math.sqrt(17.0 / 5.0))
    assert m.tube_fraction == pytest.approx(3.0 / 4.0)  # sample 3 (weight 1 s of 4 s) is outside
    assert m.time_outside_s == pytest.approx(2.0)  # samples 0, 1, 4: 0.5 + 1 + 0.5
    assert m.tube_fraction_outside == pytest.approx(1.0)
    assert m.e_rcm is None and m.held_s == 0.25
    with pytest.raises(ValueError, match="no sample with a finite tip"):
        shared_run_metrics(t, tip, learned, np.full(5, np.nan), np.zeros(5), None, window)
    with pytest.raises(ValueError, match="must match row for row"):
        shared_run_metrics(t, tip[:4], learned, mahal, np.zeros(5), None, window)


# --- reading adapted runs -----------------------------------------------------------------------


def test_adapted_run_read_with_hand_checked_metrics(make_tree, known):
    root = make_tree("participants", n_participants=2)
    known.add_shared_condition(root, n_participants=2, runs=2)
    data = load_study(root)
    assert data.modalities == ("M1", "M2")  # M3 is a condition, not a modality of the comparison
    assert data.conditions == ("M3",)
    assert [(r.participant_id, r.run) for r in data.adapted_runs] == [
        ("sub-01", 1),
        ("sub-01", 2),
        ("sub-02", 1),
        ("sub-02", 2),
    ]
    assert not data.skipped
    first = data.adapted_runs[0]
    _approx_metrics(first, known.shared_expected())
    _approx_metrics(data.adapted_runs[1], known.shared_expected(e_tra_mm=0.5))
    assert first.condition == "M3" and first.learned_from == "M2" and first.source == "sub-01/M2/gmr.tsv"
    assert first.n_undone == 1 and first.controller == "paper"
    vp = first.log.via_points
    assert [(v.seq, v.accepted, v.undone_at_s) for v in vp] == [(1, True, None), (2, False, None), (3, True, 1.5)]
    assert "RCM-feasible" in (vp[1].reason or "")
    assert [(h.at_s, h.action) for h in first.log.holds] == [(4.0, "hold"), (5.0, "resume")]
    assert set(data.condition_tlx) == {("sub-01", "M3"), ("sub-02", "M3")}
    assert set(data.tlx) == {(f"sub-0{i}", m) for i in (1, 2) for m in ("M1", "M2")}


def test_adapted_run_metrics_against_pandas(make_tree, known):
    """The tube fraction and deviation recomputed from the TSV with pandas (independent code)."""
    root = make_tree("participants", n_participants=1)
    known.add_shared_condition(root, n_participants=1, runs=1)
    df = pd.read_csv(root / RUN, sep="\t")
    t = df["t_s"].to_numpy()
    w = np.convolve(np.diff(t), [0.5, 0.5])  # the midpoint rule: half of each neighbouring interval
    inside = (df["learned_mahalanobis"] <= 2).to_numpy()
    dev = np.hypot.reduce(
        df[["x_mm", "y_mm", "z_mm"]].to_numpy() - df[["learned_x_mm", "learned_y_mm", "learned_z_mm"]].to_numpy(),
        axis=1,
    )
    m = load_study(root).adapted_runs[0].metrics
    assert m.tube_fraction == pytest.approx(w[inside].sum() / w.sum())
    assert m.deviation_max_mm == pytest.approx(dev.max())
    assert m.deviation_rms_mm == pytest.approx(np.sqrt(np.mean(dev**2)))


def test_a_condition_folder_without_runs_is_still_the_condition(make_tree, known):
    root = make_tree("participants", n_participants=2)
    known.add_shared_condition(root, n_participants=2, runs=1)
    for f in (root / "sub-02" / "M3").glob("run-*"):
        f.unlink()  # sub-02 has only its M3 tlx.json
    data = load_study(root)
    assert data.modalities == ("M1", "M2")
    assert [r.participant_id for r in data.adapted_runs] == ["sub-01"]
    assert set(data.condition_tlx) == {("sub-01", "M3"), ("sub-02", "M3")}
    assert [(s.what, s.reason) for s in data.skipped] == [
        ("sub-02/M3", "no run-<k>.tsv files: no shared-control run of this participant")
    ]


def _break(root: Path, how: str) -> None:
    tsv, side = root / RUN, (root / RUN).with_suffix(".json")
    meta = json.loads(side.read_text(encoding="utf-8"))
    if how == "cut":
        lines = tsv.read_text(encoding="utf-8").splitlines()
        tsv.write_text("\n".join(lines[:40]) + "\n" + lines[40][:7], encoding="utf-8")
        return
    if how == "not_json":
        side.write_text("{not json", encoding="utf-8")
        return
    if how == "no_shared":
        del meta["shared_control"]
    elif how == "bad_via_point":
        del meta["shared_control"]["via_points"][0]["point_mm"]
    elif how == "null_time":
        meta["shared_control"]["via_points"][1]["added_at_s"] = None
    elif how == "zero_correlation":
        meta["shared_control"]["correlation_time_s"] = 0
    elif how == "bad_hold":
        meta["shared_control"]["holds"][0]["action"] = "pause"
    elif how == "no_mahalanobis":
        df = pd.read_csv(tsv, sep="\t").drop(columns=["learned_mahalanobis"])
        df.to_csv(tsv, sep="\t", index=False, float_format="%.6f")
        meta["columns"] = list(df.columns)
    side.write_text(json.dumps(meta), encoding="utf-8")


@pytest.mark.parametrize(
    ("how", "reason"),
    [
        ("cut", r"truncated last line.*not used as a complete one"),
        ("not_json", r"sidecar run-1.json missing or unreadable .*not valid JSON"),
        ("no_shared", r"not a usable shared-control run: .*'shared_control' is missing"),
        ("bad_via_point", r"sidecar unusable .*via_points\[0\]' has no key 'point_mm'"),  # study.robot.runfile's check
        ("bad_hold", r"holds\[0\].*'action' is 'pause'"),
        ("null_time", r"via_points\[1\]: key 'added_at_s' is null, expected a number"),
        ("zero_correlation", r"'correlation_time_s' is 0.0, expected a positive number of seconds"),
        ("no_mahalanobis", r"missing column\(s\) learned_mahalanobis"),
    ],
)
def test_corrupt_adapted_run_is_skipped_with_its_reason(make_tree, known, tmp_path, how, reason):
    root = make_tree("participants", n_participants=2)
    known.add_shared_condition(root, n_participants=2, runs=2)
    _break(root, how)
    data = load_study(root)
    skipped = [s for s in data.skipped if s.what == RUN]
    assert len(skipped) == 1, data.skipped
    assert re.search(reason, skipped[0].reason), skipped[0].reason
    assert [(r.participant_id, r.run) for r in data.adapted_runs] == [("sub-01", 2), ("sub-02", 1), ("sub-02", 2)]
    summary = build_report(root, tmp_path / "report", n_boot=N_BOOT, figures=False)
    listed = pd.read_csv(tmp_path / "report" / "skipped.csv")
    assert RUN in set(listed["what"])
    runs = pd.read_csv(tmp_path / "report" / "shared_control_runs.csv")
    assert len(runs) == 3 and summary.results is not None and summary.results.has_shared


# --- the report ---------------------------------------------------------------------------------


def _tlx_raw_weighted(known, i: int, modality: str) -> tuple[float, float]:
    ratings, weights = known.shared_tlx_answers(i) if modality == "M3" else known.tlx_answers(i, modality)
    return sum(ratings.values()) / 6, sum(weights[s] * ratings[s] for s in known.SUBSCALES) / 15


@pytest.fixture(scope="module")
def m3_report(tmp_path_factory):
    import importlib.util

    spec = importlib.util.spec_from_file_location("analysis_tree", Path(__file__).with_name("conftest.py"))
    known = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(known)

    base = tmp_path_factory.mktemp("m3")
    root = known.write_tree(base / "participants", n_participants=6)
    known.add_shared_condition(root, n_participants=6, runs=2)
    summary = build_report(root, base / "report", n_boot=N_BOOT, pdf=True)
    return known, base / "report", summary


def test_report_section_has_the_right_numbers(m3_report):
    known, out, summary = m3_report
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "<h2>Shared control (M3)</h2>" in html
    assert "12 adapted runs of 6 participants" in html
    runs = pd.read_csv(out / "shared_control_runs.csv")
    assert len(runs) == 12
    for k, e_tra in ((1, 0.3), (2, 0.5)):
        row = runs[(runs["participant_id"] == "sub-03") & (runs["run"] == k)].iloc[0]
        for key, value in known.shared_expected(e_tra_mm=e_tra).items():
            assert row[key] == pytest.approx(value, abs=1e-5), key
    per = pd.read_csv(out / "shared_control_per_participant.csv")
    row = per[per["participant_id"] == "sub-03"].iloc[0]
    one, two = known.shared_expected(0.3), known.shared_expected(0.5)
    assert row["n_runs"] == 2
    for key in ("deviation_max_mm", "deviation_rms_mm", "e_tra_max_mm", "e_tra_rms_mm", "tube_fraction"):
        assert row[key] == pytest.approx((one[key] + two[key]) / 2, abs=1e-5), key  # median of two runs
    # the TLX tests, recomputed from the answers with scipy and statsmodels
    stats = pd.read_csv(out / "shared_control_stats.csv")
    assert list(stats["comparison"]) == ["M3 vs M1", "M3 vs M2", "M3 vs M1", "M3 vs M2"]
    p_expected = []
    for r in stats.itertuples():
        j = 0 if r.metric == "tlx_raw" else 1
        ref = r.comparison.split(" vs ")[1]
        x = [_tlx_raw_weighted(known, i, "M3")[j] for i in range(1, 7)]
        y = [_tlx_raw_weighted(known, i, ref)[j] for i in range(1, 7)]
        expected = sps.wilcoxon(x, y)
        assert r.n == 6
        assert r.p_value == pytest.approx(expected.pvalue, rel=1e-9)
        assert r.statistic == pytest.approx(expected.statistic)
        d = np.subtract(x, y)
        d = d[d != 0]
        ranks = sps.rankdata(np.abs(d))
        w_plus, w_minus = ranks[d > 0].sum(), ranks[d < 0].sum()
        assert r.effect_size == pytest.approx((w_plus - w_minus) / (w_plus + w_minus))  # matched-pairs r
        assert r.median_condition == pytest.approx(np.median(x), abs=1e-3)
        assert r.median_reference == pytest.approx(np.median(y), abs=1e-3)
        p_expected.append(expected.pvalue)
    np.testing.assert_allclose(stats["p_holm"], multipletests(p_expected, method="holm")[1], rtol=1e-9)
    assert "4 of 4 tests run, Holm-corrected together" in html
    # the figure, marked synthetic as every figure of simulated data
    assert (out / "shared_control_run.png").exists() and (out / "shared_control_run.svg").exists()
    assert "shared_control_run.png" in html
    from PIL import Image

    with Image.open(out / "shared_control_run.png") as img:
        assert "SYNTHETIC" in img.info.get("Description", "")
    assert summary.figures_missing == []
    # report.pdf: the summary page, the five figures of every report, and this one
    pages = re.findall(rb"/Type\s*/Page[^s]", (out / "report.pdf").read_bytes())
    assert len(pages) == 1 + 5 + 1


def test_m3_tlx_stays_out_of_the_main_tables(m3_report):
    _, out, _ = m3_report
    per = pd.read_csv(out / "per_participant.csv")
    assert set(per["modality"]) == {"M1", "M2"}
    assert "M3" not in set(pd.read_csv(out / "metrics.csv")["modality"])


def test_too_few_participants_are_not_tested(make_tree, known, tmp_path):
    assert shared_min_pairs() == 6  # 2 / 2**5 = 0.0625 >= 0.05 > 2 / 2**6
    root = make_tree("participants", n_participants=4)
    known.add_shared_condition(root, n_participants=4, runs=1)
    res = compute_results(load_study(root), n_boot=N_BOOT)
    assert len(res.shared_stats) == 4
    assert res.shared_stats["p_value"].isna().all() and res.shared_stats["p_holm"].isna().all()
    assert all(n.startswith("not tested: 4 participant(s)") for n in res.shared_stats["note"])
    build_report(root, tmp_path / "report", n_boot=N_BOOT, figures=False)
    html = (tmp_path / "report" / "report.html").read_text(encoding="utf-8")
    assert "none tested: fewer than 6 participants" in html


def _normalised(html: str) -> str:
    return re.sub(r"generated [^<]*? by", "generated X by", html)


def test_a_report_without_m3_removes_an_earlier_reports_shared_files(make_tree, known, tmp_path):
    root = make_tree("participants", n_participants=2)
    known.add_shared_condition(root, n_participants=2, runs=1)
    out = tmp_path / "report"
    build_report(root, out, n_boot=N_BOOT)
    assert {p.name for p in out.glob("shared_control*")} == {
        "shared_control_runs.csv",
        "shared_control_per_participant.csv",
        "shared_control_tlx.csv",
        "shared_control_stats.csv",
        "shared_control_run.png",
        "shared_control_run.svg",
    }
    shutil.rmtree(root / "sub-01" / "M3")
    shutil.rmtree(root / "sub-02" / "M3")
    build_report(root, out, n_boot=N_BOOT)
    assert not list(out.glob("shared_control*"))
    assert "Shared control" not in (out / "report.html").read_text(encoding="utf-8")


def test_no_section_without_m3_and_the_rest_is_unchanged(make_tree, known, tmp_path):
    """Without M3 no trace of the section; with M3 everything outside it is byte for byte the same."""
    root_a = make_tree("a/participants", n_participants=3)
    root_b = tmp_path / "b" / "participants"
    shutil.copytree(root_a, root_b)
    known.add_shared_condition(root_b, n_participants=3, runs=1)
    out_a, out_b = tmp_path / "a" / "report", tmp_path / "b" / "report"
    build_report(root_a, out_a, n_boot=N_BOOT)
    build_report(root_b, out_b, n_boot=N_BOOT)
    html_a = _normalised((out_a / "report.html").read_text(encoding="utf-8"))
    html_b = _normalised((out_b / "report.html").read_text(encoding="utf-8"))
    assert "Shared control" not in html_a and "shared_control" not in html_a
    assert not list(out_a.glob("shared_control*"))
    # B without its section and its files' entries is A
    start = html_b.index("\n\n<h2>Shared control (M3)</h2>")
    end = html_b.index("\n\n<h2>Calibration</h2>")
    stripped = html_b[:start] + html_b[end:]
    stripped = re.sub(r"<li>shared_control[^<]*</li>", "", stripped)
    assert stripped == html_a
    for f in sorted(out_a.iterdir()):
        if f.suffix in (".csv", ".png"):
            assert f.read_bytes() == (out_b / f.name).read_bytes(), f.name
