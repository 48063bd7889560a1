"""Every metric on synthetic trajectories whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.analysis import metrics
from app.analysis.metrics import (
    TOLERANCE_ANGLE_RAD,
    ProfileSummary,
    ballistic_profile,
    coordination_curve,
    coordination_side,
    median_curve,
    normalised_profile,
    overshoot_angle_pct,
    overshoot_position_pct,
    phase_split,
    profile_grid,
    quat_angle,
    quat_from_rotvec,
    quat_multiply,
    reduce_trial,
    response_time,
    rotvec_between,
    summarise_profiles,
)
from app.analysis.synthetic import min_jerk, target_poses, trial_motions
from app.experiment.frames import pose_error, se3_from_row

quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: float(np.linalg.norm(v)) > 0.1
)


def _unit(v: list[float]) -> np.ndarray:
    q = np.asarray(v, dtype=np.float64)
    return q / np.linalg.norm(q)


def _pose(q: np.ndarray) -> pin.SE3:
    return se3_from_row(np.concatenate((np.zeros(3), q)))


@settings(max_examples=60, deadline=None)
@given(quaternions, quaternions)
def test_quat_angle_is_the_geodesic_angle_of_frames_pose_error(a: list[float], b: list[float]):
    qa, qb = _unit(a), _unit(b)
    expected = pose_error(_pose(qa), _pose(qb)).angle_rad
    assert quat_angle(qa[None], qb[None])[0] == pytest.approx(expected, abs=1e-7)
    # The sign of a quaternion does not change the rotation.
    assert quat_angle(-qa, qb) == pytest.approx(expected, abs=1e-7)


def test_quat_angle_is_accurate_for_tiny_and_half_turn_rotations():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    for angle in (1e-7, 1e-4, math.pi - 1e-6, math.pi):
        q = quat_from_rotvec(np.array([0.0, 0.0, angle]))
        assert quat_angle(q0, q) == pytest.approx(angle, rel=1e-6)


@settings(max_examples=40, deadline=None)
@given(quaternions, quaternions)
def test_quat_multiply_and_rotvec_agree_with_pinocchio(a: list[float], b: list[float]):
    qa, qb = _unit(a), _unit(b)
    Ra, Rb = _pose(qa).rotation, _pose(qb).rotation
    product = quat_multiply(qa, qb)
    assert np.allclose(_pose(product).rotation, Ra @ Rb, atol=1e-9)
    w = rotvec_between(qa, qb)
    expected = pin.log3(Ra.T @ Rb)
    if np.linalg.norm(expected) < math.pi - 1e-3:  # at a half turn the axis sign is arbitrary
        assert np.allclose(w, expected, atol=1e-7)
    assert np.linalg.norm(w) == pytest.approx(np.linalg.norm(expected), abs=1e-7)
    assert np.allclose(_pose(quat_from_rotvec(w)).rotation, Ra.T @ Rb, atol=1e-7)


def _line(ratio: float, d0: float = 0.15, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A straight approach to a target at d0 along a skew direction, peaking at (1 + ratio)."""
    tau = np.linspace(0.0, 2.0, n)
    forward = (1 + ratio) * min_jerk(tau / 1.0)
    back = (1 + ratio) - ratio * min_jerk((tau - 1.0) / 0.5)
    s = np.where(tau < 1.0, forward, back)
    u = np.array([1.0, 2.0, -2.0]) / 3.0
    p0 = np.array([0.4, 0.1, 0.3])
    return p0 + s[:, None] * d0 * u, p0 + d0 * u


def test_translation_overshoot_is_the_excursion_past_the_tolerance_relative_to_the_distance():
    p, target = _line(0.3)
    # 30 % of 15 cm = 4.5 cm past the target, 2 cm of which is tolerance: 2.5 / 15.
    assert overshoot_position_pct(p, target) == pytest.approx(2.5 / 15 * 100, abs=1e-3)


