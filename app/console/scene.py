"""The 3-D scene, drawn the same way into the console's viser server and the participant's.

:class:`Scene` builds every node of the scene on one viser server and moves them from a
:class:`app.console.runtime.ViewState` and the arm's link poses (computed once per frame by the
viewer, for both scenes). Nothing here reads the runtime or sends commands.

What makes the three cubes readable in every phase (issue 13): they are nested, not equal, so
that when they coincide (the robot on its desired pose, a target in tolerance) each still shows:

- the desired effector: a solid dark blue cube, a little larger than the arm's last link
  (8 cm across on the Gen3);
- the robot's current effector: a larger translucent magenta cube with opaque magenta edges,
  through which the blue one shows;
- the target: the largest, thick red edges and faint far faces; while the robot is within
  tolerance it turns green with a green halo (three rings), and for :data:`FLASH_S` after a
  target is reached larger green rings stay where it was.

The arm's last two links are drawn translucent, so the cubes at the wrist are not hidden by it.
Depth: a table the size of the layout's workspace footprint at its table height (with a 10 cm
grid and a pedestal under the base), a drop-line from each cube to the table and a coloured
footprint ("shadow") of each cube on it. The desired cube's drop-line and footprint go with the
feedback: removing feedback hides exactly the blue cube and the wand.

The participant's scene is cheap to draw (its browser may render WebGL in software): two plain
lights instead of viser's environment map and cascaded lights, an opaque toon-shaded table and
its grid as thin lines (``benchmarks/participant_frames.py`` measures what each costs).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import viser
import viser._messages as _viser_messages

from app.experiment.frames import pose_values

if TYPE_CHECKING:
    from app.console.runtime import ViewState
    from app.experiment.layout import Layout
    from robot.model import LinkVisual, RobotModel

FloatArray = npt.NDArray[np.float64]

#: Edge of the desired (blue, solid) cube, metres: a little larger than the Gen3's last link
#: (8 cm across).
DESIRED_SIZE_M = 0.085
#: Edge of the current effector's (magenta, translucent) cube, metres.
EFFECTOR_SIZE_M = 0.105
#: Edge of the target's shell (red, green in tolerance), metres.
TARGET_SIZE_M = 0.13
#: Edge of the held cube (Direct mode) and of the old equal cubes, metres.
HELD_SIZE_M = 0.06
#: Radius of the drawn wand, metres.
WAND_RADIUS_M = 0.006
#: Radius of the green halo around a target in tolerance, and of the flash when reached (m).
HALO_RADIUS_M = 0.11
FLASH_RADIUS_M = 0.16
#: How long the green flash stays where a target was reached (s).
FLASH_S = 0.6
#: Opacity of the arm's last links (the cubes sit at the wrist).
LAST_LINK_OPACITY = 0.3
#: How many of the arm's last drawn links are translucent.
TRANSLUCENT_LINKS = 2

EFFECTOR_RGB = (255, 120, 230)  # light magenta
EFFECTOR_OPACITY = 0.45
DESIRED_RGB = (10, 30, 140)  # dark blue
TARGET_RGB = (220, 30, 30)
TARGET_OK_RGB = (30, 190, 60)
TARGET_OPACITY = 0.18
HAND_RGB = (200, 170, 120)
START_RGB = (250, 200, 0)
TABLE_RGB = (150, 120, 90)
#: The participant's opaque table: about the translucent one's colour over the white background.
TABLE_LIGHT_RGB = (228, 216, 200)
WORKSPACE_RGB = (90, 160, 230)
PEDESTAL_RGB = (110, 110, 115)
DROP_LINE_RGB = (70, 70, 70)
#: Edge lines (world thickness, metres).
EDGE_THICKNESS_M = 0.004
#: The footprints' height above the table, metres (above the grid, below anything else).
FOOTPRINT_LIFT_M = 0.004
#: The table's margin around the workspace footprint (and the robot's base), metres.
TABLE_MARGIN_M = 0.1
#: The participant's table grid: its lines' colour and width (m).
GRID_RGB = (120, 95, 70)
GRID_THICKNESS_M = 0.0015
#: The participant's two plain lights (app.console.scene.Scene._build_plain_lights).
HEMISPHERE_INTENSITY = 1.6
KEY_LIGHT_INTENSITY = 1.8

#: What each scene handle was last sent: (position, wxyz) as tuples of floats.
Sent = dict[int, tuple[tuple[float, ...], tuple[float, ...]]]

#: A node that moved less than this since it was last sent, and turned less than
#: :data:`MIN_TURN_RAD`, is not sent again (m): a servo settling on its goal, or tremor, would
#: otherwise cost a message per node and frame for motion nobody can see (0.1 mm at arm's length
#: is far below a pixel).
MIN_MOVE_M = 1e-4
#: The smallest turn sent (rad, about 0.06 deg).
MIN_TURN_RAD = 1e-3
#: |<q_sent, q>| at or above this: turned less than MIN_TURN_RAD (the angle is 2 acos |<.,.>|).
_MIN_TURN_COS = math.cos(MIN_TURN_RAD / 2.0)


def _moved(last: tuple[float, ...], new: tuple[float, ...]) -> bool:
    dx, dy, dz = new[0] - last[0], new[1] - last[1], new[2] - last[2]
    return dx * dx + dy * dy + dz * dz >= MIN_MOVE_M * MIN_MOVE_M


def _turned(last: tuple[float, ...], new: tuple[float, ...]) -> bool:
    dot = last[0] * new[0] + last[1] * new[1] + last[2] * new[2] + last[3] * new[3]
    return abs(dot) < _MIN_TURN_COS


class PoseQueue:
    """Sends scene nodes' poses the cheap way: one viser message per changed vector.

    viser's own ``handle.position = ...`` casts the value and compares it with ``np.allclose``
    before queueing the same message; measured on this machine that is about 10x the cost of
    the message itself (0.5 ms against 0.05 ms a node under load, and a frame moves about 20
    nodes in each of two servers, all while holding the GIL the control loop and the pose
    stream need). The comparison is done once here, on plain tuples, against what was sent
    last; then the node's state is written and the message queued exactly as viser's setter
    does (``SetPositionMessage`` / ``SetOrientationMessage`` through the scene's queue, which
    stamps the owner). A viser whose handles lack those internals gets the public setters
    (:attr:`direct` False), which send the same messages.
    """

    def __init__(self, probe: Any) -> None:
        self.direct = self._supports(probe)

    @staticmethod
    def _supports(handle: Any) -> bool:
        impl = getattr(handle, "_impl", None)
        api = getattr(impl, "api", None)
        return (
            callable(getattr(api, "_queue_scene_message", None))
            and isinstance(getattr(impl, "position", None), np.ndarray)
            and isinstance(getattr(impl, "wxyz", None), np.ndarray)
            and isinstance(getattr(impl, "name", None), str)
            and hasattr(_viser_messages, "SetPositionMessage")
            and hasattr(_viser_messages, "SetOrientationMessage")
        )

    def position(self, handle: Any, position: tuple[float, ...]) -> None:
        if not self.direct:
            handle.position = position
            return
        impl = handle._impl
        impl.position[:] = position
        impl.api._queue_scene_message(
            _viser_messages.SetPositionMessage(impl.name, position)  # type: ignore[arg-type]
        )

    def wxyz(self, handle: Any, wxyz: tuple[float, ...]) -> None:
        if not self.direct:
            handle.wxyz = wxyz
            return
        impl = handle._impl
        impl.wxyz[:] = wxyz
        impl.api._queue_scene_message(
            _viser_messages.SetOrientationMessage(impl.name, wxyz)  # type: ignore[arg-type]
        )


#: The public setters (a handle without viser's internals, or no queue given).
_PUBLIC = PoseQueue(None)


def place(handle: Any, T: pin.SE3, sent: Sent | None, queue: PoseQueue | None = None) -> None:
    """Move a scene handle to a world pose (wxyz through app.experiment.frames); a node that
    moved less than :data:`MIN_MOVE_M` and turned less than :data:`MIN_TURN_RAD` since it was
    last sent: nothing sent.

    Every message goes to every client, built while this thread holds the GIL that the control
    loop and the pose stream need: the nodes that did not move (a still arm, a target waiting
    to be reached) send nothing. The comparison is on plain tuples against what was sent last
    (``sent``, per handle); None for a handle that clients move too (the gizmo), which is
    compared with the handle's own state instead (exactly: a drag may have moved it).
    """
    values = pose_values(T)
    position, wxyz = tuple(values[:3]), tuple(values[3:])
    if sent is None:
        if not np.array_equal(handle.position, position):
            handle.position = position
        if not np.array_equal(handle.wxyz, wxyz):
            handle.wxyz = wxyz
        return
    queue = queue or _PUBLIC
    last = sent.get(id(handle))
    if last is None:
        queue.position(handle, position)
        queue.wxyz(handle, wxyz)
        sent[id(handle)] = (position, wxyz)
        return
    moved, turned = _moved(last[0], position), _turned(last[1], wxyz)
    if not moved and not turned:
        return
    if moved:
        queue.position(handle, position)
    if turned:
        queue.wxyz(handle, wxyz)
    sent[id(handle)] = (position if moved else last[0], wxyz if turned else last[1])


def _set_position(
    handle: Any, position: tuple[float, ...], sent: Sent, queue: PoseQueue | None = None
) -> None:
    """Move a node that never rotates (a footprint) when its position changed."""
    last = sent.get(id(handle))
    if last is None or last[0] != position:
        (queue or _PUBLIC).position(handle, position)
        sent[id(handle)] = (position, ())


def cube_edges(size_m: float) -> npt.NDArray[np.float32]:
    """The 12 edges of a cube of edge ``size_m`` centred at the origin, (12, 2, 3)."""
    h = size_m / 2.0
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.array([[corners[a], corners[b]] for a, b in edges], dtype=np.float32)


def halo_rings(radius_m: float, segments: int = 48) -> npt.NDArray[np.float32]:
    """Three circles of ``radius_m`` about the origin (in the xy, xz and yz planes) as line
    segments, (3 * segments, 2, 3): a halo that reads from any eye point."""
    a = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    c, s = radius_m * np.cos(a), radius_m * np.sin(a)
    zero = np.zeros_like(a)
    rings = [np.stack(axes, axis=1) for axes in ((c, s, zero), (c, zero, s), (zero, c, s))]
    return np.concatenate([np.stack([ring[:-1], ring[1:]], axis=1) for ring in rings]).astype(
        np.float32
    )


#: The held stick's grip in the hand frame: along the hand's +x axis (the cylinder is along z).
_GRIP = pin.SE3(pin.exp3(np.array([0.0, np.pi / 2, 0.0])), np.zeros(3))


def wand_pose(T_world_hand: pin.SE3, T_world_tip: pin.SE3) -> tuple[pin.SE3, float]:
    """Pose of a cylinder (axis z, centred) joining the hand to the tip, and its length (m)."""
    a = T_world_hand.translation
    b = T_world_tip.translation
    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return pin.SE3(np.eye(3), a.copy()), 0.0
    z = axis / length
    # Any rotation taking +z onto the stick direction (the cylinder is symmetric about z).
    rotation = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), z).toRotationMatrix()
    return pin.SE3(rotation, (a + b) / 2.0), length


def grid_lines(lo: FloatArray, hi: FloatArray, z: float, cell: float) -> npt.NDArray[np.float32]:
    """Segments of a grid of ``cell`` squares over the rectangle ``lo``..``hi`` (x, y) at
    height ``z``, its lines on the multiples of ``cell`` and the rectangle's border."""

    def ticks(a: float, b: float) -> list[float]:
        inner = np.arange(math.ceil(a / cell), math.floor(b / cell) + 1) * cell
        return sorted({a, b, *(float(v) for v in inner if a < v < b)})

    xs, ys = ticks(float(lo[0]), float(hi[0])), ticks(float(lo[1]), float(hi[1]))
    segments = [((x, ys[0], z), (x, ys[-1], z)) for x in xs]
    segments += [((xs[0], y, z), (xs[-1], y, z)) for y in ys]
    return np.array(segments, dtype=np.float32)


