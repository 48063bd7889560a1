"""The arm's state snapshot, :class:`RobotState` (the backend contract's record, robot/backend.py).

A read-only record class rather than a NamedTuple: one is built every control tick, and compiled
(robot/native.py) it costs a tenth of a NamedTuple, whose constructor is interpreted Python even
in the build. Properties over private slots keep it read-only in the sources and the build alike.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pinocchio as pin

Vector = npt.NDArray[np.float64]


class RobotState:
    """A snapshot of the arm (read-only).

    Attributes:
        t: time of the snapshot on the backend's clock, s.
        q: joint positions, rad.
        dq: joint velocities, rad/s.
        T_base_ee: effector pose in the base frame.
    """

    __slots__ = ("_T_base_ee", "_dq", "_q", "_t")

    def __init__(self, t: float, q: Vector, dq: Vector, T_base_ee: pin.SE3) -> None:
        self._t = t
        self._q = q
        self._dq = dq
        self._T_base_ee = T_base_ee

    @property
    def t(self) -> float:
        return self._t

    @property
    def q(self) -> Vector:
        return self._q

    @property
    def dq(self) -> Vector:
        return self._dq

    @property
    def T_base_ee(self) -> pin.SE3:
        return self._T_base_ee

    def __repr__(self) -> str:
        return (
            f"RobotState(t={self._t!r}, q={self._q.tolist()!r}, dq={self._dq.tolist()!r}, "
            f"T_base_ee={self._T_base_ee.homogeneous.tolist()!r})"
        )
