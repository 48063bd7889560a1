"""The viewer's drag gizmo as a hand: its handles along the world axes (or the hand's).

viser's transform controls draw their arrows and rings along the axes of the node they move.
A gizmo posed as the hand would point its red arrow wherever the hand's +x points (up, at the
start pose) and its blue one towards the viewer, so a drag "along x" would not move the hand
along the world's x. With world axes the gizmo node keeps the world's orientation and the
hand's rotation is held apart: ``T_world_hand = T_world_gizmo * R_gizmo_hand``. A ring drag
rotates the gizmo node; at the drag's end that rotation is folded into ``R_gizmo_hand`` and
the node turned back to the world axes, so the handles are world-aligned at every drag start.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pinocchio as pin

from app.console.scene import PoseQueue
from app.experiment.frames import pose_values, se3_from_position_wxyz


class HandGizmo:
    """A viser transform-controls handle that stands for the hand (poses in W, metres).

    Args:
        handle: the transform controls (``scene.add_transform_controls``).
        T_world_hand: the hand pose it shows first.
        world_axes: handles along the world axes (True) or the hand's (False).
    """

    def __init__(self, handle: Any, T_world_hand: pin.SE3, world_axes: bool = True) -> None:
        self.handle = handle
        # viser's setters compare with np.allclose first, about 10x the message's own cost;
        # the node is moved every frame while a stream drives the hand (app.console.scene).
        self._queue = PoseQueue(handle)
        self._lock = threading.Lock()
        self._world_axes = world_axes
        self._R_gizmo_hand = np.eye(3)
        self.place(T_world_hand)

    @property
    def world_axes(self) -> bool:
        return self._world_axes

    def set_world_axes(self, world_axes: bool) -> None:
        """Switch the handles' axes; the hand's pose does not change."""
        with self._lock:
            T = self._hand_locked()
            self._world_axes = world_axes
            self._place_locked(T)

    def hand(self) -> pin.SE3:
        """The hand pose the gizmo shows now (in W)."""
        with self._lock:
            return self._hand_locked()

    def hand_of(self, position: Any, wxyz: Any) -> pin.SE3:
        """The hand pose for a gizmo node pose (what a drag event carries)."""
        with self._lock:
            T_gizmo = se3_from_position_wxyz(position, wxyz)
            return T_gizmo * pin.SE3(self._R_gizmo_hand, np.zeros(3))

    def _hand_locked(self) -> pin.SE3:
        T_gizmo = se3_from_position_wxyz(self.handle.position, self.handle.wxyz)
        return T_gizmo * pin.SE3(self._R_gizmo_hand, np.zeros(3))

    def place(self, T_world_hand: pin.SE3) -> None:
        """Show the hand at ``T_world_hand`` (nothing sent when the node does not move)."""
        with self._lock:
            self._place_locked(T_world_hand)

    def _place_locked(self, T_world_hand: pin.SE3) -> None:
        if self._world_axes:
            T_gizmo = pin.SE3(np.eye(3), T_world_hand.translation.copy())
            self._R_gizmo_hand = T_world_hand.rotation.copy()
        else:
            T_gizmo = T_world_hand
            self._R_gizmo_hand = np.eye(3)
        values = pose_values(T_gizmo)
        position, wxyz = tuple(values[:3]), tuple(values[3:])
        # Exactly (a drag moves the node too, and the node is the hand once a tab claims it).
        if tuple(self.handle.position.tolist()) != position:
            self._queue.position(self.handle, position)
        if tuple(self.handle.wxyz.tolist()) != wxyz:
            self._queue.wxyz(self.handle, wxyz)

    def drag_ended(self) -> None:
        """After a drag: fold the node's rotation into the hand's and turn the node back to
        the world axes (the hand does not move)."""
        with self._lock:
            if self._world_axes:
                self._place_locked(self._hand_locked())
