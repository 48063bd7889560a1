"""Trial targets: hand targets, each mode's effector targets, and their reachability.

The paper's protocol: each trial has 30 targets alternating an outer target and the central
point (15 back-and-forth moves). An outer *hand* target is the hand's start pose moved by 15 cm
in one of 15 Fibonacci-lattice directions and rotated by 0 to 45 deg about a uniformly random
axis. The hand targets are shared by both modes; each mode's *effector* targets are the hand
targets passed through that mode's mapping anchored at the common nominal start, so both modes
ask for the same hand motions. The same targets come in the same order in every trial.

Conventions (chosen here, relied on by the analysis):

- The translation directions and the rotation axes are expressed in the world frame W, and the
  rotation is about the hand's origin (the palm): ``R_target = exp3(angle * axis) @ R_start``,
  ``p_target = p_start + distance_m * direction``. Because the axis is uniform on the sphere,
  drawing it in the hand's frame instead would give the same distribution.
- Random draws come from ``numpy.random.default_rng(seed)``, per outer target in order: the axis
  (three standard normals, normalised), then the angle (uniform in [0, max_rotation_deg]).
- Indices: outer target k is at index 2k, the centre after it at 2k + 1.

Reachability (:func:`reachable_targets`, what a session uses): the draws above are kept for every
outer target that a robot reaches with margins in *both* modes (:class:`ReachabilityCriteria`)
and whose effector targets lie inside the layout's workspace box, above its table.
Only a target that fails is changed, and only its rotation, its direction is kept: first up to
``max_redraws`` new (axis, angle) pairs, drawn in the same way from that target's own stream
``numpy.random.default_rng([seed, REDRAW_STREAM, k])``, then, if every one fails, the first
draw's angle shrunk toward 0 in ``shrink_steps`` equal steps (the last step is a pure translation).
Seeds whose targets all pass therefore give exactly :func:`generate_hand_targets`'s targets, and
fixing one target never moves another. The count of redraws and shrink steps of every target is
recorded in the :class:`ReachabilityReport`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from collections.abc import Mapping as MappingABC
from dataclasses import dataclass, replace
from typing import Literal, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import WandError
from app.experiment.frames import pose_error
from app.experiment.layout import Layout
from app.experiment.mapping import PAPER_MODES, Mode, make_mapping, parse_mode

FloatArray = npt.NDArray[np.float64]
TargetKind = Literal["outer", "centre"]

GOLDEN_RATIO = (1.0 + math.sqrt(5.0)) / 2.0

#: Tag of the per-target redraw streams (``default_rng([seed, REDRAW_STREAM, k])``): any constant
#: works; it keeps these streams apart from ``default_rng(seed)`` and from other users of the seed.
REDRAW_STREAM = 0x7EDA
#: Default bound on the rotation redraws of one unreachable outer target.
DEFAULT_MAX_REDRAWS = 12
#: Default number of steps in which the angle is then shrunk to 0.
DEFAULT_SHRINK_STEPS = 4


class UnreachableLayout(WandError, RuntimeError):
    """The layout's effector start pose cannot be reached by the robot at all."""


class _RobotLike(Protocol):
    """What the reachability check needs of a ``robot.model.RobotModel``."""

    @property
    def name(self) -> str: ...
    @property
    def model(self) -> pin.Model: ...
    @property
    def ee_frame_id(self) -> int: ...
    @property
    def q_lower(self) -> FloatArray: ...
    @property
    def q_upper(self) -> FloatArray: ...
    @property
    def q_home(self) -> FloatArray: ...


@dataclass(frozen=True)
class Target:
    """One target of a trial, in the world frame W.

    Attributes:
        index: position in the trial, 0..29.
        kind: ``"outer"`` or ``"centre"``.
        T_world_hand: the hand pose that reaches it (identical in both modes).
        T_world_effector: the effector pose the robot must reach (depends on the mode).
    """

    index: int
    kind: TargetKind
    T_world_hand: pin.SE3
    T_world_effector: pin.SE3


