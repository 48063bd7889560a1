"""Robot models: one loader, one small type, for every arm the project can drive.

``load_robot(name)`` returns a :class:`RobotModel` holding the Pinocchio model and data, the
effector frame, the joint position and velocity limits, a home configuration, the Cartesian
speed caps and simple visual geometry (capsules per link, a cube at the tool) generated with
trimesh. Nothing above this module needs to know which arm it is.

Frames: every pose is ``T_base_<frame>``, the pose of the frame in the robot's base frame
(Pinocchio's world frame of the model), metres and radians.
"""

from __future__ import annotations

import importlib.metadata
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import trimesh

from robot import gen3
from robot.errors import FrameNotFound, InvalidConfiguration, RobotDataMissing, UnknownRobot

Vector = npt.NDArray[np.float64]

ROBOT_NAMES: tuple[str, ...] = ("gen3", "panda", "ur5")

_LINK_RGBA = (0.62, 0.64, 0.68, 1.0)
_BASE_RGBA = (0.30, 0.31, 0.34, 1.0)
_TOOL_RGBA = (0.85, 0.45, 0.15, 1.0)


@dataclass(frozen=True)
class LinkVisual:
    """One piece of visual geometry attached to a frame of the model.

    Attributes:
        frame_id: Pinocchio frame the mesh is attached to.
        frame_name: name of that frame.
        mesh: the geometry, in its own mesh frame, metres.
        T_frame_mesh: pose of the mesh frame in the attached frame.
        rgba: colour, components in [0, 1].
    """

    frame_id: int
    frame_name: str
    mesh: trimesh.Trimesh
    T_frame_mesh: pin.SE3
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A kinematic arm model with its limits and visuals.

    Attributes:
        name: robot name, one of :data:`ROBOT_NAMES`.
        model: the Pinocchio model (nq = nv, one coordinate per joint).
        data: a Pinocchio data owned by this object (used by :meth:`forward` and
            :meth:`link_poses`, which are thread-safe; a servo or simulator makes its own
            with :meth:`new_data`).
        ee_frame: name of the effector frame.
        ee_frame_id: Pinocchio id of the effector frame.
        q_lower: lower joint position limits, rad (-inf for continuous joints).
        q_upper: upper joint position limits, rad (+inf for continuous joints).
        v_max: joint speed caps, rad/s (positive).
        q_home: home configuration, rad.
        max_linear_speed_mps: cap on the effector's linear speed, m/s.
        max_angular_speed_rps: cap on the effector's angular speed, rad/s.
        visuals: visual geometry, one or more per link.
    """

    name: str
    model: pin.Model
    data: pin.Data
    ee_frame: str
    ee_frame_id: int
    q_lower: Vector
    q_upper: Vector
    v_max: Vector
    q_home: Vector
    max_linear_speed_mps: float
    max_angular_speed_rps: float
    visuals: tuple[LinkVisual, ...] = field(default=())
    # forward() and link_poses() share self.data: serialise them (viewer and session threads).
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @property
    def nq(self) -> int:
        """Number of joint coordinates (equal to the number of joint velocities)."""
        return int(self.model.nq)

    def new_data(self) -> pin.Data:
        """Return a fresh Pinocchio data for this model (one per user, never shared)."""
        return self.model.createData()

    def check_q(self, q: npt.ArrayLike) -> Vector:
        """Return ``q`` as a float64 vector of length nq.

        Raises:
            InvalidConfiguration: wrong length or a non-finite entry.
        """
        arr = np.asarray(q, dtype=np.float64).reshape(-1)
        if arr.shape != (self.nq,) or not np.all(np.isfinite(arr)):
            raise InvalidConfiguration(
                f"{self.name}: expected {self.nq} finite joint values (rad), got {arr.tolist()}"
            )
        return arr

    def forward(self, q: npt.ArrayLike) -> pin.SE3:
        """Effector pose for joint positions ``q``.

        Args:
            q: joint positions, rad, length nq.

        Returns:
            ``T_base_ee``, the effector frame in the base frame (a copy).
        """
        qv = self.check_q(q)
        with self._lock:
            pin.forwardKinematics(self.model, self.data, qv)
            return pin.SE3(pin.updateFramePlacement(self.model, self.data, self.ee_frame_id))

    def link_poses(self, q: npt.ArrayLike) -> list[pin.SE3]:
        """Poses of the visual meshes for joint positions ``q``.

        Args:
            q: joint positions, rad, length nq.

        Returns:
            One ``T_base_mesh`` per entry of :attr:`visuals`, in the same order.
        """
        qv = self.check_q(q)
        with self._lock:
            pin.framesForwardKinematics(self.model, self.data, qv)
            return [self.data.oMf[v.frame_id] * v.T_frame_mesh for v in self.visuals]

    def frame_id(self, name: str) -> int:
        """Pinocchio id of the frame called ``name``.

        Raises:
            FrameNotFound: no such frame; the message lists the frames of the model.
        """
        if not self.model.existFrame(name):
            raise FrameNotFound(name, [f.name for f in self.model.frames])
        return int(self.model.getFrameId(name))


# --- visual geometry ----------------------------------------------------------------------


def _segment_visual(
    frame_id: int, frame_name: str, p0: Vector, p1: Vector, radius: float, rgba: tuple
) -> LinkVisual:
    """A capsule from ``p0`` to ``p1`` (both in the frame), or a sphere if they coincide."""
    delta = p1 - p0
    length = float(np.linalg.norm(delta))
    if length < 1e-6:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        return LinkVisual(frame_id, frame_name, mesh, pin.SE3(np.eye(3), p0.copy()), rgba)
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[16, 16])
    # trimesh's capsule is centred on the origin along +z: rotate +z onto the segment.
    R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), delta / length).matrix()
    return LinkVisual(frame_id, frame_name, mesh, pin.SE3(R, 0.5 * (p0 + p1)), rgba)


def _body_frame_of_joint(model: pin.Model, joint_id: int) -> int:
    """The link (BODY) frame carried by ``joint_id``; the first one declared."""
    for fid, frame in enumerate(model.frames):
        if frame.type == pin.FrameType.BODY and frame.parentJoint == joint_id:
            return fid
    raise RobotDataMissing(f"joint {model.names[joint_id]!r} carries no link frame")


def build_visuals(
    model: pin.Model, ee_frame_id: int, radius: float, tool_size: float
) -> tuple[LinkVisual, ...]:
    """Primitive visuals: a capsule per link between consecutive joint origins.

    Args:
        model: a serial-chain Pinocchio model.
        ee_frame_id: the effector frame (gets a cube of edge ``tool_size``).
        radius: capsule radius, m.
        tool_size: edge of the tool cube, m.

    Returns:
        A base cylinder, one capsule per moving link (to the next joint origin, or to the
        effector for the last link) and a cube at the effector.
    """
    visuals: list[LinkVisual] = []
    # The base: a cylinder from the base origin up to the first joint.
    base_fid = _body_frame_of_joint(model, 0)
    T_base_frame = model.frames[base_fid].placement
    first = T_base_frame.actInv(model.jointPlacements[1].translation)
    height = max(float(np.linalg.norm(first)), 2.0 * radius)
    cyl = trimesh.creation.cylinder(radius=1.4 * radius, height=height)
    direction = first / np.linalg.norm(first) if np.linalg.norm(first) > 1e-6 else np.eye(3)[2]
    R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), direction).matrix()
    visuals.append(
        LinkVisual(
            base_fid,
            model.frames[base_fid].name,
            cyl,
            pin.SE3(R, 0.5 * height * direction),
            _BASE_RGBA,
        )
    )
    ee_parent = model.frames[ee_frame_id].parentJoint
    for jid in range(1, model.njoints):
        fid = _body_frame_of_joint(model, jid)
        T_joint_frame = model.frames[fid].placement
        children = [c for c in range(jid + 1, model.njoints) if model.parents[c] == jid]
        if children:
            end_in_joint = model.jointPlacements[children[0]].translation
        elif jid == ee_parent:
            end_in_joint = model.frames[ee_frame_id].placement.translation
        else:
            end_in_joint = np.zeros(3)
        p0 = T_joint_frame.actInv(np.zeros(3))
        p1 = T_joint_frame.actInv(end_in_joint)
        visuals.append(_segment_visual(fid, model.frames[fid].name, p0, p1, radius, _LINK_RGBA))
    box = trimesh.creation.box(extents=(tool_size, tool_size, tool_size))
    visuals.append(
        LinkVisual(ee_frame_id, model.frames[ee_frame_id].name, box, pin.SE3.Identity(), _TOOL_RGBA)
    )
    return tuple(visuals)


# --- loaders ------------------------------------------------------------------------------


def _example_robot_data_urdf(relative: str) -> Path:
    """Path of a URDF shipped by example-robot-data (a data-only package, no Python module)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise RobotDataMissing(
            "example-robot-data is not installed; `pip install example-robot-data`"
        ) from exc
    path = Path(str(dist.locate_file(f"cmeel.prefix/share/example-robot-data/robots/{relative}")))
    if not path.is_file():
        raise RobotDataMissing(f"{path} not found; reinstall example-robot-data")
    return path


