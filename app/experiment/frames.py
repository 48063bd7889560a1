"""Poses at the edge: the one place that converts quaternions, and pose validation.

Interfaces (API, storage, viewer) carry quaternions in **wxyz** order, as viser does. Pinocchio
stores quaternion coefficients as xyzw, and so does NatNet (Motive's stream). Every conversion
between the orders goes through this module so the order is handled exactly once.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import InvalidPose

#: How far from unit norm an incoming quaternion may be before it is refused.
QUATERNION_NORM_TOLERANCE = 1e-2

FloatArray = npt.NDArray[np.float64]


class PoseError(NamedTuple):
    """Distance between two poses: translation in metres, geodesic rotation angle in radians."""

    position_m: float
    angle_rad: float


def _as_finite(values: object, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidPose(f"{what} must be numbers, got {values!r}") from exc
    if array.shape != shape:
        raise InvalidPose(f"{what} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InvalidPose(f"{what} contains NaN or infinity: {array.tolist()}")
    return array


def rotation_from_wxyz(wxyz: object) -> FloatArray:
    """Rotation matrix of a quaternion given in wxyz order (normalised after validation).

    Raises:
        InvalidPose: wrong shape, non-finite, or a norm further than
            ``QUATERNION_NORM_TOLERANCE`` from 1.
    """
    q = _as_finite(wxyz, (4,), "quaternion (wxyz)")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise InvalidPose(
            f"quaternion (wxyz) must have unit norm (within {QUATERNION_NORM_TOLERANCE}), "
            f"got norm {norm:.4f}"
        )
    w, x, y, z = q / norm
    return np.asarray(pin.Quaternion(w, x, y, z).toRotationMatrix(), dtype=np.float64)


def wxyz_from_rotation(rotation: FloatArray) -> FloatArray:
    """Quaternion in wxyz order (w >= 0) of a rotation matrix."""
    x, y, z, w = pin.Quaternion(np.asarray(rotation, dtype=np.float64)).coeffs()
    q = np.array([w, x, y, z], dtype=np.float64)
    return -q if w < 0 else q


_PLAIN_NUMBERS = frozenset((float, int))  # not bool, not numpy scalars: those go the general way


def _finite_floats(values: object, n: int, what: str) -> list[float]:
    """``values`` as ``n`` finite floats; a list or tuple of plain numbers skips numpy (and is
    checked by C-level maps rather than generator expressions: this runs twice per pose)."""
    if (
        isinstance(values, list | tuple)
        and len(values) == n
        and _PLAIN_NUMBERS.issuperset(map(type, values))
    ):
        out = list(map(float, values))
        if all(map(math.isfinite, out)):
            return out
    # Anything else (arrays, bad input) goes the general way, which names what is wrong.
    return [float(v) for v in _as_finite(values, (n,), what)]


def se3_from_position_wxyz(position_m: object, wxyz: object) -> pin.SE3:
    """Pose from a position (m) and a wxyz quaternion, validated and normalised (the same
    checks as :func:`rotation_from_wxyz`).

    It runs for every streamed hand pose, on the server thread that acknowledges it, so it
    checks plain floats and builds the pose in one Pinocchio call (``XYZQUATToSE3``): about
    4 us instead of 17 us through numpy and ``pin.Quaternion``.

    Raises:
        InvalidPose: see :func:`rotation_from_wxyz`; the position must be 3 finite numbers.
    """
    px, py, pz = _finite_floats(position_m, 3, "position")
    w, x, y, z = _finite_floats(wxyz, 4, "quaternion (wxyz)")
    return _se3_from_xyzquat(px, py, pz, x, y, z, w, "quaternion (wxyz)")


def se3_from_position_xyzw(position_m: object, xyzw: object) -> pin.SE3:
    """Pose from a position (m) and an xyzw quaternion (scalar last: NatNet's order, and
    Pinocchio's), with the checks of :func:`se3_from_position_wxyz`.

    Raises:
        InvalidPose: see :func:`se3_from_position_wxyz`.
    """
    px, py, pz = _finite_floats(position_m, 3, "position")
    x, y, z, w = _finite_floats(xyzw, 4, "quaternion (xyzw)")
    return _se3_from_xyzquat(px, py, pz, x, y, z, w, "quaternion (xyzw)")


def _se3_from_xyzquat(
    px: float, py: float, pz: float, x: float, y: float, z: float, w: float, what: str
) -> pin.SE3:
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise InvalidPose(
            f"{what} must have unit norm (within {QUATERNION_NORM_TOLERANCE}), got norm {norm:.4f}"
        )
    # XYZQUAT order is (px, py, pz, qx, qy, qz, qw).
    return pin.XYZQUATToSE3(np.array([px, py, pz, x / norm, y / norm, z / norm, w / norm]))


def position_wxyz_from_se3(T: pin.SE3) -> tuple[FloatArray, FloatArray]:
    """Position (m) and wxyz quaternion of a pose."""
    return np.array(T.translation, dtype=np.float64), wxyz_from_rotation(T.rotation)


#: Pinocchio's XYZQUAT layout is (px, py, pz, qx, qy, qz, qw); a stored row is
#: (px, py, pz, qw, qx, qy, qz). This index array reorders a row into XYZQUAT.
_XYZQUAT_FROM_ROW = np.array([0, 1, 2, 4, 5, 6, 3])


def pose_values(T: pin.SE3) -> list[float]:
    """A pose as the 7 numbers stored in a row: px, py, pz, qw, qx, qy, qz (w >= 0), a list of
    floats (what a sample row binds; one per logged pose, 300 a second). One Pinocchio call
    (``SE3ToXYZQUAT``) reordered here; the same numbers as :func:`position_wxyz_from_se3`."""
    x, y, z, qx, qy, qz, qw = pin.SE3ToXYZQUAT(T).tolist()
    if qw < 0.0:  # q and -q are the same rotation; the stored one has w >= 0
        return [x, y, z, -qw, -qx, -qy, -qz]
    return [x, y, z, qw, qx, qy, qz]


def pose_row(T: pin.SE3) -> FloatArray:
    """:func:`pose_values` as a new float64 array (targets, event details, exports)."""
    return np.array(pose_values(T))


def se3_from_row(row: FloatArray) -> pin.SE3:
    """Inverse of :func:`pose_row` (px, py, pz, qw, qx, qy, qz); trusted stored data, the
    quaternion normalised."""
    xyzquat = np.asarray(row, dtype=np.float64)[_XYZQUAT_FROM_ROW]
    xyzquat[3:] /= math.sqrt(float(xyzquat[3:].dot(xyzquat[3:])))
    return pin.XYZQUATToSE3(xyzquat)


def se3_from_matrix(matrix: object) -> pin.SE3:
    """Pose from a homogeneous 4x4 matrix, checking that it is a rigid transform.

    Raises:
        InvalidPose: wrong shape, non-finite, a last row other than (0, 0, 0, 1), or a rotation
            block that is not orthonormal with determinant +1 (within 1e-3).
    """
    m = _as_finite(matrix, (4, 4), "matrix")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InvalidPose(
            f"the last row of a pose matrix must be [0, 0, 0, 1], got {m[3].tolist()}"
        )
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0:
        raise InvalidPose("the rotation block of the matrix is not a proper rotation")
    # Project onto SO(3) so that small numerical drift does not accumulate downstream.
    u, _, vt = np.linalg.svd(r)
    return pin.SE3(u @ vt, m[:3, 3].copy())


def rotation_angle(rotation: FloatArray) -> float:
    """Geodesic angle (rad, in [0, pi]) of a rotation matrix."""
    return float(np.linalg.norm(pin.log3(np.asarray(rotation, dtype=np.float64))))


def pose_error(T_a: pin.SE3, T_b: pin.SE3) -> PoseError:
    """Translation distance and geodesic angle between two poses in the same frame."""
    dp = float(np.linalg.norm(T_a.translation - T_b.translation))
    return PoseError(dp, rotation_angle(T_a.rotation.T @ T_b.rotation))


def angle_deg(angle_rad: float) -> float:
    """Degrees, for display and interfaces."""
    return math.degrees(angle_rad)
