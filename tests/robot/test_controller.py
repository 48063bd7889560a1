"""The controller: stale-command watchdog, emergency stop and re-arm."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from robot import ArmController, ControllerState, ServoConfig, SimulatedArm, load_robot
from robot.errors import InvalidServoConfig, InvalidTarget

DT = 0.002


@pytest.fixture(scope="module")
def robot():
    return load_robot("gen3")


def far_target(robot) -> pin.SE3:
    # Far enough that the arm moves at its caps for the whole test.
    T = robot.forward(robot.q_home)
    return pin.SE3(T.rotation, T.translation + np.array([0.0, 0.6, 0.2]))


def make(robot, lag: float = 0.0):
    sim = SimulatedArm(robot, velocity_lag_s=lag)
    return sim, ArmController(robot, sim)


def advance(sim, controller, t: float, seconds: float, target=None) -> list[ControllerState]:
    states = []
    for _ in range(round(seconds / DT)):
        if target is not None:
            controller.set_desired(target, t)
        states.append(controller.step(t))
        sim.step(DT)
        t += DT
    return states


def speed(state: ControllerState) -> float:
    return float(np.max(np.abs(state.dq)))


def test_holds_still_until_a_desired_pose_arrives(robot) -> None:
    sim, controller = make(robot)
    states = advance(sim, controller, 0.0, 0.5)
    assert all(speed(s) == 0.0 and s.T_base_desired is None for s in states)
    assert not any(s.watchdog_tripped or s.estopped for s in states)
    np.testing.assert_array_equal(sim.read_state().q, robot.q_home)


def test_watchdog_brings_the_arm_to_rest_smoothly(robot) -> None:
    sim, controller = make(robot)
    T = far_target(robot)
    moving = advance(sim, controller, 0.0, 1.0, target=T)
    assert speed(moving[-1]) > 0.3 and not moving[-1].watchdog_tripped
    t_last = moving[-1].t
    after = advance(sim, controller, t_last + DT, 1.5)  # no more desired poses
    first = next(i for i, s in enumerate(after) if s.watchdog_tripped)
    assert after[first].t - t_last > 0.1 - 1e-9 and after[first - 1].t - t_last <= 0.1 + 1e-9
    assert all(s.watchdog_tripped for s in after[first:])
    # Still servoing (near full speed) just before the timeout, then a ramp, not a step.
    assert speed(after[first - 1]) > 0.3
    decel = ServoConfig().stop_deceleration_rps2
    speeds = [speed(s) for s in after[first - 1 :]]
    drops = np.diff(speeds)
    assert np.all(drops <= 1e-12)  # never speeds up
    assert np.all(-drops <= decel * DT * (1 + 1e-9))  # bounded deceleration
    assert speeds[-1] < 1e-9  # at rest
    q_rest = sim.read_state().q
    advance(sim, controller, after[-1].t + DT, 0.2)
    np.testing.assert_allclose(sim.read_state().q, q_rest, atol=1e-12)
    # A fresh desired pose clears the flag and moves the arm again.
    t = after[-1].t + 0.2 + DT
    resumed = advance(sim, controller, t, 0.2, target=T)
    assert not resumed[0].watchdog_tripped
    assert speed(resumed[-1]) > 0.3


def test_emergency_stop_is_immediate_and_holds(robot) -> None:
    sim, controller = make(robot, lag=0.05)
    T = far_target(robot)
    states = advance(sim, controller, 0.0, 0.5, target=T)
    assert np.max(np.abs(sim.read_state().dq)) > 0.2
    controller.emergency_stop()
    assert np.all(sim.read_state().dq == 0.0)  # backend.stop(): zero at once
    q_stop = sim.read_state().q
    t = states[-1].t + DT
    held = advance(sim, controller, t, 0.5, target=T)  # poses keep arriving: refused
    assert all(s.estopped and speed(s) == 0.0 for s in held)
    np.testing.assert_array_equal(sim.read_state().q, q_stop)

    controller.rearm()
    t = held[-1].t + DT
    idle = advance(sim, controller, t, 0.3)  # re-armed, but no new pose yet: no jump
    assert not any(s.estopped for s in idle)
    assert all(s.T_base_desired is None and speed(s) == 0.0 for s in idle)
    np.testing.assert_array_equal(sim.read_state().q, q_stop)
    t = idle[-1].t + DT
    moving = advance(sim, controller, t, 0.3, target=T)
    assert speed(moving[-1]) > 0.2 and not moving[-1].estopped


def test_state_reports_errors_to_the_desired_pose(robot) -> None:
    _sim, controller = make(robot)
    T0 = robot.forward(robot.q_home)
    T = pin.SE3(T0.rotation, T0.translation + np.array([0.0, 0.0, 0.05]))
    controller.set_desired(T, 0.0)
    state = controller.step(0.0)
    assert state.position_error_m == pytest.approx(0.05)
    assert state.angle_error_rad == pytest.approx(0.0, abs=1e-9)
    assert state.T_base_desired is not None
    assert np.allclose(state.T_base_desired.homogeneous, T.homogeneous)
    assert state.scale == 1.0
    with pytest.raises(AttributeError):  # immutable (dataclasses.FrozenInstanceError is one too)
        state.t = 1.0
    assert state.t == 0.0


def test_desired_pose_is_copied(robot) -> None:
    _sim, controller = make(robot)
    T = robot.forward(robot.q_home)
    controller.set_desired(T, 0.0)
    T.translation = np.array([5.0, 5.0, 5.0])
    state = controller.step(0.0)
    assert state.position_error_m < 1e-9


def test_invalid_inputs_are_refused(robot) -> None:
    sim, controller = make(robot)
    bad = pin.SE3.Identity()
    bad.translation = np.array([math.nan, 0.0, 0.0])
    with pytest.raises(InvalidTarget):
        controller.set_desired(bad, 0.0)
    with pytest.raises(InvalidTarget):
        controller.set_desired(np.eye(4), 0.0)
    with pytest.raises(InvalidTarget):
        controller.set_desired(pin.SE3.Identity(), math.inf)
    for value in (math.inf, -math.inf, math.nan):
        for i in range(3):
            bad = pin.SE3.Identity()
            rotation = bad.rotation
            rotation[i, (i + 1) % 3] = value
            bad.rotation = rotation
            with pytest.raises(InvalidTarget):
                controller.set_desired(bad, 0.0)
    assert controller.step(0.0).T_base_desired is None
    # Huge but finite entries are not mistaken for non-finite ones (their sum overflows).
    huge = pin.SE3(np.eye(3), np.array([1.7e308, 1.7e308, 0.0]))
    controller.set_desired(huge, 0.0)
    state = controller.step(0.0)
    assert state.T_base_desired is not None
    # Its error overflows: the servo holds the arm still rather than commanding NaN.
    assert state.scale == 0.0 and np.all(state.dq == 0.0)
    with pytest.raises(InvalidServoConfig):
        ArmController(robot, sim, watchdog_timeout_s=0.0)


def test_rearm_without_estop_changes_nothing_and_states_stay_intact(robot) -> None:
    sim, controller = make(robot)
    T = far_target(robot)
    states = advance(sim, controller, 0.0, 0.3, target=T)
    controller.rearm()  # not engaged: the desired pose stays, the arm keeps moving
    state = controller.step(states[-1].t + DT)
    assert state.T_base_desired is not None and speed(state) > 0.2
    kept = state.dq.copy()
    controller.emergency_stop()
    np.testing.assert_array_equal(state.dq, kept)  # a returned state is never mutated
