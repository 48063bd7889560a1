"""Resolved-rate servo: effector pose error -> joint velocities, inside every limit.

The paper's controller. With ``T_base_ee`` the current and ``T_base_desired`` the desired
effector pose (both in the base frame), the commanded effector twist is

    twist = k * log6(T_base_ee^-1 T_base_desired)

expressed in the effector's LOCAL frame ([v; w], m/s and rad/s), so a pure translation error
decays exactly exponentially with time constant 1/k. The joint velocities come from the
effector's LOCAL frame Jacobian by damped least squares, solving the 6x6 system
(J J^T + lambda^2 I) y = twist and taking dq = J^T y.

Every limit is enforced by ONE uniform scale factor on dq, so the direction of the joint motion
(and of the effector twist J dq) is kept:

- joint speeds: |dq_i| <= v_max_i;
- joint positions: near a bounded joint's limit (inside ``joint_margin_rad``) the speed towards
  it is at most ``limit_gain`` times the distance left to the margin, so the joint approaches
  ``limit -+ margin`` exponentially and never crosses it; continuous joints are skipped;
- Cartesian caps: ||v|| <= max_linear_speed_mps, ||w|| <= max_angular_speed_rps, with
  [v; w] = J dq the twist the joints actually produce;
- singularities (as MoveIt Servo does with the Jacobian's condition number): full speed below
  ``singularity_lower_threshold``, linear decrease to zero at ``singularity_hard_threshold``,
  applied only when the motion goes towards a higher condition number (so the servo never
  speeds up into a singularity and can always back out of one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg import lapack

from robot.errors import InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]

_ROOM_FLOOR = 1e-12  # rad/s; the speed allowed towards a limit once at the margin


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of :class:`ResolvedRateServo` (and of the controller's stop ramp).

    Attributes:
        gain: k, 1/s; the closed-loop bandwidth (time constant 1/k).
        damping: lambda of the damped least squares, in the Jacobian's units (m/rad, 1).
        joint_margin_rad: distance kept from every bounded joint limit, rad.
        limit_gain: 1/s; speed allowed towards a limit per radian left to the margin. Must
            stay below 1/control period so that one step cannot cross the margin.
        singularity_lower_threshold: condition number of J below which the speed is not
            reduced. J mixes m/rad and rad/rad rows; for the arms here a condition number of
            10-25 is the ordinary workspace, a few hundred is close to a stretched arm.
        singularity_hard_threshold: condition number at which motion towards the
            singularity stops.
        singularity_probe_rad: joint-space step used to tell whether the motion goes towards
            a higher condition number, rad.
        stop_deceleration_rps2: deceleration of the fastest joint when the controller brings
            the arm to rest (watchdog), rad/s^2.
    """

    gain: float = 0.5
    damping: float = 0.01
    joint_margin_rad: float = math.radians(3.0)
    limit_gain: float = 5.0
    singularity_lower_threshold: float = 40.0
    singularity_hard_threshold: float = 120.0
    singularity_probe_rad: float = 1e-3
    stop_deceleration_rps2: float = 3.0

    def __post_init__(self) -> None:
        positive = {
            "gain": self.gain,
            "damping": self.damping,
            "limit_gain": self.limit_gain,
            "singularity_probe_rad": self.singularity_probe_rad,
            "stop_deceleration_rps2": self.stop_deceleration_rps2,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise InvalidServoConfig(f"ServoConfig.{name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.joint_margin_rad) and self.joint_margin_rad >= 0.0):
            raise InvalidServoConfig(
                f"ServoConfig.joint_margin_rad must be finite and >= 0, got {self.joint_margin_rad}"
            )
        lo, hi = self.singularity_lower_threshold, self.singularity_hard_threshold
        if not (math.isfinite(lo) and math.isfinite(hi) and 1.0 <= lo < hi):
            raise InvalidServoConfig(
                "ServoConfig needs 1 <= singularity_lower_threshold < singularity_hard_threshold, "
                f"got {lo} and {hi}"
            )


class ServoCommand(NamedTuple):
    """One servo output.

    Attributes:
        dq: joint velocities to command, rad/s (a new array each call).
        twist: commanded effector twist after scaling, LOCAL effector frame, [v (m/s); w (rad/s)].
        position_error_m: distance from the effector to the desired position, m.
        angle_error_rad: geodesic angle between current and desired orientation, rad.
        scale: the uniform factor in [0, 1] applied to the unconstrained solution.
        condition_number: condition number of the 6 x nv Jacobian (sigma_max / sigma_min).
    """

    dq: Vector
    twist: Vector
    position_error_m: float
    angle_error_rad: float
    scale: float
    condition_number: float


class ResolvedRateServo:
    """Resolved-rate control of one arm's effector.

    Holds its own Pinocchio data (one servo per thread) and preallocated buffers.

    Args:
        robot: the arm.
        config: parameters; defaults to ``ServoConfig()``.
    """

    def __init__(self, robot: RobotModel, config: ServoConfig | None = None) -> None:
        self.robot = robot
        self.config = config if config is not None else ServoConfig()
        cfg = self.config
        self._model = robot.model
        self._data = robot.new_data()
        self._probe_data = robot.new_data()
        self._fid = robot.ee_frame_id
        self._nv = robot.model.nv
        self._damping_diag = np.eye(6) * cfg.damping**2
        # Joint speed and position limits as one-sided constraints per joint, checked in plain
        # Python on the 7 floats (a dozen numpy calls on 2 x 7 arrays cost more than the math):
        # moving in +q the speed is at most room = min(v_max, limit_gain * (upper - margin - q)),
        # in -q at most min(v_max, limit_gain * (q - lower - margin)); the distance is inf for
        # continuous joints, so only v_max binds there.
        hi = np.asarray(robot.q_upper, dtype=np.float64) - cfg.joint_margin_rad
        lo = np.asarray(robot.q_lower, dtype=np.float64) + cfg.joint_margin_rad
        gain = float(cfg.limit_gain)
        # Per joint: (limit_gain * (upper - margin), limit_gain * (lower + margin), v_max).
        self._limit_rows: tuple[tuple[float, float, float], ...] = tuple(
            zip(
                (gain * hi).tolist(),
                (gain * lo).tolist(),
                np.asarray(robot.v_max, dtype=np.float64).tolist(),
                strict=True,
            )
        )
        self._limit_gain = gain
        self._max_v = float(robot.max_linear_speed_mps)
        self._max_w = float(robot.max_angular_speed_rps)
        self._A = np.empty((6, 6))

    def compute(self, q: Vector, T_base_desired: pin.SE3) -> ServoCommand:
        """Joint velocities that move the effector towards ``T_base_desired``.

        Args:
            q: current joint positions, rad, length nv (trusted: validated by the caller).
            T_base_desired: desired effector pose in the base frame.

        Returns:
            The command; ``dq`` respects every limit listed in the module docstring.
        """
        cfg = self.config
        model, data, fid = self._model, self._data, self._fid
        # One pass over the chain: joint placements and joint Jacobians together; the frame
        # placement and its LOCAL Jacobian are then read off without a second pass.
        pin.computeJointJacobians(model, data, q)
        T_base_ee = pin.updateFramePlacement(model, data, fid)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
        T_ee_desired = T_base_ee.actInv(T_base_desired)
        err_motion = pin.log6(T_ee_desired)  # keep it alive: .vector is a view into it
        err = err_motion.vector
        # |t| of T_ee_desired is the base-frame distance (a rotation keeps norms).
        position_error = math.hypot(*T_ee_desired.translation.tolist())
        e = err.tolist()
        angle_error = math.hypot(e[3], e[4], e[5])
        twist = err * cfg.gain  # an array of its own (returned to the caller)

        A = self._A
        np.dot(J, J.T, out=A)
        condition_number = self._condition_number(A)
        A += self._damping_diag
        # Damped least squares on the 6x6 system (J J^T + lambda^2 I) y = twist; dq = J^T y.
        # A is symmetric: its transpose is the Fortran-ordered view LAPACK takes as is.
        _, y, info = lapack.dposv(A.T, twist, overwrite_a=1)
        # info != 0: not for lambda > 0 and a finite J. A non-finite error: a finite but absurd
        # target (|t| ~ 1e308) overflows in the pose error. Keep the arm still in both cases.
        if info != 0 or not math.isfinite(position_error + sum(e)):
            return ServoCommand(
                np.zeros(self._nv), np.zeros(6), position_error, angle_error, 0.0, condition_number
            )
        dq = y.dot(J)  # = J^T y

        scale = self._constraint_scale(q, dq, J)
        if condition_number > cfg.singularity_lower_threshold and scale > 0.0:
            scale *= self._singularity_scale(q, dq, condition_number)
        if scale < 1.0:
            dq *= scale
            twist *= scale
        return ServoCommand(dq, twist, position_error, angle_error, scale, condition_number)

    def limit_scale(self, q: Vector, dq: Vector) -> float:
        """Largest s in [0, 1] such that ``s * dq`` meets the joint speed and position limits.

        Args:
            q: joint positions, rad.
            dq: joint velocities, rad/s.

        Returns:
            The uniform scale factor (used by the controller's stop ramp too).
        """
        gain = self._limit_gain
        worst = 0.0  # largest speed / room over the binding directions; <= 1 is feasible
        for qi, di, (hi_g, lo_g, v_max) in zip(
            q.tolist(), dq.tolist(), self._limit_rows, strict=True
        ):
            if di > 0.0:
                room = hi_g - gain * qi
            elif di < 0.0:
                room = gain * qi - lo_g
                di = -di
            else:
                continue  # not moving: never binding
            # At (or past) an edge the room is a tiny positive number rather than 0: moving
            # towards it is then scaled to nothing, and the division needs no special case.
            # (Comparisons rather than min/max: this runs every tick and they cost half.)
            if room < _ROOM_FLOOR:
                room = _ROOM_FLOOR
            if room > v_max:
                room = v_max
            ratio = di / room
            if ratio > worst:
                worst = ratio
        return 1.0 / worst if worst > 1.0 else 1.0

    # --- the scalings ---------------------------------------------------------------------

    def _constraint_scale(self, q: Vector, dq: Vector, J: npt.NDArray[np.float64]) -> float:
        """Largest s in [0, 1] such that s * dq meets joint speed, limit and Cartesian caps."""
        scale = self.limit_scale(q, dq)
        v = J.dot(dq).tolist()
        lin = math.hypot(v[0], v[1], v[2])
        ang = math.hypot(v[3], v[4], v[5])
        if lin * scale > self._max_v:
            scale = self._max_v / lin
        if ang * scale > self._max_w:
            scale = self._max_w / ang
        return scale

    def _singularity_scale(self, q: Vector, dq: Vector, condition_number: float) -> float:
        """MoveIt-style slowdown: 1 below the lower threshold, 0 at the hard one.

        Applied only if a small step along dq increases the condition number.
        """
        cfg = self.config
        norm = math.sqrt(float(dq.dot(dq)))
        if norm == 0.0:
            return 1.0
        q_probe = q + (cfg.singularity_probe_rad / norm) * dq
        J = pin.computeFrameJacobian(self._model, self._probe_data, q_probe, self._fid, pin.LOCAL)
        if self._condition_number(J.dot(J.T)) <= condition_number:
            return 1.0  # moving away from the singularity: never slowed down
        lo, hi = cfg.singularity_lower_threshold, cfg.singularity_hard_threshold
        return max(0.0, min(1.0, (hi - condition_number) / (hi - lo)))

    @staticmethod
    def _condition_number(JJt: npt.NDArray[np.float64]) -> float:
        """sigma_max / sigma_min of J from the eigenvalues of J J^T (inf if rank deficient).

        Exact (to rounding) every tick, as reported in ServoCommand. Measured alternatives that
        did not pay: Eigen's SelfAdjointEigenSolver through eigenpy (same cost within noise), and
        skipping the eigenvalues when the bound cond^2 <= trace(JJ^T) trace((JJ^T)^-1) is below
        the lower threshold (true in ~90 % of the workspace near home, but the bound needs a
        triangular inverse and two norms, timed at about half of dsyev, and the reported value
        would then be a bound, not the condition number).
        """
        w, _, info = lapack.dsyev(JJt, compute_v=0)  # symmetric: C order is fine
        if info != 0:
            return math.inf
        ev = w.tolist()  # ascending
        lo, hi = ev[0], ev[-1]
        if not lo > 0.0:
            return math.inf
        return math.sqrt(hi / lo)
