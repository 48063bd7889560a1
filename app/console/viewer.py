"""The console's viser scene (the headset view) and the experimenter's GUI.

The viewer only sends commands to :class:`app.console.runtime.Runtime` and reads its snapshots. A
display thread redraws the scene at ``display_rate_hz`` from the latest snapshot, so drawing never
slows the control loop, and batches each frame's updates in ``server.atomic()``.

Colours follow the paper: the robot's effector light magenta and semi-transparent, the desired
effector dark blue, the target red (green while the robot is within tolerance), all cubes of the
same size. In Wand mode a stick joins the hand to the desired effector. Removing feedback hides
the blue cube and the wand, nothing else.
"""

from __future__ import annotations

import contextlib
import html
import logging
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import viser
import viser.uplot

from app.console.gizmo import HandGizmo
from app.errors import WandError
from app.experiment.frames import (
    pose_values,
    position_wxyz_from_se3,
)

if TYPE_CHECKING:
    from app.console.runtime import Runtime, ViewState

FloatArray = npt.NDArray[np.float64]

#: Edge of the three cubes (effector, desired, target) and of the held cube, metres.
CUBE_SIZE_M = 0.06
#: Radius of the drawn wand, metres.
WAND_RADIUS_M = 0.006

EFFECTOR_RGB = (255, 120, 230)  # light magenta
EFFECTOR_OPACITY = 0.5
DESIRED_RGB = (10, 30, 140)  # dark blue
TARGET_RGB = (220, 30, 30)
TARGET_OK_RGB = (30, 190, 60)
HAND_RGB = (200, 170, 120)
START_RGB = (250, 200, 0)

TABLE_RGB = (150, 120, 90)
WORKSPACE_RGB = (90, 160, 230)
#: The emergency stop's key in the console (viser hotkey; also in the command palette).
ESTOP_HOTKEY: Final = "space"

#: How many points the live error plot keeps.
PLOT_POINTS = 300

#: A view not updated for this long says "view stale" over the scene (s).
STALE_AFTER_S = 0.5
#: How often a drawn frame renews the heartbeat that keeps "view stale" away (s).
HEARTBEAT_PERIOD_S = 0.1
#: At most one logged traceback per this many seconds from the drawing thread (the others are
#: counted): a frame that fails at 45 Hz would otherwise flood the log.
ERROR_LOG_PERIOD_S = 5.0

log = logging.getLogger("wand_teleop.viewer")


def stale_overlay_html(beat: int) -> str:
    """The panel's heartbeat: an overlay over the whole page that the browser itself shows
    ``STALE_AFTER_S`` after it was last replaced.

    A CSS animation with that delay turns it visible; every heartbeat sends new content (the
    beat number changes), which makes the client rebuild the element and restart the delay.
    So the browser shows "view stale" whatever stopped the updates (the drawing thread
    failing, the server stopped or unreachable) while viser's badge may still say
    "Connected". No script runs: viser renders this HTML as it is.
    """
    return (
        "<style>@keyframes wand-view-stale{from{visibility:hidden}to{visibility:visible}}"
        ".wand-view-stale{position:fixed;inset:0;z-index:10000;pointer-events:none;"
        "display:flex;align-items:center;justify-content:center;visibility:hidden;"
        "background:rgba(60,60,60,0.35);"
        f"animation:wand-view-stale 0s linear {STALE_AFTER_S}s forwards}}"
        ".wand-view-stale span{background:#b00020;color:#fff;font:bold 28px sans-serif;"
        "padding:12px 24px;border-radius:6px}</style>"
        f'<div class="wand-view-stale" data-beat="{beat}">'
        f"<span>view stale: not updated for {STALE_AFTER_S:g} s</span></div>"
    )


def _rgb(rgba: tuple[float, float, float, float]) -> tuple[int, int, int]:
    return (int(rgba[0] * 255), int(rgba[1] * 255), int(rgba[2] * 255))


#: What each scene handle was last sent: (position, wxyz) as tuples of floats.
_Sent = dict[int, tuple[tuple[float, ...], tuple[float, ...]]]


def _place(handle: Any, T: pin.SE3, sent: _Sent | None) -> None:
    """Move a scene handle to a world pose (wxyz through app.experiment.frames); unchanged:
    nothing sent.

    Every assignment is a message to every client, built while this thread holds the GIL that
    the control loop and the pose stream need: the nodes that did not move (a still arm, a
    target waiting to be reached) send nothing. The comparison is on plain tuples against what
    was sent last (``sent``, per handle); None for a handle that clients move too (the
    gizmo), which is compared with the handle's own state instead.
    """
    values = pose_values(T)
    position, wxyz = tuple(values[:3]), tuple(values[3:])
    if sent is None:
        if not np.array_equal(handle.position, position):
            handle.position = position
        if not np.array_equal(handle.wxyz, wxyz):
            handle.wxyz = wxyz
        return
    last = sent.get(id(handle))
    if last is not None and last == (position, wxyz):
        return
    if last is None or last[0] != position:
        handle.position = position
    if last is None or last[1] != wxyz:
        handle.wxyz = wxyz
    sent[id(handle)] = (position, wxyz)


