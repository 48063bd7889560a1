"""Resolved-rate servo: effector pose error -> joint velocities, inside every limit.

The paper's controller. With ``T_base_ee`` the current and ``T_base_desired`` the desired
effector pose (both in the base frame), the commanded effector twist is

    twist = k * log6(T_base_ee^-1 T_base_desired)

expressed in the effector's LOCAL frame ([v; w], m/s and rad/s), so a pure translation error
decays exactly exponentially with time constant 1/k. The joint velocities come from the
effector's LOCAL frame Jacobian by damped least squares, solving the 6x6 system
(J J^T + lambda^2 I) y = twist and taking dq = J^T y.

The limits:

- joint speeds: |dq_i| <= v_max_i, by one uniform scale factor on dq (the direction of the
  joint motion, and of the effector twist J dq, is kept);
- Cartesian caps: ||v|| <= max_linear_speed_mps, ||w|| <= max_angular_speed_rps, with
  [v; w] = J dq the twist the joints actually produce, by the same uniform factor;
- joint positions: near a bounded joint's limit (inside ``joint_margin_rad``) the speed towards
  it is at most ``limit_gain`` times the distance left to the margin, so the joint approaches
  ``limit -+ margin`` exponentially and never crosses it; continuous joints are skipped. This
  one clamps the joint concerned only: a uniform factor would stop the whole arm when one joint
  reaches its margin while the target pulls it on, and the arm could never move towards that
  target again. A clamp must not turn the arm away from the desired pose, though: the other
  joints' speeds were solved for a clamped joint that moved, and alone their motion can raise
  the pose error (from the Gen3's joint_6 at its margin, the effector ran from 9.8 cm to
  45.6 cm off a desired pose held still, in 3 s). When the clamped motion's twist points
  against the pose error, the free joints solve again for what is left, and if even that moves
  away the arm holds still (:meth:`ResolvedRateServo._clamped_descent`);
- singularities (as MoveIt Servo does with the Jacobian's condition number): full speed below
  ``singularity_lower_threshold``; above it, the part of the joint motion that raises the
  condition number (its component along the condition number's gradient in joint space) is
  scaled down linearly, to zero at ``singularity_hard_threshold`` and reversed beyond it (so a
  coarse step that lands past the threshold is pulled back), while the rest of the motion keeps
  its speed. So the servo never speeds up into a singularity, always backs out of one, and does
  not lock up at the threshold: MoveIt's uniform slowdown stops the whole motion there, and an
  arm whose way to the target (or back) first raises the condition number (the Gen3's wrist
  with joint_6 near 0) then never moves again. The speed limits and caps then scale the
  resulting motion uniformly;
- the workspace box (optional, :class:`WorkspaceBox`; the session always sets it): the
  effector's origin never leaves a box. Near a face its speed out through that face is at most
  ``limit_gain`` times the distance left (the joint limits' rule, in Cartesian space), so it
  approaches the face exponentially and never crosses it; from outside it may only come back.
  Keeping the desired pose inside the box is not enough on its own: the effector's path to it
  need not stay inside (a stretched arm once swung about its first joint, out of the box and
  behind the base, when the clamp at joint_6's margin turned it away from the desired pose).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg import blas, lapack

from robot.collision import CollisionEnvelope, EnvelopeConfig
from robot.errors import InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]

_ROOM_FLOOR = 1e-12  # rad/s; the speed allowed towards a limit once at the margin


@dataclass(frozen=True, eq=False)
class WorkspaceBox:
    """An axis-aligned box, in a frame F, that the effector's origin may not leave.

    Attributes:
        T_frame_base: the base's pose in F (the box's axes are F's), e.g. the world frame's
            ``T_world_base``.
        lower_m: the box's lower corner in F (x, y, z), metres.
        upper_m: its upper corner, metres.
    """

    T_frame_base: pin.SE3
    lower_m: tuple[float, float, float]
    upper_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        values = (*self.lower_m, *self.upper_m)
        if len(self.lower_m) != 3 or len(self.upper_m) != 3:
            raise InvalidServoConfig("WorkspaceBox needs 3-D corners")
        if not all(math.isfinite(v) for v in values):
            raise InvalidServoConfig(f"WorkspaceBox corners must be finite, got {values}")
        if not all(lo < hi for lo, hi in zip(self.lower_m, self.upper_m, strict=True)):
            raise InvalidServoConfig(
                f"WorkspaceBox lower corner {self.lower_m} not below {self.upper_m}"
            )
        if not np.isfinite(self.T_frame_base.homogeneous).all():
            raise InvalidServoConfig("WorkspaceBox.T_frame_base must be finite")

    def contains(self, p_base: Vector, tolerance_m: float = 0.0) -> bool:
        """Whether a position in the base frame lies in the box (within ``tolerance_m``)."""
        u = self.T_frame_base.act(np.asarray(p_base, dtype=np.float64)).tolist()
        return all(
            lo - tolerance_m <= x <= hi + tolerance_m
            for x, lo, hi in zip(u, self.lower_m, self.upper_m, strict=True)
        )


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
        singularity_probe_rad: joint-space step of the finite differences that give the
            condition number's gradient, rad.
        stop_deceleration_rps2: deceleration of the fastest joint when the controller brings
            the arm to rest (watchdog), rad/s^2.
        envelope: the collision envelope (:mod:`robot.collision`), an optional last step of
            the servo; None: off.
        reduced_speed_mps: the reduced-speed mode's cap on the effector's linear speed, m/s
            (ISO 10218-1: 0.25), on top of the arm's Cartesian caps; None: off.
        tool_length_m: with ``reduced_speed_mps``, how far the tool's farthest point (a
            gripper's fingertips, the tool centre point) is from the effector frame's origin,
            m: the cap then holds there, ``|v| + |w| * tool_length_m`` (ISO 10218-1's reduced
            speed is the tool centre point's; a rotation moves it faster than the flange).
        workspace: the box the effector's origin may not leave (:class:`WorkspaceBox`), the
            servo's last step; None: none (the session always gives its layout's).
    """

    gain: float = 0.5
    damping: float = 0.01
    joint_margin_rad: float = math.radians(3.0)
    limit_gain: float = 5.0
    singularity_lower_threshold: float = 40.0
    singularity_hard_threshold: float = 120.0
    singularity_probe_rad: float = 1e-3
    stop_deceleration_rps2: float = 3.0
    envelope: EnvelopeConfig | None = None
    reduced_speed_mps: float | None = None
    tool_length_m: float = 0.0
    workspace: WorkspaceBox | None = None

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
        r = self.reduced_speed_mps
        if r is not None and not (math.isfinite(r) and r > 0.0):
            raise InvalidServoConfig(f"ServoConfig.reduced_speed_mps must be > 0, got {r}")
        tool = self.tool_length_m
        if not (math.isfinite(tool) and 0.0 <= tool <= 1.0):
            raise InvalidServoConfig(f"ServoConfig.tool_length_m must be in [0, 1] m, got {tool}")