def fibonacci_sphere(n: int) -> FloatArray:
    """``n`` unit vectors spread evenly on the sphere (Fibonacci lattice, Gonzalez 2010).

    Point k (0-based) has ``z = (2k + 1 - n) / n`` and longitude ``2 pi i / phi`` with
    ``i = k - (n - 1) / 2``; for odd ``n = 2N + 1`` this is exactly Gonzalez's lattice
    ``lat_i = asin(2i / n), lon_i = 2 pi i / phi, i = -N..N``.

    Returns:
        (n, 3) array of unit vectors.
    """
    if n < 1:
        raise ValueError(f"fibonacci_sphere needs n >= 1, got {n}")
    k = np.arange(n, dtype=np.float64)
    i = k - (n - 1) / 2.0
    z = 2.0 * i / n
    longitude = 2.0 * math.pi * i / GOLDEN_RATIO
    r = np.sqrt(1.0 - z**2)
    return np.column_stack([r * np.cos(longitude), r * np.sin(longitude), z])


def generate_hand_targets(
    T_world_hand_start: pin.SE3,
    seed: int,
    n_outer: int = 15,
    distance_m: float = 0.15,
    max_rotation_deg: float = 45.0,
) -> list[pin.SE3]:
    """The outer hand targets (world frame), seeded and reproducible.

    Target k is the start pose translated by ``distance_m`` along Fibonacci direction k (world
    frame) and rotated about the palm by an angle uniform in [0, ``max_rotation_deg``] about a
    uniformly random world axis. See the module docstring for the exact draw order.
    """
    _check_target_parameters(n_outer, distance_m, max_rotation_deg)
    rng = np.random.default_rng(seed)
    targets = []
    for direction in fibonacci_sphere(n_outer):
        axis, angle = _draw_rotation(rng, max_rotation_deg)
        targets.append(_hand_target(T_world_hand_start, direction, distance_m, axis, angle))
    return targets


def _check_target_parameters(n_outer: int, distance_m: float, max_rotation_deg: float) -> None:
    if n_outer < 1:
        raise ValueError(f"n_outer must be >= 1, got {n_outer}")
    if not (math.isfinite(distance_m) and distance_m >= 0):
        raise ValueError(f"distance_m must be a finite number >= 0, got {distance_m}")
    if not (0.0 <= max_rotation_deg <= 180.0):
        raise ValueError(f"max_rotation_deg must be in [0, 180], got {max_rotation_deg}")


def _draw_rotation(rng: np.random.Generator, max_rotation_deg: float) -> tuple[FloatArray, float]:
    """One (unit axis, angle in rad) draw: three normals, normalised, then a uniform angle."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(float(rng.uniform(0.0, max_rotation_deg)))
    return axis, angle


def _hand_target(
    T_world_hand_start: pin.SE3,
    direction: FloatArray,
    distance_m: float,
    axis: FloatArray,
    angle_rad: float,
) -> pin.SE3:
    """The start pose moved along the world ``direction`` and rotated about the palm."""
    rotation = pin.exp3(angle_rad * axis) @ T_world_hand_start.rotation
    translation = T_world_hand_start.translation + distance_m * direction
    return pin.SE3(rotation, translation)


def effector_targets(
    mode: Mode | str,
    hand_targets: Sequence[pin.SE3],
    T_world_hand_start: pin.SE3,
    T_world_effector_start: pin.SE3,
) -> list[pin.SE3]:
    """The hand targets passed through ``mode``'s mapping anchored at the nominal start (a
    hybrid mode's are Direct's: :attr:`app.experiment.mapping.Mode.targets_of`)."""
    mapping = make_mapping(parse_mode(mode).targets_of)
    mapping.anchor(T_world_hand_start, T_world_effector_start)
    return [mapping.follow(T) for T in hand_targets]


def trial_targets(
    mode: Mode | str,
    layout: Layout,
    seed: int,
    n_outer: int = 15,
    distance_m: float = 0.15,
    max_rotation_deg: float = 45.0,
) -> tuple[Target, ...]:
    """The ``2 * n_outer`` targets of every trial in ``mode``: outer_0, centre, outer_1, ...

    The centre target is the nominal start (hand and effector start poses of ``layout``). These
    are the raw draws, whether or not a robot reaches them; a session uses
    :func:`reachable_targets`, which replaces the unreachable ones.
    """
    hands = generate_hand_targets(
        layout.T_world_hand_start, seed, n_outer, distance_m, max_rotation_deg
    )
    return _assemble_trial(mode, layout, hands)


def targets_from_hands(
    mode: Mode | str, layout: Layout, hands: Sequence[pin.SE3]
) -> tuple[Target, ...]:
    """A trial's targets in ``mode`` from its outer hand targets (world frame), each followed
    by the centre: the assembly of :func:`trial_targets`, for target sets of other shapes."""
    return _assemble_trial(mode, layout, hands)


def _assemble_trial(
    mode: Mode | str, layout: Layout, hands: Sequence[pin.SE3]
) -> tuple[Target, ...]:
    """Outer hand targets -> the trial's targets in ``mode``, each followed by the centre."""
    effectors = effector_targets(
        mode, hands, layout.T_world_hand_start, layout.T_world_effector_start
    )
    targets: list[Target] = []
    for k, (T_hand, T_eff) in enumerate(zip(hands, effectors, strict=True)):
        targets.append(Target(2 * k, "outer", T_hand, T_eff))
        targets.append(
            Target(
                2 * k + 1,
                "centre",
                layout.T_world_hand_start,
                layout.T_world_effector_start,
            )
        )
    return tuple(targets)


