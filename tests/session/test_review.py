"""The calibration review against the protocol's thresholds, the last rejection from the log, the GMR tube
outline and the newest reproduction run; references are values written by hand in the test."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from study.data import reproduction_dir
from study.errors import DataFormatError, StudyError
from study.session.review import (
    CalibrationSection,
    HandEyeReview,
    HeadsetReview,
    PivotReview,
    calibration_rejection,
    newest_run,
    replay_video,
    review_calibration,
    tube_outline_xy,
)

EYE = np.eye(4).tolist()


def _calibration(path, *, pivot_rms=0.3, he_median=3.1, fre=5.0, sections=("pivot", "hand_eye", "headset")):
    data = {"format_version": 1}
    if "pivot" in sections:
        data["pivot"] = {
            "tip_in_stylus_mm": [1.234, -5.0, 160.126],
            "rms_mm": pivot_rms,
            "max_mm": 0.71,
            "threshold_mm": 0.5,
            "accepted": True,
        }
    if "hand_eye" in sections:
        data["hand_eye"] = {
            "tracker2base": EYE,
            "method": "park",
            "n_poses": 25,
            "residual_rms_mm": 0.8,
            "validation": {"median_mm": he_median, "sd_mm": 0.4, "n": 10},
            "threshold_mm": 2.5,
            "accepted": False,
        }
    if "headset" in sections:
        data["headset"] = {"tracker2headset": EYE, "n_points": 8, "fre_mm": fre, "tre_mm": 3.3}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_each_section_against_the_protocol_thresholds(tmp_path, protocol):
    # the paper's thresholds: pivot RMS 0.5 mm, eye-to-hand validation median 2.5 mm, headset FRE 5.0 mm
    assert (
        protocol.calibration.accept_pivot_rms_mm,
        protocol.calibration.accept_hand_eye_median_mm,
        protocol.calibration.accept_headset_fre_mm,
    ) == (0.5, 2.5, 5.0)
    report = review_calibration(_calibration(tmp_path / "calibration.json"), protocol)
    pivot, hand_eye, headset = report.sections
    assert isinstance(pivot, PivotReview) and isinstance(hand_eye, HandEyeReview) and isinstance(headset, HeadsetReview)
    assert [s.section for s in report.sections] == list(CalibrationSection)
    assert (pivot.value_mm, pivot.threshold_mm, pivot.within_threshold) == (0.3, 0.5, True)
    assert (hand_eye.value_mm, hand_eye.threshold_mm, hand_eye.within_threshold) == (3.1, 2.5, False)
    assert (headset.value_mm, headset.threshold_mm, headset.within_threshold) == (
        5.0,
        5.0,
        True,
    )  # on the threshold: accepted
    assert not report.accepted
    # what the procedure stored is kept apart from the check
    assert (pivot.recorded_accepted, hand_eye.recorded_accepted, headset.recorded_accepted) == (True, False, None)
    assert (pivot.recorded_threshold_mm, headset.recorded_threshold_mm) == (0.5, None)
    assert pivot.tip_in_stylus_mm == (1.234, -5.0, 160.126) and pivot.max_mm == 0.71
    assert (hand_eye.method, hand_eye.n_poses, hand_eye.validation_sd_mm, hand_eye.validation_n) == (
        "park",
        25,
        0.4,
        10,
    )
    assert (headset.n_points, headset.tre_mm) == (8, 3.3)


def test_accepted_only_with_every_section_within(tmp_path, protocol):
    path = tmp_path / "calibration.json"
    assert review_calibration(_calibration(path, he_median=2.4), protocol).accepted
    assert not review_calibration(_calibration(path, he_median=2.4, fre=5.01), protocol).accepted
    stricter = dataclasses.replace(
        protocol, calibration=dataclasses.replace(protocol.calibration, accept_pivot_rms_mm=0.2)
    )
    report = review_calibration(_calibration(path, he_median=2.4), stricter)
    assert not report.accepted and not report.section(CalibrationSection.PIVOT).within_threshold
    missing = review_calibration(_calibration(path, he_median=2.4, sections=("pivot", "headset")), protocol)
    assert not missing.accepted and [s.section for s in missing.present] == [
        CalibrationSection.PIVOT,
        CalibrationSection.HEADSET,
    ]
    assert review_calibration(tmp_path / "nothing.json", protocol) is None


def test_a_malformed_transform_is_named(tmp_path, protocol):
    path = _calibration(tmp_path / "calibration.json")
    data = json.loads(path.read_text())
    data["hand_eye"]["tracker2base"] = [[1, 0], [0, 1]]
    path.write_text(json.dumps(data))
    with pytest.raises(DataFormatError, match="hand_eye.tracker2base"):
        review_calibration(path, protocol)


def test_the_lab_calibration_step_returns_the_review(tmp_path, protocol):
    from study.session.lab import check_calibration_file

    limit = protocol.calibration.accept_hand_eye_median_mm
    path = _calibration(tmp_path / "sub-01" / "calibration.json", he_median=limit + 0.1)
    request = SimpleNamespace(
        path=path, participant=SimpleNamespace(participant_id="sub-01"), data_root=tmp_path, protocol=protocol
    )
    out = check_calibration_file(request)
    assert out["accepted"] is False and out["sections"]["hand_eye"] == {
        "accepted": False,
        "validation median": pytest.approx(limit + 0.1),
        "threshold_mm": limit,
    }
    assert out["sections"]["pivot"]["accepted"] is True
    missing = SimpleNamespace(
        path=tmp_path / "sub-02" / "calibration.json",
        participant=SimpleNamespace(participant_id="sub-02"),
        data_root=tmp_path,
        protocol=protocol,
    )
    with pytest.raises(StudyError, match="study calibrate pivot.*--participant sub-02"):
        check_calibration_file(missing)


def _rec(event, **payload):
    return {"event": event, **payload}


def test_calibration_rejection_from_the_log():
    assert calibration_rejection([]) == ""
    assert calibration_rejection([_rec("step_started", step="calibration")]) == ""
    redo = _rec("calibration_rejected", summary={"accepted": False, "operator": "redo"})
    assert calibration_rejection([redo]) == "the operator asked for a redo"
    outside = _rec(
        "calibration_rejected",
        summary={
            "accepted": False,
            "sections": {"pivot": {"accepted": True}, "hand_eye": {"accepted": False}, "headset": {"accepted": False}},
        },
    )
    assert calibration_rejection([redo, outside]) == "outside the thresholds: hand_eye, headset"
    assert calibration_rejection([_rec("calibration_rejected", summary={"accepted": False})]) == "rejected"
    failed = _rec("step_failed", step="calibration", error="StudyError: calibration.json does not exist")
    assert calibration_rejection([outside, failed]) == "StudyError: calibration.json does not exist"
    assert calibration_rejection([outside, _rec("step_failed", step="learning:M1", error="x")]) == ""
    assert calibration_rejection([outside, _rec("step_completed", step="calibration")]) == ""


def test_tube_outline_of_straight_paths():
    # along x with sd 3 mm across (y) and 1 mm along: the 2-sigma tube is y = +-6
    mean = np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)])
    cov = np.tile(np.diag([1.0, 9.0, 4.0]), (5, 1, 1))
    outline = tube_outline_xy(mean, cov)
    assert outline.shape == (11, 2)
    np.testing.assert_allclose(outline[:5], np.column_stack([np.arange(5.0), np.full(5, 6.0)]), atol=1e-12)
    np.testing.assert_allclose(outline[5:10], np.column_stack([np.arange(5.0)[::-1], np.full(5, -6.0)]), atol=1e-12)
    np.testing.assert_allclose(outline[10], outline[0])
    # along the diagonal with isotropic sd 2 mm, 1 sigma: offsets of 2 mm along (-1, 1)/sqrt(2)
    diag = np.column_stack([np.arange(4.0), np.arange(4.0), np.zeros(4)])
    outline = tube_outline_xy(diag, np.tile(np.eye(3) * 4.0, (4, 1, 1)), k=1.0)
    np.testing.assert_allclose(outline[:4] - diag[:, :2], np.tile([-np.sqrt(2.0), np.sqrt(2.0)], (4, 1)), atol=1e-12)


def test_newest_run_of_a_modality_and_its_replay(tmp_path):
    folder = reproduction_dir(tmp_path, "sub-01")
    assert newest_run(tmp_path, "sub-01", "M1") is None
    folder.mkdir(parents=True)
    for k, m in ((1, "M1"), (2, "M2"), (10, "M1"), (9, "M1")):
        (folder / f"run-{k}.tsv").write_text("t_s\tx_mm\ty_mm\tz_mm\n")
        (folder / f"run-{k}.json").write_text(
            json.dumps(
                {
                    "format_version": 1,
                    "columns": ["t_s", "x_mm", "y_mm", "z_mm"],
                    "clean_stop": True,
                    "n_rows": 0,
                    "modality": m,
                    "target": "simulation",
                    "rcm_mm": [0.0, 0.0, 0.0],
                    "replay": f"replay-{k}.gif",
                }
            )
        )
    (folder / "run-2-fri.json").write_text(json.dumps({"modality": "M1"}))  # the FRI send record is not a run
    (folder / "run-11.tsv").write_text("t_s\tx_mm\ty_mm\tz_mm\n")
    (folder / "run-11.json").write_text("{not json")
    assert (
        newest_run(tmp_path, "sub-01", "M1") == folder / "run-10.tsv"
    )  # by number, not by name (run-9 sorts after run-10)
    assert newest_run(tmp_path, "sub-01", "M2") == folder / "run-2.tsv"
    assert replay_video({"replay": "replay-10.gif"}, folder / "run-10.tsv") is None  # not rendered
    (folder / "replay-10.gif").write_bytes(b"GIF89a")
    assert replay_video({"replay": "replay-10.gif"}, folder / "run-10.tsv") == folder / "replay-10.gif"
    assert replay_video({}, folder / "run-10.tsv") is None and replay_video(None, None) is None