class ServoCommand(NamedTuple):
    """One servo output.

    Attributes:
        dq: joint velocities to command, rad/s (a new array each call).
        twist: commanded effector twist after scaling, LOCAL effector frame, [v (m/s); w (rad/s)].
        position_error_m: distance from the effector to the desired position, m.
        angle_error_rad: geodesic angle between current and desired orientation, rad.
        scale: the speed factor in [0, 1]: the uniform factor of the joint limits and caps,
            times the singularity factor of the motion towards a singularity (1 when there is
            none; 0 at the hard threshold, where only motion across the gradient is left).
        condition_number: the condition number of the 6 x nv Jacobian (sigma_max / sigma_min)
            when ``condition_exact``; otherwise an upper bound on it that is at most
            ``ServoConfig.singularity_lower_threshold`` (where the servo does not use the
            value: the exact one is computed only above that, :meth:`ResolvedRateServo.
            _damped_least_squares`). :meth:`ResolvedRateServo.condition_number` gives the
            exact value at any configuration.
        condition_exact: whether ``condition_number`` is the exact value (True) or the bound.
    """

    dq: Vector
    twist: Vector
    position_error_m: float
    angle_error_rad: float
    scale: float
    condition_number: float
    condition_exact: bool = True


class ResolvedRateServo:
    """Resolved-rate control of one arm's effector.

    Holds its own Pinocchio data (one servo per thread) and preallocated buffers.

    The algebra on J (J J^T, its condition number, the damped least squares) runs in BLAS
    and LAPACK (:meth:`_damped_least_squares`); the joint limits in plain Python on the seven
    floats (:meth:`_joint_limits`), which costs less than a dozen numpy calls on 2 x 7 arrays.

    Args:
        robot: the arm.
        config: parameters; defaults to ``ServoConfig()``.
    """

    def __init__(
        self,
        robot: RobotModel,
        config: ServoConfig | None = None,
    ) -> None:
        self.robot = robot
        self.config = config if config is not None else ServoConfig()
        cfg = self.config
        self._model = robot.model
        self._data = robot.new_data()
        self._probe_data = robot.new_data()
        self._fid = robot.ee_frame_id
        self._nv = robot.model.nv
        self._inv_gain = 1.0 / float(cfg.gain)
        # lambda^2 / gain, the damping term of the system divided by the gain as J J^T is, and
        # that term times I (Fortran order, as dsyrk takes and returns it; dsyrk adds it to
        # J J^T / gain in the same call and leaves this array as it is).
        self._damping_shift = float(cfg.damping) ** 2 * self._inv_gain
        self._damping_diag = np.asfortranarray(np.eye(6) * self._damping_shift)
        # Joint speed and position limits as one-sided constraints per joint, checked in plain
        # Python on the 7 floats (a dozen numpy calls on 2 x 7 arrays cost more than the math):
        # moving in +q the speed is at most room = min(v_max, limit_gain * (upper - margin - q)),
        # in -q at most min(v_max, limit_gain * (q - lower - margin)); the distance is inf for
        # continuous joints, so only v_max binds there.
        hi = np.asarray(robot.q_upper, dtype=np.float64) - cfg.joint_margin_rad
        lo = np.asarray(robot.q_lower, dtype=np.float64) + cfg.joint_margin_rad
        gain = float(cfg.limit_gain)
        # Per joint, as floats: limit_gain * (upper - margin), limit_gain * (lower + margin) and
        # v_max (three flat tuples zipped with q and dq: cheaper than unpacking nested rows).
        self._upper_g: tuple[float, ...] = tuple((gain * hi).tolist())
        self._lower_g: tuple[float, ...] = tuple((gain * lo).tolist())
        self._v_max: tuple[float, ...] = tuple(np.asarray(robot.v_max, dtype=np.float64).tolist())
        self._limit_gain = gain
        # The joints with a position limit, (index, limit_gain * (upper - margin), limit_gain *
        # (lower + margin)): only they are clamped; 1 / v_max for the speed ratios.
        self._bounded: tuple[tuple[int, float, float], ...] = tuple(
            (i, u, low)
            for i, (u, low) in enumerate(zip(self._upper_g, self._lower_g, strict=True))
            if math.isfinite(u) or math.isfinite(low)
        )
        self._inv_v_max: tuple[float, ...] = tuple(1.0 / v for v in self._v_max)
        self._v_slowest = min(self._v_max)
        # The joint limits' fast path (see _joint_limits): the smallest room left at the last
        # refresh (rad/s; -inf: none yet; inf for ever with no bounded joint) and the
        # joint-space path then.
        self._room_min = -math.inf if self._bounded else math.inf
        self._room_origin = 0.0
        self._max_v = float(robot.max_linear_speed_mps)
        self._max_w = float(robot.max_angular_speed_rps)
        # The optional steps (see _envelope_step): reduced speed, collision envelope.
        # The tool point's cap (reduced speed with a tool): |v| + |w| r <= reduced; r 0: none.
        self._tip_r = 0.0
        if cfg.reduced_speed_mps is not None:
            self._max_v = min(self._max_v, float(cfg.reduced_speed_mps))
            self._tip_r = float(cfg.tool_length_m)
        self.envelope = None if cfg.envelope is None else CollisionEnvelope(robot, cfg.envelope)
        self._cap_floor = min(self._max_v, self._max_w)
        box = cfg.workspace
        # The box as plain floats: the rows of R_frame_base and its offset (u = R p + t, a
        # base-frame position in the box's frame), and its corners. The exact check is skipped
        # while the effector cannot be near a face: the lever times the joint-space path since
        # the last check (``_path``, below) bounds how far the effector can have moved, and the
        # check is due again when the path reaches ``_box_due`` (at the last check: the path
        # then plus the distance to the nearest face beyond v_max / limit_gain, where no face
        # can bind, over the lever).
        self._box: tuple[tuple[float, ...], ...] | None = None
        if box is not None:
            R = box.T_frame_base.rotation
            t = box.T_frame_base.translation
            self._box = (
                tuple(R.ravel().tolist()),
                tuple(t.tolist()),
                tuple(box.lower_m),
                tuple(box.upper_m),
            )
        lever = _effector_lever(robot)
        self._box_lever = lever
        self._box_reach = self._max_v / gain
        self._box_due = 0.0  # the path (rad, see below) at which the box's exact check is due
        # The joint-space path: the sum over the calls of |q - q_prev|_1, rad. With the lever
        # (m/rad) it bounds how far the effector has moved since a given call (the box's
        # skip); with the Jacobian's Lipschitz constant, how far J has changed (the condition
        # bound's skip, see _damped_least_squares). Both hold for any sequence of q (the
        # triangle inequality), so a jump between calls is accounted for as well.
        self._q_prev: list[float] | None = None
        self._path = 0.0
        # The condition bound's skip: ||J(q) - J(q0)||_2 <= lipschitz * |q - q0|_1 (see
        # _jacobian_lipschitz); with sigma bounds (s_max, s_min) of J at q0, Weyl's inequality
        # keeps cond(J(q)) <= (s_max + d) / (s_min - d), d = lipschitz * path since q0, and
        # that is <= the lower threshold while d <= budget = (c s_min - s_max) / (c + 1).
        self._cond_lipschitz = _jacobian_lipschitz(robot, lever)
        self._cond_origin = 0.0  # the path at q0
        self._cond_budget = -1.0  # < 0: no skip (nothing known yet)
        self._cond_sigma = (0.0, 0.0)  # (s_max, s_min) bounds at q0
        self._sqrt_gain = math.sqrt(float(cfg.gain))

    def compute(
        self, q: Vector, T_base_desired: pin.SE3, T_base_ee: pin.SE3 | None = None
    ) -> ServoCommand:
        """Joint velocities that move the effector towards ``T_base_desired``.

        Args:
            q: current joint positions, rad, length nv (trusted: validated by the caller).
            T_base_desired: desired effector pose in the base frame.
            T_base_ee: the effector pose at ``q`` in the base frame, if the caller has it: the
                backend's :class:`robot.backends.base.RobotState` reports it (the simulated arm
                from the same forward kinematics), so the controller passes it on rather than
                have the servo redo that pass. Computed from ``q`` when None.

        Returns:
            The command; ``dq`` respects every limit listed in the module docstring.
        """
        cfg = self.config
        model, data, fid = self._model, self._data, self._fid
        if T_base_ee is None:
            pin.forwardKinematics(model, data, q)
            T_base_ee = pin.updateFramePlacement(model, data, fid)
        # The LOCAL Jacobian of the effector frame in one pass over its chain (it leaves the
        # data's placements as they were: the pose above does not come from it).
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        T_ee_desired = T_base_ee.actInv(T_base_desired)
        err_motion = pin.log6(T_ee_desired)  # keep it alive: .vector is a view into it
        err = err_motion.vector
        # |t| of T_ee_desired is the base-frame distance (a rotation keeps norms).
        position_error = math.hypot(*T_ee_desired.translation.tolist())
        e = err.tolist()
        angle_error = math.hypot(e[3], e[4], e[5])
        qs = q.tolist()  # the path's, the joint limits' and the box's floats
        previous, self._q_prev = self._q_prev, qs
        if previous is not None:
            self._path += sum(map(abs, map(operator.sub, qs, previous)))
        ok, condition_number, exact, dq = self._damped_least_squares(J, err)
        # Not ok: not for lambda > 0 and a finite J. A non-finite error: a finite but absurd
        # target (|t| ~ 1e308) overflows in the pose error. Keep the arm still in both cases.
        if not ok or not math.isfinite(position_error + sum(e)):
            return ServoCommand(
                np.zeros(self._nv), np.zeros(6), position_error, angle_error, 0.0,
                condition_number, exact,
            )  # fmt: skip

        singular = 1.0
        if condition_number > cfg.singularity_lower_threshold:
            singular, dq = self._away_from_singularity(q, dq, condition_number)
        # The joint limits' common case, inline (see _joint_limits): no joint faster than the
        # slowest v_max nor than the smallest room any bounded joint can have left.
        d = dq.tolist()
        fastest = max(map(abs, d))
        if fastest <= self._v_slowest and fastest <= self._room_min - self._limit_gain * (
            self._path - self._room_origin
        ):
            scale = 1.0
        else:
            limited, scale = self._joint_limits(qs, dq, d, fastest)
            if limited is not dq:  # a joint was clamped at its margin
                limited, scale = self._clamped_descent(
                    q, qs, J, e, dq, limited, scale, condition_number
                )
            dq = limited
        # What the joints produce (the commanded twist unless clamped), within the caps.
        twist = J.dot(dq)
        # |v| and |w| are at most |twist|: below both caps, neither can bind (one BLAS call).
        if blas.dnrm2(twist) * scale > self._cap_floor:
            scale = self._cap_factor(twist, scale)
        if scale < 1.0:
            dq *= scale
            twist *= scale
        if self.envelope is not None:  # optional step: the collision envelope
            dq, twist, scale = self._envelope_step(q, J, dq, twist, scale)
        if self._box is not None:  # last: the workspace box
            dq, twist, scale = self._box_step(q, J, T_base_ee, dq, twist, scale)
        return ServoCommand(
            dq, twist, position_error, angle_error, scale * singular, condition_number, exact
        )

    def _damped_least_squares(self, J: Vector, err: Vector) -> tuple[bool, float, bool, Vector]:
        """The 6x6 algebra in BLAS and LAPACK: (solved, cond(J) or its bound, exact?, dq).

        dq = J^T y with (J J^T + lambda^2 I) y = gain * err, solved as the same system divided
        by the gain, A y = err with A = J J^T / gain + lambda^2 / gain I: BLAS's dsyrk forms A
        in one call (J J^T / gain plus the damping term given as its C, beta = 1; the upper
        triangle, which is all dposv and dsyev read), so neither the twist nor the matrix needs
        a scaling or an addition of its own; LAPACK's dposv factors A = U^T U (Cholesky) and
        solves.

        The condition number: the servo needs it only above ``singularity_lower_threshold``
        (below, nothing depends on it). So it first takes an upper bound, and computes the exact
        value (:meth:`_condition_number`, the eigenvalues of A) only when that bound is above
        the threshold; the joint motion is the same either way. The bound comes from the
        Cholesky factor the solve has just made (:meth:`_sigma_bounds`: one triangular inverse
        and two sums of squares, half the cost of the eigenvalues), within about 2.5x of the
        exact value (at random configurations within 0.6 rad of the Gen3's home it is below the
        threshold at about 4 in 5), or, while J cannot have changed enough since the last such
        bound to cross the threshold, from that bound and the joint-space path since (Weyl's
        inequality, see ``__init__``; no LAPACK call: most ticks, the arm moving at a fraction
        of its speed).

        ``err`` is overwritten (with y).
        """
        # Positional arguments throughout: f2py's keyword parsing alone costs a third of a call.
        # J.T is a Fortran view of J (C order, as Pinocchio returns it): with trans=1 dsyrk reads
        # it as it is (given J, f2py would first copy it to Fortran order).
        A = blas.dsyrk(self._inv_gain, J.T, 1.0, self._damping_diag, 1)  # Fortran, upper
        # (lower=0, overwrite_a=1, overwrite_b=1): A is ours, dsyrk returned a new array; U is
        # A's array, its upper triangle now the Cholesky factor (the strict lower triangle
        # keeps the damping term's zeros: dsyrk and dposv write the upper one only).
        U, y, info = lapack.dposv(A, err, 0, 1, 1)
        if info != 0:  # not positive definite: not for lambda > 0 and a finite J
            self._cond_budget = -1.0
            return False, self._jacobian_condition_number(J), True, y.dot(J)
        drift = self._cond_lipschitz * (self._path - self._cond_origin)
        if drift <= self._cond_budget:  # False for a NaN path: then the bound is computed
            s_max, s_min = self._cond_sigma
            return True, (s_max + drift) / (s_min - drift), False, y.dot(J)
        threshold = self.config.singularity_lower_threshold
        s_max, s_min = self._sigma_bounds(U, self._damping_shift)
        # The skip's budget from here: negative (no skip) when the bound is over the threshold.
        self._cond_origin = self._path
        self._cond_sigma = (s_max, s_min)
        if s_min > 0.0:
            bound = s_max / s_min
            self._cond_budget = (threshold * s_min - s_max) / (threshold + 1.0)
        else:
            bound, self._cond_budget = math.inf, -1.0
        if bound <= threshold:
            return True, bound, False, y.dot(J)  # y J = J^T y
        A = blas.dsyrk(self._inv_gain, J, 1.0, self._damping_diag)  # dposv overwrote it
        return True, self._condition_number(A, self._damping_shift), True, y.dot(J)

    def _sigma_bounds(self, U: npt.NDArray[np.float64], shift: float) -> tuple[float, float]:
        """Bounds (s_max >= sigma_max(J), s_min <= sigma_min(J)) from the Cholesky factor U of
        A = J J^T / gain + shift I; s_max / s_min bounds cond(J) (s_min is 0 when unknown).

        With A's eigenvalues a_1 <= ... <= a_6 (sigma_i^2 / gain + shift):
        a_6 <= trace(A) = ||U||_F^2 and a_1 >= 1 / trace(A^-1) = 1 / ||U^-1||_F^2, so
        sigma_max^2 <= gain (||U||_F^2 - 6 shift) and sigma_min^2 >= gain (1 / ||U^-1||_F^2 -
        shift). U's strict lower triangle must be zero (it is: see
        :meth:`_damped_least_squares`).
        """
        u = U.ravel("K")  # a view (Fortran order), no copy
        s_max = self._sqrt_gain * math.sqrt(max(0.0, blas.ddot(u, u) - 6.0 * shift))
        U_inv, info = lapack.dtrtri(U)  # upper, non-unit; a new array, lower triangle zero
        if info != 0:
            return s_max, 0.0
        v = U_inv.ravel("K")
        low = 1.0 / blas.ddot(v, v) - shift
        if not low > 0.0:
            return s_max, 0.0
        return s_max, self._sqrt_gain * math.sqrt(low)

    def _joint_limits(
        self, qs: list[float], dq: Vector, d: list[float], fastest: float
    ) -> tuple[Vector, float]:
        """The position limits, per joint, then the speed limits, uniformly.

        Each joint's speed towards its limit is cut to the room it has left (``limit_gain``
        times the distance to the margin): per joint, not uniform, because a uniform factor
        would stop the whole arm as soon as one joint reaches its margin while the target still
        pulls it on, and the arm could then never move towards that target again; clamped, the
        other joints go on reducing the error.

        The common case is :meth:`compute`'s, before it calls this: when no joint is faster
        than the slowest joint's v_max and none faster than the smallest room any bounded joint
        can have left (the room at its last refresh, less limit_gain times the joint-space path
        since, which bounds how far any joint has moved), no limit binds and ``(dq, 1.0)`` is
        what the exact pass would return. Here, when no joint is faster than the slowest
        v_max, the smallest room is refreshed first, which may still spare the exact pass.

        Args:
            qs: the joint positions as floats (``q.tolist()``), rad.
            dq: joint velocities, rad/s.
            d: the same as floats (``dq.tolist()``).
            fastest: the largest |dq_i|, rad/s.

        Returns:
            (dq, or a new array if a joint was clamped; the largest uniform scale in [0, 1]
            that keeps every |dq_i| <= v_max_i).
        """
        gain = self._limit_gain
        if fastest <= self._v_slowest and self._bounded:  # False for a NaN speed
            # Refresh the smallest room (limit_gain times the distance to a margin).
            self._room_origin = self._path
            self._room_min = min(
                min(hi_g - gain * qs[i], gain * qs[i] - lo_g) for i, hi_g, lo_g in self._bounded
            )
            if fastest <= self._room_min:
                return dq, 1.0
        clamped = False
        if self._bounded:
            for i, hi_g, lo_g in self._bounded:  # the bounded joints only
                di = d[i]
                if di > 0.0:
                    room = hi_g - gain * qs[i]
                    if di > room:
                        d[i] = room if room > 0.0 else 0.0
                        clamped = True
                elif di < 0.0:
                    room = gain * qs[i] - lo_g
                    if -di > room:
                        d[i] = -room if room > 0.0 else 0.0
                        clamped = True
        # The largest |dq_i| / v_max_i, in C (map and max): cheaper than the loop above.
        worst = max(map(abs, map(operator.mul, d, self._inv_v_max)))
        if clamped:
            dq = np.array(d)
        return dq, (1.0 / worst if worst > 1.0 else 1.0)

    def _clamped_descent(
        self,
        q: Vector,
        qs: list[float],
        J: Vector,
        e: list[float],
        dq: Vector,
        clamped: Vector,
        scale: float,
        condition_number: float,
    ) -> tuple[Vector, float]:
        """A joint clamped at its margin must not turn the arm away from the desired pose.

        Clamping one joint's speed changes what the others' speeds produce: the twist J dq of
        the clamped motion can point away from the pose error, and the arm then runs away
        from a desired pose held still (from the Gen3's joint_6 at its margin and the elbow
        near the singularity threshold: 9.8 cm to 45.6 cm from it in 3 s). While the clamped
        motion still reduces the error (J dq . err >= 0), it is kept as it is; otherwise the
        free joints solve again, by the same damped least squares, for the commanded twist
        less what the clamped joints still do (the singularity rule and the limits applied to
        that motion as to the first). If even that moves away from the desired pose, the arm
        holds still: nothing it can do within its limits brings it closer.

        Returns:
            (the joint velocities, their uniform speed scale) as from :meth:`_joint_limits`.
        """
        err = np.array(e)
        if float(J.dot(clamped).dot(err)) >= 0.0:
            return clamped, scale
        held = [i for i in range(self._nv) if clamped[i] != dq[i]]
        # The same damped least squares as the tick's, in numpy rather than through
        # _damped_least_squares, which also keeps the condition number's bound of the tick's
        # own J (the free joints' J would corrupt it); this path is rare and 6 x 6.
        J_free = J.copy()
        J_free[:, held] = 0.0
        cfg = self.config
        wanted = cfg.gain * err - J[:, held].dot(clamped[held])
        A = J_free.dot(J_free.T) + cfg.damping**2 * np.eye(6)
        again = J_free.T.dot(np.linalg.solve(A, wanted))
        again[held] = clamped[held]
        if condition_number > cfg.singularity_lower_threshold:
            _, again = self._away_from_singularity(q, again, condition_number)
        d = again.tolist()
        limited, scale = self._joint_limits(qs, again, d, max(map(abs, d)))
        if not float(J.dot(limited).dot(err)) >= 0.0:  # also for a NaN
            return np.zeros(self._nv), 0.0
        return limited, scale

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
        for qi, di, hi_g, lo_g, v_max in zip(
            q.tolist(), dq.tolist(), self._upper_g, self._lower_g, self._v_max, strict=True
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

    def _away_from_singularity(
        self, q: Vector, dq: Vector, condition_number: float
    ) -> tuple[float, Vector]:
        """Above the lower threshold: slow the part of ``dq`` that raises the condition number.

        The gradient g of the condition number in joint space comes from forward differences
        (one Jacobian per joint, only in this band). The component of dq along g, if it points
        up the gradient, is multiplied by s = (hard - c) / (hard - lower), clipped to [-1, 1]
        (negative past the hard threshold: back down); the component across g is kept.

        Returns:
            (s clipped to [0, 1], the new joint velocities); (1, dq) when the motion does not
            raise the condition number.
        """
        cfg = self.config
        h = cfg.singularity_probe_rad
        grad = np.empty(self._nv)
        q_probe = q.copy()
        for i in range(self._nv):
            q_probe[i] = q[i] + h
            J = pin.computeFrameJacobian(
                self._model, self._probe_data, q_probe, self._fid, pin.LOCAL
            )
            grad[i] = (self._jacobian_condition_number(J) - condition_number) / h
            q_probe[i] = q[i]
        lo, hi = cfg.singularity_lower_threshold, cfg.singularity_hard_threshold
        s = max(-1.0, min(1.0, (hi - condition_number) / (hi - lo)))
        if not math.isfinite(float(grad.sum())):
            # A probe landed on an exact singularity: no gradient, slow everything (MoveIt).
            return max(0.0, s), dq * max(0.0, s)
        rate = float(grad.dot(dq))  # d(cond)/dt along dq
        gg = float(grad.dot(grad))
        if not (rate > 0.0 and gg > 0.0):
            return 1.0, dq  # moving away from the singularity (or along it): never slowed
        dq_up = (rate / gg) * grad  # the component along the gradient
        return max(0.0, s), dq + (s - 1.0) * dq_up

    def condition_number(self, q: Vector) -> float:
        """The exact condition number of the effector's 6 x nv LOCAL Jacobian at ``q``.

        By the same code as the tick's exact value (:meth:`_condition_number`); ``compute``
        reports it only above the lower threshold (``ServoCommand.condition_exact``).
        """
        J = pin.computeFrameJacobian(self._model, self._probe_data, q, self._fid, pin.LOCAL)
        return self._jacobian_condition_number(J)

    def _jacobian_condition_number(self, J: Vector) -> float:
        """cond(J), by the same code as the tick's exact value (:meth:`_damped_least_squares`)."""
        A = blas.dsyrk(self._inv_gain, J, 1.0, self._damping_diag)
        return self._condition_number(A, self._damping_shift)

    @staticmethod
    def _condition_number(A: npt.NDArray[np.float64], shift: float) -> float:
        """sigma_max / sigma_min of J from the eigenvalues of A = c J J^T + shift I, c > 0.

        (inf if J is rank deficient.) The eigenvalues of c J J^T are those of A minus
        ``shift``: LAPACK's error on each is about eps ||A||, the same whether the shift (tiny
        beside ||A||: lambda^2 / gain = 2e-4 by default) is in A or not, so the result is as
        exact as from J J^T itself.

        Exact (to rounding) every tick, as reported in ServoCommand. Measured alternatives that
        did not pay: Eigen's SelfAdjointEigenSolver through eigenpy (same cost within noise, also
        with one solver kept across ticks), LAPACK's dsyevd and dsyevx (no faster than dsyev at
        6 x 6), one eigendecomposition with vectors doing the solve as well (its vectors and the
        four numpy calls of the solve cost more than dposv). The tick calls it only when the
        bound of :meth:`_sigma_bounds` is above the lower threshold.
        """
        # compute_v=0, positional (f2py parses keywords slowly); reads the upper triangle only.
        w, _, info = lapack.dsyev(A, 0)
        if info != 0:
            return math.inf
        ev = w.tolist()  # ascending
        lo, hi = ev[0] - shift, ev[-1] - shift
        if not lo > 0.0:
            return math.inf
        return math.sqrt(hi / lo)

    def _cap_factor(self, twist: Vector, factor: float) -> float:
        """``factor`` lowered until ``factor * twist`` is within the Cartesian caps."""
        v = twist.tolist()
        lin = math.hypot(v[0], v[1], v[2])
        ang = math.hypot(v[3], v[4], v[5])
        if lin * factor > self._max_v:
            factor = self._max_v / lin
        if ang * factor > self._max_w:
            factor = self._max_w / ang
        if self._tip_r:
            tip = lin + ang * self._tip_r  # the tool point's speed, bounded
            if tip * factor > self._max_v:
                factor = self._max_v / tip
        return factor

    def _limits_factor(self, q: Vector, J: Vector, dq: Vector) -> tuple[float, Vector]:
        """(the largest uniform scale in [0, 1] that keeps ``dq`` within the joint limits and
        the Cartesian caps, the twist ``J dq`` before that scale): after a step's correction."""
        twist = J.dot(dq)
        return self._cap_factor(twist, self.limit_scale(q, dq)), twist

    @staticmethod
    def _speed_scale(before: Vector, after: Vector, scale: float) -> float:
        """The command's speed factor after a step changed ``before`` into ``after``: ``scale``
        times how much slower (never faster) the joints now move."""
        norm = math.sqrt(float(before.dot(before)))
        ratio = math.sqrt(float(after.dot(after))) / norm if norm > 0.0 else 1.0
        return scale * min(1.0, ratio)

    # --- the optional collision envelope (robot/collision.py) -----------------------------

    def _envelope_step(
        self, q: Vector, J: Vector, dq: Vector, twist: Vector, scale: float
    ) -> tuple[Vector, Vector, float]:
        """The envelope's correction of ``dq``, then the limits again, uniformly.

        The correction removes (part of) the motion that closes a pair near contact; what is
        left can be faster on some joint than ``dq`` was, so the speed and position limits and
        the Cartesian caps scale it once more, by one positive factor, which keeps the
        envelope's guarantee (a closing rate stays within its bound when scaled down).

        Returns:
            (dq, twist, scale), unchanged when no pair is near.
        """
        assert self.envelope is not None
        out, changed = self.envelope.limit(q, dq)
        if not changed:
            return dq, twist, scale
        factor, twist = self._limits_factor(q, J, out)
        if factor < 1.0:
            out *= factor
            twist *= factor
        return out, twist, self._speed_scale(dq, out, scale)

    # --- the workspace box (WorkspaceBox) -------------------------------------------------

    def _box_step(
        self,
        q: Vector,
        J: Vector,
        T_base_ee: pin.SE3,
        dq: Vector,
        twist: Vector,
        scale: float,
    ) -> tuple[Vector, Vector, float]:
        """Keep the effector's origin in the workspace box (see the module docstring).

        While the effector cannot have come within v_max / limit_gain of a face since the last
        exact check (the path bound, see ``__init__``): unchanged, at the cost of one list and a
        sum. Near a face, the effector's velocity in the box's frame is compared with what each
        face allows (out through it at most limit_gain times the distance left; nothing out once
        past it). A velocity over that has its excess removed by damped least squares (the arm
        slides along the face instead of stopping), and whatever the arm's Jacobian could not
        remove is scaled away uniformly, as are the joint limits and caps the correction may
        exceed; a uniform scale keeps the collision envelope's guarantee too.

        Returns:
            (dq, twist, scale), unchanged when no face binds.
        """
        assert self._box is not None
        if self._path < self._box_due:  # False for a NaN path: then the box is checked
            return dq, twist, scale
        R, t, lo, hi = self._box
        x, y, z = T_base_ee.translation.tolist()
        u = (
            R[0] * x + R[1] * y + R[2] * z + t[0],
            R[3] * x + R[4] * y + R[5] * z + t[1],
            R[6] * x + R[7] * y + R[8] * z + t[2],
        )
        nearest = min(min(ui - a, b - ui) for ui, a, b in zip(u, lo, hi, strict=True))
        reach = self._box_reach
        self._box_due = self._path + (nearest - reach if nearest > reach else 0.0) / self._box_lever
        if nearest > reach:
            return dq, twist, scale
        M = np.array(R).reshape(3, 3) @ T_base_ee.rotation  # LOCAL linear velocity -> box frame
        gain = self._limit_gain
        # Per axis, the speed each face allows outwards (>= 0): through the upper, the lower.
        up = [gain * max(0.0, b - ui) for ui, b in zip(u, hi, strict=True)]
        down = [gain * max(0.0, ui - a) for ui, a in zip(u, lo, strict=True)]
        v = M @ twist[:3]
        allowed = np.array(
            [min(max(vi, -d), w) for vi, w, d in zip(v.tolist(), up, down, strict=True)]
        )
        excess = v - allowed
        if not excess.any():
            return dq, twist, scale
        # Remove the excess: J dq_fix = [-M^T excess; 0] by the same damped least squares.
        fix = np.zeros(6)
        fix[:3] = -(M.T @ excess)
        A = J @ J.T + self._damping_shift * self.config.gain * np.eye(6)
        out = dq + J.T @ np.linalg.solve(A, fix)
        factor, new_twist = self._limits_factor(q, J, out)
        # What the correction left out through a face: scaled until within every face's rule
        # (the allowed speed is >= 0 outwards, so a factor in [0, 1] always exists).
        v_out = (M @ new_twist[:3]).tolist()
        for vi, w, d in zip(v_out, up, down, strict=True):
            if vi * factor > w:
                factor = w / vi
            elif -vi * factor > d:
                factor = d / -vi
        if factor < 1.0:
            out *= factor
            new_twist *= factor
        return out, new_twist, self._speed_scale(dq, out, scale)


def _effector_lever(robot: RobotModel) -> float:
    """A bound on how far the effector's origin moves per radian of any joint, m/rad: the
    chain's length from the first joint to the effector frame."""
    model = robot.model
    chain = sum(
        float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, model.njoints)
    )
    return chain + float(np.linalg.norm(model.frames[robot.ee_frame_id].placement.translation))


