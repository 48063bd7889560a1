"""The resolved-rate servo: convergence at rate k, and every limit kept on any target."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot import ArmController, ResolvedRateServo, ServoConfig, SimulatedArm, load_robot
from robot.errors import InvalidServoConfig
from robot.servo import WorkspaceBox

ROBOTS = {name: load_robot(name) for name in ("gen3", "panda", "ur5")}


def run(robot, T_desired, seconds, dt=0.002, q0=None, lag=0.0, config=None, check=None):
    """Close the loop (ArmController + SimulatedArm) on a static target; returns states."""
    sim = SimulatedArm(robot, q0=q0, velocity_lag_s=lag)
    controller = ArmController(robot, sim, servo_config=config)
    states = []
    t = 0.0
    for _ in range(round(seconds / dt)):
        controller.set_desired(T_desired, t)
        state = controller.step(t)
        if check is not None:
            check(state, controller.last_command)
        states.append(state)
        sim.step(dt)
        t += dt
    return states


def offset_target(robot, dp, axis_angle=(0.0, 0.0, 0.0)) -> pin.SE3:
    """Home effector pose moved by dp (base frame, m) and rotated by an axis-angle (rad)."""
    T = robot.forward(robot.q_home)
    return pin.SE3(pin.exp3(np.array(axis_angle)) @ T.rotation, T.translation + np.array(dp))


def effector_twist(robot, data, q, dq) -> np.ndarray:
    J = pin.computeFrameJacobian(robot.model, data, q, robot.ee_frame_id, pin.LOCAL)
    return J @ dq


@pytest.mark.parametrize("name", ["gen3", "panda"])
def test_reaches_a_reachable_target_within_tolerance(name) -> None:
    robot = ROBOTS[name]
    T_desired = offset_target(robot, (0.08, -0.12, 0.06), (0.25, -0.3, 0.35))
    states = run(robot, T_desired, seconds=16.0, dt=0.004)
    final = states[-1]
    assert final.position_error_m < 0.02
    assert math.degrees(final.angle_error_rad) < 10.0
    # Zero steady-state error: it keeps converging, well past the task tolerance.
    assert final.position_error_m < 1e-3 and final.angle_error_rad < 1e-3


@pytest.mark.parametrize("name", ["gen3", "panda"])
def test_translation_error_decays_at_the_gain_rate(name) -> None:
    robot = ROBOTS[name]
    gain = 0.5
    T_desired = offset_target(robot, (-0.05, 0.10, -0.08))
    states = run(robot, T_desired, seconds=6.0, dt=0.001, config=ServoConfig(gain=gain))
    t = np.array([s.t for s in states])
    e = np.array([s.position_error_m for s in states])
    keep = (t > 0.2) & (e > 1e-5)
    slope, _ = np.polyfit(t[keep], np.log(e[keep]), 1)
    tau = -1.0 / slope
    assert tau == pytest.approx(1.0 / gain, rel=0.2)
    # A pure translation in the local frame decays as one exponential: no rotation appears.
    assert max(s.angle_error_rad for s in states) < 1e-3


def test_gain_is_configurable() -> None:
    robot = ROBOTS["gen3"]
    T_desired = offset_target(robot, (0.0, 0.1, 0.0))
    slow = run(robot, T_desired, seconds=1.0, config=ServoConfig(gain=0.5))[-1]
    fast = run(robot, T_desired, seconds=1.0, config=ServoConfig(gain=2.0))[-1]
    assert fast.position_error_m == pytest.approx(0.1 * math.exp(-2.0), rel=0.2)
    assert slow.position_error_m == pytest.approx(0.1 * math.exp(-0.5), rel=0.2)


def test_scaling_keeps_the_direction_of_the_motion() -> None:
    robot = ROBOTS["gen3"]
    T_far = offset_target(robot, (1.5, 1.0, 0.5), (0.0, 1.2, 0.0))
    capped = ResolvedRateServo(robot).compute(robot.q_home, T_far)
    free_robot = dataclasses.replace(
        robot, v_max=robot.v_max * 1e6, max_linear_speed_mps=1e6, max_angular_speed_rps=1e6
    )
    free = ResolvedRateServo(free_robot).compute(robot.q_home, T_far)
    assert free.scale == 1.0 and 0.0 < capped.scale < 1.0
    np.testing.assert_allclose(capped.dq, capped.scale * free.dq, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(capped.twist, capped.scale * free.twist, rtol=1e-9, atol=1e-12)


def test_command_reports_errors_and_condition_number() -> None:
    robot = ROBOTS["gen3"]
    T_desired = offset_target(robot, (0.03, 0.04, 0.0), (0.0, 0.0, 0.2))
    cmd = ResolvedRateServo(robot).compute(robot.q_home, T_desired)
    assert cmd.position_error_m == pytest.approx(0.05)
    assert cmd.angle_error_rad == pytest.approx(0.2)
    J = pin.computeFrameJacobian(robot.model, robot.new_data(), robot.q_home,
                                 robot.ee_frame_id, pin.LOCAL)  # fmt: skip
    # Near home the condition number is far below the servo's lower threshold: the command
    # carries the bound, which the exact value (on demand) does not exceed.
    exact = ResolvedRateServo(robot).condition_number(robot.q_home)
    assert exact == pytest.approx(np.linalg.cond(J), rel=1e-9)
    assert not cmd.condition_exact
    assert exact <= cmd.condition_number <= ServoConfig().singularity_lower_threshold
    # The reported twist is the one the joints produce, and it is the commanded k log6(error)
    # up to the small damping (no limit binds this close to home).
    np.testing.assert_allclose(J @ cmd.dq, cmd.twist, rtol=1e-12, atol=1e-15)
    commanded = ServoConfig().gain * pin.log6(robot.forward(robot.q_home).actInv(T_desired)).vector
    assert cmd.scale == 1.0
    np.testing.assert_allclose(cmd.twist, commanded, atol=2e-3 * float(np.linalg.norm(commanded)))


def test_slows_down_towards_a_singularity_instead_of_racing() -> None:
    robot = ROBOTS["gen3"]
    config = ServoConfig()
    q0 = np.radians([0.0, 30.0, 0.0, -50.0, 0.0, 20.0, 0.0])
    T_up = pin.SE3(robot.forward(np.zeros(7)).rotation, np.array([0.0, -0.0249, 2.5]))
    servo = ResolvedRateServo(robot, config)
    states = run(robot, T_up, seconds=8.0, q0=q0)
    conds = [servo.compute(s.q, T_up).condition_number for s in states]
    assert max(conds) > config.singularity_lower_threshold  # it did go near the singularity
    assert max(conds) < 1.05 * config.singularity_hard_threshold  # and stopped before it
    assert states[-1].scale < 0.05
    # Back out of it: a target near home is reached from there at full speed.
    T_back = offset_target(robot, (0.0, 0.0, 0.1))
    back = run(robot, T_back, seconds=14.0, q0=states[-1].q)
    assert back[-1].position_error_m < 0.02 and math.degrees(back[-1].angle_error_rad) < 10.0


def test_backs_out_of_the_wrist_singularity_where_a_uniform_slowdown_locks_up() -> None:
    # Found by the headless study at a 10 ms period: joint_6 near 0 (wrist singularity), the
    # condition number just past the hard threshold, and the straight way back to a pose the
    # arm had come from raising it further. MoveIt's uniform slowdown scaled everything to 0
    # there (24.6 cm away for ever); with only the part up the gradient slowed, it gets back.
    robot = ROBOTS["gen3"]
    config = ServoConfig()
    q0 = np.radians([28.4, 66.7, 155.2, -101.4, 92.9, 3.4, 133.0])
    servo = ResolvedRateServo(robot, config)
    T_back = robot.forward(robot.q_home)
    first = servo.compute(q0, T_back)
    assert first.condition_number > config.singularity_hard_threshold
    assert first.position_error_m > 0.2
    for dt in (0.01, 0.001):
        states = run(robot, T_back, seconds=20.0, dt=dt, q0=q0)
        conds = [servo.compute(s.q, T_back).condition_number for s in states[::50]]
        assert max(conds) < 1.05 * config.singularity_hard_threshold  # never deeper into it
        assert states[-1].position_error_m < 1e-3
        assert states[-1].angle_error_rad < 1e-3


def test_a_joint_at_its_margin_stops_alone_and_the_others_go_on() -> None:
    # joint_4 at its lower margin, the target a little beyond it: a uniform factor would stop
    # the whole arm at once (the error would stay 6.8 cm); clamped, joint_4 stays at the margin
    # and the other joints take the effector most of the way.
    robot = ROBOTS["gen3"]
    config = ServoConfig()
    q0 = np.array(robot.q_home, dtype=np.float64)
    margin_q4 = robot.q_lower[3] + config.joint_margin_rad
    q0[3] = margin_q4
    q_target = q0.copy()
    q_target[3] = robot.q_lower[3] + math.radians(0.5)
    q_target[1] += math.radians(15.0)
    q_target[5] += math.radians(15.0)
    T_target = robot.forward(q_target)
    first = ResolvedRateServo(robot, config).compute(q0, T_target)
    assert first.dq[3] == 0.0  # the joint at its margin is not pushed on
    assert np.count_nonzero(first.dq) >= 5  # the others move
    states = run(robot, T_target, seconds=10.0, dt=0.004, q0=q0)
    assert min(s.q[3] for s in states) >= margin_q4 - 1e-9
    assert states[-1].position_error_m < 0.3 * first.position_error_m


def test_bad_configs_are_refused() -> None:
    bad: list[dict[str, float]] = [
        {"gain": 0.0},
        {"damping": -1.0},
        {"joint_margin_rad": math.nan},
        {"singularity_lower_threshold": 50.0, "singularity_hard_threshold": 40.0},
    ]
    for kwargs in bad:
        with pytest.raises(InvalidServoConfig):
            ServoConfig(**kwargs)


# --- properties: every limit on any target ------------------------------------------------


class LimitChecker:
    """Asserts, at every control step, what the servo must respect."""

    def __init__(self, robot) -> None:
        self.robot = robot
        self.data = robot.new_data()
        self.tol = 1e-9

    def __call__(self, state, command) -> None:
        robot, tol = self.robot, self.tol
        for arr in (state.q, state.dq, state.T_base_ee.homogeneous):
            assert np.all(np.isfinite(arr))
        assert math.isfinite(state.position_error_m) and math.isfinite(state.angle_error_rad)
        assert 0.0 <= state.scale <= 1.0
        assert np.all(state.q >= robot.q_lower - tol) and np.all(state.q <= robot.q_upper + tol)
        assert np.all(np.abs(state.dq) <= robot.v_max * (1 + tol))
        twist = effector_twist(robot, self.data, state.q, state.dq)
        assert np.linalg.norm(twist[:3]) <= robot.max_linear_speed_mps * (1 + 1e-6)
        assert np.linalg.norm(twist[3:]) <= robot.max_angular_speed_rps * (1 + 1e-6)
        if command is not None:
            # inf only at an exact singularity (rank-deficient J); never NaN.
            assert not math.isnan(command.condition_number)
            assert np.all(np.isfinite(command.twist))


def _target(draw, robot, kind: str) -> tuple[pin.SE3, np.ndarray | None]:
    rot = np.array(draw(st.tuples(*[st.floats(-2.5, 2.5)] * 3)))
    if kind == "reachable-ish":
        dp = np.array(draw(st.tuples(*[st.floats(-0.4, 0.4)] * 3)))
        return offset_target(robot, dp, rot), None
    if kind == "far":
        direction = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 3))) + 1e-3
        dist = draw(st.floats(1.5, 20.0))
        dp = direction / np.linalg.norm(direction) * dist
        return offset_target(robot, dp, rot), None
    # near-singular: the stretched q = 0 pose (perturbed), started near it too
    dq = np.array(draw(st.tuples(*[st.floats(-0.15, 0.15)] * robot.nq)))
    q_start = np.clip(np.zeros(robot.nq) + dq, robot.q_lower, robot.q_upper)
    q_target = np.clip(np.zeros(robot.nq) + dq[::-1], robot.q_lower, robot.q_upper)
    T = robot.forward(q_target)
    lift = draw(st.floats(0.0, 0.5))
    return pin.SE3(T.rotation, T.translation * (1 + lift)), q_start


@st.composite
def scenario(draw, robot_names=("gen3", "panda", "ur5")):
    name = draw(st.sampled_from(robot_names))
    robot = ROBOTS[name]
    kind = draw(st.sampled_from(["reachable-ish", "far", "near-singular"]))
    T, q0 = _target(draw, robot, kind)
    if q0 is None and draw(st.booleans()):
        # Start somewhere random inside the limits, some joints close to them.
        lo = np.where(np.isfinite(robot.q_lower), robot.q_lower, -math.pi)
        hi = np.where(np.isfinite(robot.q_upper), robot.q_upper, math.pi)
        u = np.array(draw(st.tuples(*[st.floats(0.0, 1.0)] * robot.nq)))
        q0 = lo + (hi - lo) * u
    lag = draw(st.sampled_from([0.0, 0.0, 0.02]))
    dt = draw(st.sampled_from([0.002, 0.005, 0.01]))
    return name, T, q0, lag, dt


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario())
def test_limits_are_never_exceeded_and_nothing_is_nan(case) -> None:
    name, T, q0, lag, dt = case
    robot = ROBOTS[name]
    run(robot, T, seconds=3.0, dt=dt, q0=q0, lag=lag, check=LimitChecker(robot))


@settings(max_examples=12, deadline=None)
@given(st.integers(1, 2**31))
def test_joint_limits_hold_when_a_joint_is_pushed_into_its_limit(seed) -> None:
    # Start a bounded joint just inside its margin and ask for a pose beyond it.
    robot = ROBOTS["gen3"]
    rng = np.random.default_rng(seed)
    q0 = robot.q_home.copy()
    j = int(rng.choice([1, 3, 5]))
    q0[j] = robot.q_upper[j] - rng.uniform(0.0, 0.2)
    q_beyond = q0.copy()
    q_beyond[j] = robot.q_upper[j] + 0.5
    T = robot.forward(q_beyond)
    margin = ServoConfig().joint_margin_rad
    states = run(robot, T, seconds=3.0, dt=0.004, q0=q0, check=LimitChecker(robot))
    top = max(s.q[j] for s in states)
    assert top <= max(q0[j], robot.q_upper[j] - margin) + 1e-9


def _reference_limit_scale(robot, config, q, dq) -> float:
    """The joint limits written out directly: the largest s in [0, 1] with, for every joint,
    |s dq_i| <= v_max_i and, towards a bounded limit, s |dq_i| <= limit_gain * distance left
    to (limit -+ margin), floored at 1e-12 rad/s."""
    hi = robot.q_upper - config.joint_margin_rad
    lo = robot.q_lower + config.joint_margin_rad
    room_up = np.minimum(np.maximum(config.limit_gain * (hi - q), 1e-12), robot.v_max)
    room_down = np.minimum(np.maximum(config.limit_gain * (q - lo), 1e-12), robot.v_max)
    ratio = np.where(dq > 0, dq / room_up, np.where(dq < 0, -dq / room_down, 0.0))
    worst = float(np.max(ratio))
    return 1.0 / worst if worst > 1.0 else 1.0


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["gen3", "panda", "ur5"]),
    st.integers(0, 2**31),
    st.sampled_from([1e-3, 0.3, 10.0]),
)
def test_limit_scale_is_the_largest_feasible_uniform_scale(name, seed, speed) -> None:
    robot = ROBOTS[name]
    config = ServoConfig()
    servo = ResolvedRateServo(robot, config)
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(robot.q_lower), robot.q_lower, -7.0)
    hi = np.where(np.isfinite(robot.q_upper), robot.q_upper, 7.0)
    q = rng.uniform(lo - 0.05, hi + 0.05)  # some joints past their margin or limit
    dq = rng.normal(0.0, speed, robot.nq) * (rng.uniform(size=robot.nq) > 0.2)
    s = servo.limit_scale(q, dq)
    assert s == pytest.approx(_reference_limit_scale(robot, config, q, dq), rel=1e-12)
    assert 0.0 < s <= 1.0
    assert np.all(np.abs(s * dq) <= robot.v_max * (1 + 1e-12))
    # Inside the allowed region, one control period at limit_gain never crosses the margin.
    inside = (q >= robot.q_lower + config.joint_margin_rad) & (
        q <= robot.q_upper - config.joint_margin_rad
    )
    q_next = q + s * dq / config.limit_gain
    assert np.all(q_next[inside] <= robot.q_upper[inside] - config.joint_margin_rad + 1e-9)
    assert np.all(q_next[inside] >= robot.q_lower[inside] + config.joint_margin_rad - 1e-9)


def test_one_pass_kinematics_match_pinocchio_away_from_home() -> None:
    robot = ROBOTS["gen3"]
    servo = ResolvedRateServo(robot)
    q = robot.q_home + 0.2
    T_desired = offset_target(robot, (0.05, -0.02, 0.03), (0.1, 0.0, -0.1))
    cmd = servo.compute(q, T_desired)
    T_err = robot.forward(q).actInv(T_desired)
    assert cmd.position_error_m == pytest.approx(float(np.linalg.norm(T_err.translation)))
    assert cmd.angle_error_rad == pytest.approx(float(np.linalg.norm(pin.log3(T_err.rotation))))
    J = pin.computeFrameJacobian(robot.model, robot.new_data(), q, robot.ee_frame_id, pin.LOCAL)
    assert servo.condition_number(q) == pytest.approx(np.linalg.cond(J), rel=1e-9)
    assert cmd.condition_number >= servo.condition_number(q)
    # The one-pass Jacobian is the LOCAL frame Jacobian: J dq is the commanded twist.
    commanded = ServoConfig().gain * pin.log6(T_err).vector
    np.testing.assert_allclose(J @ cmd.dq, commanded, atol=2e-3 * float(np.linalg.norm(commanded)))


@pytest.mark.parametrize("name", ["gen3", "panda", "ur5"])
def test_the_backends_pose_gives_the_command_the_servos_own_kinematics_give(name) -> None:
    # The controller hands the servo the backend's T_base_ee instead of redoing the forward
    # kinematics: same command, limits and condition number, near home, near the stretched
    # (singular) pose and against a joint limit.
    robot = ROBOTS[name]
    servo = ResolvedRateServo(robot)
    rng = np.random.default_rng(7)
    lo = np.where(np.isfinite(robot.q_lower), robot.q_lower, -math.pi)
    hi = np.where(np.isfinite(robot.q_upper), robot.q_upper, math.pi)
    configurations = [robot.q_home + rng.uniform(-0.3, 0.3, robot.nq) for _ in range(5)]
    configurations += [np.clip(rng.uniform(-0.1, 0.1, robot.nq), lo, hi) for _ in range(5)]
    configurations += [np.where(np.arange(robot.nq) == 1, hi - 1e-3, robot.q_home)]
    for q in configurations:
        T_desired = offset_target(robot, rng.uniform(-0.3, 0.3, 3), rng.uniform(-1, 1, 3))
        own = servo.compute(q, T_desired)
        given_pose = servo.compute(q, T_desired, SimulatedArm(robot, q0=q).read_state().T_base_ee)
        np.testing.assert_allclose(given_pose.dq, own.dq, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(given_pose.twist, own.twist, rtol=1e-9, atol=1e-12)
        assert given_pose.position_error_m == own.position_error_m
        assert given_pose.angle_error_rad == own.angle_error_rad
        assert given_pose.scale == pytest.approx(own.scale, rel=1e-9)
        assert given_pose.condition_number == pytest.approx(own.condition_number, rel=1e-12)


@pytest.mark.parametrize("elbow_rad", [0.5, 0.1, 1e-2, 1e-3, 1e-4])
def test_condition_number_is_exact_up_to_the_singularity(elbow_rad) -> None:
    # The servo takes cond(J) from the eigenvalues of J J^T / gain + lambda^2 / gain I minus
    # the shift: as exact as numpy's SVD of J itself, towards the Gen3's elbow singularity
    # (joint_4 -> 0, the arm stretched), where cond(J) grows like 1 / joint_4.
    robot = ROBOTS["gen3"]
    servo = ResolvedRateServo(robot)
    q = robot.q_home.copy()
    q[3] = elbow_rad
    J = pin.computeFrameJacobian(robot.model, robot.new_data(), q, robot.ee_frame_id, pin.LOCAL)
    expected = float(np.linalg.cond(J))
    cmd = servo.compute(q, robot.forward(q + 0.01))
    # An eigenvalue solver is exact to about eps cond^2 relative on sigma_min^2.
    tolerance = 1e-12 + 1e-15 * expected**2
    assert servo.condition_number(q) == pytest.approx(expected, rel=tolerance)
    if expected > ServoConfig().singularity_lower_threshold:  # the servo uses it: exact
        assert cmd.condition_exact
        assert cmd.condition_number == pytest.approx(expected, rel=tolerance)
    else:
        assert cmd.condition_number >= expected * (1.0 - tolerance)
    assert expected > 1.0 / elbow_rad  # the configurations do approach the singularity


def test_the_reported_condition_number_is_exact_wherever_the_servo_uses_it() -> None:
    # Below the lower threshold the command carries an upper bound (from the Cholesky factor of
    # the solve), never below the exact value and never above the threshold; above it, the
    # exact value. At random configurations, from home out to the stretched arm, all three arms.
    config = ServoConfig()
    rng = np.random.default_rng(11)
    seen = {True: 0, False: 0}
    for name in ("gen3", "panda", "ur5"):
        robot = ROBOTS[name]
        servo = ResolvedRateServo(robot, config)
        data = robot.new_data()
        for k in range(150):
            spread = 0.2 + 2.0 * (k % 5) / 4.0
            q = robot.q_home + rng.uniform(-spread, spread, robot.nq)
            q = np.clip(q, robot.q_lower, robot.q_upper)
            cmd = servo.compute(q, offset_target(robot, rng.uniform(-0.1, 0.1, 3)))
            J = pin.computeFrameJacobian(robot.model, data, q, robot.ee_frame_id, pin.LOCAL)
            exact = float(np.linalg.cond(J))
            seen[cmd.condition_exact] += 1
            if cmd.condition_exact and exact > 1e7:  # numerically singular: inf or huge
                assert cmd.condition_number > config.singularity_hard_threshold
            elif cmd.condition_exact:
                assert cmd.condition_number == pytest.approx(exact, rel=1e-9 + 1e-15 * exact**2)
            else:
                assert exact * (1.0 - 1e-9) <= cmd.condition_number
                assert cmd.condition_number <= config.singularity_lower_threshold
    assert seen[True] > 0 and seen[False] > 0  # both paths were taken


# --- what the servo remembers between ticks -----------------------------------------------------


@pytest.mark.parametrize("name", ["gen3", "panda", "ur5"])
def test_the_jacobian_changes_no_faster_than_the_servo_assumes(name) -> None:
    # The condition bound's skip rests on ||J(q) - J(q0)||_2 <= L |q - q0|_1 for any q, q0:
    # checked with finite differences per joint and over random pairs, near and far.
    robot = ROBOTS[name]
    servo = ResolvedRateServo(robot)
    L = servo._cond_lipschitz
    assert math.isfinite(L)
    model, data, fid = robot.model, robot.new_data(), robot.ee_frame_id

    def jac(q):
        return pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL).copy()

    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, robot.nq)
        for dq in (rng.normal(0.0, 1e-3, robot.nq), rng.normal(0.0, 0.5, robot.nq)):
            ratio = np.linalg.norm(jac(q + dq) - jac(q), 2) / np.abs(dq).sum()
            worst = max(worst, ratio)
            assert ratio <= L
    assert worst > 0.1 * L  # a bound of the right size, not one far above every change


@st.composite
def remembered_run(draw):
    """A closed-loop run on one scenario, with (or without) the session's kind of box."""
    name, T, q0, lag, dt = draw(scenario())
    box = None
    if draw(st.booleans()):
        robot = ROBOTS[name]
        p = robot.forward(robot.q_home if q0 is None else q0).translation
        half = np.array(draw(st.tuples(*[st.floats(0.02, 0.4)] * 3)))
        box = _box(lower=tuple(p - half), upper=tuple(p + half))
    return name, T, q0, lag, dt, box


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(remembered_run())
def test_a_servo_that_remembers_commands_what_a_fresh_servo_would(case) -> None:
    # The servo skips work while the joint-space path since its last exact pass shows that
    # nothing can bind (the condition bound, the joint limits, the box). At every tick of a
    # closed-loop run, near home, far out of reach, into the stretched singularity, against
    # joint limits and box faces, its command is that of a servo that has never seen a tick
    # before, and a condition number it reports without computing it still bounds the exact one.
    name, T, q0, lag, dt, box = case
    robot = ROBOTS[name]
    config = ServoConfig(workspace=box)

    def check(state, command) -> None:
        if command is None:
            return
        fresh = ResolvedRateServo(robot, config).compute(state.q, T, state.T_base_ee)
        np.testing.assert_array_equal(command.dq, fresh.dq)
        np.testing.assert_array_equal(command.twist, fresh.twist)
        assert command.scale == fresh.scale
        assert command.condition_exact == fresh.condition_exact
        if command.condition_exact:
            assert command.condition_number == fresh.condition_number
        else:
            exact = ResolvedRateServo(robot, config).condition_number(state.q)
            assert exact * (1.0 - 1e-9) <= command.condition_number
            assert command.condition_number <= config.singularity_lower_threshold

    run(robot, T, seconds=1.5, dt=dt, q0=q0, lag=lag, config=config, check=check)


