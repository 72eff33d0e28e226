"""The exports of a study with the shared-control condition M3 (adapted runs and their NASA-TLX).

The fixture tree of tests/analysis/conftest.py with ``add_shared_condition`` (every value known by
construction).  BIDS: the M3 NASA-TLX is a phenotype file like a modality's and the adapted runs are
listed as left out, with the official validator still reporting no error; MCAP: every adapted run is a
file whose samples and joints are the TSV's rows, read back with mcap's own reader.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from mcap.reader import make_reader

from analysis.dataset import load_study
from study.export.bids import export_bids
from study.export.foxglove import export_study_mcap

VALIDATOR = shutil.which("bids-validator-deno", path=str(Path(sys.executable).parent)) or shutil.which(
    "bids-validator-deno"
)


def _tree_module():
    spec = importlib.util.spec_from_file_location(
        "analysis_tree_shared_exports", Path(__file__).resolve().parent.parent / "analysis" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


known = _tree_module()


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("shared_exports")
    root = known.write_tree(base / "participants", n_participants=3, n_demos=2)
    known.add_shared_condition(root, n_participants=3, runs=2)
    return root


def test_bids_keeps_the_m3_tlx_and_lists_the_adapted_runs_as_left_out(root, tmp_path):
    summary = export_bids(root, tmp_path / "bids")
    data = load_study(root)
    assert len(data.adapted_runs) == 6 and len(data.condition_tlx) == 3
    table = pd.read_csv(tmp_path / "bids" / "phenotype" / "nasatlx_M3.tsv", sep="\t")
    assert sorted(table["participant_id"]) == ["sub-01", "sub-02", "sub-03"]
    for _, row in table.iterrows():
        rec = data.condition_tlx[(row["participant_id"], "M3")]
        assert row["raw"] == pytest.approx(rec.raw, abs=1e-9)
        assert row["weighted"] == pytest.approx(rec.weighted, abs=1e-9)
    left = {item.what: item.reason for item in summary.left_out}
    for rec in data.adapted_runs:
        assert "shared-control (M3) run" in left[data.rel(rec.path)]
    assert not list((tmp_path / "bids").rglob("*M3*motion.tsv"))  # no adapted run passed off as a recording
    if VALIDATOR is None:
        pytest.skip("bids-validator-deno is not installed (test extra)")
    out = subprocess.run(
        [VALIDATOR, str(tmp_path / "bids"), "--format", "json"],
        capture_output=True,
        text=True,
        timeout=280,
        env={**os.environ, "NO_COLOR": "1"},
    )
    errors = [i for i in json.loads(out.stdout)["issues"]["issues"] if i["severity"] == "error"]
    assert errors == []


def test_mcap_writes_every_adapted_run_with_its_rows(root, tmp_path):
    result = export_study_mcap(root, tmp_path / "mcap")
    names = {p.name for p in result.paths}
    for pid in ("sub-01", "sub-02", "sub-03"):
        for k in (1, 2):
            name = f"{pid}_M3_run-{k}.mcap"
            assert name in names
            rows = pd.read_csv(root / pid / "M3" / f"run-{k}.tsv", sep="\t")
            counts: dict[str, int] = {}
            with open(tmp_path / "mcap" / name, "rb") as f:
                reader = make_reader(f)
                (meta,) = list(reader.iter_metadata())
                for _schema, channel, _message in reader.iter_messages():
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert meta.metadata["recording"] == f"{pid}/M3/run-{k}.tsv"
            assert counts["/samples"] == len(rows) and counts["/joint_states"] == len(rows)