def test_translation_overshoot_within_the_tolerance_is_zero_and_undefined_for_near_targets():
    p, target = _line(0.1)  # 1.5 cm past the target, inside 2 cm
    assert overshoot_position_pct(p, target) == 0.0
    p, target = _line(0.5, d0=0.015)  # the target starts inside the tolerance
    assert math.isnan(overshoot_position_pct(p, target))


def test_translation_overshoot_ignores_sideways_motion():
    p, target = _line(0.0)
    bump = np.sin(np.linspace(0, math.pi, len(p)))[:, None] * np.array([0.0, 0.1, 0.1])
    u = (target - p[0]) / np.linalg.norm(target - p[0])
    sideways = bump - (bump @ u)[:, None] * u  # perpendicular to the approach
    assert overshoot_position_pct(p + sideways, target) == pytest.approx(0.0, abs=1e-9)


def test_rotation_overshoot_along_the_approach_axis():
    q0 = quat_from_rotvec(np.array([0.3, -0.2, 0.1]))
    axis = np.array([0.0, 0.6, 0.8])
    theta0 = math.radians(40.0)
    target = quat_multiply(q0, quat_from_rotvec(axis * theta0))
    tau = np.linspace(0.0, 2.0, 500)
    ratio = 0.5
    s = np.where(
        tau < 1.0, (1 + ratio) * min_jerk(tau), (1 + ratio) - ratio * min_jerk((tau - 1.0) / 0.5)
    )
    q = quat_multiply(q0, quat_from_rotvec(s[:, None] * theta0 * axis))
    expected = (ratio * theta0 - TOLERANCE_ANGLE_RAD) / theta0 * 100  # 20 deg past, 10 deg tol
    assert overshoot_angle_pct(q, target) == pytest.approx(expected, abs=1e-3)
    assert expected == pytest.approx(25.0)
    small = quat_multiply(q0, quat_from_rotvec(axis * math.radians(5.0)))
    assert math.isnan(overshoot_angle_pct(q, small))


def test_response_time_of_an_exponential_approach_is_ln5_over_k():
    t = np.arange(0.0, 6.0, 0.01) + 12.0  # the time origin is the first sample
    k = 0.5
    error = 0.15 * np.exp(-k * (t - 12.0))
    assert response_time(t, error) == pytest.approx(math.log(5) / k, abs=1e-4)


def test_response_time_interpolates_between_samples_and_reports_never_reached():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    error = np.array([1.0, 0.7, 0.1, 0.0])  # crosses 0.2 at 1 + (0.7-0.2)/(0.7-0.1) s
    assert response_time(t, error) == pytest.approx(1.0 + 0.5 / 0.6)
    assert math.isnan(response_time(t, np.array([1.0, 0.9, 0.8, 0.5])))
    assert math.isnan(response_time(t, error, min_initial=2.0))
    assert math.isnan(response_time(t[:1], error[:1]))


def test_normalised_profile_of_a_linear_approach_is_the_diagonal_with_unit_speed():
    t = np.linspace(3.0, 5.0, 37)
    error = 0.2 - 0.18 * (t - 3.0) / 2.0  # 20 cm -> 2 cm, linearly
    profile = normalised_profile(t, error, n_points=11)
    assert np.allclose(profile.error, 1.0 - np.linspace(0, 1, 11))
    assert np.allclose(profile.speed, 1.0)


def test_normalised_profile_is_nan_when_nothing_moves():
    t = np.linspace(0.0, 1.0, 20)
    assert np.all(np.isnan(normalised_profile(t, np.full(20, 0.1)).error))
    assert np.all(np.isnan(normalised_profile(t[:1], np.ones(1)).error))
    small = np.linspace(0.01, 0.0, 20)
    assert np.all(np.isnan(normalised_profile(t, small, min_amplitude=0.02).error))


