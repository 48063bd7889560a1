"""The workspace layout: where the robot, the effector start and the hand start are in W.

The operator stands in front of the arm, facing it. At the start of every trial the hand
(the centre of the palm) is ``wand_length_m`` from the effector, further from the robot base, and
the stick held in the hand lies along the hand's +x axis, pointing at the effector::

    T_hand_tip = SE3(I, [L, 0, 0])
    T_world_hand_start = T_world_effector_start * inv(T_hand_tip)

so the hand and the effector share their orientation at the start (the "Direct illusion": the
cube in the hand looks like the effector). All poses are in the world frame W, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import InvalidPose

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

DEFAULT_WAND_LENGTH_M = 0.45

#: Gen3 effector start in its base frame, metres: in front of the base (+x), 20 cm to its left
#: (+y) and 7 cm above the base plane, so the hand starts about 26 cm above it (the base is taken
#: as mounted with free space below the workspace; there is no table in the model). The Wand
#: targets spread up to ~0.5 m around this point, which is what makes the Gen3's wrist limit
#: (joint 6, +-120 deg) and elbow limit (joint 4) bind. Found by a random search then hill
#: climbs over (position, pitch, roll) maximising the targets reachable with margins, by damped
#: least squares from home then from the centre (``app.experiment.targets.check_reachability``),
#: over target seeds 0..11. Result: every target of seeds 0..6 passes (>= 10.5 deg from the
#: limits, condition number <= 36); over seeds 0..19, 13 seeds pass fully and 99.25 % of all
#: targets pass. The few raw draws that fail get a new rotation in
#: ``app.experiment.targets.reachable_targets`` (what a session uses), after which every seed of
#: 0..99 passes in both modes (at most 5 redraws).
GEN3_EFFECTOR_START_M: Vec3 = (0.465, 0.199, 0.074)
#: Tilt of the wand about the world y axis, degrees; negative: the hand is above the effector and
#: the wand points down at it.
GEN3_WAND_PITCH_DEG = -24.2
#: Rotation of the effector about the wand axis from "tool pointing down", degrees.
GEN3_TOOL_ROLL_DEG = -11.7


def wand_rotation(pitch_deg: float, roll_deg: float) -> FloatArray:
    """An effector orientation whose x axis (the wand) points back towards the robot (-x of W).

    Starts from "x towards the robot, tool axis z down" (a half turn about y), rolls about that
    x axis by ``roll_deg`` and tilts it about the world y axis by ``pitch_deg``.
    """
    R_tool_down = pin.exp3(np.array([0.0, math.pi, 0.0]))
    R_roll = pin.exp3(np.array([math.radians(roll_deg), 0.0, 0.0]))
    R_pitch = pin.exp3(np.array([0.0, math.radians(pitch_deg), 0.0]))
    return np.asarray(R_pitch @ R_tool_down @ R_roll, dtype=np.float64)


#: The Gen3's workspace box in W (metres): in front of the base (x >= 0.2, clear of its column),
#: around the start; it holds every effector target of both modes (seeds 0..5 span x 0.31..0.75,
#: y -0.21..0.58, z -0.19..0.53) with at least 5 cm to spare.
GEN3_WORKSPACE_LOWER_M: Vec3 = (0.2, -0.35, -0.25)
GEN3_WORKSPACE_UPPER_M: Vec3 = (0.9, 0.7, 0.7)
#: The table under the Gen3's workspace, world z in metres: the base is mounted on a pedestal
#: with the table 30 cm below its plane.
GEN3_TABLE_Z_M = -0.30
#: How far above the table the effector's desired position is kept, metres.
TABLE_CLEARANCE_M = 0.05
#: Default bound on a hand pose's distance from the hand start, metres (farther: refused).
DEFAULT_MAX_HAND_DISTANCE_M = 1.5


@dataclass(frozen=True)
class Workspace:
    """Where the desired effector may be, in W: an axis-aligned box above a table plane.

    Attributes:
        lower_m: the box's lower corner (x, y, z), metres.
        upper_m: the box's upper corner, metres.
        table_z_m: the table plane's height (z in W), metres.
        clearance_m: the desired effector stays this far above the table.
    """

    lower_m: Vec3
    upper_m: Vec3
    table_z_m: float
    clearance_m: float = TABLE_CLEARANCE_M

    def __post_init__(self) -> None:
        values = (*self.lower_m, *self.upper_m, self.table_z_m, self.clearance_m)
        if len(self.lower_m) != 3 or len(self.upper_m) != 3:
            raise InvalidPose("a workspace box needs 3-D corners")
        if not all(math.isfinite(v) for v in values) or self.clearance_m < 0:
            raise InvalidPose(f"workspace values must be finite, got {values}")
        if not all(lo < hi for lo, hi in zip(self.lower_m, self.upper_m, strict=True)):
            raise InvalidPose(f"workspace lower corner {self.lower_m} not below {self.upper_m}")
        if self.floor_z_m >= self.upper_m[2]:
            raise InvalidPose("the table clearance leaves no room in the workspace box")

    @property
    def floor_z_m(self) -> float:
        """The lowest z the desired effector may take: the box's or the table's, metres."""
        return max(self.lower_m[2], self.table_z_m + self.clearance_m)

    def contains(self, position_m: FloatArray | Vec3) -> bool:
        """Whether a position in W (metres) lies in the box and above the table's clearance."""
        x, y, z = (float(v) for v in position_m)
        lo, hi = self.lower_m, self.upper_m
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and self.floor_z_m <= z <= hi[2]

    def clamp(self, T_world: pin.SE3) -> pin.SE3:
        """``T_world`` with its position moved to the nearest point of the allowed region
        (orientation kept); the same object when it is already inside."""
        # Plain floats: it runs for every hand pose (1 us inside, against 5 us through numpy).
        x, y, z = T_world.translation.tolist()
        lo, hi = self.lower_m, self.upper_m
        floor = self.floor_z_m
        if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and floor <= z <= hi[2]:
            return T_world
        clamped = (
            min(max(x, lo[0]), hi[0]),
            min(max(y, lo[1]), hi[1]),
            min(max(z, floor), hi[2]),
        )
        return pin.SE3(T_world.rotation, np.array(clamped))


