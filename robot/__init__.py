"""Robot side of wand-teleop: models, the resolved-rate servo, backends and the controller.

Knows nothing of the web, the experiment or storage.
"""

from __future__ import annotations

from robot.backends import RobotBackend, RobotState, SimulatedArm
from robot.controller import ArmController, ControllerState
from robot.errors import (
    BackendFault,
    BackendUnavailable,
    FrameNotFound,
    InvalidConfiguration,
    InvalidServoConfig,
    InvalidTarget,
    RobotDataMissing,
    RobotError,
    UnknownRobot,
)
from robot.model import ROBOT_NAMES, LinkVisual, RobotModel, load_robot
from robot.servo import ResolvedRateServo, ServoCommand, ServoConfig

__all__ = [
    "ROBOT_NAMES",
    "ArmController",
    "BackendFault",
    "BackendUnavailable",
    "ControllerState",
    "FrameNotFound",
    "InvalidConfiguration",
    "InvalidServoConfig",
    "InvalidTarget",
    "LinkVisual",
    "ResolvedRateServo",
    "RobotBackend",
    "RobotDataMissing",
    "RobotError",
    "RobotModel",
    "RobotState",
    "ServoCommand",
    "ServoConfig",
    "SimulatedArm",
    "UnknownRobot",
    "load_robot",
]
