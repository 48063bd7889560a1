"""The interface between the controller and an arm, simulated or real.

A backend reports the arm's state (:class:`RobotState`) and takes joint velocity commands. The
simulated arm (:class:`robot.backends.sim.SimulatedArm`) is the first implementation; a real
arm's driver sits beside it in ``robot/backends/`` and implements the same three methods.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import pinocchio as pin

__all__ = ["RobotBackend", "RobotState"]

Vector = npt.NDArray[np.float64]


class RobotState(NamedTuple):
    """A snapshot of the arm.

    Attributes:
        t: time of the snapshot on the backend's clock, s.
        q: joint positions, rad.
        dq: joint velocities, rad/s.
        T_base_ee: pose of the model's effector frame (``RobotModel.ee_frame``) in the base
            frame at ``q``. The controller's servo takes its pose error from it (and its
            Jacobian from ``q``), so a real arm's driver must report this same frame.
    """

    t: float
    q: Vector
    dq: Vector
    T_base_ee: pin.SE3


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