def workspace_around(T_world_effector_start: pin.SE3, half_size_m: float = 0.7) -> Workspace:
    """A box of ``half_size_m`` around the effector start, the table ``half_size_m`` below it."""
    c = T_world_effector_start.translation
    lower = tuple(float(v - half_size_m) for v in c)
    upper = tuple(float(v + half_size_m) for v in c)
    return Workspace(
        (lower[0], lower[1], lower[2]),
        (upper[0], upper[1], upper[2]),
        table_z_m=float(c[2] - half_size_m) - TABLE_CLEARANCE_M,
    )


#: The viewer's eye relative to the hand start: behind it (away from the robot) and at head height.
EYE_BEHIND_HAND_M = 0.35
EYE_ABOVE_HAND_M = 0.45


@dataclass(frozen=True)
class Layout:
    """The experiment's workspace, in the world frame W.

    Attributes:
        T_world_effector_start: the central effector pose (every trial starts and returns here).
        wand_length_m: palm-to-effector distance at the start (the wand's length), metres.
        T_world_base: the robot base in W.
        eye_position_world: the viewer camera's initial position, metres.
        look_at_world: the point the viewer camera initially looks at, metres.
        robot_name: the arm the layout was made for.
        workspace: the box and table the desired effector is kept in (None: a 0.7 m box
            around the effector start, see :func:`workspace_around`).
        max_hand_distance_m: a hand pose farther than this from the hand start is refused.
    """

    T_world_effector_start: pin.SE3
    wand_length_m: float = DEFAULT_WAND_LENGTH_M
    T_world_base: pin.SE3 = field(default_factory=pin.SE3.Identity)
    eye_position_world: Vec3 = (1.3, 0.0, 0.8)
    look_at_world: Vec3 = (0.5, 0.0, 0.35)
    robot_name: str = "gen3"
    workspace: Workspace | None = None
    max_hand_distance_m: float = DEFAULT_MAX_HAND_DISTANCE_M

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_hand_distance_m) and self.max_hand_distance_m > 0):
            raise InvalidPose(
                f"max_hand_distance_m must be a positive length, got {self.max_hand_distance_m}"
            )
        if not (math.isfinite(self.wand_length_m) and self.wand_length_m > 0):
            raise InvalidPose(f"wand_length_m must be a positive length, got {self.wand_length_m}")
        for name in ("T_world_effector_start", "T_world_base"):
            T = getattr(self, name)
            if not (np.all(np.isfinite(T.rotation)) and np.all(np.isfinite(T.translation))):
                raise InvalidPose(f"layout {name} contains NaN or infinity")
        if self.workspace is None:
            object.__setattr__(self, "workspace", workspace_around(self.T_world_effector_start))
        if not self.box.contains(self.T_world_effector_start.translation):
            raise InvalidPose("the effector start lies outside the layout's workspace")

    @property
    def box(self) -> Workspace:
        """The workspace (never None once the layout is built)."""
        assert self.workspace is not None
        return self.workspace

    @property
    def T_hand_tip(self) -> pin.SE3:
        """The wand in the hand frame: along +x, ``wand_length_m`` long, no rotation."""
        return pin.SE3(np.eye(3), np.array([self.wand_length_m, 0.0, 0.0]))

    @property
    def T_world_hand_start(self) -> pin.SE3:
        """The hand's start pose: same orientation as the effector, L behind it along its -x."""
        return self.T_world_effector_start * self.T_hand_tip.inverse()

    @property
    def T_base_effector_start(self) -> pin.SE3:
        """The effector start in the robot base frame (what the robot is asked for)."""
        return self.T_world_base.inverse() * self.T_world_effector_start