def test_a_joint_that_creeps_up_to_its_limit_is_clamped_at_its_margin() -> None:
    # Slowly (never near a speed limit) from 0.8 rad inside the margin towards a pose beyond
    # the limit: the room left shrinks tick by tick below what the joint limits' fast path saw
    # at its last exact pass; the joint must still stop at its margin, as a fresh servo has it.
    robot = ROBOTS["gen3"]
    config = ServoConfig()
    margin = config.joint_margin_rad
    j = 3
    q0 = robot.q_home.copy()
    q0[j] = robot.q_lower[j] + margin + 0.8
    q_beyond = q0.copy()
    q_beyond[j] = robot.q_lower[j] - 0.3
    T = robot.forward(q_beyond)

    def check(state, command) -> None:
        if command is not None:
            fresh = ResolvedRateServo(robot, config).compute(state.q, T, state.T_base_ee)
            np.testing.assert_array_equal(command.dq, fresh.dq)
            assert np.all(np.abs(command.dq) < robot.v_max)  # slow: the fast path's case

    states = run(robot, T, seconds=6.0, dt=0.002, q0=q0, config=config, check=check)
    assert min(s.q[j] for s in states) >= robot.q_lower[j] + margin - 1e-9
    assert states[-1].q[j] < robot.q_lower[j] + margin + 0.01  # it did get there


