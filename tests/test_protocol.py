"""Protocol loader: the shipped file, and every kind of malformed file."""

import re
import subprocess
import sys

import numpy as np
import pytest

from study.errors import ProtocolError
from study.protocol import SharedControlCondition, default_protocol_path, load_protocol, with_shared_control

GOOD = default_protocol_path().read_text(encoding="utf-8")


def test_shipped_protocol_is_the_papers_study():
    p = load_protocol()
    assert p.modality_ids == ("M1", "M2")
    assert [m.repetitions for m in p.modalities] == [6, 6]
    assert p.modality("M1").devices == ("robot",)
    assert set(p.modality("M2").devices) == {"tracker", "headset"}
    np.testing.assert_array_equal(p.rcm.point_mm, [-334.3, 523.5, 224.8])
    assert p.tlx == "weighted"
    assert p.counterbalancing == "latin_square"
    assert p.calibration.hand_eye_poses == 50


def test_contour_sampling_is_even_in_arc_length():
    c = load_protocol().contour
    pts = c.sample(300)
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.std() / steps.mean() < 0.02
    np.testing.assert_allclose(pts[0], c.points_mm[0], atol=1e-9)
    np.testing.assert_allclose(pts[-1], c.points_mm[-1], atol=1e-9)
    # the polyline through the control points is a lower bound of the spline's length
    chord = np.sum(np.linalg.norm(np.diff(c.points_mm, axis=0), axis=1))
    assert chord <= c.length_mm() < 1.2 * chord


def _write(tmp_path, text):
    path = tmp_path / "p.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _replace(old, new):
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("this is = = not toml", "not valid TOML"),
        (_replace("format_version = 1", "format_version = 7"), "key 'format_version'"),
        (_replace('tlx = "weighted"', 'tlx = "heavy"'), r"key 'study.tlx': expected one of raw, weighted"),
        (
            _replace("repetitions = 6", "repetitions = 0"),
            r"key 'modalities\[0\].repetitions': expected an integer >= 1",
        ),
        (_replace("repetitions = 6", 'repetitions = "six"'), r"modalities\[0\].repetitions"),
        (_replace('devices = ["robot"]', 'devices = ["joystick"]'), r"modalities\[0\].devices"),
        (_replace('id = "M2"', 'id = "M1"'), "unique"),
        (
            _replace("point_mm = [-334.3, 523.5, 224.8]", "point_mm = [-334.3, 523.5]"),
            r"key 'rcm.point_mm': expected a list of 3 numbers",
        ),
        (_replace("insertion_depth_mm = [20.0, 220.0]", "insertion_depth_mm = [220.0, 20.0]"), "min < max"),
        (_replace("    [-349.2, 545.0, 102.1],", "    [-349.2, 545.0],"), r"key 'contour.points_mm\[1\]'"),
        (_replace("fri_cycle_ms = 1.0", "fri_cycle_ms = 0.1"), "between 1 and 100 ms"),
        (_replace('type = "polaris_vicra"', 'type = "optitrack"'), r"key 'tracker.type'"),
        (
            _replace("shaft_length_mm = 300.0", "shaft_length_mm = -3"),
            r"key 'tool.shaft_length_mm': expected a positive number",
        ),
        (_replace("port = 8765", "port = 99999"), r"key 'tracker.port'"),
        (re.sub(r"\[headset\][^\[]*", "", GOOD), r"key 'headset' is missing: expected a table"),
        (
            _replace("header_version = 1 ", "header_version = 3 "),
            r"key 'headset.header_version': expected an integer >= 1 and <= 2, got 3",
        ),
        (
            _replace("client_stall_timeout_s = 2.0", "client_stall_timeout_s = 0"),
            r"key 'headset.client_stall_timeout_s': expected a positive number, got 0",
        ),
        (_replace('units = "m" ', 'units = "cm" '), r"key 'headset.units': expected one of m, mm, got 'cm'"),
        (_replace("hand_eye_poses = 50\n", ""), r"key 'calibration.hand_eye_poses' is missing"),
    ],
)
def test_malformed_protocol_names_file_key_and_expectation(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ProtocolError, match=message) as info:
        load_protocol(path)
    assert str(path) in str(info.value)


def test_headset_settings(tmp_path):
    h = load_protocol().headset
    assert (h.igtl_port, h.units, h.header_version, h.client_stall_timeout_s) == (18944, "m", 1, 2.0)
    # a protocol written before these keys existed: version 1 (every client) and a 2 s stall time-out
    text = re.sub(r"^(header_version|client_stall_timeout_s) = .*\n", "", GOOD, flags=re.M)
    assert "header_version" not in text.split("[headset]")[1].split("[calibration]")[0]
    old = load_protocol(_write(tmp_path, text)).headset
    assert (old.header_version, old.client_stall_timeout_s) == (1, 2.0)
    v2 = load_protocol(_write(tmp_path, _replace("header_version = 1 ", "header_version = 2 "))).headset
    assert v2.header_version == 2


def test_missing_file(tmp_path):
    with pytest.raises(ProtocolError, match="protocol file not found"):
        load_protocol(tmp_path / "nope.toml")


