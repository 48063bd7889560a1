"""Hand pose -> desired effector pose: the paper's Direct and Wand mappings, and three hybrids.

Every mapping is anchored (at the start of a trial, a mode switch or a re-anchor) on a pair of
world poses: the hand's pose ``T_world_hand0`` and the desired effector's ``T_world_desired0``
at that instant, and the session clock ``t0``.

- Direct (one-to-one): the hand's displacement since t0, expressed in the hand's t0 frame, is
  applied to the desired effector's t0 pose::

      D(t) = inv(T_world_hand0) * T_world_hand(t)
      T_world_des(t) = T_world_des0 * D(t)

- Scaled Direct: Direct with gains on the displacement, ``k_p`` on its translation and ``k_r``
  on its rotation (a scaled rotation vector, ``exp3(k_r * log3(R_D))``)::

      T_world_des(t) = T_world_des0 * SE3(exp3(k_r * log3(R_D)), k_p * p_D)

- Wand: a rigid virtual stick from the hand to the desired effector, captured at t0::

      T_hand_tip = inv(T_world_hand0) * T_world_des0      (constant)
      T_world_des(t) = T_world_hand(t) * T_hand_tip

  Its length can be changed live (:meth:`WandMapping.set_length`): the tip slides along the
  stick at no more than ``wand_length_rate_m_s``, so the desired pose never jumps.

- Velocity (rate control): the displacement ``D`` past a deadband sets the desired effector's
  twist, in its own frame (the frame Direct applies ``D`` in), and the desired pose integrates
  that twist over the session clock::

      v = k_v * shrink(p_D, deadband_m)          (m/s)
      w = k_w * shrink(log3(R_D), deadband_rad)  (rad/s)
      T_world_des(t + dt) = T_world_des(t) * exp6((v, w) * dt)

  where ``shrink(x, d) = x * max(0, 1 - d / |x|)`` (continuous: no step at the deadband's
  edge). With the hand held still the motion is one screw, so the integral does not depend on
  how the ticks split the time.

At t0 every mapping gives ``T_world_desired0`` (the velocity mode starts at rest). Anchoring on
the *current* hand and *current* desired pose is therefore how a mode switch or a re-anchor is
done without the desired pose jumping. The session drives a mapping with :meth:`follow` on
each hand pose and :meth:`advance` on each control tick (the session's clock ``t``; no mapping
reads a clock of its own). All poses are in the world frame W, in metres.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import InvalidParameter, InvalidPose, MappingNotAnchored, UnknownMode

FloatArray = npt.NDArray[np.float64]


class Mode(StrEnum):
    """The teleoperation mappings; the values are what the API and storage carry."""

    DIRECT = "direct"
    WAND = "wand"
    SCALED = "scaled"
    VELOCITY = "velocity"

    @property
    def paper(self) -> bool:
        """Whether this is one of the paper's two mappings (the protocol's conditions)."""
        return self is Mode.DIRECT or self is Mode.WAND

    @property
    def targets_of(self) -> Mode:
        """Whose effector targets a trial in this mode uses: its own for the paper's modes,
        Direct's for the hybrids (they move the effector where Direct would put it)."""
        return self if self.paper else Mode.DIRECT


#: The paper's two mappings, in the protocol's order.
PAPER_MODES: tuple[Mode, ...] = (Mode.DIRECT, Mode.WAND)

#: The shortest wand :meth:`WandMapping.set_length` accepts, m (the tip must stay off the palm).
MIN_WAND_LENGTH_M = 0.05
#: The longest, m.
MAX_WAND_LENGTH_M = 1.5