def targets_by_mode(
    layout: Layout,
    seed: int,
    n_outer: int = 15,
    distance_m: float = 0.15,
    max_rotation_deg: float = 45.0,
) -> dict[Mode, tuple[Target, ...]]:
    """:func:`trial_targets` for the paper's two modes (the same hand targets)."""
    return {
        mode: trial_targets(mode, layout, seed, n_outer, distance_m, max_rotation_deg)
        for mode in PAPER_MODES
    }


# --------------------------------------------------------------------------- reachability


@dataclass(frozen=True)
class ReachabilityCriteria:
    """What "reachable with margins" means.

    Attributes:
        position_tol_m: IK convergence tolerance on position.
        angle_tol_deg: IK convergence tolerance on the geodesic angle.
        min_limit_margin_deg: required distance of every bounded joint from its limits.
        max_condition_number: largest accepted condition number of the 6 x nv effector Jacobian
            (at the effector, metres and radians). It is 11.5 at the Gen3's home configuration;
            40 is where ``robot.servo.ServoConfig`` starts slowing the arm down near a
            singularity (``singularity_lower_threshold``), so below it the servo runs at full
            speed.
    """

    position_tol_m: float = 1e-3
    angle_tol_deg: float = 0.5
    min_limit_margin_deg: float = 10.0
    max_condition_number: float = 40.0


class IKResult(NamedTuple):
    """The outcome of :func:`solve_ik` (errors measured in the robot base frame)."""

    q: FloatArray
    converged: bool
    position_error_m: float
    angle_error_rad: float
    iterations: int


@dataclass(frozen=True)
class TargetReach:
    """The reachability of one effector target.

    Attributes:
        mode: the mode whose effector target this is.
        index: the target's index in the trial.
        kind: ``"outer"`` or ``"centre"``.
        converged: IK reached the target within the criteria's tolerances.
        position_error_m, angle_error_rad: the IK's final error.
        limit_margin_rad: smallest distance of a bounded joint from one of its limits (inf when
            no joint is bounded).
        limit_joint: the name of that joint (``""`` when none is bounded).
        condition_number: condition number of the effector Jacobian at the IK solution.
        q: the IK solution.
        problems: why the target fails the criteria; empty when it passes.
    """

    mode: Mode
    index: int
    kind: TargetKind
    converged: bool
    position_error_m: float
    angle_error_rad: float
    limit_margin_rad: float
    limit_joint: str
    condition_number: float
    q: FloatArray
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """The target passes every criterion."""
        return not self.problems


