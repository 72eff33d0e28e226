"""The session state machine: transitions, discard/repeat, pause, abort, TLX, the log and events."""

import json

import numpy as np
import pytest

from study.data import demo_numbers, read_demo, read_json, session_log_path, tlx_path
from study.questionnaires import QuestionnaireError, read_tlx_record
from study.session import (
    TRANSITIONS,
    ParticipantRegistry,
    ResumeError,
    SessionRunner,
    SessionState,
    StageProviders,
    TransitionError,
    read_session_log,
    run_headless,
)
from study.sim.study import SimulatedStudy

S = SessionState


@pytest.fixture
def runner_factory(protocol, root, recorder):
    reg = ParticipantRegistry(root, protocol)
    sim = SimulatedStudy(protocol, seed=3)

    def make(providers=None, participant="sub-01"):
        if participant not in [p.participant_id for p in reg.all()]:
            reg.enrol(consent=True, synthetic=True, participant_id=participant)
        prov = providers or StageProviders(record_demo=recorder, answer_tlx=sim.answer_tlx, name="test")
        return SessionRunner(root, protocol, participant, prov, rng=np.random.default_rng(0))

    return make


def _sidecar(root, modality, k, pid="sub-01"):
    return read_json(root / pid / modality / f"demo-{k}.json")


def test_plan_and_start(runner_factory):
    r = runner_factory()
    assert [s.id for s in r.steps] == [
        "calibration",
        "demos:M1",
        "tlx:M1",
        "demos:M2",
        "tlx:M2",
        "learning:M1",
        "learning:M2",
        "reproduction:M1",
        "reproduction:M2",
    ]
    assert r.state is S.NOT_STARTED and r.step is None
    with pytest.raises(TransitionError, match="start_demo is not possible in state not_started"):
        r.start_demo()
    r.start()
    assert r.state is S.CALIBRATION
    r.advance()  # no calibration provider: skipped and logged
    assert r.state is S.READY and r.step.id == "demos:M1"
    assert r.status()["steps"]["calibration"] == "skipped"
    with pytest.raises(TransitionError, match="0 of 2 repetitions of M1 recorded"):
        r.advance()


def test_record_stop_discard_and_repeat(runner_factory, root):
    r = runner_factory()
    r.start()
    r.advance()
    req = r.start_demo()
    assert r.state is S.RECORDING and req.demo_number == 1 and req.repetition == 1
    with pytest.raises(TransitionError, match="a demonstration is being recorded"):
        r.start_demo()
    with pytest.raises(TransitionError, match="pause is not possible in state recording"):
        r.pause()
    r.stop_demo()
    assert r.state is S.READY and r.status()["accepted"]["M1"] == 1
    meta = _sidecar(root, "M1", 1)
    assert meta["clean_stop"] is True and meta["repetition"] == 1 and meta["participant_id"] == "sub-01"

    # discard while recording: the demo stays on disk, flagged, and the repetition is repeated
    r.start_demo()
    with pytest.raises(ValueError, match="needs a reason"):
        r.discard_demo("  ")
    assert r.discard_demo("participant lost the contour") == 2
    assert r.state is S.READY and r.status()["accepted"]["M1"] == 1
    meta = _sidecar(root, "M1", 2)
    assert meta["discarded"] is True and meta["stop_reason"] == "discarded: participant lost the contour"
    assert read_demo(root / "sub-01/M1/demo-2.tsv").data.shape[0] == meta["n_rows"]

    req = r.start_demo()
    assert (req.demo_number, req.repetition) == (3, 2)
    r.stop_demo()
    # discard after the stop (READY): the last accepted demo of this modality
    assert r.discard_demo("operator saw the probe slip") == 3
    assert r.status()["accepted"]["M1"] == 1 and _sidecar(root, "M1", 3)["discarded"] is True
    req = r.start_demo()
    assert (req.demo_number, req.repetition) == (4, 2)
    r.stop_demo()
    with pytest.raises(TransitionError, match="all 2 repetitions of M1 are recorded"):
        r.start_demo()
    assert [p.name for p in r.accepted_demos("M1")] == ["demo-1.tsv", "demo-4.tsv"]
    r.advance()
    assert r.state is S.QUESTIONNAIRE and r.step.id == "tlx:M1"
    assert demo_numbers(root, "sub-01", "M1") == [1, 2, 3, 4]  # nothing was deleted or overwritten


