"""Property: hostile hand streams (NaN, inf, 1e308, 1e-308 quaternions, jumps, gaps, bursts)
thrown at the edge (frames + HandInput) and a session on the simulated Gen3, in simulated time.

The loop stays alive and never faults, no joint speed or Cartesian cap is exceeded, the desired
effector never leaves the workspace, and a refused pose moves nothing: the arm's trajectory is
bit for bit the one of a twin session that only ever received the poses the edge accepted.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.errors import InvalidPose, WandError
from app.experiment.frames import position_wxyz_from_se3, se3_from_position_wxyz
from app.experiment.loop import ControlLoop
from app.experiment.protocol import Protocol
from app.experiment.registration import FrameRegistry
from app.experiment.session import Session, SessionConfig, SessionState
from app.experiment.targets import solve_ik
from app.inputs.hand import HandInput
from robot.backends.sim import SimulatedArm

DT = 0.001


class RecordingArm(SimulatedArm):
    """The simulated Gen3, keeping every joint velocity command."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands: list[np.ndarray] = []

    def command_joint_velocities(self, dq: Any) -> None:
        self.commands.append(np.array(dq, dtype=np.float64))
        super().command_joint_velocities(dq)


class Rig:
    """Edge + session + arm + loop in simulated time; faults are latched as under serve."""

    def __init__(self, robot: Any, layout: Any, q0: Any) -> None:
        self.robot = robot
        self.arm = RecordingArm(robot, q0=q0, control_period_s=DT)
        self.session = Session(
            robot, self.arm, layout, Protocol.for_participant(0), SessionConfig(n_targets=4)
        )
        self.faults: list[Exception] = []

        def on_fault(exc: Exception, t: float) -> None:
            self.faults.append(exc)
            self.arm.stop()
            self.session.enter_fault(repr(exc), t)

        self.loop = ControlLoop(self.session, self.arm, DT, on_fault=on_fault)
        self.hand = HandInput(
            FrameRegistry(),
            self.session.submit_hand_pose,
            lambda: self.loop.t,
            T_world_start_hand=layout.T_world_hand_start,
        )
        self.twists: list[np.ndarray] = []

    def send(self, position: list[float], wxyz: list[float]) -> bool:
        """The edge: conversion and checks, as the API does. Whether the pose was accepted."""
        try:
            T = se3_from_position_wxyz(position, wxyz)
            self.hand.submit_stream([("world", T, 0.0)])
        except InvalidPose:
            return False
        return True

    def run(self, n: int) -> None:
        for _ in range(n):
            self.loop.step_n(1)
            cmd = self.session.controller.last_command
            if cmd is not None:
                self.twists.append(np.array(cmd.twist))


def _start_trial(rig: Rig, layout: Any) -> None:
    p, q = position_wxyz_from_se3(layout.T_world_hand_start)
    assert rig.send(p.tolist(), q.tolist())
    rig.session.start_trial(force=True)
    rig.run(2)
    assert rig.session.state is SessionState.TARGET_ACTIVE


huge = st.sampled_from([1e308, -1e308, 5e307, 1e200, math.inf, -math.inf, math.nan, 100.0])
kinds = st.sampled_from(
    ["move", "move", "move", "jump", "far", "nan_quat", "tiny_quat", "inf_quat", "denormal"]
)
event = st.tuples(
    kinds,
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    huge,
    st.integers(0, 80),  # gap before the event, ticks (0.1 s trips the watchdog)
    st.integers(1, 4),  # burst: poses sent back to back
)


def _pose_of(kind: str, u: tuple[float, ...], big: float, start: pin.SE3, k: int) -> Any:
    p, q = position_wxyz_from_se3(start)
    p = p.copy()
    q = q.tolist()
    if kind == "move":  # a hand moving a few cm around the start
        p = p + 0.06 * np.array(u[:3]) + 0.002 * k
    elif kind == "jump":  # 10-50 cm away at once
        p = p + 0.5 * np.array(u[:3]) + np.array([0.1, 0.0, 0.0])
    elif kind == "far":
        p = p + np.array([big, 0.0, 0.0]) * (1.0 if u[0] >= 0 else -1.0)
    elif kind == "nan_quat":
        q = [big, 0.0, 0.0, 0.0]
    elif kind == "tiny_quat":
        q = [1e-308, 1e-308, 0.0, 0.0]
    elif kind == "inf_quat":
        q = [1.0, big, 0.0, 0.0]
    elif kind == "denormal":  # a unit quaternion with sub-normal parts: valid
        q = [1.0, 5e-324, -1e-308, 0.0]
    return p.tolist(), q


@pytest.fixture(scope="module")
def q_start(robot: Any, layout: Any) -> Any:
    ik = solve_ik(robot, layout.T_base_effector_start, robot.q_home)
    assert ik.converged
    return ik.q


