"""The arm controller: servo, stale-command watchdog and emergency stop, over a backend.

Each :meth:`ArmController.step` reads the backend, computes the joint velocities and commands
them. The desired effector pose comes from :meth:`ArmController.set_desired`; if no new one
arrives for ``watchdog_timeout_s`` the controller brings the arm to rest smoothly (the fastest
joint decelerates at ``ServoConfig.stop_deceleration_rps2``, all joints scaled together so the
motion keeps its direction) and reports ``watchdog_tripped``. An emergency stop commands zero at
once through ``backend.stop()`` and refuses to move until :meth:`ArmController.rearm`; after a
re-arm the arm stays still until a desired pose is set again, so nothing jumps.

Times ``t`` are seconds on the caller's clock (the same clock for ``set_desired`` and ``step``).
"""

from __future__ import annotations

import math
import threading
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from robot.backends.base import RobotBackend
from robot.errors import InvalidServoConfig, InvalidTarget
from robot.model import RobotModel
from robot.servo import ResolvedRateServo, ServoCommand, ServoConfig

Vector = npt.NDArray[np.float64]


class ControllerState(NamedTuple):
    """What the controller did at one step.

    Attributes:
        t: time of the step, s.
        q: measured joint positions, rad.
        dq: joint velocities commanded at this step, rad/s.
        T_base_ee: measured effector pose in the base frame.
        T_base_desired: desired effector pose in the base frame (None before the first
            ``set_desired`` and after a re-arm).
        position_error_m: distance from the effector to the desired position, m (0 if none).
        angle_error_rad: angle between current and desired orientation, rad (0 if none).
        watchdog_tripped: no desired pose for longer than the timeout; the arm is brought
            to rest.
        estopped: emergency stop engaged; the arm does not move until ``rearm()``.
        scale: the servo's uniform speed factor in [0, 1] (0 when not servoing).
    """

    t: float
    q: Vector
    dq: Vector
    T_base_ee: pin.SE3
    T_base_desired: pin.SE3 | None
    position_error_m: float
    angle_error_rad: float
    watchdog_tripped: bool
    estopped: bool
    scale: float