@dataclass(frozen=True)
class TargetAdjustment:
    """How one outer target's rotation was chosen by :func:`reachable_targets`.

    Attributes:
        outer: the outer target's number k, 0..n_outer-1 (its trial index is ``2 * k``).
        redraws: how many rotations were drawn after the first one (0: the first draw passed).
        shrink_steps: how many times the first draw's angle was then shrunk (0: not shrunk).
        drawn_angle_deg: the first draw's rotation angle (``generate_hand_targets``'s).
        angle_deg: the rotation angle of the target kept.
        ok: the kept target passes the criteria in both modes.
    """

    outer: int
    redraws: int
    shrink_steps: int
    drawn_angle_deg: float
    angle_deg: float
    ok: bool

    @property
    def index(self) -> int:
        """The target's index in the trial."""
        return 2 * self.outer

    @property
    def changed(self) -> bool:
        """The target differs from the first draw."""
        return self.redraws > 0 or self.shrink_steps > 0

    def describe(self) -> str:
        """``"target 16: 3 redraws"`` or ``"target 8: 12 redraws, shrunk 2x 40.1 -> 20.1 deg"``."""
        text = f"target {self.index}: {self.redraws} redraw{'s' if self.redraws != 1 else ''}"
        if self.shrink_steps:
            text += (
                f", angle shrunk {self.shrink_steps}x from {self.drawn_angle_deg:.1f} "
                f"to {self.angle_deg:.1f} deg"
            )
        else:
            text += f" ({self.drawn_angle_deg:.1f} -> {self.angle_deg:.1f} deg)"
        return text + ("" if self.ok else ", still failing")


@dataclass(frozen=True)
class ReachabilityReport:
    """Per-target reachability of every effector target of every mode.

    Attributes:
        robot_name: the arm checked.
        criteria: what passing means.
        q_centre: the IK solution of the centre pose (from ``q_home``).
        results: one entry per (mode, target), modes in order.
        adjustments: per outer target, how :func:`reachable_targets` chose its rotation (empty
            when the targets were checked as given, by :func:`check_reachability`).
    """

    robot_name: str
    criteria: ReachabilityCriteria
    q_centre: FloatArray
    results: tuple[TargetReach, ...]
    adjustments: tuple[TargetAdjustment, ...] = ()

    @property
    def ok(self) -> bool:
        """Every target passes."""
        return all(r.ok for r in self.results)

    @property
    def failures(self) -> tuple[TargetReach, ...]:
        """The targets that fail, with their ``problems``."""
        return tuple(r for r in self.results if not r.ok)

    @property
    def worst_limit_margin_rad(self) -> float:
        """The smallest joint-limit margin over all targets."""
        return min(r.limit_margin_rad for r in self.results)

    @property
    def worst_condition_number(self) -> float:
        """The largest Jacobian condition number over all targets."""
        return max(r.condition_number for r in self.results)

    @property
    def redrawn(self) -> tuple[TargetAdjustment, ...]:
        """The outer targets whose rotation differs from the first draw."""
        return tuple(a for a in self.adjustments if a.changed)

    def summary(self) -> str:
        """Lines for a person: the verdict, the worst margins, the redrawn and failing targets.

        For example::

            gen3: 60 targets (direct, wand), 0 failing: all reachable with margins
              worst joint-limit margin 10.4 deg (joint_4, wand target 16; required >= 10.0 deg)
              worst condition number 37.12 (direct target 8; required <= 40.0)
              targets redrawn: 1 of 15 (target 16: 2 redraws (41.0 -> 12.3 deg))
        """
        c = self.criteria
        modes = ", ".join(dict.fromkeys(r.mode.value for r in self.results))
        n_fail = len(self.failures)
        verdict = "all reachable with margins" if n_fail == 0 else "NOT all reachable"
        lines = [
            f"{self.robot_name}: {len(self.results)} targets ({modes}), {n_fail} failing: {verdict}"
        ]
        if self.results:
            m = min(self.results, key=lambda r: r.limit_margin_rad)
            k = max(self.results, key=lambda r: r.condition_number)
            lines.append(
                f"  worst joint-limit margin {math.degrees(m.limit_margin_rad):.1f} deg "
                f"({m.limit_joint or 'no bounded joint'}, {m.mode.value} target {m.index}; "
                f"required >= {c.min_limit_margin_deg} deg)"
            )
            lines.append(
                f"  worst condition number {k.condition_number:.2f} ({k.mode.value} target "
                f"{k.index}; required <= {c.max_condition_number})"
            )
        if self.adjustments:
            redrawn = self.redrawn
            detail = f" ({'; '.join(a.describe() for a in redrawn)})" if redrawn else ""
            lines.append(f"  targets redrawn: {len(redrawn)} of {len(self.adjustments)}{detail}")
            stuck = [a.index for a in self.adjustments if not a.ok]
            if stuck:
                lines.append(
                    f"  no rotation tried made target(s) {', '.join(map(str, stuck))} reachable: "
                    "their direction is out of reach; move the layout or shorten distance_m"
                )
        for r in self.failures:
            lines.append(f"  {r.mode.value} target {r.index} ({r.kind}): {'; '.join(r.problems)}")
        return "\n".join(lines)


