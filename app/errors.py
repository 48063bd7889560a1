"""Exceptions of the experiment package.

One base class, :class:`WandError`; each subclass carries what went wrong so that a person can
act on the message. Only ``app/console/api.py`` translates them into HTTP status codes.
:func:`say_failure` is how the long-lived threads' fault paths say what failed.
"""

from __future__ import annotations

import sys
import traceback


def say_failure(text: str, exc: BaseException | None = None) -> None:
    """Write ``text`` (and ``exc``'s traceback) to stderr; never raises. A fault's report
    must not become a second failure: a closed or broken stderr (serve's output piped to a
    program that quit) raised in the loop's fault path, which then ended the control thread."""
    try:
        print(text, file=sys.stderr)
        if exc is not None:
            traceback.print_exception(exc, file=sys.stderr)
    except Exception:  # nowhere left to say it: the fault itself is latched by the caller
        pass


class WandError(Exception):
    """Base class of every error raised by the ``app`` package."""


class InvalidPose(WandError, ValueError):
    """A pose that cannot be used: NaN, wrong shape, a quaternion far from unit norm, ..."""


class MappingNotAnchored(WandError, RuntimeError):
    """A mapping was used before :meth:`app.experiment.mapping.DirectMapping.anchor` gave it
    its start poses."""


class UnknownMode(WandError, ValueError):
    """A name that is not a mapping mode's (``app.experiment.mapping.Mode``)."""


class UnknownFrame(WandError, KeyError):
    """A pose was given in a frame that has no registration.

    Attributes:
        frame: the frame that was asked for.
        known: the frames that exist.
    """

    def __init__(self, frame: str, known: list[str]) -> None:
        self.frame = frame
        self.known = sorted(known)
        super().__init__(f"unknown frame {frame!r}; known frames: {', '.join(self.known)}")

    def __str__(self) -> str:  # KeyError would quote the whole message otherwise
        return str(self.args[0])


class RegistrationError(WandError, ValueError):
    """Corresponding points that do not determine a rigid transform."""


class InvalidParameter(WandError, ValueError):
    """A setting out of its range (a mapping's parameter, the wand's length)."""


class InvalidAnswer(WandError, ValueError):
    """A questionnaire answer outside the protocol's scale or conditions."""


class DuplicateAnswer(WandError):
    """A questionnaire for this participant, mode and feedback condition already exists."""


class QuestionnaireNotDue(WandError):
    """A questionnaire for a condition the participant does not owe now (a condition they have
    not run yet, or one outside their protocol): storing it would block the real one later.

    Attributes:
        participant: the participant's label.
        condition: the condition asked about, as ``"<mode>, feedback shown|removed"``.
        due: the conditions whose questionnaire is due now, in the same words (may be empty).
    """

    def __init__(self, participant: str, condition: str, due: list[str]) -> None:
        self.participant = participant
        self.condition = condition
        self.due = list(due)
        owed = "; ".join(self.due) if self.due else "none"
        super().__init__(
            f"the questionnaire for {condition} is not due for {participant}: its trials are "
            f"not done yet or it is not in their protocol; due now: {owed}"
        )


class SessionStateError(WandError):
    """A command that the session cannot carry out in its current state.

    Attributes:
        state: the session state when the command arrived (None: the refusal does not depend
            on it, and the message names none).
    """

    def __init__(self, message: str, state: str | None) -> None:
        self.state = state
        super().__init__(message if state is None else f"{message} (session state: {state})")


class NotFound(WandError, LookupError):
    """A participant, session or trial that does not exist."""


class StorageError(WandError):
    """The database file cannot be opened or has an unexpected schema."""


class InputError(WandError, RuntimeError):
    """A pose source (tracker, stream) could not start or sent something unusable."""


class ViewFailed(WandError, RuntimeError):
    """The view's drawing thread failed a frame: the participant may no longer see the cubes
    they steer by (the session's fault state, as for a failed input)."""


class LoopFailed(WandError, RuntimeError):
    """The control loop failed outside a tick (its clock, its pacing): the arm is stopped and
    the loop run again, in the session's fault state until the experimenter clears it."""


class InvalidLabel(WandError, ValueError):
    """A participant label that breaks the label rule (:mod:`app.data.text`)."""


class Faulted(WandError):
    """The control loop is in its fault state: the arm is stopped and refuses poses and trials
    until the experimenter clears the fault (``POST /api/fault/clear``).

    Attributes:
        reason: what made the tick fail (exception type and message).
        t: session time of the fault, s.
    """

    def __init__(self, reason: str, t: float) -> None:
        self.reason = reason
        self.t = t
        super().__init__(f"the control loop is in its fault state since t={t:.3f} s: {reason}")


class FaultDrill(WandError, RuntimeError):
    """Raised inside a control tick on the experimenter's request (``POST /api/fault/drill``),
    to check before a session that a failing tick stops the arm and is reported."""


class SourceConflict(WandError):
    """A hand pose from a source other than the active one (one hand source at a time).

    Attributes:
        source: the source that sent the pose.
        active: the source that drives the hand.
    """

    def __init__(self, source: str, active: str) -> None:
        self.source = source
        self.active = active
        super().__init__(
            f"hand source {source!r} refused: {active!r} is the active hand source; the "
            "experimenter switches it (PUT /api/hand-source)"
        )


class RequestTooLarge(WandError):
    """A request body or a batch above the API's limits (refused before it is parsed)."""
