"""The ROS 2 backend against a fake rosbridge server (tests/fakes/rosbridge.py: rosbridge v2 JSON
over a WebSocket on 127.0.0.1) that checks MoveIt Servo's input and plays joint states back."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from robot import BackendFault, BackendUnavailable, InvalidServoConfig, RobotBackend, load_robot
from robot.backends.ros import INSTALL_HINT, RosConfig, RosServoArm, load_roslibpy
from tests.conftest import free_port, wait_for
from tests.fakes.rosbridge import FakeRosbridge

TWIST_TOPIC = "/servo_node/delta_twist_cmds"
POSE_TOPIC = "/servo_node/pose_target_cmds"
JOINT_TOPIC = "/servo_node/delta_joint_cmds"


@pytest.fixture
def gen3() -> Any:
    return load_robot("gen3")


@pytest.fixture
def bridge(gen3: Any) -> Iterator[FakeRosbridge]:
    server = FakeRosbridge(gen3).start()
    yield server
    server.stop()


def _arm(gen3: Any, bridge: FakeRosbridge, **kw: Any) -> RosServoArm:
    return RosServoArm(gen3, RosConfig(port=bridge.port, **kw))


def _jacobian(gen3: Any, q: np.ndarray) -> np.ndarray:
    return pin.computeFrameJacobian(gen3.model, gen3.new_data(), q, gen3.ee_frame_id, pin.LOCAL)


def _vec(part: dict[str, float]) -> np.ndarray:
    return np.array([part[a] for a in "xyz"])


def test_missing_roslibpy_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "roslibpy", None)
    with pytest.raises(BackendUnavailable) as info:
        load_roslibpy()
    assert str(info.value).startswith(INSTALL_HINT) and "\n" not in str(info.value)


def test_twist_in_the_base_frame_streamed_with_fresh_stamps(
    gen3: Any, bridge: FakeRosbridge
) -> None:
    arm = _arm(gen3, bridge, rate_hz=50.0)
    try:
        assert isinstance(arm, RobotBackend)
        assert bridge.advertised == {TWIST_TOPIC: "geometry_msgs/msg/TwistStamped"}
        assert bridge.subscribed == {"/joint_states": "sensor_msgs/msg/JointState"}
        state = arm.read_state()
        # The joint state names a gripper joint first: matched by name, not by position.
        np.testing.assert_allclose(state.q, gen3.q_home, atol=1e-12)
        dq = np.array([0.1, 0.05, 0.0, -0.1, 0.0, 0.1, 0.0])
        expected = _jacobian(gen3, state.q).dot(dq)
        R = state.T_base_ee.rotation
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.6:  # the controller's 1 kHz, roughly
            arm.command_joint_velocities(dq)
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        messages = bridge.command_messages(TWIST_TOPIC)
        assert bridge.problems == []  # types, frame ids, stamps fresh and increasing
        assert 10 <= len(messages) <= 50.0 * elapsed + 2
        assert 0.0 < bridge.typical_gap_s() < 0.1  # faster than Servo's incoming timeout
        first = messages[0].msg
        assert first["header"]["frame_id"] == "base_link"
        np.testing.assert_allclose(_vec(first["twist"]["linear"]), R.dot(expected[:3]), atol=1e-3)
        np.testing.assert_allclose(_vec(first["twist"]["angular"]), R.dot(expected[3:]), atol=1e-3)
        # The arm behind the bridge followed: the effector moved along the commanded twist.
        moved = arm.read_state().T_base_ee.translation - state.T_base_ee.translation
        direction = R.dot(expected[:3])
        assert np.dot(moved, direction) / np.linalg.norm(moved) / np.linalg.norm(direction) > 0.95
    finally:
        arm.close()


def test_twist_in_the_effector_frame(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge, twist_frame="effector", effector_frame_id="end_effector_link")
    try:
        q = arm.read_state().q
        dq = np.array([0.0, 0.1, 0.0, 0.1, 0.0, 0.0, 0.2])
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) >= 1, 5.0)
        msg = bridge.command_messages(TWIST_TOPIC)[0].msg
        assert msg["header"]["frame_id"] == "end_effector_link"
        expected = _jacobian(gen3, q).dot(dq)
        np.testing.assert_allclose(_vec(msg["twist"]["linear"]), expected[:3], atol=1e-3)
        np.testing.assert_allclose(_vec(msg["twist"]["angular"]), expected[3:], atol=1e-3)
        assert bridge.problems == []
    finally:
        arm.close()


def test_pose_target_leads_the_arm_along_the_servos_twist(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge, command="pose", pose_lead_s=0.1)
    try:
        assert bridge.advertised == {POSE_TOPIC: "geometry_msgs/msg/PoseStamped"}
        state = arm.read_state()
        dq = np.array([0.0, 0.2, 0.0, 0.2, 0.0, 0.0, 0.0])
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(bridge.command_messages(POSE_TOPIC)) >= 1, 5.0)
        msg = bridge.command_messages(POSE_TOPIC)[0].msg
        assert msg["header"]["frame_id"] == "base_link"
        twist = _jacobian(gen3, state.q).dot(dq)
        T_expected = state.T_base_ee * pin.exp6(pin.Motion(twist * 0.1))
        p, o = msg["pose"]["position"], msg["pose"]["orientation"]
        np.testing.assert_allclose(_vec(p), T_expected.translation, atol=2e-3)
        quat = pin.Quaternion(o["w"], o["x"], o["y"], o["z"])
        assert abs(abs(quat.dot(pin.Quaternion(T_expected.rotation))) - 1.0) < 1e-4
        for _ in range(200):
            arm.command_joint_velocities(dq)
            time.sleep(0.002)
        moved = arm.read_state().T_base_ee.translation - state.T_base_ee.translation
        assert np.dot(moved, T_expected.translation - state.T_base_ee.translation) > 0.0
        assert bridge.problems == []
    finally:
        arm.close()


def test_watchdog_halts_servo_and_then_publishes_nothing(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge, command_timeout_s=0.1)
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: arm.status()["watchdog_stops"] == 1, 5.0)
        assert wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) >= 2, 5.0)
        time.sleep(0.2)  # the few stop messages are out
        messages = bridge.command_messages(TWIST_TOPIC)
        last = messages[-1].msg["twist"]
        assert np.all(_vec(last["linear"]) == 0.0) and np.all(_vec(last["angular"]) == 0.0)
        n = len(messages)
        assert not wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) > n, 0.3)
        assert bridge.problems == []
    finally:
        arm.close()


def test_stop_publishes_a_zero_twist_before_returning(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge, command_timeout_s=5.0)
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) >= 1, 5.0)
        seen = len(bridge.command_messages(TWIST_TOPIC))
        arm.stop()
        returned = time.time()  # the arm's clock for its stamps

        def zeros() -> list[Any]:
            after = bridge.command_messages(TWIST_TOPIC)[seen:]
            return [m for m in after if not FakeRosbridge._moving(m.msg)]

        assert wait_for(lambda: bool(zeros()), 5.0)
        # The first zero twist was published (stamped) before stop returned: by stop itself,
        # as the stream's own messages (which may come in between, at its rate) carry the
        # command, zero only once stop has set it, under the lock stop holds while publishing.
        first = zeros()[0].msg["header"]["stamp"]
        assert first["sec"] + first["nanosec"] * 1e-9 <= returned
        assert wait_for(
            lambda: not FakeRosbridge._moving(bridge.command_messages(TWIST_TOPIC)[-1].msg), 5.0
        )
    finally:
        arm.close()


def test_no_joint_states_is_a_clear_start_error(gen3: Any) -> None:
    server = FakeRosbridge(gen3, play_joint_states=False).start()
    try:
        with pytest.raises(BackendUnavailable, match="/joint_states"):
            RosServoArm(gen3, RosConfig(port=server.port, connect_timeout_s=0.5))
    finally:
        server.stop()


def test_joint_states_of_another_arm_are_not_taken(gen3: Any) -> None:
    server = FakeRosbridge(gen3, joint_names=[f"j{i}" for i in range(7)]).start()
    try:
        with pytest.raises(BackendUnavailable, match="joint_1"):
            RosServoArm(gen3, RosConfig(port=server.port, connect_timeout_s=0.5))
        # With the prefix the setup uses, they are.
        prefixed = FakeRosbridge(gen3, joint_names=[f"left_joint_{i}" for i in range(1, 8)])
        prefixed.start()
        try:
            arm = RosServoArm(gen3, RosConfig(port=prefixed.port, joint_prefix="left_"))
            arm.close()
        finally:
            prefixed.stop()
    finally:
        server.stop()


def test_no_rosbridge_is_a_clear_start_error(gen3: Any) -> None:
    port = free_port()
    with pytest.raises(BackendUnavailable, match=f"ws://127.0.0.1:{port}"):
        RosServoArm(gen3, RosConfig(port=port, connect_timeout_s=0.5))


def test_a_lost_connection_is_a_backend_fault(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge)
    try:
        bridge.drop_clients()
        assert wait_for(lambda: arm.status()["faults"] >= 1, 5.0)
        with pytest.raises(BackendFault, match="rosbridge"):
            arm.read_state()
    finally:
        arm.close()


def test_the_stream_must_beat_servos_incoming_timeout() -> None:
    with pytest.raises(InvalidServoConfig, match=r"0\.1 s"):
        RosConfig(rate_hz=10.0)
    with pytest.raises(InvalidServoConfig, match="at least 20"):  # one late message halts it
        RosConfig(rate_hz=11.0)
    assert RosConfig(rate_hz=20.0).rate_hz == 20.0
    with pytest.raises(InvalidServoConfig):
        RosConfig(twist_topic="relative/topic")


def test_close_halts_servo_and_leaves_the_topics(gen3: Any, bridge: FakeRosbridge) -> None:
    arm = _arm(gen3, bridge, command_timeout_s=5.0)
    for _ in range(10):
        arm.command_joint_velocities(np.full(7, 0.1))
        time.sleep(0.02)
    n = len(bridge.command_messages(TWIST_TOPIC))
    arm.close()
    arm.close()  # idempotent
    assert wait_for(lambda: "unadvertise" in bridge.ops, 5.0)
    after = bridge.command_messages(TWIST_TOPIC)[n:]
    assert after and not any(FakeRosbridge._moving(m.msg) for m in after)
    assert "unsubscribe" in bridge.ops and bridge.problems == []
    time.sleep(0.2)
    assert len(bridge.command_messages(TWIST_TOPIC)) == n + len(after)  # nothing after it


def test_joint_states_that_stop_coming_are_a_fault_and_no_moving_command_follows(
    gen3: Any, bridge: FakeRosbridge
) -> None:
    """rosbridge stays connected but the joint states stop: the servo would command from a
    frozen q. The backend stops MoveIt Servo (a zero twist), raises the fault, and publishes
    no moving command while they stay stale, even as the controller keeps commanding."""
    arm = _arm(gen3, bridge, command_timeout_s=5.0)
    dq = np.full(7, 0.05)
    try:
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) >= 2, 5.0)
        bridge.joint_states_paused = True
        seen = len(bridge.command_messages(TWIST_TOPIC))
        faulted = False
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not faulted:
            arm.command_joint_velocities(dq)  # the control loop, not yet told
            time.sleep(0.002)
            try:
                arm.read_state()
            except BackendFault as exc:
                faulted = True
                assert "/joint_states" in str(exc) and "stopped" in str(exc)
        assert faulted, "no fault while the joint states were stale"
        # The controller keeps commanding from the frozen q a while longer.
        for _ in range(100):
            arm.command_joint_velocities(dq)
            time.sleep(0.002)
        after = bridge.command_messages(TWIST_TOPIC)[seen:]
        first_zero = next(i for i, m in enumerate(after) if not FakeRosbridge._moving(m.msg))
        assert not any(FakeRosbridge._moving(m.msg) for m in after[first_zero:])
        assert arm.status()["stale_stops"] >= 1
        # Fresh joint states again: the next command moves the arm.
        bridge.joint_states_paused = False
        n = len(bridge.command_messages(TWIST_TOPIC))

        def moving_again() -> bool:
            arm.command_joint_velocities(dq)
            return any(
                FakeRosbridge._moving(m.msg) for m in bridge.command_messages(TWIST_TOPIC)[n:]
            )

        assert wait_for(moving_again, 5.0)
        assert bridge.problems == []
    finally:
        arm.close()


def test_stale_joint_states_in_pose_mode_publish_no_pose(gen3: Any, bridge: FakeRosbridge) -> None:
    """In pose mode the stop is the pose the arm is at; with stale joint states that pose is
    unknown (the last one read would move the arm back): nothing is published, Servo halts on
    its own incoming timeout."""
    arm = _arm(gen3, bridge, command="pose", command_timeout_s=5.0)
    dq = np.full(7, 0.05)
    try:
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(bridge.command_messages(POSE_TOPIC)) >= 2, 5.0)
        bridge.joint_states_paused = True
        assert wait_for(lambda: arm.status()["stale_stops"] >= 1, 3.0)
        # Counted where they are published: one sent just before may still be on its way.
        n = arm.status()["published"]
        for _ in range(100):
            arm.command_joint_velocities(dq)
            time.sleep(0.002)
        arm.stop()
        assert arm.status()["published"] == n
        with pytest.raises(BackendFault, match="joint state"):
            arm.read_state()
    finally:
        arm.close()


@pytest.mark.parametrize("offset_s", [2.0, -3.0])
def test_commands_are_stamped_in_the_ros_sides_time(gen3: Any, offset_s: float) -> None:
    """The ROS side's clock is 2 s ahead of this machine's (or 3 s behind: another machine, a
    simulation's time): the commands carry stamps in its time, which Servo's timeout compares
    with its own clock (stamped with this machine's, Servo would hold the last command for 2.1 s
    after a crash, or take every command as stale)."""
    bridge = FakeRosbridge(gen3, clock_offset_s=offset_s).start()
    try:
        arm = _arm(gen3, bridge, command_timeout_s=5.0)
        try:
            for _ in range(30):
                arm.command_joint_velocities(np.full(7, 0.05))
                time.sleep(0.01)
            assert wait_for(lambda: len(bridge.command_messages(TWIST_TOPIC)) >= 5, 5.0)
            offset = arm.status()["ros_clock_offset_s"]
            assert offset is not None and abs(offset - offset_s) < 0.25
        finally:
            arm.close()
        assert bridge.problems == []  # every stamp within the fake's 0.5 s of its ROS time
    finally:
        bridge.stop()


def test_joint_mode_streams_the_servos_joint_velocities_as_they_are(
    gen3: Any, bridge: FakeRosbridge
) -> None:
    """JointJog on Servo's delta-joint input: the joint velocities this project's servo chose
    (rad/s, by joint name), so the redundant axis moves as the collision envelope and the joint
    limits' margins were computed for (from a twist, Servo's own IK chooses it); the stop is
    zero velocities."""
    arm = _arm(gen3, bridge, command="joint", command_timeout_s=5.0)
    dq = np.array([0.05, -0.04, 0.03, 0.02, -0.01, 0.06, -0.02])
    try:
        q0 = bridge.q.copy()
        for _ in range(40):
            arm.command_joint_velocities(dq)
            time.sleep(0.01)
        sent = bridge.command_messages(JOINT_TOPIC)
        assert len(sent) >= 5 and bridge.advertised[JOINT_TOPIC] == "control_msgs/msg/JointJog"
        assert sent[-1].msg["joint_names"] == arm.joint_names
        np.testing.assert_allclose(sent[-1].msg["velocities"], dq)
        moved = bridge.q - q0
        assert np.dot(moved, dq) / (np.linalg.norm(moved) * np.linalg.norm(dq)) > 0.999
        arm.stop()
        n = len(bridge.command_messages(JOINT_TOPIC))
        assert wait_for(lambda: len(bridge.command_messages(JOINT_TOPIC)) > n, 2.0)
        sent = bridge.command_messages(JOINT_TOPIC)
        first_zero = next(i for i, m in enumerate(sent) if not FakeRosbridge._moving(m.msg))
        assert not any(FakeRosbridge._moving(m.msg) for m in sent[first_zero:])  # the stop on
        assert bridge.problems == []
    finally:
        arm.close()


def test_stale_joint_states_while_nothing_is_commanded_are_no_fault_until_a_command(
    gen3: Any, bridge: FakeRosbridge
) -> None:
    """serve's start-up computes for a second before its control loop commands: joint states
    delayed past the timeout then must not fault an arm that nothing moves. The first command
    while they are still stale stops the arm and is the fault."""
    arm = _arm(gen3, bridge)
    try:
        bridge.joint_states_paused = True
        time.sleep(0.5)  # over twice the 0.2 s timeout, nothing commanded
        arm.read_state()  # no fault
        arm.command_joint_velocities(np.full(7, 0.05))
        with pytest.raises(BackendFault, match="joint state"):
            assert wait_for(lambda: arm.read_state() is None, 3.0)
        assert not any(FakeRosbridge._moving(m.msg) for m in bridge.command_messages(TWIST_TOPIC))
    finally:
        arm.close()
