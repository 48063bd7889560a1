"""The servo's C kernel (robot/_servo_kernel.c) against the numpy/LAPACK reference path.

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

from robot import ResolvedRateServo, ServoConfig, load_robot, native
from robot.errors import InvalidServoConfig

KERNEL = native.servo_kernel()
if KERNEL is None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI must run the compiled build; this process runs {native.running()}")
    pytest.skip(f"no servo kernel: this process runs {native.running()}", allow_module_level=True)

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


def test_twist_and_its_norms() -> None:
    J = jacobian(5, None)
    dq = np.random.default_rng(6).normal(size=7)
    out = np.empty(6)
    lin, ang = KERNEL.twist(J, dq, out)
    np.testing.assert_allclose(out, J @ dq, rtol=1e-13, atol=1e-15)
    assert lin == pytest.approx(np.linalg.norm((J @ dq)[:3]), rel=1e-13)
    assert ang == pytest.approx(np.linalg.norm((J @ dq)[3:]), rel=1e-13)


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
    monkeypatch.setattr(native, "servo_kernel", lambda: None)
    with pytest.raises(InvalidServoConfig, match="no servo kernel"):
        ResolvedRateServo(load_robot("gen3"), use_kernel=True)
