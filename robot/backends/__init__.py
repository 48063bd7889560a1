"""Arm backends behind the one :class:`RobotBackend` protocol (``base``).

``sim``: the simulated arm, the default; a real arm's driver sits beside it.
"""

from __future__ import annotations

from robot.backends.base import RobotBackend, RobotState
from robot.backends.sim import SimulatedArm

__all__ = ["RobotBackend", "RobotState", "SimulatedArm"]
