"""A simulated arm: integrates commanded joint velocities, nothing else.

It implements :class:`robot.backends.base.RobotBackend`. It clamps nothing: joint limits, speed caps
and Cartesian caps are the servo's job, and the tests check the servo through this simulator.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg import blas

from robot.backends.base import RobotState
from robot.errors import InvalidConfiguration, InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]


class SimulatedArm:
    """Kinematic simulation of an arm under joint velocity control.

    The commanded joint velocities are integrated at a fixed control period (explicit Euler on
    the positions), optionally through a first-order lag on the joint velocities, which stands
    for the arm's low-level velocity loop.

    Args:
        robot: the arm model.
        q0: initial joint positions, rad; defaults to ``robot.q_home``.
        velocity_lag_s: time constant of the first-order lag from commanded to actual joint
            velocity, s; 0 for none (actual = commanded).
        control_period_s: integration step, s (the arm's 1 kHz low-level loop by default).

    Raises:
        InvalidConfiguration: ``q0`` has the wrong length or a non-finite entry.
        InvalidServoConfig: a negative lag or a non-positive period.
    """

    def __init__(
        self,
        robot: RobotModel,
        q0: npt.ArrayLike | None = None,
        velocity_lag_s: float = 0.0,
        control_period_s: float = 0.001,
    ) -> None:
        if not (math.isfinite(velocity_lag_s) and velocity_lag_s >= 0.0):
            raise InvalidServoConfig(f"velocity_lag_s must be >= 0, got {velocity_lag_s}")
        if not (math.isfinite(control_period_s) and control_period_s > 0.0):
            raise InvalidServoConfig(f"control_period_s must be > 0, got {control_period_s}")
        self.robot = robot
        self.velocity_lag_s = float(velocity_lag_s)
        self.control_period_s = float(control_period_s)
        self._model = robot.model
        self._data = robot.new_data()
        self._fid = robot.ee_frame_id
        # The state is published as one (t, q, dq) tuple whose arrays are never written after
        # publication (step and stop make new ones): read_state takes it in one attribute load,
        # which is atomic, so it needs no lock and never sees a half-written step.
        q = robot.check_q(robot.q_home if q0 is None else q0).copy()
        self._state: tuple[float, Vector, Vector] = (0.0, q, np.zeros(robot.nq))
        self._dq_cmd = np.zeros(robot.nq)  # replaced as a whole, never written in place
        self._nq = robot.nq
        # stop() comes from other threads (an e-stop from the API) while the control thread
        # steps: serialised, so no step can integrate a velocity that a stop has zeroed.
        self._lock = threading.Lock()

    @property
    def t(self) -> float:
        """Simulated time, s (advanced by :meth:`step`)."""
        return self._state[0]

    def read_state(self) -> RobotState:
        """Return the current state; ``T_base_ee`` from the model's forward kinematics."""
        t, q, dq = self._state  # one load: a consistent snapshot, never written afterwards
        pin.forwardKinematics(self._model, self._data, q)
        # updateFramePlacement returns a new SE3 (a copy of data.oMf[fid]): no copy needed.
        T_base_ee = pin.updateFramePlacement(self._model, self._data, self._fid)
        return RobotState(t, q.copy(), dq.copy(), T_base_ee)

    def command_joint_velocities(self, dq: Vector) -> None:
        """Set the commanded joint velocities, rad/s (held until the next command).

        Raises:
            InvalidConfiguration: wrong length or a non-finite entry; the command is refused
                and the previous one stays.
        """
        # A copy of its own (the caller may change its array afterwards), never written in
        # place: step() may then share it as the actual velocity.
        command = np.array(dq, dtype=np.float64)
        # The sum is finite if every entry is and none is huge (~1e308): one cheap check for
        # NaN and inf (Python's float sum on the list: cheaper than a numpy call), entry by
        # entry only when it fails (huge but finite passes).
        if command.shape == (self._nq,) and (
            math.isfinite(sum(command.tolist())) or bool(np.isfinite(command).all())
        ):
            # One attribute store, atomic: no lock needed (a stop under way is ordered before
            # or after it either way; the controller's own lock keeps commands after its stop).
            self._dq_cmd = command
            return
        raise InvalidConfiguration(
            f"{self.robot.name}: expected {self.robot.nq} finite joint velocities (rad/s), "
            f"got {np.asarray(dq).tolist()}"
        )

    def stop(self) -> None:
        """Zero the commanded and the actual joint velocities at once (waits for a step that
        is under way, so nothing moves after this returns)."""
        zero = np.zeros(self._nq)
        with self._lock:
            self._dq_cmd = zero
            t, q, _ = self._state
            self._state = (t, q, zero)

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds.

        ``dt`` is split into equal sub-steps no longer than the control period.

        Raises:
            InvalidServoConfig: ``dt`` negative or not finite.
        """
        if not (math.isfinite(dt) and dt >= 0.0):
            raise InvalidServoConfig(f"step dt must be finite and >= 0, got {dt}")
        if dt == 0.0:
            return
        with self._lock:
            t, q, dq = self._state
            if self.velocity_lag_s == 0.0:
                # Without a lag the velocity is constant over dt: sub-steps would change
                # nothing. q + dt dq by BLAS's daxpy on a copy (one call; numpy needs two).
                dq = self._dq_cmd
                q = blas.daxpy(dq, q.copy(), self._nq, dt)
            else:
                n = max(1, math.ceil(dt / self.control_period_s - 1e-9))
                h = dt / n
                # Exact discretisation of the first-order lag over one sub-step.
                alpha = -math.expm1(-h / self.velocity_lag_s)
                q = q.copy()
                dq_cmd = self._dq_cmd
                for _ in range(n):
                    dq = dq + alpha * (dq_cmd - dq)
                    q += h * dq
            self._state = (t + dt, q, dq)
