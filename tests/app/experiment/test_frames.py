"""Poses at the edge: wxyz and xyzw quaternions, pose matrices, pose errors."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import InvalidPose
from app.experiment.frames import (
    angle_deg,
    pose_error,
    pose_row,
    pose_values,
    position_wxyz_from_se3,
    rotation_angle,
    rotation_from_wxyz,
    se3_from_matrix,
    se3_from_position_wxyz,
    se3_from_position_xyzw,
    se3_from_row,
    wxyz_from_rotation,
)

SETTINGS = settings(max_examples=60, deadline=None)


@st.composite
def poses(draw: st.DrawFn) -> pin.SE3:
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    return pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-2.0, 2.0, size=3))


def test_wxyz_order_is_w_first() -> None:
    # 90 deg about z: w = cos 45, z = sin 45.
    s = math.sqrt(0.5)
    R = rotation_from_wxyz([s, 0.0, 0.0, s])
    assert np.allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(wxyz_from_rotation(R), [s, 0.0, 0.0, s], atol=1e-12)


@SETTINGS
@given(poses())
def test_position_wxyz_round_trip(T: pin.SE3) -> None:
    p, q = position_wxyz_from_se3(T)
    assert q[0] >= 0.0 and np.linalg.norm(q) == pytest.approx(1.0)
    back = se3_from_position_wxyz(p, q)
    assert np.allclose(back.homogeneous, T.homogeneous, atol=1e-12)


@SETTINGS
@given(poses())
def test_pose_row_round_trip(T: pin.SE3) -> None:
    row = pose_row(T)
    assert len(row) == 7
    assert np.allclose(se3_from_row(np.array(row)).homogeneous, T.homogeneous, atol=1e-12)


@SETTINGS
@given(poses(), st.floats(0.995, 1.005))
def test_plain_lists_and_arrays_give_the_same_pose(T: pin.SE3, norm: float) -> None:
    # JSON poses arrive as lists of floats (the fast path); arrays take the numpy path. Both
    # normalise a quaternion within the tolerance and agree to rounding.
    p, q = position_wxyz_from_se3(T)
    q = q * norm
    from_lists = se3_from_position_wxyz(p.tolist(), q.tolist())
    from_arrays = se3_from_position_wxyz(p, q)
    assert np.allclose(from_lists.homogeneous, from_arrays.homogeneous, atol=1e-12)
    assert np.allclose(from_lists.homogeneous, T.homogeneous, atol=1e-12)
    ints = se3_from_position_wxyz([0, 0, 1], [1, 0, 0, 0])  # JSON integers are numbers too
    assert np.allclose(ints.homogeneous, pin.SE3(np.eye(3), np.array([0.0, 0.0, 1.0])).homogeneous)


@SETTINGS
@given(poses())
def test_pose_values_are_the_pose_row(T: pin.SE3) -> None:
    assert pose_values(T) == pose_row(T).tolist()
    assert pose_values(T)[3] >= 0.0  # w >= 0: one of q and -q


def test_slightly_unnormalised_quaternion_is_normalised() -> None:
    R = rotation_from_wxyz([1.005, 0.0, 0.0, 0.0])
    assert np.allclose(R, np.eye(3))


@pytest.mark.parametrize(
    ("wxyz", "message"),
    [
        ([2.0, 0.0, 0.0, 0.0], "unit norm"),
        ([0.0, 0.0, 0.0, 0.0], "unit norm"),
        ([1.0, 0.0, 0.0], "shape"),
        ([np.nan, 0.0, 0.0, 1.0], "NaN"),
        (["a", 0, 0, 0], "numbers"),
    ],
)
def test_bad_quaternions_are_refused(wxyz: object, message: str) -> None:
    with pytest.raises(InvalidPose, match=message):
        se3_from_position_wxyz([0.0, 0.0, 0.0], wxyz)


def test_bad_positions_are_refused() -> None:
    with pytest.raises(InvalidPose, match="position"):
        se3_from_position_wxyz([0.0, np.inf, 0.0], [1.0, 0.0, 0.0, 0.0])


@SETTINGS
@given(poses())
def test_matrix_round_trip(T: pin.SE3) -> None:
    assert np.allclose(se3_from_matrix(T.homogeneous).homogeneous, T.homogeneous, atol=1e-12)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), "proper rotation"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "proper rotation"),
        (np.eye(4) + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 1, 0]]), "last row"),
        (np.eye(3), "shape"),
    ],
)
def test_non_rigid_matrices_are_refused(matrix: np.ndarray, message: str) -> None:
    with pytest.raises(InvalidPose, match=message):
        se3_from_matrix(matrix)


@SETTINGS
@given(poses(), st.floats(0.0, 3.1), st.floats(0.0, 1.0))
def test_pose_error_is_the_translation_and_the_geodesic_angle(
    T: pin.SE3, angle: float, distance: float
) -> None:
    axis = T.rotation[:, 2]
    shifted = pin.SE3(
        pin.exp3(angle * axis) @ T.rotation, T.translation + distance * T.rotation[:, 0]
    )
    error = pose_error(T, shifted)
    assert error.position_m == pytest.approx(distance, abs=1e-12)
    assert error.angle_rad == pytest.approx(angle, abs=1e-9)
    assert rotation_angle(shifted.rotation @ T.rotation.T) == pytest.approx(angle, abs=1e-9)


def test_angle_deg() -> None:
    assert angle_deg(math.pi / 2) == pytest.approx(90.0)


@SETTINGS
@given(poses())
def test_an_xyzw_quaternion_is_the_same_rotation_as_its_wxyz_reordering(T: pin.SE3) -> None:
    # NatNet (Motive) sends x, y, z, w; the interfaces w, x, y, z: one pose either way.
    p, (w, x, y, z) = position_wxyz_from_se3(T)
    from_xyzw = se3_from_position_xyzw(p.tolist(), [x, y, z, w])
    assert np.allclose(from_xyzw.homogeneous, T.homogeneous, atol=1e-12)


def test_xyzw_order_is_w_last() -> None:
    s = math.sqrt(0.5)
    T = se3_from_position_xyzw((0.1, 0.2, 0.3), (0.0, 0.0, s, s))  # 90 deg about z
    assert np.allclose(T.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(T.translation, [0.1, 0.2, 0.3])


@pytest.mark.parametrize(
    ("xyzw", "message"),
    [
        ((0.0, 0.0, 0.0, 0.0), r"quaternion \(xyzw\) must have unit norm"),
        ((0.0, 0.0, 0.0, 2.0), "unit norm"),
        ((0.0, 0.0, math.nan, 1.0), "NaN"),
        ((0.0, 0.0, 1.0), "shape"),
    ],
)
def test_bad_xyzw_quaternions_are_refused(xyzw: object, message: str) -> None:
    with pytest.raises(InvalidPose, match=message):
        se3_from_position_xyzw([0.0, 0.0, 0.0], xyzw)