def _limits(model: pin.Model, unbounded: tuple[str, ...]) -> tuple[Vector, Vector, Vector]:
    q_lower = np.array(model.lowerPositionLimit, dtype=np.float64)
    q_upper = np.array(model.upperPositionLimit, dtype=np.float64)
    for name in unbounded:
        idx = model.joints[model.getJointId(name)].idx_q
        q_lower[idx], q_upper[idx] = -math.inf, math.inf
    v_max = np.array(model.velocityLimit, dtype=np.float64)
    return q_lower, q_upper, v_max


def _assemble(
    name: str,
    model: pin.Model,
    ee_frame: str,
    q_home: Vector,
    unbounded: tuple[str, ...],
    max_linear_speed_mps: float,
    max_angular_speed_rps: float,
    radius: float,
) -> RobotModel:
    if not model.existFrame(ee_frame):
        raise FrameNotFound(ee_frame, [f.name for f in model.frames])
    if model.nq != model.nv:
        raise RobotDataMissing(f"{name}: nq={model.nq} != nv={model.nv}; declare joints revolute")
    ee_frame_id = int(model.getFrameId(ee_frame))
    q_lower, q_upper, v_max = _limits(model, unbounded)
    for arr in (q_lower, q_upper, v_max, q_home):
        arr.setflags(write=False)
    return RobotModel(
        name=name,
        model=model,
        data=model.createData(),
        ee_frame=ee_frame,
        ee_frame_id=ee_frame_id,
        q_lower=q_lower,
        q_upper=q_upper,
        v_max=v_max,
        q_home=q_home,
        max_linear_speed_mps=max_linear_speed_mps,
        max_angular_speed_rps=max_angular_speed_rps,
        visuals=build_visuals(model, ee_frame_id, radius=radius, tool_size=2.2 * radius),
    )


