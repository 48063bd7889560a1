"""The trial order, the feedback removal, the counterbalancing and the questionnaires."""

from __future__ import annotations

import pytest

from app.errors import WandError
from app.experiment.mapping import Mode
from app.experiment.protocol import Condition, Protocol, ProtocolError, TrialSpec


@pytest.mark.parametrize("index", [0, 1, 2, 7, 20])
def test_fourteen_trials_seven_per_mode_without_feedback_on_4_and_6(index: int) -> None:
    trials = Protocol.for_participant(index).trials
    assert len(trials) == 14
    first, second = trials[:7], trials[7:]
    for block in (first, second):
        assert len({t.mode for t in block}) == 1
        assert [t.number for t in block] == [1, 2, 3, 4, 5, 6, 7]
        assert [t.feedback for t in block] == [True, True, True, False, True, False, True]
    assert first[0].mode is not second[0].mode


def test_mode_order_is_counterbalanced_by_index() -> None:
    assert Protocol.for_participant(0).mode_order == (Mode.DIRECT, Mode.WAND)
    assert Protocol.for_participant(1).mode_order == (Mode.WAND, Mode.DIRECT)
    orders = [Protocol.for_participant(i).mode_order[0] for i in range(20)]
    assert orders.count(Mode.DIRECT) == orders.count(Mode.WAND) == 10


def test_invalid_participant_index_is_refused() -> None:
    for bad in (-1, 1.5, True):
        with pytest.raises(ProtocolError, match="participant index"):
            Protocol.for_participant(bad)  # type: ignore[arg-type]


def test_trial_spec_validates_its_number_and_mode() -> None:
    with pytest.raises(ProtocolError, match=r"1\.\.99"):
        TrialSpec(Mode.WAND, 0, True)
    with pytest.raises(ProtocolError, match="no trial 8"):
        Protocol.for_participant(0).trial(Mode.WAND, 8)
    assert TrialSpec("wand", 1, True).mode is Mode.WAND  # type: ignore[arg-type]
    with pytest.raises(WandError):
        TrialSpec("joystick", 1, True)  # type: ignore[arg-type]


def test_four_questionnaires_due_after_the_whole_session_by_default() -> None:
    protocol = Protocol.for_participant(1)  # Wand first
    due = protocol.questionnaires_due
    assert [q.condition for q in due] == [
        Condition(Mode.WAND, True),
        Condition(Mode.WAND, False),
        Condition(Mode.DIRECT, True),
        Condition(Mode.DIRECT, False),
    ]
    assert [q.after for q in due] == [protocol.trials[13]] * 4
    # No questionnaire between the modes: the second mode follows the first directly.
    step = protocol.next_step(protocol.trials[:7])
    assert step.kind == "trial" and step.trial == protocol.trials[7]
    step = protocol.next_step(protocol.trials)
    assert step.kind == "questionnaire" and len(step.questionnaires) == 4
    with pytest.raises(ProtocolError, match="questionnaire timing"):
        Protocol.for_participant(0, "trial")  # type: ignore[arg-type]


def test_four_questionnaires_due_after_each_modes_last_trial() -> None:
    protocol = Protocol.for_participant(1, questionnaires="mode")  # Wand first
    due = protocol.questionnaires_due
    assert [q.condition for q in due] == [
        Condition(Mode.WAND, True),
        Condition(Mode.WAND, False),
        Condition(Mode.DIRECT, True),
        Condition(Mode.DIRECT, False),
    ]
    assert [q.after for q in due] == [protocol.trials[6]] * 2 + [protocol.trials[13]] * 2
    assert all(q.after.number == 7 for q in due)


@pytest.mark.parametrize("timing", ["session", "mode"])
def test_next_step_walks_the_whole_protocol(timing: str) -> None:
    protocol = Protocol.for_participant(0, questionnaires=timing)  # type: ignore[arg-type]
    completed: list[TrialSpec] = []
    answered: list[Condition] = []
    seen = []
    while True:
        step = protocol.next_step(completed, answered)
        seen.append(step.kind)
        if step.kind == "finished":
            break
        if step.kind == "trial":
            assert step.trial is not None
            completed.append(step.trial)
        else:
            answered.extend(step.questionnaires)
    assert completed == list(protocol.trials)
    middle = ["questionnaire"] if timing == "mode" else []
    assert seen == ["trial"] * 7 + middle + ["trial"] * 7 + ["questionnaire", "finished"]
    assert set(answered) == {q.condition for q in protocol.questionnaires_due}


def test_questionnaires_block_the_next_mode_until_answered() -> None:
    protocol = Protocol.for_participant(0, questionnaires="mode")
    first_mode = list(protocol.trials[:7])
    step = protocol.next_step(first_mode)
    assert step.kind == "questionnaire"
    assert step.questionnaires == (Condition(Mode.DIRECT, True), Condition(Mode.DIRECT, False))
    step = protocol.next_step(first_mode, [(Mode.DIRECT, True)])
    assert step.questionnaires == (Condition(Mode.DIRECT, False),)
    step = protocol.next_step(first_mode, [("direct", True), ("direct", False)])
    assert step.kind == "trial" and step.trial == TrialSpec(Mode.WAND, 1, True)


def test_a_trial_not_completed_is_run_again() -> None:
    protocol = Protocol.for_participant(0)
    step = protocol.next_step([protocol.trials[0], protocol.trials[2]])
    assert step.trial == protocol.trials[1]


def test_a_trial_outside_the_protocol_is_refused() -> None:
    protocol = Protocol.for_participant(0)
    with pytest.raises(ProtocolError, match="not in participant 0's protocol"):
        protocol.next_step([TrialSpec(Mode.DIRECT, 4, True)])  # trial 4 has no feedback


def test_trial_lookup() -> None:
    protocol = Protocol.for_participant(3)
    assert protocol.trial("direct", 6) == TrialSpec(Mode.DIRECT, 6, False)
    assert protocol.trial(Mode.WAND, 1).condition == Condition(Mode.WAND, True)