def test_the_servo_skips_the_condition_bound_while_the_arm_moves_slowly() -> None:
    # What the skip is for: holding still or moving slowly near home, the bound is carried
    # over from an earlier tick (and the command is unchanged, as the test above checks).
    robot = ROBOTS["gen3"]
    servo = ResolvedRateServo(robot)
    calls = []
    original = servo._sigma_bounds

    def counting(U, shift):
        calls.append(1)
        return original(U, shift)

    servo._sigma_bounds = counting
    T = offset_target(robot, (0.02, 0.0, 0.0))
    q = robot.q_home.copy()
    for _ in range(200):
        q = q + 0.001 * servo.compute(q, T).dq
    assert 1 <= len(calls) < 20


# --- the workspace box --------------------------------------------------------------------------
#: The default layout's workspace in the Gen3's base frame (W = base there), floor at the
#: table's clearance; and a state recorded in a simulated no-feedback Wand trial with a 0.6 m
#: wand (the participant model's seed 1, S02): the arm stretched (joint_4 near 0), the desired
#: pose at the box's edge and out of reach. Before the box step the servo, left with the
#: orientation error alone, swung joint_1 by 2 rad and took the effector 0.76 m out of the box,
#: behind the base.
BOX_LOWER, BOX_UPPER = (0.2, -0.35, -0.25), (0.9, 0.7, 0.7)
STRETCHED_Q = np.array([0.1025, 1.1063, 2.4129, -0.1046, -0.0432, -2.046, 2.9634])
OUT_OF_REACH = pin.XYZQUATToSE3(np.array([0.7787, -0.3269, 0.644, 0.195, -0.6482, -0.4647, 0.5708]))