def _bounded_mask(robot: _RobotLike) -> npt.NDArray[np.bool_]:
    return np.isfinite(np.asarray(robot.q_lower)) & np.isfinite(np.asarray(robot.q_upper))


def _limit_margin(robot: _RobotLike, q: FloatArray) -> tuple[float, str]:
    bounded = _bounded_mask(robot)
    if not np.any(bounded):
        return math.inf, ""
    lower = np.asarray(robot.q_lower, dtype=np.float64)
    upper = np.asarray(robot.q_upper, dtype=np.float64)
    margins = np.full(q.shape, np.inf)
    margins[bounded] = np.minimum(q[bounded] - lower[bounded], upper[bounded] - q[bounded])
    worst = int(np.argmin(margins))
    return float(margins[worst]), _joint_name_of_q_index(robot.model, worst)


def _joint_name_of_q_index(model: pin.Model, iq: int) -> str:
    for joint_id in range(1, model.njoints):
        start = model.joints[joint_id].idx_q
        if start <= iq < start + model.joints[joint_id].nq:
            return str(model.names[joint_id])
    return f"q[{iq}]"


def condition_number(robot: _RobotLike, q: FloatArray, data: pin.Data | None = None) -> float:
    """Condition number of the effector's 6 x nv Jacobian (LOCAL_WORLD_ALIGNED) at ``q``."""
    data = robot.model.createData() if data is None else data
    J = pin.computeFrameJacobian(
        robot.model, data, q, robot.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    )
    singular = np.linalg.svd(J, compute_uv=False)
    return math.inf if singular[-1] <= 0 else float(singular[0] / singular[-1])


def solve_ik(
    robot: _RobotLike,
    T_base_target: pin.SE3,
    q0: FloatArray,
    position_tol_m: float = 1e-4,
    angle_tol_rad: float = math.radians(0.05),
    max_iterations: int = 400,
    damping: float = 1e-3,
    max_step_rad: float = 0.1,
) -> IKResult:
    """Damped-least-squares IK of the effector frame onto ``T_base_target``, from ``q0``.

    Each iteration takes a Gauss-Newton step on the local error ``e = log6(inv(T_target) T(q))``
    with the Jacobian ``Jlog6(e) J_local``, damped by ``damping``^2, shortened to at most
    ``max_step_rad`` in joint space (so the solution follows a path from ``q0`` the way the
    servo would, instead of jumping to another branch) and clamped to the bounded joints' limits.
    """
    model = robot.model
    data = model.createData()
    lower = np.asarray(robot.q_lower, dtype=np.float64)
    upper = np.asarray(robot.q_upper, dtype=np.float64)
    q = np.array(q0, dtype=np.float64)
    T_target_inv = T_base_target.inverse()
    for iteration in range(max_iterations + 1):
        pin.framesForwardKinematics(model, data, q)
        T_err = T_target_inv * data.oMf[robot.ee_frame_id]
        error = pin.log6(T_err).vector
        if np.linalg.norm(error[:3]) < position_tol_m and np.linalg.norm(error[3:]) < angle_tol_rad:
            return _ik_result(q, True, T_err, iteration)
        if iteration == max_iterations:
            break
        J = pin.Jlog6(T_err) @ pin.computeFrameJacobian(
            model, data, q, robot.ee_frame_id, pin.ReferenceFrame.LOCAL
        )
        dq = -J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), error)
        step = float(np.linalg.norm(dq))
        if step > max_step_rad:
            dq *= max_step_rad / step
        q = np.clip(pin.integrate(model, q, dq), lower, upper)
    pin.framesForwardKinematics(model, data, q)
    return _ik_result(q, False, T_target_inv * data.oMf[robot.ee_frame_id], max_iterations)


