"""The loader: every arm loads with limits, a home pose, caps and visuals."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import trimesh

from robot import ROBOT_NAMES, LinkVisual, load_robot
from robot.errors import FrameNotFound, InvalidConfiguration, RobotError, UnknownRobot


@pytest.fixture(scope="module", params=ROBOT_NAMES)
def robot(request):
    return load_robot(request.param)


def test_three_robots_are_known() -> None:
    assert set(ROBOT_NAMES) >= {"gen3", "panda", "ur5"}


def test_each_robot_loads_consistently(robot) -> None:
    nq = robot.nq
    assert robot.model.nq == robot.model.nv == nq
    assert nq == (6 if robot.name == "ur5" else 7)  # the Panda's fingers are locked
    for arr in (robot.q_lower, robot.q_upper, robot.v_max, robot.q_home):
        assert arr.shape == (nq,)
    assert np.all(robot.q_lower < robot.q_upper)
    assert np.all(robot.v_max > 0) and np.all(np.isfinite(robot.v_max))
    assert np.all(robot.q_home >= robot.q_lower) and np.all(robot.q_home <= robot.q_upper)
    assert robot.max_linear_speed_mps > 0 and robot.max_angular_speed_rps > 0
    assert robot.model.frames[robot.ee_frame_id].name == robot.ee_frame


def test_urdf_velocity_limits_become_the_joint_speed_caps() -> None:
    panda, ur5 = load_robot("panda"), load_robot("ur5")
    np.testing.assert_allclose(panda.v_max, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_allclose(ur5.v_max, [3.15] * 3 + [3.2] * 3)
    assert panda.ee_frame == "panda_hand_tcp" and ur5.ee_frame == "tool0"


def test_home_is_away_from_singularities(robot) -> None:
    J = pin.computeFrameJacobian(robot.model, robot.new_data(), robot.q_home,
                                 robot.ee_frame_id, pin.LOCAL)  # fmt: skip
    s = np.linalg.svd(J, compute_uv=False)
    assert s[0] / s[-1] < 20.0


def test_unknown_robot_lists_the_known_names() -> None:
    with pytest.raises(UnknownRobot) as info:
        load_robot("kuka")
    message = str(info.value)
    assert "kuka" in message
    for name in ROBOT_NAMES:
        assert name in message
    assert isinstance(info.value, RobotError)


def test_visuals_exist_for_every_link(robot) -> None:
    model = robot.model
    covered_joints = {model.frames[v.frame_id].parentJoint for v in robot.visuals}
    assert covered_joints == set(range(model.njoints))  # base (0) and every moving link
    assert any(v.frame_id == robot.ee_frame_id for v in robot.visuals)  # the tool cube
    for v in robot.visuals:
        assert isinstance(v, LinkVisual)
        assert isinstance(v.mesh, trimesh.Trimesh) and len(v.mesh.faces) > 0
        assert v.mesh.is_watertight
        assert model.frames[v.frame_id].name == v.frame_name
        assert len(v.rgba) == 4 and all(0.0 <= c <= 1.0 for c in v.rgba)


def test_gen3_visuals_cover_the_named_links() -> None:
    robot = load_robot("gen3")
    names = {v.frame_name for v in robot.visuals}
    assert names == {"base_link", "shoulder_link", "half_arm_1_link", "half_arm_2_link",
                     "forearm_link", "spherical_wrist_1_link", "spherical_wrist_2_link",
                     "bracelet_link", "end_effector_link"}  # fmt: skip


def test_link_capsules_join_consecutive_joints(robot) -> None:
    # Each link's capsule spans from its joint to the next joint: its end points, moved to the
    # base frame, are the origins of consecutive joints.
    data = robot.new_data()
    q = robot.q_home
    pin.framesForwardKinematics(robot.model, data, q)
    poses = robot.link_poses(q)
    assert len(poses) == len(robot.visuals)
    origins = [data.oMi[j].translation for j in range(1, robot.model.njoints)]
    origins.append(data.oMf[robot.ee_frame_id].translation)
    for v, T in zip(robot.visuals, poses, strict=True):
        jid = robot.model.frames[v.frame_id].parentJoint
        if jid == 0 or v.frame_id == robot.ee_frame_id:
            continue
        # The capsule's axis (mesh z) passes through both origins.
        axis = T.rotation[:, 2]
        for p in (origins[jid - 1], origins[jid]):
            d = p - T.translation
            assert np.linalg.norm(d - axis * d.dot(axis)) < 1e-9


def test_forward_returns_a_copy_and_rejects_bad_input(robot) -> None:
    T = robot.forward(robot.q_home)
    robot.forward(np.zeros(robot.nq))
    assert np.allclose(T.homogeneous, robot.forward(robot.q_home).homogeneous)
    with pytest.raises(InvalidConfiguration):
        robot.forward(np.zeros(robot.nq + 1))
    with pytest.raises(InvalidConfiguration):
        robot.forward(np.full(robot.nq, math.nan))


def test_frame_lookup_lists_frames_when_missing(robot) -> None:
    assert robot.frame_id(robot.ee_frame) == robot.ee_frame_id
    with pytest.raises(FrameNotFound, match=robot.ee_frame):
        robot.frame_id("no_such_frame")


def test_new_data_is_independent(robot) -> None:
    assert robot.new_data() is not robot.data