@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(event, min_size=1, max_size=14))
def test_hostile_streams_never_crash_exceed_a_cap_or_move_on_a_refused_pose(
    robot: Any, layout: Any, q_start: Any, stream: list[Any]
) -> None:
    hostile, twin = Rig(robot, layout, q_start), Rig(robot, layout, q_start)
    _start_trial(hostile, layout)
    _start_trial(twin, layout)
    refused = 0
    for k, (kind, u, big, gap, burst) in enumerate(stream):
        hostile.run(gap)
        twin.run(gap)
        for _ in range(burst):
            position, wxyz = _pose_of(kind, u, big, layout.T_world_hand_start, k)
            before = hostile.session.snapshot()
            if hostile.send(position, wxyz):
                assert twin.send(position, wxyz)
            else:
                refused += 1
                after = hostile.session.snapshot()
                # Nothing changed: not the hand, not the desired effector.
                assert after.T_world_hand is not None and before.T_world_hand is not None
                assert after.T_world_hand.isApprox(before.T_world_hand, 0.0)
                if before.T_world_desired is not None:
                    assert after.T_world_desired.isApprox(before.T_world_desired, 0.0)
        hostile.run(3)
        twin.run(3)
    hostile.run(50)
    twin.run(50)
    # Alive: the loop ticked to the end without a fault and the session still runs the trial.
    assert hostile.faults == [] and hostile.loop.faulted_ticks == 0
    assert hostile.session.fault is None
    assert hostile.session.state in (SessionState.TARGET_ACTIVE, SessionState.IN_TOLERANCE)
    # A refused pose moved nothing: the same commands as the twin that never saw them.
    assert len(hostile.arm.commands) == len(twin.arm.commands)
    for a, b in zip(hostile.arm.commands, twin.arm.commands, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(hostile.arm.read_state().q, twin.arm.read_state().q)
    # No cap exceeded: joint speeds and the effector's linear and angular speed.
    v_max = np.asarray(robot.v_max)
    for dq in hostile.arm.commands:
        assert np.all(np.isfinite(dq))
        assert np.all(np.abs(dq) <= v_max * (1 + 1e-9))
    for twist in hostile.twists:
        assert np.linalg.norm(twist[:3]) <= robot.max_linear_speed_mps * (1 + 1e-9)
        assert np.linalg.norm(twist[3:]) <= robot.max_angular_speed_rps * (1 + 1e-9)
    # The desired effector stayed inside the workspace box, above the table.
    desired = hostile.session.snapshot().T_world_desired
    assert desired is not None and layout.box.contains(desired.translation)


def test_a_tick_that_raises_latches_the_fault_and_the_loop_lives_on(
    robot: Any, layout: Any, q_start: Any
) -> None:
    """A failure inside the tick (here: the recorder's database write) stops the arm, the loop
    keeps ticking in the fault state, poses and trials are refused until the fault is cleared."""
    rig = Rig(robot, layout, q_start)

    class FailingRecorder:
        def __init__(self) -> None:
            self.fail = False
            self.events: list[str] = []

        def __getattr__(self, name: str) -> Any:
            def call(*args: Any, **kwargs: Any) -> int:
                if name == "event":
                    self.events.append(args[3])
                elif self.fail:
                    raise OSError("disk full")
                return 1

            return call

    recorder = FailingRecorder()
    rig.session.recorder = recorder
    rig.session.session_id = 1
    _start_trial(rig, layout)
    p, q = position_wxyz_from_se3(layout.T_world_hand_start * pin.SE3(np.eye(3), np.ones(3) * 0.03))
    assert rig.send(p.tolist(), q.tolist())
    rig.run(20)
    assert np.any(np.abs(rig.arm.read_state().dq) > 0)  # the arm is moving towards the hand
    recorder.fail = True
    rig.run(30)  # the next sample raises inside the tick
    assert len(rig.faults) == 1 and isinstance(rig.faults[0], OSError)
    fault = rig.session.fault
    assert fault is not None and "disk full" in fault.reason
    assert np.all(rig.arm.read_state().dq == 0)  # stopped: zero velocity
    n_commands = len(rig.arm.commands)
    t_before = rig.loop.t
    rig.run(100)
    assert rig.loop.t > t_before and rig.loop.faulted_ticks == 1  # alive, no new failure
    assert len(rig.arm.commands) == n_commands  # no velocity commanded in the fault state
    assert np.all(rig.arm.read_state().dq == 0)
    snap = rig.session.snapshot()
    assert snap.state is SessionState.IDLE and snap.fault is not None
    with pytest.raises(WandError, match="fault state"):
        rig.send(p.tolist(), q.tolist())
    with pytest.raises(WandError, match="fault state"):
        rig.session.start_trial()
    recorder.fail = False
    rig.session.clear_fault()
    assert rig.session.fault is None and "fault" in recorder.events
    assert recorder.events[-1] == "fault_cleared"
    q_rest = rig.arm.read_state().q.copy()
    rig.run(100)
    assert np.allclose(rig.arm.read_state().q, q_rest, atol=1e-6)  # holds where it stopped
    assert rig.send(p.tolist(), q.tolist())
    rig.session.start_trial(force=True)  # the protocol kept its place: trial 1 again
    rig.run(2)
    assert rig.session.snapshot().trial_number == 1