def _ik_result(q: FloatArray, converged: bool, T_err: pin.SE3, iterations: int) -> IKResult:
    return IKResult(
        q.copy(),
        converged,
        float(np.linalg.norm(T_err.translation)),
        float(np.linalg.norm(pin.log3(T_err.rotation))),
        iterations,
    )


def check_reachability(
    robot: _RobotLike,
    layout: Layout,
    targets_by_mode: MappingABC[Mode, Sequence[Target]],
    criteria: ReachabilityCriteria | None = None,
) -> ReachabilityReport:
    """Check by IK that every effector target can be reached with margins.

    The centre pose is solved from ``robot.q_home``; every target is then solved from that
    centre solution, as the robot always arrives at an outer target from the centre.

    Raises:
        UnreachableLayout: the centre pose itself cannot be reached from ``q_home`` (the layout
            is unusable for this robot).
    """
    checker = _Checker(robot, layout, criteria)
    results = [
        checker.reach(parse_mode(mode_key), target)
        for mode_key, targets in targets_by_mode.items()
        for target in targets
    ]
    return ReachabilityReport(robot.name, checker.criteria, checker.q_centre, tuple(results))


class _Checker:
    """Solves the centre once, then checks effector targets from it (base frame IK)."""

    def __init__(
        self, robot: _RobotLike, layout: Layout, criteria: ReachabilityCriteria | None
    ) -> None:
        self.robot = robot
        self.criteria = ReachabilityCriteria() if criteria is None else criteria
        self.T_base_world = layout.T_world_base.inverse()
        self.workspace = layout.box
        self.data = robot.model.createData()
        centre = solve_ik(robot, self.T_base_world * layout.T_world_effector_start, robot.q_home)
        if not centre.converged:
            raise UnreachableLayout(
                f"the layout's effector start pose is not reachable by {robot.name} from q_home "
                f"(error {centre.position_error_m * 1e3:.1f} mm, "
                f"{math.degrees(centre.angle_error_rad):.1f} deg): move T_world_effector_start"
            )
        self.q_centre = centre.q

    def reach(self, mode: Mode, target: Target) -> TargetReach:
        """IK of ``target``'s effector pose from the centre solution, judged by the criteria."""
        robot, criteria, data = self.robot, self.criteria, self.data
        T_base_target = self.T_base_world * target.T_world_effector
        ik = solve_ik(robot, T_base_target, self.q_centre)
        pin.framesForwardKinematics(robot.model, data, ik.q)
        error = pose_error(data.oMf[robot.ee_frame_id], T_base_target)
        margin, joint = _limit_margin(robot, ik.q)
        cond = condition_number(robot, ik.q, data)
        converged = error.position_m <= criteria.position_tol_m and error.angle_rad <= (
            math.radians(criteria.angle_tol_deg)
        )
        problems = []
        if not self.workspace.contains(target.T_world_effector.translation):
            p = target.T_world_effector.translation
            problems.append(
                f"effector target at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m lies outside the "
                "workspace box or below the table's clearance"
            )
        if not converged:
            problems.append(
                f"IK did not converge ({error.position_m * 1e3:.1f} mm, "
                f"{math.degrees(error.angle_rad):.2f} deg from the target)"
            )
        if margin < math.radians(criteria.min_limit_margin_deg):
            problems.append(
                f"{joint} is {math.degrees(margin):.1f} deg from its limit "
                f"(< {criteria.min_limit_margin_deg} deg)"
            )
        if cond > criteria.max_condition_number:
            problems.append(
                f"Jacobian condition number {cond:.1f} > {criteria.max_condition_number}"
            )
        return TargetReach(
            mode=mode,
            index=target.index,
            kind=target.kind,
            converged=converged,
            position_error_m=error.position_m,
            angle_error_rad=error.angle_rad,
            limit_margin_rad=margin,
            limit_joint=joint,
            condition_number=cond,
            q=ik.q,
            problems=tuple(problems),
        )


# --------------------------------------------------------------------------- reachable targets