def test_pause_and_unpause(runner_factory):
    r = runner_factory()
    r.start()
    r.advance()
    r.pause("participant needs a break")
    assert r.state is S.PAUSED and r.status()["paused_from"] == "ready"
    with pytest.raises(TransitionError, match="paused: unpause"):
        r.start_demo()
    with pytest.raises(TransitionError):
        r.advance()
    r.unpause()
    assert r.state is S.READY
    with pytest.raises(TransitionError, match="unpause is not possible in state ready"):
        r.unpause()


def test_abort_during_recording_flags_the_demo(runner_factory, root):
    r = runner_factory()
    r.start()
    r.advance()
    r.start_demo()
    with pytest.raises(ValueError, match="reason"):
        r.abort("")
    r.abort("participant withdrew")
    assert r.state is S.ABORTED and r.step is None
    meta = _sidecar(root, "M1", 1)
    assert meta["clean_stop"] is False and meta["stop_reason"] == "aborted: participant withdrew"
    assert meta["discarded"] is True  # not counted: readers that skip discarded demos skip it
    for action in (r.start_demo, r.advance, r.pause):
        with pytest.raises(TransitionError, match="aborted"):
            action()
    with pytest.raises(ResumeError, match="aborted.*after-abort"):
        runner_factory().resume()
    again = runner_factory()
    again.resume(after_abort=True)
    assert again.state is S.READY and again.status()["accepted"]["M1"] == 0
    assert again.start_demo().demo_number == 2
    again.stop_demo()


def test_tlx_incomplete_is_rejected_then_saved(runner_factory, root):
    sim_free = StageProviders(record_demo=None, name="console")
    r = runner_factory(providers=sim_free)
    r.start()
    r._done.update({"calibration": "skipped", "demos:M1": "completed"})  # jump straight to the questionnaire
    r._enter(0, "test")
    assert r.state is S.QUESTIONNAIRE
    form = r.tlx_form()
    assert r.tlx_form() is form
    form.set_rating("MD", 40)
    with pytest.raises(QuestionnaireError, match=r"incomplete: rating PD"):
        r.submit_tlx(form)
    assert not tlx_path(root, "sub-01", "M1").exists() and r.state is S.QUESTIONNAIRE
    for item, v in {"PD": 60, "TD": 20, "PE": 25, "EF": 55, "FR": 10}.items():
        form.set_rating(item, v)
    for c in form.comparisons:
        form.choose(c.index, c.left)
    record = r.submit_tlx(form)
    stored = read_json(tlx_path(root, "sub-01", "M1"))
    assert stored == json.loads(json.dumps(record))
    assert read_tlx_record(stored).weighted == pytest.approx(record["weighted"])
    presented = [rec for rec in r.log.records() if rec["event"] == "tlx_presented"][0]["comparisons"]
    assert [(c["left"], c["right"]) for c in presented] == [(c["left"], c["right"]) for c in stored["comparisons"]]
    assert r.step.id == "demos:M2"


def test_every_transition_is_logged_and_published(runner_factory, root):
    r = runner_factory()
    events = []
    r.subscribe(events.append)
    r.start()
    r.advance()
    r.start_demo()
    r.stop_demo()
    records, faults = read_session_log(session_log_path(root, "sub-01"))
    assert not faults
    assert [e.record for e in events] == records  # subscribers see exactly what is logged
    assert [rec["seq"] for rec in records] == list(range(1, len(records) + 1))
    transitions = [(rec["from"], rec["to"]) for rec in records if rec["event"] == "transition"]
    assert transitions == [
        ("not_started", "calibration"),
        ("calibration", "ready"),
        ("ready", "recording"),
        ("recording", "ready"),
    ]
    for frm, to in transitions:
        assert SessionState(to) in TRANSITIONS[SessionState(frm)]
    actions = [rec["action"] for rec in records if rec["event"] == "action"]
    assert actions == ["start_demo", "stop_demo"]
    assert all("time_utc" in rec and "monotonic_s" in rec for rec in records)


def test_provider_failure_flags_the_demo_and_allows_a_repeat(runner_factory, root, recorder):
    calls = []

    def flaky(request):
        calls.append(request.demo_number)
        if len(calls) == 1:
            from study.data import DemoWriter

            w = DemoWriter(request.path, ("t_s", "x_mm", "y_mm", "z_mm"), dict(request.sidecar))
            w.write_row((0.0, 1.0, 2.0, 3.0))
            raise ConnectionError("tracker stopped answering")
        return recorder(request)

    r = runner_factory(providers=StageProviders(record_demo=flaky))
    r.start()
    r.advance()
    r.start_demo()
    assert r.wait_demo(5.0)
    assert r.state is S.READY and r.status()["accepted"]["M1"] == 0
    meta = _sidecar(root, "M1", 1)
    assert (
        meta["clean_stop"] is False and "tracker stopped answering" in meta["stop_reason"] and meta["discarded"] is True
    )
    r.start_demo()
    r.stop_demo()
    assert [p.name for p in r.accepted_demos("M1")] == ["demo-2.tsv"]


