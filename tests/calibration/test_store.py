"""calibration.json: typed sections, round trip per section, errors naming file and key."""

from __future__ import annotations

import json

import numpy as np
import pytest

from study.calibration.store import load_calibration, save_calibration_section
from study.data import read_json
from study.errors import DataFormatError

PIVOT = {
    "tip_in_stylus_mm": [-2.1, 1.4, -158.6],
    "pivot_in_tracker_mm": [0, 0, -1000],
    "rms_mm": 0.21,
    "max_mm": 0.38,
    "n_poses": 200,
    "n_inliers": 198,
    "rotation_spread_deg": 41.5,
    "accepted": True,
    "threshold_mm": 0.5,
    "synthetic": True,
    "truth_error": {"tip_mm": 0.05},
}
HAND_EYE = {
    "tracker2base": np.eye(4).tolist(),
    "ref2tcp": np.eye(4).tolist(),
    "method": "refined",
    "residual_rms_mm": 0.3,
    "residual_max_mm": 0.7,
    "validation": {"median_mm": 1.9, "sd_mm": 0.3, "max_mm": 2.6, "n": 8, "errors_mm": [1.9] * 8},
    "n_poses": 50,
    "n_inliers": 49,
    "accepted": True,
    "threshold_mm": 2.5,
    "synthetic": True,
}
HEADSET = {
    "tracker2headset": np.eye(4).tolist(),
    "fre_mm": 1.2,
    "tre_mm": None,
    "tre_target_in_tracker_mm": [1.0, 2.0, 3.0],
    "n_points": 3,
    "accepted": True,
    "threshold_mm": 2.0,
    "synthetic": False,
    "note": "a key the reader does not know",
}


def test_sections_round_trip(tmp_path):
    path = tmp_path / "calibration.json"
    for name, content in (("pivot", PIVOT), ("hand_eye", HAND_EYE), ("headset", HEADSET)):
        save_calibration_section(path, name, content)
    on_disk = read_json(path)
    assert on_disk == {
        "format_version": 1,
        "pivot": PIVOT,
        "hand_eye": HAND_EYE,
        "headset": HEADSET,
    }  # written unchanged
    cal = load_calibration(path)
    for section, name in ((cal.pivot, "pivot"), (cal.hand_eye, "hand_eye"), (cal.headset, "headset")):
        assert section is not None
        assert section.to_json() == on_disk[name] and list(section.to_json()) == list(on_disk[name])
    assert cal.pivot.rms_mm == 0.21 and cal.pivot.n_poses == 200 and cal.pivot.tip_in_stylus_mm == (-2.1, 1.4, -158.6)
    assert (
        cal.hand_eye.validation.median_mm == 1.9 and cal.hand_eye.validation.n == 8 and cal.hand_eye.method == "refined"
    )
    assert cal.headset.tre_mm is None and cal.headset.extra == {"note": "a key the reader does not know"}
    np.testing.assert_array_equal(cal.tip_in_stylus_mm, PIVOT["tip_in_stylus_mm"])
    np.testing.assert_array_equal(cal.tracker2base, np.eye(4))
    assert cal.synthetic


def test_hand_eye_without_validation_poses(tmp_path):
    path = tmp_path / "calibration.json"
    save_calibration_section(path, "hand_eye", {**HAND_EYE, "validation": None})
    cal = load_calibration(path)
    assert cal.hand_eye.validation is None and cal.hand_eye.to_json()["validation"] is None


@pytest.mark.parametrize(
    ("section", "content", "match"),
    [
        (
            "hand_eye",
            {k: v for k, v in HAND_EYE.items() if k != "tracker2base"},
            r"calibration\.json: hand_eye: key 'tracker2base' is missing",
        ),
        (
            "headset",
            {k: v for k, v in HEADSET.items() if k != "tracker2headset"},
            r"calibration\.json: headset: key 'tracker2headset' is missing",
        ),
        (
            "pivot",
            {k: v for k, v in PIVOT.items() if k != "tip_in_stylus_mm"},
            r"calibration\.json: pivot\.tip_in_stylus_mm: expected 3 numbers",
        ),
        (
            "pivot",
            {**PIVOT, "rms_mm": "small"},
            r"calibration\.json: pivot: key 'rms_mm' is 'small', expected a number",
        ),
        (
            "hand_eye",
            {**HAND_EYE, "validation": {"median_mm": [1]}},
            r"hand_eye\.validation: key 'median_mm' is \[1\], expected a number",
        ),
    ],
)
def test_missing_or_bad_keys_name_file_and_key(tmp_path, section, content, match):
    path = tmp_path / "calibration.json"
    with pytest.raises(DataFormatError, match=match):  # the writer checks as the reader reads
        save_calibration_section(path, section, content)
    assert not path.exists()
    path.write_text(f'{{"format_version": 1, "{section}": {json.dumps(content)}}}', encoding="utf-8")
    with pytest.raises(DataFormatError, match=match):
        load_calibration(path)