def _two_submovements(shares: np.ndarray, n: int = 101) -> tuple[np.ndarray, np.ndarray]:
    """Profiles with a primary movement covering ``share`` of the amplitude in [0, 0.5] and a
    corrective one covering the rest in [0.5, 1], at rest in between."""
    grid = profile_grid(n)
    e = np.where(
        grid[None] <= 0.5,
        1.0 - shares[:, None] * min_jerk(grid[None] / 0.5),
        (1.0 - shares[:, None]) * (1.0 - min_jerk((grid[None] - 0.5) / 0.5)),
    )
    return e, -np.gradient(e, grid, axis=1)


def test_phase_split_finds_the_pause_between_primary_and_corrective_movements():
    shares = np.random.default_rng(1).uniform(0.8, 0.95, 200)
    errors, speeds = _two_submovements(shares)
    split = phase_split(summarise_profiles(errors, speeds))
    assert split.method == "speed-sd minimum"
    assert split.time_fraction == pytest.approx(0.5, abs=0.02)
    assert split.amplitude_fraction == pytest.approx(np.median(shares), abs=0.02)


def test_phase_split_refuses_a_split_after_a_single_movement_has_ended():
    # One movement per target, ending at 50-90 % of the window, then rest: there is no
    # adjustment phase; a split in the rest would be a ballistic phase of 100 % of the amplitude.
    grid = profile_grid()
    durations = np.random.default_rng(2).uniform(0.5, 0.9, 100)
    errors = 1.0 - min_jerk(np.clip(grid[None] / durations[:, None], 0.0, 1.0))
    speeds = -np.gradient(errors, grid, axis=1)
    summary = summarise_profiles(errors, speeds)
    split = phase_split(summary)
    assert math.isnan(split.time_fraction) and math.isnan(split.amplitude_fraction)
    assert split.method.startswith("refused:") and "end of the median motion" in split.method
    # The median motion ends (within 2 %) a little before the median duration.
    assert 0.5 < split.motion_end_fraction <= np.median(durations) + 0.02
    no_profiles = phase_split(summarise_profiles(np.full((2, 101), np.nan), np.zeros((2, 101))))
    assert math.isnan(no_profiles.time_fraction)


def test_phase_split_keeps_the_split_before_the_corrective_movement():
    shares = np.random.default_rng(3).uniform(0.8, 0.95, 200)
    split = phase_split(summarise_profiles(*_two_submovements(shares)))
    assert split.time_fraction < split.motion_end_fraction


def test_summarise_profiles_takes_median_and_sd_and_drops_nan_rows():
    rows = np.array([[1.0, 0.0], [3.0, 0.0], [np.nan, np.nan]])
    s = summarise_profiles(rows, rows)
    assert isinstance(s, ProfileSummary)
    assert s.n_targets == 2
    assert np.allclose(s.error_median, [2.0, 0.0])
    assert np.allclose(s.error_sd, [1.0, 0.0])


def test_coordination_curve_of_synchronous_motions_is_the_diagonal():
    grid = profile_grid()
    shapes = np.random.default_rng(3).uniform(0.5, 2.0, 30)
    position = 1.0 - grid[None] ** shapes[:, None]
    curve = coordination_curve(position, position.copy(), split_time=1.0)
    assert curve.n_targets == 30
    assert np.allclose(curve.position, curve.rotation)
    assert curve.position[0] == pytest.approx(1.0)
    assert curve.position[-1] == pytest.approx(0.0)


def test_coordination_curve_of_a_leading_rotation_lies_below_the_diagonal():
    grid = profile_grid()
    position = np.tile(1.0 - grid, (5, 1))
    rotation = position**2  # the rotation error falls faster than the position error
    curve = coordination_curve(position, rotation, split_time=1.0)
    assert np.allclose(curve.rotation, curve.position**2, atol=1e-9)
    assert np.all(curve.rotation[1:-1] < curve.position[1:-1])
    # Cut at half the movement and renormalised on [0, 0.5]: still a function x -> y.
    half = coordination_curve(position, rotation, split_time=0.5)
    x = half.position
    expected = ((1 - 0.5 * (1 - x)) ** 2 - 0.25) / 0.75
    assert np.allclose(half.rotation, expected, atol=1e-9)


