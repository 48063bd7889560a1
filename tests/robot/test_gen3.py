"""The Gen3 model against the published reference poses and the DH table."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from robot import gen3, load_robot

# Classical DH form from gen3_kinematics.md: base Rx(pi), then
# A_i = Rz(theta_i + off_i) Tz(d_i) Rx(alpha_i), a_i = 0.
DH_OFF = np.array([0.0, math.pi, math.pi, math.pi, math.pi, math.pi, math.pi])
DH_D = np.array([-0.2848, -0.0118, -0.4208, -0.0128, -0.3143, 0.0, -0.1674])
DH_ALPHA = np.array([math.pi / 2] * 6 + [math.pi])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tz(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def dh_forward(q: np.ndarray) -> np.ndarray:
    T = _rx(math.pi)
    for i in range(7):
        T = T @ _rz(q[i] + DH_OFF[i]) @ _tz(DH_D[i]) @ _rx(DH_ALPHA[i])
    return T


@pytest.fixture(scope="module")
def robot():
    return load_robot("gen3")


def test_urdf_declares_seven_revolute_joints_and_the_named_frames(robot) -> None:
    assert robot.model.nq == robot.model.nv == 7
    names = {f.name for f in robot.model.frames}
    for link in ("base_link", "shoulder_link", "half_arm_1_link", "half_arm_2_link",
                 "forearm_link", "spherical_wrist_1_link", "spherical_wrist_2_link",
                 "bracelet_link", "end_effector_link"):  # fmt: skip
        assert link in names
    assert robot.ee_frame == "end_effector_link"
    assert "<mesh" not in gen3.urdf()


@pytest.mark.parametrize(
    ("q_deg", "expected"),
    [
        ((0, 0, 0, 0, 0, 0, 0), (0.0, -0.0249, 1.1874)),
        (gen3.Q_HOME_DEG, (0.4567, 0.0013, 0.4337)),
        (gen3.Q_RETRACT_DEG, (0.1221, 0.0013, 0.3284)),
    ],
)
def test_reference_poses_within_1mm(robot, q_deg, expected) -> None:
    T = robot.forward(np.radians(q_deg))
    assert np.linalg.norm(T.translation - np.array(expected)) < 1e-3


def test_home_orientation_is_rpy_pi2_0_pi2(robot) -> None:
    T = robot.forward(robot.q_home)
    R_expected = pin.rpy.rpyToMatrix(math.pi / 2, 0.0, math.pi / 2)
    assert np.linalg.norm(pin.log3(R_expected.T @ T.rotation)) < 1e-6
    np.testing.assert_allclose(robot.q_home, np.radians(gen3.Q_HOME_DEG))


def test_agrees_with_the_dh_table_on_random_configurations(robot) -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 7)
        T_dh = dh_forward(q)
        T = robot.forward(q)
        assert np.linalg.norm(T.translation - T_dh[:3, 3]) < 1e-3
        assert np.linalg.norm(pin.log3(T_dh[:3, :3].T @ T.rotation)) < 1e-3


def test_limits_speeds_and_caps_are_the_manufacturers(robot) -> None:
    bounded = np.isfinite(robot.q_lower)
    np.testing.assert_array_equal(bounded, [False, True, False, True, False, True, False])
    assert np.all(np.isinf(robot.q_upper[~bounded]))
    np.testing.assert_allclose(robot.q_upper[bounded], [2.2497, 2.5796, 2.0996])
    np.testing.assert_allclose(robot.q_lower[bounded], [-2.2497, -2.5796, -2.0996])
    np.testing.assert_allclose(np.degrees(robot.v_max), [80] * 4 + [70] * 3, atol=0.01)
    assert robot.max_linear_speed_mps == 0.5
    assert robot.max_angular_speed_rps == pytest.approx(math.radians(100.0))


def test_continuous_joints_wrap_like_a_full_turn(robot) -> None:
    q = robot.q_home.copy()
    T0 = robot.forward(q)
    q[0] += 2 * math.pi
    q[2] -= 2 * math.pi
    q[6] += 4 * math.pi  # beyond the +-2 pi of the URDF: the joint is unbounded
    T1 = robot.forward(q)
    assert np.allclose(T0.homogeneous, T1.homogeneous, atol=1e-9)