class ArmController:
    """Drives one arm's effector towards the latest desired pose.

    Thread-safe: ``set_desired``, ``emergency_stop`` and ``rearm`` may be called from other
    threads than the one calling ``step``.

    Args:
        robot: the arm model.
        backend: the arm (simulated or real).
        servo_config: servo parameters; defaults to ``ServoConfig()``.
        watchdog_timeout_s: how long a desired pose stays valid without a new one, s.

    Raises:
        InvalidServoConfig: a non-positive timeout.
    """

    def __init__(
        self,
        robot: RobotModel,
        backend: RobotBackend,
        servo_config: ServoConfig | None = None,
        watchdog_timeout_s: float = 0.1,
    ) -> None:
        if not (math.isfinite(watchdog_timeout_s) and watchdog_timeout_s > 0.0):
            raise InvalidServoConfig(f"watchdog_timeout_s must be > 0, got {watchdog_timeout_s}")
        self.robot = robot
        self.backend = backend
        self.servo = ResolvedRateServo(robot, servo_config)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        # Guards the e-stop flag and the writes of the desired pose; held around every backend
        # command and stop so that no command can follow an emergency stop.
        self._lock = threading.Lock()
        # (desired pose, time it was set), replaced as a whole: step reads it in one attribute
        # load, which is atomic, so the pose and its time always belong together without the lock.
        self._desired: tuple[pin.SE3, float] | None = None
        self._estopped = False
        self._dq_last = np.zeros(robot.nq)
        self._t_last: float | None = None
        self._last_command: ServoCommand | None = None

    @property
    def last_command(self) -> ServoCommand | None:
        """The servo's output at the last step that servoed (None if none yet)."""
        return self._last_command

    def set_desired(self, T_base_desired: pin.SE3, t: float) -> None:
        """Set the desired effector pose (base frame) received at time ``t``, s.

        Ignored while the emergency stop is engaged.

        Raises:
            InvalidTarget: not an SE3, or a non-finite entry, or a non-finite time.
        """
        if not isinstance(T_base_desired, pin.SE3):
            raise InvalidTarget(f"desired pose must be a pinocchio.SE3, got {type(T_base_desired)}")
        h = T_base_desired.homogeneous.ravel().tolist()
        # The sum of the 16 entries is finite if every entry is (NaN and inf propagate); if it is
        # not, check entry by entry so that huge but finite entries are not refused. (Python's
        # float sum: cheaper than numpy's on 16 values, and it overflows without a warning.)
        if not (math.isfinite(t) and (math.isfinite(sum(h)) or all(map(math.isfinite, h)))):
            raise InvalidTarget(f"desired pose and time must be finite, got t={t}")
        desired = T_base_desired.copy()  # the caller may change its SE3 afterwards
        with self._lock:
            if self._estopped:
                return
            self._desired = (desired, float(t))

    def emergency_stop(self) -> None:
        """Stop at once (``backend.stop()``) and refuse to move until :meth:`rearm`."""
        with self._lock:
            # Under the lock: a step running concurrently cannot command after this stop.
            self._estopped = True
            self._desired = None
            self._dq_last = np.zeros(self.robot.nq)
            self.backend.stop()

    def rearm(self) -> None:
        """Leave the emergency stop (no-op if not engaged).

        The arm stays still until a new desired pose is set, so nothing jumps.
        """
        with self._lock:
            if not self._estopped:
                return
            self._estopped = False
            self._desired = None
            self._dq_last = np.zeros(self.robot.nq)

    def step(self, t: float) -> ControllerState:
        """Read the arm, compute and command joint velocities for time ``t``, s.

        Returns:
            What was measured and commanded.
        """
        state = self.backend.read_state()
        latest = self._desired  # one load: the pose and its time together
        t_last, self._t_last = self._t_last, t
        tripped = False
        scale = 0.0
        position_error = angle_error = 0.0
        if latest is None:
            desired = None
            dq = np.zeros(self.robot.nq)
        elif t - latest[1] > self.watchdog_timeout_s:
            desired = latest[0]
            tripped = True
            dq = self._ramp_down(state.q, 0.0 if t_last is None else max(0.0, t - t_last))
            T_err = state.T_base_ee.actInv(desired)
            position_error = float(np.linalg.norm(T_err.translation))
            angle_error = float(np.linalg.norm(pin.log3(T_err.rotation)))
        else:
            desired = latest[0]
            # The backend's pose at q: the servo need not redo the forward kinematics.
            command = self.servo.compute(state.q, desired, state.T_base_ee)
            self._last_command = command
            # One unpacking (a NamedTuple's fields read by name cost a call each).
            dq, _, position_error, angle_error, scale, _, _ = command
        with self._lock:
            estopped = self._estopped
            if estopped:  # engaged since the read above: command nothing
                dq = np.zeros(self.robot.nq)
                desired, tripped, scale = None, False, 0.0
                position_error = angle_error = 0.0
            else:
                self.backend.command_joint_velocities(dq)
            self._dq_last = dq
        return ControllerState(
            t, state.q, dq, state.T_base_ee, desired, position_error, angle_error,
            tripped, estopped, scale,
        )  # fmt: skip

    def _ramp_down(self, q: Vector, dt: float) -> Vector:
        """The last command, slowed by at most ``stop_deceleration_rps2 * dt`` on its fastest
        joint (all joints by the same factor), and kept inside the joint limits."""
        dq = self._dq_last.copy()
        peak = float(np.max(np.abs(dq)))
        if peak == 0.0:
            return dq
        decrement = self.servo.config.stop_deceleration_rps2 * dt
        dq *= max(0.0, 1.0 - decrement / peak)
        dq *= self.servo.limit_scale(q, dq)
        if self.servo.envelope is not None:  # the ramp keeps the collision envelope too
            dq, _ = self.servo.envelope.limit(q, dq)
        return dq
