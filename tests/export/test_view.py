"""``study view --save``: the .rrd file read back with Rerun's own reader, checked against the TSVs.

The data roots are the analysis fixture trees (``tests/analysis/conftest.py`` ``write_tree``), whose
values are known by construction; every expected number below is read from the TSV with pandas or
follows from the fixture's construction, never from the viewer module.  The file is read with
``rerun.chunk.RrdReader`` (the chunks as Arrow record batches: no extra package); the dataframe
query (``ChunkStore.reader``, which needs ``datafusion``) is checked as well where it is installed.
"""

from __future__ import annotations

import importlib.util
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun.chunk as rc

from study.cli import main as study_main
from study.data import Participant, read_participants, write_participants
from study.errors import StudyError
from study.export.viewer import view
from study.protocol import default_protocol_path, load_protocol

RUN_ENTITIES = ("rcm", "path", "desired_path", "tip", "arm", "speed", "e_tra", "e_rcm")
DEMO_ENTITIES = ("path", "tip", "valid", "speed")
#: the LWR 4+ at q = 0 stands straight up: base, then A1..A7 at these heights (m; the URDF's joint
#: origins 0.11, 0.2005, 0.20, 0.20, 0.20, 0.19, 0.078 summed)
ZERO_POSE_HEIGHTS_M = (0.0, 0.11, 0.3105, 0.5105, 0.7105, 0.9105, 1.1005, 1.1785)


