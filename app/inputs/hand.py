"""The operator's hand as the session sees it: every pose source goes through :class:`HandInput`.

A source gives poses in its own frame (``tracker``, ``headset``, ``robot_base`` or ``world``);
they are converted to the world frame W here, once, through the session's frame registry,
checked, and handed to the session on its clock.

- **One source at a time.** A source is a name: an API stream's ``source`` (``"api"`` unless
  the client names it) or one browser tab's drag gizmo (``"gizmo:<client id>"``). The first
  source to send claims the hand; any other is refused (:class:`app.errors.SourceConflict`)
  until the experimenter switches (:meth:`HandInput.set_active_source`). Nothing takes over by
  itself when the active source goes quiet: the session's watchdog rests the arm, and the
  mapping re-anchors when that source is fresh again.
- **Plausible poses only.** A pose farther than ``max_distance_m`` from the layout's hand start
  is refused (:class:`app.errors.InvalidPose`); a batch with one such pose changes nothing.
- **Jump guard.** A pose more than ``jump_m`` or ``jump_deg`` from the previous accepted one,
  arriving within ``jump_window_s`` of it, is held (not followed). The stream is consistent
  again when the next pose lies within the bound of the held one (or after the window): that
  pose is applied with ``reanchor=True``, so the session re-anchors the mapping on it and the
  current desired pose and nothing jumps.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import pinocchio as pin

from app.errors import InvalidPose, SourceConflict
from app.experiment.layout import DEFAULT_MAX_HAND_DISTANCE_M
from app.experiment.registration import FrameRegistry

#: A hand pose counts as "streamed" (the gizmo follows it) for this long after it arrived, s.
EXTERNAL_STREAM_TIMEOUT_S = 0.5
#: The source name of API clients that do not name theirs.
DEFAULT_STREAM_SOURCE = "api"
#: Prefix of a browser tab's gizmo source (``gizmo:<viser client id>``).
GIZMO_PREFIX = "gizmo:"


class HandSink(Protocol):
    """Where checked poses go: the session's
    :meth:`~app.experiment.session.Session.submit_hand_pose` (pose in W, session time, whether
    to re-anchor); returns whether the robot is emergency-stopped."""

    def __call__(self, T_world_hand: pin.SE3, t: float, reanchor: bool) -> bool: ...


@dataclass(frozen=True)
class HandLimits:
    """What a hand pose must satisfy (metres, degrees, seconds)."""

    max_distance_m: float = DEFAULT_MAX_HAND_DISTANCE_M
    jump_m: float = 0.05
    jump_deg: float = 35.0
    jump_window_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_distance_m", "jump_m", "jump_deg", "jump_window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"HandLimits.{name} must be a positive number, got {value}")


class StreamAck(NamedTuple):
    """What happened to a batch: session time of the last pose, poses followed, poses held by
    the jump guard, and whether the robot is emergency-stopped (nothing moved)."""

    t: float
    followed: int
    held: int
    estopped: bool


class HandInput:
    """Converts hand poses to W, checks them and hands them to ``submit``, one source at a time.

    Args:
        registry: the frames a pose may be given in, with their registrations to W.
        submit: the session's entry point (see :class:`HandSink`).
        clock: the session clock, s (``time.monotonic`` under ``serve``).
        T_world_start_hand: the layout's hand start, the centre of the plausible region
            (None: no distance bound).
        limits: the distance bound and the jump guard.
    """

    def __init__(
        self,
        registry: FrameRegistry,
        submit: HandSink | Callable[[pin.SE3, float, bool], bool],
        clock: Callable[[], float],
        T_world_start_hand: pin.SE3 | None = None,
        limits: HandLimits | None = None,
    ) -> None:
        self.registry = registry
        self._submit = submit
        self._clock = clock
        self.limits = limits if limits is not None else HandLimits()
        self._jump_m2 = self.limits.jump_m**2
        self._cos_jump = math.cos(math.radians(self.limits.jump_deg))
        self._start: list[float] | None = (
            None if T_world_start_hand is None else T_world_start_hand.translation.tolist()
        )
        self._last_external_t = float("-inf")
        self._last_external_hand: pin.SE3 | None = None
        self._active: str | None = None
        # Jump guard state of the active source: last accepted pose and time, held pose.
        self._last: tuple[pin.SE3, float] | None = None
        self._held: pin.SE3 | None = None
        self.refused_sources = 0  # poses refused because another source is active
        # Streams (event loop, worker threads) and the gizmo (viser's thread) arrive together.
        self._lock = threading.Lock()

    # --- the active source -----------------------------------------------------------------
    @property
    def active_source(self) -> str | None:
        """The source that drives the hand (None: the next one to send claims it)."""
        return self._active

    def set_active_source(self, source: str | None) -> None:
        """The experimenter's switch: ``source`` drives the hand from now on (None: whichever
        sends next). The jump guard starts afresh, so the first pose re-anchors."""
        with self._lock:
            self._active = source
            self._last = None
            self._held = None

    def check_source(self, source: str) -> None:
        """Refuse ``source`` at once if another source drives the hand.

        Called before a pose is parsed into a transform, converted or checked, so a refused
        stream costs the server (and the control loop that shares its interpreter) next to
        nothing: a second tracker streaming at full rate must not slow the active one's
        answers. The claim itself is made under the lock when a pose is applied.

        Raises:
            SourceConflict: another source is the active one.
        """
        active = self._active  # one load: the switch replaces it as a whole
        if active is not None and active != source:
            with self._lock:
                self.refused_sources += 1
            raise SourceConflict(source, active)

    def _claim(self, source: str) -> None:
        if self._active is None:
            self._active, self._last, self._held = source, None, None
        elif self._active != source:
            self.refused_sources += 1
            raise SourceConflict(source, self._active)

    # --- poses -----------------------------------------------------------------------------
    def submit_stream(
        self, poses: Sequence[tuple[str, pin.SE3, float]], source: str = DEFAULT_STREAM_SOURCE
    ) -> StreamAck:
        """Convert every (frame, T_frame_hand, t_sent_s) to W and check it, then apply them in
        order (the jump guard may hold some).

        A source other than the active one is refused first, before its poses are looked at.
        All poses are converted and checked before the first is applied, so a bad one in a
        batch changes nothing.

        Raises:
            SourceConflict: another source drives the hand.
            UnknownFrame: a frame without a meaning here.
            InvalidPose: a pose the session refuses, or one implausibly far from the start.
        """
        self.check_source(source)  # a refused source's poses are not even converted
        if source.startswith(GIZMO_PREFIX):
            raise InvalidPose(f"stream source names may not start with {GIZMO_PREFIX!r}")
        converted = [self._checked(self.registry.to_world(frame, T)) for frame, T, _ in poses]
        with self._lock:
            self._claim(source)
            ack = self._apply(converted)
            self._last_external_hand = converted[-1]  # before the time that makes it active
            self._last_external_t = ack.t
        return ack

    def submit_gizmo(self, T_world_hand: pin.SE3, client: str | int = "") -> StreamAck:
        """One browser tab's drag gizmo as the hand (already in W).

        Raises:
            SourceConflict: another source (a stream or another tab) drives the hand.
            InvalidPose: implausibly far from the start.
        """
        checked = self._checked(T_world_hand)
        with self._lock:
            self._claim(f"{GIZMO_PREFIX}{client}")
            return self._apply([checked])

    def _checked(self, T_world_hand: pin.SE3) -> pin.SE3:
        if self._start is not None:
            # math.dist scales: no overflow warning for a finite but huge position.
            distance = math.dist(T_world_hand.translation.tolist(), self._start)
            if not distance <= self.limits.max_distance_m:  # also refuses NaN
                raise InvalidPose(
                    f"hand pose {distance:.3g} m from the hand start: farther than "
                    f"{self.limits.max_distance_m} m is not a hand at this workspace"
                )
        return T_world_hand

    def _apply(self, converted: Sequence[pin.SE3]) -> StreamAck:
        t = self._clock()
        followed = held = 0
        estopped = False
        for T_world_hand in converted:
            t = self._clock()
            follow, reanchor = self._guard(T_world_hand, t)
            if not follow:
                held += 1
                continue
            estopped = bool(self._submit(T_world_hand, t, reanchor))
            followed += 1
        return StreamAck(float(t), followed, held, estopped)

    def _guard(self, T: pin.SE3, t: float) -> tuple[bool, bool]:
        """(follow, re-anchor) for a pose of the active source at time ``t``."""
        last = self._last
        if last is None:
            self._last, self._held = (T, t), None
            return True, False
        T_last, t_last = last
        if self._near(T, T_last):
            self._last, self._held = (T, t), None
            return True, False
        held = self._held
        if t - t_last > self.limits.jump_window_s or (held is not None and self._near(T, held)):
            self._last, self._held = (T, t), None
            return True, True
        self._held = T
        return False, False

    def _near(self, a: pin.SE3, b: pin.SE3) -> bool:
        """Within the jump bound: distance (plain floats) and geodesic angle, compared through
        cos(angle) = (trace(R_a^T R_b) - 1) / 2 (2 us a pose instead of 7 us through log3)."""
        ax, ay, az = a.translation.tolist()
        bx, by, bz = b.translation.tolist()
        dx, dy, dz = ax - bx, ay - by, az - bz
        if dx * dx + dy * dy + dz * dz > self._jump_m2:
            return False
        return (float(np.vdot(a.rotation, b.rotation)) - 1.0) * 0.5 >= self._cos_jump

    # --- what the viewer shows -------------------------------------------------------------
    def external_stream_active(self) -> bool:
        """Whether a stream sent a hand pose recently (the gizmo then only follows)."""
        return bool(self._clock() - self._last_external_t < EXTERNAL_STREAM_TIMEOUT_S)

    def streamed_hand(self) -> pin.SE3 | None:
        """The last hand pose a stream submitted, in W (None before the first).

        What the viewer's gizmo follows: read without the session lock or a snapshot, so
        following a 1 kHz stream costs the display thread (and the GIL) next to nothing.
        """
        return self._last_external_hand