@dataclass(frozen=True)
class MappingParams:
    """The hybrid mappings' parameters (the paper's two have none).

    Attributes:
        scaled_gain: Scaled Direct's gain on the hand's translation (2: twice as far).
        scaled_rotation_gain: Scaled Direct's gain on the hand's rotation angle.
        velocity_gain: the velocity mode's effector speed per metre of hand displacement past
            the deadband, 1/s (m/s per m).
        velocity_rotation_gain: its angular speed per radian of hand rotation past the
            deadband, 1/s (rad/s per rad).
        velocity_deadband_m: hand translation from the anchor that commands no motion, m.
        velocity_deadband_deg: hand rotation from the anchor that commands no rotation, deg.
        wand_length_rate_m_s: the fastest the wand's tip slides when its length is changed.
    """

    scaled_gain: float = 2.0
    scaled_rotation_gain: float = 1.0
    velocity_gain: float = 2.0
    velocity_rotation_gain: float = 1.0
    velocity_deadband_m: float = 0.01
    velocity_deadband_deg: float = 5.0
    wand_length_rate_m_s: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "scaled_gain",
            "scaled_rotation_gain",
            "velocity_gain",
            "velocity_rotation_gain",
            "wand_length_rate_m_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("velocity_deadband_m", "velocity_deadband_deg"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        if self.velocity_deadband_deg >= 180.0:
            raise ValueError(
                f"velocity_deadband_deg must be below 180, got {self.velocity_deadband_deg}"
            )

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def for_mode(self, mode: Mode | str) -> dict[str, float]:
        """The parameters ``mode`` uses (stored with its trials and mode changes)."""
        prefix = {
            Mode.SCALED: "scaled_",
            Mode.VELOCITY: "velocity_",
            Mode.WAND: "wand_",
        }.get(parse_mode(mode))
        if prefix is None:
            return {}
        return {k: v for k, v in self.as_dict().items() if k.startswith(prefix)}


def check_wand_length(length_m: Any) -> float:
    """``length_m`` as a float, checked within the wand's limits.

    Raises:
        InvalidParameter: not a number within [MIN_WAND_LENGTH_M, MAX_WAND_LENGTH_M].
    """
    try:
        value = float(length_m)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and MIN_WAND_LENGTH_M <= value <= MAX_WAND_LENGTH_M):
        raise InvalidParameter(
            f"the wand's length must be within {MIN_WAND_LENGTH_M} and {MAX_WAND_LENGTH_M} m, "
            f"got {length_m!r}"
        )
    return value


def _check_finite(T: pin.SE3, what: str) -> None:
    if not (np.all(np.isfinite(T.rotation)) and np.all(np.isfinite(T.translation))):
        raise InvalidPose(f"{what} contains NaN or infinity")


def shrink(x: FloatArray, deadband: float) -> FloatArray:
    """``x`` shortened by ``deadband`` along itself, zero inside it: ``x * max(0, 1 - d/|x|)``."""
    norm = float(np.linalg.norm(x))
    if norm <= deadband:
        return np.zeros(3)
    return np.asarray(x * (1.0 - deadband / norm), dtype=np.float64)


def _grow(x: FloatArray, deadband: float) -> FloatArray:
    """The inverse of :func:`shrink` outside the deadband (zero, and rounding noise about it,
    stay at zero: the hand at its anchor commands nothing)."""
    norm = float(np.linalg.norm(x))
    if norm <= 1e-12:
        return np.zeros(3)
    return np.asarray(x * (1.0 + deadband / norm), dtype=np.float64)