def test_coordination_curve_skips_targets_without_both_profiles_and_median_of_curves():
    grid = profile_grid()
    position = np.vstack((1.0 - grid, np.full(len(grid), np.nan)))
    curve = coordination_curve(position, position, split_time=1.0)
    assert curve.n_targets == 1
    empty = coordination_curve(position[1:], position[1:], split_time=1.0)
    assert empty.n_targets == 0
    a = metrics.CoordinationCurve(np.array([1.0, 0.0]), np.array([1.0, 0.0]), 3)
    b = metrics.CoordinationCurve(np.array([1.0, 0.0]), np.array([0.0, 0.0]), 2)
    c = metrics.CoordinationCurve(np.array([1.0, 0.0]), np.array([0.5, 0.0]), 2)
    med = median_curve([a, b, c, empty])
    assert np.allclose(med.rotation, [0.5, 0.0])
    assert med.n_targets == 7


def _trial(rate_hz: float = 100.0, n_targets: int = 6, seed: int = 5):
    kinds, positions, quats = target_poses(n_targets, seed)
    motions = trial_motions(kinds, positions, quats, np.random.default_rng(seed), t_start=2.0)
    parts = [m.samples(rate_hz) for m in motions]
    samples = metrics.TrialSamples(
        t=np.concatenate([p[0] for p in parts]),
        target_index=np.concatenate(
            [np.full(len(p[0]), k, dtype=np.int64) for k, p in enumerate(parts)]
        ),
        hand=np.vstack([p[1] for p in parts]),
        des=np.vstack([p[2] for p in parts]),
        rob=np.vstack([p[3] for p in parts]),
    )
    hand_offset = parts[0][1][0, :3] - parts[0][2][0, :3]
    targets = metrics.TrialTargets(
        target_index=np.arange(n_targets),
        kind=tuple(kinds),
        hand=np.hstack((positions + hand_offset, quats)),
        eff=np.hstack((positions, quats)),
        t_shown=np.array([m.t_shown for m in motions]),
        t_reached=np.array([m.t_reached for m in motions]),
    )
    return samples, targets, motions


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_reduce_trial_recovers_every_known_metric(rate_hz: float):
    samples, targets, motions = _trial(rate_hz)
    reduction = reduce_trial(samples, targets)
    assert len(reduction.metrics) == len(motions)
    for m, motion in zip(reduction.metrics, motions, strict=True):
        known = motion.known()
        assert m.reached
        assert m.time_s == pytest.approx(known["time_s"])
        for name in (
            "overshoot_position_pct",
            "overshoot_angle_pct",
            "response80_robot_position_s",
            "response80_robot_angle_s",
        ):
            value, expected = getattr(m, name), known[name]
            if math.isnan(expected):
                assert math.isnan(value), name
            else:
                assert value == pytest.approx(expected, abs=0.05 if "pct" in name else 2e-3), name
        assert m.initial_distance_m == pytest.approx(motion.initial_distance_m)
    for key in metrics.PROFILE_KEYS:
        assert reduction.profiles[key].shape == (len(motions), metrics.PROFILE_POINTS)
    finite = reduction.profiles["des_position"]
    assert np.allclose(finite[:, 0], 1.0) and np.allclose(finite[:, -1], 0.0)
    # The hand is the desired effector shifted: same normalised motion.
    assert np.allclose(reduction.profiles["hand_position"], finite, atol=1e-9)


def test_reduce_trial_marks_unreached_targets_and_targets_without_samples():
    samples, targets, _ = _trial(n_targets=4)
    t_reached = targets.t_reached.copy()
    t_reached[1] = np.nan
    t_shown = targets.t_shown.copy()
    t_shown[3] = 1e6  # shown after every sample: no samples in its window
    targets = metrics.TrialTargets(
        targets.target_index, targets.kind, targets.hand, targets.eff, t_shown, t_reached
    )
    reduction = reduce_trial(samples, targets)
    assert not reduction.metrics[1].reached and math.isnan(reduction.metrics[1].time_s)
    assert math.isfinite(reduction.metrics[1].overshoot_position_pct)
    assert math.isnan(reduction.metrics[3].overshoot_position_pct)
    assert np.all(np.isnan(reduction.profiles["des_position"][3]))


