"""The tick's C kernel (robot/_tick_kernel.c) against the numpy/LAPACK reference paths.

The kernel only runs in the compiled build; under ``CI=true`` the build must be there (CI runs
what users run), elsewhere these tests skip when the process runs the sources.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot import ResolvedRateServo, ServoConfig, SimulatedArm, load_robot, native
from robot.errors import InvalidConfiguration, InvalidServoConfig

KERNEL = native.tick_kernel()
if KERNEL is None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI must run the compiled build; this process runs {native.running()}")
    pytest.skip(f"no tick kernel: this process runs {native.running()}", allow_module_level=True)

DAMPING_SQ = ServoConfig().damping ** 2
GAIN = ServoConfig().gain


def reference(J: np.ndarray, err: np.ndarray) -> tuple[float, np.ndarray]:
    """cond(J) from the singular values, and the damped least squares by numpy's solve."""
    s = np.linalg.svd(J, compute_uv=False)
    y = np.linalg.solve(J @ J.T + DAMPING_SQ * np.eye(6), GAIN * err)
    return float(s[0] / s[-1]), J.T @ y


def jacobian(seed: int, near_singular: float | None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, 7)) * np.array([[0.3], [0.3], [0.3], [1.0], [1.0], [1.0]])
    if near_singular is not None:  # one row close to a combination of two others
        J[5] = 0.5 * J[4] + 0.2 * J[3] + near_singular * rng.normal(size=7)
    return J


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    near=st.one_of(st.none(), st.floats(1e-3, 1.0)),
    fortran=st.booleans(),
)
def test_dls_matches_the_reference(seed: int, near: float | None, fortran: bool) -> None:
    J = jacobian(seed, near)
    if fortran:  # Pinocchio hands out column-major Jacobians
        J = np.asfortranarray(J)
    err = np.random.default_rng(seed + 1).normal(size=6)
    dq = np.empty(7)
    ok, cond = KERNEL.dls(J, err, GAIN, DAMPING_SQ, dq)
    cond_ref, dq_ref = reference(J, err)
    assert ok
    # J J^T squares the condition number: its smallest eigenvalue carries eps * cond^2 of
    # relative error, in LAPACK's dsyev as here. The servo's band (40..120) is far inside this.
    assert cond == pytest.approx(cond_ref, rel=max(1e-12, 1e-15 * cond_ref**2))
    np.testing.assert_allclose(dq, dq_ref, rtol=1e-9, atol=1e-12)


def test_a_non_finite_error_is_refused_and_leaves_the_output_alone() -> None:
    J = jacobian(3, None)
    dq = np.full(7, 7.0)
    ok, cond = KERNEL.dls(J, np.array([np.nan, 0, 0, 0, 0, 0.0]), GAIN, DAMPING_SQ, dq)
    assert not ok and math.isfinite(cond)
    assert np.all(dq == 7.0)


def test_a_rank_deficient_jacobian_has_an_infinite_condition_number() -> None:
    J = jacobian(4, None)
    J[5] = J[4]  # exactly dependent rows
    assert KERNEL.condition_number(J) > 1e7 or math.isinf(KERNEL.condition_number(J))
    ok, _ = KERNEL.dls(J, np.ones(6), GAIN, DAMPING_SQ, np.empty(7))
    assert ok  # the damping keeps the system solvable


