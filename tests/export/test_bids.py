"""``study export bids``: the Motion-BIDS export, checked by the official validator and read back with pandas.

Two data roots: the fixture tree of tests/analysis/conftest.py (every value known by construction)
and a real ``study demo --participants 2`` output (shared by the module; it takes about two minutes).
The validator is ``bids-validator-deno`` (the official one, with its Deno runtime; offline).  The round
trip reads only the BIDS files, with pandas, and recomputes L_tra (eq. (16)) and T_tot here.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.dataset import load_study
from study.cli import main as study_main
from study.errors import StudyError
from study.export.bids import BIDS_VERSION, TASK_LABEL, export_bids

VALIDATOR = shutil.which("bids-validator-deno", path=str(Path(sys.executable).parent)) or shutil.which(
    "bids-validator-deno"
)
needs_validator = pytest.mark.skipif(VALIDATOR is None, reason="bids-validator-deno is not installed (test extra)")

#: The warnings the validator gives on an export, each explained in docs/data-format.md (Motion-BIDS).
DOCUMENTED_WARNINGS = {
    "EVENTS_TSV_MISSING",
    "JSON_KEY_RECOMMENDED",  # HEDVersion, SourceDatasets
    "NO_AUTHORS",
    "TOO_FEW_AUTHORS",
    "SIDECAR_KEY_RECOMMENDED",  # DeviceSerialNumber, InstitutionName, InstitutionAddress, InstitutionalDepartmentName
}
DOCUMENTED_SUBCODES = {
    "HEDVersion",
    "SourceDatasets",
    "Authors",
    "DeviceSerialNumber",
    "InstitutionName",
    "InstitutionAddress",
    "InstitutionalDepartmentName",
    None,
}


def _tree_module():
    spec = importlib.util.spec_from_file_location(
        "analysis_tree_bids", Path(__file__).resolve().parent.parent / "analysis" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


known = _tree_module()


def _validate(dataset: Path, derivatives: bool = True) -> list[tuple[str, dict]]:
    """Every issue of the dataset and of its derivatives (checked to be there), as (which dataset, issue)."""
    out = subprocess.run(
        [VALIDATOR, str(dataset), "--recursive", "--max-rows", "-1", "--format", "json"],
        capture_output=True,
        text=True,
        timeout=280,
        env={**os.environ, "NO_COLOR": "1"},
    )
    report = json.loads(out.stdout)
    issues = [("raw", i) for i in report["issues"]["issues"]]
    for name, sub in report.get("derivativesSummary", {}).items():
        issues += [(name, i) for i in sub["issues"]["issues"]]
    if derivatives:
        assert "derivatives/reproduction" in " ".join(report.get("derivativesSummary", {})), report.keys()
    return issues


def _read_recording(motion_tsv: Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """A motion TSV with its channels.tsv and motion.json, by pandas and json only."""
    stem = str(motion_tsv)[: -len("_motion.tsv")]
    channels = pd.read_csv(stem + "_channels.tsv", sep="\t", dtype=str, keep_default_na=False)
    data = pd.read_csv(motion_tsv, sep="\t", header=None, names=list(channels["name"]), na_values=["n/a"])
    meta = json.loads(Path(stem + "_motion.json").read_text(encoding="utf-8"))
    return data, channels, meta


def _metrics_from_bids(data: pd.DataFrame, channels: pd.DataFrame) -> tuple[float, float]:
    """L_tra (eq. (16): segments whose two samples are valid) and T_tot = t_last - t_first."""
    latency = channels.loc[channels["type"] == "LATENCY", "name"].item()
    pos = channels[(channels["type"] == "POS") & (channels["tracked_point"] == "Tool")]
    cols = [pos.loc[pos["component"] == c, "name"].item() for c in ("x", "y", "z")]
    p = data[cols].to_numpy(dtype=float)
    ok = np.all(np.isfinite(p), axis=1)
    valid = channels[(channels["type"] == "MISC") & (channels["name"] == "valid")]
    if len(valid):
        ok &= data["valid"].to_numpy(dtype=float) > 0.5
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    length = float(steps[ok[1:] & ok[:-1]].sum())
    t = data[latency].to_numpy(dtype=float)
    return length, float(t[-1] - t[0])


def _motion_files(dataset: Path) -> list[Path]:
    return sorted(dataset.glob("sub-*/motion/*_motion.tsv"))


def _check_round_trip(dataset: Path, root: Path) -> int:
    """Every exported demo gives the native demo_metrics L_tra and T_tot to 1e-9; returns how many."""
    native = {d.path.resolve(): d.metrics for d in load_study(root).demos}
    files = _motion_files(dataset)
    assert len(files) == len(native)
    for f in files:
        data, channels, meta = _read_recording(f)
        length, duration = _metrics_from_bids(data, channels)
        m = native[(root / meta["SourceRecording"]).resolve()]
        assert length == pytest.approx(m.L_tra_mm, abs=1e-9, rel=0), f
        assert duration == pytest.approx(m.T_tot_s, abs=1e-9, rel=0), f
        assert meta["RecordingDuration"] == pytest.approx(m.T_tot_s, abs=1e-9, rel=0)
    return len(files)


# --------------------------------------------------------------------------------------------------
# the fixture tree


@pytest.fixture(scope="module")
def tree_export(tmp_path_factory):
    base = tmp_path_factory.mktemp("bids_tree")
    root = known.write_tree(base / "participants", n_participants=3, n_demos=2)
    summary = export_bids(root, base / "bids")
    return root, base / "bids", summary


def test_the_layout_follows_the_specification(tree_export):
    root, out, summary = tree_export
    desc = json.loads((out / "dataset_description.json").read_text(encoding="utf-8"))
    assert desc["DatasetType"] == "raw" and desc["BIDSVersion"] == BIDS_VERSION
    import study

    assert desc["GeneratedBy"][0]["Name"] == "ar-lfd-study" and desc["GeneratedBy"][0]["Version"] == study.__version__
    assert "SYNTHETIC" in desc["GeneratedBy"][0]["Description"] and "[synthetic data]" in desc["Name"]
    assert (out / "README").read_text(encoding="utf-8").count("SYNTHETIC") == 1
    assert (out / "CHANGES").read_text(encoding="utf-8").startswith("1.0.0 ")
    names = sorted(p.name for p in (out / "sub-01" / "motion").glob("*_motion.tsv"))
    assert names == [
        f"sub-01_task-{TASK_LABEL}_tracksys-LWR4FRI_acq-M1_run-1_motion.tsv",
        f"sub-01_task-{TASK_LABEL}_tracksys-LWR4FRI_acq-M1_run-2_motion.tsv",
        f"sub-01_task-{TASK_LABEL}_tracksys-NDIPolaris_acq-M2_run-1_motion.tsv",
        f"sub-01_task-{TASK_LABEL}_tracksys-NDIPolaris_acq-M2_run-2_motion.tsv",
    ]
    assert summary.participants == ("sub-01", "sub-02", "sub-03")
    assert len(summary.recordings) == 3 * 2 * 2 and len(summary.runs) == 1
    # no header row in the motion TSV: the first line is numbers
    first = (out / "sub-01" / "motion" / names[0]).read_text(encoding="utf-8").splitlines()[0].split("\t")
    assert [float(v) for v in first]
    data, channels, meta = _read_recording(out / "sub-01" / "motion" / names[0])
    assert list(channels.columns) == ["name", "component", "type", "tracked_point", "units", "reference_frame"] + [
        "description"
    ]
    assert list(channels["type"]) == ["LATENCY", "POS", "POS", "POS", "MISC"]
    assert list(channels["units"]) == ["s", "mm", "mm", "mm", "n/a"]
    assert meta["SamplingFrequency"] == known.RATE_HZ and meta["TaskName"] == TASK_LABEL
    assert meta["Manufacturer"] == "KUKA" and meta["ManufacturersModelName"] == "LWR 4+"
    assert meta["POSChannelCount"] == 3 and meta["LATENCYChannelCount"] == 1 and meta["MISCChannelCount"] == 1
    assert meta["MotionChannelCount"] == len(channels) == data.shape[1]
    rows = known.demo_rows(1, "M1", 1)
    np.testing.assert_allclose(data.to_numpy(dtype=float), rows, atol=5e-7)  # the fixture's 6-decimal values


def test_participants_and_scans(tree_export):
    root, out, _ = tree_export
    parts = pd.read_csv(out / "participants.tsv", sep="\t", dtype=str)
    assert list(parts["participant_id"]) == ["sub-01", "sub-02", "sub-03"]
    assert list(parts["age"]) == ["25", "26", "27"]
    assert list(parts["sex"]) == ["M", "F", "M"]
    assert list(parts["modality_order"]) == ["M1,M2", "M2,M1", "M1,M2"]
    assert "consent" not in parts.columns and "enrolled_utc" not in parts.columns
    scans = pd.read_csv(out / "sub-02" / "sub-02_scans.tsv", sep="\t", dtype=str, keep_default_na=False)
    listed = set(scans["filename"])
    on_disk = {f"motion/{p.name}" for p in (out / "sub-02" / "motion").glob("*_motion.tsv")}
    assert listed == on_disk
    assert set(scans["acq_time"]) == {"n/a"}  # the fixture's sidecars have no start_time_utc


def test_nasa_tlx_goes_to_phenotype(tree_export):
    _, out, summary = tree_export
    assert summary.tlx_rows == 6
    for mod in ("M1", "M2"):
        table = pd.read_csv(out / "phenotype" / f"nasatlx_{mod}.tsv", sep="\t")
        assert list(table["participant_id"]) == ["sub-01", "sub-02", "sub-03"]
        for i, row in zip((1, 2, 3), table.itertuples()):
            ratings, weights = known.tlx_answers(i, mod)
            for s in known.SUBSCALES:
                assert getattr(row, s) == ratings[s] and getattr(row, f"{s}_weight") == weights[s]
            assert row.raw == pytest.approx(sum(ratings.values()) / 6, abs=1e-12)
            assert row.weighted == pytest.approx(sum(weights[s] * ratings[s] for s in known.SUBSCALES) / 15, abs=1e-9)


def test_reproduction_runs_are_a_derivative_dataset(tree_export):
    _, out, summary = tree_export
    deriv = out / "derivatives" / "reproduction"
    desc = json.loads((deriv / "dataset_description.json").read_text(encoding="utf-8"))
    assert desc["DatasetType"] == "derivative" and desc["GeneratedBy"][0]["Name"] == "ar-lfd-study"
    (run,) = sorted(deriv.glob("sub-*/motion/*_motion.tsv"))
    assert run.name == f"sub-01_task-{TASK_LABEL}_tracksys-LWR4sim_acq-M2_run-1_motion.tsv"
    data, channels, meta = _read_recording(run)
    e_tra = data["e_tra_mm"].to_numpy()
    np.testing.assert_allclose(e_tra, known.E_TRA_MM, atol=1e-12)
    np.testing.assert_allclose(data["e_rcm_mm"].to_numpy(), known.E_RCM_MM, atol=1e-12)
    x = data[["x_mm", "y_mm", "z_mm"]].to_numpy()
    xd = data[["xd_mm", "yd_mm", "zd_mm"]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(x - xd, axis=1), known.E_TRA_MM, atol=1e-6)
    assert meta["RCMPoint_mm"] == pytest.approx(list(known.RCM_MM))
    # no record_period_s in the fixture's run: the effective rate (100 intervals in 10 s) stands in
    assert meta["SamplingFrequency"] == pytest.approx(10.0) and "SamplingFrequencyNote" in meta
    assert set(channels.loc[channels["tracked_point"] == "DesiredTool", "type"]) == {"POS"}
    assert (channels["type"] == "JNTANG").sum() == 7


def test_round_trip_gives_the_native_metrics(tree_export):
    root, out, _ = tree_export
    assert _check_round_trip(out, root) == 12
    # and the fixture's values by construction: a square of side s -> 4 s, a line -> its length
    data, channels, _ = _read_recording(
        out / "sub-02" / "motion" / f"sub-02_task-{TASK_LABEL}_tracksys-LWR4FRI_acq-M1_run-2_motion.tsv"
    )
    length, duration = _metrics_from_bids(data, channels)
    assert length == pytest.approx(4 * known.side_mm(2, 2), abs=1e-4)
    assert duration == pytest.approx(known.duration_s(2, "M1", 2), abs=1e-9)


def _assert_valid(out: Path) -> None:
    """The validator finds no error, and only the warnings docs/data-format.md explains."""
    issues = _validate(out)
    errors = [(where, i["code"], i.get("location")) for where, i in issues if i["severity"] == "error"]
    assert errors == []
    warnings = {(i["code"], i.get("subCode")) for _, i in issues if i["severity"] == "warning"}
    assert {c for c, _ in warnings} <= DOCUMENTED_WARNINGS, warnings
    assert {s for _, s in warnings} <= DOCUMENTED_SUBCODES, warnings


@needs_validator
def test_the_official_validator_accepts_the_tree_export(tree_export):
    _, out, _ = tree_export
    _assert_valid(out)


# --------------------------------------------------------------------------------------------------
# what is left out


def _edit_registry(root: Path, pid: str, column: str, value: str) -> None:
    path = root / "participants.tsv"
    lines = path.read_text(encoding="utf-8").splitlines()
    cols = lines[0].split("\t")
    for i, line in enumerate(lines):
        cells = line.split("\t")
        if cells[0] == pid:
            cells[cols.index(column)] = value
            lines[i] = "\t".join(cells)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def test_a_participant_without_consent_is_not_exported(tmp_path):
    root = known.write_tree(tmp_path / "participants", n_participants=3, n_demos=1)
    _edit_registry(root, "sub-02", "consent", "no")
    summary = export_bids(root, tmp_path / "bids")
    out = tmp_path / "bids"
    assert summary.participants == ("sub-01", "sub-03")
    assert list(pd.read_csv(out / "participants.tsv", sep="\t")["participant_id"]) == ["sub-01", "sub-03"]
    assert not (out / "sub-02").exists()
    for mod in ("M1", "M2"):
        assert "sub-02" not in set(pd.read_csv(out / "phenotype" / f"nasatlx_{mod}.tsv", sep="\t")["participant_id"])
    assert not any("sub-02" in p.name for p in out.rglob("*"))
    assert any(item.what == "sub-02" and "consent is 'no'" in item.reason for item in summary.left_out)
    assert "sub-02: participants.tsv says consent is 'no'" in str(summary)


def test_cut_and_invalid_recordings(tmp_path):
    root = known.write_tree(tmp_path / "participants", n_participants=2, n_demos=2, runs=False)
    # sub-01 M1 demo-2 was cut: clean_stop false -> left out with the reason
    side = root / "sub-01" / "M1" / "demo-2.json"
    meta = json.loads(side.read_text(encoding="utf-8"))
    meta["clean_stop"] = False
    side.write_text(json.dumps(meta), encoding="utf-8")
    # sub-02 M2 demo-1: samples 10-19 occluded (valid 0, positions nan), as the tracker writes them
    demo = root / "sub-02" / "M2" / "demo-1.tsv"
    lines = demo.read_text(encoding="utf-8").splitlines()
    for i in range(11, 21):
        cells = lines[i].split("\t")
        lines[i] = "\t".join([cells[0], "nan", "nan", "nan", "0.000000"])
    demo.write_text("\n".join(lines) + "\n", encoding="utf-8")
    # sub-02 M1 demo-2: recorded without calibration (tracker frame) by a device the export does not know
    side = root / "sub-02" / "M1" / "demo-2.json"
    meta = json.loads(side.read_text(encoding="utf-8"))
    meta["frame"], meta["source_device"] = "tracker", "optitrack_duo (NatNet)"
    side.write_text(json.dumps(meta), encoding="utf-8")
    summary = export_bids(root, tmp_path / "bids")
    out = tmp_path / "bids"
    (odd,) = out.glob("sub-02/motion/*acq-M1_run-2_motion.tsv")
    assert "_tracksys-unknown_" in odd.name
    _, odd_channels, odd_meta = _read_recording(odd)
    assert set(odd_channels.loc[odd_channels["type"] == "POS", "reference_frame"]) == {"tracker"}
    levels = json.loads(Path(str(odd).replace("_motion.tsv", "_channels.json")).read_text(encoding="utf-8"))
    assert set(levels["reference_frame"]["Levels"]) == {"tracker"}
    assert odd_meta["SourceDevice"] == "optitrack_duo (NatNet)"
    assert any("is not a known device" in item.reason for item in summary.left_out)
    assert not list(out.glob("sub-01/motion/*acq-M1_run-2_*"))
    assert any(item.what == "sub-01/M1/demo-2.tsv" and "recording was cut" in item.reason for item in summary.left_out)
    f = out / "sub-02" / "motion" / f"sub-02_task-{TASK_LABEL}_tracksys-NDIPolaris_acq-M2_run-1_motion.tsv"
    text = f.read_text(encoding="utf-8").splitlines()
    assert text[10].split("\t")[1:] == ["n/a", "n/a", "n/a", "0"]
    data, channels, meta = _read_recording(f)
    assert int((data["valid"] == 0).sum()) == 10 and meta["SubjectArtefactDescription"].startswith("10 of ")
    assert _check_round_trip(out, root) == 7
    length, _ = _metrics_from_bids(data, channels)
    assert length < known.line_mm(2, 1) - 1.0  # the gap adds no length
    if VALIDATOR is not None:
        assert [i["code"] for _, i in _validate(out, derivatives=False) if i["severity"] == "error"] == []


def test_bad_input_is_the_report_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(StudyError, match="is this a study data root"):
        export_bids(tmp_path / "empty", tmp_path / "bids")
    with pytest.raises(StudyError, match="no such folder"):
        export_bids(tmp_path / "missing", tmp_path / "bids")
    assert not (tmp_path / "bids").exists()
    root = known.write_tree(tmp_path / "participants", n_participants=1, n_demos=1)
    with pytest.raises(StudyError, match="outside the data root"):
        export_bids(root, root / "bids")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x", encoding="utf-8")
    with pytest.raises(StudyError, match="not an empty folder"):
        export_bids(root, tmp_path / "full")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "full", "participants"]  # nothing half-written


def test_the_command_prints_the_summary(tmp_path, capsys):
    root = known.write_tree(tmp_path / "participants", n_participants=1, n_demos=1)
    assert study_main(["export", "bids", str(tmp_path), "--out", str(tmp_path / "bids")]) == 0
    text = capsys.readouterr().out
    assert "wrote the Motion-BIDS dataset" in text and "1 participant(s): sub-01" in text
    assert "column" not in text or "left out" in text
    assert (tmp_path / "bids" / "sub-01").is_dir() and root.is_dir()


# --------------------------------------------------------------------------------------------------
# a real `study demo` output


@pytest.fixture(scope="module")
def demo_export(tmp_path_factory):
    base = tmp_path_factory.mktemp("bids_demo")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "study",
            "demo",
            "--participants",
            "2",
            "--no-report",
            "--out",
            str(base / "demo"),
        ],
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    root = base / "demo" / "participants"
    summary = export_bids(base / "demo", base / "bids")
    return root, base / "bids", summary


@needs_validator
def test_the_official_validator_accepts_the_demo_export(demo_export):
    _, out, summary = demo_export
    _assert_valid(out)
    assert summary.synthetic and len(summary.participants) == 2 and summary.runs


def test_demo_round_trip_and_channels(demo_export):
    root, out, _ = demo_export
    assert _check_round_trip(out, root) >= 2 * 2 * 1
    m1 = sorted(out.glob("sub-01/motion/*acq-M1_run-*_motion.tsv"))[0]
    data, channels, meta = _read_recording(m1)
    assert meta["TrackingSystemName"].startswith("KUKA LWR 4+") and meta["JNTANGChannelCount"] == 7
    assert set(channels.loc[channels["type"] == "ORNT", "component"]) == {"quat_w", "quat_x", "quat_y", "quat_z"}
    # every value is the data root's text: compare with the native TSV read by pandas
    native = pd.read_csv(root / meta["SourceRecording"], sep="\t")
    for name in channels["name"]:
        if name != "t_s":
            np.testing.assert_array_equal(data[name].to_numpy(dtype=float), native[name].to_numpy(dtype=float))
    np.testing.assert_allclose(data["t_s"].to_numpy(), native["t_s"] - native["t_s"].iloc[0], atol=1e-12)
    m2 = sorted(out.glob("sub-01/motion/*acq-M2_run-*_motion.tsv"))[0]
    _, ch2, meta2 = _read_recording(m2)
    assert meta2["Manufacturer"] == "Northern Digital Inc." and meta2["JNTANGChannelCount"] == 0
    assert not (ch2["type"] == "JNTANG").any()  # M2's joints are solved, not measured
    scans = pd.read_csv(out / "sub-01" / "sub-01_scans.tsv", sep="\t")
    assert scans["acq_time"].str.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z").all()
    side = json.loads((root / meta["SourceRecording"]).with_suffix(".json").read_text(encoding="utf-8"))
    row = scans.loc[scans["filename"] == f"motion/{m1.name}", "acq_time"].item()
    assert row[:19] == side["start_time_utc"][:19]
    assert not math.isnan(meta["SamplingFrequencyEffective"])