def _box(T_frame_base=None, lower=BOX_LOWER, upper=BOX_UPPER):
    return WorkspaceBox(pin.SE3.Identity() if T_frame_base is None else T_frame_base, lower, upper)


def _worst_outside(box, p_base) -> float:
    """How far a base-frame position lies outside ``box`` (m; <= 0 inside)."""
    u = box.T_frame_base.act(np.asarray(p_base))
    return float(max((np.array(box.lower_m) - u).max(), (u - np.array(box.upper_m)).max()))


def test_a_desired_pose_beyond_a_face_never_takes_the_effector_out_of_the_workspace() -> None:
    robot = ROBOTS["gen3"]
    box = _box()
    beyond = robot.forward(robot.q_home)
    beyond.translation = beyond.translation + np.array([0.0, -0.55, 0.0])  # 20 cm past y's face
    assert not box.contains(beyond.translation)
    free = run(robot, beyond, 6.0, dt=0.01)
    held = run(robot, beyond, 6.0, dt=0.01, config=ServoConfig(workspace=box))
    # The scenario: without the box the effector follows the desired pose out of it.
    assert max(_worst_outside(box, s.T_base_ee.translation) for s in free) > 0.15
    # With it, never (to the step's curvature), and the arm still moves: it slides along the
    # faces rather than locking up at the first one it meets.
    assert max(_worst_outside(box, s.T_base_ee.translation) for s in held) < 1e-4
    path = sum(
        float(np.linalg.norm(b.T_base_ee.translation - a.T_base_ee.translation))
        for a, b in itertools.pairwise(held)
    )
    assert path > 0.1


