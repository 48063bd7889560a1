"""Exceptions of the robot package.

One base class, :class:`RobotError`; each subclass carries what went wrong so that a person can
act on the message (which robots exist, which frames exist, which value was wrong).
"""

from __future__ import annotations


class RobotError(Exception):
    """Base class of every error raised by the ``robot`` package."""


class UnknownRobot(RobotError, KeyError):
    """``load_robot`` was asked for a robot it does not know.

    Attributes:
        name: the name that was asked for.
        known: the robot names that exist.
    """

    def __init__(self, name: str, known: tuple[str, ...] | list[str]) -> None:
        self.name = name
        self.known = tuple(known)
        super().__init__(f"unknown robot {name!r}; known robots: {', '.join(self.known)}")

    def __str__(self) -> str:
        # KeyError.__str__ would quote the whole message; show it as written.
        return str(self.args[0])


class FrameNotFound(RobotError, KeyError):
    """A frame name that the robot model does not have.

    Attributes:
        frame: the frame that was asked for.
        known: the frames of the model.
    """

    def __init__(self, frame: str, known: list[str]) -> None:
        self.frame = frame
        self.known = sorted(known)
        super().__init__(f"frame {frame!r} not in the model; frames: {', '.join(self.known)}")

    def __str__(self) -> str:
        return str(self.args[0])


class RobotDataMissing(RobotError, FileNotFoundError):
    """A robot description file could not be found (e.g. example-robot-data not installed)."""


class InvalidConfiguration(RobotError, ValueError):
    """A joint configuration or velocity with the wrong shape or a non-finite value."""


class InvalidTarget(RobotError, ValueError):
    """A desired effector pose that cannot be used (not an SE3, or NaN/inf entries)."""


class InvalidServoConfig(RobotError, ValueError):
    """A servo or controller parameter out of its valid range."""


class BackendUnavailable(RobotError):
    """A robot backend cannot be used: its optional package is missing, or the arm (or the
    bridge to it) cannot be reached or refused to start. The message says what to do."""


class BackendFault(RobotError):
    """A running backend failed: the arm refused a command, the connection was lost, or the
    arm reports a fault. Raised in the control thread, where it becomes the fault state."""