class ReachableTargets(NamedTuple):
    """What :func:`reachable_targets` returns.

    Attributes:
        targets: each mode's ``2 * n_outer`` trial targets (the same hand targets in both).
        report: their reachability, with the redraws of every outer target.
    """

    targets: dict[Mode, tuple[Target, ...]]
    report: ReachabilityReport


class _OuterJudge:
    """Outer hand targets judged in both paper modes (IK from the centre, against the criteria),
    and the trials and report assembled from the kept ones: what :func:`reachable_targets` and
    :func:`reachable_outer_targets` share.

    Raises:
        UnreachableLayout: the layout's centre pose cannot be reached from ``q_home``.
    """

    def __init__(
        self, robot: _RobotLike, layout: Layout, criteria: ReachabilityCriteria | None
    ) -> None:
        self.layout = layout
        self.checker = checker = _Checker(robot, layout, criteria)
        T_start = layout.T_world_hand_start
        self.mappings = {}
        for mode in PAPER_MODES:
            self.mappings[mode] = make_mapping(mode)
            self.mappings[mode].anchor(T_start, layout.T_world_effector_start)
        self.centre = {
            mode: checker.reach(mode, Target(1, "centre", T_start, layout.T_world_effector_start))
            for mode in PAPER_MODES
        }

    def outer(self, k: int, hand: pin.SE3) -> tuple[TargetReach, ...]:
        """Outer target ``k`` (trial index ``2 k``) at ``hand``, judged in each paper mode."""
        return tuple(
            self.checker.reach(mode, Target(2 * k, "outer", hand, self.mappings[mode].follow(hand)))
            for mode in PAPER_MODES
        )

    def assemble(
        self,
        robot_name: str,
        hands: list[pin.SE3],
        outer_results: list[tuple[TargetReach, ...]],
        adjustments: list[TargetAdjustment],
    ) -> ReachableTargets:
        """Each mode's trial (every outer target followed by the centre) and the report."""
        by_mode = {mode: _assemble_trial(mode, self.layout, hands) for mode in PAPER_MODES}
        ordered: list[TargetReach] = []
        for i, mode in enumerate(PAPER_MODES):
            centre = self.centre[mode]
            for k, results in enumerate(outer_results):
                ordered.append(results[i])
                ordered.append(replace(centre, index=2 * k + 1, q=centre.q.copy()))
        checker = self.checker
        report = ReachabilityReport(
            robot_name, checker.criteria, checker.q_centre, tuple(ordered), tuple(adjustments)
        )
        return ReachableTargets(by_mode, report)


def reachable_targets(
    robot: _RobotLike,
    layout: Layout,
    seed: int,
    n_outer: int = 15,
    distance_m: float = 0.15,
    max_rotation_deg: float = 45.0,
    criteria: ReachabilityCriteria | None = None,
    max_redraws: int = DEFAULT_MAX_REDRAWS,
    shrink_steps: int = DEFAULT_SHRINK_STEPS,
) -> ReachableTargets:
    """Both modes' trial targets, with every outer target reachable by ``robot`` if possible.

    Each outer target starts as :func:`generate_hand_targets` draws it and is kept when its
    effector targets pass ``criteria`` in both modes (IK from the centre, as in
    :func:`check_reachability`). A failing one keeps its direction and gets up to
    ``max_redraws`` new rotations from its own stream ``default_rng([seed, REDRAW_STREAM, k])``
    (axis then angle, as in the first draw), then the first draw's angle shrunk toward 0 in
    ``shrink_steps`` steps; the first candidate that passes is kept. If none passes (the
    direction itself is out of reach) the pure translation is kept and the report says it fails.
    Deterministic: the same arguments give bit-identical targets.

    Raises:
        UnreachableLayout: the layout's centre pose cannot be reached from ``q_home``.
        ValueError: a target parameter, ``max_redraws`` or ``shrink_steps`` is out of range.
    """
    _check_target_parameters(n_outer, distance_m, max_rotation_deg)
    if max_redraws < 0 or shrink_steps < 0:
        raise ValueError(
            f"max_redraws and shrink_steps must be >= 0, got {max_redraws} and {shrink_steps}"
        )
    judge = _OuterJudge(robot, layout, criteria)
    T_start = layout.T_world_hand_start
    rng = np.random.default_rng(seed)
    hands: list[pin.SE3] = []
    outer_results: list[tuple[TargetReach, ...]] = []
    adjustments: list[TargetAdjustment] = []
    for k, direction in enumerate(fibonacci_sphere(n_outer)):
        # The first draw always comes from the main stream, so later targets do not depend on
        # whether this one is redrawn.
        axis0, angle0 = _draw_rotation(rng, max_rotation_deg)
        candidates = _rotation_candidates(
            seed, k, axis0, angle0, max_rotation_deg, max_redraws, shrink_steps
        )
        for candidate in candidates:
            hand = _hand_target(T_start, direction, distance_m, candidate.axis, candidate.angle)
            results = judge.outer(k, hand)
            if all(r.ok for r in results):
                break
        redraws, shrunk, _, angle = candidate
        hands.append(hand)
        outer_results.append(results)
        adjustments.append(
            TargetAdjustment(
                outer=k,
                redraws=redraws,
                shrink_steps=shrunk,
                drawn_angle_deg=math.degrees(angle0),
                angle_deg=math.degrees(angle),
                ok=all(r.ok for r in results),
            )
        )
    return judge.assemble(robot.name, hands, outer_results, adjustments)


