"""The Kinova Gen3 7-DoF arm, described in a URDF string of the project's own.

The numbers are the manufacturer's published kinematic facts (``shared/gen3_kinematics.md``):
joint origins parent -> child, every axis +z of the child frame. No mesh or description file
from elsewhere is used; the visual geometry is generated from primitives by ``robot.model``.

The four continuous joints (1, 3, 5, 7) are declared ``revolute`` with +-2 pi limits so that
Pinocchio gives them one coordinate each (nq = nv = 7; a ``continuous`` joint would become a
(cos, sin) pair). The kinematics are the same; :data:`CONTINUOUS_JOINTS` tells the loader to
report them as unbounded so that limits and margins skip them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

NAME = "gen3"
EE_FRAME = "end_effector_link"


class JointSpec(NamedTuple):
    """One row of the kinematic table.

    Attributes:
        name: joint name.
        parent: parent link.
        child: child link.
        xyz: origin of the child frame in the parent frame, metres.
        rpy: orientation of the child frame in the parent frame, roll-pitch-yaw radians.
        kind: ``"continuous"``, ``"revolute"`` or ``"fixed"``.
        limit_rad: symmetric position limit (revolute only), radians.
        velocity_rps: velocity limit, rad/s (0 for the fixed joint).
        effort_nm: effort limit, N m (0 for the fixed joint).
    """

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    kind: str
    limit_rad: float | None
    velocity_rps: float
    effort_nm: float


_PI = math.pi

JOINTS: tuple[JointSpec, ...] = (
    JointSpec("joint_1", "base_link", "shoulder_link", (0.0, 0.0, 0.15643), (_PI, 0.0, 0.0),
              "continuous", None, 1.3963, 39.0),
    JointSpec("joint_2", "shoulder_link", "half_arm_1_link", (0.0, 0.005375, -0.12838),
              (_PI / 2, 0.0, 0.0), "revolute", 2.2497, 1.3963, 39.0),
    JointSpec("joint_3", "half_arm_1_link", "half_arm_2_link", (0.0, -0.21038, -0.006375),
              (-_PI / 2, 0.0, 0.0), "continuous", None, 1.3963, 39.0),
    JointSpec("joint_4", "half_arm_2_link", "forearm_link", (0.0, 0.006375, -0.21038),
              (_PI / 2, 0.0, 0.0), "revolute", 2.5796, 1.3963, 39.0),
    JointSpec("joint_5", "forearm_link", "spherical_wrist_1_link", (0.0, -0.20843, -0.006375),
              (-_PI / 2, 0.0, 0.0), "continuous", None, 1.2218, 9.0),
    JointSpec("joint_6", "spherical_wrist_1_link", "spherical_wrist_2_link",
              (0.0, 0.00017505, -0.10593), (_PI / 2, 0.0, 0.0), "revolute", 2.0996, 1.2218, 9.0),
    JointSpec("joint_7", "spherical_wrist_2_link", "bracelet_link", (0.0, -0.10593, -0.00017505),
              (-_PI / 2, 0.0, 0.0), "continuous", None, 1.2218, 9.0),
    JointSpec("end_effector", "bracelet_link", "end_effector_link", (0.0, 0.0, -0.061525),
              (_PI, 0.0, 0.0), "fixed", None, 0.0, 0.0),
)  # fmt: skip

CONTINUOUS_JOINTS: tuple[str, ...] = tuple(j.name for j in JOINTS if j.kind == "continuous")

#: Home configuration, degrees (the manufacturer's "home": (0, 15, 180, -130, 0, 55, 90) deg).
Q_HOME_DEG: tuple[float, ...] = (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0)
#: Retract configuration, degrees (manufacturer's "retract").
Q_RETRACT_DEG: tuple[float, ...] = (0.0, -20.0, 180.0, -146.0, 0.0, -50.0, 90.0)

#: Cartesian limits the arm enforces in high-level control: 0.5 m/s and 100 deg/s.
MAX_LINEAR_SPEED_MPS = 0.5
MAX_ANGULAR_SPEED_RPS = math.radians(100.0)


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(repr(float(v)) for v in values)


def urdf() -> str:
    """Return the Gen3 URDF (kinematics and limits only, no inertia, no mesh).

    Returns:
        The URDF document as a string, for ``pin.buildModelFromXML``.
    """
    links = [JOINTS[0].parent, *(j.child for j in JOINTS)]
    lines = ['<?xml version="1.0"?>', f'<robot name="{NAME}">']
    lines += [f'  <link name="{link}"/>' for link in links]
    for j in JOINTS:
        # Declared revolute with +-2 pi: one coordinate per joint (see the module docstring).
        kind = "fixed" if j.kind == "fixed" else "revolute"
        lines.append(f'  <joint name="{j.name}" type="{kind}">')
        lines.append(f'    <parent link="{j.parent}"/>')
        lines.append(f'    <child link="{j.child}"/>')
        lines.append(f'    <origin xyz="{_fmt(j.xyz)}" rpy="{_fmt(j.rpy)}"/>')
        if kind == "revolute":
            bound = 2.0 * _PI if j.limit_rad is None else j.limit_rad
            lines.append('    <axis xyz="0 0 1"/>')
            lines.append(
                f'    <limit lower="{-bound!r}" upper="{bound!r}" '
                f'velocity="{j.velocity_rps!r}" effort="{j.effort_nm!r}"/>'
            )
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