class _AnchoredMapping(ABC):
    """Shared anchoring bookkeeping and the session's interface (:meth:`follow`,
    :meth:`advance`, :meth:`hold`, :meth:`limit`)."""

    mode: Mode
    #: Whether the desired pose moves between hand poses (the session advances it each tick).
    integrates: bool = False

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

    def anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float = 0.0) -> None:
        """Start (or restart) the mapping at session time ``t``: the hand at ``T_world_hand0``
        gives ``T_world_desired0``.

        Raises:
            InvalidPose: a pose with NaN or infinity.
        """
        _check_finite(T_world_hand0, "the anchor hand pose")
        _check_finite(T_world_desired0, "the anchor desired pose")
        self._T_world_hand0 = T_world_hand0.copy()
        self._T_world_desired0 = T_world_desired0.copy()
        self._on_anchor(self._T_world_hand0, self._T_world_desired0, float(t))

    @abstractmethod
    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float) -> None:
        """Precompute the mapping's constant transform from the anchor poses."""

    @abstractmethod
    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand's world pose that brings the desired effector to ``T_world_desired``."""

    @abstractmethod
    def follow(self, T_world_hand: pin.SE3) -> pin.SE3:
        """A new hand pose: the desired effector's world pose now."""

    def advance(self, t: float) -> pin.SE3 | None:
        """The session clock reached ``t``: the new desired pose, or None when it did not move
        (the position mappings: it moves only with the hand)."""
        self._require(self._T_world_hand0)
        return None

    def hold(self, t: float) -> None:  # noqa: B027 (the position mappings: nothing to do)
        """The clock reached ``t`` with no fresh hand pose: nothing moves meanwhile."""

    def limit(self, T_world_desired: pin.SE3) -> None:  # noqa: B027
        """The session kept the desired pose at ``T_world_desired`` (the workspace box): an
        integrating mapping goes on from there (no wind-up beyond the box)."""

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

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float) -> None:
        self._T_left = T_world_desired0 * T_world_hand0.inverse()

    def desired(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Desired effector world pose for the hand's world pose."""
        return self._require(self._T_left).act(T_world_hand)

    def follow(self, T_world_hand: pin.SE3) -> pin.SE3:
        return self.desired(T_world_hand)

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand's world pose that gives ``T_world_desired`` (inverse of :meth:`desired`)."""
        return self._require(self._T_left).inverse() * T_world_desired


class ScaledDirectMapping(_AnchoredMapping):
    """Direct with gains: ``k_p`` times the hand's translation, ``k_r`` times its rotation angle
    (about the same axis), both read in the hand's anchor frame."""

    mode = Mode.SCALED

    def __init__(self, gain: float = 2.0, rotation_gain: float = 1.0) -> None:
        super().__init__()
        MappingParams(scaled_gain=gain, scaled_rotation_gain=rotation_gain)  # validates
        self.gain = float(gain)
        self.rotation_gain = float(rotation_gain)
        self._T_hand0_inv: pin.SE3 | None = None

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float) -> None:
        self._T_hand0_inv = T_world_hand0.inverse()

    def desired(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Desired effector world pose for the hand's world pose."""
        D = self._require(self._T_hand0_inv) * T_world_hand
        scaled = pin.SE3(
            pin.exp3(self.rotation_gain * pin.log3(D.rotation)), self.gain * D.translation
        )
        return self._require(self._T_world_desired0) * scaled

    def follow(self, T_world_hand: pin.SE3) -> pin.SE3:
        return self.desired(T_world_hand)

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand pose that gives ``T_world_desired`` (the smallest hand rotation that does:
        with a rotation gain above 1, several do)."""
        S = self._require(self._T_world_desired0).inverse() * T_world_desired
        D = pin.SE3(pin.exp3(pin.log3(S.rotation) / self.rotation_gain), S.translation / self.gain)
        return self._require(self._T_world_hand0) * D


class WandMapping(_AnchoredMapping):
    """A rigid virtual wand: the desired effector is the wand's tip, fixed in the hand frame.

    Its length (palm to tip) can be changed live with :meth:`set_length`: the tip slides along
    the stick (its direction and its rotation in the hand frame kept) at ``length_rate_m_s``
    at most, as the session clock advances.
    """

    mode = Mode.WAND

    def __init__(self, length_rate_m_s: float = 0.1) -> None:
        super().__init__()
        MappingParams(wand_length_rate_m_s=length_rate_m_s)  # validates
        self.length_rate_m_s = float(length_rate_m_s)
        self._T_hand_tip: pin.SE3 | None = None
        self._direction = np.array([1.0, 0.0, 0.0])  # the stick's unit vector, hand frame
        self._length = 0.0
        self._target_length = 0.0
        self._t = 0.0
        self._hand: pin.SE3 | None = None

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float) -> None:
        T_hand_tip = T_world_hand0.inverse() * T_world_desired0
        self._T_hand_tip = T_hand_tip
        length = float(np.linalg.norm(T_hand_tip.translation))
        if length > 1e-9:
            self._direction = T_hand_tip.translation / length
        self._length = self._target_length = length
        self._t = t
        self._hand = T_world_hand0.copy()

    @property
    def T_hand_tip(self) -> pin.SE3:
        """The wand's geometry: the tip (desired effector) pose in the hand frame."""
        return self._require(self._T_hand_tip).copy()

    @property
    def length_m(self) -> float:
        """Distance from the hand origin (palm) to the tip now, metres."""
        return float(np.linalg.norm(self._require(self._T_hand_tip).translation))

    @property
    def target_length_m(self) -> float:
        """The length the tip is sliding to (``length_m`` when it is not sliding)."""
        self._require(self._T_hand_tip)
        return self._target_length

    def set_length(self, length_m: float) -> None:
        """Slide the tip to ``length_m`` from the palm, starting now, at the rate limit.

        Raises:
            InvalidParameter: not a number within [MIN_WAND_LENGTH_M, MAX_WAND_LENGTH_M].
        """
        self._require(self._T_hand_tip)
        self._target_length = check_wand_length(length_m)

    def desired(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Desired effector world pose (the wand tip) for the hand's world pose."""
        return T_world_hand.act(self._require(self._T_hand_tip))

    def follow(self, T_world_hand: pin.SE3) -> pin.SE3:
        self._hand = T_world_hand.copy()
        return self.desired(T_world_hand)

    def advance(self, t: float) -> pin.SE3 | None:
        T_hand_tip = self._require(self._T_hand_tip)
        dt = t - self._t
        if dt <= 0.0:
            return None
        self._t = t
        gap = self._target_length - self._length
        if gap == 0.0:
            return None
        step = min(abs(gap), self.length_rate_m_s * dt)
        self._length = (
            self._target_length if step == abs(gap) else self._length + math.copysign(step, gap)
        )
        self._T_hand_tip = pin.SE3(T_hand_tip.rotation, self._direction * self._length)
        assert self._hand is not None
        return self.desired(self._hand)

    def hold(self, t: float) -> None:
        self._t = max(self._t, t)

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand's world pose that puts the tip at ``T_world_desired``."""
        return T_world_desired * self._require(self._T_hand_tip).inverse()


class VelocityMapping(_AnchoredMapping):
    """Rate control: the hand's displacement from its anchor, past a deadband, is the desired
    effector's twist (in its own frame); the desired pose integrates it over the session clock.

    Args:
        gain: m/s of effector speed per metre of hand translation past the deadband.
        rotation_gain: rad/s per radian of hand rotation past the deadband.
        deadband_m: hand translation that commands nothing, m.
        deadband_deg: hand rotation that commands nothing, degrees.
    """

    mode = Mode.VELOCITY
    integrates = True
    #: :meth:`hand_for`'s horizon: the hand pose it gives brings the desired pose to the goal
    #: in this long, s.
    HORIZON_S = 1.0

    def __init__(
        self,
        gain: float = 2.0,
        rotation_gain: float = 1.0,
        deadband_m: float = 0.01,
        deadband_deg: float = 5.0,
    ) -> None:
        super().__init__()
        MappingParams(  # validates
            velocity_gain=gain,
            velocity_rotation_gain=rotation_gain,
            velocity_deadband_m=deadband_m,
            velocity_deadband_deg=deadband_deg,
        )
        self.gain = float(gain)
        self.rotation_gain = float(rotation_gain)
        self.deadband_m = float(deadband_m)
        self.deadband_rad = math.radians(deadband_deg)
        self._T_hand0_inv: pin.SE3 | None = None
        self._T: pin.SE3 | None = None  # the integrated desired pose
        self._xi = np.zeros(6)  # the body twist (v, w) commanded now
        self._t = 0.0

    def _on_anchor(self, T_world_hand0: pin.SE3, T_world_desired0: pin.SE3, t: float) -> None:
        self._T_hand0_inv = T_world_hand0.inverse()
        self._T = T_world_desired0.copy()
        self._xi = np.zeros(6)
        self._t = t

    @property
    def T_world_desired(self) -> pin.SE3:
        """The integrated desired pose now."""
        return self._require(self._T).copy()

    @property
    def twist(self) -> FloatArray:
        """The twist commanded now, (v m/s, w rad/s) in the desired effector's frame."""
        self._require(self._T)
        return self._xi.copy()

    def twist_for(self, T_world_hand: pin.SE3) -> FloatArray:
        """The twist (v, w) the hand at ``T_world_hand`` commands, in the effector's frame."""
        D = self._require(self._T_hand0_inv) * T_world_hand
        v = self.gain * shrink(np.asarray(D.translation), self.deadband_m)
        w = self.rotation_gain * shrink(pin.log3(D.rotation), self.deadband_rad)
        return np.concatenate([v, w])

    def follow(self, T_world_hand: pin.SE3) -> pin.SE3:
        """Set the twist from the hand; the desired pose moves as the clock advances."""
        self._xi = self.twist_for(T_world_hand)
        return self._require(self._T).copy()

    def advance(self, t: float) -> pin.SE3 | None:
        T = self._require(self._T)
        dt = t - self._t
        if dt <= 0.0:
            return None
        self._t = t
        if not self._xi.any():
            return None
        self._T = T * pin.exp6(pin.Motion(self._xi * dt))
        return self._T.copy()

    def hold(self, t: float) -> None:
        self._t = max(self._t, t)

    def limit(self, T_world_desired: pin.SE3) -> None:
        self._require(self._T)
        self._T = T_world_desired.copy()

    def hand_for(self, T_world_desired: pin.SE3) -> pin.SE3:
        """The hand pose whose twist brings the desired pose from where it is now to
        ``T_world_desired`` in :attr:`HORIZON_S` (an exact screw; needs a hand rotation below
        pi from the anchor)."""
        xi = pin.log6(self._require(self._T).inverse() * T_world_desired).vector / self.HORIZON_S
        p = _grow(xi[:3] / self.gain, self.deadband_m)
        r = _grow(xi[3:] / self.rotation_gain, self.deadband_rad)
        return self._require(self._T_world_hand0) * pin.SE3(pin.exp3(r), p)


Mapping = DirectMapping | WandMapping | ScaledDirectMapping | VelocityMapping


def make_mapping(
    mode: Mode | str,
    *,
    scaled_gain: float = 2.0,
    scaled_rotation_gain: float = 1.0,
    velocity_gain: float = 2.0,
    velocity_rotation_gain: float = 1.0,
    velocity_deadband_m: float = 0.01,
    velocity_deadband_deg: float = 5.0,
    wand_length_rate_m_s: float = 0.1,
) -> Mapping:
    """A new, unanchored mapping for ``mode``; each mode reads only its own parameters (see
    :class:`MappingParams` for their meaning; the defaults are its defaults).

    Raises:
        UnknownMode: an unknown mode name.
        ValueError: a parameter out of range.
    """
    m = parse_mode(mode)
    if m is Mode.DIRECT:
        return DirectMapping()
    if m is Mode.WAND:
        return WandMapping(wand_length_rate_m_s)
    if m is Mode.SCALED:
        return ScaledDirectMapping(scaled_gain, scaled_rotation_gain)
    return VelocityMapping(
        velocity_gain, velocity_rotation_gain, velocity_deadband_m, velocity_deadband_deg
    )


def mapping_from_params(mode: Mode | str, params: MappingParams) -> Mapping:
    """:func:`make_mapping` with the parameters of ``params``."""
    return make_mapping(mode, **params.as_dict())


def parse_mode(mode: Mode | str | Any) -> Mode:
    """``mode`` as a :class:`Mode`.

    Raises:
        UnknownMode: a name that is not a mode's.
    """
    try:
        return Mode(mode)
    except ValueError as exc:
        known = ", ".join(m.value for m in Mode)
        raise UnknownMode(f"unknown mapping mode {mode!r}; known modes: {known}") from exc