def test_an_out_of_reach_desired_pose_does_not_swing_the_arm_out_of_the_workspace() -> None:
    """The stretched arm (joint_6 at its margin) and a desired pose out of reach: the arm once
    swung about its first joint, out of the box by tens of centimetres, when the clamp at
    joint_6's margin turned its motion away from the desired pose; now it stays inside even
    without the box."""
    robot = ROBOTS["gen3"]
    box = _box()
    assert box.contains(robot.forward(STRETCHED_Q).translation)
    assert box.contains(OUT_OF_REACH.translation)
    free = run(robot, OUT_OF_REACH, 6.0, dt=0.01, q0=STRETCHED_Q)
    assert max(_worst_outside(box, s.T_base_ee.translation) for s in free) < 0.0


#: A start with joint_6 at its margin and the elbow near the singularity threshold, and a desired
#: pose 9.8 cm and 17 deg from it, held still (from a simulated participant's trial with a 0.6 m
#: wand and the feedback removed).
MARGIN_Q = np.array([0.042, 1.0936, 2.1646, -0.1246, 0.2872, -2.042, 2.9128])
_R = np.array([[-0.8888, -0.0685, -0.4531], [-0.3164, 0.8068, 0.4989], [0.3314, 0.5868, -0.7388]])
_U, _, _Vt = np.linalg.svd(_R)
NEAR_MARGIN_DESIRED = pin.SE3(_U @ _Vt, np.array([0.6798, 0.0128, 0.5072]))


