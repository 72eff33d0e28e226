"""Invariants of the state machine under random operator action sequences (seeded)."""

import numpy as np
import pytest

from study.data import demo_numbers, read_json
from study.questionnaires import QuestionnaireError
from study.session import (
    TRANSITIONS,
    ParticipantRegistry,
    SessionRunner,
    SessionState,
    StageProviders,
    TransitionError,
    read_session_log,
)

ACTIONS = (
    "start_demo",
    "stop_demo",
    "discard_recording",
    "discard_last",
    "advance",
    "pause",
    "unpause",
    "submit_tlx",
    "abort",
)
WEIGHTS = np.array([0.25, 0.2, 0.04, 0.04, 0.2, 0.06, 0.11, 0.1, 0.005])


@pytest.mark.parametrize("seed", range(10))
def test_random_action_sequences_keep_the_invariants(tmp_path, make_protocol, recorder, seed):
    protocol = make_protocol(tmp_path)
    root = tmp_path / "participants"
    ParticipantRegistry(root, protocol).enrol(consent=True, synthetic=True)
    runner = SessionRunner(
        root, protocol, "sub-01", StageProviders(record_demo=recorder, name="test"), rng=np.random.default_rng(seed)
    )
    runner.start()
    rng = np.random.default_rng(seed)
    for _ in range(150):
        action = ACTIONS[rng.choice(len(ACTIONS), p=WEIGHTS / WEIGHTS.sum())]
        state = runner.state
        try:
            if action == "start_demo":
                runner.start_demo()
            elif action == "stop_demo":
                runner.stop_demo()
            elif action == "discard_recording" and state is SessionState.RECORDING:
                runner.discard_demo("random test")
            elif action == "discard_last" and state is SessionState.READY:
                runner.discard_demo("random test")
            elif action == "advance":
                runner.advance()
            elif action == "pause":
                runner.pause("random test")
            elif action == "unpause":
                runner.unpause()
            elif action == "abort":
                runner.abort("random test")
            elif action == "submit_tlx":
                form = runner.tlx_form()
                for s in form.subscales:
                    form.set_rating(s.id, 5 * int(rng.integers(21)))
                for c in form.comparisons:
                    form.choose(c.index, c.left if rng.random() < 0.5 else c.right)
                runner.submit_tlx(form)
        except TransitionError:
            assert runner.state is state  # a refused action changes nothing
        except QuestionnaireError:
            pytest.fail("a complete form was rejected")
        status = runner.status()
        for m in protocol.modality_ids:
            assert status["accepted"][m] <= protocol.modality(m).repetitions
        if runner.state in (SessionState.COMPLETED, SessionState.ABORTED):
            break
    if runner.state is SessionState.RECORDING:
        runner.stop_demo()
    records, faults = read_session_log(root / "sub-01" / "session.jsonl")
    assert not faults
    state = SessionState.NOT_STARTED
    for rec in records:  # the logged transitions are a walk through the transition table
        if rec["event"] == "transition":
            assert rec["from"] == state.value
            state = SessionState(rec["to"])
            assert state in TRANSITIONS[SessionState(rec["from"])]
    assert state is runner.state
    # every demo on disk is either accepted by the runner or flagged, never lost
    for m in protocol.modality_ids:
        accepted = {p.name for p in runner.accepted_demos(m)}
        for k in demo_numbers(root, "sub-01", m):
            meta = read_json(root / "sub-01" / m / f"demo-{k}.json")
            assert (f"demo-{k}.tsv" in accepted) == (meta["clean_stop"] is True and not meta.get("discarded")), (
                m,
                k,
                meta,
            )
    # a fresh runner rebuilt from the log agrees (unless the session is over)
    if runner.state not in (SessionState.COMPLETED, SessionState.ABORTED):
        again = SessionRunner(
            root, protocol, "sub-01", StageProviders(record_demo=recorder), rng=np.random.default_rng(0)
        )
        again.resume()
        assert again.status()["accepted"] == runner.status()["accepted"]
        assert {k: v for k, v in again.status()["steps"].items() if v != "pending"} == {
            k: v for k, v in runner.status()["steps"].items() if v != "pending"
        }