@pytest.fixture(scope="module")
def tree_mod():
    spec = importlib.util.spec_from_file_location(
        "analysis_tree", Path(__file__).resolve().parent.parent / "analysis" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Rrd:
    """Every chunk of the file's recording, gathered per entity path (rows sorted by ``t_s``)."""

    def __init__(self, path: Path) -> None:
        reader = rc.RrdReader(path)
        self.n_recordings = len(reader.recordings())
        self.n_blueprints = len(reader.blueprints())
        self.store = reader.stream().collect()
        self.static: dict[str, dict[str, list]] = defaultdict(dict)
        temporal: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        for chunk in self.store.stream().to_chunks():
            cols = chunk.to_record_batch().to_pydict()
            cols.pop("rerun.controls.RowId", None)
            if chunk.is_static:
                self.static[chunk.entity_path].update(cols)
            else:
                for name, values in cols.items():
                    temporal[chunk.entity_path][name].extend(values)
        self.temporal: dict[str, dict[str, list]] = {}
        for entity, cols in temporal.items():
            order = np.argsort([t.value for t in cols["t_s"]], kind="stable")
            self.temporal[entity] = {k: [v[i] for i in order] for k, v in cols.items()}

    @property
    def entities(self) -> set[str]:
        return set(self.static) | set(self.temporal)

    def rows(self, entity: str) -> int:
        return len(self.temporal[entity]["t_s"])

    def times_s(self, entity: str, timeline: str = "t_s") -> np.ndarray:
        return np.array([t.value for t in self.temporal[entity][timeline]]) / 1e9

    def scalars(self, entity: str) -> np.ndarray:
        return np.array([v[0] for v in self.temporal[entity]["Scalars:scalars"]])


def _speed_reference(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Speed over each segment whose two samples are valid, at the later sample's time (pandas)."""
    ok = (df["valid"] > 0.5) & df[["x_mm", "y_mm", "z_mm"]].notna().all(axis=1)
    both = (ok & ok.shift(1, fill_value=False)).to_numpy()
    step = np.sqrt((df[["x_mm", "y_mm", "z_mm"]].diff() ** 2).sum(axis=1, min_count=3)).to_numpy()
    dt = df["t_s"].diff().to_numpy()
    keep = both & (dt > 0)
    return df["t_s"].to_numpy()[keep], (step / dt)[keep]


def _occlude(path: Path, rows: slice) -> None:
    """Mark some samples of a demo invalid as the recorders do: valid 0, positions nan."""
    df = pd.read_csv(path, sep="\t")
    idx = df.index[rows]
    df.loc[idx, "valid"] = 0
    df.loc[idx, ["x_mm", "y_mm", "z_mm"]] = np.nan
    df.to_csv(path, sep="\t", index=False, na_rep="nan", float_format="%.6f")
    side = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    side["n_invalid"] = len(idx)
    path.with_suffix(".json").write_text(json.dumps(side), encoding="utf-8")


def _withdraw(root: Path, pid: str) -> None:
    parts = [
        Participant(**{**p.__dict__, "consent": False}) if p.participant_id == pid else p
        for p in read_participants(root)
    ]
    write_participants(root, parts)


def _cut(path: Path) -> None:
    side = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    side["clean_stop"] = False
    path.with_suffix(".json").write_text(json.dumps(side), encoding="utf-8")


@pytest.fixture(scope="module")
def study(tree_mod, tmp_path_factory):
    """4 participants; sub-01 M2 demo-2 occluded for 11 samples, sub-02 M1 demo-3 cut, sub-04 withdrew."""
    base = tmp_path_factory.mktemp("view")
    root = tree_mod.write_tree(base / "participants")
    _occlude(root / "sub-01" / "M2" / "demo-2.tsv", slice(40, 51))
    _cut(root / "sub-02" / "M1" / "demo-3.tsv")
    _withdraw(root, "sub-04")
    out = view(root, save=base / "out" / "study.rrd")
    return root, out, Rrd(out)


def test_the_file_is_one_recording_with_a_blueprint(study):
    root, out, rrd = study
    assert out == root.parent / "out" / "study.rrd" and out.is_file()
    assert sorted(p.name for p in out.parent.iterdir()) == ["study.rrd"]  # written aside, then renamed
    assert (rrd.n_recordings, rrd.n_blueprints) == (1, 1)


def test_entity_paths_are_the_usable_recordings_of_consenting_participants(study):
    root, _, rrd = study
    expected = {"/", "/__properties", "/notes", "/phantom/contour"}
    for i in (1, 2, 3):  # sub-04 withdrew consent
        pid = f"sub-{i:02d}"
        for mod in ("M1", "M2"):
            for k in (1, 2, 3):
                if (pid, mod, k) == ("sub-02", "M1", 3):  # cut: not a complete recording
                    continue
                expected |= {f"/{pid}/{mod}/demo-{k}/{e}" for e in DEMO_ENTITIES}
        expected |= {f"/{pid}/M2/gmr/mean", f"/{pid}/M2/gmr/tube"}  # the fixture learns M2 only
    expected |= {f"/sub-01/reproduction/run-1/{e}" for e in RUN_ENTITIES}
    assert rrd.entities == expected


def test_demo_rows_times_positions_and_validity_match_the_tsv(study):
    root, _, rrd = study
    for pid, mod, k in (("sub-01", "M1", 1), ("sub-01", "M2", 2), ("sub-03", "M2", 3)):
        df = pd.read_csv(root / pid / mod / f"demo-{k}.tsv", sep="\t")
        base = f"/{pid}/{mod}/demo-{k}"
        for entity in ("tip", "valid"):  # one row per TSV row, on both timelines
            assert rrd.rows(f"{base}/{entity}") == len(df)
            np.testing.assert_allclose(rrd.times_s(f"{base}/{entity}"), df["t_s"], atol=1e-9)
            np.testing.assert_allclose(rrd.times_s(f"{base}/{entity}", f"{pid}/{mod}/demo-{k}"), df["t_s"], atol=1e-9)
        ok = (df["valid"] > 0.5).to_numpy()
        np.testing.assert_array_equal(rrd.scalars(f"{base}/valid"), ok.astype(float))
        tips = rrd.temporal[f"{base}/tip"]["Points3D:positions"]
        assert [len(p) for p in tips] == [1 if v else 0 for v in ok]  # no point on an invalid sample
        got = np.array([p[0] for p in tips if p])
        np.testing.assert_allclose(got, df.loc[ok, ["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=1e-4)  # float32
        t_ref, v_ref = _speed_reference(df)
        assert rrd.rows(f"{base}/speed") == len(t_ref)
        np.testing.assert_allclose(rrd.times_s(f"{base}/speed"), t_ref, atol=1e-9)
        np.testing.assert_allclose(rrd.scalars(f"{base}/speed"), v_ref, rtol=1e-9)
    assert rrd.scalars("/sub-01/M2/demo-2/valid").sum() == len(df_rows(root, "sub-01", "M2", 2)) - 11


def df_rows(root: Path, pid: str, mod: str, k: int) -> pd.DataFrame:
    return pd.read_csv(root / pid / mod / f"demo-{k}.tsv", sep="\t")


def test_the_path_breaks_at_invalid_samples(study, tree_mod):
    root, _, rrd = study
    strips = rrd.static["/sub-01/M2/demo-2/path"]["LineStrips3D:strips"][0]
    n = len(df_rows(root, "sub-01", "M2", 2))
    assert [len(s) for s in strips] == [40, n - 51]  # rows 40..50 occluded
    whole = rrd.static["/sub-01/M1/demo-1/path"]["LineStrips3D:strips"][0]
    expected = tree_mod.demo_rows(1, "M1", 1)[:, 1:4]
    assert len(whole) == 1
    np.testing.assert_allclose(np.array(whole[0]), expected, atol=1e-4)


def test_gmr_mean_and_two_sigma_tube(study):
    root, _, rrd = study
    g = pd.read_csv(root / "sub-02" / "M2" / "gmr.tsv", sep="\t")
    mean = rrd.static["/sub-02/M2/gmr/mean"]["LineStrips3D:strips"][0]
    np.testing.assert_allclose(np.array(mean[0]), g[["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=1e-4)
    tube = rrd.static["/sub-02/M2/gmr/tube"]
    centers, half = np.array(tube["Ellipsoids3D:centers"][0]), np.array(tube["Ellipsoids3D:half_sizes"][0])
    assert len(centers) == len(half) == len(g)  # one ellipsoid per time step
    np.testing.assert_allclose(centers, g[["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=1e-4)
    # diagonal covariance (0.25, 0.25, 0.09) mm^2: 2 sigma = 1.0, 1.0, 0.6 mm along the axes
    np.testing.assert_allclose(np.sort(half, axis=1), np.tile([0.6, 1.0, 1.0], (len(g), 1)), atol=1e-6)


def test_run_arm_rcm_and_error_series(study, tree_mod):
    root, _, rrd = study
    df = pd.read_csv(root / "sub-01" / "reproduction" / "run-1.tsv", sep="\t")
    base = "/sub-01/reproduction/run-1"
    for entity in ("tip", "arm", "e_tra", "e_rcm"):
        assert rrd.rows(f"{base}/{entity}") == len(df), entity
        np.testing.assert_allclose(rrd.times_s(f"{base}/{entity}", "sub-01/reproduction/run-1"), df["t_s"], atol=1e-9)
    np.testing.assert_allclose(rrd.scalars(f"{base}/e_tra"), df["e_tra_mm"], atol=1e-9)
    np.testing.assert_allclose(rrd.scalars(f"{base}/e_rcm"), df["e_rcm_mm"], atol=1e-9)
    assert set(np.round(rrd.scalars(f"{base}/e_rcm"), 6)) == {tree_mod.E_RCM_MM}
    tips = np.array([p[0] for p in rrd.temporal[f"{base}/tip"]["Points3D:positions"]])
    np.testing.assert_allclose(tips, df[["x_mm", "y_mm", "z_mm"]].to_numpy(), atol=1e-4)
    np.testing.assert_allclose(rrd.static[f"{base}/rcm"]["Points3D:positions"][0][0], tree_mod.RCM_MM, atol=1e-4)
    # the fixture's joints are all zero: the arm stands straight up, the instrument continues it by
    # the protocol's shaft length (the fixture's run sidecar has no tool_length_mm)
    shaft_mm = load_protocol().tool.shaft_length_mm
    links_ref = np.column_stack([np.zeros((8, 2)), np.array(ZERO_POSE_HEIGHTS_M) * 1000.0])
    for row in (rrd.temporal[f"{base}/arm"]["LineStrips3D:strips"][i] for i in (0, len(df) - 1)):
        links, shaft = (np.array(s) for s in row)
        np.testing.assert_allclose(links, links_ref, atol=1e-3)
        np.testing.assert_allclose(shaft, [links_ref[-1], links_ref[-1] + [0, 0, shaft_mm]], atol=1e-3)
    speed = rrd.scalars(f"{base}/speed")  # X_d runs 30 mm in 10 s at constant speed
    assert len(speed) == len(df) - 1 and np.allclose(speed, 3.0, rtol=1e-4)


def test_the_contour_and_the_notes(study):
    root, _, rrd = study
    contour = np.array(rrd.static["/phantom/contour"]["LineStrips3D:strips"][0][0])
    points = load_protocol(default_protocol_path()).contour.points_mm
    assert len(contour) == 500
    np.testing.assert_allclose(contour[[0, -1]], points[[0, -1]], atol=1e-4)  # from the start dot to the end dot
    notes = rrd.static["/notes"]["TextDocument:text"][0][0]
    assert "no session log names a protocol" in notes and "shipped default protocol" in notes
    assert "* sub-04: participants.tsv says consent is 'no'" in notes
    assert "sub-02/M1/demo-3.tsv:" in notes  # the cut recording, with its reason
    assert "sub-01/reproduction/run-1.tsv: no tool_length_mm" in notes


def test_one_participant(tree_mod, tmp_path):
    root = tree_mod.write_tree(tmp_path / "participants", n_participants=2, n_demos=2)
    rrd = Rrd(view(root, participant="sub-02", save=tmp_path / "one"))  # .rrd is added
    assert (tmp_path / "one.rrd").is_file()
    subjects = {e.split("/")[1] for e in rrd.entities if e.startswith("/sub-")}
    assert subjects == {"sub-02"}
    assert sum(1 for e in rrd.entities if e.endswith("/tip")) == 4  # 2 modalities x 2 demos, no run


def test_refusals_write_nothing(tree_mod, tmp_path):
    root = tree_mod.write_tree(tmp_path / "participants", n_participants=2, n_demos=1, runs=False)
    _withdraw(root, "sub-02")
    out = tmp_path / "x.rrd"
    with pytest.raises(StudyError, match=r"sub-07: not a consenting participant.*participants: sub-01"):
        view(root, participant="sub-07", save=out)
    with pytest.raises(StudyError, match=r"sub-02: not a consenting participant.*consent is 'no'"):
        view(root, participant="sub-02", save=out)
    with pytest.raises(StudyError, match="inside the data root"):
        view(root, save=root / "sub-01" / "x.rrd")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StudyError, match="is this a study data root"):
        view(tmp_path / "empty", save=out)
    assert not out.exists() and not (root / "sub-01" / "x.rrd").exists()


def test_the_protocol_named_by_the_session_log(tree_mod, tmp_path):
    root = tree_mod.write_tree(tmp_path / "participants", n_participants=1, n_demos=1, runs=False)
    text = default_protocol_path().read_text(encoding="utf-8")
    text = text.replace('"roms/', f'"{default_protocol_path().parent.as_posix()}/roms/')
    text = text.replace("[-334.3, 544.8, 103.0]", "[-300.0, 560.0, 110.0]")  # a different start dot
    (tmp_path / "lab.toml").write_text(text, encoding="utf-8")  # beside the data root
    started = {
        "format_version": 1,
        "seq": 1,
        "event": "session_started",
        "participant_id": "sub-01",
        "protocol": load_protocol(default_protocol_path()).name,
        "protocol_file": "lab.toml",
    }
    (root / "sub-01" / "session.jsonl").write_text(json.dumps(started) + "\n", encoding="utf-8")
    rrd = Rrd(view(root, save=tmp_path / "a.rrd"))
    contour = np.array(rrd.static["/phantom/contour"]["LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(contour[0], [-300.0, 560.0, 110.0], atol=1e-4)
    assert f"{tmp_path / 'lab.toml'} (named by sub-01/session.jsonl" in rrd.static["/notes"]["TextDocument:text"][0][0]
    (tmp_path / "lab.toml").unlink()  # named but gone: the shipped protocol, and the notes say so
    rrd = Rrd(view(root, save=tmp_path / "b.rrd"))
    notes = rrd.static["/notes"]["TextDocument:text"][0][0]
    assert "the shipped default protocol" in notes and "'lab.toml', which is not in the data root" in notes


def test_cli_view_save(tree_mod, tmp_path, capsys):
    root = tree_mod.write_tree(tmp_path / "participants", n_participants=1, n_demos=1)
    out = tmp_path / "cli.rrd"
    assert study_main(["view", str(root.parent), "--save", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert Rrd(out).rows("/sub-01/M1/demo-1/tip") == len(df_rows(root, "sub-01", "M1", 1))
    assert study_main(["view", str(root), "--participant", "sub-09", "--save", str(out)]) == 3
    assert "sub-09: not a consenting participant" in capsys.readouterr().err
    out.unlink()
    assert study_main(["view", str(root), "--protocol", str(tmp_path / "none.toml"), "--save", str(out)]) == 3
    assert "protocol file not found" in capsys.readouterr().err and not out.exists()
    assert study_main(["view", str(root), "--protocol", str(default_protocol_path()), "--save", str(out)]) == 0
    assert f"{default_protocol_path()} (given)" in Rrd(out).static["/notes"]["TextDocument:text"][0][0]


def test_dataframe_query(study):
    """Rerun's dataframe API (DataFusion) on the recording's own timeline; needs ``rerun-sdk[catalog]``."""
    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    root, _, rrd = study
    df = df_rows(root, "sub-01", "M2", 2)
    table = rrd.store.reader(index="sub-01/M2/demo-2", contents="/sub-01/M2/demo-2/**").to_pandas()
    assert len(table) == len(df)  # one row per sample on the recording's timeline
    np.testing.assert_allclose(table["sub-01/M2/demo-2"].dt.total_seconds(), df["t_s"], atol=1e-9)
    valid = np.array([v[0] for v in table["/sub-01/M2/demo-2/valid:Scalars:scalars"]])
    np.testing.assert_array_equal(valid, (df["valid"] > 0.5).astype(float))
    tips = table["/sub-01/M2/demo-2/tip:Points3D:positions"]
    assert [len(p) for p in tips] == [1 if v else 0 for v in valid]
    speed = table["/sub-01/M2/demo-2/speed:Scalars:scalars"]
    assert int(speed.notna().sum()) == len(_speed_reference(df)[0])  # none at the first sample and the gap


@pytest.mark.slow
def test_view_of_a_study_demo(tmp_path, capsys):
    """A short ``study demo`` (1 participant, 2 demos per modality, participant model): every complete
    recording is there with its rows, the arm's tip is the run's tool tip, the protocol is the demo's."""
    text = default_protocol_path().read_text(encoding="utf-8")
    text = text.replace('"roms/', f'"{default_protocol_path().parent.as_posix()}/roms/')
    assert text.count("repetitions = 6") == 2
    demo = tmp_path / "demo"
    demo.mkdir()
    proto = demo / "short.toml"  # beside the data root, where view looks for the file the log names
    proto.write_text(text.replace("repetitions = 6", "repetitions = 2"), encoding="utf-8")
    args = ["demo", "--participants", "1", "--seed", "3", "--out", str(demo), "--no-report"]
    assert study_main([*args, "--protocol", str(proto), "--demo-source", "model"]) == 0
    capsys.readouterr()
    root = demo / "participants"
    rrd = Rrd(view(demo, save=tmp_path / "demo.rrd"))
    demos = sorted(root.glob("sub-*/M*/demo-*.tsv"))
    runs = sorted(root.glob("sub-*/reproduction/run-*.tsv"))
    assert len(demos) == 4 and len(runs) >= 2
    for path in demos:
        df = pd.read_csv(path, sep="\t")
        entity = "/" + path.relative_to(root).with_suffix("").as_posix()
        assert rrd.rows(f"{entity}/tip") == rrd.rows(f"{entity}/valid") == len(df)
    for path in runs:
        df = pd.read_csv(path, sep="\t")
        entity = "/" + path.relative_to(root).with_suffix("").as_posix()
        assert rrd.rows(f"{entity}/arm") == rrd.rows(f"{entity}/e_rcm") == len(df)
        tips = np.array([row[1][-1] for row in rrd.temporal[f"{entity}/arm"]["LineStrips3D:strips"]])
        # forward kinematics of the stored 6-decimal joints lands on the stored tool tip
        assert np.max(np.linalg.norm(tips - df[["x_mm", "y_mm", "z_mm"]].to_numpy(), axis=1)) < 0.01
    notes = rrd.static["/notes"]["TextDocument:text"][0][0]
    assert f"{proto} (named by sub-01/session.jsonl" in notes
