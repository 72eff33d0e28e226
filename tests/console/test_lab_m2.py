"""The lab's M2 recorder on the real Polaris driver, against the CAPI simulator over TCP: a recording
the operator stops, and a tracker that dies mid-demonstration.  Plus the lab calibration check.

References: the simulator's ground truth (the scripted participant traces the protocol's contour),
the sidecar and row counts on disk.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from study.calibration.store import save_calibration_section
from study.data import Participant, read_demo, read_json, sidecar_path
from study.devices.polaris import PolarisConfig
from study.errors import DeviceError, StudyError
from study.session import CalibrationRequest, DemoRequest
from study.session.lab import TrackerLiveDemos, check_calibration_file
from study.sim.capi import ScenarioConfig, start_simulator
from study.sim.capi.scenario import rig_for_model
from study.sim.sources import rig_calibration


def _request(tmp_path, proto, k, stop):
    person = Participant("sub-01", 30, "f", "right", True, ("M2", "M1"), True)
    path = tmp_path / "sub-01" / "M2" / f"demo-{k}.tsv"
    return DemoRequest(
        tmp_path,
        person,
        proto,
        proto.modality("M2"),
        1,
        k,
        path,
        stop,
        tmp_path / "sub-01" / "calibration.json",
        {"participant_id": "sub-01", "modality": "M2", "repetition": 1, "synthetic": True},
    )


def _once_recording(rec, seconds, action):
    """Run ``action`` ``seconds`` after the recorder's capture process has connected the tracker."""

    rec.started.clear()

    def run():
        rec.started.wait(30.0)
        time.sleep(seconds)
        action()

    threading.Thread(target=run, daemon=True).start()


@pytest.mark.timeout(60)
def test_m2_over_capi_stops_on_request_and_flags_a_dead_tracker(tmp_path, short_protocol):
    proto = short_protocol
    with start_simulator(ScenarioConfig(model="vega", rest_s=0.0), port=0) as sim:
        config = dataclasses.replace(
            PolarisConfig.from_protocol(proto, host="127.0.0.1", port=sim.port, rate_hz=sim.scenario.frame_rate_hz),
            model="polaris_vega",
        )
        truth = rig_calibration(rig_for_model("vega"))
        rec = TrackerLiveDemos(config, calibration=truth)
        stop = threading.Event()
        _once_recording(rec, 1.5, stop.set)
        out = rec(_request(tmp_path, proto, 1, stop))
        table = read_demo(tmp_path / "sub-01" / "M2" / "demo-1.tsv", strict=True)
        assert table.clean_stop and out["clean_stop"]
        assert "CAPI over TCP 127.0.0.1" in table.meta["source_device"]
        assert 45 <= len(table.data) <= 140  # about 1.5 s at 60 Hz
        frames = table.column("frame")
        assert np.all(np.diff(frames) >= 1)
        contour = proto.contour.sample(2000)
        pts = table.points_mm[table.valid]
        d = np.min(np.linalg.norm(pts[:, None, :] - contour[None, :, :], axis=2), axis=1)
        assert len(pts) > 30 and np.median(d) < 3.0  # eq. (1) with the simulator's ground truth lands on the contour
        assert np.isfinite(table.column("feasible")).sum() > 0.8 * len(table.data)

        # the tracker dies mid-demonstration: the recording keeps its rows, flagged, and the error is raised
        stop2 = threading.Event()
        _once_recording(rec, 1.0, sim.kill)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="tracker stopped"):
            rec(_request(tmp_path, proto, 2, stop2))
        assert time.monotonic() - t0 < 10.0
    side = read_json(sidecar_path(tmp_path / "sub-01" / "M2" / "demo-2.tsv"))
    assert side["clean_stop"] is False and side["stop_reason"].startswith("device lost")
    assert side["n_rows"] == len(read_demo(tmp_path / "sub-01" / "M2" / "demo-2.tsv").data) > 20


def test_lab_calibration_check_against_the_thresholds(tmp_path, short_protocol):
    proto = short_protocol
    person = Participant("sub-01", None, "n/a", "n/a", True, ("M1", "M2"), False)
    path = tmp_path / "sub-01" / "calibration.json"
    req = CalibrationRequest(tmp_path, person, proto, path)
    with pytest.raises(StudyError, match="study calibrate pivot"):
        check_calibration_file(req)
    save_calibration_section(path, "pivot", {"tip_in_stylus_mm": [0.0, 0.0, -150.0], "rms_mm": 0.3})
    out = check_calibration_file(req)
    assert (
        not out["accepted"]
        and out["sections"]["pivot"]["accepted"]
        and "missing" in out["sections"]["hand_eye"]["reason"]
    )
    eye = np.eye(4).tolist()
    save_calibration_section(path, "hand_eye", {"tracker2base": eye, "ref2tcp": eye, "validation": {"median_mm": 2.6}})
    save_calibration_section(path, "headset", {"tracker2headset": eye, "fre_mm": 1.0})
    out = check_calibration_file(req)
    assert not out["sections"]["hand_eye"]["accepted"]  # 2.6 mm > the protocol's 2.5 mm
    assert out["sections"]["headset"]["accepted"] and not out["accepted"]


@pytest.mark.timeout(60)
def test_m1_over_fri_stops_on_request(tmp_path, short_protocol):
    from study.session.lab import FriDemos
    from study.sim.krc.process import KrcProcess, free_udp_port
    from study.sim.participant import ParticipantTraits

    proto = short_protocol
    port = free_udp_port()
    person = Participant("sub-01", 30, "f", "right", True, ("M1", "M2"), True)
    path = tmp_path / "sub-01" / "M1" / "demo-1.tsv"
    stop = threading.Event()
    req = DemoRequest(
        tmp_path,
        person,
        proto,
        proto.modality("M1"),
        1,
        1,
        path,
        stop,
        tmp_path / "sub-01" / "calibration.json",
        {"participant_id": "sub-01", "modality": "M1", "repetition": 1, "synthetic": True},
    )
    traits = ParticipantTraits.sample(np.random.default_rng(2))

    def stop_once_recording():  # the recorder starts in a process of its own: time from its first row
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (path.exists() and len(path.read_text().splitlines()) > 1):
            time.sleep(0.02)
        time.sleep(1.5)
        stop.set()

    with KrcProcess(port, cycle_ms=2.0, traits=traits, seed=2, max_seconds=30.0):
        threading.Thread(target=stop_once_recording, daemon=True).start()
        FriDemos(port)(req)
    table = read_demo(path, strict=True)
    assert table.clean_stop and table.meta["stop_reason"] == "stopped by the operator"
    assert "FRI" in table.meta["source_device"] and table.meta["capture"].startswith("own process")
    assert 200 <= len(table.data) <= 1000  # about 1.5 s at a 2 ms cycle, from the first CMD cycle
    q = np.column_stack([table.column(f"q{i}_rad") for i in range(1, 8)])
    assert np.all(np.isfinite(q))


def test_m1_recorder_process_without_a_krc_raises_what_went_wrong(tmp_path, short_protocol):
    from study.recording.robot import record_robot_demo_in_child
    from study.sim.krc.process import free_udp_port

    path = tmp_path / "demo-1.tsv"
    t0 = time.monotonic()
    with pytest.raises(
        DeviceError, match="FRI recorder process failed: FriTimeoutError: no FRI measurement packet .* the KRC"
    ):
        record_robot_demo_in_child(
            path, port=free_udp_port(), seconds=5.0, protocol=short_protocol, connect_timeout_s=1.0
        )
    assert time.monotonic() - t0 < 20.0
