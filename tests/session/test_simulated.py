"""The simulated setup: recordings at each device's rate, the arm model, the TLX answer model, the
whole `study demo` tree against docs/data-format.md."""

from dataclasses import replace

import numpy as np
import pytest

from study.commands.demo import run_demo
from study.data import read_demo, read_json, read_participants
from study.errors import StudyError
from study.questionnaires import TlxForm, read_tlx_record
from study.session import ParticipantRegistry, SessionRunner, read_session_log, run_headless
from study.sim.compare import tree_differences
from study.sim.participant import DemoMotion, arm_response
from study.sim.study import DEMO_FRI_CYCLE_MS, SimulatedStudy
from study.sim.tlx_model import TlxPerson, answer_tlx


def test_arm_response_lags_a_ramp_by_two_zeta_over_omega():
    rate, v = 1000.0, 10.0  # mm/s
    t = np.arange(0.0, 5.0, 1.0 / rate)
    hand = np.column_stack([v * t, np.zeros_like(t), np.zeros_like(t)])
    out = arm_response(DemoMotion(t, hand, np.tile([0.0, 0.0, 1.0], (len(t), 1))), natural_hz=2.0, damping=0.7)
    lag = hand[-1, 0] - out.tip_mm[-1, 0]
    assert lag == pytest.approx(
        2 * 0.7 * v / (2 * np.pi * 2.0), rel=0.01
    )  # steady-state ramp error of a 2nd-order system
    with pytest.raises(ValueError, match="natural_hz > 0"):
        arm_response(out, natural_hz=0.0)


def test_tlx_model_goes_the_papers_way_on_average(protocol):
    rng = np.random.default_rng(11)
    scores = {"kinesthetic": [], "ar_assisted": []}
    for _ in range(150):
        person = TlxPerson.sample(rng)
        for name in scores:
            form = TlxForm("M", rng=rng)
            answer_tlx(form, person, name, rng)
            scores[name].append(form.scores())
    m1, m2 = scores["kinesthetic"], scores["ar_assisted"]
    assert np.mean([s.weighted for s in m1]) > np.mean([s.weighted for s in m2]) + 3
    # the paper's figures are adjusted scores (w r / 15): PD 7.30 in M1 vs 4.37 in M2 (ratio 1.67),
    # MD a little higher in M2
    assert np.mean([s.adjusted["PD"] for s in m1]) > 1.4 * np.mean([s.adjusted["PD"] for s in m2])
    assert np.mean([s.adjusted["MD"] for s in m2]) >= np.mean([s.adjusted["MD"] for s in m1])
    assert all(r % 5 == 0 for s in m1 for r in s.ratings.values())
    assert np.std([s.weighted for s in m1]) > 4  # people differ


def test_simulated_recordings_at_device_rates_through_the_calibration(protocol, root):
    reg = ParticipantRegistry(root, protocol)
    sim = SimulatedStudy(protocol, seed=5)
    p = reg.enrol(consent=True, synthetic=True, participant_id="sub-51")
    runner = SessionRunner(
        root, protocol, p.participant_id, sim.providers(learn=False, reproduce=False), rng=np.random.default_rng(0)
    )
    runner.start()
    assert run_headless(runner).value == "completed"
    m1 = read_demo(root / "sub-51/M1/demo-1.tsv")
    m2 = read_demo(root / "sub-51/M2/demo-1.tsv")
    # M1 over FRI from the virtual KRC in lock-step at the demo cycle, M2 over CAPI at the tracker's rate
    cycle_s = DEMO_FRI_CYCLE_MS / 1000.0
    assert np.median(np.diff(m1.t_s)) == pytest.approx(cycle_s, abs=2e-6) and m1.meta["rate_hz"] == pytest.approx(
        1.0 / cycle_s
    )
    assert "FRI 1.x" in m1.meta["source_device"] and m1.meta["fri"]["n_missing"] == 0
    assert np.median(np.diff(m2.t_s)) == pytest.approx(0.05) and m2.meta["rate_hz"] == 20.0
    assert m2.meta["calibration"] == "sub-51/calibration.json" and m1.meta["calibration"] == "none"
    # both over the real device protocols: M2 from the CAPI simulator through the Polaris driver
    assert m1.meta["synthetic"] is True and m2.meta["synthetic"] is True
    assert "CAPI" in m2.meta["source_device"] and "lock-step" in m2.meta["source_device"]
    assert {"q1_rad", "feasible"} <= set(m2.columns)
    sim.close()
    # the tip stays on the contour within the model's deviation plus the calibration error
    contour = protocol.contour.sample(2000)
    pts = m2.points_mm[m2.valid]
    dist = np.min(np.linalg.norm(pts[:, None, :] - contour[None, ::4, :], axis=2), axis=1)
    assert np.median(dist) < 3.0
    invalid = ~m2.valid
    assert np.all(np.isnan(m2.points_mm[invalid])) and m2.meta["n_invalid"] == int(invalid.sum())
    # the same seed and pseudonym give the same person and the same demo
    again = SimulatedStudy(protocol, seed=5, demo_source="model")
    assert again.traits("sub-51") == sim.traits("sub-51")