def test_a_joint_clamped_at_its_margin_never_runs_the_arm_away_from_the_desired_pose() -> None:
    """The clamp keeps the other joints' speeds, solved for a joint_6 that no longer moves:
    their motion alone went away from the desired pose, 9.8 cm to 45.6 cm from it in 3 s. Now
    the pose error never grows and the effector stays within 2 cm of its start's distance."""
    robot = ROBOTS["gen3"]
    T = NEAR_MARGIN_DESIRED
    states = run(robot, T, 3.0, dt=0.002, q0=MARGIN_Q)
    errors = [float(np.linalg.norm(pin.log6(s.T_base_ee.actInv(T)).vector)) for s in states]
    distances = [float(np.linalg.norm(s.T_base_ee.translation - T.translation)) for s in states]
    assert max(errors) <= errors[0] + 1e-6
    assert errors[-1] < 0.5 * errors[0]
    assert max(distances) < distances[0] + 0.02


def test_the_box_step_changes_nothing_away_from_the_faces() -> None:
    robot = ROBOTS["gen3"]
    T = offset_target(robot, [0.05, -0.04, 0.03], (0.2, -0.1, 0.3))
    big = _box(lower=(-5.0, -5.0, -5.0), upper=(5.0, 5.0, 5.0))
    plain = ResolvedRateServo(robot).compute(robot.q_home, T)
    boxed = ResolvedRateServo(robot, ServoConfig(workspace=big)).compute(robot.q_home, T)
    np.testing.assert_array_equal(plain.dq, boxed.dq)
    assert plain.scale == boxed.scale