def _camera_for(T_world_effector: pin.SE3, T_world_hand: pin.SE3) -> tuple[Vec3, Vec3]:
    """A participant's eye behind the hand, at head height, looking at the effector."""
    away = T_world_hand.translation - T_world_effector.translation
    away[2] = 0.0
    norm = float(np.linalg.norm(away))
    away = away / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
    eye = T_world_hand.translation + EYE_BEHIND_HAND_M * away + np.array([0, 0, EYE_ABOVE_HAND_M])
    look = T_world_effector.translation
    return (
        (float(eye[0]), float(eye[1]), float(eye[2])),
        (float(look[0]), float(look[1]), float(look[2])),
    )


def layout_for_effector_start(
    T_world_effector_start: pin.SE3,
    wand_length_m: float = DEFAULT_WAND_LENGTH_M,
    T_world_base: pin.SE3 | None = None,
    robot_name: str = "gen3",
    workspace: Workspace | None = None,
) -> Layout:
    """A layout around a given effector start pose, with the camera derived from it."""
    T_world_base = pin.SE3.Identity() if T_world_base is None else T_world_base
    T_hand_tip = pin.SE3(np.eye(3), np.array([wand_length_m, 0.0, 0.0]))
    eye, look = _camera_for(T_world_effector_start, T_world_effector_start * T_hand_tip.inverse())
    return Layout(
        T_world_effector_start=T_world_effector_start,
        wand_length_m=wand_length_m,
        T_world_base=T_world_base,
        eye_position_world=eye,
        look_at_world=look,
        robot_name=robot_name,
        workspace=workspace,
    )


def facing_orientation(position_base: FloatArray, R_reference: FloatArray) -> FloatArray:
    """The rotation closest to ``R_reference`` whose x axis points horizontally at the base axis.

    The base's z axis is the robot's vertical axis; the hand must be further out than the
    effector, so the effector's x axis (the wand direction) points back towards that axis.
    """
    towards = -np.array([position_base[0], position_base[1], 0.0], dtype=np.float64)
    norm = float(np.linalg.norm(towards))
    towards = towards / norm if norm > 1e-9 else np.array([-1.0, 0.0, 0.0])
    x_ref = R_reference[:, 0]
    # Smallest rotation taking the reference x axis onto `towards`, applied to the whole frame.
    axis = np.cross(x_ref, towards)
    sin_a = float(np.linalg.norm(axis))
    cos_a = float(np.dot(x_ref, towards))
    if sin_a < 1e-9:
        if cos_a > 0:
            return np.array(R_reference, dtype=np.float64)
        # Opposite: half a turn about the vertical axis.
        return pin.exp3(np.array([0.0, 0.0, math.pi])) @ R_reference
    rotation = pin.exp3(axis / sin_a * math.atan2(sin_a, cos_a))
    return rotation @ R_reference


def default_layout(
    robot_name: str = "gen3", wand_length_m: float = DEFAULT_WAND_LENGTH_M
) -> Layout:
    """The default workspace for ``robot_name``, its base at the world origin.

    For the Gen3 the effector start is :data:`GEN3_EFFECTOR_START_M` oriented by
    :func:`wand_rotation` (:data:`GEN3_WAND_PITCH_DEG`, :data:`GEN3_TOOL_ROLL_DEG`). Other arms
    start at their ``q_home`` effector position, re-oriented as little as possible so that the
    wand points back at the robot's vertical axis (see :func:`facing_orientation`).
    """
    if robot_name == "gen3":
        T_base_effector = pin.SE3(
            wand_rotation(GEN3_WAND_PITCH_DEG, GEN3_TOOL_ROLL_DEG), np.array(GEN3_EFFECTOR_START_M)
        )
        box = Workspace(GEN3_WORKSPACE_LOWER_M, GEN3_WORKSPACE_UPPER_M, GEN3_TABLE_Z_M)
        return layout_for_effector_start(
            T_base_effector, wand_length_m, robot_name=robot_name, workspace=box
        )
    else:
        from robot.model import load_robot  # only needed for the other arms

        robot = load_robot(robot_name)
        T_home = robot.forward(robot.q_home)
        rotation = facing_orientation(T_home.translation, T_home.rotation)
        T_base_effector = pin.SE3(rotation, np.array(T_home.translation))
    return layout_for_effector_start(T_base_effector, wand_length_m, robot_name=robot_name)