@pytest.mark.timeout(900)  # two studies of two participants; on a busy machine each takes minutes
def _demos_when_called(folder, calls):
    """A ``devices_done`` callback: notes the demonstrations already recorded under ``folder``."""
    return lambda: calls.append(len(list((folder / "participants").glob("sub-*/M*/demo-*.tsv"))))


def test_demo_tree_follows_the_data_format(tmp_path, protocol):
    calls = []
    root = run_demo(tmp_path / "out", 2, 4, protocol, devices_done=_demos_when_called(tmp_path / "out", calls))
    n_demos = sum(len(list(root.glob(f"sub-*/{m.id}/demo-*.tsv"))) for m in protocol.modalities)
    assert n_demos >= 2 * sum(m.repetitions for m in protocol.modalities)
    assert calls == [n_demos]  # once, with every demonstration recorded
    people = read_participants(root)
    assert [(p.participant_id, p.modality_order, p.synthetic, p.consent) for p in people] == [
        ("sub-01", ("M1", "M2"), True, True),
        ("sub-02", ("M2", "M1"), True, True),
    ]
    for p in people:
        sub = root / p.participant_id
        records, faults = read_session_log(sub / "session.jsonl")
        assert not faults and records[-1]["event"] == "session_completed"
        cal = read_json(sub / "calibration.json")
        assert {"pivot", "hand_eye", "headset"} <= set(cal)
        for m in ("M1", "M2"):
            demos = sorted((sub / m).glob("demo-*.tsv"))
            accepted = [d for d in demos if not read_json(d.with_suffix(".json")).get("discarded")]
            assert len(accepted) == protocol.modality(m).repetitions
            for d in accepted:
                table = read_demo(d)
                assert table.columns[:4] == ("t_s", "x_mm", "y_mm", "z_mm") and table.fault is None
                meta = table.meta
                for key in (
                    "format_version",
                    "modality",
                    "source_device",
                    "rate_hz",
                    "frame",
                    "calibration",
                    "synthetic",
                    "columns",
                    "start_time_utc",
                    "end_time_utc",
                    "clean_stop",
                    "stop_reason",
                    "n_rows",
                    "n_invalid",
                ):
                    assert key in meta, (d, key)
                assert meta["clean_stop"] is True and meta["synthetic"] is True and meta["modality"] == m
                assert meta["n_rows"] == table.data.shape[0]
            tlx = read_json(sub / m / "tlx.json")
            assert tlx["synthetic"] is True and tlx["modality"] == m
            assert sum(tlx["adjusted"].values()) == pytest.approx(tlx["weighted"])
            read_tlx_record(tlx)
            assert (sub / m / "gmr.tsv").exists() and (sub / m / "gmr-model.json").exists()
        # each learned trajectory is reproduced with eq. (15) as printed, then with task priority
        runs = [read_json(sub / "reproduction" / f"run-{k}.json") for k in range(1, 5)]
        assert not (sub / "reproduction" / "run-5.json").exists()
        assert all(r["synthetic"] for r in runs)
        assert [r["controller"]["secondary"] for r in runs] == ["paper", "priority", "paper", "priority"]
        assert runs[0]["modality"] == runs[1]["modality"] != runs[2]["modality"] == runs[3]["modality"]
        assert all(r["execution_model"]["target"] == "simulation" for r in runs)
    with pytest.raises(StudyError, match="already holds data"):
        run_demo(tmp_path / "out", 2, 4, protocol)
    with pytest.raises(StudyError, match="at least 1"):
        run_demo(tmp_path / "other", 0, 4, protocol)
    # the same study with worker processes: sessions overlap, the devices still serve one participant
    # at a time in order (sub-02's demos continue the simulators' frame counters), the same files
    calls = []
    overlapped = run_demo(
        tmp_path / "jobs", 2, 4, protocol, jobs=2, devices_done=_demos_when_called(tmp_path / "jobs", calls)
    )
    assert tree_differences(root, overlapped) == []
    assert calls == [n_demos]  # once, when the last demonstration was recorded (the workers may still run)
    assert read_json(overlapped / "sub-02/M2/demo-1.json")["first_frame"] > 1000 + 4  # after sub-01's demos
    with pytest.raises(StudyError, match="--jobs must be at least 1"):
        run_demo(tmp_path / "other", 1, 4, protocol, jobs=0)


def test_a_failing_session_among_overlapped_ones_is_reported(tmp_path, protocol):
    def broken(sim):  # the first participant's learning fails while the second one records
        providers = sim.providers(reproduce=False)
        learn = providers.learn

        def learn_or_fail(request):
            if request.participant.participant_id == "sub-01":
                raise RuntimeError("the learning of sub-01 broke")
            return learn(request)

        return replace(providers, learn=learn_or_fail)

    with pytest.raises(StudyError, match="sub-01: the simulated session ended aborted"):
        run_demo(tmp_path / "out", 2, 4, protocol, providers=broken, jobs=2)
    records, _ = read_session_log(tmp_path / "out/participants/sub-02/session.jsonl")
    assert records[-1]["event"] == "session_completed"  # the other session ran to its end
    assert len(list((tmp_path / "out/participants/sub-01/M1").glob("demo-*.tsv"))) == 2  # nothing lost
