"""Fake: see kortex_api._fake."""

from kortex_api._fake import (
    CARTESIAN_REFERENCE_FRAME_BASE,
    CARTESIAN_REFERENCE_FRAME_MIXED,
    CARTESIAN_REFERENCE_FRAME_TOOL,
    LOW_LEVEL_SERVOING,
    SINGLE_LEVEL_SERVOING,
    JointSpeed,
    JointSpeeds,
    ServoingModeInformation,
    Twist,
    TwistCommand,
)

__all__ = [
    "CARTESIAN_REFERENCE_FRAME_BASE",
    "CARTESIAN_REFERENCE_FRAME_MIXED",
    "CARTESIAN_REFERENCE_FRAME_TOOL",
    "LOW_LEVEL_SERVOING",
    "SINGLE_LEVEL_SERVOING",
    "JointSpeed",
    "JointSpeeds",
    "ServoingModeInformation",
    "Twist",
    "TwistCommand",
]