def reachable_outer_targets(
    robot: _RobotLike,
    layout: Layout,
    candidates: Sequence[Iterable[tuple[pin.SE3, float]]],
    criteria: ReachabilityCriteria | None = None,
) -> ReachableTargets:
    """Both paper modes' trial targets from outer hand targets, each the first of its
    ``candidates`` (``(T_world_hand, rotation angle rad)``, the first draw then its redraws, in
    order) whose effector targets pass ``criteria`` in both modes (IK from the centre, as in
    :func:`check_reachability`); when none passes, the first is kept and the report says it
    fails. Each outer target is followed by the centre. The candidates are consumed lazily, so
    a redraw is drawn only when the draws before it failed (a random set's redraws: see
    :func:`app.experiment.design.build_targets`).

    Raises:
        UnreachableLayout: the layout's centre pose cannot be reached from ``q_home``.
        ValueError: an outer target without any candidate.
    """
    judge = _OuterJudge(robot, layout, criteria)
    hands: list[pin.SE3] = []
    outer_results: list[tuple[TargetReach, ...]] = []
    adjustments: list[TargetAdjustment] = []
    for k, tries in enumerate(candidates):
        first: tuple[pin.SE3, float, tuple[TargetReach, ...]] | None = None
        kept = None
        redraws = 0  # the candidates tried after the first
        for tried, (hand, angle) in enumerate(tries):
            results = judge.outer(k, hand)
            if first is None:
                first = (hand, angle, results)
            if all(r.ok for r in results):
                kept, redraws = (hand, angle, results), tried
                break
        if first is None:
            raise ValueError(f"outer target {k} has no candidate")
        ok = kept is not None
        hand, angle, results = kept if kept is not None else first
        hands.append(hand)
        outer_results.append(results)
        adjustments.append(
            TargetAdjustment(
                outer=k,
                redraws=redraws,
                shrink_steps=0,
                drawn_angle_deg=math.degrees(first[1]),
                angle_deg=math.degrees(angle),
                ok=ok,
            )
        )
    return judge.assemble(robot.name, hands, outer_results, adjustments)


def _rotation_candidates(
    seed: int,
    k: int,
    axis0: FloatArray,
    angle0: float,
    max_rotation_deg: float,
    max_redraws: int,
    shrink_steps: int,
) -> Iterator[_Candidate]:
    """Outer target ``k``'s rotations to try, in order."""
    yield _Candidate(0, 0, axis0, angle0)
    redraw_rng = np.random.default_rng([seed, REDRAW_STREAM, k])
    for redraw in range(1, max_redraws + 1):
        axis, angle = _draw_rotation(redraw_rng, max_rotation_deg)
        yield _Candidate(redraw, 0, axis, angle)
    for step in range(1, shrink_steps + 1):
        yield _Candidate(max_redraws, step, axis0, angle0 * (1.0 - step / shrink_steps))


class _Candidate(NamedTuple):
    redraws: int
    shrink_steps: int
    axis: FloatArray
    angle: float
