"""The operator's hand as the session sees it: every pose source goes through :class:`HandInput`.

A source gives poses in its own frame (``tracker``, ``headset``, ``robot_base`` or ``world``);
they are converted to the world frame W here, once, through the session's frame registry, and
handed to the session on its clock. Two sources exist today and one drives at a time: an
external stream (the API's REST and WebSocket routes, fed by a tracker or a script) and the
viewer's drag gizmo, which is the hand only while no stream has sent anything for
:data:`EXTERNAL_STREAM_TIMEOUT_S` (the gizmo then follows the stream).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pinocchio as pin

from app.experiment.registration import FrameRegistry

#: A hand pose counts as "streamed" (the gizmo follows it) for this long after it arrived, s.
EXTERNAL_STREAM_TIMEOUT_S = 0.5

#: Where converted poses go: ``submit(T_world_hand, t)`` on the session clock (the session's
#: :meth:`~app.experiment.session.Session.submit_hand_pose`).
HandSink = Callable[[pin.SE3, float], None]


class HandInput:
    """Converts hand poses to W and hands them to ``submit``, one source at a time.

    Args:
        registry: the frames a pose may be given in, with their registrations to W.
        submit: the session's entry point (called with the pose in W and the session time).
        clock: the session clock, s (``time.monotonic`` under ``serve``).
    """

    def __init__(
        self, registry: FrameRegistry, submit: HandSink, clock: Callable[[], float]
    ) -> None:
        self.registry = registry
        self._submit = submit
        self._clock = clock
        self._last_external_t = float("-inf")
        self._last_external_hand: pin.SE3 | None = None

    def submit_stream(self, poses: Sequence[tuple[str, pin.SE3, float]]) -> float:
        """Convert every (frame, T_frame_hand, t_sent_s) to W, then apply them in order.

        All poses are converted (and so validated) before the first is applied, so a bad one
        in a batch changes nothing. Returns the session time of the last one.

        Raises:
            UnknownFrame: a frame without a meaning here.
            InvalidPose: a pose the session refuses.
        """
        converted = [self.registry.to_world(frame, T) for frame, T, _ in poses]
        t = self._clock()
        for T_world_hand in converted:
            t = self._clock()
            self._submit(T_world_hand, t)
        self._last_external_hand = converted[-1]  # before the time that makes the stream active
        self._last_external_t = t
        return float(t)

    def external_stream_active(self) -> bool:
        """Whether a stream sent a hand pose recently (the gizmo then only follows)."""
        return bool(self._clock() - self._last_external_t < EXTERNAL_STREAM_TIMEOUT_S)

    def streamed_hand(self) -> pin.SE3 | None:
        """The last hand pose a stream submitted, in W (None before the first).

        What the viewer's gizmo follows: read without the session lock or a snapshot, so
        following a 1 kHz stream costs the display thread (and the GIL) next to nothing.
        """
        return self._last_external_hand

    def submit_gizmo(self, T_world_hand: pin.SE3) -> None:
        """The viewer's drag gizmo as the hand (already in W); ignored while a stream is active."""
        if not self.external_stream_active():
            self._submit(T_world_hand, self._clock())
