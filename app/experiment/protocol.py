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

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

from app.errors import WandError
from app.experiment.mapping import Mode, parse_mode

TRIALS_PER_MODE = 7
#: The most trials per mode a study design may ask for (``app.experiment.design``).
MAX_TRIALS_PER_MODE = 99
#: How the order of the modes changes between participants: ``"latin"`` (a balanced Latin
#: square, Williams' design; with two modes the paper's alternation) or ``"none"`` (everyone in
#: the listed order).
Counterbalancing = Literal["latin", "none"]
COUNTERBALANCINGS: tuple[str, ...] = ("latin", "none")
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
        number: 1..7 in the paper's protocol (at most :data:`MAX_TRIALS_PER_MODE` in a study
            design's), the trial's rank within its mode.
        feedback: whether the desired effector (and the wand) is shown.
    """

    mode: Mode
    number: int
    feedback: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", parse_mode(self.mode))
        if not 1 <= self.number <= MAX_TRIALS_PER_MODE:
            raise ProtocolError(
                f"trial number must be in 1..{MAX_TRIALS_PER_MODE}, got {self.number}"
            )

    @property
    def condition(self) -> Condition:
        """The questionnaire condition this trial belongs to."""
        return Condition(self.mode, self.feedback)


class Condition(NamedTuple):
    """A questionnaire condition: a mode with or without feedback."""

    mode: Mode
    feedback: bool

    def describe(self) -> str:
        """In words, as the questionnaire page says it: "direct, feedback removed"."""
        return f"{self.mode.value}, feedback {'shown' if self.feedback else 'removed'}"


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
        return cls.from_schedule(
            index,
            (Mode.DIRECT, Mode.WAND),
            TRIALS_PER_MODE,
            NO_FEEDBACK_TRIALS,
            "latin",
            questionnaires,
        )

    @classmethod
    def from_schedule(
        cls,
        index: int,
        modes: Sequence[Mode | str],
        trials_per_mode: int = TRIALS_PER_MODE,
        no_feedback: Iterable[int] = NO_FEEDBACK_TRIALS,
        counterbalancing: Counterbalancing = "latin",
        questionnaires: QuestionnaireTiming = "session",
    ) -> Protocol:
        """Participant ``index``'s protocol of a schedule: ``trials_per_mode`` trials in each of
        ``modes``, the trials numbered in ``no_feedback`` without the feedback, the modes
        ordered by ``counterbalancing`` (:func:`mode_order_for`). The paper's is
        :meth:`for_participant`.

        Raises:
            ProtocolError: a negative index, no or repeated modes, a trial count out of range,
                a no-feedback trial outside it, an unknown counterbalancing or timing.
        """
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ProtocolError(f"participant index must be an integer >= 0, got {index!r}")
        if questionnaires not in QUESTIONNAIRE_TIMINGS:
            raise ProtocolError(
                f"questionnaire timing must be one of {', '.join(QUESTIONNAIRE_TIMINGS)}, "
                f"got {questionnaires!r}"
            )
        parsed = tuple(parse_mode(m) for m in modes)
        if not parsed or len(set(parsed)) != len(parsed):
            raise ProtocolError(f"a protocol needs one or more distinct modes, got {list(modes)}")
        if not 1 <= trials_per_mode <= MAX_TRIALS_PER_MODE:
            raise ProtocolError(
                f"trials per mode must be in 1..{MAX_TRIALS_PER_MODE}, got {trials_per_mode}"
            )
        hidden = frozenset(no_feedback)
        outside = sorted(n for n in hidden if not 1 <= n <= trials_per_mode)
        if outside:
            raise ProtocolError(
                f"trials without feedback {outside} are not in 1..{trials_per_mode}"
            )
        order = mode_order_for(parsed, index, counterbalancing)
        trials = tuple(
            TrialSpec(mode, number, number not in hidden)
            for mode in order
            for number in range(1, trials_per_mode + 1)
        )
        return cls(index, trials, questionnaires)

    @property
    def mode_order(self) -> tuple[Mode, ...]:
        """The modes in the order the participant uses them."""
        return tuple(dict.fromkeys(t.mode for t in self.trials))

    @property
    def questionnaires_due(self) -> tuple[QuestionnaireDue, ...]:
        """The 4 questionnaires, each with the trial after which it is due, in order.

        Modes in the order used, with feedback first (a condition only when the mode has trials
        with it); all after the session's last trial (``"session"``), or a mode's conditions
        after that mode's last trial, trial 7 in the paper (``"mode"``).
        """
        due = []
        for mode in self.mode_order:
            last = [t for t in self.trials if t.mode is mode][-1]
            if self.questionnaire_timing == "session":
                last = self.trials[-1]
            shown = {t.feedback for t in self.trials if t.mode is mode}
            due += [
                QuestionnaireDue(Condition(mode, fb), last) for fb in (True, False) if fb in shown
            ]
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


def williams_row(n: int, row: int) -> tuple[int, ...]:
    """Row ``row`` of a balanced Latin square of ``n`` conditions (Williams 1949).

    Every condition comes first equally often and follows every other equally often across
    the rows (``n`` rows for even ``n``, ``2 n`` for odd ``n``, the second ``n`` reversed).
    For ``n = 2``: (0, 1), (1, 0), the paper's alternation.
    """
    if n < 1:
        raise ProtocolError(f"a Latin square needs n >= 1, got {n}")
    first = [0]
    low, high = 1, n - 1
    for j in range(1, n):
        if j % 2:
            first.append(low)
            low += 1
        else:
            first.append(high)
            high -= 1
    rows = n if n % 2 == 0 else 2 * n
    r = row % rows
    sequence = [(c + r) % n for c in first]
    if r >= n:
        sequence.reverse()
    return tuple(sequence)


def mode_order_for(
    modes: Sequence[Mode], index: int, counterbalancing: Counterbalancing = "latin"
) -> tuple[Mode, ...]:
    """The order of ``modes`` for participant ``index`` (see :data:`Counterbalancing`)."""
    if counterbalancing == "none":
        return tuple(modes)
    if counterbalancing == "latin":
        return tuple(modes[i] for i in williams_row(len(modes), index))
    raise ProtocolError(
        f"counterbalancing must be one of {', '.join(COUNTERBALANCINGS)}, got {counterbalancing!r}"
    )
