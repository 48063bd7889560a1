"""The experimental protocol: the order of trials and when questionnaires are due.

Each participant does both modes, 7 trials per mode; trials 4 and 6 of each mode are run
without the desired-effector feedback (the blue cube and the wand hidden). The mode order is
counterbalanced by the participant index: even indices start with Direct, odd ones with Wand.

There is one questionnaire per (mode, feedback) condition, 4 per participant. By default
(``questionnaires="session"``, as in the paper) all four are due after the whole session, the
last trial of the second mode, in the order the modes were used, with feedback first. With
``questionnaires="mode"`` both questionnaires of a mode are due after that mode's last trial
(trial 7), answered before the next mode starts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal, NamedTuple

from app.errors import WandError
from app.experiment.mapping import Mode, parse_mode

TRIALS_PER_MODE = 7
#: Trial numbers (1-based, within a mode) run without the desired-effector feedback.
NO_FEEDBACK_TRIALS: tuple[int, ...] = (4, 6)
#: When questionnaires are due: after the whole session (the paper's), or after each mode.
QuestionnaireTiming = Literal["session", "mode"]
QUESTIONNAIRE_TIMINGS: tuple[str, ...] = ("session", "mode")


class ProtocolError(WandError, ValueError):
    """A trial or condition that is not part of the participant's protocol."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial of the protocol.

    Attributes:
        mode: the mapping used.
        number: 1..7, the trial's rank within its mode.
        feedback: whether the desired effector (and the wand) is shown.
    """

    mode: Mode
    number: int
    feedback: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", parse_mode(self.mode))
        if not 1 <= self.number <= TRIALS_PER_MODE:
            raise ProtocolError(f"trial number must be in 1..{TRIALS_PER_MODE}, got {self.number}")

    @property
    def condition(self) -> Condition:
        """The questionnaire condition this trial belongs to."""
        return Condition(self.mode, self.feedback)


class Condition(NamedTuple):
    """A questionnaire condition: a mode with or without feedback."""

    mode: Mode
    feedback: bool


class QuestionnaireDue(NamedTuple):
    """A questionnaire and the trial after which it becomes due."""

    condition: Condition
    after: TrialSpec


class Step(NamedTuple):
    """What comes next for a participant.

    Attributes:
        kind: ``"questionnaire"`` (answer ``questionnaires`` first), ``"trial"`` (run
            ``trial``) or ``"finished"``.
        trial: the next trial, when ``kind == "trial"``.
        questionnaires: the conditions whose questionnaire is due now.
    """

    kind: Literal["trial", "questionnaire", "finished"]
    trial: TrialSpec | None
    questionnaires: tuple[Condition, ...]


@dataclass(frozen=True)
class Protocol:
    """The 14 trials of one participant, in order, and the 4 questionnaires."""

    participant_index: int
    trials: tuple[TrialSpec, ...]
    questionnaire_timing: QuestionnaireTiming = "session"

    @classmethod
    def for_participant(
        cls, index: int, questionnaires: QuestionnaireTiming = "session"
    ) -> Protocol:
        """The protocol of participant ``index`` (>= 0): even starts with Direct, odd with Wand;
        questionnaires due after the whole ``"session"`` (default) or after each ``"mode"``.

        Raises:
            ProtocolError: a negative index, or an unknown questionnaire timing.
        """
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ProtocolError(f"participant index must be an integer >= 0, got {index!r}")
        if questionnaires not in QUESTIONNAIRE_TIMINGS:
            raise ProtocolError(
                f"questionnaire timing must be one of {', '.join(QUESTIONNAIRE_TIMINGS)}, "
                f"got {questionnaires!r}"
            )
        order = (Mode.DIRECT, Mode.WAND) if index % 2 == 0 else (Mode.WAND, Mode.DIRECT)
        trials = tuple(
            TrialSpec(mode, number, number not in NO_FEEDBACK_TRIALS)
            for mode in order
            for number in range(1, TRIALS_PER_MODE + 1)
        )
        return cls(index, trials, questionnaires)

    @property
    def mode_order(self) -> tuple[Mode, Mode]:
        """The two modes in the order the participant uses them."""
        return self.trials[0].mode, self.trials[-1].mode

    @property
    def questionnaires_due(self) -> tuple[QuestionnaireDue, ...]:
        """The 4 questionnaires, each with the trial after which it is due, in order.

        Modes in the order used, with feedback first; all after the session's last trial
        (``"session"``), or both conditions of a mode after that mode's trial 7 (``"mode"``).
        """
        due = []
        for mode in self.mode_order:
            last = next(t for t in self.trials if t.mode is mode and t.number == TRIALS_PER_MODE)
            if self.questionnaire_timing == "session":
                last = self.trials[-1]
            due += [QuestionnaireDue(Condition(mode, fb), last) for fb in (True, False)]
        return tuple(due)

    def trial(self, mode: Mode | str, number: int) -> TrialSpec:
        """The protocol's trial ``number`` of ``mode``.

        Raises:
            ProtocolError: no such trial.
        """
        mode = parse_mode(mode)
        for spec in self.trials:
            if spec.mode is mode and spec.number == number:
                return spec
        raise ProtocolError(f"no trial {number} in {mode.value} mode")

    def next_step(
        self,
        completed: Iterable[TrialSpec],
        answered: Iterable[Condition | tuple[Mode | str, bool]] = (),
    ) -> Step:
        """What the participant does next, given the trials completed and questionnaires answered.

        Questionnaires that are due and unanswered come before any further trial; otherwise the
        next trial is the first one of the protocol not yet completed (a trial that was stopped
        and not completed is run again).

        Raises:
            ProtocolError: a completed trial that is not in this protocol (wrong feedback, say).
        """
        done = set()
        for spec in completed:
            if spec not in self.trials:
                raise ProtocolError(
                    f"trial {spec.number} in {spec.mode.value} mode with feedback={spec.feedback} "
                    f"is not in participant {self.participant_index}'s protocol"
                )
            done.add(spec)
        answered_set = {Condition(parse_mode(mode), bool(fb)) for mode, fb in answered}
        pending = tuple(
            q.condition
            for q in self.questionnaires_due
            if q.after in done and q.condition not in answered_set
        )
        if pending:
            return Step("questionnaire", None, pending)
        for spec in self.trials:
            if spec not in done:
                return Step("trial", spec, ())
        return Step("finished", None, ())