def test_coordination_side_is_positive_above_y_equals_x_and_negative_below():
    grid = profile_grid()
    translation = 1.0 - min_jerk(np.clip(grid / 0.5, 0.0, 1.0))[None].repeat(10, axis=0)
    leading = 1.0 - min_jerk(np.clip(grid / 0.4, 0.0, 1.0))[None].repeat(10, axis=0)
    lagging = 1.0 - min_jerk(np.clip(grid / 0.5 * 0.8, 0.0, 1.0))[None].repeat(10, axis=0)
    below = coordination_curve(translation, leading, 0.5)  # the rotation ends first
    above = coordination_curve(translation, lagging, 0.5)  # the rotation lags
    same = coordination_curve(translation, translation, 0.5)
    assert coordination_side(below) < -0.01 < 0.01 < coordination_side(above)
    assert coordination_side(same) == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(coordination_side(coordination_curve(translation, leading, math.nan)))


def test_ballistic_profile_renormalises_the_primary_movement():
    shares = np.random.default_rng(4).uniform(0.8, 0.95, 50)
    errors, _ = _two_submovements(shares)
    p = ballistic_profile(errors, 0.5)
    assert p.n_targets == 50
    assert p.error_median[0] == pytest.approx(1.0) and p.error_median[-1] == pytest.approx(0.0)
    assert np.all(p.error_q25 <= p.error_median + 1e-12)
    assert np.all(p.error_median <= p.error_q75 + 1e-12)
    # One bell-shaped velocity, peaking mid-phase (a minimum-jerk primary movement).
    assert abs(p.grid[np.argmax(p.speed_median)] - 0.5) < 0.05
    assert ballistic_profile(errors, math.nan).n_targets == 0


def _assert_reductions_equal(a: metrics.TrialReduction, b: metrics.TrialReduction) -> None:
    assert len(a.metrics) == len(b.metrics)
    for ma, mb in zip(a.metrics, b.metrics, strict=True):
        assert ma[:4] == mb[:4] or (ma[:3] == mb[:3] and math.isnan(ma[3]) and math.isnan(mb[3]))
        np.testing.assert_allclose(np.array(ma[4:]), np.array(mb[4:]), rtol=1e-9, atol=1e-12)
    for key in metrics.PROFILE_KEYS:
        np.testing.assert_allclose(a.profiles[key], b.profiles[key], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.speeds[key], b.speeds[key], rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_vectorised_reduction_equals_the_per_target_definition(rate_hz: float):
    samples, targets, _ = _trial(rate_hz)
    _assert_reductions_equal(
        reduce_trial(samples, targets), metrics.reduce_trial_by_target(samples, targets)
    )


def test_vectorised_reduction_equals_the_definition_on_unreached_empty_and_shuffled_windows():
    samples, targets, _ = _trial(n_targets=6)
    t_reached = targets.t_reached.copy()
    t_reached[1] = np.nan  # unreached: keeps every sample after t_shown
    t_shown = targets.t_shown.copy()
    t_shown[3] = 1e6  # no samples in its window
    t_shown[5] = targets.t_reached[5] - 0.5 * (1.0 / 100.0)  # one sample at most
    # Targets listed out of order, and an index that has no samples at all.
    order = np.array([4, 0, 2, 1, 5, 3])
    index = targets.target_index.copy()
    index[2] = 99
    targets = metrics.TrialTargets(
        index[order],
        tuple(targets.kind[i] for i in order),
        targets.hand[order],
        targets.eff[order],
        t_shown[order],
        t_reached[order],
    )
    _assert_reductions_equal(
        reduce_trial(samples, targets), metrics.reduce_trial_by_target(samples, targets)
    )