#: The held stick's grip in the hand frame: along the hand's +x axis (the cylinder is along z).
_GRIP = pin.SE3(pin.exp3(np.array([0.0, np.pi / 2, 0.0])), np.zeros(3))


def _wand_pose(T_world_hand: pin.SE3, T_world_tip: pin.SE3) -> tuple[pin.SE3, float]:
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


class ConsoleViewer:
    """Builds the scene and GUI on ``server`` and keeps them in sync with ``runtime``.

    Args:
        server: the viser server (owned by the caller).
        runtime: the session host (commands and snapshots).
        display_rate_hz: how often the scene is redrawn from a snapshot.
        questionnaire_url: the questionnaire page, linked from the GUI (None: no link).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        runtime: Runtime,
        display_rate_hz: float = 45.0,
        questionnaire_url: str | None = None,
    ) -> None:
        self.server = server
        self.runtime = runtime
        self.display_period_s = 1.0 / display_rate_hz
        self._sent: _Sent = {}  # what each scene handle was last sent (see _place)
        self.robot = runtime.robot
        self.layout = runtime.layout
        # Our own Pinocchio data: the robot model's data belongs to the control thread.
        self._data = self.robot.new_data()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._errors: deque[tuple[float, float, float]] = deque(maxlen=PLOT_POINTS)
        self._last_plot_t = 0.0
        self._gizmo_dragging = False
        self.frames_drawn = 0
        #: Frames whose drawing raised (logged, and drawing went on).
        self.frame_errors = 0
        self.last_frame_error: str | None = None
        self._last_error_log = -float("inf")
        self._beat = 0
        self._last_beat = -float("inf")
        self.questionnaire_url = questionnaire_url
        self._build_scene()
        self._build_gui()

    # --- scene --------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        box = self.layout.box
        lo, hi = np.array(box.lower_m), np.array(box.upper_m)
        # The table the arm stands over, where the targets are: all of them lie above it.
        scene.add_grid(
            "/table", width=3.0, height=3.0, cell_size=0.1, position=(0.0, 0.0, box.table_z_m)
        )
        scene.add_box(
            "/table/top",
            color=TABLE_RGB,
            dimensions=(3.0, 3.0, 0.01),
            position=(0.0, 0.0, box.table_z_m - 0.006),
            opacity=0.35,
        )
        # The workspace box the desired effector is kept in (drawn as its 12 edges).
        corners = np.array(
            [
                [x, y, z]
                for x in (lo[0], hi[0])
                for y in (lo[1], hi[1])
                for z in (max(lo[2], box.floor_z_m), hi[2])
            ]
        )
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        scene.add_line_segments(
            "/workspace",
            points=np.array([[corners[a], corners[b]] for a, b in edges], dtype=np.float32),
            colors=WORKSPACE_RGB,
            thickness=0.006,  # metres
        )
        cam = self.server.initial_camera
        cam.position = self.layout.eye_position_world
        cam.look_at = self.layout.look_at_world
        cam.up = (0.0, 0.0, 1.0)

        # The effector's own visual is left out: the magenta cube stands for the effector, as in
        # the paper's AR view, and an opaque tool would hide it.
        self.visuals = tuple(v for v in self.robot.visuals if v.frame_id != self.robot.ee_frame_id)
        self.link_handles = [
            scene.add_mesh_simple(
                f"/robot/link_{i}_{v.frame_name}",
                vertices=np.asarray(v.mesh.vertices, dtype=np.float32),
                faces=np.asarray(v.mesh.faces, dtype=np.uint32),
                color=_rgb(v.rgba),
                flat_shading=False,
            )
            for i, v in enumerate(self.visuals)
        ]
        size = (CUBE_SIZE_M, CUBE_SIZE_M, CUBE_SIZE_M)
        self.effector = scene.add_box(
            "/cubes/effector", color=EFFECTOR_RGB, dimensions=size, opacity=EFFECTOR_OPACITY
        )
        self.desired = scene.add_box("/cubes/desired", color=DESIRED_RGB, dimensions=size)
        self.target = scene.add_box("/cubes/target", color=TARGET_RGB, dimensions=size)
        self.target_ok = scene.add_box(
            "/cubes/target_ok", color=TARGET_OK_RGB, dimensions=size, visible=False
        )
        self.wand = scene.add_cylinder(
            "/hand/wand", radius=WAND_RADIUS_M, height=1.0, color=DESIRED_RGB, visible=False
        )
        self.held_cube = scene.add_box(
            "/hand/held_cube", color=HAND_RGB, dimensions=size, opacity=0.8, visible=False
        )
        self.held_stick_grip = scene.add_cylinder(
            "/hand/held_grip", radius=0.015, height=0.12, color=HAND_RGB, visible=False
        )
        self.start_marker = scene.add_icosphere(
            "/start_marker", radius=0.02, color=START_RGB, opacity=0.7, visible=False
        )
        _place(self.start_marker, self.layout.T_world_hand_start, self._sent)
        self._build_gizmo()

    def _build_gizmo(self) -> None:
        """The drag gizmo that can be the hand, its handles along the world axes by default
        (app.console.gizmo)."""
        p, q = position_wxyz_from_se3(self.layout.T_world_hand_start)
        self.gizmo = self.server.scene.add_transform_controls(
            "/gizmo_hand", scale=0.15, position=p, wxyz=q, depth_test=False, opacity=0.8
        )
        self.hand_gizmo = HandGizmo(self.gizmo, self.layout.T_world_hand_start)

        @self.gizmo.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            self._gizmo_dragging = event.phase != "end"
            T = self.hand_gizmo.hand_of(event.target.position, event.target.wxyz)
            # A drag claims the hand for this tab when no source drives it; another tab's drag
            # (or any drag while a stream drives) is refused and the refusal shown.
            self._command(self.runtime.submit_gizmo_pose, T, event.client_id)
            if event.phase == "end":
                self.hand_gizmo.drag_ended()

    def hand_to_start(self, client_id: int | None = None) -> None:
        """The panel's "Hand to start": the gizmo hand at the start pose, submitted as this
        tab's gizmo (a trial waiting for the start then begins; during a trial the jump guard
        holds the jump and re-anchors, so the arm does not jump).

        Raises:
            SourceConflict: another source (a stream, another tab) drives the hand.
        """
        T = self.layout.T_world_hand_start
        self.runtime.submit_gizmo_pose(T, "" if client_id is None else client_id)
        self.hand_gizmo.place(T)

    def set_gizmo_world_axes(self, world_axes: bool) -> None:
        """The gizmo's handles along the world axes (True) or the hand's."""
        self.hand_gizmo.set_world_axes(world_axes)

    # --- GUI ----------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        """The experimenter's panel (app.console.panel); the viewer keeps the handles that
        its drawing uses."""
        from app.console.panel import Panel

        self.panel = Panel(
            self.server,
            self.runtime,
            questionnaire_url=self.questionnaire_url,
            hand_to_start=self.hand_to_start,
            gizmo_world_axes=self.set_gizmo_world_axes,
        )
        self.stale_overlay = self.panel.stale_overlay
        self.fault_banner = self.panel.fault_banner
        self.clear_fault_button = self.panel.clear_fault_button
        self.estop_button = self.panel.estop_button
        self.participant_text = self.panel.participant_text
        self.status = self.panel.status
        self.message = self.panel.message

    def _command(self, fn: Any, *args: Any) -> None:
        """Run a session command; a refusal is shown to the experimenter, not raised."""
        self.panel.command(fn, *args)

    # --- display thread -----------------------------------------------------------------------
    def start(self) -> None:
        """Start redrawing in a daemon thread."""
        self._thread = threading.Thread(target=self._run, name="wand-teleop-viewer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            # The thread never ends on an error: a failed frame (viser's buffers shared with
            # its own thread have raised "deque mutated during iteration" here) is logged and
            # the next one drawn. The heartbeat is renewed only by a frame drawn whole, so the
            # browser says "view stale" while frames keep failing.
            try:
                self._frame()
            except Exception as exc:
                self._frame_failed(exc)
            next_t += self.display_period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def _frame(self) -> None:
        # Nobody looking, nothing to draw: a client that connects gets the next frame.
        view = self.runtime.view_state() if self.server.get_clients() else None
        if view is not None:
            self.draw(view)
            self._heartbeat()
        self._gizmo_as_hand()

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_beat >= HEARTBEAT_PERIOD_S:
            self._beat += 1
            self.stale_overlay.content = stale_overlay_html(self._beat)
            self._last_beat = now

    def _frame_failed(self, exc: Exception) -> None:
        self.frame_errors += 1
        self.last_frame_error = f"{type(exc).__name__}: {exc}"
        now = time.monotonic()
        if now - self._last_error_log >= ERROR_LOG_PERIOD_S:
            self._last_error_log = now
            log.error(
                "the view's drawing failed (%d frame(s) so far); drawing goes on",
                self.frame_errors,
                exc_info=exc,
            )

    def _gizmo_as_hand(self) -> None:
        """The gizmo follows a streamed hand, and is the hand once a tab's drag claimed it.

        Nothing takes over by itself: when a stream stops, the gizmo stays where the stream
        left it and submits nothing (the arm rests) until the experimenter switches the hand
        source and a tab drags it. While its tab is connected, the claiming gizmo is submitted
        every frame, like a tracker; when the tab goes, the poses stop and the watchdog rests
        the arm.
        """
        client = self.runtime.gizmo_client()
        if client is None:
            streamed = self.runtime.streamed_hand()
            # Followed only while someone looks (a client that connects gets the next frame),
            # from the runtime's copy of the streamed pose: no snapshot, no message per frame.
            if (
                self.runtime.external_stream_active()
                and not self._gizmo_dragging
                and streamed is not None
                and self.server.get_clients()
            ):
                self._move_gizmo(streamed)
            return
        if not client.isdigit() or int(client) not in self.server.get_clients():
            return
        with contextlib.suppress(WandError):  # refused while faulted, or the source switched
            self.runtime.submit_gizmo_pose(self.hand_gizmo.hand(), client)

    def _move_gizmo(self, T_world_hand: pin.SE3 | None) -> None:
        if T_world_hand is not None:
            self.hand_gizmo.place(T_world_hand)

    def draw(self, view: ViewState) -> None:
        """Update every scene node and status widget from one view state."""
        T_world_base = self.layout.T_world_base
        model = self.robot.model
        pin.framesForwardKinematics(model, self._data, view.q)
        with self.server.atomic():
            for handle, visual in zip(self.link_handles, self.visuals, strict=True):
                _place(
                    handle,
                    T_world_base * self._data.oMf[visual.frame_id] * visual.T_frame_mesh,
                    self._sent,
                )
            _place(self.effector, view.T_world_effector, self._sent)
            self._draw_desired(view)
            self._draw_target(view)
            self._draw_hand(view)
            self.start_marker.visible = view.show_start_marker
        self._draw_status(view)
        self.frames_drawn += 1

    # A hidden node is not moved (nothing to send); it is placed before it is shown again.

    def _draw_desired(self, view: ViewState) -> None:
        show = view.feedback and view.T_world_desired is not None
        if show and view.T_world_desired is not None:
            _place(self.desired, view.T_world_desired, self._sent)
        self.desired.visible = show
        wand = show and view.mode == "wand" and view.T_world_hand is not None
        if wand and view.T_world_hand is not None and view.T_world_desired is not None:
            T, length = _wand_pose(view.T_world_hand, view.T_world_desired)
            _place(self.wand, T, self._sent)
            length = max(round(length, 4), 1e-4)  # 0.1 mm steps: no message for tremor
            if self.wand.height != length:
                self.wand.height = length
        self.wand.visible = wand

    def _draw_target(self, view: ViewState) -> None:
        T_target = view.T_world_target
        shown = self.target_ok if view.in_tolerance else self.target
        hidden = self.target if view.in_tolerance else self.target_ok
        if T_target is not None:
            _place(shown, T_target, self._sent)
        shown.visible = T_target is not None
        hidden.visible = False

    def _draw_hand(self, view: ViewState) -> None:
        T_hand = view.T_world_hand
        cube = T_hand is not None and view.mode == "direct"
        stick = T_hand is not None and view.mode == "wand"
        if cube and T_hand is not None:
            _place(self.held_cube, T_hand, self._sent)
        if stick and T_hand is not None:
            # The grip lies along the hand's +x axis, the wand's direction.
            _place(self.held_stick_grip, T_hand.act(_GRIP), self._sent)
        self.held_cube.visible = cube
        self.held_stick_grip.visible = stick

    def _draw_fault(self, view: ViewState) -> None:
        """The red banner while the loop is in its fault state, and its clear button."""
        if view.fault is None:
            if self.fault_banner.visible:
                self.fault_banner.visible = False
                self.clear_fault_button.visible = False
            return
        content = (
            '<div id="wand-fault" style="background:#c0141c;color:#fff;padding:10px;'
            'border-radius:6px;font-weight:600">FAULT: the arm is stopped. '
            f"{html.escape(view.fault)}<br>Poses and trials are refused until the fault is "
            "cleared.</div>"
        )
        if self.fault_banner.content != content:
            self.fault_banner.content = content
        if not self.fault_banner.visible:
            self.fault_banner.visible = True
            self.clear_fault_button.visible = True

    def _draw_status(self, view: ViewState) -> None:
        self._draw_fault(view)
        self.panel.draw(view)
