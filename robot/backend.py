"""The interface between the controller and an arm, simulated or real.

A backend reports the arm's state and takes joint velocity commands. The simulated arm
(:class:`robot.sim.SimulatedArm`) is the first implementation; a real arm driver implements the
same three methods.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from robot.state import RobotState

__all__ = ["RobotBackend", "RobotState"]

Vector = npt.NDArray[np.float64]


@runtime_checkable
class RobotBackend(Protocol):
    """What the controller needs from an arm."""

    def read_state(self) -> RobotState:
        """Return the arm's current state (arrays are copies the caller may keep)."""
        ...

    def command_joint_velocities(self, dq: Vector) -> None:
        """Command joint velocities, rad/s, held until the next command.

        Raises:
            robot.errors.InvalidConfiguration: wrong length or a non-finite entry.
        """
        ...

    def stop(self) -> None:
        """Stop the arm now (joint velocities zero at once), as for an emergency stop."""
        ...
