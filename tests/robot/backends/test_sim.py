"""The simulated arm integrates what it is told, clamps nothing, and reports the pose."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from robot import SimulatedArm, load_robot
from robot.errors import InvalidConfiguration, InvalidServoConfig


@pytest.fixture(scope="module")
def robot():
    return load_robot("gen3")


def test_starts_at_home_at_rest(robot) -> None:
    state = SimulatedArm(robot).read_state()
    assert state.t == 0.0
    np.testing.assert_array_equal(state.q, robot.q_home)
    np.testing.assert_array_equal(state.dq, np.zeros(7))
    assert np.allclose(state.T_base_ee.homogeneous, robot.forward(robot.q_home).homogeneous)


def test_integrates_constant_velocity(robot) -> None:
    sim = SimulatedArm(robot, q0=np.zeros(7))
    dq = np.linspace(-0.5, 0.5, 7)
    sim.command_joint_velocities(dq)
    for _ in range(1000):
        sim.step(0.001)
    state = sim.read_state()
    assert state.t == pytest.approx(1.0)
    np.testing.assert_allclose(state.q, dq, atol=1e-12)
    np.testing.assert_allclose(state.dq, dq)
    assert np.allclose(state.T_base_ee.homogeneous, robot.forward(dq).homogeneous)


def test_long_step_is_split_into_control_periods(robot) -> None:
    a = SimulatedArm(robot, velocity_lag_s=0.05)
    b = SimulatedArm(robot, velocity_lag_s=0.05)
    for sim in (a, b):
        sim.command_joint_velocities(np.full(7, 0.3))
    a.step(0.1)
    for _ in range(100):
        b.step(0.001)
    np.testing.assert_allclose(a.read_state().q, b.read_state().q, atol=1e-12)


def test_velocity_lag_is_first_order(robot) -> None:
    tau = 0.05
    sim = SimulatedArm(robot, velocity_lag_s=tau)
    sim.command_joint_velocities(np.full(7, 1.0))
    for _ in range(50):
        sim.step(0.001)
    expected = 1.0 - math.exp(-0.05 / tau)
    np.testing.assert_allclose(sim.read_state().dq, expected, rtol=1e-9)


def test_clamps_nothing(robot) -> None:
    # Beyond joint speed caps and position limits: the simulator integrates it as told;
    # respecting limits is the servo's job and the tests check the servo.
    sim = SimulatedArm(robot)
    dq = robot.v_max * 3.0
    sim.command_joint_velocities(dq)
    sim.step(2.0)
    state = sim.read_state()
    np.testing.assert_allclose(state.dq, dq)
    assert state.q[1] > robot.q_upper[1]


def test_rejects_bad_commands_and_keeps_the_previous_one(robot) -> None:
    sim = SimulatedArm(robot)
    sim.command_joint_velocities(np.full(7, 0.1))
    with pytest.raises(InvalidConfiguration):
        sim.command_joint_velocities(np.array([math.nan] + [0.0] * 6))
    with pytest.raises(InvalidConfiguration):
        sim.command_joint_velocities(np.array([math.inf] + [0.0] * 6))
    with pytest.raises(InvalidConfiguration):
        sim.command_joint_velocities(np.zeros(6))
    sim.step(0.01)
    np.testing.assert_allclose(sim.read_state().dq, 0.1)


def test_stop_zeroes_velocity_at_once_even_with_lag(robot) -> None:
    sim = SimulatedArm(robot, velocity_lag_s=0.2)
    sim.command_joint_velocities(np.full(7, 0.5))
    sim.step(0.5)
    sim.stop()
    q = sim.read_state().q
    assert np.all(sim.read_state().dq == 0.0)
    sim.step(0.5)
    np.testing.assert_array_equal(sim.read_state().q, q)


def test_state_arrays_are_copies(robot) -> None:
    sim = SimulatedArm(robot)
    state = sim.read_state()
    state.q[:] = 0.0
    np.testing.assert_array_equal(sim.read_state().q, robot.q_home)


def test_rejects_bad_construction_and_steps(robot) -> None:
    with pytest.raises(InvalidConfiguration):
        SimulatedArm(robot, q0=np.zeros(3))
    with pytest.raises(InvalidServoConfig):
        SimulatedArm(robot, velocity_lag_s=-1.0)
    with pytest.raises(InvalidServoConfig):
        SimulatedArm(robot).step(-0.001)


def test_command_is_kept_as_given_even_if_the_caller_changes_its_array(robot) -> None:
    sim = SimulatedArm(robot, q0=np.zeros(7))
    dq = np.full(7, 0.2)
    sim.command_joint_velocities(dq)
    dq[:] = 5.0  # the caller reuses its buffer: the arm must not see it
    sim.step(0.5)
    state = sim.read_state()
    np.testing.assert_allclose(state.q, 0.1, atol=1e-12)
    np.testing.assert_array_equal(state.dq, 0.2)
    state.dq[:] = 3.0  # nor may a reader change what the arm does
    sim.step(0.5)
    np.testing.assert_allclose(sim.read_state().q, 0.2, atol=1e-12)
    np.testing.assert_array_equal(sim.read_state().dq, 0.2)


def test_a_lag_far_shorter_than_the_period_still_integrates_every_sub_step(robot) -> None:
    # The lag is then complete within each sub-step (its factor rounds to 1): the arm moves at
    # the commanded speed for the whole step, not for one control period of it.
    sim = SimulatedArm(robot, q0=np.zeros(7), velocity_lag_s=1e-6)
    sim.command_joint_velocities(np.full(7, 0.3))
    sim.step(0.1)
    np.testing.assert_allclose(sim.read_state().q, 0.03, rtol=1e-9)
    np.testing.assert_array_equal(sim.read_state().dq, 0.3)


def test_nothing_moves_once_a_stop_from_another_thread_has_returned(robot) -> None:
    # The control thread steps a lagged arm in long steps (many sub-steps each) while an e-stop
    # arrives from another thread: once stop() has returned, no step may integrate anything.
    arm = SimulatedArm(robot, velocity_lag_s=0.002, control_period_s=0.0001)
    arm.command_joint_velocities(np.full(robot.nq, 0.5))
    stepping = threading.Event()
    done = threading.Event()

    def control_thread() -> None:
        while not done.is_set():
            arm.step(0.05)  # 500 sub-steps
            stepping.set()

    thread = threading.Thread(target=control_thread)
    thread.start()
    try:
        assert stepping.wait(5.0)
        for _ in range(20):
            arm.stop()
            q_at_stop = arm.read_state().q
            time.sleep(0.002)
            state = arm.read_state()
            np.testing.assert_array_equal(state.q, q_at_stop)
            assert not state.dq.any()
            arm.command_joint_velocities(np.full(robot.nq, 0.5))
            time.sleep(0.002)
    finally:
        done.set()
        thread.join(5.0)


def test_a_state_read_while_another_thread_steps_is_one_consistent_snapshot(robot) -> None:
    # read_state takes no lock: its time, positions and velocities must still come from the
    # same step (q = t * dq at a constant velocity from zero), whatever the stepping thread does.
    arm = SimulatedArm(robot, q0=np.zeros(robot.nq))
    speed = np.linspace(0.1, 0.7, robot.nq)
    arm.command_joint_velocities(speed)
    done = threading.Event()

    def control_thread() -> None:
        while not done.is_set():
            arm.step(0.001)

    thread = threading.Thread(target=control_thread)
    thread.start()
    try:
        times = set()
        for _ in range(3000):
            state = arm.read_state()
            times.add(state.t)
            np.testing.assert_allclose(state.q, state.t * speed, rtol=1e-9, atol=1e-15)
            np.testing.assert_array_equal(state.dq, speed if state.t else 0.0 * speed)
    finally:
        done.set()
        thread.join(5.0)
    assert len(times) > 10  # the reads did overlap the steps


def test_integration_matches_positions_plus_dt_times_velocity(robot) -> None:
    q0 = robot.q_home.copy()
    arm = SimulatedArm(robot, q0=q0)
    dq = np.array([0.3, -0.2, 0.1, 0.5, -0.4, 0.2, 0.05])
    arm.command_joint_velocities(dq)
    arm.step(0.004)
    np.testing.assert_allclose(arm.read_state().q, q0 + 0.004 * dq, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(q0, robot.q_home)  # the initial array was not written