def test_learning_gets_the_accepted_demos_and_reproduction_its_output(runner_factory, root, protocol):
    sim = SimulatedStudy(protocol, seed=1)
    seen = {}

    def learn(req):
        seen[req.modality.id] = [p.name for p in req.demo_paths]
        (req.out_dir / "gmr.tsv").write_text("t_s\tx_mm\ty_mm\tz_mm\n")
        return {"gmr": "gmr.tsv"}

    reproduced = []
    providers = StageProviders(
        record_demo=sim.record_demo,
        answer_tlx=sim.answer_tlx,
        learn=learn,
        reproduce=lambda req: reproduced.append(req.gmr_path.name) or {},
    )
    r = runner_factory(providers=providers)
    r.start()
    state = run_headless(r, review=lambda req, meta: "first one is practice" if req.demo_number == 1 else None)
    assert state is S.COMPLETED
    assert seen == {"M1": ["demo-2.tsv", "demo-3.tsv"], "M2": ["demo-2.tsv", "demo-3.tsv"]}
    assert reproduced == ["gmr.tsv", "gmr.tsv"]
    assert all(v == "completed" for k, v in r.status()["steps"].items() if k != "calibration")
    with pytest.raises(ResumeError, match="already complete"):
        runner_factory(providers=providers).resume()


def test_resume_after_a_cut_log_record(runner_factory, root):
    r = runner_factory()
    r.start()
    r.advance()
    r.start_demo()
    r.stop_demo()
    log_path = session_log_path(root, "sub-01")
    n_before = len(read_session_log(log_path)[0])
    with open(log_path, "a", encoding="utf-8") as f:
        f.write('{"format_version": 1, "seq": 99, "ev')  # a crash in the middle of a write
    again = runner_factory()
    found = again.resume()
    assert len(found["faults"]) == 1 and "cut record" in found["faults"][0]
    assert again.state is S.READY and again.status()["accepted"]["M1"] == 1
    records, faults = read_session_log(log_path)
    assert len(faults) == 1 and len(records) > n_before  # later records start on their own line
    seqs = [rec["seq"] for rec in records]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert records[n_before]["event"] == "session_resumed"


def test_events_and_status_are_typed(runner_factory):
    from study.session import DemoRecord, EventKind, SessionStatus, Step, StepKind, StepStatus

    r = runner_factory()
    events = []
    r.subscribe(events.append)
    r.start()
    r.advance()
    r.start_demo()
    r.stop_demo()
    r.discard_demo("participant lost the contour")
    for e in events:
        assert e.kind is EventKind(e.record["event"]) and e.kind == e.record["event"] and e.seq == e.record["seq"]
    started = [e for e in events if e.kind is EventKind.STEP_STARTED]
    assert [(e.step.kind, e.step.modality) for e in started] == [(StepKind.CALIBRATION, None), (StepKind.DEMOS, "M1")]
    demos = [e.demo for e in events if e.kind.is_demo]
    completed = next(e for e in events if e.kind is EventKind.DEMO_COMPLETED).record
    assert demos[0] == DemoRecord("M1", 1, 1, "sub-01/M1/demo-1.tsv")
    assert demos[1] == DemoRecord(
        "M1", 1, 1, "sub-01/M1/demo-1.tsv", n_rows=completed["n_rows"], n_invalid=completed["n_invalid"]
    )
    assert demos[2].reason == "participant lost the contour" and [d.demo for d in demos] == [1, 1, 1]
    assert all(e.demo is None for e in events if not e.kind.is_demo)
    st = r.snapshot()
    assert isinstance(st, SessionStatus) and st.as_dict() == r.status()
    assert st.state is S.READY and st.step == Step(StepKind.DEMOS, "M1") and st.step_id == "demos:M1"
    assert st.steps["calibration"] is StepStatus.SKIPPED and st.steps["demos:M1"] is StepStatus.PENDING
    assert st.accepted == {"M1": 0, "M2": 0} and st.remaining("M1") == 2 and st.recording is None
    assert r.status()["steps"]["calibration"] == "skipped" and type(r.status()["steps"]["calibration"]) is str