def limit_reference(
    J: np.ndarray, q: np.ndarray, dq: np.ndarray, limits: np.ndarray, gain: float, caps: tuple
) -> tuple[np.ndarray, np.ndarray, float]:
    """The servo's limits written out with numpy: (dq, twist, scale)."""
    hi_g, lo_g, v_max = limits
    room_up, room_down = hi_g - gain * q, gain * q - lo_g
    dq = np.where((dq > 0) & (dq > room_up), np.maximum(room_up, 0.0), dq)
    dq = np.where((dq < 0) & (-dq > room_down), -np.maximum(room_down, 0.0), dq)
    worst = float(np.max(np.abs(dq) / v_max))
    scale = 1.0 / worst if worst > 1.0 else 1.0
    twist = J @ dq
    for norm, cap in ((np.linalg.norm(twist[:3]), caps[0]), (np.linalg.norm(twist[3:]), caps[1])):
        if norm * scale > cap:
            scale = cap / norm
    return dq * min(scale, 1.0), twist * min(scale, 1.0), scale


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    spread=st.floats(0.0, 3.0),
    speed=st.floats(1e-3, 20.0),
    continuous=st.booleans(),
)
def test_limit_matches_the_reference(
    seed: int, spread: float, speed: float, continuous: bool
) -> None:
    """Joint position clamps, the uniform speed scale and the Cartesian caps, as the servo's
    own rule: q near and past the limits, speeds from tiny to far over every cap."""
    robot = load_robot("gen3")
    servo = ResolvedRateServo(robot, use_kernel=True)
    limits = servo._limit_array.copy()
    if not continuous:  # Gen3's continuous joints given finite limits: every row can bind
        limits[0] = np.where(np.isfinite(limits[0]), limits[0], 2.0)
        limits[1] = np.where(np.isfinite(limits[1]), limits[1], -2.0)
    rng = np.random.default_rng(seed)
    J = jacobian(seed, None)
    q = robot.q_home + rng.normal(scale=spread, size=7)
    dq = rng.normal(scale=speed, size=7)
    gain = servo._limit_gain
    caps = (servo._max_v, servo._max_w)
    dq_ref, twist_ref, scale_ref = limit_reference(J, q, dq, limits, gain, caps)
    twist = np.empty(6)
    scale = KERNEL.limit(J, q, dq, limits, gain, caps[0], caps[1], twist)
    assert scale == pytest.approx(scale_ref, rel=1e-12)
    np.testing.assert_allclose(dq, dq_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(twist, twist_ref, rtol=1e-12, atol=1e-14)
    assert np.all(np.abs(dq) <= limits[2] * (1 + 1e-12))
    assert np.linalg.norm(twist[:3]) <= caps[0] * (1 + 1e-12)
    assert np.linalg.norm(twist[3:]) <= caps[1] * (1 + 1e-12)


def test_limit_refuses_limits_of_another_arm() -> None:
    with pytest.raises(ValueError, match="limits"):
        KERNEL.limit(
            jacobian(1, None), np.zeros(7), np.ones(7), np.ones((3, 6)), 1.0, 1.0, 1.0, np.empty(6)
        )


@pytest.mark.parametrize(
    "args",
    [
        (np.ones((5, 7)), np.ones(6)),  # 5 rows
        (np.ones((6, 7), dtype=np.float32), np.ones(6)),  # not float64
        (np.ones((6, 7)), np.ones(5)),  # short error
    ],
)
def test_wrong_shapes_are_a_value_error(args: tuple[np.ndarray, np.ndarray]) -> None:
    with pytest.raises(ValueError):
        KERNEL.dls(*args, GAIN, DAMPING_SQ, np.empty(7))


def test_the_servo_gives_the_same_command_with_and_without_the_kernel() -> None:
    robot = load_robot("gen3")
    fast = ResolvedRateServo(robot, use_kernel=True)
    slow = ResolvedRateServo(robot, use_kernel=False)
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = robot.q_home + rng.normal(scale=0.6, size=7)
        T = robot.forward(robot.q_home + rng.normal(scale=0.3, size=7))
        a, b = fast.compute(q, T), slow.compute(q, T)
        # Relative to the largest entry: rounding differs in the last bits, and inside the
        # singularity band the condition number's finite-difference gradient amplifies it.
        np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-7 * np.abs(b.dq).max() + 1e-15)
        np.testing.assert_allclose(
            a.twist, b.twist, rtol=0, atol=1e-7 * np.abs(b.twist).max() + 1e-15
        )
        assert a.condition_number == pytest.approx(b.condition_number, rel=1e-9)
        assert a.scale == pytest.approx(b.scale, rel=1e-8, abs=1e-12)


def test_asking_for_the_kernel_without_the_build_is_refused(monkeypatch) -> None:
    monkeypatch.setattr(native, "running", lambda: "source (a test)")
    with pytest.raises(InvalidServoConfig, match="no tick kernel"):
        ResolvedRateServo(load_robot("gen3"), use_kernel=True)
    with pytest.raises(InvalidServoConfig, match="no tick kernel"):
        SimulatedArm(load_robot("gen3"), use_kernel=True)
    assert SimulatedArm(load_robot("gen3")).read_state() is not None  # None: the numpy path


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    lag=st.sampled_from([0.0, 0.004, 0.05]),
    dt=st.sampled_from([0.001, 0.004, 0.01, 0.0123]),
)
def test_the_arm_steps_bit_for_bit_as_the_reference(seed: int, lag: float, dt: float) -> None:
    """copy_finite and advance against SimulatedArm's numpy path: the same floats exactly."""
    robot = load_robot("gen3")
    fast = SimulatedArm(robot, velocity_lag_s=lag, use_kernel=True)
    slow = SimulatedArm(robot, velocity_lag_s=lag, use_kernel=False)
    rng = np.random.default_rng(seed)
    for _ in range(40):
        dq = rng.normal(scale=0.5, size=7)
        if rng.random() < 0.5:
            dq = np.asfortranarray(dq[::-1])[::-1]  # a strided view, as a caller may pass
        fast.command_joint_velocities(dq)
        slow.command_joint_velocities(dq)
        fast.step(dt)
        slow.step(dt)
    a, b = fast.read_state(), slow.read_state()
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.dq, b.dq)


@pytest.mark.filterwarnings("ignore:overflow encountered in dot:RuntimeWarning")  # numpy path
@pytest.mark.parametrize("use_kernel", [True, False])
def test_the_arm_takes_huge_finite_commands_and_refuses_nan_either_way(use_kernel: bool) -> None:
    arm = SimulatedArm(load_robot("gen3"), use_kernel=use_kernel)
    arm.command_joint_velocities(np.full(7, 1e200))  # finite: taken (limits are the servo's)
    with pytest.raises(InvalidConfiguration):
        arm.command_joint_velocities(np.array([0, 0, np.nan, 0, 0, 0, 0.0]))
    arm.step(0.001)
    np.testing.assert_array_equal(arm.read_state().dq, np.full(7, 1e200))


def test_copy_finite_refuses_nan_and_inf_and_leaves_the_target_alone() -> None:
    dst = np.full(7, 3.0)
    for bad in (np.nan, np.inf, -np.inf):
        src = np.ones(7)
        src[4] = bad
        assert KERNEL.copy_finite(src, dst) is False
        assert np.all(dst == 3.0)
    assert KERNEL.copy_finite(np.arange(7.0), dst) is True
    np.testing.assert_array_equal(dst, np.arange(7.0))
    with pytest.raises(ValueError):
        KERNEL.copy_finite(np.ones(6), dst)  # lengths differ
    with pytest.raises(ValueError):
        KERNEL.copy_finite(np.ones(7), np.ones(7)[::-1].copy().astype(np.float32))