def _load_gen3() -> RobotModel:
    model = pin.buildModelFromXML(gen3.urdf())
    return _assemble(
        "gen3",
        model,
        gen3.EE_FRAME,
        np.radians(np.array(gen3.Q_HOME_DEG)),
        gen3.CONTINUOUS_JOINTS,
        gen3.MAX_LINEAR_SPEED_MPS,
        gen3.MAX_ANGULAR_SPEED_RPS,
        radius=0.04,
    )


def _load_panda() -> RobotModel:
    full = pin.buildModelFromUrdf(
        str(_example_robot_data_urdf("panda_description/urdf/panda.urdf"))
    )
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    # Franka's "ready" pose; Cartesian caps are Franka's published ones (1.7 m/s, 2.5 rad/s).
    q_home = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
    return _assemble("panda", model, "panda_hand_tcp", q_home, (), 1.7, 2.5, radius=0.045)


def _load_ur5() -> RobotModel:
    model = pin.buildModelFromUrdf(
        str(_example_robot_data_urdf("ur_description/urdf/ur5_robot.urdf"))
    )
    # Elbow up, tool pointing down, away from the shoulder and wrist singularities.
    q_home = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
    # UR5: 1 m/s tool speed; 180 deg/s tool rotation (the joint limits allow about that).
    return _assemble("ur5", model, "tool0", q_home, (), 1.0, math.pi, radius=0.045)


_LOADERS: dict[str, Callable[[], RobotModel]] = {
    "gen3": _load_gen3,
    "panda": _load_panda,
    "ur5": _load_ur5,
}


def load_robot(name: str) -> RobotModel:
    """Load one of the known arms.

    Args:
        name: one of :data:`ROBOT_NAMES`.

    Returns:
        A new :class:`RobotModel` (its own model and data).

    Raises:
        UnknownRobot: ``name`` is not known; the message lists the known names.
        RobotDataMissing: the description files of the robot are not installed.
    """
    loader = _LOADERS.get(name)
    if loader is None:
        raise UnknownRobot(name, ROBOT_NAMES)
    return loader()
