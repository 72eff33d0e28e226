"""``study export mcap``: every file read back with mcap's own reader and decoded with the Foxglove
protobuf classes; channels, schema names, message counts and values checked against the TSVs (read
with pandas) and against values known by construction (``tests/analysis/conftest.py``)."""

from __future__ import annotations

import importlib.util
import json
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from study.cli import main
from study.data import Participant, write_demo, write_json_atomic, write_participants
from study.errors import StudyError
from study.export.foxglove import TOPICS, export_mcap, export_study_mcap
from study.robot.kinematics import LWR4
from study.robot.runfile import update_run_sidecar

DECODERS = {
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.JointStates": JointStates,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
}
TOOL_LENGTH_MM = 300.0
TIP_IN_STYLUS_MM = np.array([-2.1, 1.4, -158.6])  # what write_tree's pivot section says
START_UTC = "2026-03-04T10:11:12.250000+00:00"


def _tree_module():
    spec = importlib.util.spec_from_file_location(
        "analysis_tree", Path(__file__).resolve().parents[1] / "analysis" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rich_m1(root: Path) -> None:
    """sub-01 M1 demo-3: joints, flange orientation and the tip by forward kinematics, a start time."""
    n = 40
    t = np.arange(n) * 0.005
    q = np.array([-0.94, 0.61, -0.03, -1.39, -0.10, 1.00, 0.0]) + np.outer(np.linspace(0, 0.2, n), np.ones(7))
    arm = LWR4(TOOL_LENGTH_MM / 1000)
    tip = np.array([arm.tool_tip(qi) for qi in q]) * 1000
    quat = Rotation.from_matrix([arm.flange_pose(qi)[:3, :3] for qi in q]).as_quat(scalar_first=True)
    cols = ["t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "valid", *(f"q{j}_rad" for j in range(1, 8))]
    cols += ["host_time_s"]
    rows = np.column_stack([t, tip, quat, np.ones(n), q, 1000.0 + t])
    meta = {"modality": "M1", "rate_hz": 200.0, "frame": "base", "synthetic": True, "tool_length_mm": TOOL_LENGTH_MM}
    meta["source_device"] = "kuka_lwr4plus (FRI 1.x)"
    write_demo(root / "sub-01" / "M1" / "demo-3.tsv", cols, rows, meta)
    _set_start(root / "sub-01" / "M1" / "demo-3.json")


def _rich_m2(root: Path) -> None:
    """sub-01 M2 demo-3: probe marker orientation, an occluded sample, feasibility 1 1 0 0 1 1."""
    n = 6
    t = np.arange(n) * 0.05
    tip = np.column_stack([np.linspace(-360, -350, n), np.full(n, 500.0), np.full(n, 102.0)])
    quat = Rotation.from_euler("xyz", np.column_stack([np.linspace(0, 0.5, n), np.zeros(n), np.zeros(n)])).as_quat(
        scalar_first=True
    )
    valid = np.array([1, 1, 1, 0, 1, 1], dtype=float)
    tip[valid == 0] = np.nan
    quat[valid == 0] = np.nan
    feasible = np.array([1, 1, 0, 0, 1, 1], dtype=float)
    cols = ["t_s", "x_mm", "y_mm", "z_mm", "valid", "qw", "qx", "qy", "qz", "feasible", "host_time_s", "quality"]
    rows = np.column_stack([t, tip, valid, quat, feasible, 2000.0 + t, np.full(n, 0.15)])
    meta = {"modality": "M2", "rate_hz": 20.0, "frame": "base", "synthetic": True}
    meta["source_device"] = "polaris_vicra (CAPI over TCP 127.0.0.1:8765)"
    meta["feasibility"] = {"n_feasible": 4, "n_evaluated": 6, "fraction_feasible": 4 / 6}
    write_demo(root / "sub-01" / "M2" / "demo-3.tsv", cols, rows, meta)
    _set_start(root / "sub-01" / "M2" / "demo-3.json")


def _set_start(sidecar: Path) -> None:
    meta = json.loads(sidecar.read_text(encoding="utf-8"))
    meta["start_time_utc"] = START_UTC  # a known instant instead of the writer's clock
    write_json_atomic(sidecar, meta)


@pytest.fixture(scope="module")
def study_root(tmp_path_factory) -> Path:
    tree = _tree_module()
    root = tree.write_tree(tmp_path_factory.mktemp("study") / "participants", n_participants=3, n_demos=2)
    parts = [
        Participant(f"sub-0{i}", 25, "m", "right", consent=i != 3, modality_order=("M1", "M2"), synthetic=True)
        for i in (1, 2, 3)
    ]
    write_participants(root, parts)  # sub-03 has not consented
    _rich_m1(root)
    _rich_m2(root)
    # a cut recording: sidecar says clean_stop false
    cut = root / "sub-02" / "M1" / "demo-3.tsv"
    cut.write_bytes((root / "sub-02" / "M1" / "demo-1.tsv").read_bytes())
    meta = json.loads((root / "sub-02" / "M1" / "demo-1.json").read_text(encoding="utf-8"))
    write_json_atomic(cut.with_suffix(".json"), {**meta, "clean_stop": False, "stop_reason": "device lost"})
    update_run_sidecar(root / "sub-01" / "reproduction" / "run-1.tsv", completed=False, stopped_reason="RCM error")
    return root


@pytest.fixture(scope="module")
def exported(study_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap")
    return study_root, out, export_study_mcap(study_root, out)


def read_mcap(path: Path) -> dict[str, dict]:
    """topic -> {schema, encoding, messages: [(log_time, decoded)]}, with mcap's reader."""
    topics: dict[str, dict] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = topics.setdefault(
                channel.topic, {"schema": schema.name, "encoding": channel.message_encoding, "messages": []}
            )
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                decoded = DECODERS[schema.name].FromString(message.data)
            entry["messages"].append((message.log_time, decoded))
        summary = reader.get_summary()
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    for topic, entry in topics.items():
        assert counts[topic] == len(entry["messages"])  # the file's statistics agree with what was read
    return topics


def tsv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, sep="\t", na_values=["nan"])


def test_one_file_per_usable_recording_of_consenting_participants(exported):
    root, out, result = exported
    names = sorted(p.name for p in result.paths)
    expected = sorted(
        [f"sub-01_M1_demo-{k}.mcap" for k in (1, 2, 3)]
        + [f"sub-01_M2_demo-{k}.mcap" for k in (1, 2, 3)]
        + [f"sub-02_{m}_demo-{k}.mcap" for m in ("M1", "M2") for k in (1, 2)]
        + ["sub-01_run-1.mcap"]
    )
    assert names == expected
    assert sorted(p.name for p in out.iterdir()) == expected  # no temporary files left
    with open(out / "sub-01_M2_demo-3.mcap", "rb") as f:
        (meta,) = list(make_reader(f).iter_metadata())
    assert meta.name == "study"
    assert meta.metadata["participant_id"] == "sub-01" and meta.metadata["recording"] == "sub-01/M2/demo-3.tsv"
    assert meta.metadata["modality"] == "M2" and meta.metadata["synthetic"] == "yes"
    reasons = {s.what: s.reason for s in result.skipped}
    assert "cut" in reasons["sub-02/M1/demo-3.tsv"]
    assert "consent" in reasons["sub-03"]


def test_every_channel_has_its_schema_and_one_message_per_row(exported):
    root, out, result = exported
    for path in result.paths:
        topics = read_mcap(path)
        pid, rest = path.stem.split("_", 1)
        src = (
            root / pid / "reproduction" / "run-1.tsv" if rest == "run-1" else root / pid / Path(rest.replace("_", "/"))
        )
        src = src.with_suffix(".tsv")
        df = tsv(src)
        for topic, entry in topics.items():
            assert entry["schema"] == TOPICS[topic], (path.name, topic)
            assert entry["encoding"] == ("json" if topic == "/samples" else "protobuf")
        assert len(topics["/samples"]["messages"]) == len(df)
        valid = df[["x_mm", "y_mm", "z_mm"]].notna().all(axis=1)
        if "valid" in df:
            valid &= df["valid"] == 1
        assert len(topics["/tip"]["messages"]) == int(valid.sum())
        joints = [f"q{j}_rad" for j in range(1, 8)]
        if all(c in df for c in joints):
            assert len(topics["/joint_states"]["messages"]) == len(df)
        else:
            assert "/joint_states" not in topics
        scenes = topics["/scene"]["messages"] if "/scene" in topics else []
        assert len(scenes) == (1 if (src.parent / "gmr.tsv").exists() or rest == "run-1" else 0)
        assert topics["/log"]["messages"]


def test_tip_poses_and_samples_equal_the_tsv(exported):
    root, out, result = exported
    for name, src in [
        ("sub-02_M1_demo-1.mcap", root / "sub-02" / "M1" / "demo-1.tsv"),
        ("sub-01_M2_demo-3.mcap", root / "sub-01" / "M2" / "demo-3.tsv"),
        ("sub-01_run-1.mcap", root / "sub-01" / "reproduction" / "run-1.tsv"),
    ]:
        topics = read_mcap(out / name)
        df = tsv(src)
        ok = df[["x_mm", "y_mm", "z_mm"]].notna().all(axis=1).to_numpy()
        got = np.array(
            [[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in topics["/tip"]["messages"]]
        )
        np.testing.assert_allclose(got * 1000, df[["x_mm", "y_mm", "z_mm"]].to_numpy()[ok], atol=1e-9)
        assert {m.frame_id for _, m in topics["/tip"]["messages"]} == {"base"}
        samples = [s for _, s in topics["/samples"]["messages"]]
        for col in df.columns:
            expected = df[col].to_numpy()
            values = np.array([np.nan if s[col] is None else s[col] for s in samples])
            np.testing.assert_array_equal(np.isnan(values), np.isnan(expected))
            np.testing.assert_allclose(values[~np.isnan(values)], expected[~np.isnan(expected)], rtol=0, atol=1e-12)


def test_log_time_is_t_s_from_the_start_time(exported):
    root, out, _ = exported
    start_ns = int(datetime.fromisoformat(START_UTC).timestamp() * 1e6) * 1000
    df = tsv(root / "sub-01" / "M1" / "demo-3.tsv")
    times = [t for t, _ in read_mcap(out / "sub-01_M1_demo-3.mcap")["/samples"]["messages"]]
    assert times == [start_ns + round(t * 1e9) for t in df["t_s"]]
    tips = read_mcap(out / "sub-01_M1_demo-3.mcap")["/tip"]["messages"]
    assert all(m.timestamp.seconds * 10**9 + m.timestamp.nanos == t for t, m in tips)
    # without start_time_utc in the sidecar: t_s from the epoch
    df = tsv(root / "sub-02" / "M2" / "demo-2.tsv")
    times = [t for t, _ in read_mcap(out / "sub-02_M2_demo-2.mcap")["/samples"]["messages"]]
    assert times == [round(t * 1e9) for t in df["t_s"]]


def _matrix(tf: FrameTransform) -> np.ndarray:
    T = np.eye(4)
    r = tf.rotation
    T[:3, :3] = Rotation.from_quat([r.w, r.x, r.y, r.z], scalar_first=True).as_matrix()
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def test_robot_frames_and_joint_states(exported):
    root, out, _ = exported
    topics = read_mcap(out / "sub-01_M1_demo-3.mcap")
    df = tsv(root / "sub-01" / "M1" / "demo-3.tsv")
    static = {m.child_frame_id: m for _, m in topics["/tf_static"]["messages"]}
    assert {(m.parent_frame_id, c) for c, m in static.items()} == {
        ("base", "tracker"),
        ("tcp", "ref"),
        ("tcp", "instrument_tip"),
    }
    np.testing.assert_allclose(_matrix(static["tracker"]), np.eye(4), atol=1e-12)  # write_tree: tracker2base = I
    tcp = [m for _, m in topics["/tf"]["messages"]]
    assert len(tcp) == len(df) and {(m.parent_frame_id, m.child_frame_id) for m in tcp} == {("base", "tcp")}
    # base <- tcp <- instrument_tip lands on the TSV's tip, in mm
    tip_in_tcp = _matrix(static["instrument_tip"])
    tips = np.array([(_matrix(m) @ tip_in_tcp)[:3, 3] for m in tcp]) * 1000
    # to 2 um: the TSV keeps the joints to 1e-6 rad, which moves the tip by up to ~1 um through the arm
    np.testing.assert_allclose(tips, df[["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=2e-3)
    js = [m for _, m in topics["/joint_states"]["messages"]]
    assert [j.name for j in js[0].joints] == [f"lwr_a{i}" for i in range(1, 8)]
    q = np.array([[j.position for j in m.joints] for m in js])
    np.testing.assert_allclose(q, df[[f"q{j}_rad" for j in range(1, 8)]].to_numpy(), atol=1e-12)
    # the tip's orientation is the TSV's quaternion
    pose = topics["/tip"]["messages"][5][1].pose.orientation
    np.testing.assert_allclose([pose.w, pose.x, pose.y, pose.z], df.loc[5, ["qw", "qx", "qy", "qz"]], atol=1e-6)


def test_probe_frame_and_feasibility_log(exported):
    root, out, _ = exported
    topics = read_mcap(out / "sub-01_M2_demo-3.mcap")
    df = tsv(root / "sub-01" / "M2" / "demo-3.tsv")
    static = {m.child_frame_id: m for _, m in topics["/tf_static"]["messages"]}
    assert static["tip"].parent_frame_id == "stylus"
    np.testing.assert_allclose(_matrix(static["tip"])[:3, 3] * 1000, TIP_IN_STYLUS_MM, atol=1e-9)
    stylus = [m for _, m in topics["/tf"]["messages"] if m.child_frame_id == "stylus"]
    assert len(stylus) == 5  # one occluded sample has no pose
    ok = df["valid"].to_numpy() == 1
    tips = np.array([(_matrix(m) @ _matrix(static["tip"]))[:3, 3] for m in stylus]) * 1000
    np.testing.assert_allclose(tips, df[["x_mm", "y_mm", "z_mm"]].to_numpy()[ok], atol=1e-9)
    logs = [m for _, m in topics["/log"]["messages"]]
    feas = [(m.level, m.message) for m in logs if m.name == "feasibility"]
    assert [lv for lv, _ in feas] == [Log.INFO, Log.WARNING, Log.INFO]
    assert "t = 0.100 s" in feas[1][1] and "NOT feasible" in feas[1][1]
    recording = next(m.message for m in logs if m.name == "recording")
    assert "feasible 4/6 samples (66.7 %)" in recording


def test_gmr_tube_rcm_and_verdict_of_the_run(exported):
    root, out, _ = exported
    tree = _tree_module()
    topics = read_mcap(out / "sub-01_run-1.mcap")
    ((_, scene),) = topics["/scene"]["messages"]
    entities = {e.id: e for e in scene.entities}
    assert set(entities) == {"gmr_mean", "gmr_tube_2sigma", "rcm"}
    gmr = tsv(root / "sub-01" / "M2" / "gmr.tsv")
    line = entities["gmr_mean"].lines[0]
    pts = np.array([[p.x, p.y, p.z] for p in line.points]) * 1000
    np.testing.assert_allclose(pts, gmr[["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=1e-9)
    # write_tree's covariance diag(0.25, 0.25, 0.09) mm^2: sigma 0.5, 0.5, 0.3 mm -> 2-sigma diameters 2, 2, 1.2 mm
    tube = entities["gmr_tube_2sigma"].spheres
    assert len(tube) == len(gmr)
    np.testing.assert_allclose(sorted([tube[0].size.x, tube[0].size.y, tube[0].size.z]), [1.2e-3, 2e-3, 2e-3])
    rcm = entities["rcm"].spheres[0].pose.position
    np.testing.assert_allclose(np.array([rcm.x, rcm.y, rcm.z]) * 1000, tree.RCM_MM, atol=1e-9)
    verdict = [m for _, m in topics["/log"]["messages"] if m.name == "verdict"]
    assert len(verdict) == 1 and verdict[0].level == Log.WARNING
    assert (
        "stopped early: RCM error" in verdict[0].message and f"e_rcm max {tree.E_RCM_MM:.4f} mm" in verdict[0].message
    )
    assert topics["/log"]["messages"][-1][0] == topics["/samples"]["messages"][-1][0]  # the verdict closes the run


def test_participant_refusals_and_the_command(study_root, tmp_path, capsys):
    with pytest.raises(StudyError, match="consent is 'no'"):
        export_mcap(study_root, tmp_path / "a", participant="sub-03")
    with pytest.raises(StudyError, match="inside the data root"):
        export_mcap(study_root, study_root / "mcap")
    assert main(["export", "mcap", str(study_root), "--out", str(tmp_path / "b"), "--participant", "sub-02"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 4 MCAP file(s)" in printed and "sub-02/M1/demo-3.tsv" in printed
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [
        f"sub-02_{m}_demo-{k}.mcap" for m in ("M1", "M2") for k in (1, 2)
    ]
