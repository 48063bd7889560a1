"""The console's viser scene and the experimenter's GUI (the participant's page is drawn too).

The viewer only sends commands to :class:`app.console.runtime.Runtime` and reads its snapshots. A
display thread redraws the scene at ``display_rate_hz`` from the latest snapshot, so drawing never
slows the control loop, and batches each frame's updates in ``server.atomic()``. The desired
cube (the pose a participant needs first) has a fast lane to the participant's page: at
:data:`FAST_LANE_FACTOR` times the frame rate, before anything else of a frame, its pose alone is
read (one lock, no snapshot) and sent, so a hand pose reaches the scene message within half a
frame plus that send (and viser's sender's batching window), not a frame plus the whole frame's
drawing (``benchmarks/view.py``'s arrival to scene message). The servers are not flushed after
each send: that cut the arrival further but tripled the pose acknowledgements' p50 under
``benchmarks/load.py``.

The console's scene gets the desired cube with its frames only. The experimenter watches it,
the participant's motor control does not depend on it, and every fast-lane send to it was one
more message batch for each console viewer to serialise and relay: with five console viewers
(``benchmarks/load.py``) the pose acknowledgements' p99 went from 2.85-2.90x the single stream's
to 2.14-2.35x without it (three interleaved rounds each).

Colours follow the paper: the robot's effector light magenta and semi-transparent, the desired
effector dark blue, the target red (green while the robot is within tolerance); the cubes are
nested so that each shows when they coincide (see :mod:`app.console.scene`, which draws the
scene into the console's server and the participant's). In Wand mode a stick joins the hand to
the desired effector. Removing feedback hides the blue cube and the wand, nothing else.
"""

from __future__ import annotations

import contextlib
import html
import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import viser

from app.console.gizmo import HandGizmo
from app.console.participant_view import ConsoleOverlays

# The scene's nodes, sizes and colours live in app.console.scene (drawn into both views).
from app.console.scene import Scene
from app.errors import WandError
from app.experiment.frames import (
    position_wxyz_from_se3,
)

if TYPE_CHECKING:
    from app.console.participant_view import ParticipantView
    from app.console.runtime import Runtime, ViewState

FloatArray = npt.NDArray[np.float64]

#: The emergency stop's key in the console (viser hotkey; also in the command palette).
ESTOP_HOTKEY: Final = "space"

#: The desired cube's pose is sent this many times per frame (the fast lane, see the module's
#: docstring): twice, so its wait for the next send is at most half a frame (11 ms at 45 Hz).
FAST_LANE_FACTOR: Final = 2

#: The panel's running times, errors and dwell bar are redrawn at most this often (s); any
#: other change of what it shows is drawn in the frame it happens.
PANEL_PERIOD_S = 0.1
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


