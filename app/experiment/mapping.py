"""Hand pose -> desired effector pose: the Direct and the Wand mappings.

Both mappings are anchored at the start of a trial (t0) on a pair of world poses: the hand's
pose ``T_world_hand0`` and the desired effector's pose ``T_world_desired0`` at that instant.

- Direct (one-to-one): the hand's displacement since t0, expressed in the hand's t0 frame, is
  applied to the desired effector's t0 pose::

      T_world_des(t) = T_world_des0 * inv(T_world_hand0) * T_world_hand(t)

- Wand: a rigid virtual stick from the hand to the desired effector, captured at t0::

      T_hand_tip = inv(T_world_hand0) * T_world_des0      (constant)
      T_world_des(t) = T_world_hand(t) * T_hand_tip

At t0 both give ``desired(T_world_hand0) == T_world_desired0``. Anchoring on the *current* hand
and *current* desired pose is therefore how a mode switch or a re-anchor is done without the
desired pose jumping. All poses are in the world frame W, in metres.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from enum import StrEnum

import numpy as np
import pinocchio as pin

from app.errors import InvalidPose, MappingNotAnchored, UnknownMode


class Mode(StrEnum):
    """The two teleoperation mappings; the values are what the API and storage carry."""

    DIRECT = "direct"
    WAND = "wand"


def _check_finite(T: pin.SE3, what: str) -> None:
    if not (np.all(np.isfinite(T.rotation)) and np.all(np.isfinite(T.translation))):
        raise InvalidPose(f"{what} contains NaN or infinity")


class _AnchoredMapping(ABC):
    """Shared anchoring bookkeeping; subclasses define the two rigid transforms."""

    mode: Mode

    def __init__(self) -> None:
        self._T_world_hand0: pin.SE3 | None = None
        self._T_world_desired0: pin.SE3 | None = None

    @property
    def anchored(self) -> bool:
        """Whether :meth:`anchor` has been called."""
        return self._T_world_hand0 is not None

    @property
    def T_world_hand0(self) -> pin.SE3:
        """The hand's world pose at the anchor instant."""
        return self._require(self._T_world_hand0).copy()

    @property
    def T_world_desired0(self) -> pin.SE3:
        """The desired effector's world pose at the anchor instant."""
        return self._require(self._T_world_desired0).copy()

    def anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3) -> None:
        """Start (or restart) the mapping: the hand at ``T_world_hand0`` gives ``T_world_desired0``.

        Raises:
            InvalidPose: a pose with NaN or infinity.
        """
        _check_finite(T_world_hand0, "the anchor hand pose")
        _check_finite(T_world_desired0, "the anchor desired pose")
        self._T_world_hand0 = T_world_hand0.copy()
        self._T_world_desired0 = T_world_desired0.copy()
        self._on_anchor(self._T_world_hand0, self._T_world_desired0)

    @abstractmethod
    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3) -> None:
        """Precompute the mapping's constant transform from the anchor poses."""

    def _require(self, value: pin.SE3 | None) -> pin.SE3:
        if value is None:
            raise MappingNotAnchored(
                f"the {self.mode.value} mapping is not anchored: call anchor(T_world_hand0, "
                "T_world_desired0) at the start of the trial first"
            )
        return value


class DirectMapping(_AnchoredMapping):
    """One-to-one mapping of the hand's displacement since t0 onto the desired effector."""

    mode = Mode.DIRECT

    def __init__(self) -> None:
        super().__init__()
        # T_world_des0 * inv(T_world_hand0): maps the hand's world pose to the desired one.
        self._T_left: pin.SE3 | None = None

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3) -> None:
        self._T_left = T_world_desired0 * T_world_hand0.inverse()

    def desired(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Desired effector world pose for the hand's world pose."""
        return self._require(self._T_left).act(T_world_hand)

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand's world pose that gives ``T_world_desired`` (inverse of :meth:`desired`)."""
        return self._require(self._T_left).inverse() * T_world_desired


class WandMapping(_AnchoredMapping):
    """A rigid virtual wand: the desired effector is the wand's tip, fixed in the hand frame."""

    mode = Mode.WAND

    def __init__(self) -> None:
        super().__init__()
        self._T_hand_tip: pin.SE3 | None = None

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3) -> None:
        self._T_hand_tip = T_world_hand0.inverse() * T_world_desired0

    @property
    def T_hand_tip(self) -> pin.SE3:
        """The wand's geometry: the tip (desired effector) pose in the hand frame."""
        return self._require(self._T_hand_tip).copy()

    @property
    def length_m(self) -> float:
        """Distance from the hand origin (palm) to the tip, metres."""
        return float(np.linalg.norm(self._require(self._T_hand_tip).translation))

    def desired(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Desired effector world pose (the wand tip) for the hand's world pose."""
        return T_world_hand.act(self._require(self._T_hand_tip))

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand's world pose that puts the tip at ``T_world_desired``."""
        return T_world_desired * self._require(self._T_hand_tip).inverse()


Mapping = DirectMapping | WandMapping


def make_mapping(mode: Mode | str) -> Mapping:
    """A new, unanchored mapping for ``mode`` (``"direct"`` or ``"wand"``).

    Raises:
        UnknownMode: an unknown mode name.
    """
    return DirectMapping() if parse_mode(mode) is Mode.DIRECT else WandMapping()


def parse_mode(mode: Mode | str) -> Mode:
    """``mode`` as a :class:`Mode`.

    Raises:
        UnknownMode: a name other than ``"direct"`` and ``"wand"``.
    """
    try:
        return Mode(mode)
    except ValueError as exc:
        known = ", ".join(m.value for m in Mode)
        raise UnknownMode(f"unknown mapping mode {mode!r}; known modes: {known}") from exc
