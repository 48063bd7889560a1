"""The backend contract: state snapshot and the Protocol a real arm driver implements."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from robot import RobotBackend, RobotState, SimulatedArm, load_robot


def test_robot_state_is_frozen() -> None:
    state = RobotState(0.0, np.zeros(7), np.zeros(7), pin.SE3.Identity())
    with pytest.raises(AttributeError):  # immutable (dataclasses.FrozenInstanceError is one too)
        state.t = 1.0  # type: ignore[misc]
    with pytest.raises(AttributeError):
        state.extra = 1.0  # type: ignore[attr-defined]
    assert state.t == 0.0


def test_simulated_arm_implements_the_protocol() -> None:
    assert isinstance(SimulatedArm(load_robot("gen3")), RobotBackend)


def test_an_object_without_stop_is_not_a_backend() -> None:
    class Incomplete:
        def read_state(self) -> RobotState:
            raise NotImplementedError

        def command_joint_velocities(self, dq: np.ndarray) -> None:
            pass

    assert not isinstance(Incomplete(), RobotBackend)