class ConsoleViewer:
    """Builds the scene and GUI on ``server`` and keeps them in sync with ``runtime``.

    Args:
        server: the viser server (owned by the caller).
        runtime: the session host (commands and snapshots).
        display_rate_hz: how often the scene is redrawn from a snapshot.
        questionnaire_url: the questionnaire page, linked from the GUI (None: no link).
        participant: the participant's page (its own viser server), drawn by the same thread.
        participant_url: the participant's page, linked from the GUI (None: no link).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        runtime: Runtime,
        display_rate_hz: float = 45.0,
        questionnaire_url: str | None = None,
        participant: ParticipantView | None = None,
        participant_url: str | None = None,
    ) -> None:
        self.server = server
        self.runtime = runtime
        self.display_period_s = 1.0 / display_rate_hz
        self.robot = runtime.robot
        self.layout = runtime.layout
        # Our own Pinocchio data: the robot model's data belongs to the control thread.
        self._data = self.robot.new_data()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gizmo_dragging = False
        self.frames_drawn = 0
        #: Frames whose drawing raised (logged, and drawing went on).
        self.frame_errors = 0
        self.last_frame_error: str | None = None
        self._last_error_log = -float("inf")
        self._beat = 0
        self._last_beat = -float("inf")
        self._panel_key: tuple[Any, ...] | None = None
        self._panel_t = -float("inf")
        self.questionnaire_url = questionnaire_url
        self.participant = participant
        self._build_scene()
        self._build_gui()
        self.overlays = ConsoleOverlays(server, self.layout, participant_url)

    # --- scene --------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        # The scene is the participant's too (app.console.scene); the console adds the gizmo.
        self.scene = Scene(self.server, self.robot, self.layout)
        sc = self.scene
        self.visuals, self.link_handles = sc.visuals, sc.link_handles
        self.effector, self.desired, self.wand = sc.effector, sc.desired, sc.wand
        self.target, self.target_ok = sc.target, sc.target_ok
        self.held_cube, self.held_stick_grip = sc.held_cube, sc.held_stick_grip
        self.start_marker = sc.start_marker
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

    @property
    def thread(self) -> threading.Thread | None:
        """The drawing thread, once started."""
        return self._thread

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        next_t = time.monotonic()
        period = self.display_period_s / FAST_LANE_FACTOR
        tick = 0
        while not self._stop.is_set():
            # The thread never ends on an error: a failed frame (viser's buffers shared with
            # its own thread have raised "deque mutated during iteration" here) is logged and
            # the next one drawn. The heartbeat is renewed only by a frame drawn whole, so the
            # browser says "view stale" while frames keep failing.
            # Apart: a failing fast lane must not stop the frames (nor a failing frame the
            # fast lane).
            try:
                self._send_desired()
            except Exception as exc:
                self._frame_failed(exc)
            if tick % FAST_LANE_FACTOR == 0:
                try:
                    self._frame()
                except Exception as exc:
                    self._frame_failed(exc)
            tick += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def _send_desired(self) -> None:
        """The fast lane: the desired cube's pose, read alone, sent now to the participant's
        page if someone looks at it and the last frame showed the cube (the console's scene
        gets it with its frames: see the module's docstring)."""
        if self.participant is None or not self.participant.watched():
            return
        T = self.runtime.desired_pose()
        if T is not None:
            self.participant.move_desired(T)

    def _frame(self) -> None:
        # Nobody looking, nothing to draw: a client that connects gets the next frame.
        watched = bool(self.server.get_clients()) or (
            self.participant is not None and self.participant.watched()
        )
        view = self.runtime.view_state() if watched else None
        if view is None:
            # Not even an atomic block: its end wakes viser's sending thread, sent or not.
            self._gizmo_as_hand()
            return
        # One atomic block for the console's whole frame (scene, panel, heartbeat, gizmo): one
        # wake-up of viser's sending thread per frame (see draw).
        with self.server.atomic():
            self.draw(view)
            self._heartbeat()
            self._gizmo_as_hand()

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_beat >= HEARTBEAT_PERIOD_S:
            self._beat += 1
            self.stale_overlay.content = stale_overlay_html(self._beat)
            if self.participant is not None:
                self.participant.heartbeat()
            self._last_beat = now

    def _frame_failed(self, exc: Exception) -> None:
        """A frame (or the fast lane) raised: the session's fault state (the arm stops; the
        state, the banner and the database say why), counted, logged at most every
        :data:`ERROR_LOG_PERIOD_S`; drawing goes on."""
        self.frame_errors += 1
        self.last_frame_error = f"{type(exc).__name__}: {exc}"
        try:
            self.runtime.view_fault(exc)
        except Exception:  # never out of the drawing thread: logged below with the frame's
            log.exception("reporting the view's failure failed")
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
        """Update every scene node (both views) and status widget from one view state.

        Each server's updates of a frame are queued inside its ``atomic()`` block: the client
        applies them together, and viser's sending thread is woken once per frame and server
        instead of once per message (a wake-up is a write to its event loop's socket, made
        while this thread holds the GIL).
        """
        T_world_base = self.layout.T_world_base
        pin.framesForwardKinematics(self.robot.model, self._data, view.q)
        link_poses = [
            T_world_base * self._data.oMf[visual.frame_id] * visual.T_frame_mesh
            for visual in self.visuals
        ]
        with self.server.atomic():
            if self.server.get_clients():
                self.scene.draw(view, link_poses)
                self.overlays.draw(view)
            self._draw_status(view)
        if self.participant is not None and self.participant.watched():
            self.participant.draw(view, link_poses)
        self.frames_drawn += 1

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
        """The fault banner every frame; the panel when something it shows in words changed,
        else at :data:`PANEL_PERIOD_S` (its times, errors and dwell bar read to 0.1 s: redrawn
        at 45 Hz they cost as much as the console's scene)."""
        self._draw_fault(view)
        key = _panel_key(view)
        now = time.monotonic()
        if key != self._panel_key or now - self._panel_t >= PANEL_PERIOD_S:
            self.panel.draw(view)
            self._panel_key, self._panel_t = key, now


def _panel_key(view: ViewState) -> tuple[Any, ...]:
    """What the panel shows that is not a running time, an error or the dwell: a change of any
    of these redraws it in the same frame."""
    return (
        view.state,
        view.estopped,
        view.fault,
        view.mode,
        view.feedback,
        view.participant,
        view.trial_number,
        view.target_index,
        view.in_tolerance,
        view.trial_running,
        view.practice,
        view.protocol_lock,
        view.storage_problem,
        view.hand_source,
        view.external_stream,
        view.input_lost,
        view.awaiting_hand,
        view.next_step,
        view.current_step,
        view.after_step,
        view.next_condition,
        view.next_number,
        view.last_trial,
        view.questionnaire_due,
        view.hand_at_start,
        view.recent_target_times_s,
        view.wand_length_target_m,  # the wand length slider (set from the API or a gamepad)
    )