def test_from_outside_the_box_the_effector_may_only_come_back() -> None:
    robot = ROBOTS["gen3"]
    p = robot.forward(robot.q_home).translation
    # The box's upper x face 3 cm behind the effector: it is 3 cm outside.
    box = _box(
        lower=(p[0] - 0.5, p[1] - 0.5, p[2] - 0.5), upper=(p[0] - 0.03, p[1] + 0.5, p[2] + 0.5)
    )
    data = robot.new_data()
    servo = ResolvedRateServo(robot, ServoConfig(workspace=box))
    outward = servo.compute(robot.q_home, offset_target(robot, [0.1, 0.0, 0.0]))
    assert effector_twist(robot, data, robot.q_home, outward.dq)[0] <= 1e-9  # no further out
    inward = servo.compute(robot.q_home, offset_target(robot, [-0.1, 0.0, 0.0]))
    R = robot.forward(robot.q_home).rotation
    v_base = R @ effector_twist(robot, data, robot.q_home, inward.dq)[:3]
    assert v_base[0] < -0.01  # coming back at speed


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    offset=st.tuples(*[st.floats(-0.6, 0.6)] * 3),
    turn=st.tuples(*[st.floats(-2.5, 2.5)] * 3),
    size=st.tuples(*[st.floats(0.08, 0.4)] * 3),
    frame_turn=st.tuples(*[st.floats(-0.8, 0.8)] * 3),
    lag=st.sampled_from([0.0, 0.02]),
)
def test_the_effector_never_leaves_the_box_it_starts_in(
    offset, turn, size, frame_turn, lag
) -> None:
    """Any desired pose (in reach or far out), any box around the start, in a turned frame."""
    robot = ROBOTS["gen3"]
    start = robot.forward(robot.q_home)
    R_fb = pin.exp3(np.array(frame_turn))
    T_frame_base = pin.SE3(R_fb, np.array([0.1, -0.2, 0.05]))
    c = T_frame_base.act(start.translation)
    lower = tuple(float(c[i] - size[i]) for i in range(3))
    upper = tuple(float(c[i] + size[(i + 1) % 3]) for i in range(3))
    box = _box(T_frame_base, lower, upper)
    T_desired = pin.SE3(
        pin.exp3(np.array(turn)) @ start.rotation, start.translation + np.array(offset)
    )
    states = run(robot, T_desired, 3.0, dt=0.01, lag=lag, config=ServoConfig(workspace=box))
    worst = max(_worst_outside(box, s.T_base_ee.translation) for s in states)
    assert worst < 2e-3 if lag else worst < 1e-4


def test_a_bad_workspace_box_is_refused() -> None:
    with pytest.raises(InvalidServoConfig, match="not below"):
        _box(lower=(0.0, 0.0, 0.0), upper=(1.0, -1.0, 1.0))
    with pytest.raises(InvalidServoConfig, match="finite"):
        _box(lower=(0.0, float("nan"), 0.0), upper=(1.0, 1.0, 1.0))
