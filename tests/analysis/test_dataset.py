"""Reading the data layout: NASA-TLX scoring from the answers and the data-root lookup."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.dataset import find_data_root, score_tlx
from study.errors import DataFormatError, StudyError

WORKED = {
    "ratings": {"MD": 70, "PD": 20, "TD": 50, "PE": 30, "EF": 60, "FR": 40},
    "weights": {"MD": 5, "PD": 0, "TD": 3, "PE": 2, "EF": 4, "FR": 1},
}


def test_tlx_scores_match_the_manual_worked_example():
    # NASA TLX manual: raw (70+20+50+30+60+40)/6 = 45.0, weighted (350+0+150+60+240+40)/15 = 56.0
    ratings, weights, raw, weighted, adjusted = score_tlx(WORKED, "tlx.json")
    assert raw == pytest.approx(45.0) and weighted == pytest.approx(56.0)
    assert adjusted["MD"] == pytest.approx(23.333, abs=1e-3)
    assert sum(adjusted.values()) == pytest.approx(weighted)
    _, w, raw_only, weighted_nan, adj = score_tlx({"ratings": WORKED["ratings"]}, "tlx.json")
    assert w is None and adj is None and raw_only == pytest.approx(45.0) and math.isnan(weighted_nan)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"ratings": {"MD": 70}}, "ratings lack PD, TD, PE, EF, FR"),
        ({"ratings": {**WORKED["ratings"], "PD": "high"}}, r"ratings.PD is 'high', not a number"),
        ({"ratings": {**WORKED["ratings"], "EF": 120}}, "EF=120.0 outside 0-100"),
        ({**WORKED, "weights": {**WORKED["weights"], "MD": 4}}, "weights sum to 14"),
        ({"ratings": {**WORKED["ratings"], "PD": 37}}, r"rating PD \(Physical Demand\): 37 is between two ticks"),
        ({"ratings": {**WORKED["ratings"], "PD": 22.5}}, "between two ticks"),
        # a negative count balanced by another: the sum is 15, the weights are not pairwise counts
        ({**WORKED, "weights": {**WORKED["weights"], "PD": -1, "TD": 4}}, r"weight PD .*whole number 0-5.*-1"),
        ({**WORKED, "weights": {**WORKED["weights"], "MD": 6, "PD": -1}}, r"weight MD .*whole number 0-5.*6"),
        ({**WORKED, "weights": {**WORKED["weights"], "MD": 4.5, "PD": 0.5}}, "whole number 0-5"),
        ([1, 2], "no 'ratings' object"),
    ],
)
def test_bad_tlx_answers_raise_clear_errors(data, match):
    with pytest.raises(DataFormatError, match=match):
        score_tlx(data, "sub-01/M1/tlx.json")


def test_find_data_root(tmp_path):
    (tmp_path / "out" / "participants" / "sub-01").mkdir(parents=True)
    assert find_data_root(tmp_path / "out") == tmp_path / "out" / "participants"
    assert find_data_root(tmp_path / "out" / "participants") == tmp_path / "out" / "participants"
    with pytest.raises(StudyError, match="is this a study data root"):
        find_data_root(tmp_path)


def test_analysis_scores_tlx_with_the_questionnaire_module():
    """One implementation of the TLX equations: the analysis scores with the questionnaire module."""
    from study.questionnaires import PAIRS, weights_from_comparisons
    from study.questionnaires import score_tlx as questionnaire_score

    rng = np.random.default_rng(5)
    for _ in range(50):
        ratings = {s: int(5 * rng.integers(0, 21)) for s in WORKED["ratings"]}
        weights = weights_from_comparisons({"left": a, "right": b, "chosen": (a, b)[rng.integers(2)]} for a, b in PAIRS)
        _, _, raw, weighted, adjusted = score_tlx({"ratings": ratings, "weights": weights}, "tlx.json")
        ref = questionnaire_score(ratings, weights)
        assert (raw, adjusted) == (ref.raw, ref.adjusted)
        assert weighted == pytest.approx(ref.weighted, rel=1e-15, abs=1e-12)  # summed over the adjusted scores


def test_runs_are_read_through_the_run_sidecar_without_guessing(make_tree):
    """The RCM point, source and target come from the keys write_run's callers write; a missing
    required key is reported with the file and the key, and nothing else is tried."""
    from analysis.dataset import load_study
    from study.data import read_json, write_json_atomic

    root = make_tree("runs", n_participants=2, n_demos=2, run_error_columns=False)
    side_path = root / "sub-01" / "reproduction" / "run-1.json"
    run = load_study(root).runs[0]
    assert (run.source, run.modality, run.target) == ("sub-01/M2/gmr.tsv", "M2", "simulation")
    assert run.rcm_mm == pytest.approx((-334.3, 523.5, 224.8)) and run.e_rcm.max_mm == pytest.approx(2.0, abs=1e-4)
    side = read_json(side_path)
    side["rcm_point_mm"] = side.pop("rcm_mm")  # a key no writer writes is not looked for
    write_json_atomic(side_path, side)
    data = load_study(root)
    run = data.runs[0]
    assert run.rcm_mm is None and run.e_rcm is None and run.source == "unknown"
    assert any("run-1" in n and "key 'rcm_mm' is missing" in n for n in data.notes), data.notes


def test_runs_carry_the_controller_form_and_execution_model(make_tree, tmp_path):
    """A run written by the real writer gives its form and the simulated arm's description; an
    older sidecar without them gives "", a malformed value "" with a note, and the run stays."""
    from analysis.dataset import load_study
    from study.data import read_json, write_json_atomic
    from study.protocol import load_protocol
    from study.robot import ControllerSettings, reproduce, write_run
    from study.robot.control import ExecutionModel
    from study.robot.kinematics import VELOCITY_LIMITS_RAD_S

    root = make_tree("forms", n_participants=2, n_demos=2)
    proto = load_protocol()
    contour = proto.contour.sample(200)[:10]  # the first ~8 mm of the contour in 1 s
    settings = ControllerSettings(secondary="paper", execution_delay_cycles=1)
    run = reproduce(
        np.linspace(0.0, 1.0, len(contour)),
        contour,
        proto.rcm.point_mm,
        np.radians(proto.robot.home_deg),
        settings=settings,
    )
    folder = root / "sub-01" / "reproduction"
    write_run(run, folder / "run-2.tsv", {"source": "sub-01/M1/gmr.tsv", "modality": "M1"}, decimate=10)
    data = load_study(root)
    by_run = {r.run: r for r in data.runs if r.participant_id == "sub-01"}
    assert (by_run[1].controller, by_run[1].execution_model) == ("", "")  # the fixture's sidecar predates them
    assert by_run[2].controller == "paper" and by_run[2].modality == "M1"
    assert by_run[2].execution_model == ExecutionModel.simulated(settings, VELOCITY_LIMITS_RAD_S).description
    assert "1 control period(s) (1 ms) late" in by_run[2].execution_model
    assert not any("run-2" in n for n in data.notes), data.notes

    side_path = folder / "run-2.json"
    side = read_json(side_path)
    side["controller"]["secondary"] = 15
    side["execution_model"]["description"] = ["a", "list"]
    write_json_atomic(side_path, side)
    data = load_study(root)
    run2 = next(r for r in data.runs if r.participant_id == "sub-01" and r.run == 2)
    assert (run2.controller, run2.execution_model) == ("", "")
    assert run2.rcm_mm == pytest.approx(tuple(proto.rcm.point_mm)) and run2.target == "simulation"  # the rest is kept
    notes = [n for n in data.notes if "run-2" in n]
    assert any("'controller.secondary' is 15" in n and "controller form is unknown" in n for n in notes), notes
    assert any("'execution_model.description'" in n and "execution model is unknown" in n for n in notes), notes