def test_cli_check_reports_error_without_traceback(tmp_path):
    path = _write(tmp_path, _replace("repetitions = 6", "repetitions = -1"))
    proc = subprocess.run(
        [sys.executable, "-m", "study", "protocol", "check", str(path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 3  # a domain error: the file is wrong, not the command line
    assert "modalities[0].repetitions" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_check_good_file():
    proc = subprocess.run(
        [sys.executable, "-m", "study", "protocol", "check"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert "valid protocol 'tumor_resection'" in proc.stdout


DUPLICATE = "    [-349.2, 545.0, 102.1],"


@pytest.mark.parametrize(
    ("text", "which"),
    [
        (_replace(DUPLICATE, DUPLICATE + "\n" + DUPLICATE), r"contour.points_mm\[1\] and \[2\]"),
        # the same point again within a micrometre is the same zero-length segment
        (_replace(DUPLICATE, DUPLICATE + "\n    [-349.2, 545.0, 102.1000001],"), r"contour.points_mm\[1\] and \[2\]"),
        (_replace(DUPLICATE, DUPLICATE + "\n" + DUPLICATE + "\n" + DUPLICATE), r"contour.points_mm\[1\] and \[2\]"),
    ],
)
def test_duplicate_contour_points_are_refused(tmp_path, text, which):
    """Consecutive equal points make a zero-length spline segment: refused, naming file, key and points."""
    path = _write(tmp_path, text)
    with pytest.raises(ProtocolError, match=which) as info:
        load_protocol(path)
    msg = str(info.value)
    assert str(path) in msg and "[-349.2, 545.0, 102.1]" in msg and "zero-length" in msg


def test_repeated_but_not_consecutive_points_are_a_valid_contour(tmp_path):
    """A contour may pass the same place twice (a loop); only a zero-length segment is wrong."""
    text = _replace("    [-334.3, 500.8, 102.7],", "    [-334.3, 500.8, 102.7],\n    [-349.2, 545.0, 102.1],")
    c = load_protocol(_write(tmp_path, text)).contour
    assert len(c.points_mm) == len(load_protocol().contour.points_mm) + 1
    assert np.isfinite(c.length_mm())


@pytest.mark.parametrize("command", [["protocol", "check"], ["demo", "--participants", "1", "--no-report"]])
def test_cli_duplicate_contour_points_are_a_domain_error(tmp_path, capsys, command):
    from study.cli import main

    path = _write(tmp_path, _replace(DUPLICATE, DUPLICATE + "\n" + DUPLICATE))
    extra = [str(path)] if command[0] == "protocol" else ["--protocol", str(path), "--out", str(tmp_path / "o")]
    assert main([*command, *extra]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "contour.points_mm[1] and [2]" in err
    assert not (tmp_path / "o" / "participants").exists()


# ------------------------------------------------------------------------------ the shared-control condition
def test_shipped_protocol_has_the_condition_disabled():
    p = load_protocol()
    assert p.shared_control is None
    assert "[shared_control]" in GOOD and "\nenabled = false\n" in GOOD


def test_enabled_condition_is_parsed(tmp_path):
    text = _replace("\nenabled = false\n", "\nenabled = true\n").replace("repetitions = 3 ", "repetitions = 2 ", 1)
    cond = load_protocol(_write(tmp_path, text)).shared_control
    assert cond == SharedControlCondition(
        id="M3",
        name="shared_control",
        learned_from="M2",
        repetitions=2,
        via_point_sd_mm=1.0,
        tlx=True,
        correction_threshold_mm=1.5,
    )
    assert cond.as_modality().id == "M3" and cond.as_modality().repetitions == 2


def test_condition_absent_is_none_and_can_be_enabled(tmp_path):
    start = GOOD.index("[shared_control]")
    end = GOOD.index("[contour]")
    p = load_protocol(_write(tmp_path, GOOD[:start] + GOOD[end:]))
    assert p.shared_control is None
    on = with_shared_control(p, repetitions=1)
    assert on.shared_control == SharedControlCondition(repetitions=1)
    assert p.shared_control is None  # a copy: the original is unchanged
    # from the shipped file: its (disabled) table's settings
    shipped = with_shared_control(load_protocol())
    assert shipped.shared_control is not None and shipped.shared_control.correction_threshold_mm == 1.5
    with pytest.raises(ProtocolError, match="no setting 'speed'"):
        with_shared_control(p, speed=2)
    with pytest.raises(ProtocolError, match="must differ from the modality ids"):
        with_shared_control(p, id="M1")


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('learned_from = "M2"', 'learned_from = "M7"', r"key 'shared_control.learned_from': expected one of M1, M2"),
        ('id = "M3"', 'id = "M1"', r"key 'shared_control.id': expected a condition id distinct from the modality"),
        ("repetitions = 3 ", "repetitions = 0 ", r"key 'shared_control.repetitions': expected an integer >= 1"),
        ("via_point_sd_mm = 1.0", "via_point_sd_mm = 0.0", r"key 'shared_control.via_point_sd_mm': expected a posi"),
        ("correction_threshold_mm = 1.5", "correction_threshold_mm = -1", "shared_control.correction_threshold_mm"),
        ("\nenabled = false\n", '\nenabled = "no"\n', r"key 'shared_control.enabled': expected true or false"),
        ("tlx = true", "tlx = 1", r"key 'shared_control.tlx': expected true or false"),
        (
            "\nenabled = false\n",
            "\nenabled = false\nspeed = 2\n",
            r"key 'shared_control.speed': expected one of the keys",
        ),
        ("\nenabled = false\n", "\n", r"key 'shared_control.enabled' is missing"),
    ],
)
def test_malformed_condition_names_the_key(tmp_path, old, new, message):
    with pytest.raises(ProtocolError, match=message):
        load_protocol(_write(tmp_path, _replace(old, new)))