_REVOLUTE = frozenset(
    {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
)


def _jacobian_lipschitz(robot: RobotModel, lever: float) -> float:
    """L with ||J(q) - J(q0)||_2 <= L |q - q0|_1 for the effector's LOCAL Jacobian, any q, q0.

    Column k of the LOCAL Jacobian is joint k's unit twist [v_k; w_k] in the effector frame:
    |w_k| = 1 and |v_k| (the effector's distance from axis k) <= ``lever``. It depends only on
    the joints after k, and its derivative in q_j (j > k) is the Lie bracket of columns j and k,
    [w_j x v_k - w_k x v_j; w_j x w_k], of norm at most sqrt(1 + (2 lever)^2). So at most
    nv - 1 columns change with any one joint, ||dJ/dq_j||_2 <= ||dJ/dq_j||_F <= sqrt(nv - 1)
    sqrt(1 + 4 lever^2), and the bound follows along the segment from q0 to q. (For the Gen3
    about 5.6 against about 1.9 measured: a safe, loose constant.) Infinite (no skip) when a
    joint is not a one-axis revolute joint, where this argument does not hold.
    """
    model = robot.model
    if model.nq != model.nv or any(
        model.joints[j].shortname() not in _REVOLUTE for j in range(1, model.njoints)
    ):
        return math.inf
    return math.sqrt(max(1, model.nv - 1)) * math.sqrt(1.0 + 4.0 * lever * lever)