def _rgb(rgba: tuple[float, float, float, float]) -> tuple[int, int, int]:
    return (int(rgba[0] * 255), int(rgba[1] * 255), int(rgba[2] * 255))


def _mm(values: FloatArray) -> tuple[float, ...]:
    """A position rounded to 1 mm: the depth cues send nothing for sub-millimetre tremor."""
    return tuple(round(v, 3) for v in values.tolist())


class Scene:
    """Every node of the scene on ``server``, moved by :meth:`draw`.

    Args:
        server: the viser server to draw into (the console's or the participant's).
        robot: the arm (its visuals, minus the effector's own: the magenta cube stands for it).
        layout: the workspace (table, box, start marker, camera).
        participant: True for the participant's view: the held cube in Direct mode is drawn as
            its edges only, so it never fills the foreground of the participant's eye point.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        robot: RobotModel,
        layout: Layout,
        participant: bool = False,
    ) -> None:
        self.server = server
        self.layout = layout
        self.participant = participant
        self._sent: Sent = {}
        self._flash_until = -float("inf")
        self._last_target: tuple[int | None, int | None, pin.SE3 | None] = (None, None, None)
        self._drop_key: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] | None = None
        scene = server.scene
        scene.set_up_direction("+z")
        if participant:
            self._build_plain_lights()
        else:
            # No shadow maps: rendering them doubles a frame's cost in software WebGL (this
            # machine's Chromium; benchmarks/view.py), and the footprints under the cubes are
            # the depth cue.
            scene.configure_default_lights(enabled=True, cast_shadow=False)
        self._build_table()
        cam = server.initial_camera
        cam.position = layout.eye_position_world
        cam.look_at = layout.look_at_world
        cam.up = (0.0, 0.0, 1.0)

        # The effector's own visual is left out: the magenta cube stands for the effector, as in
        # the paper's AR view, and an opaque tool would hide it.
        self.visuals: tuple[LinkVisual, ...] = tuple(
            v for v in robot.visuals if v.frame_id != robot.ee_frame_id
        )
        last = len(self.visuals) - TRANSLUCENT_LINKS
        self.link_handles = [
            scene.add_mesh_simple(
                f"/robot/link_{i}_{v.frame_name}",
                vertices=np.asarray(v.mesh.vertices, dtype=np.float32),
                faces=np.asarray(v.mesh.faces, dtype=np.uint32),
                color=_rgb(v.rgba),
                flat_shading=False,
                opacity=LAST_LINK_OPACITY if i >= last else None,
            )
            for i, v in enumerate(self.visuals)
        ]
        self.desired = scene.add_box(
            "/cubes/desired", color=DESIRED_RGB, dimensions=(DESIRED_SIZE_M,) * 3
        )
        self._queue = PoseQueue(self.desired)
        self.effector = scene.add_box(
            "/cubes/effector",
            color=EFFECTOR_RGB,
            dimensions=(EFFECTOR_SIZE_M,) * 3,
            opacity=EFFECTOR_OPACITY,
        )
        scene.add_line_segments(
            "/cubes/effector/edges",
            points=cube_edges(EFFECTOR_SIZE_M),
            colors=EFFECTOR_RGB,
            thickness=EDGE_THICKNESS_M * 1.5,
        )
        self.target = self._target_shell("/cubes/target", TARGET_RGB, visible=True)
        self.target_ok = self._target_shell("/cubes/target_ok", TARGET_OK_RGB, visible=False)
        # Rings, not a translucent sphere: a sphere's faces would tint the cubes inside it.
        self.halo = scene.add_line_segments(
            "/cubes/target_ok/halo",
            points=halo_rings(HALO_RADIUS_M),
            colors=TARGET_OK_RGB,
            thickness=EDGE_THICKNESS_M,
        )
        self.flash = scene.add_line_segments(
            "/cubes/flash",
            points=halo_rings(FLASH_RADIUS_M),
            colors=TARGET_OK_RGB,
            thickness=EDGE_THICKNESS_M * 2,
            visible=False,
        )
        self.wand = scene.add_cylinder(
            "/hand/wand", radius=WAND_RADIUS_M, height=1.0, color=DESIRED_RGB, visible=False
        )
        if participant:
            # Edges only: the participant holds the real object; a solid cube 0.6 m from the
            # eye would cover the arm.
            self.held_cube: Any = scene.add_line_segments(
                "/hand/held_cube",
                points=cube_edges(HELD_SIZE_M),
                colors=HAND_RGB,
                thickness=0.002,
                visible=False,
            )
        else:
            self.held_cube = scene.add_box(
                "/hand/held_cube",
                color=HAND_RGB,
                dimensions=(HELD_SIZE_M,) * 3,
                opacity=0.8,
                visible=False,
            )
        self.held_stick_grip = scene.add_cylinder(
            "/hand/held_grip", radius=0.015, height=0.12, color=HAND_RGB, visible=False
        )
        self.start_marker = scene.add_icosphere(
            "/start_marker", radius=0.02, color=START_RGB, opacity=0.7, visible=False
        )
        place(self.start_marker, layout.T_world_hand_start, self._sent, self._queue)
        self._build_depth_cues()

    # --- building -----------------------------------------------------------------------------
    def _build_plain_lights(self) -> None:
        """The participant's lighting: a hemisphere light and one directional light, no
        environment map and none of viser's default (cascaded) lights.

        The environment map's image-based lighting is sampled for every pixel of every lit
        surface; in software WebGL it cost the participant's page most of its frames
        (``benchmarks/participant_frames.py``: about 5x more frames without it). Two plain
        lights keep every face lit (the hemisphere's ground colour lights the faces turned
        down) and the colours the cubes are told apart by.
        """
        scene = self.server.scene
        scene.configure_default_lights(enabled=False, cast_shadow=False)
        scene.configure_environment_map(None)
        scene.add_light_hemisphere(
            "/lights/sky",
            sky_color=(255, 255, 255),
            ground_color=(150, 150, 150),
            intensity=HEMISPHERE_INTENSITY,
        )
        # From above, behind the eye point: the faces the participant sees are the lit ones.
        eye = np.array(self.layout.eye_position_world, dtype=float)
        look = np.array(self.layout.look_at_world, dtype=float)
        key = look + (eye - look) * 2.0 + np.array([0.0, 0.4, 1.5])
        scene.add_light_directional(
            "/lights/key",
            color=(255, 255, 255),
            intensity=KEY_LIGHT_INTENSITY,
            position=(float(key[0]), float(key[1]), float(key[2])),
            cast_shadow=False,
        )

    def _target_shell(self, name: str, rgb: tuple[int, int, int], visible: bool) -> Any:
        scene = self.server.scene
        shell = scene.add_box(
            name,
            color=rgb,
            dimensions=(TARGET_SIZE_M,) * 3,
            opacity=TARGET_OPACITY,
            # Its far faces only: a translucent face in front would write depth over the
            # translucent magenta cube inside it and hide it (three.js draws transparent
            # objects with depth writes, sorted by their centres, which coincide here).
            side="back",
            visible=visible,
        )
        scene.add_line_segments(
            f"{name}/edges",
            points=cube_edges(TARGET_SIZE_M),
            colors=rgb,
            thickness=EDGE_THICKNESS_M * 1.5,
        )
        return shell

    def _build_table(self) -> None:
        """The table under the workspace box (and the arm's base), its grid, the pedestal the
        base stands on, and the workspace box's 12 edges."""
        scene = self.server.scene
        box = self.layout.box
        base = self.layout.T_world_base.translation
        lo = np.minimum(np.array(box.lower_m[:2]), base[:2] - 0.15) - TABLE_MARGIN_M
        hi = np.maximum(np.array(box.upper_m[:2]), base[:2] + 0.15) + TABLE_MARGIN_M
        centre = (lo + hi) / 2.0
        size = hi - lo
        z = box.table_z_m
        self.table = scene.add_box(
            "/table/top",
            color=TABLE_LIGHT_RGB if self.participant else TABLE_RGB,
            dimensions=(float(size[0]), float(size[1]), 0.02),
            position=(float(centre[0]), float(centre[1]), z - 0.01),
            # The participant's table opaque: nothing is seen through it from the eye point,
            # and a translucent table is blended over most of the picture every frame. Toon
            # (Lambert-like) shading: it covers half the picture, and a flat top lit from one
            # side looks the same without the standard material's per-pixel reflections.
            opacity=None if self.participant else 0.55,
            material="toon5" if self.participant else "standard",
        )
        if self.participant:
            # The 10 cm grid as thin lines: viser's grid is a shaded plane (and a shadow
            # plane) over the whole table, computed for each of its pixels every frame.
            scene.add_line_segments(
                "/table/grid",
                points=grid_lines(lo, hi, z + 0.001, 0.1),
                colors=GRID_RGB,
                thickness=GRID_THICKNESS_M,
            )
        else:
            scene.add_grid(
                "/table/grid",
                width=float(size[0]),
                height=float(size[1]),
                cell_size=0.1,
                section_size=0.5,
                position=(float(centre[0]), float(centre[1]), z + 0.001),
            )
        pedestal = float(base[2] - z)
        if pedestal > 0.01:
            scene.add_cylinder(
                "/table/pedestal",
                radius=0.07,
                height=pedestal,
                color=PEDESTAL_RGB,
                position=(float(base[0]), float(base[1]), z + pedestal / 2.0),
            )
        blo, bhi = np.array(box.lower_m), np.array(box.upper_m)
        corners = np.array(
            [
                [x, y, zz]
                for x in (blo[0], bhi[0])
                for y in (blo[1], bhi[1])
                for zz in (max(blo[2], box.floor_z_m), bhi[2])
            ]
        )
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        scene.add_line_segments(
            "/workspace",
            points=np.array([[corners[a], corners[b]] for a, b in edges], dtype=np.float32),
            colors=WORKSPACE_RGB,
            thickness=0.006,  # metres
        )

    def _build_depth_cues(self) -> None:
        scene = self.server.scene
        z = self.layout.box.table_z_m + FOOTPRINT_LIFT_M

        def footprint(name: str, rgb: tuple[int, int, int], size: float) -> Any:
            return scene.add_box(
                name,
                color=rgb,
                dimensions=(size, size, 0.002),
                opacity=0.5,
                position=(0.0, 0.0, z),
                visible=False,
                cast_shadow=False,
                receive_shadow=False,
            )

        self.footprints = {
            "desired": footprint("/depth/desired", DESIRED_RGB, DESIRED_SIZE_M),
            "effector": footprint("/depth/effector", EFFECTOR_RGB, EFFECTOR_SIZE_M),
            "target": footprint("/depth/target", TARGET_RGB, TARGET_SIZE_M),
            "target_ok": footprint("/depth/target_ok", TARGET_OK_RGB, TARGET_SIZE_M),
        }
        # One node for the three drop-lines (desired, effector, target): one message per frame
        # at most; a hidden cube's line is collapsed onto the table. Neutral grey: the
        # footprints carry the colours.
        self.drop_lines = scene.add_line_segments(
            "/depth/drop_lines",
            points=np.zeros((3, 2, 3), dtype=np.float32),
            colors=DROP_LINE_RGB,
            thickness=0.003,
        )

    # --- drawing ------------------------------------------------------------------------------
    def draw(self, view: ViewState, link_poses: list[pin.SE3]) -> None:
        """Move every node to ``view`` (world frame W); ``link_poses``: T_world_mesh per
        visual of :attr:`visuals`. Call inside ``server.atomic()``."""
        for handle, T in zip(self.link_handles, link_poses, strict=True):
            place(handle, T, self._sent, self._queue)
        place(self.effector, view.T_world_effector, self._sent, self._queue)
        self._draw_desired(view)
        self._draw_target(view)
        self._draw_hand(view)
        self.start_marker.visible = view.show_start_marker
        self._draw_depth(view)

    def move_desired(self, T_world_desired: pin.SE3) -> None:
        """The desired cube alone to a new pose, if it is shown (the viewer's fast lane: its
        full frame shows, hides and moves everything else, the wand and the depth cues)."""
        if self.desired.visible:
            place(self.desired, T_world_desired, self._sent, self._queue)

    # A hidden node is not moved (nothing to send); it is placed before it is shown again.

    def _draw_desired(self, view: ViewState) -> None:
        show = view.feedback and view.T_world_desired is not None
        if show and view.T_world_desired is not None:
            place(self.desired, view.T_world_desired, self._sent, self._queue)
        self.desired.visible = show
        wand = show and view.mode == "wand" and view.T_world_hand is not None
        if wand and view.T_world_hand is not None and view.T_world_desired is not None:
            T, length = wand_pose(view.T_world_hand, view.T_world_desired)
            place(self.wand, T, self._sent, self._queue)
            length = max(round(length, 4), 1e-4)  # 0.1 mm steps: no message for tremor
            if self.wand.height != length:
                self.wand.height = length
        self.wand.visible = wand

    def _draw_target(self, view: ViewState) -> None:
        T_target = view.T_world_target
        shown = self.target_ok if view.in_tolerance else self.target
        hidden = self.target if view.in_tolerance else self.target_ok
        if T_target is not None:
            place(shown, T_target, self._sent, self._queue)
        shown.visible = T_target is not None
        hidden.visible = False
        # A target reached: the next one is shown (same trial, the index moved on). The flash
        # stays where the reached one was, so success is seen even as the target jumps away.
        trial, index, T_last = self._last_target
        now = time.monotonic()
        if (
            T_last is not None
            and view.trial_number == trial
            and index is not None
            and view.target_index is not None
            and view.target_index > index
        ):
            place(self.flash, T_last, self._sent, self._queue)
            self._flash_until = now + FLASH_S
        self._last_target = (view.trial_number, view.target_index, T_target)
        self.flash.visible = now < self._flash_until

    def _draw_hand(self, view: ViewState) -> None:
        T_hand = view.T_world_hand
        cube = T_hand is not None and view.mode == "direct"
        stick = T_hand is not None and view.mode == "wand"
        if cube and T_hand is not None:
            place(self.held_cube, T_hand, self._sent, self._queue)
        if stick and T_hand is not None:
            # The grip lies along the hand's +x axis, the wand's direction.
            place(self.held_stick_grip, T_hand.act(_GRIP), self._sent, self._queue)
        self.held_cube.visible = cube
        self.held_stick_grip.visible = stick

    def _draw_depth(self, view: ViewState) -> None:
        """Footprints on the table under each shown cube and the drop-lines down to it."""
        z_table = round(self.layout.box.table_z_m + FOOTPRINT_LIFT_M, 3)
        desired = view.T_world_desired if view.feedback else None
        cubes = (
            ("desired", desired),
            ("effector", view.T_world_effector),
            ("target", view.T_world_target),
        )
        # Plain tuples (1 mm steps), compared with what was sent: an array is built only for a
        # message.
        lines: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
        if view.T_world_target is not None:
            # Green in tolerance, as the target: two nodes shown in turn (as the shells).
            self.footprints["target" if view.in_tolerance else "target_ok"].visible = False
        for name, T in cubes:
            if name == "target" and view.in_tolerance:
                name = "target_ok"
            node = self.footprints[name]
            if T is None:
                node.visible = False
                lines.append(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
                continue
            p = _mm(T.translation)
            foot = (p[0], p[1], z_table)
            _set_position(node, foot, self._sent, self._queue)
            node.visible = True
            lines.append((p, foot))
        if view.T_world_target is None:
            self.footprints["target_ok"].visible = False
        key = tuple(lines)
        if key != self._drop_key:
            self.drop_lines.points = np.array(lines, dtype=np.float32)
            self._drop_key = key
